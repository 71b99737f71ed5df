//! Homography benchmark: Oxford affine (8 sequences, pairs 1-N) and HPatches v_dogman.
//!
//! MMA@t: share of mutual-NN matches whose image-1 keypoint, mapped by the ground-truth H,
//! lies within t px of its match (a pair with no match scores 0), averaged over pairs.
//! HA@t: share of pairs whose RANSAC (3 px) homography moves the four image-1 corners by a
//! mean of at most t px from where the ground truth puts them.
//! Same protocol as bench/opencv_baseline.py.
//!
//! cargo bench --bench homography -- [--max-size S] [--max-keypoints N] [--local-stride 4|8|16]
//!     [--edge-ratio R] [--threshold T]
//!     [--ablation] [--per-sequence] [--json OUT]
//!     [--no-refine | --refine-radius R --refine-step S --refine-temperature T --refine-levels L --no-guided] [--per-pair]

use std::path::{Path, PathBuf};

use nalgebra::Matrix3;
use serde_json::json;
use ur2kid::features::Detection;
use ur2kid::geometry::{GeometryModel, project};
use ur2kid::matching::MatchConfig;
use ur2kid::{Features, Ur2kid, VerifyConfig};

const OXFORD: [&str; 8] = ["bark", "bikes", "boat", "graf", "leuven", "trees", "ubc", "wall"];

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
    for seq in OXFORD {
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

#[derive(Default)]
struct Tally {
    pairs: usize,
    mma: [f64; 10],
    ha: [usize; 3],
    keypoints: usize,
    images: usize,
    matches: usize,
    seconds: f64,
}

fn corner_error(h_est: &Matrix3<f64>, h_gt: &Matrix3<f64>, w: u32, h: u32) -> f64 {
    let (w, h) = (w as f64 - 1.0, h as f64 - 1.0);
    let corners = [[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]];
    corners
        .iter()
        .map(|&c| {
            let (a, b) = (project(h_est, c), project(h_gt, c));
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
        })
        .sum::<f64>()
        / 4.0
}

/// Tallies of each sequence of `dataset`, in order.
fn evaluate(model: &Ur2kid, seqs: &[Sequence], dataset: &str, matching: &MatchConfig) -> Vec<(&'static str, Tally)> {
    let verify = VerifyConfig { model: GeometryModel::Homography, threshold_px: 3.0 };
    let mut out = Vec::new();
    for seq in seqs.iter().filter(|s| s.dataset == dataset) {
        let mut t = Tally::default();
        let feats: Vec<Features> = seq
            .images
            .iter()
            .map(|p| {
                let img = ur2kid::image::open(p).unwrap_or_else(|e| panic!("{e}"));
                let start = std::time::Instant::now();
                let f = pollster::block_on(model.extract(&img)).expect("extract");
                t.seconds += start.elapsed().as_secs_f64();
                t.keypoints += f.len();
                t.images += 1;
                f
            })
            .collect();
        for (k, h_gt) in seq.homographies.iter().enumerate() {
            let (a, b) = (&feats[0], &feats[k + 1]);
            let r = pollster::block_on(model.match_features(a, b, &matching, &verify)).expect("match");
            t.pairs += 1;
            t.matches += r.matches.len();
            if !r.matches.is_empty() {
                let errors: Vec<f64> = r
                    .matches
                    .iter()
                    .zip(&r.points1)
                    .map(|(&[i, _], &q)| {
                        let p = a.keypoints[i as usize];
                        let m = project(h_gt, [p[0] as f64, p[1] as f64]);
                        ((m[0] - q[0] as f64).powi(2) + (m[1] - q[1] as f64).powi(2)).sqrt()
                    })
                    .collect();
                for (th, acc) in t.mma.iter_mut().enumerate() {
                    *acc += errors.iter().filter(|&&e| e <= (th + 1) as f64).count() as f64 / errors.len() as f64;
                }
            }
            let e = r.model.map(|m| corner_error(&Matrix3::from_row_slice(&m), h_gt, a.width, a.height));
            if std::env::args().any(|a| a == "--per-pair") {
                let shown = e.map_or("no model".to_string(), |e| format!("{e:.2} px"));
                eprintln!("{} 1-{}: {} matches, {} inliers, corner error {shown}", seq.name, k + 2, r.matches.len(), r.num_inliers);
            }
            if let Some(e) = e {
                for (slot, th) in t.ha.iter_mut().zip([1.0, 3.0, 5.0]) {
                    *slot += (e <= th) as usize;
                }
            }
        }
        out.push((seq.name, t));
    }
    out
}

fn total(parts: &[(&str, Tally)]) -> Tally {
    let mut t = Tally::default();
    for (_, p) in parts {
        t.pairs += p.pairs;
        t.keypoints += p.keypoints;
        t.images += p.images;
        t.matches += p.matches;
        t.seconds += p.seconds;
        t.mma.iter_mut().zip(p.mma).for_each(|(a, b)| *a += b);
        t.ha.iter_mut().zip(p.ha).for_each(|(a, b)| *a += b);
    }
    t
}

fn arg<T: std::str::FromStr>(args: &[String], name: &str) -> Option<T> {
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).and_then(|v| v.parse().ok())
}

