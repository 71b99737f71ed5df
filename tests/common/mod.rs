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

pub fn unit(v: Vec<f32>) -> Vec<f32> {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    v.into_iter().map(|x| x / n).collect()
}

/// A photo of `n` keypoints and `dim`-d descriptors (components offset by `shift`, which
/// sets their signs) whose 16-d global descriptor points mostly along axis `axis`.
pub fn sparse_features(axis: usize, n: usize, dim: usize, shift: f32) -> ur2kid::SparseFeatures {
    let global = unit((0..16).map(|i| if i == axis { 4.0 } else { 0.1 * ((i * 7 + axis) % 5) as f32 }).collect());
    let descriptors =
        (0..n).flat_map(|k| unit((0..dim).map(|j| ((k * 3 + j + axis) % 7) as f32 + shift).collect())).collect();
    ur2kid::SparseFeatures {
        width: 640,
        height: 480,
        keypoints: (0..n).map(|k| [k as f32 * 1.5, 2.0 * k as f32 + 0.25]).collect(),
        scores: (0..n).map(|k| 1.0 + k as f32).collect(),
        descriptors,
        descriptor_dim: dim,
        global,
    }
}
