//! Real pairs from the shared data through the whole pipeline, with the default settings
//! (the trained heads). Floors are below what was measured (docs/benchmarks.md) so that they catch
//! regressions, not noise.

mod common;

use nalgebra::Matrix3;
use ur2kid::config::parse_value;
use ur2kid::metrics::{corner_error, reprojection_errors, share_within};
use ur2kid::{Features, MatchResult, Ur2kid};

fn extract(model: &Ur2kid, rel: &str) -> Features {
    pollster::block_on(model.extract(&common::open(rel))).unwrap()
}

fn homography(rel: &str) -> Matrix3<f64> {
    let text = std::fs::read_to_string(common::data(rel)).unwrap();
    let v: Vec<f64> = text.split_whitespace().map(|t| t.parse().unwrap()).collect();
    Matrix3::from_row_slice(&v)
}

fn errors(a: &Features, r: &MatchResult, h: &Matrix3<f64>) -> Vec<f64> {
    reprojection_errors(h, r.matches.iter().zip(&r.points1).map(|(&[i, _], &q)| (a.sparse.keypoints[i as usize], q)))
}

fn with(model: &Ur2kid, pairs: &[(&str, &str)]) -> ur2kid::Config {
    let mut config = model.config().clone();
    config.apply(pairs.iter().map(|(k, v)| (*k, parse_value(v)))).unwrap();
    config
}

#[test]
fn graf_pair_matches_under_the_ground_truth_homography() {
    let mut model = common::model();
    model.configure([("model", parse_value("homography"))]).unwrap();
    let a = extract(&model, "homography/oxford-affine/graf/img1.png");
    let b = extract(&model, "homography/oxford-affine/graf/img2.png");
    let s = &a.sparse;
    assert_eq!((s.width, s.height), (800, 640));
    assert!(s.len() > 1000 && s.len() <= 2048, "{} keypoints", s.len());
    assert_eq!(s.descriptors.len(), s.len() * s.descriptor_dim);
    for kp in &s.keypoints {
        assert!(kp[0] >= -0.5 && kp[0] <= 799.5 && kp[1] >= -0.5 && kp[1] <= 639.5, "{kp:?}");
    }
    let h = homography("homography/oxford-affine/graf/H1to2p");
    let coarse = pollster::block_on(model.match_with(&a, &b, &with(&model, &[("refine", "false")]))).unwrap();
    let r = pollster::block_on(model.match_features(&a, &b)).unwrap();
    assert_eq!(r.points1.len(), r.matches.len());
    assert_eq!(r.matches, coarse.matches, "refinement moves points, it does not change matches");
    let (m0, m1) = (share_within(&errors(&a, &coarse, &h), 3.0), share_within(&errors(&a, &r, &h), 3.0));
    eprintln!("graf 1-2: MMA@3 {m0:.3} -> {m1:.3}, inliers {} -> {}", coarse.num_inliers, r.num_inliers);
    // Measured (teacher): MMA@3 0.22 -> 0.79, inliers 201 -> 685.
    assert!(m1 > m0 + 0.2, "refined {m1} vs {m0}");
    assert!(r.num_inliers > coarse.num_inliers, "{} vs {}", r.num_inliers, coarse.num_inliers);
    assert!(r.matches.len() > 400, "{} matches", r.matches.len());
    assert!(m1 > 0.7, "MMA@3 {m1}");
    assert!(r.num_inliers > 550, "{} inliers", r.num_inliers);
    let est = Matrix3::from_row_slice(&r.model.expect("a homography"));
    assert!(corner_error(&est, &h, s.width, s.height) < 10.0);
    // Features without their dense maps match unrefined, as features read from a file do.
    let sparse = pollster::block_on(model.match_features(&Features::from(a.sparse.clone()), &b)).unwrap();
    assert_eq!(sparse.points1, coarse.points1);
}

