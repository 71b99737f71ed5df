//! The trained global head: a feature pyramid over the four backbone stages,
//! `F_r = ReLU(Conv3x3(C_r) + Up(F_r+1))` from the coarsest down, then GeM (p = 3) of each
//! level, each normalised, joined and normalised (`features::global::global_descriptor`).
//! The stages are average-pooled by `pool` first: GeM pools the whole photo anyway, and at
//! full resolution the stride-4 level alone cost a fifth of the extraction.

use burn::module::{Module, Param};
use burn::tensor::module::avg_pool2d;
use burn::tensor::ops::{AvgPoolOptions, ConvOptions};
use burn::tensor::{Device, Distribution, Tensor, activation::relu};

use crate::features::global::global_descriptor;
use crate::model::{Ops, dense_conv2d};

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
        let options = ConvOptions { stride: [1, 1], padding: [(1, 1), (1, 1)], dilation: [1, 1], groups: 1 };
        let ops = match stages.first() {
            Some(c) => Ops::for_device(&c.device()),
            None => return Vec::new(),
        };
        let mut out: Vec<Tensor<4>> = Vec::with_capacity(stages.len());
        for (i, c) in stages.iter().enumerate().rev() {
            // A stage narrower than the pool (a strip of a photo) stays as it is.
            let [_, _, h, w] = c.dims();
            let c = match self.pool {
                p if p > 1 && h >= p && w >= p => avg_pool2d(c.clone(), AvgPoolOptions::new([p, p])),
                _ => c.clone(),
            };
            let lateral = dense_conv2d(c, self.weights[i].val(), self.biases[i].val(), options.clone(), ops);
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

    /// The global descriptor `[1, 4 dim]`.
    pub fn global(&self, stages: &[Tensor<4>]) -> Tensor<2> {
        global_descriptor(&self.levels(stages))
    }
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
