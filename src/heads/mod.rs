//! The heads on top of the frozen backbone. Local descriptors: the teacher (backbone stages 3
//! and 5 as they are) or the trained [`Student`]; global descriptors: GeM of the stages as
//! they are or the trained [`Fpn`]. Both trained heads are sized from the backbone's stage
//! channels, so another backbone needs only another [`HeadsConfig`].
//!
//! A heads file is a burnpack (fp16) whose metadata holds its [`HeadsInfo`]: the shapes, how
//! it was trained, and the calibration of the same-place verdict.

mod fpn;
mod student;
mod whitening;

pub use fpn::{Fpn, upsample_nearest};
pub use student::Student;
pub use whitening::{Whitening, WhiteningConfig};

use burn::module::Module;
use burn::tensor::{Bytes, DType, Device};
use burn_store::{BurnpackStore, FloatCastAdapter, ModuleSnapshot};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::model::Variant;

/// Which map a keypoint step reads: the teacher (backbone stages 3 + 5) or the trained student.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LocalHead {
    Teacher,
    Student,
}

/// The global descriptor: GeM of the backbone stages as they are, or the trained FPN.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GlobalHead {
    Gem,
    Fpn,
}

const METADATA_KEY: &str = "ur2kid-heads";

/// The shapes of the trained heads.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HeadsConfig {
    pub variant: Variant,
    /// Channels of each teacher block (stages 3 and 5).
    pub teacher_blocks: Vec<usize>,
    /// Student dimensions per teacher block.
    pub student_dims: Vec<usize>,
    /// Channels of the four stages the pyramid reads (strides 4, 8, 16, 32).
    pub stage_channels: Vec<usize>,
    /// Channels of every pyramid level.
    pub fpn_dim: usize,
    /// The pyramid's stages are average-pooled over this many cells a side first.
    pub fpn_pool: usize,
    /// The pyramid's descriptor whitened after pooling, when fitted (`ur2kid calibrate
    /// --whiten`, or at the end of training).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub whitening: Option<WhiteningConfig>,
}

impl HeadsConfig {
    pub fn for_variant(variant: Variant, student_dims: Vec<usize>, fpn_dim: usize, fpn_pool: usize) -> Self {
        let stages = variant.stage_channels();
        Self {
            variant,
            teacher_blocks: vec![stages[1], stages[2]],
            student_dims,
            stage_channels: stages.to_vec(),
            fpn_dim,
            fpn_pool,
            whitening: None,
        }
    }
}

/// Same place or not, from the global score and the verified inliers together:
/// `score + inlier_weight * ln(1 + inliers) >= threshold`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SamePlaceRule {
    pub inlier_weight: f64,
    pub threshold: f64,
    /// Balanced accuracy on the held-out pairs, each half of the photos judged by the rule
    /// fitted on the other half.
    pub accuracy: f64,
    /// The same for places the rule was not fitted on: each place's pairs judged by the rule
    /// fitted on the other places' pairs.
    #[serde(default)]
    pub accuracy_new_places: Option<f64>,
}

impl SamePlaceRule {
    pub fn judge(&self, score: f32, inliers: usize) -> bool {
        self.evidence(score, inliers) >= self.threshold
    }

    /// The rule's left-hand side: how strongly the pair looks like one place.
    pub fn evidence(&self, score: f32, inliers: usize) -> f64 {
        evidence(self.inlier_weight, score, inliers)
    }
}

/// `score + inlier_weight * ln(1 + inliers)`, the evidence any rule weighs.
pub fn evidence(inlier_weight: f64, score: f32, inliers: usize) -> f64 {
    score as f64 + inlier_weight * (1.0 + inliers as f64).ln()
}

/// What a heads file says about itself.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HeadsInfo {
    pub config: HeadsConfig,
    /// The verdict for each global head, calibrated when the heads were trained.
    pub same_place_fpn: Option<SamePlaceRule>,
    pub same_place_gem: Option<SamePlaceRule>,
    /// How the collection was split: the held-out places, and the share and seed of the split
    /// (`train::data::split`), so that benchmarks can evaluate on the same held-out photos.
    #[serde(default)]
    pub validation: ValidationSplit,
    /// The training command and what it measured, for people to read.
    #[serde(default)]
    pub training: String,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ValidationSplit {
    pub places: Vec<String>,
    pub share: f64,
    pub seed: u64,
}

