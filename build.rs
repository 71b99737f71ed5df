//! For the wasm32 tests only: embeds the weights and a photo pair, which a wasm test cannot
//! read from disk. A missing file becomes an error message the test prints, not a build failure.

use std::fmt::Write;
use std::path::PathBuf;

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-env-changed=UR2KID_DATA");
    if std::env::var("CARGO_CFG_TARGET_ARCH").as_deref() != Ok("wasm32") {
        return;
    }
    let root = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap());
    let data = std::env::var_os("UR2KID_DATA").map(PathBuf::from).unwrap_or_else(|| root.join("../shared/data"));
    let files = [
        ("WEIGHTS", root.join("weights/ur2kid-lite0.bpk"), "run scripts/fetch-weights"),
        ("PHOTO_A", data.join("pairs/dsc_0410.jpg"), "set UR2KID_DATA to the shared data"),
        ("PHOTO_B", data.join("pairs/dsc_0411.jpg"), "set UR2KID_DATA to the shared data"),
        ("UNRELATED", data.join("pairs/sacre_coeur1.jpg"), "set UR2KID_DATA to the shared data"),
    ];
    let mut out = String::new();
    for (name, path, hint) in files {
        println!("cargo:rerun-if-changed={}", path.display());
        let value = match path.canonicalize() {
            Ok(p) => format!("Ok(include_bytes!({:?}))", p.display().to_string()),
            Err(_) => format!("Err({:?})", format!("{} is missing: {hint}", path.display())),
        };
        writeln!(out, "pub const {name}: Result<&[u8], &str> = {value};").unwrap();
    }
    let dest = PathBuf::from(std::env::var("OUT_DIR").unwrap()).join("fixtures.rs");
    std::fs::write(dest, out).unwrap();
}
