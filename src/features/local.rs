//! Dense teacher features and their sampling at sub-pixel keypoints.

use burn::tensor::Tensor;

/// The L2 norm of each channel group: [1,C,H,W] -> [G,H,W] responses. Groups are contiguous
/// and as equal as possible.
pub fn group_responses(features: &Tensor<4>, groups: usize) -> Tensor<3> {
    let [_, c, h, w] = features.dims();
    let groups = groups.clamp(1, c);
    let parts = (0..groups)
        .map(|g| {
            let (start, end) = (g * c / groups, (g + 1) * c / groups);
            features.clone().narrow(1, start, end - start).powf_scalar(2.0).sum_dim(1).sqrt()
        })
        .collect();
    Tensor::cat(parts, 1).reshape([groups, h, w])
}

/// Bilinear sample of an HWC (channels-last) map at (x, y) in cell units, clamped to the map.
#[inline(always)] // into refinement's AVX2 build
pub fn sample_bilinear(map: &[f32], c: usize, h: usize, w: usize, x: f32, y: f32, out: &mut [f32]) {
    let x = x.clamp(0.0, (w - 1) as f32);
    let y = y.clamp(0.0, (h - 1) as f32);
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    let weights = [(1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy];
    let [tl, tr, bl, br] = [y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1].map(|i| &map[i * c..(i + 1) * c]);
    let [w0, w1, w2, w3] = weights;
    let mix = |tl: f32, tr: f32, bl: f32, br: f32| tl * w0 + tr * w1 + bl * w2 + br * w3;
    // Eight lanes at a time: five zipped element iterators do not vectorise.
    let lanes = |v: &[f32]| -> [f32; 8] { v.try_into().unwrap() };
    let full = c / 8 * 8;
    for (i, o) in out[..full].chunks_exact_mut(8).enumerate() {
        let r = i * 8..i * 8 + 8;
        let (tl, tr, bl, br) = (lanes(&tl[r.clone()]), lanes(&tr[r.clone()]), lanes(&bl[r.clone()]), lanes(&br[r]));
        for j in 0..8 {
            o[j] = mix(tl[j], tr[j], bl[j], br[j]);
        }
    }
    for k in full..c {
        out[k] = mix(tl[k], tr[k], bl[k], br[k]);
    }
}

#[inline(always)] // into refinement's AVX2 build
pub fn normalize(v: &mut [f32]) {
    let inverse = 1.0 / dot(v, v).sqrt().max(1e-12);
    v.iter_mut().for_each(|x| *x *= inverse);
}

/// Eight partial sums, as float addition does not reassociate and one sum stays scalar.
#[inline(always)] // into refinement's AVX2 build
pub fn dot(u: &[f32], v: &[f32]) -> f32 {
    let n = u.len().min(v.len());
    let mut acc = [0f32; 8];
    for (a, b) in u[..n].chunks_exact(8).zip(v[..n].chunks_exact(8)) {
        for j in 0..8 {
            acc[j] += a[j] * b[j];
        }
    }
    let tail: f32 = (n / 8 * 8..n).map(|k| u[k] * v[k]).sum();
    finish_dot(acc, tail)
}

/// A [`dot`]'s eight partial sums and its tail, summed in its order.
#[inline(always)]
pub fn finish_dot(acc: [f32; 8], tail: f32) -> f32 {
    acc.iter().sum::<f32>() + tail
}

/// Doubles the resolution of a stride-2s map onto the stride-s grid of the same network:
/// stride-s cell i sits at coarse cell (i - 1) / 2, so odd cells copy and even cells average
/// their two neighbours (the first one repeats the border).
pub fn upsample2_aligned(x: Tensor<4>) -> Tensor<4> {
    match crate::backend::on_cpu(&x.device()) {
        true => upsample2_aligned_on_cpu(x),
        false => upsample2_aligned_as_tensors(x),
    }
}

fn upsample2_aligned_as_tensors(x: Tensor<4>) -> Tensor<4> {
    fn along(x: Tensor<4>, dim: usize) -> Tensor<4> {
        let n = x.dims()[dim];
        let shifted = Tensor::cat(vec![x.clone().narrow(dim, 0, 1), x.clone().narrow(dim, 0, n - 1)], dim);
        let even = (shifted + x.clone()) / 2.0;
        let mut dims = x.dims();
        dims[dim] *= 2;
        let pairs: Tensor<5> = Tensor::stack(vec![even, x], dim + 1);
        pairs.reshape(dims)
    }
    along(along(x, 3), 2)
}

/// [`upsample2_aligned`] as one pass per plane over its buffer (the same sums, so the same
/// values): the tensor form was seven passes and 7 ms for the stride-16 map at 800x640.
fn upsample2_aligned_on_cpu(x: Tensor<4>) -> Tensor<4> {
    use rayon::prelude::*;
    let ([n, c, h, w], device) = (x.dims(), x.device());
    // The stride-16 map is shared (the stages keep it).
    let input = crate::backend::floats_on_cpu(x);
    let mut out = vec![0f32; n * c * 4 * h * w];
    out.par_chunks_mut(4 * h * w).zip(input.par_chunks(h * w)).for_each(|(out, plane)| {
        // Odd rows: each row widened; even rows: the mean of the widened rows either side.
        for (j, row) in plane.chunks_exact(w).enumerate() {
            let wide = &mut out[(2 * j + 1) * 2 * w..(2 * j + 2) * 2 * w];
            for (i, pair) in wide.chunks_exact_mut(2).enumerate() {
                pair[0] = (row[i.saturating_sub(1)] + row[i]) / 2.0;
                pair[1] = row[i];
            }
        }
        for j in 0..h {
            let (above, rest) = out.split_at_mut((2 * j) * 2 * w);
            let (even, below) = rest.split_at_mut(2 * w);
            let previous = if j == 0 { &below[..2 * w] } else { &above[(2 * j - 1) * 2 * w..] };
            for ((e, p), b) in even.iter_mut().zip(previous).zip(&below[..2 * w]) {
                *e = (p + b) / 2.0;
            }
        }
    });
    Tensor::from_data(burn::tensor::TensorData::new(out, [n, c, 2 * h, 2 * w]), &device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aligned_upsampling_interleaves_copies_and_midpoints() {
        let device = burn::tensor::Device::flex();
        let x = Tensor::<4>::from_data(burn::tensor::TensorData::new(vec![0.0f32, 2.0, 4.0], [1, 1, 1, 3]), &device);
        let x = Tensor::cat(vec![x.clone(), x + 10.0], 2);
        let up: Vec<f32> = upsample2_aligned(x).into_data().iter::<f32>().collect();
        // Rows: 0 = mean of rows -1 (border) and 0, 1 = row 0, 2 = mean of rows 0 and 1, 3 = row 1.
        let row0 = [0.0, 0.0, 1.0, 2.0, 3.0, 4.0];
        let expect: Vec<f32> = [0.0, 0.0, 5.0, 10.0].iter().flat_map(|r| row0.iter().map(move |v| v + r)).collect();
        assert_eq!(up, expect);
    }

    #[test]
    fn aligned_upsampling_on_cpu_is_the_tensor_form() {
        let device = burn::tensor::Device::flex();
        let x = Tensor::<4>::random([2, 3, 5, 7], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
        let cpu: Vec<f32> = upsample2_aligned_on_cpu(x.clone()).into_data().iter::<f32>().collect();
        let tensor: Vec<f32> = upsample2_aligned_as_tensors(x).into_data().iter::<f32>().collect();
        assert_eq!(cpu, tensor);
    }

    #[test]
    fn bilinear_interpolates_linearly() {
        // Two channels (interleaved) over a 3x4 grid: f0 = x + 10 y, f1 = 2.
        let (h, w) = (3, 4);
        let map: Vec<f32> = (0..h * w).flat_map(|i| [(i % w) as f32 + 10.0 * (i / w) as f32, 2.0]).collect();
        let mut out = [0f32; 2];
        sample_bilinear(&map, 2, h, w, 1.25, 0.5, &mut out);
        assert!((out[0] - 6.25).abs() < 1e-5 && (out[1] - 2.0).abs() < 1e-6, "{out:?}");
        sample_bilinear(&map, 2, h, w, 9.0, -3.0, &mut out);
        assert!((out[0] - 3.0).abs() < 1e-5, "clamped to the last column, first row: {out:?}");
    }
}
