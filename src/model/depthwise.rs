//! The depthwise convolution for flex, in Rust over the maps' own buffers: burn-flex runs it
//! at 1-14 GMAC/s, below its memory roofline, and each ReLU6 around it is another pass over
//! the largest maps of the network. Here the input's ReLU6 (the expanding layer's), the bias
//! and the output's ReLU6 are fused in: the expanded map is read once and written never.

use std::borrow::Cow;

use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;

/// A convolution's window: kernel side, stride, dilation, zero padding before the first row
/// and column (the rest follows from the output size).
#[derive(Clone, Copy, Debug)]
pub struct Window {
    pub kernel: usize,
    pub stride: usize,
    pub dilation: usize,
    pub pad: [usize; 2],
    pub out: [usize; 2],
}

impl Window {
    /// `relu6(conv(relu6_input ? relu6(x) : x) + bias)`, depthwise, `weight` as burn's `[c, 1, k, k]`.
    pub fn depthwise_relu6(&self, x: Tensor<4>, weight: Tensor<4>, bias: Tensor<1>, relu6_input: bool) -> Tensor<4> {
        let [n, c, h, w] = x.dims();
        let device = x.device();
        let (weight, bias) = (floats(weight), floats(bias));
        let input = x.into_data();
        let input = float_slice(&input);
        let [oh, ow] = self.out;
        let mut out = vec![0f32; n * c * oh * ow];
        let taps = self.kernel * self.kernel;
        out.par_chunks_mut(oh * ow).zip(input.par_chunks(h * w)).enumerate().for_each_init(
            Vec::new,
            |scratch, (plane, (out, x))| {
                let ch = plane % c;
                let (weight, bias) = (&weight[ch * taps..(ch + 1) * taps], bias[ch]);
                #[cfg(target_arch = "x86_64")]
                if is_x86_feature_detected!("avx2") {
                    // SAFETY: this CPU has AVX2.
                    return unsafe { self.plane_avx2(x, [h, w], weight, bias, relu6_input, scratch, out) };
                }
                self.plane(x, [h, w], weight, bias, relu6_input, scratch, out)
            },
        );
        Tensor::from_data(TensorData::new(out, [n, c, oh, ow]), &device)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    #[allow(clippy::too_many_arguments)]
    fn plane_avx2(
        &self,
        x: &[f32],
        size: [usize; 2],
        weight: &[f32],
        bias: f32,
        relu6_input: bool,
        scratch: &mut Vec<f32>,
        out: &mut [f32],
    ) {
        self.plane(x, size, weight, bias, relu6_input, scratch, out)
    }

    /// One channel. Its rows are first split by column phase (at stride 2: the even columns,
    /// then the odd ones), clamped if asked, so that every tap reads a contiguous run; each
    /// output row starts at the bias and takes each tap as one pass along the row, which
    /// vectorises. Padding is where the index ranges end. (Summing a row's column taps in one
    /// pass was 10% slower.)
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn plane(
        &self,
        x: &[f32],
        [h, w]: [usize; 2],
        weight: &[f32],
        bias: f32,
        relu6_input: bool,
        scratch: &mut Vec<f32>,
        out: &mut [f32],
    ) {
        let [_, ow] = self.out;
        let (k, s, d) = (self.kernel, self.stride, self.dilation);
        let [pt, pl] = self.pad.map(|p| p as isize);
        // Where phase p of a row starts: the columns p, p + s, ... come after the earlier phases'.
        let phase_start: Vec<usize> = (0..s).map(|p| (0..p).map(|q| (w - q).div_ceil(s)).sum()).collect();
        let x: &[f32] = if s == 1 && !relu6_input {
            x
        } else {
            scratch.resize(h * w, 0.0);
            for (row, split) in x.chunks_exact(w).zip(scratch.chunks_exact_mut(w)) {
                match s {
                    1 => split.copy_from_slice(row),
                    _ => {
                        for (p, &start) in phase_start.iter().enumerate() {
                            split[start..].iter_mut().zip(row[p..].iter().step_by(s)).for_each(|(o, v)| *o = *v);
                        }
                    }
                }
                if relu6_input {
                    relu6(split);
                }
            }
            scratch
        };
        // Per column tap: the output columns whose input column ox * s + offset lies in 0..w,
        // and where the first of them reads in the phase-split row.
        let runs: Vec<(usize, usize, usize)> = (0..k)
            .map(|kx| {
                let offset = (kx * d) as isize - pl;
                let first = if offset < 0 { (-offset as usize).div_ceil(s) } else { 0 };
                let end = if (w as isize) > offset { ((w as isize - offset) as usize).div_ceil(s).min(ow) } else { 0 };
                let column = ((first * s) as isize + offset).max(0) as usize;
                (first, end.max(first), phase_start[column % s] + column / s)
            })
            .collect();
        for (oy, row) in out.chunks_exact_mut(ow).enumerate() {
            row.fill(bias);
            for ky in 0..k {
                let iy = (oy * s + ky * d) as isize - pt;
                if !(0..h as isize).contains(&iy) {
                    continue;
                }
                let line = &x[iy as usize * w..(iy as usize + 1) * w];
                for (&(first, end, start), &tap) in runs.iter().zip(&weight[ky * k..(ky + 1) * k]) {
                    if first == end {
                        continue;
                    }
                    let line = &line[start..start + (end - first)];
                    row[first..end].iter_mut().zip(line).for_each(|(o, v)| *o += tap * v);
                }
            }
            relu6(row);
        }
    }
}

/// `min(max(v, 0), 6)` in place. Not `f32::clamp`, which does not vectorise.
#[inline(always)]
#[allow(clippy::manual_clamp)]
pub fn relu6(v: &mut [f32]) {
    v.iter_mut().for_each(|x| *x = x.max(0.0).min(6.0));
}

pub(super) fn floats<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().expect("float weights")
}

/// A map's floats, borrowed where its bytes are f32 already (flex hands them over unique).
pub(super) fn float_slice(data: &TensorData) -> Cow<'_, [f32]> {
    match data.as_slice::<f32>() {
        Ok(v) => Cow::Borrowed(v),
        Err(_) => Cow::Owned(data.try_to_vec::<f32>().expect("a float map")),
    }
}
