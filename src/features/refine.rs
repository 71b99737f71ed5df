//! Match-time refinement: a matched point in image B moves to where image A's feature fits
//! best nearby (soft-argmax of the correlation), coarse to fine over the stride-4 and
//! stride-2 maps, as in coarse-to-fine matchers (DFM). Keypoints come from a stride-8 grid,
//! so this recovers the relative localisation that the grid loses.

use std::cell::RefCell;

use serde::{Deserialize, Serialize};

use super::local::{dot, normalize, sample_bilinear};
use crate::geometry::Linear2;

/// Unit-length features of one photo at one stride (HWC, channels last) and how its cells map
/// to original pixels.
#[derive(Clone, Debug, Default)]
pub struct FineMap {
    pub data: Vec<f32>,
    pub channels: usize,
    pub height: usize,
    pub width: usize,
    /// Network pixels per cell (a power of two).
    pub stride: usize,
    /// Original pixels per network pixel, per axis.
    pub scale: [f64; 2],
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RefineConfig {
    /// Search radius in cells of each level.
    pub radius: isize,
    /// Spacing of the candidate positions in cells (1/k), centred on the guess itself: a grid
    /// of whole cells around the rounded guess would pull every point to a cell centre.
    #[serde(default = "default_step")]
    pub step: f32,
    /// Soft-argmax temperature on (patch-averaged) cosine similarities, at the finer levels.
    pub temperature: f32,
    /// The same at the first level (the teacher descriptor), whose similarities are sharper.
    #[serde(default = "default_coarse_temperature")]
    pub coarse_temperature: f32,
    /// Correlate (2 patch + 1)² cells around each point rather than one: a single fine
    /// feature is too ambiguous to localise by.
    #[serde(default = "default_patch")]
    pub patch: usize,
    /// How many levels to use, coarse first (teacher at the local stride, stride 4, stride 2).
    #[serde(default = "default_levels")]
    pub levels: usize,
    /// After a first model, refine its inliers again with A's patches mapped through the local
    /// affine map of their neighbours (`pipeline::Ur2kid::match_features`).
    #[serde(default = "default_guided")]
    pub guided: bool,
}

impl Default for RefineConfig {
    fn default() -> Self {
        Self {
            radius: 1,
            step: default_step(),
            temperature: 0.05,
            coarse_temperature: default_coarse_temperature(),
            patch: default_patch(),
            levels: default_levels(),
            guided: default_guided(),
        }
    }
}

fn default_step() -> f32 {
    0.5
}

fn default_coarse_temperature() -> f32 {
    0.01
}

fn default_patch() -> usize {
    2
}

fn default_levels() -> usize {
    3
}

fn default_guided() -> bool {
    true
}

impl FineMap {
    /// Original pixel -> fractional cell (a stride-s cell g sits at network pixel s*g + s - 1).
    fn to_cell(&self, p: [f32; 2]) -> [f32; 2] {
        let s = self.stride as f64;
        let net = |v: f32, k: f64| (v as f64 + 0.5) / k - 0.5;
        let cell = |n: f64| ((n - (s - 1.0)) / s) as f32;
        [cell(net(p[0], self.scale[0])), cell(net(p[1], self.scale[1]))]
    }

    fn to_original(&self, c: [f32; 2]) -> [f32; 2] {
        let s = self.stride as f64;
        let net = |g: f32| s * g as f64 + s - 1.0;
        let orig = |n: f64, s: f64| ((n + 0.5) * s - 0.5) as f32;
        [orig(net(c[0]), self.scale[0]), orig(net(c[1]), self.scale[1])]
    }

    /// Unit-length samples at `at(x, y)` for x and y in `-half..=half`, row by row, into `out`.
    #[inline(always)]
    fn sample_square(&self, half: isize, at: impl Fn(f32, f32) -> [f32; 2], out: &mut Vec<f32>) {
        let side = (2 * half + 1) as usize;
        out.resize(side * side * self.channels, 0.0);
        let mut samples = out.chunks_exact_mut(self.channels);
        for y in -half..=half {
            for x in -half..=half {
                self.sample_into(at(x as f32, y as f32), samples.next().expect("side² samples"));
            }
        }
    }

