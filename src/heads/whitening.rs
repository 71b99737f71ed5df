//! Learned whitening of the pyramid's global descriptor, as in GeM retrieval practice: PCA
//! fitted on the descriptors of training photos; each descriptor is centred, projected on the
//! components and scaled by `(λ_k / λ_1)^(-β/2)`, then L2-normalised. β = 1 is full
//! whitening, β = 0 the rotation alone; partial whitening (β = 0.25) ranked best on every set
//! (docs/benchmarks.md, "Whitening the global descriptor").

use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor, TensorData};
use nalgebra::{DMatrix, SymmetricEigen};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// How a whitening was fitted (its shape: `dim` in and out).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WhiteningConfig {
    pub dim: usize,
    pub beta: f64,
    /// Training photos it was fitted on.
    pub photos: usize,
}

#[derive(Module, Debug)]
pub struct Whitening {
    pub mean: Param<Tensor<1>>,
    /// `[dim, dim]`: a column per component, its scale folded in.
    pub projection: Param<Tensor<2>>,
}

impl Whitening {
    /// Zeros of the shape `config` says, for a file's tensors to be loaded into.
    pub fn zeros(config: &WhiteningConfig, device: &Device) -> Self {
        let d = config.dim;
        Self {
            mean: Param::from_tensor(Tensor::zeros([d], device)),
            projection: Param::from_tensor(Tensor::zeros([d, d], device)),
        }
    }

    /// Fitted on `globals` (descriptors of training photos, at unit length) with `beta`.
    pub fn fit(globals: &[Vec<f32>], beta: f64, device: &Device) -> Result<(Self, WhiteningConfig)> {
        let d = globals.first().map_or(0, Vec::len);
        if globals.len() <= d || d == 0 || globals.iter().any(|g| g.len() != d) {
            return Err(Error::InvalidArgument(format!(
                "whitening {d}-d descriptors needs more photos than dimensions, of one size ({} given)",
                globals.len()
            )));
        }
        if !(0.0..=1.0).contains(&beta) {
            return Err(Error::InvalidArgument(format!("whitening: beta {beta} is not in 0..=1")));
        }
        let n = globals.len() as f64;
        let mean: Vec<f64> = (0..d).map(|k| globals.iter().map(|g| g[k] as f64).sum::<f64>() / n).collect();
        let centred = DMatrix::from_fn(globals.len(), d, |i, k| globals[i][k] as f64 - mean[k]);
        let cov = centred.transpose() * &centred / (n - 1.0);
        let eig = SymmetricEigen::new(cov);
        let mut order: Vec<usize> = (0..d).collect();
        order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
        let top = eig.eigenvalues[order[0]].max(1e-12);
        // Row-major [d, d]: input k, output c.
        let mut projection = vec![0f32; d * d];
        for (c, &j) in order.iter().enumerate() {
            let scale = (eig.eigenvalues[j].max(1e-12) / top).powf(-beta / 2.0);
            for k in 0..d {
                projection[k * d + c] = (eig.eigenvectors[(k, j)] * scale) as f32;
            }
        }
        let mean: Vec<f32> = mean.into_iter().map(|v| v as f32).collect();
        let whitening = Self {
            mean: Param::from_tensor(Tensor::from_data(TensorData::new(mean, [d]), device)),
            projection: Param::from_tensor(Tensor::from_data(TensorData::new(projection, [d, d]), device)),
        };
        Ok((whitening, WhiteningConfig { dim: d, beta, photos: globals.len() }))
    }

    /// `[n, dim]` descriptors whitened, at unit length.
    pub fn apply(&self, globals: Tensor<2>) -> Tensor<2> {
        let x = (globals - self.mean.val().unsqueeze_dim(0)).matmul(self.projection.val());
        crate::features::l2_normalize(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Correlated 8-d vectors: one strong direction, the rest weaker.
    fn sample(n: usize) -> Vec<Vec<f32>> {
        let mut rng = crate::rng::Rng(3);
        (0..n)
            .map(|_| {
                let a = rng.unit() - 0.5;
                (0..8).map(|k| a * 4.0 / (k + 1) as f32 + 0.3 * (rng.unit() - 0.5) + 0.1).collect()
            })
            .collect()
    }

    fn covariance(rows: &[Vec<f32>]) -> DMatrix<f64> {
        let (n, d) = (rows.len() as f64, rows[0].len());
        let mean: Vec<f64> = (0..d).map(|k| rows.iter().map(|r| r[k] as f64).sum::<f64>() / n).collect();
        DMatrix::from_fn(d, d, |a, b| {
            rows.iter().map(|r| (r[a] as f64 - mean[a]) * (r[b] as f64 - mean[b])).sum::<f64>() / n
        })
    }

    #[test]
    fn full_whitening_decorrelates_and_equalises_and_the_rotation_keeps_angles() {
        let device = Device::flex();
        let rows = sample(400);
        let (full, config) = Whitening::fit(&rows, 1.0, &device).unwrap();
        assert_eq!((config.dim, config.photos), (8, 400));
        // Without the final normalisation: x P, its covariance a multiple of the identity.
        let x = Tensor::<2>::from_data(TensorData::new(rows.concat(), [400, 8]), &device);
        let projected = (x.clone() - full.mean.val().unsqueeze_dim(0)).matmul(full.projection.val());
        let out: Vec<f32> = projected.into_data().try_to_vec::<f32>().unwrap();
        let cov = covariance(&out.chunks(8).map(<[f32]>::to_vec).collect::<Vec<_>>());
        let top = cov[(0, 0)];
        for a in 0..8 {
            for b in 0..8 {
                let want = if a == b { top } else { 0.0 };
                assert!((cov[(a, b)] - want).abs() < 0.02 * top, "{a},{b}: {} against {want}", cov[(a, b)]);
            }
        }
        // β = 0 rotates the centred vectors: their angles stay.
        let (rotation, _) = Whitening::fit(&rows, 0.0, &device).unwrap();
        let out: Vec<f32> = rotation.apply(x).into_data().try_to_vec::<f32>().unwrap();
        let mean: Vec<f32> = rotation.mean.val().into_data().try_to_vec::<f32>().unwrap();
        let centred = |r: &[f32]| r.iter().zip(&mean).map(|(v, m)| v - m).collect::<Vec<f32>>();
        let norm = |a: &[f32]| a.iter().map(|v| v * v).sum::<f32>().sqrt();
        let cos = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>() / (norm(a) * norm(b));
        let (a, b) = (centred(&rows[0]), centred(&rows[1]));
        assert!((cos(&a, &b) - cos(&out[..8], &out[8..16])).abs() < 1e-4);
        assert!(Whitening::fit(&rows[..8], 0.5, &device).is_err(), "no more photos than dimensions");
        assert!(Whitening::fit(&rows, 1.5, &device).is_err());
    }
}
