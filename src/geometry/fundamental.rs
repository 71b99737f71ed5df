use nalgebra::{DMatrix, Matrix3, Vector3};

use super::{Point, apply, normalising_transform, null_vector};

/// Normalised eight-point algorithm with the rank-2 constraint; `x2ᵀ F x1 = 0`.
pub fn fit_fundamental(src: &[Point], dst: &[Point]) -> Option<Matrix3<f64>> {
    fit_fundamental_weighted(src, dst, &vec![1.0; src.len()])
}

/// As [`fit_fundamental`], each correspondence's equation scaled by its weight.
pub fn fit_fundamental_weighted(src: &[Point], dst: &[Point], weights: &[f64]) -> Option<Matrix3<f64>> {
    if src.len() < 8 || src.len() != dst.len() || weights.len() != src.len() {
        return None;
    }
    let (ts, td) = (normalising_transform(src), normalising_transform(dst));
    let mut a = DMatrix::<f64>::zeros(src.len(), 9);
    for (i, (s, d)) in src.iter().zip(dst).enumerate() {
        let [x, y] = apply(&ts, *s);
        let [u, v] = apply(&td, *d);
        a.row_mut(i).copy_from_slice(&[u * x, u * y, u, v * x, v * y, v, x, y, 1.0].map(|e| e * weights[i]));
    }
    let f = Matrix3::from_row_slice(null_vector(a)?.as_slice());
    let svd = f.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut s = svd.singular_values;
    s[2] = 0.0;
    let f = u * Matrix3::from_diagonal(&s) * v_t;
    let f = td.transpose() * f * ts;
    let f = f / f.norm();
    f.iter().all(|v| v.is_finite()).then_some(f)
}

/// First-order geometric distance of a correspondence to the epipolar constraint, in pixels.
pub fn sampson_distance(f: &Matrix3<f64>, src: Point, dst: Point) -> f64 {
    let x1 = Vector3::new(src[0], src[1], 1.0);
    let x2 = Vector3::new(dst[0], dst[1], 1.0);
    let fx1 = f * x1;
    let ftx2 = f.transpose() * x2;
    let num = x2.dot(&fx1);
    let den = fx1[0].powi(2) + fx1[1].powi(2) + ftx2[0].powi(2) + ftx2[1].powi(2);
    if den < 1e-18 { f64::INFINITY } else { num.abs() / den.sqrt() }
}