impl HeadsInfo {
    pub fn same_place(&self, global: GlobalHead) -> Option<SamePlaceRule> {
        match global {
            GlobalHead::Fpn => self.same_place_fpn,
            GlobalHead::Gem => self.same_place_gem,
        }
    }
}

#[derive(Module, Debug)]
pub struct Heads {
    pub student: Student,
    pub fpn: Fpn,
    pub whitening: Option<Whitening>,
}

impl Heads {
    pub fn random(config: &HeadsConfig, device: &Device) -> Self {
        Self {
            student: Student::random(&config.teacher_blocks, &config.student_dims, device),
            fpn: Fpn::random(&config.stage_channels, config.fpn_dim, config.fpn_pool, device),
            whitening: config.whitening.as_ref().map(|w| Whitening::zeros(w, device)),
        }
    }

    /// The pyramid's global descriptor `[1, 4 dim]`, whitened where the heads have a whitening.
    pub fn global(&self, stages: &[burn::tensor::Tensor<4>]) -> burn::tensor::Tensor<2> {
        let g = self.fpn.global(stages);
        match &self.whitening {
            Some(w) => w.apply(g),
            None => g,
        }
    }

    /// Reads a heads file (sealed, as [`Heads::to_bytes`] writes it): its metadata first,
    /// then the tensors into heads of that shape.
    pub fn from_bytes(bytes: &[u8], device: &Device) -> Result<(Self, HeadsInfo)> {
        Self::parse(crate::weights::unseal(bytes).map_err(|e| Error::Weights(format!("heads {e}")))?, device)
    }

    fn parse(bytes: &[u8], device: &Device) -> Result<(Self, HeadsInfo)> {
        let bad = |m: String| Error::Weights(format!("heads file: {m}"));
        let reader =
            burn_pack::Reader::from_bytes(Bytes::from_bytes_vec(bytes.to_vec())).map_err(|e| bad(format!("{e}")))?;
        let text = reader.metadata().get(METADATA_KEY).ok_or_else(|| bad("no ur2kid metadata".into()))?;
        let info: HeadsInfo = serde_json::from_str(text).map_err(|e| bad(format!("metadata: {e}")))?;
        let mut heads = Self::random(&info.config, device);
        let mut store = BurnpackStore::from_bytes(Some(Bytes::from_bytes_vec(bytes.to_vec())))
            .with_from_adapter(FloatCastAdapter::to(DType::F32));
        let result = heads.load_from(&mut store).map_err(|e| bad(format!("{e}")))?;
        if !result.missing.is_empty() || !result.unused.is_empty() || !result.errors.is_empty() {
            return Err(bad(format!(
                "does not fit its own config ({} missing, {} unused, {} errors)",
                result.missing.len(),
                result.unused.len(),
                result.errors.len()
            )));
        }
        Ok((heads, info))
    }

    /// A heads file: fp16 tensors and `info` as metadata.
    pub fn to_bytes(&self, info: &HeadsInfo) -> Result<Vec<u8>> {
        let text = serde_json::to_string(info).map_err(|e| Error::Weights(e.to_string()))?;
        let mut store = BurnpackStore::from_bytes(None)
            .metadata(METADATA_KEY, text)
            .with_to_adapter(FloatCastAdapter::to(DType::F16));
        self.save_into(&mut store).map_err(|e| Error::Weights(format!("{e}")))?;
        Ok(crate::weights::seal(store.get_bytes().map_err(|e| Error::Weights(format!("{e}")))?.to_vec()))
    }
}

/// The heads shipped with the library for `variant`, if any were trained (`heads/` in the
/// repository, embedded at build time).
pub fn shipped(variant: Variant) -> Option<&'static [u8]> {
    match variant {
        Variant::Lite0 => SHIPPED_LITE0,
        _ => None,
    }
}

include!(concat!(env!("OUT_DIR"), "/heads.rs"));
