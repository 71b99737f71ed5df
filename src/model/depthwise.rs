//! The depthwise convolution for the CPU backends, in Rust over the maps' own buffers: burn-flex
//! runs it at 1-14 GMAC/s, below its memory roofline, burn-ndarray as a direct loop, and each
//! ReLU6 around it is another pass over the largest maps of the network. Here the input's ReLU6 (the expanding layer's), the bias
//! and the output's ReLU6 are fused in: the expanded map is read once and written never.

use std::mem::MaybeUninit;

use burn::tensor::{Tensor, TensorData};

use crate::backend::{float_slice, floats_on_cpu};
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
    /// `relu6(conv(x') + bias)`, depthwise, `weight` as burn's `[c, 1, k, k]`, where `x'` is
    /// `relu6(x + expand_bias)` after an expanding layer (its bias and ReLU6 left to this pass),
    /// else `x`.
    pub fn depthwise_relu6(
        &self,
        x: Tensor<4>,
        weight: Tensor<4>,
        bias: Tensor<1>,
        expand_bias: Option<Tensor<1>>,
    ) -> Tensor<4> {
        let [n, c, h, w] = x.dims();
        let device = x.device();
        let (weight, bias, expand_bias) = (floats_on_cpu(weight), floats_on_cpu(bias), expand_bias.map(floats_on_cpu));
        let input = x.into_data();
        let input = float_slice(&input);
        let [oh, ow] = self.out;
        let len = n * c * oh * ow;
        let mut out = Vec::with_capacity(len);
        let taps = self.kernel * self.kernel;
        out.spare_capacity_mut()[..len].par_chunks_mut(oh * ow).zip(input.par_chunks(h * w)).enumerate().for_each_init(
            Vec::new,
            |lines, (plane, (out, x))| {
                let ch = plane % c;
                let (weight, bias) = (&weight[ch * taps..(ch + 1) * taps], bias[ch]);
                let pre = expand_bias.as_ref().map(|b| b[ch]);
                #[cfg(target_arch = "x86_64")]
                if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                    // SAFETY: this CPU has AVX2 and FMA.
                    unsafe {
                        let line = self.lay_out_avx2(x, [h, w], pre, lines);
                        return self.sum_plane_avx2(lines, line, h, weight, bias, out);
                    }
                }
                let line = self.lay_out(x, [h, w], pre, lines);
                self.sum_plane::<false>(lines, line, h, weight, bias, out)
            },
        );
        // SAFETY: `sum_plane` wrote every output value.
        unsafe { out.set_len(len) };
        Tensor::from_data(TensorData::new(out, [n, c, oh, ow]), &device)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn lay_out_avx2(&self, x: &[f32], size: [usize; 2], pre: Option<f32>, lines: &mut Vec<f32>) -> usize {
        self.lay_out(x, size, pre, lines)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn sum_plane_avx2(
        &self,
        lines: &[f32],
        line: usize,
        h: usize,
        weight: &[f32],
        bias: f32,
        out: &mut [MaybeUninit<f32>],
    ) {
        self.sum_plane::<true>(lines, line, h, weight, bias, out)
    }

    /// One channel's input rows as zero-padded lines, one per column phase (at stride 2: the
    /// even columns, then the odd ones), as `relu6(x + pre)` if `pre`, so that each tap of a
    /// block of `LANES` output columns reads `LANES` contiguous values. Returns a line's length.
    #[inline(always)]
    fn lay_out(&self, x: &[f32], [h, w]: [usize; 2], pre: Option<f32>, lines: &mut Vec<f32>) -> usize {
        let [_, ow] = self.out;
        let (k, s, d, pl) = (self.kernel, self.stride, self.dilation, self.pad[1]);
        // Phase p's line holds padded columns p, p + s, ...; tap kx reads from kx * d / s on.
        let line = ow.div_ceil(LANES) * LANES + (k - 1) * d / s;
        lines.resize(h * s * line, 0.0);
        for (row, phases) in x.chunks_exact(w).zip(lines.chunks_exact_mut(s * line)) {
            if s == 2 {
                // Input column 2i is padded column 2i + pl: phase pl % 2 at i + pl / 2; column
                // 2i + 1 lies in the other phase at i + (pl + 1) / 2. Both in one pass.
                let (first, second) = phases.split_at_mut(line);
                let (even, odd) = if pl % 2 == 0 { (first, second) } else { (second, first) };
                let (even, odd) = (padded(even, pl / 2, w.div_ceil(2)), padded(odd, pl.div_ceil(2), w / 2));
                match pre {
                    Some(b) => deinterleave(row, even, odd, |v| relu6_of(v + b)),
                    None => deinterleave(row, even, odd, |v| v),
                }
                continue;
            }
            for (p, phase) in phases.chunks_exact_mut(line).enumerate() {
                // Padded column s * i + p is input column s * i + p - pl.
                let first = pl.saturating_sub(p).div_ceil(s);
                let end = (w + pl).saturating_sub(p).div_ceil(s).min(line).max(first);
                phase[..first].fill(0.0);
                phase[end..].fill(0.0);
                let inside = &mut phase[first..end];
                match (s, pre) {
                    (1, None) => inside.copy_from_slice(&row[first - pl..end - pl]),
                    (1, Some(b)) => inside.iter_mut().zip(&row[first - pl..]).for_each(|(o, v)| *o = relu6_of(v + b)),
                    (_, pre) => {
                        let b = pre.unwrap_or(0.0);
                        let values = row[s * first + p - pl..].iter().step_by(s);
                        inside
                            .iter_mut()
                            .zip(values)
                            .for_each(|(o, v)| *o = if pre.is_some() { relu6_of(v + b) } else { *v });
                    }
                }
            }
        }
        line
    }

    /// Each block of `LANES` output columns sums all its taps in registers and is stored once,
    /// clamped. (A pass along the row per tap, adding into the stored row, was bound by its
    /// stores and by the rows' tails.) `FMA`: with [`sum_block_fma`], only where the CPU has
    /// AVX2 and FMA.
    #[inline(always)]
    fn sum_plane<const FMA: bool>(
        &self,
        lines: &[f32],
        line: usize,
        h: usize,
        weight: &[f32],
        bias: f32,
        out: &mut [MaybeUninit<f32>],
    ) {
        let [_, ow] = self.out;
        let (k, s, d, pt) = (self.kernel, self.stride, self.dilation, self.pad[0] as isize);
        // Each tap's offset from the line of kernel row 0 (which may lie in the padding).
        let tap = |ky: usize, kx: usize| (weight[ky * k + kx], (ky * d * s + (kx * d) % s) * line + kx * d / s);
        let all: Vec<(f32, usize)> = (0..k).flat_map(|ky| (0..k).map(move |kx| tap(ky, kx))).collect();
        let mut some = Vec::with_capacity(k * k);
        for (oy, row) in out.chunks_exact_mut(ow).enumerate() {
            let top = (oy * s) as isize - pt;
            let rows = (0..k).filter(|ky| (0..h as isize).contains(&(top + (ky * d) as isize)));
            let inside = top >= 0 && top + (((k - 1) * d) as isize) < h as isize;
            let (taps, at) = match inside {
                true => (&all, top as usize * s * line),
                // At the top and bottom, only the kernel rows inside, from the first one's line.
                false => {
                    let first = rows.clone().next().expect("a kernel row inside the map");
                    let base = (top + (first * d) as isize) as usize * s * line;
                    some.clear();
                    for ky in rows {
                        let skip = first * d * s * line;
                        some.extend((0..k).map(|kx| tap(ky, kx)).map(|(w, offset)| (w, offset - skip)));
                    }
                    (&some, base)
                }
            };
            for (block, out) in row.chunks_mut(LANES).enumerate() {
                #[cfg(target_arch = "x86_64")]
                if FMA {
                    // SAFETY: `FMA` is only set where the CPU has AVX2 and FMA.
                    unsafe { sum_block_fma(lines, taps, at + block * LANES, bias, out) };
                    continue;
                }
                let acc = sum_block(lines, taps, at + block * LANES, bias);
                out.iter_mut().zip(acc).for_each(|(o, v)| _ = o.write(v));
            }
        }
    }
}

