//! The trained global head: a feature pyramid over the four backbone stages,
//! `F_r = ReLU(Conv3x3(C_r) + Up(F_r+1))` from the coarsest down, then GeM (p = 3) of each
//! level, each normalised, joined and normalised (`features::global::global_descriptor`).
//! The stages are average-pooled by `pool` first: GeM pools the whole photo anyway, and at
//! full resolution the stride-4 level alone cost a fifth of the extraction.

use burn::module::{Module, Param};
use burn::tensor::module::{avg_pool2d, conv2d};
use burn::tensor::ops::{AvgPoolOptions, ConvOptions};
use burn::tensor::{Device, Distribution, Tensor, activation::relu};

use crate::features::global::global_descriptor;
use crate::model::Ops;
use crate::{backend::floats_on_cpu, model::pointwise};
use burn::tensor::TensorData;
use rayon::prelude::*;

#[derive(Module, Debug)]
pub struct Fpn {
    /// One 3x3 convolution per stage, finest first: `[dim, C_r, 3, 3]`.
    pub weights: Vec<Param<Tensor<4>>>,
    pub biases: Vec<Param<Tensor<1>>>,
    /// Each stage is average-pooled over `pool x pool` cells before the pyramid.
    pub pool: usize,
}

impl Fpn {
    /// He-initialised convolutions, zero biases.
    pub fn random(stage_channels: &[usize], dim: usize, pool: usize, device: &Device) -> Self {
        let weights = stage_channels
            .iter()
            .map(|&c| {
                let std = (2.0 / (9 * c) as f64).sqrt();
                Param::from_tensor(Tensor::random([dim, c, 3, 3], Distribution::Normal(0.0, std), device))
            })
            .collect();
        let biases = stage_channels.iter().map(|_| Param::from_tensor(Tensor::zeros([dim], device))).collect();
        Self { weights, biases, pool }
    }

    pub fn dim(&self) -> usize {
        self.weights.first().map_or(0, |w| w.dims()[0])
    }

    /// The pyramid levels, finest first. `stages` are the backbone stages finest first, each
    /// twice the resolution of the next (or the same).
    pub fn levels(&self, stages: &[Tensor<4>]) -> Vec<Tensor<4>> {
        let ops = match stages.first() {
            Some(c) => Ops::for_device(&c.device()),
            None => return Vec::new(),
        };
        if ops.rust_kernels() && stages.iter().all(|c| c.dims()[0] == 1) {
            return self.levels_on_buffers(stages);
        }
        self.levels_as_tensors(stages)
    }

    /// [`Self::levels`] as tensor ops: what autodiff and wgpu run.
    fn levels_as_tensors(&self, stages: &[Tensor<4>]) -> Vec<Tensor<4>> {
        let options = ConvOptions { stride: [1, 1], padding: [(1, 1), (1, 1)], dilation: [1, 1], groups: 1 };
        let mut out: Vec<Tensor<4>> = Vec::with_capacity(stages.len());
        for (i, c) in stages.iter().enumerate().rev() {
            // A stage narrower than the pool (a strip of a photo) stays as it is.
            let [_, _, h, w] = c.dims();
            let c = match self.pool {
                p if p > 1 && h >= p && w >= p => avg_pool2d(c.clone(), AvgPoolOptions::new([p, p])),
                _ => c.clone(),
            };
            let lateral = conv2d(c, self.weights[i].val(), Some(self.biases[i].val()), options.clone());
            let f = match out.last() {
                Some(coarser) => {
                    let [_, _, h, w] = lateral.dims();
                    lateral + upsample_nearest(coarser.clone(), h, w)
                }
                None => lateral,
            };
            out.push(relu(f));
        }
        out.reverse();
        out
    }

    /// [`Self::levels`] of one image on the CPU, over the maps' buffers: burn-flex took 16-19 ms
    /// at 800x640 for the pooling, the 3x3 convolutions (21 MMAC in all) and the upsampled sums.
    /// Here each level is a pooling pass, nine GEMM calls ([`pointwise::conv3x3`]) and one pass
    /// for the coarser level's sum and the ReLU.
    fn levels_on_buffers(&self, stages: &[Tensor<4>]) -> Vec<Tensor<4>> {
        let device = stages[0].device();
        // Coarsest first: each level adds the one before it.
        let mut levels: Vec<(Vec<f32>, [usize; 3])> = Vec::with_capacity(stages.len());
        for (i, c) in stages.iter().enumerate().rev() {
            let [_, cin, h, w] = c.dims();
            // The stages are shared (the local features read them too).
            let x = floats_on_cpu(c.clone());
            let (x, [h, w]) = match self.pool {
                p if p > 1 && h >= p && w >= p => (average_pool(&x, [cin, h, w], p), [h / p, w / p]),
                _ => (x, [h, w]),
            };
            let (weight, bias) = (floats_on_cpu(self.weights[i].val()), floats_on_cpu(self.biases[i].val()));
            let dim = bias.len();
            let mut f = pointwise::conv3x3(&x, &weight, &bias, [cin, dim, h, w]);
            add_upsampled_relu(&mut f, levels.last(), [dim, h, w]);
            levels.push((f, [dim, h, w]));
        }
        levels
            .into_iter()
            .rev()
            .map(|(f, [dim, h, w])| Tensor::from_data(TensorData::new(f, [1, dim, h, w]), &device))
            .collect()
    }