fn main() {
    ur2kid::backend::retain_freed_memory();
    let args: Vec<String> = std::env::args().collect();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let data = std::env::var_os("UR2KID_DATA").map(PathBuf::from).unwrap_or_else(|| root.join("../shared/data"));
    let weights = std::env::var_os("UR2KID_WEIGHTS")
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join("weights/ur2kid-lite0.bpk"));
    let bytes = std::fs::read(&weights).unwrap_or_else(|e| panic!("{}: {e} (run scripts/fetch-weights)", weights.display()));
    let mut model = Ur2kid::from_bytes(&bytes, pollster::block_on(ur2kid::Backend::from_env()).expect("backend").device).expect("weights");
    if let Some(s) = arg(&args, "--max-size") {
        model.config.max_size = s;
    }
    if let Some(s) = arg(&args, "--local-stride") {
        model.config.local_stride = s;
    }
    if let Some(r) = arg(&args, "--edge-ratio") {
        model.config.detector.edge_ratio = r;
    }
    if let Some(t) = arg(&args, "--threshold") {
        model.config.detector.threshold = t;
    }
    if let Some(k) = arg(&args, "--max-keypoints") {
        model.config.detector.max_keypoints = k;
    }
    let seqs = sequences(&data);
    let per_sequence = args.iter().any(|a| a == "--per-sequence");
    let mut matching = MatchConfig::default();
    if let Some(refine) = &mut matching.refine {
        refine.radius = arg(&args, "--refine-radius").unwrap_or(refine.radius);
        refine.step = arg(&args, "--refine-step").unwrap_or(refine.step);
        refine.temperature = arg(&args, "--refine-temperature").unwrap_or(refine.temperature);
        refine.levels = arg(&args, "--refine-levels").unwrap_or(refine.levels);
        refine.guided = !args.iter().any(|a| a == "--no-guided");
    }
    if args.iter().any(|a| a == "--no-refine") {
        matching.refine = None;
    }
    let mut detections = vec![("GC-DAD G=6", Detection::GcDad { groups: 6 })];
    if args.iter().any(|a| a == "--ablation") {
        detections.extend([
            ("GC-DAD G=3", Detection::GcDad { groups: 3 }),
            ("GC-DAD G=1", Detection::GcDad { groups: 1 }),
            ("DAD", Detection::Dad),
        ]);
    }
    println!(
        "ur2kid {} (teacher descriptor, mutual NN, refinement {}), max size {}, local stride {}, max keypoints {}, {} CPU threads",
        model.variant().name(),
        if matching.refine.is_some() { "on" } else { "off" },
        model.config.max_size,
        model.config.local_stride,
        model.config.detector.max_keypoints,
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
    );
    println!("\n| detection | dataset | MMA@1 | MMA@3 | MMA@5 | MMA@10 | HA@1 | HA@3 | HA@5 | keypoints | matches | s/image |");
    println!("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    let mut rows = Vec::new();
    for (name, detection) in detections {
        model.config.detector.detection = detection;
        for dataset in ["oxford", "v_dogman"] {
            let parts = evaluate(&model, &seqs, dataset, &matching);
            if per_sequence && dataset == "oxford" {
                for (seq, p) in &parts {
                    let n = p.pairs as f64;
                    println!("|   {seq} | | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | | | |",
                        p.mma[0] / n, p.mma[2] / n, p.mma[4] / n, p.mma[9] / n,
                        p.ha[0] as f64 / n, p.ha[1] as f64 / n, p.ha[2] as f64 / n);
                }
            }
            let t = total(&parts);
            let n = t.pairs as f64;
            let mma: Vec<f64> = t.mma.iter().map(|v| v / n).collect();
            let ha: Vec<f64> = t.ha.iter().map(|&v| v as f64 / n).collect();
            println!(
                "| {name} | {dataset} ({} pairs) | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.0} | {:.0} | {:.3} |",
                t.pairs, mma[0], mma[2], mma[4], mma[9], ha[0], ha[1], ha[2],
                t.keypoints as f64 / t.images as f64, t.matches as f64 / n, t.seconds / t.images as f64
            );
            rows.push(json!({"detection": name, "dataset": dataset, "pairs": t.pairs, "mma": mma, "ha": ha,
                "keypoints": t.keypoints as f64 / t.images as f64, "matches": t.matches as f64 / n,
                "seconds_per_image": t.seconds / t.images as f64}));
        }
    }
    if let Some(out) = arg::<String>(&args, "--json") {
        std::fs::write(&out, serde_json::to_string_pretty(&rows).unwrap()).expect("write json");
    }
}

