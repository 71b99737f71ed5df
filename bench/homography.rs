//! Homography benchmark: Oxford affine (8 sequences, pairs 1-N) and HPatches v_dogman.
//! MMA@t and HA@t as defined in `ur2kid::metrics` (HA from the RANSAC homography at 3 px);
//! the same protocol as bench/opencv_baseline.py.
//!
//! cargo bench --bench homography -- [OPTIONS] [--ablation] [--heads] [--half] [--per-sequence]
//!     [--per-pair] [--json OUT]
//! OPTIONS: any option of `ur2kid::Config` as `--name value` (e.g. `--max-size 640`,
//! `--descriptor teacher`, `--refine false`, `--views auto`), applied to every row; the time per
//! image includes that of synthesised views.
//! --ablation: detection rows (GC-DAD G=6, 3, 1, DAD). --heads: the paper's rows TT, TS, SS
//! (detection on the teacher or the student map, teacher or student descriptor).
//! --half: the scale-change variant, the second photo of each pair at half size.

use std::path::{Path, PathBuf};

#[path = "common.rs"]
mod common;

use image::RgbImage;
use nalgebra::Matrix3;
use serde_json::{Value, json};
use ur2kid::metrics::{HomographyScores, corner_error, reprojection_errors};
use ur2kid::{Features, Ur2kid};

struct Sequence {
    dataset: &'static str,
    name: &'static str,
    images: Vec<PathBuf>,
    /// H from image 1 to image k+2.
    homographies: Vec<Matrix3<f64>>,
}

fn read_h(path: &Path) -> Matrix3<f64> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let v: Vec<f64> = text.split_whitespace().map(|t| t.parse().expect("a number")).collect();
    Matrix3::from_row_slice(&v[..9])
}

fn sequences(data: &Path) -> Vec<Sequence> {
    let mut out = Vec::new();
    for seq in common::OXFORD {
        let dir = data.join("homography/oxford-affine").join(seq);
        out.push(Sequence {
            dataset: "oxford",
            name: seq,
            images: (1..=6).map(|i| dir.join(format!("img{i}.png"))).collect(),
            homographies: (2..=6).map(|i| read_h(&dir.join(format!("H1to{i}p")))).collect(),
        });
    }
    let dir = data.join("homography/hpatches/v_dogman");
    out.push(Sequence {
        dataset: "v_dogman",
        name: "v_dogman",
        images: (1..=6).map(|i| dir.join(format!("{i}.png"))).collect(),
        homographies: (2..=6).map(|i| read_h(&dir.join(format!("H_1_{i}")))).collect(),
    });
    out
}

/// Half-size copy and the map from full-size to half-size pixels (pixel centres at integers).
fn halve(img: &RgbImage) -> (RgbImage, Matrix3<f64>) {
    let (w, h) = ((img.width() / 2).max(1), (img.height() / 2).max(1));
    let small = image::imageops::resize(img, w, h, image::imageops::FilterType::Triangle);
    let sx = w as f64 / img.width() as f64;
    let sy = h as f64 / img.height() as f64;
    let s = Matrix3::new(sx, 0.0, 0.5 * sx - 0.5, 0.0, sy, 0.5 * sy - 0.5, 0.0, 0.0, 1.0);
    (small, s)
}

#[derive(Default)]
struct Tally {
    scores: HomographyScores,
    keypoints: usize,
    images: usize,
    matches: usize,
    inliers: usize,
    /// Inliers within 3 px of where the true homography puts them.
    correct_inliers: usize,
    seconds: f64,
}

impl Tally {
    fn merge(&mut self, o: &Tally) {
        self.scores.merge(&o.scores);
        self.keypoints += o.keypoints;
        self.images += o.images;
        self.matches += o.matches;
        self.inliers += o.inliers;
        self.correct_inliers += o.correct_inliers;
        self.seconds += o.seconds;
    }
}

/// Tallies of each sequence of `dataset`, in order.
fn evaluate(
    model: &Ur2kid,
    seqs: &[Sequence],
    dataset: &str,
    half: bool,
    per_pair: bool,
) -> Vec<(&'static str, Tally)> {
    let mut out = Vec::new();
    for seq in seqs.iter().filter(|s| s.dataset == dataset) {
        let mut t = Tally::default();
        let mut scale = Vec::new();
        let mut images = Vec::new();
        let feats: Vec<Features> = seq
            .images
            .iter()
            .enumerate()
            .map(|(k, p)| {
                let mut img = ur2kid::image::open(p).unwrap_or_else(|e| panic!("{e}"));
                if half && k > 0 {
                    let (small, s) = halve(&img);
                    img = small;
                    scale.push(s);
                } else {
                    scale.push(Matrix3::identity());
                }
                let start = std::time::Instant::now();
                let f = pollster::block_on(model.extract(&img)).expect("extract");
                t.seconds += start.elapsed().as_secs_f64();
                t.keypoints += f.sparse.len();
                t.images += 1;
                images.push(img);
                f
            })
            .collect();
        for (k, h) in seq.homographies.iter().enumerate() {
            let h_gt = scale[k + 1] * h;
            let (a, b) = (&feats[0], &feats[k + 1]);
            // With `--views auto|thorough`, synthesised views of B; their time counts as extraction's.
            let vm = pollster::block_on(model.match_pair(
                a,
                Some(&images[0]),
                b,
                Some(&images[k + 1]),
                model.config(),
                |_| Ok(()),
            ))
            .expect("match");
            t.seconds += vm.views_ms / 1e3;
            let r = &vm.result;
            t.matches += r.matches.len();
            let errors = reprojection_errors(
                &h_gt,
                r.matches.iter().zip(&r.points1).map(|(&[i, _], &q)| (vm.a.keypoints[i as usize], q)),
            );
            t.inliers += r.num_inliers;
            t.correct_inliers += errors.iter().zip(&r.inliers).filter(|&(&e, &inlier)| inlier && e <= 3.0).count();
            let e = r.model.map(|m| corner_error(&Matrix3::from_row_slice(&m), &h_gt, a.sparse.width, a.sparse.height));
            if per_pair {
                let shown = e.map_or("no model".to_string(), |e| format!("{e:.2} px"));
                let view = ur2kid::views::try_name(vm.view.as_ref(), vm.aligned);
                eprintln!(
                    "{} 1-{}: {} matches, {} inliers, corner error {shown}; view {view} ({} tried, {:.0} ms)",
                    seq.name,
                    k + 2,
                    r.matches.len(),
                    r.num_inliers,
                    vm.views_tried,
                    vm.views_ms
                );
            }
            t.scores.add(&errors, e);
        }
        out.push((seq.name, t));
    }
    out
}

