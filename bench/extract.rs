//! Extraction speed of one photo: per-stage milliseconds, median of several runs.
//!
//! cargo bench --bench extract -- [IMAGE] [OPTIONS] [--runs N]
//! OPTIONS: any option of `ur2kid::Config` as `--name value` (e.g. `--local-stride 8`,
//! `--descriptor teacher --global gem` for the backbone without the trained heads).
//! (default IMAGE: graf img1, 800x640, from the shared data)

use std::path::PathBuf;

#[path = "common.rs"]
mod common;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let (config, rest) = common::config(&common::args());
    let runs: usize = common::value(&rest, "--runs").unwrap_or(5);
    let image = rest
        .first()
        .filter(|a| !a.starts_with("--"))
        .map(PathBuf::from)
        .unwrap_or_else(|| common::data_dir().join("homography/oxford-affine/graf/img1.png"));
    let (model, adapter) = common::model(config);
    let img = ur2kid::image::open(&image).expect("image");
    pollster::block_on(model.extract(&img)).expect("warm-up");
    let timings: Vec<_> =
        (0..runs).map(|_| pollster::block_on(model.extract(&img)).expect("extract").timings).collect();
    let col = |f: fn(&ur2kid::pipeline::ExtractTimings) -> f64| median(timings.iter().map(f).collect());
    println!(
        "{} ({}x{}), {}, {adapter}, {} threads, median of {runs} runs:",
        image.display(),
        img.width(),
        img.height(),
        model.config().summary(),
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
    );
    println!(
        "total {:.0} ms = preprocess {:.0} + network and global head {:.0} + detect {:.0} + describe {:.0}",
        col(|t| t.total_ms),
        col(|t| t.preprocess_ms),
        col(|t| t.network_ms),
        col(|t| t.detect_ms),
        col(|t| t.describe_ms)
    );
}
