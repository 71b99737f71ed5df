//! Extraction speed of one photo: per-stage milliseconds, median of several runs.
//!
//! cargo bench --bench extract -- [IMAGE] [OPTIONS] [--runs N] [--versus "OPTIONS"] [--layers]
//! OPTIONS: any option of `ur2kid::Config` as `--name value` (e.g. `--local-stride 8`).
//! `--layers` prints the backbone's layer table (`ur2kid::profile::layer_table`): every
//! convolution timed as the network runs it, its MACs and GMAC/s beside this machine's GEMM
//! peak and memory bandwidth (a roofline).
//! `--versus` times a second configuration too, the two runs interleaved so that both see the
//! same machine, and prints the ratio (e.g. `--versus "--global gem"`: what the trained global
//! head costs). Default IMAGE: graf img1, 800x640, from the shared data.

use std::path::PathBuf;

use ur2kid::types::ExtractTimings;

#[path = "common.rs"]
mod common;

use ur2kid::timing::median;

fn report(model: &ur2kid::Ur2kid, timings: &[ExtractTimings]) -> f64 {
    let col = |f: fn(&ExtractTimings) -> f64| median(timings.iter().map(f).collect());
    println!(
        "{}: total {:.0} ms = preprocess {:.0} + network and global head {:.0} + detect {:.0} + describe {:.0}",
        model.config().summary(),
        col(|t| t.total_ms),
        col(|t| t.preprocess_ms),
        col(|t| t.network_ms),
        col(|t| t.detect_ms),
        col(|t| t.describe_ms)
    );
    col(|t| t.total_ms)
}

fn main() {
    let (config, rest) = common::config(&common::args());
    let runs: usize = common::value(&rest, "--runs").unwrap_or(5);
    let versus: Option<String> = common::value(&rest, "--versus");
    let image = rest
        .first()
        .filter(|a| !a.starts_with("--"))
        .map(PathBuf::from)
        .unwrap_or_else(|| common::data_dir().join("homography/oxford-affine/graf/img1.png"));
    let (mut model, adapter) = common::model(config.clone());
    let other = versus.map(|v| {
        let args: Vec<String> = v.split_whitespace().map(String::from).collect();
        let mut other = config.clone();
        other.apply_args(&args).unwrap_or_else(|e| panic!("--versus: {e}"));
        other
    });
    let img = ur2kid::image::open(&image).expect("image");
    println!(
        "{} ({}x{}), {adapter}, {} threads, median of {runs} runs{}:",
        image.display(),
        img.width(),
        img.height(),
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        if other.is_some() { ", the two configurations interleaved" } else { "" }
    );
    let configs: Vec<ur2kid::Config> = std::iter::once(config).chain(other).collect();
    let mut timings = vec![Vec::new(); configs.len()];
    for run in 0..=runs {
        for (k, c) in configs.iter().enumerate() {
            model.set_config(c.clone()).unwrap_or_else(|e| panic!("{e}"));
            let t = pollster::block_on(model.extract(&img)).expect("extract").timings;
            // The first round warms up.
            if run > 0 {
                timings[k].push(t);
            }
        }
    }
    let mut totals = Vec::new();
    for (c, t) in configs.iter().zip(&timings) {
        model.set_config(c.clone()).unwrap_or_else(|e| panic!("{e}"));
        totals.push(report(&model, t));
    }
    if let [a, b] = totals[..] {
        println!("ratio {:.2} (first / second)", a / b);
    }
    if rest.iter().any(|a| a == "--layers") {
        let table = ur2kid::profile::layer_table(&model, &img, runs).expect("layer table");
        print!("\n{}", table.markdown());
    }
}
