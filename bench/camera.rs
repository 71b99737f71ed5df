//! A camera session on a clip with a known path (`ur2kid::track::clip`: graf's first photo
//! turning 90° and back, zooming 2x and back, drifting and tilting, over another photo; 30
//! frames a second): every `--step`-th frame is processed, as a camera at 30 fps would be by a
//! session running at 30/step frames a second. Prints each frame's state and the worst corner
//! error against the truth, then the share within 5 px and the frames processed a second.
//! `--recognise N` searches a collection of N photos instead (graf's first among UKBench-56
//! photos, extracted at `--index-size`, default `--size`), each hit verified with its photo's
//! own features (as a page gives them), and is not given the reference. `CORNERS=1` prints
//! each frame's corners beside the truth.
//!
//! cargo bench --bench camera -- [--frames 150] [--step 4] [--size 384] [--loops 2] [--recognise 56 --index-size 1024]

#[path = "common.rs"]
mod common;

use std::time::Instant;

use ur2kid::geometry::project;
use ur2kid::track::clip::Clip;
use ur2kid::track::{TrackConfig, Tracker, corners};

fn main() {
    let (config, rest) = common::config(&common::args());
    let frames: usize = common::value(&rest, "--frames").unwrap_or(150);
    let step: usize = common::value(&rest, "--step").unwrap_or(4);
    let loops: usize = common::value(&rest, "--loops").unwrap_or(2);
    let size: u32 = common::value(&rest, "--size").unwrap_or(TrackConfig::default().size);
    let recognise: usize = common::value(&rest, "--recognise").unwrap_or(0);
    let (model, adapter) = common::model(config);
    let data = common::data_dir();
    let photo = ur2kid::image::open(data.join("homography/oxford-affine/graf/img1.png")).expect("graf");
    let background = ur2kid::image::open(data.join("pairs/dsc_0410.jpg")).expect("background");
    let clip = Clip::new(&photo, &background, frames);
    let mut tracker = Tracker::new(TrackConfig { size, ..Default::default() }).expect("config");
    let frame_config = Tracker::frame_config(&model, size);
    let find_config = tracker.find_config(&model);
    let reference = pollster::block_on(model.extract_with(&photo, &frame_config)).expect("reference");
    let mut paths = std::collections::HashMap::new();
    paths.insert("graf".to_string(), data.join("homography/oxford-affine/graf/img1.png"));
    let index_size: u32 = common::value(&rest, "--index-size").unwrap_or(size);
    let index_config = Tracker::frame_config(&model, index_size);
    let indexed = pollster::block_on(model.extract_with(&photo, &index_config)).expect("reference");
    let index = (recognise > 0).then(|| collection(&model, &index_config, &indexed.sparse, recognise, &mut paths));
    if index.is_none() {
        tracker.set_reference(Some("graf".into()), reference.clone()).expect("reference");
    }
    println!("{adapter}; size {size}, every {step}th frame of {frames}, {loops} loops");
    let mut photos = ur2kid::track::PhotoCache::default();
    let (mut good, mut processed, mut busy) = (0, 0, 0.0);
    let mut states = std::collections::BTreeMap::<String, usize>::new();
    for k in (0..frames * loops).step_by(step) {
        let frame = clip.frame(k);
        let t = Instant::now();
        let report = match &index {
            Some(index) if tracker.wants_search(ur2kid::timing::now_ms()) => {
                let whole = pollster::block_on(model.extract_with(&frame, &find_config)).expect("frame");
                let shortlist = index.shortlist(&whole.sparse.global, 10, tracker.config().verify).expect("shortlist");
                // Each hit verified with its photo's own features, as a page gives them.
                let mut candidates = Vec::new();
                for (hit, _) in shortlist.into_candidates() {
                    let features = photos.get(&hit.id).flatten().unwrap_or_else(|| {
                        let img = ur2kid::image::open(&paths[&hit.id]).expect("photo");
                        let f = std::rc::Rc::new(
                            pollster::block_on(model.extract_with(&img, &frame_config)).expect("extract"),
                        );
                        photos.keep(&hit.id, Some(f.clone()));
                        f
                    });
                    candidates.push((hit.id, features));
                }
                pollster::block_on(tracker.search(&model, &frame, &whole, candidates)).expect("search")
            }
            _ => pollster::block_on(tracker.track(&model, &frame)).expect("track"),
        };
        busy += t.elapsed().as_secs_f64();
        processed += 1;
        let truth = clip.homography(k);
        let error = report.homography.map(|h| {
            let h = nalgebra::Matrix3::from_row_slice(&h);
            corners(photo.width(), photo.height())
                .iter()
                .map(|&p| {
                    let (a, b) = (project(&h, p), project(&truth, p));
                    (a[0] - b[0]).hypot(a[1] - b[1])
                })
                .fold(0.0, f64::max)
        });
        if std::env::var_os("CORNERS").is_some() {
            let truth_c = corners(photo.width(), photo.height()).map(|p| project(&truth, p));
            println!("  truth {truth_c:.1?}\n  found {:.1?}", report.corners);
        }
        let within = error.is_some_and(|e| e <= 5.0) && report.reference.as_deref() == Some("graf");
        good += within as usize;
        *states.entry(format!("{:?}", report.state)).or_default() += 1;
        let t = report.timings;
        println!(
            "frame {k:3}: {:?} {:?} inliers {} of {} err {} | rectify {:.0} extract {:.0} match {:.0} search {:.0} total {:.0} ms",
            report.state,
            report.reference.as_deref().unwrap_or("-"),
            report.inliers,
            report.matches,
            error.map_or("-".into(), |e| format!("{e:.1}")),
            t.rectify_ms,
            t.extract_ms,
            t.match_ms,
            t.search_ms,
            t.total_ms
        );
    }
    println!("states: {states:?}");
    println!(
        "corners within 5 px on {good} of {processed} processed frames ({:.0}%); {:.1} frames a second processed ({:.0} ms a frame)",
        100.0 * good as f64 / processed as f64,
        processed as f64 / busy,
        1000.0 * busy / processed as f64
    );
}

/// An index of `n` photos: graf's first (`reference`) and others, from UKBench-56 and the training split.
fn collection(
    model: &ur2kid::Ur2kid,
    config: &ur2kid::Config,
    reference: &ur2kid::SparseFeatures,
    n: usize,
    paths_of: &mut std::collections::HashMap<String, std::path::PathBuf>,
) -> ur2kid::retrieval::Index {
    let data = common::data_dir();
    let mut paths: Vec<_> = std::fs::read_dir(data.join("retrieval/ukbench-56/images"))
        .expect("ukbench")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    paths.sort();
    let mut index = ur2kid::retrieval::Index::new();
    let id = model.features_id(config);
    index.add("graf", reference, 0, config, &id).expect("add");
    for path in paths.iter().take(n.saturating_sub(1)) {
        let img = ur2kid::image::open(path).expect("photo");
        let f = pollster::block_on(model.extract_with(&img, config)).expect("extract");
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        index.add(&name, &f.sparse, 0, config, &id).expect("add");
        paths_of.insert(name, path.clone());
    }
    index
}