#[test]
fn landmark_pair_verifies_and_outscores_an_unrelated_photo() {
    let model = common::model();
    let a = extract(&model, "pairs/dsc_0410.jpg");
    let b = extract(&model, "pairs/dsc_0411.jpg");
    let other = extract(&model, "homography/oxford-affine/boat/img1.png");
    let r = pollster::block_on(model.match_features(&a, &b)).unwrap();
    eprintln!(
        "landmark pair: {} inliers of {} matches, score {:.3}",
        r.num_inliers,
        r.matches.len(),
        r.retrieval_score
    );
    assert!(r.num_inliers >= 300, "{} inliers of {} matches", r.num_inliers, r.matches.len());
    assert_eq!(r.inliers.len(), r.matches.len());
    let unrelated = pollster::block_on(model.match_features(&a, &other)).unwrap();
    assert!(r.num_inliers > 5 * unrelated.num_inliers, "{} vs {}", r.num_inliers, unrelated.num_inliers);
    assert!(r.retrieval_score > unrelated.retrieval_score, "{} vs {}", r.retrieval_score, unrelated.retrieval_score);
    assert!(r.same_place && !unrelated.same_place);
}

/// Boat 1-3: the camera turned 40° and zoomed out to 0.74, so unwarped patches no longer line
/// up; the guided pass maps them through the local affine map of the inliers.
#[test]
fn guided_refinement_fixes_a_rotated_and_zoomed_pair() {
    let model = common::model();
    let a = extract(&model, "homography/oxford-affine/boat/img1.png");
    let b = extract(&model, "homography/oxford-affine/boat/img3.png");
    let h = homography("homography/oxford-affine/boat/H1to3p");
    let corner = |r: &MatchResult| {
        corner_error(&Matrix3::from_row_slice(&r.model.expect("a homography")), &h, a.sparse.width, a.sparse.height)
    };
    let unguided =
        pollster::block_on(model.match_with(&a, &b, &with(&model, &[("model", "homography"), ("guided", "false")])))
            .unwrap();
    let guided = pollster::block_on(model.match_with(&a, &b, &with(&model, &[("model", "homography")]))).unwrap();
    let (e0, e1) = (corner(&unguided), corner(&guided));
    eprintln!(
        "boat 1-3: corner error {e0:.2} -> {e1:.2} px, inliers {} -> {}",
        unguided.num_inliers, guided.num_inliers
    );
    // Measured (teacher): 4.9 -> 1.1 px, 77 -> 174 inliers.
    assert_eq!(guided.matches, unguided.matches);
    assert!(e1 < 2.0 && e1 < e0 - 1.5, "corner error {e0} -> {e1}");
    assert!(2 * guided.num_inliers > 3 * unguided.num_inliers, "{} -> {}", unguided.num_inliers, guided.num_inliers);
}

/// Day against night (sacre_coeur): mutual nearest neighbours verify a few dozen matches, enough
/// for the verdict; searched where that model puts them, the pair gets a hundred more. Two
/// unrelated photos are not judged the same place, so nothing is searched for them.
#[test]
fn a_verified_pair_gains_the_matches_its_model_leads_to() {
    let model = common::model();
    let (ia, ib, ic) = (
        common::open("pairs/sacre_coeur1.jpg"),
        common::open("pairs/sacre_coeur2.jpg"),
        common::open("pairs/dsc_0410.jpg"),
    );
    let [a, b, c] = [&ia, &ib, &ic].map(|img| pollster::block_on(model.extract(img)).unwrap());
    let matched = |other: &Features, img, densify: &str| {
        let config = with(&model, &[("densify", densify)]);
        pollster::block_on(model.match_pair(&a, Some(&ia), other, Some(img), &config, |_| Ok(()))).unwrap().result
    };
    let (plain, dense, unrelated) = (matched(&b, &ib, "false"), matched(&b, &ib, "true"), matched(&c, &ic, "true"));
    eprintln!(
        "sacre_coeur: {} inliers, densified {} ({} mutual); unrelated {}",
        plain.num_inliers, dense.num_inliers, dense.mutual_inliers, unrelated.num_inliers
    );
    // Measured: 44 -> 164 inliers (33 -> 127 with the paper's block weights); unrelated 23.
    assert_eq!(plain.num_inliers, plain.mutual_inliers);
    assert_eq!(dense.mutual_inliers, plain.num_inliers, "the evidence is counted before");
    assert!(plain.same_place && dense.same_place);
    assert!(dense.num_inliers >= 100 && dense.num_inliers >= 3 * plain.num_inliers, "{} inliers", dense.num_inliers);
    assert_eq!(dense.matches.len(), dense.points1.len());
    assert_eq!(dense.matches.len(), dense.inliers.len());
    assert_eq!(dense.inliers.iter().filter(|&&i| i).count(), dense.num_inliers);
    assert!(!unrelated.same_place && unrelated.num_inliers == unrelated.mutual_inliers);
    // Confident once densified, so `auto` tries no views (it tried 28 in 7 s before).
    let auto = with(&model, &[("views", "auto")]);
    let vm = pollster::block_on(model.match_pair(&a, Some(&ia), &b, Some(&ib), &auto, |_| Ok(()))).unwrap();
    assert_eq!((vm.views_tried, vm.result.num_inliers), (0, dense.num_inliers));
}