    /// The bilinear sample at `cell`, written into `out` (`channels` long).
    #[inline(always)]
    fn sample_into(&self, cell: [f32; 2], out: &mut [f32]) {
        sample_bilinear(&self.data, self.channels, self.height, self.width, cell[0], cell[1], out);
        normalize(out);
    }
}

/// Moves `q` (in B, original pixels) level by level, coarse to fine, to where A's features
/// around `p` correlate best. `affine` (A pixels -> B pixels, row-major 2x2), when known, maps
/// A's patch onto B, so that rotated or rescaled patches still line up.
pub fn refine_point(
    a: &[FineMap],
    p: [f32; 2],
    b: &[FineMap],
    q: [f32; 2],
    config: &RefineConfig,
    affine: Option<Linear2>,
) -> [f32; 2] {
    // Every sample is written before it is read, so a thread's buffers serve all its points
    // (fresh ones zeroed about 100 KB a point and level, a visible memset in the profile).
    thread_local! {
        static SCRATCH: RefCell<Scratch> = RefCell::default();
    }
    SCRATCH.with_borrow_mut(|scratch| {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512dq") {
            // SAFETY: this CPU has AVX-512F and DQ.
            return unsafe { refine_point_avx512(a, p, b, q, config, affine, scratch) };
        }
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: this CPU has AVX2.
            return unsafe { refine_point_avx2(a, p, b, q, config, affine, scratch) };
        }
        refine_point_portable::<false>(a, p, b, q, config, affine, scratch)
    })
}

/// A's patch and B's lattice of samples, reused from point to point.
#[derive(Default)]
struct Scratch {
    patch: Vec<f32>,
    lattice: Vec<f32>,
}

/// The same code with 8-wide vectors (no FMA, so the sums round as the portable build's).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn refine_point_avx2(
    a: &[FineMap],
    p: [f32; 2],
    b: &[FineMap],
    q: [f32; 2],
    config: &RefineConfig,
    affine: Option<Linear2>,
    scratch: &mut Scratch,
) -> [f32; 2] {
    refine_point_portable::<false>(a, p, b, q, config, affine, scratch)
}

/// The same with 16-wide vectors: two candidates' dots in one register ([`add_dots_avx512`]),
/// the same sums in the same order, so the same points to the bit.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq")]
fn refine_point_avx512(
    a: &[FineMap],
    p: [f32; 2],
    b: &[FineMap],
    q: [f32; 2],
    config: &RefineConfig,
    affine: Option<Linear2>,
    scratch: &mut Scratch,
) -> [f32; 2] {
    refine_point_portable::<true>(a, p, b, q, config, affine, scratch)
}

/// `WIDE`: in the AVX-512 build only.
#[inline(always)]
fn refine_point_portable<const WIDE: bool>(
    a: &[FineMap],
    p: [f32; 2],
    b: &[FineMap],
    q: [f32; 2],
    config: &RefineConfig,
    affine: Option<Linear2>,
    scratch: &mut Scratch,
) -> [f32; 2] {
    // Plain loops: an iterator adapter's fold would be a function of its own, compiled
    // without the AVX2 build's features.
    let mut q = q;
    for (i, (la, lb)) in a.iter().zip(b).take(config.levels).enumerate() {
        let temperature = if i == 0 { config.coarse_temperature } else { config.temperature };
        let warp = affine.and_then(|m| inverse_cell_warp(la, lb, m));
        q = refine_level::<WIDE>(la, p, lb, q, config, temperature, warp, scratch);
    }
    q
}

/// The inverse of a pixel map from A to B, as a map from B's cell offsets to A's at one level;
/// `None` where the map is degenerate.
fn inverse_cell_warp(a: &FineMap, b: &FineMap, m: Linear2) -> Option<[f32; 4]> {
    let det = m[0] * m[3] - m[1] * m[2];
    if det.abs() < 1e-9 {
        return None;
    }
    let inv = [m[3] / det, -m[1] / det, -m[2] / det, m[0] / det];
    let (sa, sb) = (a.stride as f64, b.stride as f64);
    let (ax, ay) = (sa * a.scale[0], sa * a.scale[1]);
    let (bx, by) = (sb * b.scale[0], sb * b.scale[1]);
    let w = [inv[0] * bx / ax, inv[1] * by / ax, inv[2] * bx / ay, inv[3] * by / ay].map(|v| v as f32);
    w.iter().all(|v| v.is_finite()).then_some(w)
}

