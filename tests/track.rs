//! The camera session on a clip with a known path (`ur2kid::track::clip`): tracked corners,
//! recognition in a collection, losing and finding the photo again, bad settings. Needs the
//! shared data and the weights.

mod common;

use ur2kid::geometry::project;
use ur2kid::track::clip::{Clip, frame_number};
use ur2kid::track::{FrameReport, TrackConfig, TrackState, Tracker, corners};

const GRAF: &str = "homography/oxford-affine/graf/img1.png";

fn corner_error(report: &FrameReport, clip: &Clip, k: usize) -> f64 {
    let truth = clip.homography(k);
    let h = nalgebra::Matrix3::from_row_slice(&report.homography.expect("a homography"));
    let [w, h_] = clip.photo;
    corners(w, h_)
        .iter()
        .map(|&p| {
            let (a, b) = (project(&h, p), project(&truth, p));
            (a[0] - b[0]).hypot(a[1] - b[1])
        })
        .fold(0.0, f64::max)
}

/// The model, graf's photo, the clip's background, the 150-frame clip and a session.
struct Scene {
    model: ur2kid::Ur2kid,
    photo: image::RgbImage,
    background: image::RgbImage,
    clip: Clip,
    tracker: Tracker,
}

fn scene() -> Scene {
    let (photo, background) = (common::open(GRAF), common::open("pairs/dsc_0410.jpg"));
    let clip = Clip::new(&photo, &background, 150);
    let tracker = Tracker::new(TrackConfig::default()).unwrap();
    Scene { model: common::model(), photo, background, clip, tracker }
}

#[test]
fn tracks_the_photo_through_a_turn_of_90_degrees_and_a_zoom_of_2x() {
    let Scene { model, photo, clip, mut tracker, .. } = scene();
    let reference = pollster::block_on(model.extract_with(&photo, &Tracker::frame_config(&model, 384))).unwrap();
    tracker.set_reference(Some("graf".into()), reference).unwrap();
    // Every 5th frame of a 30 fps clip: a session at 6 frames a second.
    let (mut within, mut processed) = (0, 0);
    for k in (0..150).step_by(5) {
        let frame = clip.frame(k);
        assert_eq!(frame_number(frame.as_raw(), frame.width(), frame.height(), 3), k);
        let report = pollster::block_on(tracker.track(&model, &frame)).unwrap();
        let expected = if k == 0 { TrackState::Found } else { TrackState::Tracking };
        assert_eq!(report.state, expected, "frame {k}: {report:?}");
        let error = corner_error(&report, &clip, k);
        processed += 1;
        within += (error <= 5.0) as usize;
        if k == 75 {
            // Turned by 90° and twice the size of the first frame.
            assert!(error <= 5.0, "frame 75 (90°, 2x): corners {error:.1} px off");
        }
        assert!(report.inliers >= 50 && report.same_place, "frame {k}: {report:?}");
    }
    assert!(within * 10 >= processed * 9, "corners within 5 px on {within} of {processed} frames");
}

#[test]
fn loses_the_photo_when_it_leaves_and_finds_it_again() {
    let Scene { model, photo, background, clip, mut tracker } = scene();
    let nothing = pollster::block_on(tracker.track(&model, &clip.frame(0))).unwrap();
    assert_eq!(nothing.state, TrackState::NoReference);
    assert!(nothing.homography.is_none());
    let reference = pollster::block_on(model.extract_with(&photo, &Tracker::frame_config(&model, 384))).unwrap();
    tracker.set_reference(None, reference).unwrap();
    assert_eq!(pollster::block_on(tracker.track(&model, &clip.frame(10))).unwrap().state, TrackState::Found);
    let (empty, _) = ur2kid::image::warp::resize(&background, [640, 480]);
    let lost = pollster::block_on(tracker.track(&model, &empty)).unwrap();
    assert_eq!(lost.state, TrackState::Lost, "{lost:?}");
    assert!(lost.corners.is_none() && !lost.same_place);
    let again = pollster::block_on(tracker.track(&model, &clip.frame(40))).unwrap();
    assert_eq!(again.state, TrackState::Found);
    assert!(corner_error(&again, &clip, 40) <= 5.0, "{again:?}");
}

