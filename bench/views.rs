//! What synthesised views cost and whether they fool the verdict: held-out place pairs
//! (`ur2kid train`'s split) and the landmark pair of `pairs/`, matched with `--views fast`
//! and with `auto` (or the mode given): inliers, the same-place verdict's hits on same-place
//! pairs and false positives on other-place pairs, views tried, seconds per pair.
//!
//! With `--curves`: a synthetic set instead, Oxford photos under known transforms (turns of
//! 30-180°, zoom 0.3-3: a smaller photo, or a central crop enlarged; compression t = 2-6 along
//! the diagonal), each method's success (the homography's corners within 3 px of the truth) as
//! a curve against the transform's size.
//!
//! With `--curves --save DIR`: only writes that set (`DIR/<photo>-<transform>-<size>.png` and
//! `DIR/curves.tsv`, each copy's path and the true map from img1's pixels to it as a row-major
//! 3x3 matrix) for `bench/opencv_baseline.py --curves DIR`, which puts SIFT and ORB on the
//! same curves.
//!
//! With `--easy`: what `auto` costs where it needs no view, against `fast`: Oxford's img1-img2
//! and img1-img3 pairs that `fast` matches confidently and `auto` tries no view on, each
//! matched `--runs` times (default 5) in both modes, interleaved.
//!
//! cargo bench --bench views -- [OPTIONS] [--pairs 20] [--mode auto] [--curves [--only rotation|zoom|tilt] [--per-pair] [--save DIR]] [--easy [--runs 5]]
//! OPTIONS: any option of `ur2kid::Config` as `--name value` (e.g. `--views-budget 5`).

#[path = "common.rs"]
mod common;

use nalgebra::Matrix3;
use ur2kid::config::CONFIDENT_INLIERS;
use ur2kid::config::ViewMode;
use ur2kid::geometry::Affine;
use ur2kid::image::warp::{resize, warp_affine};
use ur2kid::metrics::corner_error;
use ur2kid::train::data::Label;
use ur2kid::{Config, Features, Ur2kid};

const CURVE_PHOTOS: [&str; 4] = ["graf", "boat", "bikes", "wall"];

/// A photo under a transform of the curves, and the map from its pixels to the result's.
fn transformed(img: &image::RgbImage, kind: &str, size: f64) -> (image::RgbImage, Affine) {
    let (w, h) = img.dimensions();
    match kind {
        "rotation" => warp_affine(img, &Affine::rotation(size)).expect("turn"),
        "zoom" if size < 1.0 => resize(img, [(w as f64 * size).round() as u32, (h as f64 * size).round() as u32]),
        "zoom" => {
            // A central crop `size` times smaller, enlarged back to the photo's size.
            let (cw, ch) = ((w as f64 / size).round() as u32, (h as f64 / size).round() as u32);
            let (x0, y0) = ((w - cw) / 2, (h - ch) / 2);
            let crop = image::imageops::crop_imm(img, x0, y0, cw, ch).to_image();
            let (out, enlarge) = resize(&crop, [w, h]);
            (out, Affine::translation(-(x0 as f64), -(y0 as f64)).then(&enlarge))
        }
        _ => {
            let squeeze = Affine::rotation(-45.0).then(&Affine::scale(1.0 / size, 1.0)).then(&Affine::rotation(45.0));
            warp_affine(img, &squeeze).expect("tilt")
        }
    }
}

const CURVE_SIZES: [(&str, &[f64]); 3] = [
    ("rotation", &[30.0, 60.0, 90.0, 120.0, 150.0, 180.0]),
    ("zoom", &[0.3, 0.5, 0.7, 1.5, 2.0, 3.0]),
    ("tilt", &[2.0, 3.0, 4.0, 6.0]),
];

/// Writes the curves' transformed copies and their true maps (see the top of the file).
fn save_curves(out: &std::path::Path) {
    std::fs::create_dir_all(out).unwrap_or_else(|e| panic!("{}: {e}", out.display()));
    let dir = common::data_dir().join("homography/oxford-affine");
    let mut tsv = String::from("photo\ttransform\tsize\tpath\th00\th01\th02\th10\th11\th12\th20\th21\th22\n");
    for name in CURVE_PHOTOS {
        let img1 = dir.join(name).join("img1.png");
        let img = ur2kid::image::open(&img1).unwrap_or_else(|e| panic!("{e}"));
        for (kind, list) in CURVE_SIZES {
            for &size in list {
                let (b, truth) = transformed(&img, kind, size);
                let file = format!("{name}-{kind}-{size}.png");
                b.save(out.join(&file)).unwrap_or_else(|e| panic!("{file}: {e}"));
                let m = truth.matrix();
                let h: Vec<String> = (0..9).map(|k| format!("{:.12}", m[(k / 3, k % 3)])).collect();
                tsv += &format!("{}\t{kind}\t{size}\t{file}\t{}\n", img1.display(), h.join("\t"));
            }
        }
    }
    std::fs::write(out.join("curves.tsv"), tsv).expect("curves.tsv");
    println!("wrote the curves' copies and curves.tsv to {}", out.display());
}

