//! What the benchmarks share: the data folder, and the model with its backend, weights and
//! heads from the environment.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// The Oxford affine sequences (`homography/oxford-affine/<name>/img1-6.png`).
pub const OXFORD: [&str; 8] = ["bark", "bikes", "boat", "graf", "leuven", "trees", "ubc", "wall"];

/// `$UR2KID_DATA`, else `../shared/data`.
pub fn data_dir() -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    std::env::var_os("UR2KID_DATA").map(PathBuf::from).unwrap_or_else(|| root.join("../shared/data"))
}

/// The backend of `$UR2KID_BACKEND` (default the CPU), the weights of `$UR2KID_WEIGHTS`
/// (default `weights/ur2kid-lite0.bpk`), the heads of `$UR2KID_HEADS` (default the shipped
/// ones), configured by `config`. Also returns the backend's description.
pub fn model(config: ur2kid::Config) -> (ur2kid::Ur2kid, String) {
    ur2kid::backend::retain_freed_memory();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let weights =
        std::env::var_os("UR2KID_WEIGHTS").map(PathBuf::from).unwrap_or_else(|| root.join("weights/ur2kid-lite0.bpk"));
    let bytes =
        std::fs::read(&weights).unwrap_or_else(|e| panic!("{}: {e} (run scripts/fetch-weights)", weights.display()));
    let backend = pollster::block_on(ur2kid::Backend::from_env()).expect("backend");
    let mut model = ur2kid::Ur2kid::from_bytes(&bytes, backend.device).expect("weights");
    if let Some(heads) = std::env::var_os("UR2KID_HEADS") {
        let bytes = std::fs::read(&heads).unwrap_or_else(|e| panic!("{}: {e}", Path::new(&heads).display()));
        model.set_heads(&bytes).unwrap_or_else(|e| panic!("{e}"));
    }
    model.set_config(config).unwrap_or_else(|e| panic!("{e}"));
    (model, backend.adapter)
}

/// The options of `ur2kid::Config` among `args` (`--name value`), and the other arguments.
pub fn config(args: &[String]) -> (ur2kid::Config, Vec<String>) {
    let mut config = ur2kid::Config::default();
    let rest = config.apply_args(args).unwrap_or_else(|e| panic!("{e}"));
    (config, rest)
}

/// The value after `--name` among `args`.
pub fn value<T: std::str::FromStr>(args: &[String], name: &str) -> Option<T> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .map(|v| v.parse().ok().unwrap_or_else(|| panic!("{name}: {v}")))
}

pub fn args() -> Vec<String> {
    std::env::args().skip(1).filter(|a| a != "--bench").collect()
}

/// UKBench-56's photos with their object (four views each).
pub fn ukbench() -> Vec<(PathBuf, usize)> {
    let dir = data_dir().join("retrieval/ukbench-56/images");
    (0..56).map(|i| (dir.join(format!("ukbench{i:05}.jpg")), i / 4)).collect()
}

/// The training collection and the split recorded in the model's heads (what they were not
/// trained on).
pub fn held_out(model: &ur2kid::Ur2kid) -> (Vec<ur2kid::train::data::Photo>, ur2kid::train::data::Split) {
    use ur2kid::train::data;
    let info = model.heads_info().expect("the held-out split comes from the heads: no heads loaded");
    let photos = data::scan(&data_dir().join("train")).expect("the training collection");
    let v = &info.validation;
    let split = data::split(&photos, &v.places, v.share, v.seed);
    (photos, split)
}

/// mAP of each photo of a set as a query (its descriptor in `queries`) against the others
/// (theirs in `stored`), ranked by cosine; `relevant(a, b)` on positions in the set.
pub fn global_map(queries: &[Vec<f32>], stored: &[Vec<f32>], relevant: &dyn Fn(usize, usize) -> bool) -> f64 {
    let mut scores = ur2kid::metrics::RetrievalScores::default();
    for (q, query) in queries.iter().enumerate() {
        let mut ranked: Vec<(f32, usize)> = (0..stored.len())
            .filter(|&j| j != q)
            .map(|j| (ur2kid::features::global::cosine(query, &stored[j]), j))
            .collect();
        ranked.sort_by(|a, b| b.0.total_cmp(&a.0));
        let rel: Vec<bool> = ranked.iter().map(|&(_, j)| relevant(q, j)).collect();
        let total = rel.iter().filter(|&&r| r).count();
        if total > 0 {
            scores.add(&rel, total);
        }
    }
    scores.map()
}

/// The mean and the covariance of `rows`.
pub fn moments(rows: &[Vec<f32>]) -> (nalgebra::DVector<f64>, nalgebra::DMatrix<f64>) {
    let (d, n) = (rows[0].len(), rows.len() as f64);
    let mean = nalgebra::DVector::from_fn(d, |k, _| rows.iter().map(|g| g[k] as f64).sum::<f64>() / n);
    let mut cov = nalgebra::DMatrix::zeros(d, d);
    for g in rows {
        let x = nalgebra::DVector::from_fn(d, |k, _| g[k] as f64) - &mean;
        cov += &x * x.transpose();
    }
    (mean, cov / n)
}