#[test]
fn recognises_the_photo_in_a_collection_of_50() {
    let Scene { model, photo, clip, mut tracker, .. } = scene();
    let config = Tracker::frame_config(&model, 384);
    let id = model.features_id(&config);
    let mut index = ur2kid::retrieval::Index::new();
    let mut paths: Vec<_> =
        std::fs::read_dir(common::data("retrieval/ukbench-56/images")).unwrap().map(|e| e.unwrap().path()).collect();
    paths.sort();
    for path in &paths[..49] {
        let f = pollster::block_on(model.extract_with(&ur2kid::image::open(path).unwrap(), &config)).unwrap();
        index.add(&path.file_name().unwrap().to_string_lossy(), &f.sparse, 0, &config, &id).unwrap();
    }
    let graf = pollster::block_on(model.extract_with(&photo, &config)).unwrap();
    let indexed = pollster::block_on(model.extract_with(&photo, &ur2kid::Config::default())).unwrap();
    index.add("graf", &indexed.sparse, 0, &ur2kid::Config::default(), &id).unwrap();
    assert_eq!(index.len(), 50);
    let now = ur2kid::timing::now_ms();
    assert!(tracker.wants_search(now));
    // The collection is searched by the global descriptor, which is not turned: a frame near
    // the clip's start (turned by 4°).
    let frame = clip.frame(10);
    let whole = pollster::block_on(model.extract_with(&frame, &tracker.find_config(&model))).unwrap();
    let shortlist = index.shortlist(&whole.sparse.global, 10, tracker.config().verify).unwrap();
    // The hits verified with their records (indexed at the session's size), graf with its own
    // photo's features, as a page gives them.
    let candidates: Vec<_> = shortlist
        .into_candidates()
        .into_iter()
        .map(|(hit, record)| match hit.id == "graf" {
            true => (hit.id, std::rc::Rc::new(graf.clone())),
            false => (hit.id, std::rc::Rc::new(ur2kid::Features::from(record))),
        })
        .collect();
    assert!(candidates.iter().any(|(id, _)| id == "graf"), "graf is among the hits verified");
    let report = pollster::block_on(tracker.search(&model, &frame, &whole, candidates)).unwrap();
    assert!(report.searched);
    assert_eq!((report.state, report.reference.as_deref()), (TrackState::Found, Some("graf")), "{report:?}");
    assert!(corner_error(&report, &clip, 10) <= 5.0, "{report:?}");
    assert!(!tracker.wants_search(ur2kid::timing::now_ms()));
    let next = pollster::block_on(tracker.track(&model, &clip.frame(15))).unwrap();
    assert_eq!(next.state, TrackState::Tracking);
    assert!(corner_error(&next, &clip, 15) <= 5.0, "{next:?}");
    // A search while tracking keeps tracking (the photo is not verified again over the whole frame).
    let frame = clip.frame(20);
    let whole = pollster::block_on(model.extract_with(&frame, &tracker.find_config(&model))).unwrap();
    let report = pollster::block_on(tracker.search(&model, &frame, &whole, Vec::new())).unwrap();
    assert_eq!(report.state, TrackState::Tracking, "{report:?}");
}

#[test]
fn refuses_bad_settings() {
    let bad = |c: TrackConfig| Tracker::new(c).err().map(|e| e.to_string()).unwrap_or_default();
    assert!(bad(TrackConfig { size: 10, ..Default::default() }).contains("`size` is 64 to 4096"));
    assert!(bad(TrackConfig { find_size: 100_000, ..Default::default() }).contains("`findSize`"));
    assert!(bad(TrackConfig { verify: 0, ..Default::default() }).contains("`verify`"));
    assert!(bad(TrackConfig { search_every_ms: f64::NAN, ..Default::default() }).contains("searchEvery"));
    let mut tracker = Tracker::new(TrackConfig::default()).unwrap();
    let empty = ur2kid::Features::default();
    assert!(tracker.set_reference(None, empty).unwrap_err().to_string().contains("no size"));
}
