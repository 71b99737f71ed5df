//! RANSAC homography and fundamental matrix on synthetic correspondences with outliers.

use nalgebra::{Matrix3, Vector3};
use ur2kid::geometry::{GeometryModel, Ransac, fit_homography, project, sampson_distance};

struct Lcg(u64);
impl Lcg {
    fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// `n` correspondences from `make(i, rng)`: a point and its match for an inlier, `None` for an
/// outlier (then matched with a random point of a 640x480 image); and which are inliers.
fn correspondences(
    n: usize,
    mut rng: Lcg,
    mut make: impl FnMut(usize, &mut Lcg) -> ([f64; 2], Option<[f64; 2]>),
) -> (Vec<[f64; 2]>, Vec<[f64; 2]>, Vec<bool>) {
    let (mut src, mut dst, mut truth) = (vec![], vec![], vec![]);
    for i in 0..n {
        let (p, matched) = make(i, &mut rng);
        truth.push(matched.is_some());
        dst.push(matched.unwrap_or_else(|| [rng.uniform() * 640.0, rng.uniform() * 480.0]));
        src.push(p);
    }
    (src, dst, truth)
}

fn h_true() -> Matrix3<f64> {
    Matrix3::new(0.9, 0.25, 30.0, -0.15, 1.05, 12.0, 2e-4, -1e-4, 1.0)
}

#[test]
fn dlt_recovers_an_exact_homography() {
    let h = h_true();
    let src: Vec<[f64; 2]> = [[0.0, 0.0], [640.0, 0.0], [0.0, 480.0], [640.0, 480.0], [320.0, 100.0]].into();
    let dst: Vec<[f64; 2]> = src.iter().map(|&p| project(&h, p)).collect();
    let est = fit_homography(&src, &dst).expect("fit");
    assert!((est - h).abs().max() < 1e-6, "{est}");
    assert!(fit_homography(&src[..3], &dst[..3]).is_none(), "3 points do not fix a homography");
}

#[test]
fn ransac_homography_rejects_outliers() {
    let h = h_true();
    // 250 noisy inliers among 420 correspondences: 40% outliers.
    let (src, dst, truth) = correspondences(420, Lcg(7), |i, rng| {
        let p = [rng.uniform() * 640.0, rng.uniform() * 480.0];
        let m = project(&h, p);
        (p, (i < 250).then(|| [m[0] + (rng.uniform() - 0.5), m[1] + (rng.uniform() - 0.5)]))
    });
    let r = Ransac::new(GeometryModel::Homography, 3.0).fit(&src, &dst).expect("a model");
    let agree = r.inliers.iter().zip(&truth).filter(|(a, b)| a == b).count();
    assert!(agree as f64 >= 0.97 * truth.len() as f64, "{agree} of {} labelled right", truth.len());
    let corner = project(&r.model, [640.0, 480.0]);
    let expect = project(&h, [640.0, 480.0]);
    assert!((corner[0] - expect[0]).hypot(corner[1] - expect[1]) < 2.0, "{corner:?} vs {expect:?}");
}

#[test]
fn ransac_fundamental_on_a_3d_scene() {
    // Two cameras looking at a random 3-D point cloud; 30% of the matches are random.
    let k = Matrix3::new(500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0);
    let (a, t) = (0.2f64, Vector3::new(-1.0, 0.1, 0.2));
    let r = Matrix3::new(a.cos(), 0.0, a.sin(), 0.0, 1.0, 0.0, -a.sin(), 0.0, a.cos());
    let (src, dst, truth) = correspondences(400, Lcg(11), |i, rng| {
        let x = Vector3::new(rng.uniform() * 4.0 - 2.0, rng.uniform() * 3.0 - 1.5, 4.0 + rng.uniform() * 4.0);
        let p1 = k * x;
        let p2 = k * (r * x + t);
        let q = (i % 10 >= 3)
            .then(|| [p2[0] / p2[2] + 0.3 * (rng.uniform() - 0.5), p2[1] / p2[2] + 0.3 * (rng.uniform() - 0.5)]);
        ([p1[0] / p1[2], p1[1] / p1[2]], q)
    });
    let res = Ransac::new(GeometryModel::Fundamental, 1.0).fit(&src, &dst).expect("a model");
    let found_inliers = res.inliers.iter().zip(&truth).filter(|(a, b)| **a && **b).count();
    let false_inliers = res.inliers.iter().zip(&truth).filter(|(a, b)| **a && !**b).count();
    assert!(found_inliers >= 270, "found {found_inliers} of 280 inliers");
    // Random points lie near some epipolar line by chance; a few may pass.
    assert!(false_inliers <= 12, "{false_inliers} outliers accepted");
    for (i, &inl) in truth.iter().enumerate().filter(|(_, t)| **t) {
        assert!(sampson_distance(&res.model, src[i], dst[i]) < 1.0 || !inl);
    }
    assert!(Ransac::new(GeometryModel::Fundamental, 1.0).fit(&src[..7], &dst[..7]).is_none());
}
