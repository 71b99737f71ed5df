//! Descriptor matching: mutual nearest neighbours on the backend's similarity matrix.

use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::features::refine::RefineConfig;
use crate::readback;

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MatchConfig {
    /// Lowe's ratio on descriptor distances (best / second best); `None` keeps every mutual match.
    pub ratio: Option<f32>,
    /// Match-time refinement of the points in B on the dense maps; `None` keeps keypoints.
    pub refine: Option<RefineConfig>,
}

impl Default for MatchConfig {
    fn default() -> Self {
        Self { ratio: None, refine: Some(RefineConfig::default()) }
    }
}

/// Index pairs `(i in A, j in B)` of mutual nearest neighbours and their cosine similarity.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Correspondences {
    pub pairs: Vec<[u32; 2]>,
    pub similarity: Vec<f32>,
}

/// `a` is `na x dim`, `b` is `nb x dim`, both rows L2-normalised.
pub async fn mutual_nearest(
    a: &[f32],
    b: &[f32],
    dim: usize,
    config: &MatchConfig,
    device: &Device,
) -> Result<Correspondences> {
    let (na, nb) = (a.len() / dim.max(1), b.len() / dim.max(1));
    if na == 0 || nb == 0 {
        return Ok(Correspondences::default());
    }
    let ta = Tensor::<2>::from_data(TensorData::new(a.to_vec(), [na, dim]), device);
    let tb = Tensor::<2>::from_data(TensorData::new(b.to_vec(), [nb, dim]), device);
    let sim = ta.matmul(tb.transpose());
    let (best, best_j) = sim.clone().max_dim_with_indices(1);
    let best_i = sim.clone().argmax(0);
    let second = match config.ratio {
        Some(_) if nb > 1 => {
            let is_best = sim.clone().equal(best.clone().expand([na, nb]));
            Some(readback::floats(sim.mask_fill(is_best, -2.0).max_dim(1)).await?)
        }
        _ => None,
    };
    let best = readback::floats(best).await?;
    let best_j = readback::ints(best_j).await?;
    let best_i = readback::ints(best_i).await?;
    let mut out = Correspondences::default();
    for (i, (&j, &s)) in best_j.iter().zip(&best).enumerate() {
        if best_i[j as usize] as usize != i {
            continue;
        }
        if let (Some(ratio), Some(second)) = (config.ratio, &second) {
            let d1 = (2.0 - 2.0 * s).max(0.0).sqrt();
            let d2 = (2.0 - 2.0 * second[i]).max(0.0).sqrt();
            if d1 >= ratio * d2 {
                continue;
            }
        }
        out.pairs.push([i as u32, j as u32]);
        out.similarity.push(s);
    }
    Ok(out)
}