/// `relu6(bias + sum of weight * lines[offset + at..][..LANES])` over `taps` of (weight, offset),
/// the block's sums held in registers.
#[cfg(not(all(target_arch = "wasm32", target_feature = "simd128")))]
#[inline(always)]
pub(super) fn sum_block(lines: &[f32], taps: &[(f32, usize)], at: usize, bias: f32) -> [f32; LANES] {
    let mut acc = [bias; LANES];
    for &(weight, offset) in taps {
        let values: &[f32; LANES] = lines[offset + at..][..LANES].try_into().expect("a full block");
        for (a, v) in acc.iter_mut().zip(values) {
            *a += weight * v;
        }
    }
    relu6(&mut acc);
    acc
}

/// [`sum_block`] in eight simd128 registers. LLVM's own vectorisation of the portable loop
/// ran the depthwise layers at half the speed of burn-ndarray's direct loop in wasm.
#[cfg(all(target_arch = "wasm32", target_feature = "simd128"))]
#[inline(always)]
pub(super) fn sum_block(lines: &[f32], taps: &[(f32, usize)], at: usize, bias: f32) -> [f32; LANES] {
    use std::arch::wasm32::*;
    const REGISTERS: usize = LANES / 4;
    let mut acc = [f32x4_splat(bias); REGISTERS];
    for &(weight, offset) in taps {
        let values: &[f32; LANES] = lines[offset + at..][..LANES].try_into().expect("a full block");
        let weight = f32x4_splat(weight);
        for (i, a) in acc.iter_mut().enumerate() {
            // SAFETY: lanes 4i..4i + 4 lie in `values`; v128_load reads unaligned.
            *a = f32x4_add(*a, f32x4_mul(weight, unsafe { v128_load(values.as_ptr().add(4 * i).cast()) }));
        }
    }
    let (zero, six) = (f32x4_splat(0.0), f32x4_splat(6.0));
    let mut out = [0f32; LANES];
    for (i, a) in acc.iter().enumerate() {
        // `pmax`/`pmin` are the one-instruction forms; the sums hold no NaN.
        // SAFETY: lanes 4i..4i + 4 lie in `out`.
        unsafe { v128_store(out.as_mut_ptr().add(4 * i).cast(), f32x4_pmin(f32x4_pmax(*a, zero), six)) };
    }
    out
}

