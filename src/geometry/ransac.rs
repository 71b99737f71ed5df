use nalgebra::Matrix3;
use serde::Serialize;

use super::{Point, fit_fundamental_weighted, fit_homography_weighted, sampson_distance, transfer_error};
use crate::rng::Rng;

impl std::str::FromStr for GeometryModel {
    type Err = crate::Error;

    fn from_str(s: &str) -> crate::Result<Self> {
        [Self::Fundamental, Self::Homography].into_iter().find(|m| m.name() == s).ok_or_else(|| {
            crate::Error::InvalidArgument(format!("unknown model {s:?}; expected \"fundamental\" or \"homography\""))
        })
    }
}

/// Which two-view model to verify matches with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GeometryModel {
    /// Planar scenes or pure rotation.
    Homography,
    /// General 3-D scenes.
    Fundamental,
}

impl GeometryModel {
    pub fn name(self) -> &'static str {
        match self {
            Self::Homography => "homography",
            Self::Fundamental => "fundamental",
        }
    }

    fn sample_size(self) -> usize {
        match self {
            Self::Homography => 4,
            Self::Fundamental => 8,
        }
    }

    fn fit(self, src: &[Point], dst: &[Point], weights: &[f64]) -> Option<Matrix3<f64>> {
        match self {
            Self::Homography => fit_homography_weighted(src, dst, weights),
            Self::Fundamental => fit_fundamental_weighted(src, dst, weights),
        }
    }

    /// Transfer error in B (homography) or Sampson distance (fundamental), in pixels.
    pub fn error(self, m: &Matrix3<f64>, src: Point, dst: Point) -> f64 {
        match self {
            Self::Homography => transfer_error(m, src, dst),
            Self::Fundamental => sampson_distance(m, src, dst),
        }
    }
}

/// RANSAC settings; `seed` makes runs reproducible.
#[derive(Clone, Debug)]
pub struct Ransac {
    pub model: GeometryModel,
    pub threshold_px: f64,
    pub confidence: f64,
    pub max_iterations: usize,
    pub seed: u64,
}

impl Ransac {
    pub const DEFAULT_MAX_ITERATIONS: usize = 5000;

    pub fn new(model: GeometryModel, threshold_px: f64) -> Self {
        Self { model, threshold_px, confidence: 0.9999, max_iterations: Self::DEFAULT_MAX_ITERATIONS, seed: 0x5eed }
    }
}

/// The best model found and which correspondences agree with it.
#[derive(Clone, Debug)]
pub struct RansacResult {
    pub model: Matrix3<f64>,
    pub inliers: Vec<bool>,
    pub num_inliers: usize,
}

impl Ransac {
    /// Fits the model to `src[i] ↔ dst[i]`; `None` when there are too few correspondences
    /// or no sample gives a model.
    pub fn fit(&self, src: &[Point], dst: &[Point]) -> Option<RansacResult> {
        let n = src.len().min(dst.len());
        let k = self.model.sample_size();
        if n < k {
            return None;
        }
        let mut rng = Rng(self.seed);
        let mut best: Option<(Matrix3<f64>, usize)> = None;
        let mut needed = self.max_iterations;
        let mut sample = Vec::with_capacity(k);
        let (mut s_src, mut s_dst) = (Vec::with_capacity(k), Vec::with_capacity(k));
        let mut iteration = 0;
        while iteration < needed.min(self.max_iterations) {
            iteration += 1;
            sample.clear();
            while sample.len() < k {
                let i = (rng.next_u64() % n as u64) as usize;
                if !sample.contains(&i) {
                    sample.push(i);
                }
            }
            s_src.clear();
            s_dst.clear();
            s_src.extend(sample.iter().map(|&i| src[i]));
            s_dst.extend(sample.iter().map(|&i| dst[i]));
            let Some(m) = self.model.fit(&s_src, &s_dst, &[1.0; 8][..k]) else { continue };
            let count = self.count_inliers(&m, src, dst);
            if best.as_ref().is_none_or(|(_, c)| count > *c) {
                best = Some((m, count));
                needed = iterations_needed(count as f64 / n as f64, k, self.confidence);
            }
        }
        let (model, _) = best?;
        Some(self.polish(model, src, dst))
    }

    /// `model` refitted on its inliers among `src[i] ↔ dst[i]`, then reweighted, as RANSAC
    /// ends.
    pub fn polish(&self, mut model: Matrix3<f64>, src: &[Point], dst: &[Point]) -> RansacResult {
        let n = src.len().min(dst.len());
        // Refit on all inliers a few times: the minimal-sample model is noisy.
        for _ in 0..3 {
            let inl = self.inlier_mask(&model, src, dst);
            let (a, b): (Vec<Point>, Vec<Point>) = (0..n).filter(|&i| inl[i]).map(|i| (src[i], dst[i])).unzip();
            match self.model.fit(&a, &b, &vec![1.0; a.len()]) {
                Some(refit) if self.count_inliers(&refit, src, dst) >= a.len() => model = refit,
                _ => break,
            }
        }
        // Then reweight the inliers (Cauchy, scale two thirds of the threshold), so that those
        // near the threshold pull less on the final model: Oxford HA@1 0.325 -> 0.425.
        let sigma = self.threshold_px * 2.0 / 3.0;
        for _ in 0..if sigma > 0.0 { 5 } else { 0 } {
            let (mut a, mut b, mut w) = (Vec::new(), Vec::new(), Vec::new());
            for i in 0..n {
                let e = self.model.error(&model, src[i], dst[i]);
                if e <= self.threshold_px {
                    a.push(src[i]);
                    b.push(dst[i]);
                    w.push(1.0 / (1.0 + (e / sigma).powi(2)));
                }
            }
            match self.model.fit(&a, &b, &w) {
                Some(refit) => model = refit,
                _ => break,
            }
        }
        let inliers = self.inlier_mask(&model, src, dst);
        let num_inliers = inliers.iter().filter(|&&b| b).count();
        RansacResult { model, inliers, num_inliers }
    }

    fn inlier_mask(&self, m: &Matrix3<f64>, src: &[Point], dst: &[Point]) -> Vec<bool> {
        src.iter().zip(dst).map(|(s, d)| self.model.error(m, *s, *d) <= self.threshold_px).collect()
    }

    fn count_inliers(&self, m: &Matrix3<f64>, src: &[Point], dst: &[Point]) -> usize {
        src.iter().zip(dst).filter(|(s, d)| self.model.error(m, **s, **d) <= self.threshold_px).count()
    }
}

fn iterations_needed(inlier_ratio: f64, k: usize, confidence: f64) -> usize {
    let p_good = inlier_ratio.powi(k as i32);
    if p_good <= 1e-12 {
        return usize::MAX;
    }
    if p_good >= 1.0 {
        return 1;
    }
    ((1.0 - confidence).ln() / (1.0 - p_good).ln()).ceil().max(1.0) as usize
}
