//! Accuracy measures, one definition each, shared by the benchmarks, the tests and training
//! validation.
//!
//! - MMA@t (mean matching accuracy): the share of a pair's matches whose point in image A,
//!   mapped by the ground-truth homography, lies within t px of its match in B (a pair with no
//!   match scores 0), averaged over pairs.
//! - HA@t (homography accuracy): the share of pairs whose estimated homography moves the four
//!   corners of image A by a mean of at most t px from where the ground truth puts them.
//! - AP: average precision of one ranked list; mAP its mean over queries; recall@k the share
//!   of queries with a relevant item in the first k.

use nalgebra::Matrix3;

use crate::geometry::project;

/// MMA thresholds 1..=10 px; HA thresholds 1, 3 and 5 px.
pub const HA_THRESHOLDS: [f64; 3] = [1.0, 3.0, 5.0];

/// Distance from where `h` maps each `p` to its `q`.
pub fn reprojection_errors(h: &Matrix3<f64>, pairs: impl IntoIterator<Item = ([f32; 2], [f32; 2])>) -> Vec<f64> {
    pairs
        .into_iter()
        .map(|(p, q)| {
            let m = project(h, [p[0] as f64, p[1] as f64]);
            (m[0] - q[0] as f64).hypot(m[1] - q[1] as f64)
        })
        .collect()
}

/// Share of `errors` at most `t`; 0 for none.
pub fn share_within(errors: &[f64], t: f64) -> f64 {
    if errors.is_empty() { 0.0 } else { errors.iter().filter(|&&e| e <= t).count() as f64 / errors.len() as f64 }
}

/// Mean distance between the corners of a `width x height` image mapped by `est` and by `gt`.
pub fn corner_error(est: &Matrix3<f64>, gt: &Matrix3<f64>, width: u32, height: u32) -> f64 {
    let (w, h) = (width as f64 - 1.0, height as f64 - 1.0);
    [[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]]
        .iter()
        .map(|&c| {
            let (a, b) = (project(est, c), project(gt, c));
            (a[0] - b[0]).hypot(a[1] - b[1])
        })
        .sum::<f64>()
        / 4.0
}

/// MMA and HA summed over pairs.
#[derive(Clone, Debug, Default)]
pub struct HomographyScores {
    pub pairs: usize,
    mma_sum: [f64; 10],
    ha_count: [usize; 3],
}

impl HomographyScores {
    /// One pair: its matches' reprojection errors and, if a model was found, its corner error.
    pub fn add(&mut self, errors: &[f64], corner_error: Option<f64>) {
        self.pairs += 1;
        for (t, sum) in self.mma_sum.iter_mut().enumerate() {
            *sum += share_within(errors, (t + 1) as f64);
        }
        if let Some(e) = corner_error {
            for (count, t) in self.ha_count.iter_mut().zip(HA_THRESHOLDS) {
                *count += (e <= t) as usize;
            }
        }
    }

    pub fn merge(&mut self, other: &Self) {
        self.pairs += other.pairs;
        self.mma_sum.iter_mut().zip(other.mma_sum).for_each(|(a, b)| *a += b);
        self.ha_count.iter_mut().zip(other.ha_count).for_each(|(a, b)| *a += b);
    }

    /// MMA at `t` px, t in 1..=10.
    pub fn mma(&self, t: usize) -> f64 {
        self.mma_sum[t - 1] / self.pairs.max(1) as f64
    }

    /// HA at 1, 3 or 5 px.
    pub fn ha(&self, t: usize) -> f64 {
        let k = HA_THRESHOLDS.iter().position(|&h| h == t as f64).expect("HA is kept at 1, 3 and 5 px");
        self.ha_count[k] as f64 / self.pairs.max(1) as f64
    }
}

/// Average precision of a ranking (`relevant[i]`: is the item at rank i relevant), with
/// `total_relevant` relevant items in all (those ranked past the list count as missed).
pub fn average_precision(relevant: &[bool], total_relevant: usize) -> f64 {
    if total_relevant == 0 {
        return 0.0;
    }
    let mut hits = 0;
    let mut sum = 0.0;
    for (rank, &r) in relevant.iter().enumerate() {
        if r {
            hits += 1;
            sum += hits as f64 / (rank + 1) as f64;
        }
    }
    sum / total_relevant as f64
}

/// mAP and recall@k over queries, each given as its ranking's relevance and its count of
/// relevant items.
#[derive(Clone, Debug, Default)]
pub struct RetrievalScores {
    pub queries: usize,
    ap_sum: f64,
    hit_at: [usize; 3],
}

