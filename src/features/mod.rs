//! Local and global features from backbone stage outputs.

pub mod detect;
pub mod global;
pub mod local;
pub mod refine;

pub use detect::{Detection, DetectorConfig, GridKeypoint};

use burn::tensor::Tensor;
use rayon::prelude::*;

use crate::backend::on_cpu;
use crate::error::Result;
use crate::readback;

const MIN_NORM: f32 = 1e-12;

/// Unit length along dim 1 (the channels of [N,C,...] tensors).
pub fn l2_normalize<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let norm = x.clone().powf_scalar(2.0).sum_dim(1).sqrt().clamp_min(MIN_NORM);
    x / norm
}

/// Blocks of one map (`[1, c_i, h, w]`) read back as one map with its channels last
/// (`h x w x sum c_i`), each block's part of a cell of unit length (a block alone: L2
/// normalised). On the CPU one parallel pass in Rust: burn-ndarray runs the normalisation's
/// elementwise ops and the transposing copy on one thread, 90 ms a photo in wasm; on a GPU,
/// tensor ops, and only the result crosses.
pub async fn unit_channels_last(blocks: Vec<Tensor<4>>) -> Result<Vec<f32>> {
    if !on_cpu(&blocks[0].device()) {
        let unit = Tensor::cat(blocks.into_iter().map(l2_normalize).collect(), 1);
        return readback::floats(unit.permute([0, 2, 3, 1])).await;
    }
    let [_, _, h, w] = blocks[0].dims();
    let mut planes = Vec::with_capacity(blocks.len());
    for block in blocks {
        planes.push(readback::floats(block).await?);
    }
    let c: usize = planes.iter().map(|p| p.len() / (h * w)).sum();
    let mut out = vec![0f32; h * w * c];
    // A row at a time: each plane's row read in order, then each cell's blocks normalised.
    out.par_chunks_mut(w * c).enumerate().for_each(|(y, row)| {
        let mut first = 0;
        for block in &planes {
            let channels = block.len() / (h * w);
            for k in 0..channels {
                let line = &block[(k * h + y) * w..][..w];
                row[first + k..].iter_mut().step_by(c).zip(line).for_each(|(v, x)| *v = *x);
            }
            for cell in row.chunks_exact_mut(c) {
                let part = &mut cell[first..first + channels];
                let norm = part.iter().map(|v| v * v).sum::<f32>().sqrt().max(MIN_NORM);
                part.iter_mut().for_each(|v| *v /= norm);
            }
            first += channels;
        }
    });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};

    #[test]
    #[allow(deprecated)] // Device::ndarray: the wasm CPU backend
    fn channels_last_blocks_match_the_tensor_ops() {
        let device = Device::ndarray();
        let (h, w) = (3, 5);
        let block = |c: usize, seed: f32| {
            let v: Vec<f32> = (0..c * h * w).map(|i| (i as f32 * 0.71 + seed).sin()).collect();
            Tensor::<4>::from_data(TensorData::new(v, [1, c, h, w]), &device)
        };
        let (a, b) = (block(4, 0.3), block(6, 1.9));
        let want = Tensor::cat(vec![l2_normalize(a.clone()), l2_normalize(b.clone())], 1).permute([0, 2, 3, 1]);
        let want = pollster::block_on(readback::floats(want)).unwrap();
        let got = pollster::block_on(unit_channels_last(vec![a, b])).unwrap();
        assert_eq!(got.len(), want.len());
        for (i, (g, e)) in got.iter().zip(&want).enumerate() {
            assert!((g - e).abs() < 1e-6, "value {i}: {g} against {e}");
        }
        // Each block's part of a cell is a unit vector.
        let norm = |s: &[f32]| s.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((norm(&got[..4]) - 1.0).abs() < 1e-6 && (norm(&got[4..10]) - 1.0).abs() < 1e-6);
    }
}