fn curves(model: &Ur2kid, base: &Config, mode: ViewMode, only: Option<String>, per_pair: bool) {
    let homography = Config { model: ur2kid::geometry::GeometryModel::Homography, ..base.clone() };
    let dir = common::data_dir().join("homography/oxford-affine");
    let photos: Vec<(image::RgbImage, Features)> = CURVE_PHOTOS
        .iter()
        .map(|name| {
            let img = ur2kid::image::open(dir.join(name).join("img1.png")).unwrap_or_else(|e| panic!("{e}"));
            let f = pollster::block_on(model.extract(&img)).expect("extract");
            (img, f)
        })
        .collect();
    println!(
        "
{} photos (img1 of {}), success: the homography's corners within 3 px",
        photos.len(),
        CURVE_PHOTOS.join(", ")
    );
    println!(
        "
| transform | size | fast | {mode:?} | {mode:?}: views tried, s per pair |"
    );
    println!("|---|---:|---:|---:|---:|");
    for (kind, list) in CURVE_SIZES {
        if only.as_deref().is_some_and(|o| o != kind) {
            continue;
        }
        for &size in list {
            let mut solved = [0usize; 2];
            let (mut tried, mut seconds) = (0, 0.0);
            for ((img, fa), name) in photos.iter().zip(CURVE_PHOTOS) {
                let (b, truth) = transformed(img, kind, size);
                let fb = pollster::block_on(model.extract(&b)).expect("extract");
                for (k, views) in [ViewMode::Fast, mode].into_iter().enumerate() {
                    let config = Config { views, ..homography.clone() };
                    let vm = pollster::block_on(model.match_pair(fa, Some(img), &fb, Some(&b), &config, |_| Ok(())))
                        .expect("match");
                    let error = vm.result.model.map_or(f64::INFINITY, |m| {
                        corner_error(&Matrix3::from_row_slice(&m), &truth.matrix(), img.width(), img.height())
                    });
                    solved[k] += (error <= 3.0) as usize;
                    if per_pair {
                        let view = ur2kid::views::try_name(vm.view.as_ref(), vm.aligned);
                        eprintln!(
                            "{name} {kind} {size} {views:?}: {} inliers, corners {error:.1} px, view {view}",
                            vm.result.num_inliers
                        );
                    }
                    if k == 1 {
                        tried += vm.views_tried;
                        seconds += vm.views_ms / 1e3;
                    }
                }
            }
            let n = photos.len() as f64;
            println!(
                "| {kind} | {size} | {:.2} | {:.2} | {:.1}, {:.1} |",
                solved[0] as f64 / n,
                solved[1] as f64 / n,
                tried as f64 / n,
                seconds / n
            );
        }
    }
}

/// `auto` against `fast` on the pairs that need no view (see the top of the file).
fn easy(model: &Ur2kid, base: &Config, runs: usize) {
    let dir = common::data_dir().join("homography/oxford-affine");
    let extract = |seq: &str, i: usize| {
        let img = ur2kid::image::open(dir.join(seq).join(format!("img{i}.png"))).unwrap_or_else(|e| panic!("{e}"));
        let f = pollster::block_on(model.extract(&img)).expect("extract");
        (f, img)
    };
    let [fast, auto] = [ViewMode::Fast, ViewMode::Auto].map(|views| Config { views, ..base.clone() });
    let (mut pairs, mut skipped, mut extract_ms) = (0, Vec::new(), 0.0);
    let mut ms = [0.0; 2];
    for seq in common::OXFORD {
        let (a, a_image) = extract(seq, 1);
        for k in [2, 3] {
            let (b, img) = extract(seq, k);
            let run = |config: &Config| {
                let t = std::time::Instant::now();
                let vm = pollster::block_on(model.match_pair(&a, Some(&a_image), &b, Some(&img), config, |_| Ok(())))
                    .expect("match");
                (vm, t.elapsed().as_secs_f64() * 1e3)
            };
            let (first, _) = run(&fast);
            let (probe, _) = run(&auto);
            if first.result.num_inliers < CONFIDENT_INLIERS || probe.views_tried > 0 {
                skipped.push(format!("{seq} 1-{k}"));
                continue;
            }
            pairs += 1;
            extract_ms += b.timings.total_ms * runs as f64;
            for _ in 0..runs {
                for (m, config) in [&fast, &auto].into_iter().enumerate() {
                    ms[m] += run(config).1;
                }
            }
        }
    }
    let n = (pairs * runs).max(1) as f64;
    println!(
        "{pairs} easy pairs x {runs} runs (not easy: {}): a match {:.1} ms with fast, {:.1} with auto, ratio {:.3}; \
         with B's extraction ({:.0} ms) {:.3}",
        if skipped.is_empty() { "none".to_string() } else { skipped.join(", ") },
        ms[0] / n,
        ms[1] / n,
        ms[1] / ms[0],
        extract_ms / n,
        (ms[1] + extract_ms) / (ms[0] + extract_ms)
    );
}

