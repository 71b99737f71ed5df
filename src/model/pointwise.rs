//! The 1x1 layers for the CPU backends, as calls of burn-flex's own GEMM on the maps' buffers
//! (natively its AVX-512 or AVX2 kernels, in wasm its simd128 one). burn-flex zeroes each
//! output, multiplies, and adds the bias in a second pass; a block's residual is a third. Here
//! the expanding layer's output is written once, unbiased (its bias joins the depthwise pass),
//! and the projecting layer accumulates onto its bias, or onto the block's input itself when
//! there is a residual.

use std::mem::MaybeUninit;

use rayon::prelude::*;

/// `out + weight · x` for each image, `x` as `[n, cin, hw]`, `weight` as `[cout, cin]`; an
/// empty `out` stands for zeros (its values are then written once, never read).
pub fn product(x: &[f32], weight: &[f32], [n, cin, cout, hw]: [usize; 4], mut out: Vec<f32>) -> Vec<f32> {
    let len = n * cout * hw;
    let read = !out.is_empty();
    assert!(x.len() == n * cin * hw && weight.len() == cout * cin && (!read || out.len() == len));
    out.reserve_exact(len - out.len());
    let dst: &mut [MaybeUninit<f32>] = match read {
        // SAFETY: f32 is plain data; the initialised values are read as themselves.
        true => unsafe { std::slice::from_raw_parts_mut(out.as_mut_ptr().cast(), len) },
        false => &mut out.spare_capacity_mut()[..len],
    };
    for (x, dst) in x.chunks_exact(cin * hw).zip(dst.chunks_exact_mut(cout * hw)) {
        let dst = Columns(dst.as_mut_ptr().cast::<f32>());
        in_column_blocks(cout * cin * hw, hw, |first, cols| {
            // SAFETY: the three matrices lie in these slices with the strides given (row-major
            // [cout, hw], [cout, cin], [cin, hw]), here columns first..first + cols of dst and x;
            // blocks write disjoint columns; without `read` gemm writes every value of them.
            unsafe {
                accumulate(
                    dst.at(first),
                    hw,
                    read,
                    weight.as_ptr(),
                    [cin, 1],
                    x.as_ptr().add(first),
                    hw,
                    [cout, cols, cin],
                )
            };
        });
    }
    // SAFETY: all `len` values are initialised (read, or written by gemm).
    unsafe { out.set_len(len) };
    out
}

/// Column blocks are whole multiples of this (gemm's widest register tile, 16 on AVX-512).
const COLUMNS: usize = 16;

/// A matrix's first value, shared by the tasks that write its disjoint column blocks.
#[derive(Clone, Copy)]
struct Columns(*mut f32);
// SAFETY: the blocks of `in_column_blocks` write disjoint columns.
unsafe impl Send for Columns {}
// SAFETY: as for `Send`: no two tasks write the same column.
unsafe impl Sync for Columns {}

impl Columns {
    fn at(self, column: usize) -> *mut f32 {
        self.0.wrapping_add(column)
    }
}

/// `out` (or zeros, where empty) plus `bias` along each image's `[cout, hw]` planes.
pub fn add_bias(mut out: Vec<f32>, bias: &[f32], [n, cout, hw]: [usize; 3]) -> Vec<f32> {
    if out.is_empty() {
        out.reserve_exact(n * cout * hw);
        for _ in 0..n {
            for &b in bias {
                out.extend(std::iter::repeat_n(b, hw));
            }
        }
        return out;
    }
    for (plane, &b) in out.chunks_exact_mut(hw).zip(bias.iter().cycle()) {
        plane.iter_mut().for_each(|v| *v += b);
    }
    out
}

/// `f(first, cols)` over blocks of the `n` columns of a product of `macs` multiply-accumulates,
/// one block per thread from burn-flex's own threshold for threading a GEMM (192³), else one
/// block. Each block is a single-threaded gemm: gemm's own threads fork and join for every
/// block they pack, and in wasm, where a waiting worker sleeps in `Atomics.wait`, two threads
/// then ran the network no faster than one.
fn in_column_blocks(macs: usize, n: usize, f: impl Fn(usize, usize) + Sync) {
    if n == 0 {
        return;
    }
    let parts = match macs >= 192 * 192 * 192 {
        true => rayon::current_num_threads().min(n.div_ceil(COLUMNS)),
        false => 1,
    };
    let width = n.div_ceil(parts).next_multiple_of(COLUMNS).min(n);
    (0..n.div_ceil(width)).into_par_iter().for_each(|block| f(block * width, width.min(n - block * width)));
}

