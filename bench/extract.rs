//! Extraction speed of one photo: per-stage milliseconds, median of several runs.
//!
//! cargo bench --bench extract -- [IMAGE] [--max-size S] [--local-stride 4|8|16] [--runs N]
//! (default IMAGE: graf img1, 800x640, from the shared data)

use std::path::PathBuf;

fn arg<T: std::str::FromStr>(args: &[String], name: &str) -> Option<T> {
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).and_then(|v| v.parse().ok())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    ur2kid::backend::retain_freed_memory();
    let args: Vec<String> = std::env::args().skip(1).filter(|a| a != "--bench").collect();
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let data = std::env::var_os("UR2KID_DATA").map(PathBuf::from).unwrap_or_else(|| root.join("../shared/data"));
    let image = args
        .first()
        .filter(|a| !a.starts_with("--"))
        .map(PathBuf::from)
        .unwrap_or_else(|| data.join("homography/oxford-affine/graf/img1.png"));
    let weights = root.join("weights/ur2kid-lite0.bpk");
    let bytes = std::fs::read(&weights).unwrap_or_else(|e| panic!("{}: {e} (run scripts/fetch-weights)", weights.display()));
    let mut model = ur2kid::Ur2kid::from_bytes(&bytes, pollster::block_on(ur2kid::Backend::from_env()).expect("backend").device).expect("weights");
    if let Some(s) = arg(&args, "--max-size") {
        model.config.max_size = s;
    }
    if let Some(s) = arg(&args, "--local-stride") {
        model.config.local_stride = s;
    }
    let runs: usize = arg(&args, "--runs").unwrap_or(5);
    let img = ur2kid::image::open(&image).expect("image");
    pollster::block_on(model.extract(&img)).expect("warm-up");
    let timings: Vec<_> = (0..runs).map(|_| pollster::block_on(model.extract(&img)).expect("extract").timings).collect();
    let col = |f: fn(&ur2kid::pipeline::ExtractTimings) -> f64| median(timings.iter().map(f).collect());
    println!(
        "{} ({}x{}), max size {}, local stride {}, {:?}, {} threads, median of {runs} runs:",
        image.display(), img.width(), img.height(), model.config.max_size, model.config.local_stride, model.device(),
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
    );
    println!(
        "total {:.0} ms = preprocess {:.0} + network {:.0} + detect {:.0} + describe {:.0}",
        col(|t| t.total_ms), col(|t| t.preprocess_ms), col(|t| t.network_ms), col(|t| t.detect_ms), col(|t| t.describe_ms)
    );
}

