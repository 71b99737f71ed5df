//! Matching under synthesised views of the second photo: turned and slanted copies of an
//! Oxford photo match once a view undoes the change, with the model carried back to the
//! copy's own pixels; an easy pair costs no view.

mod common;

use nalgebra::Matrix3;
use ur2kid::config::CONFIDENT_INLIERS;
use ur2kid::config::View;
use ur2kid::config::{ViewMode, parse_value};
use ur2kid::geometry::Affine;
use ur2kid::image::warp::{resize, warp_affine};
use ur2kid::metrics::corner_error;
use ur2kid::views::{ViewMatch, ViewProgress};
use ur2kid::{Config, Features, Ur2kid};

fn setup() -> (Ur2kid, Config) {
    let mut model = common::model();
    model.configure([("model", parse_value("homography"))]).unwrap();
    let config = model.config().clone();
    (model, config)
}

fn extract(model: &Ur2kid, img: &image::RgbImage) -> Features {
    pollster::block_on(model.extract(img)).unwrap()
}

fn homography(rel: &str) -> Matrix3<f64> {
    let text = std::fs::read_to_string(common::data(rel)).unwrap();
    Matrix3::from_row_slice(&text.split_whitespace().map(|t| t.parse().unwrap()).collect::<Vec<f64>>())
}

/// Also checks what the match reported as it went: each view tried announced once, in order,
/// with the best match so far.
fn match_views(
    model: &Ur2kid,
    (a, a_image): (&Features, Option<&image::RgbImage>),
    b: &image::RgbImage,
    config: &Config,
    views: ViewMode,
) -> ViewMatch {
    let fb = extract(model, b);
    let mut reports: Vec<ViewProgress> = Vec::new();
    // No time budget: what is tried must not depend on the machine's speed.
    let config = Config { views, views_budget: 0.0, ..config.clone() };
    let vm = pollster::block_on(model.match_pair(a, a_image, &fb, Some(b), &config, |p| {
        reports.push(p.clone());
        Ok(())
    }))
    .unwrap();
    assert_eq!(reports.len(), vm.views_tried);
    for (k, p) in reports.iter().enumerate() {
        assert_eq!(p.index, k + 1);
        assert!(p.planned >= p.index && p.elapsed_ms >= 0.0, "{p:?}");
        assert!(p.best_inliers <= vm.result.num_inliers, "{p:?}");
        assert!(k == 0 || p.best_inliers >= reports[k - 1].best_inliers, "{reports:?}");
    }
    // `thorough` without a budget tries the whole schedule, so its last report knows its length.
    if views == ViewMode::Thorough {
        assert_eq!(reports.last().map(|p| p.planned), Some(vm.views_tried), "{reports:?}");
    }
    if let Some(won) = vm.view {
        assert!(reports.iter().any(|p| p.view == Some(won)), "{won:?} won unannounced: {reports:?}");
    }
    if vm.aligned {
        assert!(reports.iter().any(|p| p.aligning && p.view == vm.view), "aligned unannounced: {reports:?}");
    }
    vm
}

/// How far the model's A corners land from where `truth` puts them, in B's pixels.
fn model_error(vm: &ViewMatch, truth: &Matrix3<f64>, width: u32, height: u32) -> f64 {
    vm.result.model.map_or(f64::INFINITY, |m| corner_error(&Matrix3::from_row_slice(&m), truth, width, height))
}

#[test]
fn an_easy_pair_tries_no_view() {
    let (model, config) = setup();
    let img = common::open("homography/oxford-affine/graf/img1.png");
    let a = extract(&model, &img);
    let b = common::open("homography/oxford-affine/graf/img2.png");
    let vm = match_views(&model, (&a, Some(&img)), &b, &config, ViewMode::Auto);
    assert!(vm.result.num_inliers >= CONFIDENT_INLIERS, "{} inliers", vm.result.num_inliers);
    assert_eq!((vm.views_tried, vm.view), (0, None));
}

