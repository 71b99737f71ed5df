//! The stem for the CPU backends: a dense convolution on few input channels (the photo's three), in Rust.
//! burn-flex runs it as a layout change, patches and a gemm with K = 27, which took 17-33 ms
//! at 3-7 GMAC/s, mostly a scalar strided copy. Here each output row gathers its taps once
//! into contiguous lines and every output channel sums them in registers, with the bias and
//! the ReLU6 applied before the row is stored.

use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;

use super::depthwise::{LANES, Window, sum_block};
use crate::backend::{float_slice, floats_on_cpu};

impl Window {
    /// `relu6(conv(x) + bias)` for a dense `weight` `[cout, cin, k, k]` (dilation 1).
    pub fn dense_relu6(&self, x: Tensor<4>, weight: Tensor<4>, bias: Tensor<1>) -> Tensor<4> {
        let [n, cin, h, w] = x.dims();
        let cout = weight.dims()[0];
        let device = x.device();
        let (weight, bias) = (floats_on_cpu(weight), floats_on_cpu(bias));
        let input = x.into_data();
        let input = float_slice(&input);
        let [oh, ow] = self.out;
        let len = n * cout * oh * ow;
        let mut out = Vec::with_capacity(len);
        let rows = RowWriter(out.as_mut_ptr());
        (0..n * oh).into_par_iter().for_each_init(Vec::new, |lines, row| {
            let (image, oy) = (row / oh, row % oh);
            let x = &input[image * cin * h * w..(image + 1) * cin * h * w];
            self.gather(x, [cin, h, w], oy, lines);
            let offset = image * cout * oh * ow + oy * ow;
            // SAFETY: each (image, oy) task writes only row oy of its image's planes.
            let store =
                |oc: usize, start: usize, values: &[f32]| unsafe { rows.write(offset + oc * oh * ow + start, values) };
            #[cfg(target_arch = "x86_64")]
            if is_x86_feature_detected!("avx2") {
                // SAFETY: this CPU has AVX2.
                return unsafe { sum_rows_avx2(lines, &weight, &bias, ow, &store) };
            }
            sum_rows(lines, &weight, &bias, ow, &store)
        });
        // SAFETY: every row of every plane was written.
        unsafe { out.set_len(len) };
        Tensor::from_data(TensorData::new(out, [n, cout, oh, ow]), &device)
    }

    /// The input values that output row `oy` reads, one zero-padded line of `lanes(ow)` per
    /// tap in the weight's order (channel, kernel row, kernel column).
    fn gather(&self, x: &[f32], [cin, h, w]: [usize; 3], oy: usize, lines: &mut Vec<f32>) {
        let [_, ow] = self.out;
        let (k, s) = (self.kernel, self.stride);
        let [pt, pl] = self.pad.map(|p| p as isize);
        let width = padded(ow);
        lines.resize(cin * k * k * width, 0.0);
        let mut taps = lines.chunks_exact_mut(width);
        for c in 0..cin {
            for ky in 0..k {
                let iy = (oy * s + ky) as isize - pt;
                let line = (0..h as isize).contains(&iy).then(|| &x[(c * h + iy as usize) * w..][..w]);
                for kx in 0..k {
                    let tap = taps.next().expect("a line per tap");
                    tap.fill(0.0);
                    let Some(line) = line else { continue };
                    let offset = kx as isize - pl;
                    let first = if offset < 0 { (-offset as usize).div_ceil(s) } else { 0 };
                    let end =
                        if (w as isize) > offset { ((w as isize - offset) as usize).div_ceil(s).min(ow) } else { 0 };
                    if first < end {
                        let column = (first * s) as isize + offset;
                        tap[first..end]
                            .iter_mut()
                            .zip(line[column as usize..].iter().step_by(s))
                            .for_each(|(t, v)| *t = *v);
                    }
                }
            }
        }
    }
}

fn padded(ow: usize) -> usize {
    ow.div_ceil(LANES) * LANES
}

struct RowWriter(*mut f32);
// SAFETY: tasks write disjoint rows (see `dense_relu6`).
unsafe impl Sync for RowWriter {}

impl RowWriter {
    /// # Safety
    /// `at + values.len()` is within the buffer and no other thread writes there.
    unsafe fn write(&self, at: usize, values: &[f32]) {
        // SAFETY: the caller keeps `at + values.len()` within the buffer, written by it alone.
        unsafe { std::ptr::copy_nonoverlapping(values.as_ptr(), self.0.add(at), values.len()) }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn sum_rows_avx2(lines: &[f32], weight: &[f32], bias: &[f32], ow: usize, store: &dyn Fn(usize, usize, &[f32])) {
    sum_rows(lines, weight, bias, ow, store)
}

/// Each output channel's row, `LANES` columns at a time: all taps summed in registers.
#[inline(always)]
fn sum_rows(lines: &[f32], weight: &[f32], bias: &[f32], ow: usize, store: &dyn Fn(usize, usize, &[f32])) {
    let width = padded(ow);
    let taps = lines.len() / width;
    let mut offsets = Vec::with_capacity(taps);
    for (oc, (weights, &b)) in weight.chunks_exact(taps).zip(bias).enumerate() {
        offsets.clear();
        offsets.extend(weights.iter().enumerate().map(|(tap, &w)| (w, tap * width)));
        for start in (0..width).step_by(LANES) {
            let acc = sum_block(lines, &offsets, start, b);
            store(oc, start, &acc[..LANES.min(ow - start)]);
        }
    }
}
