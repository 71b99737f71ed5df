//! Real pairs from the shared data through the whole pipeline. Floors are below what was
//! measured (see README) so that they catch regressions, not noise.

mod common;

use nalgebra::Matrix3;
use ur2kid::geometry::{GeometryModel, project};
use ur2kid::matching::MatchConfig;
use ur2kid::{Features, VerifyConfig};

fn extract(model: &ur2kid::Ur2kid, rel: &str) -> Features {
    pollster::block_on(model.extract(&common::open(rel))).unwrap()
}

#[test]
fn graf_pair_matches_under_the_ground_truth_homography() {
    let model = common::model();
    let a = extract(&model, "homography/oxford-affine/graf/img1.png");
    let b = extract(&model, "homography/oxford-affine/graf/img2.png");
    assert_eq!((a.width, a.height), (800, 640));
    assert!(a.len() > 1000 && a.len() <= 2048, "{} keypoints", a.len());
    assert_eq!(a.descriptors.len(), a.len() * a.descriptor_dim);
    for kp in &a.keypoints {
        assert!(kp[0] >= -0.5 && kp[0] <= 799.5 && kp[1] >= -0.5 && kp[1] <= 639.5, "{kp:?}");
    }
    let text = std::fs::read_to_string(common::data("homography/oxford-affine/graf/H1to2p")).unwrap();
    let v: Vec<f64> = text.split_whitespace().map(|t| t.parse().unwrap()).collect();
    let h = Matrix3::from_row_slice(&v);
    let verify = VerifyConfig { model: GeometryModel::Homography, threshold_px: 3.0 };
    // Share of matches within t px of where the ground truth puts them.
    let within = |r: &ur2kid::MatchResult, t: f64| {
        r.matches
            .iter()
            .zip(&r.points1)
            .filter(|&(&[i, _], &q)| {
                let p = a.keypoints[i as usize];
                let m = project(&h, [p[0] as f64, p[1] as f64]);
                (m[0] - q[0] as f64).hypot(m[1] - q[1] as f64) <= t
            })
            .count() as f64
            / r.matches.len() as f64
    };
    let unrefined = MatchConfig { refine: None, ..Default::default() };
    let coarse = pollster::block_on(model.match_features(&a, &b, &unrefined, &verify)).unwrap();
    let r = pollster::block_on(model.match_features(&a, &b, &MatchConfig::default(), &verify)).unwrap();
    assert_eq!(r.points1.len(), r.matches.len());
    assert_eq!(r.matches, coarse.matches, "refinement moves points, it does not change matches");
    eprintln!("graf 1-2: MMA@3 {:.3} -> {:.3}, inliers {} -> {}", within(&coarse, 3.0), within(&r, 3.0), coarse.num_inliers, r.num_inliers);
    // Measured: MMA@3 0.22 -> 0.79, inliers 201 -> 685.
    assert!(within(&r, 3.0) > within(&coarse, 3.0) + 0.2, "refined {} vs {}", within(&r, 3.0), within(&coarse, 3.0));
    assert!(r.num_inliers > coarse.num_inliers, "{} vs {}", r.num_inliers, coarse.num_inliers);
    assert!(r.matches.len() > 400, "{} matches", r.matches.len());
    assert!(within(&r, 3.0) > 0.7, "MMA@3 {}", within(&r, 3.0));
    assert!(r.num_inliers > 550, "{} inliers", r.num_inliers);
    let est = Matrix3::from_row_slice(&r.model.expect("a homography"));
    let corner = project(&est, [799.0, 639.0]);
    let truth = project(&h, [799.0, 639.0]);
    assert!((corner[0] - truth[0]).hypot(corner[1] - truth[1]) < 10.0, "{corner:?} vs {truth:?}");
}

#[test]
fn landmark_pair_verifies_and_outscores_an_unrelated_photo() {
    let model = common::model();
    let a = extract(&model, "pairs/dsc_0410.jpg");
    let b = extract(&model, "pairs/dsc_0411.jpg");
    let other = extract(&model, "homography/oxford-affine/boat/img1.png");
    let r = pollster::block_on(model.match_features(&a, &b, &MatchConfig::default(), &VerifyConfig::default())).unwrap();
    eprintln!("landmark pair: {} inliers of {} matches", r.num_inliers, r.matches.len());
    assert!(r.num_inliers >= 300, "{} inliers of {} matches", r.num_inliers, r.matches.len());
    assert_eq!(r.inliers.len(), r.matches.len());
    let unrelated = pollster::block_on(model.match_features(&a, &other, &MatchConfig::default(), &VerifyConfig::default())).unwrap();
    assert!(r.num_inliers > 5 * unrelated.num_inliers, "{} vs {}", r.num_inliers, unrelated.num_inliers);
    assert!(r.retrieval_score > unrelated.retrieval_score, "{} vs {}", r.retrieval_score, unrelated.retrieval_score);
}

/// Boat 1-3: the camera turned 40° and zoomed out to 0.74, so unwarped patches no longer line
/// up; the guided pass maps them through the local affine map of the inliers.
#[test]
fn guided_refinement_fixes_a_rotated_and_zoomed_pair() {
    let model = common::model();
    let a = extract(&model, "homography/oxford-affine/boat/img1.png");
    let b = extract(&model, "homography/oxford-affine/boat/img3.png");
    let text = std::fs::read_to_string(common::data("homography/oxford-affine/boat/H1to3p")).unwrap();
    let v: Vec<f64> = text.split_whitespace().map(|t| t.parse().unwrap()).collect();
    let h = Matrix3::from_row_slice(&v);
    let verify = VerifyConfig { model: GeometryModel::Homography, threshold_px: 3.0 };
    let corner_error = |r: &ur2kid::MatchResult| {
        let est = Matrix3::from_row_slice(&r.model.expect("a homography"));
        let (w, hh) = (a.width as f64 - 1.0, a.height as f64 - 1.0);
        [[0.0, 0.0], [w, 0.0], [0.0, hh], [w, hh]]
            .iter()
            .map(|&c| {
                let (p, q) = (project(&est, c), project(&h, c));
                (p[0] - q[0]).hypot(p[1] - q[1])
            })
            .sum::<f64>()
            / 4.0
    };
    let mut plain = MatchConfig::default();
    plain.refine.as_mut().unwrap().guided = false;
    let unguided = pollster::block_on(model.match_features(&a, &b, &plain, &verify)).unwrap();
    let guided = pollster::block_on(model.match_features(&a, &b, &MatchConfig::default(), &verify)).unwrap();
    let (e0, e1) = (corner_error(&unguided), corner_error(&guided));
    eprintln!("boat 1-3: corner error {e0:.2} -> {e1:.2} px, inliers {} -> {}", unguided.num_inliers, guided.num_inliers);
    // Measured: 4.9 -> 1.1 px, 77 -> 174 inliers.
    assert_eq!(guided.matches, unguided.matches);
    assert!(e1 < 2.0 && e1 < e0 - 1.5, "corner error {e0} -> {e1}");
    assert!(2 * guided.num_inliers > 3 * unguided.num_inliers, "{} -> {}", unguided.num_inliers, guided.num_inliers);
}
