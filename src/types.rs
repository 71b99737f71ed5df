//! The data the pipeline makes and every entry point passes around: a photo's features, and
//! the verified matches of a pair. Below the pipeline, so that the index, the views, training
//! and the bindings read them without depending on the orchestrator.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::features::refine::FineMap;
use crate::geometry::GeometryModel;
use crate::matching;

/// What is kept and sent of a photo: keypoints in original pixels (x right, y down, origin
/// at the centre of the top-left pixel), their descriptors and the global descriptor.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SparseFeatures {
    pub width: u32,
    pub height: u32,
    pub keypoints: Vec<[f32; 2]>,
    pub scores: Vec<f32>,
    /// Row-major, `keypoints.len() x descriptor_dim`, rows L2-normalised.
    pub descriptors: Vec<f32>,
    pub descriptor_dim: usize,
    /// L2-normalised global descriptor for retrieval.
    pub global: Vec<f32>,
}

impl SparseFeatures {
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    pub fn descriptor(&self, i: usize) -> &[f32] {
        &self.descriptors[i * self.descriptor_dim..(i + 1) * self.descriptor_dim]
    }

    /// Refuses features that were not made by an extractor: sizes that disagree, values that
    /// are not finite, a missing global descriptor.
    pub fn check(&self) -> Result<()> {
        let bad = |m: String| Err(Error::InvalidArgument(format!("features: {m}")));
        let n = self.len();
        if self.width == 0 || self.height == 0 {
            return bad(format!("the photo's size is {}x{}", self.width, self.height));
        }
        if !(1..=Self::MAX_DIM).contains(&self.descriptor_dim) || self.descriptors.len() != n * self.descriptor_dim {
            return bad(format!(
                "{} descriptor values for {n} keypoints of dimension {} (1..={})",
                self.descriptors.len(),
                self.descriptor_dim,
                Self::MAX_DIM
            ));
        }
        if self.scores.len() != n {
            return bad(format!("{} scores for {n} keypoints", self.scores.len()));
        }
        if !(1..=Self::MAX_DIM).contains(&self.global.len()) {
            return bad(format!("a global descriptor of {} values", self.global.len()));
        }
        let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
        if !(finite(self.keypoints.as_flattened())
            && finite(&self.scores)
            && finite(&self.descriptors)
            && finite(&self.global))
        {
            return bad("values that are not finite numbers".into());
        }
        Ok(())
    }

    /// Descriptors longer than this are no extractor's.
    pub const MAX_DIM: usize = 4096;

    /// Reads a [`FeaturesFile`], checked with [`SparseFeatures::check`].
    pub fn from_json(text: &[u8]) -> Result<Self> {
        let file: FeaturesFile =
            serde_json::from_slice(text).map_err(|e| Error::Damaged(format!("features JSON: {e}")))?;
        let descriptor_dim = file.descriptors.first().map_or(1, |d| d.len());
        if file.descriptors.iter().any(|d| d.len() != descriptor_dim) {
            return Err(Error::Damaged("features JSON: descriptors of different lengths".into()));
        }
        let features = Self {
            width: file.width,
            height: file.height,
            keypoints: file.keypoints,
            scores: file.scores,
            descriptors: file.descriptors.concat(),
            descriptor_dim,
            global: file.global,
        };
        features.check()?;
        Ok(features)
    }
}

/// The features file that `ur2kid extract` writes and `match` and `index` read (JSON):
/// `keypoints` as `[x, y]` pairs, `descriptors` one array a keypoint; `timings` is written
/// and not needed to read it back.
#[derive(Serialize, Deserialize)]
pub struct FeaturesFile {
    pub width: u32,
    pub height: u32,
    pub keypoints: Vec<[f32; 2]>,
    pub scores: Vec<f32>,
    pub descriptors: Vec<Vec<f32>>,
    pub global: Vec<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timings: Option<ExtractTimings>,
}

impl From<&Features> for FeaturesFile {
    fn from(f: &Features) -> Self {
        let s = &f.sparse;
        FeaturesFile {
            width: s.width,
            height: s.height,
            keypoints: s.keypoints.clone(),
            scores: s.scores.clone(),
            descriptors: s.descriptors.chunks(s.descriptor_dim.max(1)).map(<[f32]>::to_vec).collect(),
            global: s.global.clone(),
            timings: Some(f.timings),
        }
    }
}

/// A photo's features: the sparse part, and the dense maps for match-time refinement (the
/// teacher map, stride 4 and stride 2, coarse to fine; empty for features read back from a
/// file, which then match without refinement).
#[derive(Clone, Debug, Default)]
pub struct Features {
    pub sparse: SparseFeatures,
    pub dense: Vec<FineMap>,
    pub timings: ExtractTimings,
}

impl<'a> From<&'a SparseFeatures> for matching::guided::Keypoints<'a> {
    fn from(f: &'a SparseFeatures) -> Self {
        Self { points: &f.keypoints, descriptors: &f.descriptors, dim: f.descriptor_dim }
    }
}

impl From<SparseFeatures> for Features {
    fn from(sparse: SparseFeatures) -> Self {
        Self { sparse, ..Default::default() }
    }
}

#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize)]
pub struct ExtractTimings {
    pub preprocess_ms: f64,
    pub network_ms: f64,
    pub detect_ms: f64,
    pub describe_ms: f64,
    pub total_ms: f64,
}

/// Matches between two feature sets, verified by RANSAC.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MatchResult {
    /// `(index in A, index in B)`.
    pub matches: Vec<[u32; 2]>,
    /// Where each match lands in B after refinement (B's keypoint when not refined); the
    /// model is fitted to these.
    pub points1: Vec<[f32; 2]>,
    pub similarity: Vec<f32>,
    pub inliers: Vec<bool>,
    pub num_inliers: usize,
    /// Inliers among the mutual nearest neighbours alone, before guided matching (`Ur2kid::densify`): the
    /// evidence the verdict and the views judge by.
    pub mutual_inliers: usize,
    pub model_kind: GeometryModel,
    /// Row-major 3x3 homography (A -> B) or fundamental matrix (x_Bᵀ F x_A = 0).
    pub model: Option<[f64; 9]>,
    /// Cosine similarity of the global descriptors.
    pub retrieval_score: f32,
    /// The verdict from the retrieval score and the inliers together, by the rule calibrated
    /// for the global head in use (`heads::SamePlaceRule`).
    pub same_place: bool,
    pub match_ms: f64,
    pub verify_ms: f64,
}

/// A photo as the training code reads it: the teacher-descriptor features and, per keypoint,
/// D2-Net's soft detection score on the teacher map.
pub struct TeacherSample {
    pub features: Features,
    pub soft_scores: Vec<f32>,
}