#[test]
fn turned_copies_match_like_the_photo_itself() {
    let (model, config) = setup();
    let img = common::open("homography/oxford-affine/graf/img1.png");
    let a = extract(&model, &img);
    let b = common::open("homography/oxford-affine/graf/img2.png");
    let h = homography("homography/oxford-affine/graf/H1to2p");
    let upright = match_views(&model, (&a, Some(&img)), &b, &config, ViewMode::Fast).result.num_inliers;
    for degrees in [90.0, 180.0] {
        let (turned, to_turned) = warp_affine(&b, &Affine::rotation(degrees)).unwrap();
        let fast = match_views(&model, (&a, Some(&img)), &turned, &config, ViewMode::Fast);
        let auto = match_views(&model, (&a, Some(&img)), &turned, &config, ViewMode::Auto);
        let n = auto.result.num_inliers;
        eprintln!(
            "graf 1-2 turned {degrees}°: fast {} inliers, auto {n} ({:?} after {} views, {:.0} ms); upright {upright}",
            fast.result.num_inliers, auto.view, auto.views_tried, auto.views_ms
        );
        // Turned, the photos as they are verify a fraction of it (90°: 9 inliers, 180°: 55 of 781).
        assert!(4 * fast.result.num_inliers < upright, "{degrees}°: fast found {}", fast.result.num_inliers);
        // The turn that undoes it, or one that leaves B turned 180° but finds the pair, which is
        // then aligned by its match.
        assert!(auto.view == Some(View::Rotate { degrees: 360.0 - degrees }) || auto.aligned, "{:?}", auto.view);
        assert!(2 * n >= upright, "{degrees}°: {n} inliers against {upright} upright");
        // A schedule of one view: that one, then the alignment its confident match allows.
        let only = Config { views_schedule: Some(vec![View::Rotate { degrees: 360.0 - degrees }]), ..config.clone() };
        let one = match_views(&model, (&a, Some(&img)), &turned, &only, ViewMode::Thorough);
        // (At 180° the photos as they are may already be confident: then they are aligned first.)
        let view = Some(View::Rotate { degrees: 360.0 - degrees });
        assert!(one.views_tried <= 2 && (one.view == view || one.aligned), "{:?} after {}", one.view, one.views_tried);
        assert!(2 * one.result.num_inliers >= upright, "{degrees}°: {} inliers", one.result.num_inliers);
        // The model is in the turned copy's pixels: the truth is the turn after H.
        let err = model_error(&auto, &(to_turned.matrix() * h), 800, 640);
        assert!(err < 10.0, "{degrees}°: corners {err:.1} px off");
        assert!(
            auto.b
                .keypoints
                .iter()
                .all(|p| p[0] >= 0.0 && p[1] >= 0.0 && p[0] < turned.width() as f32 && p[1] < turned.height() as f32)
        );
    }
}

#[test]
fn a_turned_copy_that_verifies_anyway_is_turned_back() {
    // The photo against itself turned 180°: enough inliers to be confident as it is, but
    // imprecise ones; their affine fit says B is turned, so `auto` tries once more with the
    // pair aligned by that fit.
    let (model, config) = setup();
    let img = common::open("homography/oxford-affine/graf/img1.png");
    let a = extract(&model, &img);
    let (turned, to_turned) = warp_affine(&img, &Affine::rotation(180.0)).unwrap();
    let fast = match_views(&model, (&a, Some(&img)), &turned, &config, ViewMode::Fast);
    let auto = match_views(&model, (&a, Some(&img)), &turned, &config, ViewMode::Auto);
    let truth = to_turned.matrix();
    let (fast_error, error) = (model_error(&fast, &truth, 800, 640), model_error(&auto, &truth, 800, 640));
    eprintln!(
        "graf 1 turned 180°: fast {} inliers, corners {fast_error:.1} px off; auto {} ({:?}, {} views), {error:.1} px",
        fast.result.num_inliers, auto.result.num_inliers, auto.view, auto.views_tried
    );
    assert!(fast.result.num_inliers >= CONFIDENT_INLIERS, "fast found {}", fast.result.num_inliers);
    assert_eq!((auto.view, auto.aligned, auto.views_tried), (None, true, 1));
    assert!(auto.result.num_inliers >= 5 * fast.result.num_inliers, "auto found {}", auto.result.num_inliers);
    assert!(error < 1.0 && error < fast_error, "corners {error:.1} px off, fast {fast_error:.1}");
}

#[test]
fn a_close_up_is_aligned_with_the_photo_it_enlarges() {
    // The middle third of the photo enlarged 3x: B shrunk 2x finds it, but with corners 1-5 px
    // off; A warped onto B by that match keeps B's detail and A's.
    let (model, config) = setup();
    let img = common::open("homography/oxford-affine/boat/img1.png");
    let a = extract(&model, &img);
    let (w, h) = img.dimensions();
    let (x0, y0) = (w / 3, h / 3);
    let crop = image::imageops::crop_imm(&img, x0, y0, w / 3, h / 3).to_image();
    let (close_up, enlarge) = resize(&crop, [w, h]);
    let truth = Affine::translation(-(x0 as f64), -(y0 as f64)).then(&enlarge).matrix();
    let fast = match_views(&model, (&a, Some(&img)), &close_up, &config, ViewMode::Fast);
    let auto = match_views(&model, (&a, Some(&img)), &close_up, &config, ViewMode::Auto);
    let error = model_error(&auto, &truth, w, h);
    eprintln!(
        "boat 1, a third enlarged 3x: fast {} inliers; auto {} ({}, {} views), corners {error:.1} px",
        fast.result.num_inliers,
        auto.result.num_inliers,
        ur2kid::views::try_name(auto.view.as_ref(), auto.aligned),
        auto.views_tried
    );
    assert!(fast.result.num_inliers < CONFIDENT_INLIERS, "fast found {}", fast.result.num_inliers);
    assert!(
        auto.aligned && auto.result.num_inliers >= 10 * CONFIDENT_INLIERS,
        "auto found {}",
        auto.result.num_inliers
    );
    assert!(error < 3.0, "corners {error:.1} px off");
}