/// One level: the soft-argmax of the patch correlation within the search window. A's patch is
/// sampled where `warp` (B cell offsets -> A cell offsets) puts each of B's patch cells, so B
/// keeps one lattice for every candidate and its patch. Returns `q` unchanged when the window
/// is off the map.
#[inline(always)]
#[allow(clippy::too_many_arguments)] // a level's inputs, and the scratch buffers
fn refine_level<const WIDE: bool>(
    a: &FineMap,
    p: [f32; 2],
    b: &FineMap,
    q: [f32; 2],
    config: &RefineConfig,
    temperature: f32,
    warp: Option<[f32; 4]>,
    scratch: &mut Scratch,
) -> [f32; 2] {
    let per_cell = (1.0 / config.step.max(0.05)).round().max(1.0) as isize;
    let step = 1.0 / per_cell as f32;
    let n = config.radius.max(0) * per_cell;
    let patch = config.patch as isize;
    let pa = a.to_cell(p);
    let [w0, w1, w2, w3] = warp.unwrap_or([1.0, 0.0, 0.0, 1.0]);
    let (ca, cb) = (a.channels, b.channels);
    let patch_side = (2 * patch + 1) as usize;
    let da = &mut scratch.patch;
    a.sample_square(patch, |x, y| [pa[0] + w0 * x + w1 * y, pa[1] + w2 * x + w3 * y], da);
    let c = b.to_cell(q);
    let m = n + patch * per_cell;
    let side = (2 * m + 1) as usize;
    let lattice = &mut scratch.lattice;
    b.sample_square(m, |x, y| [c[0] + x * step, c[1] + y * step], lattice);
    // Each candidate's sum over the patch, cell by cell in the order the sums always took; a
    // cell's dots with one row of candidates read consecutive lattice samples.
    let row = (2 * n + 1) as usize;
    let mut sums = vec![0f32; row * row];
    let mut cell = 0;
    for oy in -patch..=patch {
        for ox in -patch..=patch {
            let d = &da[cell * ca..(cell + 1) * ca];
            let x0 = (ox * per_cell - n + m) as usize;
            for (iy, out) in sums.chunks_exact_mut(row).enumerate() {
                let y = (iy as isize - n + oy * per_cell + m) as usize;
                let first = (y * side + x0) * cb;
                let vectors = &lattice[first..first + row * cb];
                #[cfg(target_arch = "x86_64")]
                if WIDE {
                    // SAFETY: `WIDE` is only set in the AVX-512 build.
                    unsafe { add_dots_avx512(d, vectors, out) };
                    continue;
                }
                add_dots(d, vectors, out);
            }
            cell += 1;
        }
    }
    let patch_cells = (patch_side * patch_side) as f32;
    let (max_x, max_y) = ((b.width - 1) as f32, (b.height - 1) as f32);
    let mut scores = Vec::with_capacity(row * row);
    for (iy, sums) in (-n..=n).zip(sums.chunks_exact(row)) {
        for (ix, s) in (-n..=n).zip(sums) {
            let (x, y) = (c[0] + ix as f32 * step, c[1] + iy as f32 * step);
            if (0.0..=max_x).contains(&x) && (0.0..=max_y).contains(&y) {
                scores.push((x, y, s / patch_cells));
            }
        }
    }
    let Some(best) = scores.iter().map(|s| s.2).reduce(f32::max) else { return q };
    let (mut sw, mut sx, mut sy) = (0f32, 0f32, 0f32);
    for &(x, y, s) in &scores {
        let w = ((s - best) / temperature).exp();
        sw += w;
        sx += w * x;
        sy += w * y;
    }
    b.to_original([sx / sw, sy / sw])
}

