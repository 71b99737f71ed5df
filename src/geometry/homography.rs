use nalgebra::{DMatrix, Matrix3};

use super::{Point, apply, normalising_transform, null_vector};

/// Direct linear transform with Hartley normalisation; needs at least 4 correspondences.
/// Returns H with `dst ~ H src`, scaled so that H[2][2] = 1 where possible.
pub fn fit_homography(src: &[Point], dst: &[Point]) -> Option<Matrix3<f64>> {
    fit_homography_weighted(src, dst, &vec![1.0; src.len()])
}

/// As [`fit_homography`], each correspondence's equations scaled by its weight.
pub fn fit_homography_weighted(src: &[Point], dst: &[Point], weights: &[f64]) -> Option<Matrix3<f64>> {
    if src.len() < 4 || src.len() != dst.len() || weights.len() != src.len() {
        return None;
    }
    let (ts, td) = (normalising_transform(src), normalising_transform(dst));
    let mut a = DMatrix::<f64>::zeros(2 * src.len(), 9);
    for (i, (s, d)) in src.iter().zip(dst).enumerate() {
        let [x, y] = apply(&ts, *s);
        let [u, v] = apply(&td, *d);
        let (r, w) = (2 * i, weights[i]);
        a.row_mut(r).copy_from_slice(&[-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u].map(|e| e * w));
        a.row_mut(r + 1).copy_from_slice(&[0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v].map(|e| e * w));
    }
    let h = null_vector(a)?;
    let hn = Matrix3::from_row_slice(h.as_slice());
    let h = td.try_inverse()? * hn * ts;
    let scale = if h[(2, 2)].abs() > 1e-12 { h[(2, 2)] } else { h.norm() };
    let h = h / scale;
    h.iter().all(|v| v.is_finite()).then_some(h)
}

/// Maps a point through a homography.
pub fn project(h: &Matrix3<f64>, p: Point) -> Point {
    apply(h, p)
}

/// Distance in the destination image between `H src` and `dst` (infinite behind the camera).
pub fn transfer_error(h: &Matrix3<f64>, src: Point, dst: Point) -> f64 {
    let w = h[(2, 0)] * src[0] + h[(2, 1)] * src[1] + h[(2, 2)];
    if w.abs() < 1e-12 {
        return f64::INFINITY;
    }
    let [x, y] = apply(h, src);
    ((x - dst[0]).powi(2) + (y - dst[1]).powi(2)).sqrt()
}
