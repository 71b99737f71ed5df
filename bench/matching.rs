//! Matching speed of one pair of extracted photos: mutual nearest neighbours, refinement, the
//! guided pass and RANSAC, median milliseconds of several runs; then the same followed by
//! guided matching (`densify`, what `ur2kid match` and the JavaScript `match` run).
//!
//! cargo bench --bench matching -- [A B] [OPTIONS] [--runs N]
//! OPTIONS: any option of `ur2kid::Config` as `--name value`. Default pair: graf img1 and img2
//! (800x640) from the shared data, at the default 2048 keypoints. The stages are timed by
//! switching them off in turn: refinement off (`refine: None`), the guided pass off.

use std::path::PathBuf;

use ur2kid::Features;

#[path = "common.rs"]
mod common;

use ur2kid::timing::median;

/// Median (match_ms, verify_ms, total) of `runs` runs after one warm-up, and the last result.
fn time(
    model: &ur2kid::Ur2kid,
    a: &Features,
    b: &Features,
    config: &ur2kid::Config,
    runs: usize,
    densify: bool,
) -> (ur2kid::MatchResult, [f64; 3]) {
    let once = || {
        let t = std::time::Instant::now();
        let config = &ur2kid::Config { densify, ..config.clone() };
        let r = pollster::block_on(model.match_pair(a, None, b, None, config, |_| Ok(())))
            .unwrap_or_else(|e| panic!("{e}"))
            .result;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        (r, ms)
    };
    let (mut last, _) = once();
    let mut rows = Vec::with_capacity(runs);
    for _ in 0..runs {
        let (r, ms) = once();
        rows.push([r.match_ms, r.verify_ms, ms]);
        last = r;
    }
    let col = |k: usize| median(rows.iter().map(|r| r[k]).collect());
    (last, [col(0), col(1), col(2)])
}

fn main() {
    let args = common::args();
    let (config, rest) = common::config(&args);
    let runs = common::value(&rest, "--runs").unwrap_or(9);
    let paths: Vec<PathBuf> = rest.iter().take_while(|a| !a.starts_with("--")).map(PathBuf::from).collect();
    let paths = match paths.len() {
        0 => {
            let graf = common::data_dir().join("homography/oxford-affine/graf");
            vec![graf.join("img1.png"), graf.join("img2.png")]
        }
        2 => paths,
        _ => panic!("give two photos or none"),
    };
    let (model, adapter) = common::model(config.clone());
    let extract = |p: &PathBuf| {
        let img = ur2kid::image::open(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        pollster::block_on(model.extract(&img)).unwrap_or_else(|e| panic!("{e}"))
    };
    let (a, b) = (extract(&paths[0]), extract(&paths[1]));
    println!(
        "{} vs {} on {adapter}: {} x {} keypoints, {}, median of {runs} runs",
        paths[0].display(),
        paths[1].display(),
        a.sparse.keypoints.len(),
        b.sparse.keypoints.len(),
        model.config().summary()
    );
    let mut unguided = config.clone();
    unguided.guided = false;
    let mut unrefined = unguided.clone();
    unrefined.refine = false;
    let mut full = [0.0; 3];
    let rows = [
        ("full", &config, false),
        ("without the guided pass", &unguided, false),
        ("without refinement", &unrefined, false),
        ("full, then guided matching", &config, true),
    ];
    for (name, c, densify) in rows {
        let (r, [m, v, total]) = time(&model, &a, &b, c, runs, densify);
        println!(
            "{name}: total {total:.1} ms = mutual nearest {m:.1} + refinement, guided pass and RANSAC {v:.1}; \
             {} matches, {} inliers ({} mutual)",
            r.matches.len(),
            r.num_inliers,
            r.mutual_inliers
        );
        if name == "full" {
            full = [m, v, total];
        }
    }
    println!("matching plus refinement plus RANSAC: {:.1} ms (the target is 60 ms)", full[2]);
}
