//! Writes the bad-input corpus: `cargo run --release --example corpus [DIR]` (default
//! tests/corpus/out), the files and `cases.json`.

#[path = "cases.rs"]
mod cases;

fn main() {
    let dir =
        std::env::args().nth(1).unwrap_or_else(|| concat!(env!("CARGO_MANIFEST_DIR"), "/tests/corpus/out").into());
    match cases::write(std::path::Path::new(&dir)) {
        Ok(cases) => println!("{} cases in {dir}", cases.len()),
        Err(e) => {
            eprintln!("corpus: {dir}: {e}");
            std::process::exit(2);
        }
    }
}
