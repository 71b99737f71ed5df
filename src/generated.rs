//! Files of the repository written from the library's tables (the TypeScript declarations,
//! the options page): a test fails while one is stale, and writes it anew with
//! `UR2KID_UPDATE_GENERATED=1 cargo test --release --lib`.

/// Replaces the text between `start` (included) and `end` (excluded) in a file of the repo
/// with `generated`, when `UR2KID_UPDATE_GENERATED` is set; else fails if it differs.
pub(crate) fn check(file: &str, start: &str, end: &str, generated: &str) {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(file);
    let text = std::fs::read_to_string(&path).unwrap();
    let from = text.find(start).unwrap_or_else(|| panic!("{file}: no {start:?}"));
    let to = from + text[from..].find(end).unwrap_or_else(|| panic!("{file}: no {end:?} after {start:?}"));
    if text[from..to] == *generated {
        return;
    }
    if std::env::var_os("UR2KID_UPDATE_GENERATED").is_some() {
        std::fs::write(&path, format!("{}{generated}{}", &text[..from], &text[to..])).unwrap();
        return;
    }
    panic!(
        "{file} is stale: a part written from the library's tables differs; write it anew with \
         UR2KID_UPDATE_GENERATED=1 cargo test --release --lib"
    );
}