impl RetrievalScores {
    pub const RECALL_AT: [usize; 3] = [1, 5, 10];

    pub fn add(&mut self, relevant: &[bool], total_relevant: usize) {
        self.queries += 1;
        self.ap_sum += average_precision(relevant, total_relevant);
        for (hit, k) in self.hit_at.iter_mut().zip(Self::RECALL_AT) {
            *hit += relevant.iter().take(k).any(|&r| r) as usize;
        }
    }

    pub fn map(&self) -> f64 {
        self.ap_sum / self.queries.max(1) as f64
    }

    /// Recall at 1, 5 or 10.
    pub fn recall(&self, k: usize) -> f64 {
        let i = Self::RECALL_AT.iter().position(|&r| r == k).expect("recall is kept at 1, 5 and 10");
        self.hit_at[i] as f64 / self.queries.max(1) as f64
    }
}

/// Each descriptor of `globals` (L2-normalised) a query against all the others, ranked by
/// cosine; `relevant(q, d)` from the labels; queries without a relevant item are skipped.
pub fn rank_each_against_the_rest(globals: &[Vec<f32>], relevant: impl Fn(usize, usize) -> bool) -> RetrievalScores {
    let mut scores = RetrievalScores::default();
    for q in 0..globals.len() {
        let mut ranked: Vec<(f32, bool)> = (0..globals.len())
            .filter(|&d| d != q)
            .map(|d| (crate::features::global::cosine(&globals[q], &globals[d]), relevant(q, d)))
            .collect();
        let total = ranked.iter().filter(|r| r.1).count();
        if total > 0 {
            ranked.sort_by(|a, b| b.0.total_cmp(&a.0));
            scores.add(&ranked.iter().map(|r| r.1).collect::<Vec<_>>(), total);
        }
    }
    scores
}

/// Mean of the accuracy on positives and on negatives, so that an unbalanced set of pairs
/// cannot be won by answering one way.
pub fn balanced_accuracy(verdicts: &[(bool, bool)]) -> f64 {
    let rate = |label: bool| {
        let (n, right) = verdicts
            .iter()
            .filter(|v| v.1 == label)
            .fold((0, 0), |(n, right), v| (n + 1, right + (v.0 == v.1) as usize));
        if n == 0 { 1.0 } else { right as f64 / n as f64 }
    };
    (rate(true) + rate(false)) / 2.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn average_precision_by_hand() {
        // Relevant at ranks 1 and 3 of 2: (1/1 + 2/3) / 2.
        assert!((average_precision(&[true, false, true], 2) - (1.0 + 2.0 / 3.0) / 2.0).abs() < 1e-12);
        // One of the two relevant items never ranked: half the precision sum.
        assert!((average_precision(&[false, true], 2) - 0.25).abs() < 1e-12);
        assert_eq!(average_precision(&[false], 0), 0.0);
        let mut s = RetrievalScores::default();
        s.add(&[false, true, false, false, false, false], 1);
        s.add(&[true, false], 1);
        assert!((s.map() - 0.75).abs() < 1e-12);
        assert_eq!((s.recall(1), s.recall(5)), (0.5, 1.0));
        // Relevant at rank 7: found by recall@10 only.
        s.add(&[false, false, false, false, false, false, true], 1);
        assert_eq!((s.recall(5), s.recall(10)), (2.0 / 3.0, 1.0));
    }

    #[test]
    fn homography_scores_by_hand() {
        let h = Matrix3::new(1.0, 0.0, 2.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0);
        let errors = reprojection_errors(&h, [([0.0, 0.0], [2.0, 0.0]), ([5.0, 5.0], [7.0, 8.0])]);
        assert_eq!(errors, vec![0.0, 3.0]);
        let mut s = HomographyScores::default();
        s.add(&errors, Some(corner_error(&h, &Matrix3::identity(), 10, 10)));
        s.add(&[], None);
        assert_eq!((s.mma(1), s.mma(3)), (0.25, 0.5));
        assert_eq!((s.ha(1), s.ha(3)), (0.0, 0.5));
    }

    #[test]
    fn balanced_accuracy_weighs_both_labels() {
        // All three negatives right, the one positive wrong: 0.5, not 0.75.
        let v = [(false, false), (false, false), (false, false), (false, true)];
        assert_eq!(balanced_accuracy(&v), 0.5);
    }
}