struct Row {
    pairs: usize,
    judged_same: usize,
    inliers: usize,
    views: usize,
    seconds: f64,
}

fn main() {
    let (base, rest) = common::config(&common::args());
    let n: usize = common::value(&rest, "--pairs").unwrap_or(20);
    let mode: ViewMode = serde_json::from_value(serde_json::Value::String(
        common::value::<String>(&rest, "--mode").unwrap_or_else(|| "auto".into()),
    ))
    .expect("--mode fast|auto|thorough");
    if let (true, Some(out)) = (rest.iter().any(|a| a == "--curves"), common::value::<String>(&rest, "--save")) {
        return save_curves(std::path::Path::new(&out));
    }
    let (model, adapter) = common::model(base.clone());
    if rest.iter().any(|a| a == "--easy") {
        println!("ur2kid {} on {adapter}, {}", model.variant().name(), base.summary());
        return easy(&model, &base, common::value(&rest, "--runs").unwrap_or(5));
    }
    if rest.iter().any(|a| a == "--curves") {
        println!(
            "ur2kid {} on {adapter}, {}; views budget {} s",
            model.variant().name(),
            base.summary(),
            base.views_budget
        );
        curves(&model, &base, mode, common::value(&rest, "--only"), rest.iter().any(|a| a == "--per-pair"));
        return;
    }
    let (photos, split) = common::held_out(&model);
    let places: Vec<usize> =
        split.val.iter().copied().filter(|&i| matches!(photos[i].label, Label::Place(_))).collect();
    let (same, other) = ur2kid::train::validation_pairs(&photos, &places, n, 23);
    println!(
        "ur2kid {} on {adapter}, {}; views budget {} s",
        model.variant().name(),
        base.summary(),
        base.views_budget
    );

    let mut cache = std::collections::HashMap::new();
    let mut load = |i: usize| -> (Features, image::RgbImage) {
        cache
            .entry(i)
            .or_insert_with(|| {
                let img = ur2kid::image::open(&photos[i].path).unwrap_or_else(|e| panic!("{e}"));
                (pollster::block_on(model.extract(&img)).expect("extract"), img)
            })
            .clone()
    };
    println!(
        "\n| pairs | views | pairs judged the same place | mean inliers | views tried per pair | s per pair (views) |"
    );
    println!("|---|---|---:|---:|---:|---:|");
    for (name, set) in [("same place", &same), ("other places", &other)] {
        for views in [ViewMode::Fast, mode] {
            let config = Config { views, ..base.clone() };
            let mut row = Row { pairs: 0, judged_same: 0, inliers: 0, views: 0, seconds: 0.0 };
            for &(i, j) in set.iter() {
                let (fa, ia) = load(i);
                let (fb, ib) = load(j);
                let vm = pollster::block_on(model.match_pair(&fa, Some(&ia), &fb, Some(&ib), &config, |_| Ok(())))
                    .expect("match");
                row.pairs += 1;
                row.judged_same += vm.result.same_place as usize;
                row.inliers += vm.result.num_inliers;
                row.views += vm.views_tried;
                row.seconds += vm.views_ms / 1e3;
            }
            let p = row.pairs.max(1) as f64;
            println!(
                "| {name} ({}) | {views:?} | {} ({:.2}) | {:.0} | {:.1} | {:.2} |",
                row.pairs,
                row.judged_same,
                row.judged_same as f64 / p,
                row.inliers as f64 / p,
                row.views as f64 / p,
                row.seconds / p
            );
        }
    }
    let dir = common::data_dir().join("pairs");
    let open = |name: &str| ur2kid::image::open(dir.join(name)).unwrap_or_else(|e| panic!("{e}"));
    let a_image = open("sacre_coeur1.jpg");
    let a = pollster::block_on(model.extract(&a_image)).expect("extract");
    for other in ["sacre_coeur2.jpg", "dsc_0410.jpg"] {
        let img = open(other);
        let fb = pollster::block_on(model.extract(&img)).expect("extract");
        for views in [ViewMode::Fast, mode] {
            let vm = pollster::block_on(model.match_pair(
                &a,
                Some(&a_image),
                &fb,
                Some(&img),
                &Config { views, ..base.clone() },
                |_| Ok(()),
            ))
            .unwrap();
            println!(
                "sacre_coeur1 / {other}, {views:?}: {} inliers, {}; view {} ({} tried, {:.1} s)",
                vm.result.num_inliers,
                if vm.result.same_place { "same place" } else { "not the same place" },
                ur2kid::views::try_name(vm.view.as_ref(), vm.aligned),
                vm.views_tried,
                vm.views_ms / 1e3
            );
        }
    }
}
