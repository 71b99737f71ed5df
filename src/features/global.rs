//! Global descriptor: GeM pooling of each stage, concatenated, L2-normalised.

use burn::tensor::Tensor;

use super::l2_normalize;

pub const GEM_P: f32 = 3.0;
const GEM_EPS: f32 = 1e-6;

/// GeM over the spatial dims: (mean x^p)^(1/p), x clamped positive. [N,C,H,W] -> [N,C].
pub fn gem(x: Tensor<4>, p: f32) -> Tensor<2> {
    let x = x.clamp_min(GEM_EPS);
    // The cube as two products: burn-ndarray raises each element with libm's powf, which took
    // 52 ms a pair in wasm.
    let powered = if p == 3.0 { x.clone() * x.clone() * x } else { x.powf_scalar(p) };
    powered.mean_dims(&[2, 3]).powf_scalar(1.0 / p).flatten(1, 3)
}

/// Each level pooled and normalised on its own so no stage dominates, then joined.
pub fn global_descriptor(levels: &[Tensor<4>]) -> Tensor<2> {
    let pooled = levels.iter().map(|l| l2_normalize(gem(l.clone(), GEM_P))).collect();
    l2_normalize(Tensor::cat(pooled, 1))
}

/// Cosine similarity of two L2-normalised descriptors (summed in order: the figures that rank by
/// it stay bit for bit; `local::dot` is the faster one for long scans).
pub fn cosine(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}
