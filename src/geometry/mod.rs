//! Two-view geometry: models fitted to point correspondences, kept apart from learning.

mod affine;
mod fundamental;
mod homography;
mod ransac;
mod view;

pub use affine::{LOCAL_AFFINE_NEIGHBOURS, Linear2, local_affine, local_affine_at};
pub use fundamental::{fit_fundamental, fit_fundamental_weighted, sampson_distance};
pub use homography::{fit_homography, fit_homography_weighted, project, transfer_error};
pub use ransac::{GeometryModel, Ransac, RansacResult};
pub use view::{Affine, model_in_original};

/// A 2-D point in pixels (x right, y down, origin at the centre of the top-left pixel).
pub type Point = [f64; 2];

/// Hartley normalisation: translate to the centroid and scale to mean distance sqrt(2).
pub(crate) fn normalising_transform(points: &[Point]) -> nalgebra::Matrix3<f64> {
    let n = points.len().max(1) as f64;
    let (cx, cy) = points.iter().fold((0.0, 0.0), |(x, y), p| (x + p[0], y + p[1]));
    let (cx, cy) = (cx / n, cy / n);
    let mean_dist = points.iter().map(|p| ((p[0] - cx).powi(2) + (p[1] - cy).powi(2)).sqrt()).sum::<f64>() / n;
    let s = if mean_dist > 1e-12 { std::f64::consts::SQRT_2 / mean_dist } else { 1.0 };
    nalgebra::Matrix3::new(s, 0.0, -s * cx, 0.0, s, -s * cy, 0.0, 0.0, 1.0)
}

pub(crate) fn apply(t: &nalgebra::Matrix3<f64>, p: Point) -> Point {
    let w = t[(2, 0)] * p[0] + t[(2, 1)] * p[1] + t[(2, 2)];
    [(t[(0, 0)] * p[0] + t[(0, 1)] * p[1] + t[(0, 2)]) / w, (t[(1, 0)] * p[0] + t[(1, 1)] * p[1] + t[(1, 2)]) / w]
}

/// The right singular vector of the smallest singular value (the least-squares null vector).
pub(crate) fn null_vector(a: nalgebra::DMatrix<f64>) -> Option<nalgebra::DVector<f64>> {
    // SVD of AᵀA (9x9) keeps the decomposition small whatever the number of rows.
    let ata = a.transpose() * &a;
    let eig = nalgebra::SymmetricEigen::try_new(ata, 1e-14, 200)?;
    let (idx, _) = eig.eigenvalues.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1))?;
    Some(eig.eigenvectors.column(idx).into_owned())
}