/// Where the truth is known (graf 1-3, planar, verified as a general scene by a fundamental
/// matrix, whose lines leave the position along them to the search): most matches found by the
/// search land within 3 px of the true homography's point.
#[test]
fn matches_searched_along_epipolar_lines_land_where_the_truth_puts_them() {
    let mut model = common::model();
    model.configure([("model", parse_value("fundamental"))]).unwrap();
    let (ia, ib) = (
        common::open("homography/oxford-affine/graf/img1.png"),
        common::open("homography/oxford-affine/graf/img3.png"),
    );
    let [a, b] = [&ia, &ib].map(|img| pollster::block_on(model.extract(img)).unwrap());
    let vm = pollster::block_on(model.match_pair(&a, Some(&ia), &b, Some(&ib), model.config(), |_| Ok(()))).unwrap();
    let r = &vm.result;
    let plain = pollster::block_on(model.match_features(&a, &b)).unwrap();
    let h = homography("homography/oxford-affine/graf/H1to3p");
    let e = errors(&a, r, &h);
    // The matches after the mutual ones that the first model left are the searched ones.
    let kept: std::collections::HashSet<[u32; 2]> = plain.matches.iter().copied().collect();
    let searched: Vec<f64> =
        (0..r.matches.len()).filter(|&k| r.inliers[k] && !kept.contains(&r.matches[k])).map(|k| e[k]).collect();
    let right = share_within(&searched, 3.0);
    eprintln!(
        "graf 1-3: {} -> {} inliers, {} searched, {right:.2} of them within 3 px",
        plain.num_inliers,
        r.num_inliers,
        searched.len()
    );
    assert!(searched.len() >= 50, "{} searched", searched.len());
    assert!(right >= 0.6, "{right:.2} within 3 px");
}

/// `b2Weight` 0 keeps only block B3 (stage 5) in the teacher descriptor: B2's entries are zero
/// and each descriptor is still unit length; the default weighs both.
#[test]
fn the_b2_weight_scales_the_teacher_blocks() {
    let model = common::model();
    let img = common::open("homography/oxford-affine/graf/img1.png");
    let only_b3 = pollster::block_on(model.extract_with(&img, &with(&model, &[("b2Weight", "0")]))).unwrap();
    let both = pollster::block_on(model.extract(&img)).unwrap();
    let b2 = only_b3.sparse.descriptor_dim - 112;
    assert_eq!(only_b3.sparse.keypoints, both.sparse.keypoints, "detection is the same");
    for i in 0..only_b3.sparse.len() {
        let (d, e) = (only_b3.sparse.descriptor(i), both.sparse.descriptor(i));
        assert!(d[..b2].iter().all(|&v| v == 0.0));
        assert!((d.iter().map(|v| v * v).sum::<f32>() - 1.0).abs() < 1e-4);
        assert!(e[..b2].iter().any(|&v| v != 0.0));
    }
}