/// `dst = lhs · rhs`, or `dst += lhs · rhs` where `read`, on this thread: `dst` is `m` x `n` and
/// `rhs` `k` x `n`, both with contiguous rows `dst_rs` and `rhs_rs` apart, `lhs` is `m` x `k`
/// with the strides `[row, column]`.
///
/// # Safety
/// The three matrices lie in valid memory with those strides; without `read` `dst` is written,
/// never read.
#[allow(clippy::too_many_arguments)]
unsafe fn accumulate(
    dst: *mut f32,
    dst_rs: usize,
    read: bool,
    lhs: *const f32,
    [lhs_rs, lhs_cs]: [usize; 2],
    rhs: *const f32,
    rhs_rs: usize,
    [m, n, k]: [usize; 3],
) {
    let [dst_rs, lhs_rs, lhs_cs, rhs_rs] = [dst_rs, lhs_rs, lhs_cs, rhs_rs].map(|s| s as isize);
    // SAFETY: as the caller promises.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs,
            read,
            lhs,
            lhs_cs,
            lhs_rs,
            rhs,
            1,
            rhs_rs,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// `bias + conv3x3(x)` at stride 1 with one zero of padding, `x` one image `[cin, h, w]`,
/// `weight` as burn's `[cout, cin, 3, 3]`: nine GEMM calls, one per tap, each reading a shifted
/// view of one zero-padded copy of `x` (no patch matrix) into rows of `w + 2` values, whose last
/// two are dropped at the end.
pub fn conv3x3(x: &[f32], weight: &[f32], bias: &[f32], [cin, cout, h, w]: [usize; 4]) -> Vec<f32> {
    assert!(x.len() == cin * h * w && weight.len() == cout * cin * 9 && bias.len() == cout);
    let (ph, pw) = (h + 2, w + 2);
    let mut padded = vec![0f32; cin * ph * pw];
    for (plane, src) in padded.chunks_exact_mut(ph * pw).zip(x.chunks_exact(h * w)) {
        for (row, src) in plane.chunks_exact_mut(pw).skip(1).zip(src.chunks_exact(w)) {
            row[1..=w].copy_from_slice(src);
        }
    }
    let span = h * pw;
    let mut wide: Vec<f32> = bias.iter().flat_map(|&b| std::iter::repeat_n(b, span)).collect();
    // The last row's two extra values would read past the padded copy; they are dropped anyway.
    let n = span - 2;
    let dst = Columns(wide.as_mut_ptr());
    in_column_blocks(9 * cout * cin * n, n, |first, cols| {
        for tap in 0..9 {
            let (ky, kx) = (tap / 3, tap % 3);
            // SAFETY: dst is [cout, span] row-major, here its columns first..first + cols, which
            // no other block writes; tap's weights are element (o, c) at (o * cin + c) * 9 + tap;
            // the view of `padded` is [cin, n] with rows a plane apart, and its last value,
            // (cin - 1) * ph * pw + 2 * pw + 2 + n - 1, is the copy's last one.
            unsafe {
                let lhs = weight.as_ptr().add(tap);
                let rhs = padded.as_ptr().add(ky * pw + kx + first);
                accumulate(dst.at(first), span, true, lhs, [cin * 9, 9], rhs, ph * pw, [cout, cols, cin])
            };
        }
    });
    let mut out = Vec::with_capacity(cout * h * w);
    for row in wide.chunks_exact(pw) {
        out.extend_from_slice(&row[..w]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Large enough for column blocks (the ragged last one too), against the convolution's sum.
    #[test]
    fn the_3x3_convolution_in_column_blocks_is_the_convolution() {
        let mut rng = crate::rng::Rng(4);
        let [cin, cout, h, w] = [32, 48, 21, 67];
        let x: Vec<f32> = (0..cin * h * w).map(|_| rng.unit() - 0.5).collect();
        let weight: Vec<f32> = (0..cout * cin * 9).map(|_| rng.unit() - 0.5).collect();
        let bias: Vec<f32> = (0..cout).map(|_| rng.unit()).collect();
        let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap();
        let got = pool.install(|| conv3x3(&x, &weight, &bias, [cin, cout, h, w]));
        for o in 0..cout {
            for y in 0..h {
                for xo in 0..w {
                    let mut want = bias[o];
                    for c in 0..cin {
                        for tap in 0..9 {
                            let (iy, ix) = ((y + tap / 3) as isize - 1, (xo + tap % 3) as isize - 1);
                            if (0..h as isize).contains(&iy) && (0..w as isize).contains(&ix) {
                                want += weight[(o * cin + c) * 9 + tap] * x[(c * h + iy as usize) * w + ix as usize];
                            }
                        }
                    }
                    let got = got[(o * h + y) * w + xo];
                    assert!((got - want).abs() < 1e-4, "({o}, {y}, {xo}): {got} against {want}");
                }
            }
        }
        let single = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        assert_eq!(single.install(|| conv3x3(&x, &weight, &bias, [cin, cout, h, w])), got);
    }

    /// Large enough to be split into column blocks (on more than one thread), with a ragged
    /// last block, two images, and onto an existing `out`.
    #[test]
    fn the_product_in_column_blocks_is_the_product() {
        let mut rng = crate::rng::Rng(3);
        let ([n, cin, cout, hw], threads) = ([2, 40, 200, 1003], 3);
        let x: Vec<f32> = (0..n * cin * hw).map(|_| rng.unit() - 0.5).collect();
        let weight: Vec<f32> = (0..cout * cin).map(|_| rng.unit() - 0.5).collect();
        let start: Vec<f32> = (0..n * cout * hw).map(|_| rng.unit()).collect();
        let mut want = start.clone();
        for image in 0..n {
            for o in 0..cout {
                for c in 0..cin {
                    let w = weight[o * cin + c];
                    for p in 0..hw {
                        want[(image * cout + o) * hw + p] += w * x[(image * cin + c) * hw + p];
                    }
                }
            }
        }
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        let (onto, fresh) = pool.install(|| {
            (
                product(&x, &weight, [n, cin, cout, hw], start.clone()),
                product(&x, &weight, [n, cin, cout, hw], Vec::new()),
            )
        });
        for (i, (&got, &want)) in onto.iter().zip(&want).enumerate() {
            assert!((got - want).abs() < 1e-4, "value {i}: {got} against {want}");
        }
        for ((&got, &want), &start) in fresh.iter().zip(&want).zip(&start) {
            assert!((got - (want - start)).abs() < 1e-4, "{got} against {}", want - start);
        }
        // One block or three: the same sums, to the bit.
        let single = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        assert_eq!(single.install(|| product(&x, &weight, [n, cin, cout, hw], Vec::new())), fresh);
    }
}
