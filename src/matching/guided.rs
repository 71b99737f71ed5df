//! Guided matching: once a model is verified, each keypoint of A still unmatched looks for its
//! match only where the model puts it, and takes the most similar keypoint there when it
//! clearly beats the others there. Mutual nearest neighbours over the whole photo miss most
//! of these under strong appearance change (day and night): the true match is rarely the most
//! similar keypoint of the whole photo, but often of the few the geometry leaves.

use nalgebra::Matrix3;
use rayon::prelude::*;

use crate::geometry::{GeometryModel, LOCAL_AFFINE_NEIGHBOURS, Linear2, Point, local_affine_at, project};

/// Where a verified model says matches lie.
pub struct Guide<'a> {
    pub kind: GeometryModel,
    pub model: &'a Matrix3<f64>,
    pub threshold_px: f64,
    /// The verified inliers, A's pixels and B's: their local affine maps say where along an
    /// epipolar line a point lands.
    pub src: &'a [Point],
    pub dst: &'a [Point],
}

/// Keypoints of one photo and their L2-normalised descriptors.
pub struct Keypoints<'a> {
    pub points: &'a [[f32; 2]],
    pub descriptors: &'a [f32],
    pub dim: usize,
}

impl Keypoints<'_> {
    fn descriptor(&self, i: usize) -> &[f32] {
        &self.descriptors[i * self.dim..(i + 1) * self.dim]
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct GuidedMatch {
    pub pair: [u32; 2],
    pub similarity: f32,
    /// The local affine map at A's keypoint (A pixels to B pixels), for refining the point.
    pub affine: Linear2,
}

/// The best candidate's descriptor distance must be below this share of the second's.
/// With the search radius, chosen on Oxford verified by a fundamental matrix (a planar scene:
/// the true homography tells a right match from a wrong one along its line) and on
/// sacre_coeur (docs/benchmarks.md, "Guided matching").
const RATIO: f32 = 0.9;
/// A lone candidate is kept at this cosine similarity.
const LONE_SIMILARITY: f32 = 0.8;
/// How far from where the local affine map puts a point its match is searched, in pixels of
/// the network's input.
pub const SEARCH_RADIUS: f64 = 25.0;

/// Guided matches of the keypoints of `a` and `b` that `taken_a` and `taken_b` leave free:
/// candidates in B within `radius_px` of where the local affine map of the nearest inliers
/// puts A's keypoint (the nearest [`LOCAL_AFFINE_NEIGHBOURS`]; for a homography, within the threshold of where it maps it) and within
/// the model's threshold; the most similar of them kept when its descriptor distance is below
/// [`RATIO`] times the second's (a lone candidate when its similarity reaches
/// [`LONE_SIMILARITY`]), and only if no other keypoint of A takes the same one with a higher
/// similarity.
pub fn guided_matches(
    a: &Keypoints,
    b: &Keypoints,
    taken_a: &[bool],
    taken_b: &[bool],
    guide: &Guide,
    radius_px: f64,
) -> Vec<GuidedMatch> {
    if guide.src.len() < 3 || b.points.is_empty() {
        return Vec::new();
    }
    let radius = match guide.kind {
        GeometryModel::Homography => guide.threshold_px,
        GeometryModel::Fundamental => radius_px,
    }
    .max(1.0);
    let grid = Grid::new(b.points, radius);
    let found: Vec<Option<GuidedMatch>> = (0..a.points.len())
        .into_par_iter()
        .map(|i| {
            if taken_a[i] {
                return None;
            }
            let p = [a.points[i][0] as f64, a.points[i][1] as f64];
            let (affine, near) = local_affine_at(guide.src, guide.dst, p, LOCAL_AFFINE_NEIGHBOURS)?;
            let at = match guide.kind {
                GeometryModel::Homography => project(guide.model, p),
                GeometryModel::Fundamental => near,
            };
            let da = a.descriptor(i);
            let (mut best, mut second) = ((-2.0f32, u32::MAX), -2.0f32);
            grid.around(at, radius, |j| {
                let q = b.points[j];
                let off = (q[0] as f64 - at[0]).powi(2) + (q[1] as f64 - at[1]).powi(2);
                if taken_b[j]
                    || off > radius * radius
                    || guide.kind.error(guide.model, p, [q[0] as f64, q[1] as f64]) > guide.threshold_px
                {
                    return;
                }
                let s = crate::features::global::cosine(da, b.descriptor(j));
                if s > best.0 {
                    second = best.0;
                    best = (s, j as u32);
                } else if s > second {
                    second = s;
                }
            });
            let distance = |s: f32| (2.0 - 2.0 * s).max(0.0).sqrt();
            let clear = match second > -2.0 {
                true => distance(best.0) < RATIO * distance(second),
                false => best.0 >= LONE_SIMILARITY,
            };
            (best.1 != u32::MAX && clear).then_some(GuidedMatch {
                pair: [i as u32, best.1],
                similarity: best.0,
                affine,
            })
        })
        .collect();
    // One match per keypoint of B: the most similar.
    let mut owner: Vec<Option<usize>> = vec![None; b.points.len()];
    let found: Vec<GuidedMatch> = found.into_iter().flatten().collect();
    for (k, m) in found.iter().enumerate() {
        let slot = &mut owner[m.pair[1] as usize];
        if slot.is_none_or(|o| found[o].similarity < m.similarity) {
            *slot = Some(k);
        }
    }
    let mut kept: Vec<usize> = owner.into_iter().flatten().collect();
    kept.sort_unstable();
    kept.into_iter().map(|k| found[k].clone()).collect()
}

/// B's keypoints bucketed in square cells, for the ones near a point.
struct Grid {
    cell: f64,
    origin: [f64; 2],
    cols: usize,
    rows: usize,
    cells: Vec<Vec<u32>>,
}

impl Grid {
    fn new(points: &[[f32; 2]], cell: f64) -> Self {
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for p in points {
            for d in 0..2 {
                lo[d] = lo[d].min(p[d] as f64);
                hi[d] = hi[d].max(p[d] as f64);
            }
        }
        let (cols, rows) = (((hi[0] - lo[0]) / cell) as usize + 1, ((hi[1] - lo[1]) / cell) as usize + 1);
        let mut cells = vec![Vec::new(); cols * rows];
        for (j, p) in points.iter().enumerate() {
            let (c, r) = (((p[0] as f64 - lo[0]) / cell) as usize, ((p[1] as f64 - lo[1]) / cell) as usize);
            cells[r * cols + c].push(j as u32);
        }
        Grid { cell, origin: lo, cols, rows, cells }
    }

    /// Calls `visit` with every keypoint within `radius` of `at`.
    fn around(&self, at: Point, radius: f64, mut visit: impl FnMut(usize)) {
        let span = |v: f64, o: f64, n: usize| {
            let lo = ((v - radius - o) / self.cell).floor().max(0.0) as usize;
            let hi = ((v + radius - o) / self.cell).floor();
            (lo, if hi < 0.0 { None } else { Some((hi as usize).min(n - 1)) })
        };
        let ((c0, c1), (r0, r1)) = (span(at[0], self.origin[0], self.cols), span(at[1], self.origin[1], self.rows));
        let (Some(c1), Some(r1)) = (c1, r1) else { return };
        for r in r0..=r1 {
            for c in c0..=c1 {
                for &j in &self.cells[r * self.cols + c] {
                    visit(j as usize);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    fn unit(v: Vec<f32>) -> Vec<f32> {
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.into_iter().map(|x| x / n).collect()
    }

    /// A rectified pair (epipolar lines are rows, `x2ᵀ F x1 = y1 - y2`) over a lattice of A's
    /// keypoints whose disparity grows across the photo. B holds each keypoint's partner
    /// (its descriptor plus noise) and, `decoy_dx` along the same row, a decoy: with A's very
    /// descriptor when `exact`, else with the partner's. Every fifth pair is a verified inlier.
    struct Scene {
        a: (Vec<[f32; 2]>, Vec<f32>),
        b: (Vec<[f32; 2]>, Vec<f32>),
        f: Matrix3<f64>,
        n: usize,
    }

    const DIM: usize = 16;
    const GUIDES: usize = 40;

    fn scene(decoy_dx: f32, exact: bool) -> Scene {
        let mut rng = Rng(7);
        let (mut a, mut b) = ((Vec::new(), Vec::new()), (Vec::new(), Vec::new()));
        for r in 0..12 {
            for c in 0..16 {
                let p = [20.0 + 45.0 * c as f32 + 3.0 * (r % 2) as f32, 20.0 + 40.0 * r as f32];
                let d = unit((0..DIM).map(|_| rng.unit() - 0.5).collect());
                let partner = unit(d.iter().map(|x| x + 0.1 * (rng.unit() - 0.5)).collect());
                let q = [p[0] - (15.0 + 0.05 * p[0]), p[1]];
                a.0.push(p);
                a.1.extend(&d);
                b.0.push(q);
                b.1.extend(&partner);
                b.0.push([q[0] + decoy_dx, q[1]]);
                b.1.extend(if exact { d } else { partner });
            }
        }
        let n = a.0.len();
        Scene { a, b, f: Matrix3::new(0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0), n }
    }

    fn search(s: &Scene) -> Vec<GuidedMatch> {
        let to64 = |p: [f32; 2]| [p[0] as f64, p[1] as f64];
        // Guides spread over the photo.
        let guides: Vec<usize> = (0..s.n).step_by(s.n / GUIDES).collect();
        let src: Vec<Point> = guides.iter().map(|&i| to64(s.a.0[i])).collect();
        let dst: Vec<Point> = guides.iter().map(|&i| to64(s.b.0[2 * i])).collect();
        let mut taken_a = vec![false; s.n];
        let mut taken_b = vec![false; 2 * s.n];
        for &i in &guides {
            taken_a[i] = true;
            taken_b[2 * i] = true;
        }
        let guide = Guide { kind: GeometryModel::Fundamental, model: &s.f, threshold_px: 3.0, src: &src, dst: &dst };
        let a = Keypoints { points: &s.a.0, descriptors: &s.a.1, dim: DIM };
        let b = Keypoints { points: &s.b.0, descriptors: &s.b.1, dim: DIM };
        let found = guided_matches(&a, &b, &taken_a, &taken_b, &guide, 40.0);
        for m in &found {
            assert!(!taken_a[m.pair[0] as usize] && !taken_b[m.pair[1] as usize], "{m:?} was taken");
        }
        found
    }

    #[test]
    fn finds_the_partner_where_the_model_puts_it_and_not_the_decoy_elsewhere_on_its_line() {
        // A decoy 150 px along the row matches A's descriptor exactly: mutual nearest
        // neighbours would take it, the guided search looks near the local affine prediction.
        let s = scene(150.0, true);
        let found = search(&s);
        let free = s.n - s.n.div_ceil(s.n / GUIDES);
        assert_eq!(found.len(), free, "{} of {free} found", found.len());
        for m in &found {
            assert_eq!(m.pair[1], 2 * m.pair[0], "{m:?}: not the partner");
        }
    }

    #[test]
    fn leaves_a_keypoint_whose_candidates_look_alike() {
        // A twin of the partner lies 8 px from it, inside the search: neither beats the other,
        // so the ratio test keeps nothing.
        let s = scene(8.0, false);
        assert!(search(&s).is_empty());
    }
}