#[test]
fn a_slanted_copy_needs_the_thorough_schedule() {
    // At half size: the whole schedule costs about 20 extractions.
    let (mut model, _) = setup();
    model.configure([("maxSize", parse_value("400"))]).unwrap();
    let config = model.config().clone();
    let img = image::imageops::resize(
        &common::open("homography/oxford-affine/graf/img1.png"),
        400,
        320,
        image::imageops::FilterType::Triangle,
    );
    let a = extract(&model, &img);
    // The photo seen at a slant that compresses it 4 times along the diagonal: tilt t = 4.
    let squeeze = Affine::rotation(-45.0).then(&Affine::scale(0.25, 1.0)).then(&Affine::rotation(45.0));
    let (slanted, to_slanted) = warp_affine(&img, &squeeze).unwrap();
    let fast = match_views(&model, (&a, Some(&img)), &slanted, &config, ViewMode::Fast);
    let thorough = match_views(&model, (&a, Some(&img)), &slanted, &config, ViewMode::Thorough);
    let n = thorough.result.num_inliers;
    eprintln!(
        "graf 1 slanted t = 4: fast {} inliers, thorough {n} ({:?}, {} views, {:.0} ms)",
        fast.result.num_inliers, thorough.view, thorough.views_tried, thorough.views_ms
    );
    let truth = to_slanted.matrix();
    let (fast_error, error) = (model_error(&fast, &truth, 400, 320), model_error(&thorough, &truth, 400, 320));
    eprintln!("corners: fast {fast_error:.1} px off, thorough {error:.1}");
    assert!(fast.result.num_inliers < CONFIDENT_INLIERS, "fast found {}", fast.result.num_inliers);
    assert!(n >= CONFIDENT_INLIERS && n >= 3 * fast.result.num_inliers, "thorough found {n}");
    // A tilt along the slant: t = 4, or t = 2 whose match then aligns the pair.
    assert!(matches!(thorough.view, Some(View::Tilt { degrees: 45.0, .. })), "{:?}", thorough.view);
    assert!(error < 5.0, "corners {error:.1} px off");
}

#[test]
fn thorough_finds_a_full_size_slant_in_its_coarse_pass() {
    // At full size `thorough` runs the schedule at half the input first, then the best views
    // at full size: the slant is found there and verified as precisely as a single view would.
    let (model, config) = setup();
    let img = common::open("homography/oxford-affine/boat/img1.png");
    let a = extract(&model, &img);
    let squeeze = Affine::rotation(-45.0).then(&Affine::scale(0.25, 1.0)).then(&Affine::rotation(45.0));
    let (slanted, to_slanted) = warp_affine(&img, &squeeze).unwrap();
    let fast = match_views(&model, (&a, Some(&img)), &slanted, &config, ViewMode::Fast);
    let thorough = match_views(&model, (&a, Some(&img)), &slanted, &config, ViewMode::Thorough);
    let truth = to_slanted.matrix();
    let error = model_error(&thorough, &truth, img.width(), img.height());
    eprintln!(
        "boat 1 slanted t = 4: fast {} inliers; thorough {} ({:?}, {} views, {:.0} ms), corners {error:.1} px",
        fast.result.num_inliers, thorough.result.num_inliers, thorough.view, thorough.views_tried, thorough.views_ms
    );
    assert!(fast.result.num_inliers < CONFIDENT_INLIERS, "fast found {}", fast.result.num_inliers);
    assert!(thorough.result.num_inliers >= 5 * CONFIDENT_INLIERS, "thorough found {}", thorough.result.num_inliers);
    assert!(matches!(thorough.view, Some(View::Tilt { t: 4.0, .. })), "{:?}", thorough.view);
    assert!(error < 3.0, "corners {error:.1} px off");
    // The whole schedule at the coarse size with its zoomed turns (10 at most), then at most
    // two views, one that undoes and the alignments of those that win.
    let schedule = ur2kid::views::schedule().len();
    assert!((schedule..=schedule + 16).contains(&thorough.views_tried), "{} views", thorough.views_tried);
    // A's keypoints of a view made of A are in A's own pixels.
    assert!(
        thorough
            .a
            .keypoints
            .iter()
            .all(|p| p[0] >= 0.0 && p[1] >= 0.0 && p[0] < img.width() as f32 && p[1] < img.height() as f32)
    );
}

#[test]
fn a_report_that_fails_stops_the_match() {
    let (model, config) = setup();
    let img = common::open("homography/oxford-affine/graf/img1.png");
    let a = extract(&model, &img);
    let (b, _) = warp_affine(&common::open("homography/oxford-affine/graf/img2.png"), &Affine::rotation(90.0)).unwrap();
    let fb = extract(&model, &b);
    let config = Config { views: ViewMode::Auto, views_budget: 0.0, ..config };
    let mut seen = 0;
    let stopped = pollster::block_on(model.match_pair(&a, Some(&img), &fb, Some(&b), &config, |_| {
        seen += 1;
        Err(ur2kid::Error::Stopped("enough".into()))
    }));
    assert!(matches!(stopped, Err(ur2kid::Error::Stopped(ref why)) if why == "enough"), "{stopped:?}");
    assert_eq!(seen, 1);
}