    /// The global descriptor `[1, 4 dim]`.
    pub fn global(&self, stages: &[Tensor<4>]) -> Tensor<2> {
        global_descriptor(&self.levels(stages))
    }
}

/// Each `p x p` cell's mean, per channel plane of `x` (`[c, h, w]`), the remainder dropped (as
/// burn's `avg_pool2d` with a stride of `p`).
fn average_pool(x: &[f32], [c, h, w]: [usize; 3], p: usize) -> Vec<f32> {
    let (oh, ow) = (h / p, w / p);
    let mut out = vec![0f32; c * oh * ow];
    let scale = 1.0 / (p * p) as f32;
    out.par_chunks_mut(oh * ow).zip(x.par_chunks(h * w)).for_each(|(out, plane)| {
        for (oy, row) in out.chunks_exact_mut(ow).enumerate() {
            for ky in 0..p {
                let src = &plane[(oy * p + ky) * w..][..ow * p];
                for (o, cell) in row.iter_mut().zip(src.chunks_exact(p)) {
                    *o += cell.iter().sum::<f32>();
                }
            }
            row.iter_mut().for_each(|o| *o *= scale);
        }
    });
    out
}

/// `f = relu(f + upsample_nearest(coarser))`, `f` as `[dim, h, w]`, `coarser` (values and
/// `[dim, h, w]`) with as many channels; without one, `relu(f)`.
fn add_upsampled_relu(f: &mut [f32], coarser: Option<&(Vec<f32>, [usize; 3])>, [dim, h, w]: [usize; 3]) {
    let Some(&(ref coarse, [_, hc, wc])) = coarser else {
        f.iter_mut().for_each(|v| *v = v.max(0.0));
        return;
    };
    let (fy, fx) = (h.div_ceil(hc), w.div_ceil(wc));
    f.par_chunks_mut(h * w).zip(coarse.par_chunks(hc * wc)).take(dim).for_each(|(plane, coarse)| {
        for (y, row) in plane.chunks_exact_mut(w).enumerate() {
            let coarse = &coarse[(y / fy) * wc..][..wc];
            for (x, v) in row.iter_mut().enumerate() {
                *v = (*v + coarse[x / fx]).max(0.0);
            }
        }
    });
}

/// Nearest-neighbour upsampling by whole factors (the pyramid's levels halve exactly); a
/// factor-2 cell j covers fine cells 2j and 2j + 1.
pub fn upsample_nearest(x: Tensor<4>, h: usize, w: usize) -> Tensor<4> {
    let [n, c, hx, wx] = x.dims();
    if (hx, wx) == (h, w) {
        return x;
    }
    let (fy, fx) = (h.div_ceil(hx), w.div_ceil(wx));
    let up: Tensor<6> = x.reshape([n, c, hx, 1, wx, 1]).expand([n, c, hx, fy, wx, fx]);
    let up = up.reshape([n, c, hx * fy, wx * fx]);
    if (hx * fy, wx * fx) == (h, w) { up } else { up.narrow(2, 0, h).narrow(3, 0, w) }
}

#[cfg(all(test, feature = "native"))]
mod tests {
    use super::*;

    #[test]
    #[allow(deprecated)] // Device::ndarray: the wasm CPU backend
    fn the_pyramid_on_buffers_matches_its_tensor_ops() {
        for device in [Device::flex(), Device::ndarray()] {
            pyramid_on_buffers_matches_its_tensor_ops(&device);
        }
    }

    fn pyramid_on_buffers_matches_its_tensor_ops(device: &Device) {
        let device = device.clone();
        let mut rng = crate::rng::Rng(5);
        // Odd sides (pooling drops the remainder, upsampling narrows), and a stage narrower than
        // the pool that stays unpooled.
        for (sides, pool) in [
            ([(33, 41), (17, 21), (9, 11), (5, 6)], 2),
            ([(12, 8), (6, 4), (3, 2), (1, 1)], 2),
            ([(8, 8), (4, 4), (2, 2), (1, 1)], 1),
        ] {
            let channels = [3, 5, 7, 9];
            let mut fpn = Fpn::random(&channels, 6, pool, &device);
            fpn.biases = channels
                .iter()
                .map(|_| Param::from_tensor(Tensor::random([6], Distribution::Normal(0.0, 0.5), &device)))
                .collect();
            let stages: Vec<Tensor<4>> = channels
                .iter()
                .zip(sides)
                .map(|(&c, (h, w))| {
                    let values: Vec<f32> = (0..c * h * w).map(|_| rng.unit() * 4.0 - 1.0).collect();
                    Tensor::from_data(TensorData::new(values, [1, c, h, w]), &device)
                })
                .collect();
            let ops = Ops::for_device(&device);
            assert!(ops.rust_kernels());
            let want = fpn.levels_as_tensors(&stages);
            let got = fpn.levels(&stages);
            assert_eq!(got.len(), want.len());
            for (level, (got, want)) in got.into_iter().zip(want).enumerate() {
                assert_eq!(got.dims(), want.dims(), "level {level}");
                let diff = (got - want).abs().max().into_scalar::<f32>();
                assert!(diff < 1e-4, "pool {pool} level {level}: {diff}");
            }
        }
    }
}