/// Adds `dot(d, v)` to `out[k]` for the k-th of the consecutive vectors `v` of `vectors`.
#[inline(always)]
fn add_dots(d: &[f32], vectors: &[f32], out: &mut [f32]) {
    for (o, v) in out.iter_mut().zip(vectors.chunks_exact(d.len())) {
        *o += dot(d, v);
    }
}

/// [`add_dots`] two vectors at a time, each one's eight partial sums in one half of a 16-wide
/// register: the products and sums of [`dot`] in its order.
///
/// # Safety
/// The CPU has AVX-512F and DQ.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq")]
#[inline]
unsafe fn add_dots_avx512(d: &[f32], vectors: &[f32], out: &mut [f32]) {
    use super::local::finish_dot;
    use std::arch::x86_64::*;
    let n = d.len();
    if !n.is_multiple_of(8) || n == 0 {
        return add_dots(d, vectors, out);
    }
    let mut pairs = out.chunks_exact_mut(2);
    for (o, v) in (&mut pairs).zip(vectors.chunks_exact(2 * n)) {
        let mut acc = _mm512_setzero_ps();
        for j in (0..n).step_by(8) {
            // SAFETY: lanes j..j + 8 lie in `d` and in both vectors of `v` (n is a multiple of 8).
            let (dj, first, second) = unsafe {
                (
                    _mm256_loadu_ps(d.as_ptr().add(j)),
                    _mm256_loadu_ps(v.as_ptr().add(j)),
                    _mm256_loadu_ps(v.as_ptr().add(n + j)),
                )
            };
            let both = _mm512_insertf32x8::<1>(_mm512_castps256_ps512(first), second);
            let dd = _mm512_insertf32x8::<1>(_mm512_castps256_ps512(dj), dj);
            acc = _mm512_add_ps(acc, _mm512_mul_ps(dd, both));
        }
        let mut lanes = [0f32; 16];
        // SAFETY: `lanes` holds 16 floats.
        unsafe { _mm512_storeu_ps(lanes.as_mut_ptr(), acc) };
        let (low, high) = lanes.split_at(8);
        // `dot`'s tail when n is a multiple of 8: an empty sum.
        let tail: f32 = std::iter::empty::<f32>().sum();
        o[0] += finish_dot(low.try_into().expect("8 lanes"), tail);
        o[1] += finish_dot(high.try_into().expect("8 lanes"), tail);
    }
    let done = out.len() / 2 * 2;
    add_dots(d, &vectors[done * n..], &mut out[done..]);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One-hot-ish features: channel k peaks at cell k of a row, so correlation is sharp.
    fn map(shift: usize) -> FineMap {
        let (c, h, w) = (12, 3, 12);
        let mut data = vec![0f32; c * h * w];
        for k in 0..c {
            for y in 0..h {
                for x in 0..w {
                    let dist = (x as f32 - (k + shift) as f32).abs();
                    data[(y * w + x) * c + k] = (-dist * dist).exp();
                }
            }
        }
        // Unit length per cell, as extraction stores it.
        for y in 0..h {
            for x in 0..w {
                let n: f32 = (0..c).map(|k| data[(y * w + x) * c + k].powi(2)).sum::<f32>().sqrt();
                (0..c).for_each(|k| data[(y * w + x) * c + k] /= n);
            }
        }
        FineMap { data, channels: c, height: h, width: w, stride: 4, scale: [1.0, 1.0] }
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn the_wide_dots_are_the_dots_to_the_bit() {
        if !(std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512dq")) {
            eprintln!("this CPU has no AVX-512: nothing to compare");
            return;
        }
        let mut rng = crate::rng::Rng(3);
        // Channels of the three levels and one that is no multiple of 8; odd and even counts.
        for (n, count) in [(152, 9), (24, 10), (16, 1), (12, 5)] {
            let d: Vec<f32> = (0..n).map(|_| rng.unit() - 0.5).collect();
            let vectors: Vec<f32> = (0..n * count).map(|_| rng.unit() - 0.5).collect();
            let start: Vec<f32> = (0..count).map(|_| rng.unit()).collect();
            let (mut want, mut got) = (start.clone(), start);
            add_dots(&d, &vectors, &mut want);
            // SAFETY: checked above.
            unsafe { add_dots_avx512(&d, &vectors, &mut got) };
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&got), bits(&want), "{n} channels, {count} vectors");
        }
    }

    #[test]
    fn moves_the_point_onto_the_matching_cell() {
        let (a, b) = (map(0), map(1));
        // A's feature at cell 4 is B's at cell 5: B's guess at cell 6 moves back to about 5.
        let p = a.to_original([4.0, 1.0]);
        let q = b.to_original([6.0, 1.0]);
        let config = RefineConfig { radius: 2, step: 1.0, patch: 0, levels: 1, ..Default::default() };
        let r = refine_level::<false>(&a, p, &b, q, &config, 0.01, None, &mut Scratch::default());
        let cell = b.to_cell(r);
        assert!((cell[0] - 5.0).abs() < 0.1 && (cell[1] - 1.0).abs() < 0.1, "{cell:?}");
        // Cells map to network pixels 4g + 3.
        assert_eq!(a.to_original([0.0, 0.0]), [3.0, 3.0]);
    }

    /// A smooth random field sampled on a grid shifted by `shift` cells.
    fn field(shift: [f32; 2]) -> FineMap {
        let (c, h, w) = (16, 24, 24);
        let mut state = 7u64;
        let mut rand = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 33) as f32 / (1u64 << 31) as f32
        };
        let waves: Vec<[f32; 3]> = (0..c).map(|_| [rand() * 1.2 - 0.6, rand() * 1.2 - 0.6, rand() * 6.3]).collect();
        let mut data = vec![0f32; c * h * w];
        for (k, [fx, fy, phase]) in waves.iter().enumerate() {
            for y in 0..h {
                for x in 0..w {
                    let (u, v) = (x as f32 + shift[0], y as f32 + shift[1]);
                    data[(y * w + x) * c + k] = (fx * u + fy * v + phase).sin();
                }
            }
        }
        FineMap { data, channels: c, height: h, width: w, stride: 4, scale: [1.0, 1.0] }
    }

    #[test]
    fn patch_correlation_recovers_a_subcell_shift() {
        // B's cell g shows A's cell g + shift, so A's point at cell 11 is B's 11 - shift.
        let shift = [0.6, -0.3];
        let (a, b) = (field([0.0, 0.0]), field(shift));
        let p = a.to_original([11.0, 11.0]);
        let truth = [11.0 - shift[0], 11.0 - shift[1]];
        let guess = b.to_original([truth[0] + 0.8, truth[1] - 0.7]);
        for patch in [0, 2] {
            let config = RefineConfig { patch, temperature: 0.002, ..Default::default() };
            let cell = b.to_cell(refine_level::<false>(
                &a,
                p,
                &b,
                guess,
                &config,
                config.temperature,
                None,
                &mut Scratch::default(),
            ));
            let err = ((cell[0] - truth[0]).powi(2) + (cell[1] - truth[1]).powi(2)).sqrt();
            assert!(err < 0.3, "patch {patch}: {cell:?} vs {truth:?}");
        }
    }

    #[test]
    fn the_warp_maps_b_cells_to_a_cells_through_the_inverse_pixel_map() {
        let map = |stride, scale| FineMap { stride, scale, ..Default::default() };
        // A: 4 px cells; B: 4 px wide and 2 px tall cells (stride 2, x scale 2).
        let (a, b) = (map(4, [1.0, 1.0]), map(2, [2.0, 1.0]));
        // A -> B turns by 90°: B's cell (1, 0), 4 px right, is 4 px up in A, A's cell (0, -1);
        // B's cell (0, 1), 2 px down, is 2 px right in A, half of A's cell.
        let w = inverse_cell_warp(&a, &b, [0.0, -1.0, 1.0, 0.0]).unwrap();
        let apply = |x: f32, y: f32| [w[0] * x + w[1] * y, w[2] * x + w[3] * y];
        assert_eq!(apply(1.0, 0.0), [0.0, -1.0]);
        assert_eq!(apply(0.0, 1.0), [0.5, 0.0]);
        assert!(inverse_cell_warp(&a, &b, [1.0, 2.0, 2.0, 4.0]).is_none(), "a singular map has no inverse");
    }
}