fn main() {
    // Planar scenes: verified by a homography unless `--model` says otherwise.
    let mut args = vec!["--model".to_string(), "homography".to_string()];
    args.extend(common::args());
    let (base, rest) = common::config(&args);
    let flag = |name: &str| rest.iter().any(|a| a == name);
    let json_out: Option<String> = common::value(&rest, "--json");
    let (mut model, adapter) = common::model(base.clone());
    let seqs = sequences(&common::data_dir());
    type Row = (&'static str, Vec<(&'static str, &'static str)>);
    let mut rows: Vec<Row> = vec![("default", vec![])];
    if flag("--heads") {
        rows = vec![
            ("TT", vec![("detectOn", "teacher"), ("descriptor", "teacher")]),
            ("TS", vec![("detectOn", "teacher"), ("descriptor", "student")]),
            ("SS", vec![("detectOn", "student"), ("descriptor", "student")]),
        ];
    }
    if flag("--ablation") {
        rows.extend([
            ("GC-DAD G=3", vec![("groups", "3")]),
            ("GC-DAD G=1", vec![("groups", "1")]),
            ("DAD", vec![("detection", "dad")]),
        ]);
    }
    let half = flag("--half");
    println!(
        "ur2kid {} on {}, {}{}, {} CPU threads",
        model.variant().name(),
        adapter,
        base.summary(),
        if half { ", second photo at half size" } else { "" },
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
    );
    println!(
        "\n| row | dataset | MMA@1 | MMA@3 | MMA@5 | MMA@10 | HA@1 | HA@3 | HA@5 | keypoints | matches | inliers | inliers @3 | s/image |"
    );
    println!("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    let mut out = Vec::new();
    for (name, overrides) in rows {
        let mut config = base.clone();
        config
            .apply(overrides.iter().map(|(k, v)| (*k, ur2kid::config::parse_value(v))))
            .unwrap_or_else(|e| panic!("{e}"));
        model.set_config(config).unwrap_or_else(|e| panic!("{name}: {e}"));
        for dataset in ["oxford", "v_dogman"] {
            let parts = evaluate(&model, &seqs, dataset, half, flag("--per-pair"));
            let row = |label: &str, set: &str, t: &Tally| {
                let s = &t.scores;
                format!(
                    "| {label} | {set} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.0} | {:.0} | {:.0} | {:.3} | {:.3} |",
                    s.mma(1),
                    s.mma(3),
                    s.mma(5),
                    s.mma(10),
                    s.ha(1),
                    s.ha(3),
                    s.ha(5),
                    t.keypoints as f64 / t.images.max(1) as f64,
                    t.matches as f64 / s.pairs.max(1) as f64,
                    t.inliers as f64 / s.pairs.max(1) as f64,
                    t.correct_inliers as f64 / t.inliers.max(1) as f64,
                    t.seconds / t.images.max(1) as f64
                )
            };
            if flag("--per-sequence") && dataset == "oxford" {
                for (seq, p) in &parts {
                    println!("{}", row(&format!("  {seq}"), "", p));
                }
            }
            let mut total = Tally::default();
            parts.iter().for_each(|(_, p)| total.merge(p));
            println!("{}", row(name, &format!("{dataset} ({} pairs)", total.scores.pairs), &total));
            let s = &total.scores;
            out.push(json!({"row": name, "dataset": dataset, "pairs": s.pairs, "half": half,
                "mma": (1..=10).map(|t| s.mma(t)).collect::<Vec<_>>(), "ha": [s.ha(1), s.ha(3), s.ha(5)],
                "keypoints": total.keypoints as f64 / total.images.max(1) as f64,
                "matches": total.matches as f64 / s.pairs.max(1) as f64,
                "inliers": total.inliers as f64 / s.pairs.max(1) as f64,
                "inlier_precision": total.correct_inliers as f64 / total.inliers.max(1) as f64,
                "seconds_per_image": total.seconds / total.images.max(1) as f64}));
        }
    }
    if let Some(path) = json_out {
        std::fs::write(&path, serde_json::to_string_pretty(&Value::Array(out)).unwrap()).expect("write json");
    }
}