/// [`sum_block`] into `out` (at most `LANES` long) in four AVX registers, with FMA. The
/// portable loop compiles to separate multiplies and adds, builds its starting sums through the
/// stack, and stores a block through a call of memcpy.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
fn sum_block_fma(lines: &[f32], taps: &[(f32, usize)], at: usize, bias: f32, out: &mut [MaybeUninit<f32>]) {
    use std::arch::x86_64::*;
    const REGISTERS: usize = LANES / 8;
    let mut acc = [_mm256_set1_ps(bias); REGISTERS];
    for &(weight, offset) in taps {
        let values: &[f32; LANES] = lines[offset + at..][..LANES].try_into().expect("a full block");
        let weight = _mm256_set1_ps(weight);
        for (i, a) in acc.iter_mut().enumerate() {
            // SAFETY: lanes 8i..8i + 8 lie in `values`.
            *a = _mm256_fmadd_ps(weight, unsafe { _mm256_loadu_ps(values.as_ptr().add(8 * i)) }, *a);
        }
    }
    let (zero, six) = (_mm256_setzero_ps(), _mm256_set1_ps(6.0));
    for a in acc.iter_mut() {
        *a = _mm256_min_ps(_mm256_max_ps(*a, zero), six);
    }
    // A whole block is stored in place; the row's last, shorter one through a copy.
    let mut block = [0f32; LANES];
    let whole = out.len() == LANES;
    let dst: *mut f32 = if whole { out.as_mut_ptr().cast() } else { block.as_mut_ptr() };
    for (i, a) in acc.iter().enumerate() {
        // SAFETY: lanes 8i..8i + 8 lie in `dst` (a whole block of `out`, or `block`).
        unsafe { _mm256_storeu_ps(dst.add(8 * i), *a) };
    }
    if !whole {
        out.iter_mut().zip(block).for_each(|(o, v)| _ = o.write(v));
    }
}

/// Output columns summed together in registers.
pub(super) const LANES: usize = 32;

/// `line` with zeros outside `count` values from `at` (as far as it reaches), and those values.
#[inline(always)]
fn padded(line: &mut [f32], at: usize, count: usize) -> &mut [f32] {
    let (at, end) = (at.min(line.len()), (at + count).min(line.len()));
    line[..at].fill(0.0);
    line[end..].fill(0.0);
    &mut line[at..end]
}

/// `row`'s even columns into `even` and odd ones into `odd`, through `f`.
#[inline(always)]
fn deinterleave(row: &[f32], even: &mut [f32], odd: &mut [f32], f: impl Fn(f32) -> f32) {
    for ((pair, e), o) in row.chunks_exact(2).zip(even.iter_mut()).zip(odd.iter_mut()) {
        *e = f(pair[0]);
        *o = f(pair[1]);
    }
    if row.len() % 2 == 1 && even.len() == row.len().div_ceil(2) {
        even[row.len() / 2] = f(row[row.len() - 1]);
    }
}

/// `min(max(v, 0), 6)`.
#[inline(always)]
#[allow(clippy::manual_clamp)]
fn relu6_of(v: f32) -> f32 {
    // wasm's `f32.max` and `f32.min` order NaNs and signed zeros, several instructions each in
    // V8; these compares and selects are one each (`pmax`, `pmin` once vectorised).
    #[cfg(target_arch = "wasm32")]
    {
        let v = if v < 0.0 { 0.0 } else { v };
        if 6.0 < v { 6.0 } else { v }
    }
    #[cfg(not(target_arch = "wasm32"))]
    v.max(0.0).min(6.0)
}

/// `min(max(v, 0), 6)` in place. Not `f32::clamp`, which does not vectorise.
#[inline(always)]
#[allow(clippy::manual_clamp)]
pub fn relu6(v: &mut [f32]) {
    v.iter_mut().for_each(|x| *x = relu6_of(*x));
}
