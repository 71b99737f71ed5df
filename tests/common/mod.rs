//! Paths to the shared data and the converted weights. Tests that need them fail with a
//! message saying how to get them, rather than passing silently.
#![allow(dead_code)]

use std::path::PathBuf;

use ur2kid::Ur2kid;

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn data_dir() -> PathBuf {
    let dir = std::env::var_os("UR2KID_DATA").map(PathBuf::from).unwrap_or_else(|| root().join("../shared/data"));
    assert!(
        dir.join("SOURCES.md").exists(),
        "test data missing at {} (set UR2KID_DATA to the shared data folder)",
        dir.display()
    );
    dir
}

pub fn data(rel: &str) -> PathBuf {
    data_dir().join(rel)
}

pub fn weights_dir() -> PathBuf {
    let dir = root().join("weights");
    assert!(dir.join("ur2kid-lite0.bpk").exists(), "weights missing in {} (run scripts/fetch-weights)", dir.display());
    dir
}

pub fn model() -> Ur2kid {
    let bytes = std::fs::read(weights_dir().join("ur2kid-lite0.bpk")).expect("read weights");
    Ur2kid::from_bytes(&bytes, burn::tensor::Device::flex()).expect("load weights")
}

/// Runs the `ur2kid` binary with the converted weights.
pub fn ur2kid<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_ur2kid"))
        .args(args)
        .arg("--weights")
        .arg(weights_dir().join("ur2kid-lite0.bpk"))
        .output()
        .expect("run ur2kid")
}

pub fn open(rel: &str) -> image::RgbImage {
    ur2kid::image::open(data(rel)).expect("decode test image")
}
