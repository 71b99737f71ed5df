//! What is measured on the held-out photos as training goes: the tuples' accuracy, matching
//! against warped copies, retrieval, and the pairs the verdict is validated on.

use super::*;

/// What the heads are measured against.
#[derive(Clone, Copy, Debug)]
pub(super) struct Baseline {
    pub(super) gem_places: f64,
    pub(super) gem_gps: f64,
    pub(super) teacher_tuple_accuracy: f64,
    pub(super) teacher_warp_mma: f64,
}

/// A held-out photo and its copy under a known homography.
pub(super) struct WarpCheck {
    pub(super) photo: usize,
    pub(super) homography: nalgebra::Matrix3<f64>,
    pub(super) warped: Cached,
}

/// MMA@3 of mutual nearest neighbours between each photo's keypoints and its warped copy's,
/// with the student's descriptors, or the teacher's when `student` is `None`.
pub(super) fn warp_mma(
    checks: &[WarpCheck],
    cache: &[Cached],
    device: &Device,
    student: Option<(&Student, [f32; 2])>,
) -> Result<f64> {
    let mut scores = crate::metrics::HomographyScores::default();
    let describe = |c: &Cached| -> Result<(Vec<f32>, usize)> {
        match student {
            None => Ok((c.teacher.descriptors.clone(), c.teacher.descriptor_dim)),
            Some((s, weights)) => {
                Ok((pollster::block_on(crate::readback::floats(s.describe(c.teacher_on(device), weights)))?, s.dim()))
            }
        }
    };
    let plain = crate::matching::MatchConfig { ratio: None, refine: None };
    for check in checks {
        let (a, b) = (&cache[check.photo], &check.warped);
        let ((da, dim), (db, _)) = (describe(a)?, describe(b)?);
        let corr = pollster::block_on(crate::matching::mutual_nearest(&da, &db, dim, &plain, device))?;
        let pairs = corr.pairs.iter().map(|&[i, j]| (a.teacher.keypoints[i as usize], b.teacher.keypoints[j as usize]));
        scores.add(&crate::metrics::reprojection_errors(&check.homography, pairs), None);
    }
    Ok(scores.mma(3))
}

/// The validation tuples' accuracy with the teacher's own descriptors.
pub(super) fn teacher_tuple_accuracy(tuples: &[Tuple], cache: &[Cached], device: &Device) -> f64 {
    let sim = |a: usize, b: usize| {
        first(loss::matching_similarity(cache[a].teacher_on(device).matmul(cache[b].teacher_on(device).transpose())))
    };
    let wins = tuples.iter().filter(|t| {
        let p = sim(t.query, t.positive);
        t.negatives.iter().all(|&n| sim(t.query, n) < p)
    });
    wins.count() as f64 / tuples.len() as f64
}

/// The held-out photos as two retrieval sets: places, and GPS photos.
pub(super) struct ValidationSets {
    pub(super) places: Vec<usize>,
    pub(super) gps: Vec<usize>,
}

impl ValidationSets {
    pub(super) fn new(photos: &[Photo], val: &[usize]) -> Self {
        let (places, gps) = val.iter().partition(|&&i| matches!(photos[i].label, data::Label::Place(_)));
        Self { places, gps }
    }

    /// mAP of places, mAP of GPS photos, recall@1 of places, from globals of `val` in order.
    pub(super) fn scores(
        &self,
        photos: &[Photo],
        val: &[usize],
        globals: &[Vec<f32>],
    ) -> (RetrievalScores, RetrievalScores) {
        let pick = |set: &[usize]| -> Vec<Vec<f32>> {
            set.iter().map(|i| globals[val.iter().position(|v| v == i).expect("a held-out photo")].clone()).collect()
        };
        (
            retrieval_scores(photos, &self.places, &pick(&self.places)),
            retrieval_scores(photos, &self.gps, &pick(&self.gps)),
        )
    }
}

/// mAP and recall@1/5 of `globals` over `photos` (each a query against the others; relevant:
/// labels that may overlap, i.e. the same place or a GPS point within 40 m).
pub fn retrieval_scores(photos: &[Photo], indices: &[usize], globals: &[Vec<f32>]) -> RetrievalScores {
    rank_each_against_the_rest(globals, |q, d| photos[indices[q]].may_overlap(&photos[indices[d]]))
}

/// Two photos by index.
pub type PhotoPair = (usize, usize);

/// Up to `n` pairs of `photos` (indices `among`) that labels say may overlap (same place) and
/// up to `n` that are of other places, drawn with `seed`.
pub fn validation_pairs(photos: &[Photo], among: &[usize], n: usize, seed: u64) -> (Vec<PhotoPair>, Vec<PhotoPair>) {
    let mut rng = Rng(seed);
    let (mut same, mut other) = (Vec::new(), Vec::new());
    for (x, &i) in among.iter().enumerate() {
        for &j in &among[x + 1..] {
            if photos[i].may_overlap(&photos[j]) {
                same.push((i, j));
            } else if photos[i].is_other_place(&photos[j]) {
                other.push((i, j));
            }
        }
    }
    shuffle(&mut same, rng.next_u64());
    shuffle(&mut other, rng.next_u64());
    same.truncate(n);
    other.truncate(n);
    (same, other)
}
