//! Local and global features from backbone stage outputs.

pub mod detect;
pub mod global;
pub mod local;
pub mod refine;

pub use detect::{Detection, DetectorConfig, GridKeypoint};

use burn::tensor::Tensor;

/// Unit length along dim 1 (the channels of [N,C,...] tensors).
pub fn l2_normalize<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let norm = x.clone().powf_scalar(2.0).sum_dim(1).sqrt().clamp_min(1e-12);
    x / norm
}
