//! Embeds the shipped heads (`heads/ur2kid-<variant>-heads.bpk`, committed; absent before the
//! first training), and, for the wasm32 tests only, the weights and a photo pair, which a wasm
//! test cannot read from disk. A missing fixture becomes an error message the test prints,
//! not a build failure.

use std::fmt::Write;
use std::path::{Path, PathBuf};

fn embed(path: &Path) -> Option<String> {
    println!("cargo:rerun-if-changed={}", path.display());
    path.canonicalize().ok().map(|p| format!("include_bytes!({:?})", p.display().to_string()))
}

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-env-changed=UR2KID_DATA");
    let root = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap());
    let out_dir = PathBuf::from(std::env::var("OUT_DIR").unwrap());
    let heads = match embed(&root.join("heads/ur2kid-lite0-heads.bpk")) {
        Some(bytes) => format!("Some({bytes})"),
        None => "None".into(),
    };
    std::fs::write(out_dir.join("heads.rs"), format!("const SHIPPED_LITE0: Option<&[u8]> = {heads};\n")).unwrap();

    if std::env::var("CARGO_CFG_TARGET_ARCH").as_deref() != Ok("wasm32") {
        return;
    }
    let data = std::env::var_os("UR2KID_DATA").map(PathBuf::from).unwrap_or_else(|| root.join("../shared/data"));
    let files = [
        ("WEIGHTS", root.join("weights/ur2kid-lite0.bpk"), "run scripts/fetch-weights"),
        ("PHOTO_A", data.join("pairs/dsc_0410.jpg"), "set UR2KID_DATA to the shared data"),
        ("PHOTO_B", data.join("pairs/dsc_0411.jpg"), "set UR2KID_DATA to the shared data"),
        ("UNRELATED", data.join("pairs/sacre_coeur1.jpg"), "set UR2KID_DATA to the shared data"),
    ];
    let mut out = String::new();
    for (name, path, hint) in files {
        let value = match embed(&path) {
            Some(bytes) => format!("Ok({bytes})"),
            None => format!("Err({:?})", format!("{} is missing: {hint}", path.display())),
        };
        writeln!(out, "pub const {name}: Result<&[u8], &str> = {value};").unwrap();
    }
    std::fs::write(out_dir.join("fixtures.rs"), out).unwrap();
}
