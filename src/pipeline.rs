//! The one pipeline: photo -> keypoints, local and global descriptors -> matches and
//! verified geometry. The CLI, the benchmark and the wasm bindings all call this.

use burn::tensor::{Device, Tensor, TensorData};
use ::image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::features::detect::{self, Detection, DetectorConfig, GridKeypoint, Planes};
use crate::features::refine::{FineMap, refine_point};
use crate::features::{global, l2_normalize, local};
use crate::geometry::{GeometryModel, Ransac, local_affine};
use crate::image::NetInput;
use crate::matching::{self, MatchConfig};
use crate::model::{Backbone, Variant};
use crate::timing::now_ms;
use crate::{readback, weights};

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ExtractConfig {
    /// Longer side of the network input; larger photos are downscaled.
    pub max_size: u32,
    /// Grid of the local features. 16 (or more, the default): no dilation, stage 5 at its
    /// trained stride 16, upsampled onto stage 3's stride-8 grid. 8: stage 5 dilated to stride
    /// 8, as in the paper, 1.5x slower for the same Oxford HA@3 (see the README). 4 (or less):
    /// stages 3-5 dilated to stride 4, 4x slower again.
    #[serde(default = "default_local_stride")]
    pub local_stride: usize,
    pub detector: DetectorConfig,
}

fn default_local_stride() -> usize {
    16
}

impl Default for ExtractConfig {
    fn default() -> Self {
        Self { max_size: 1024, local_stride: default_local_stride(), detector: DetectorConfig::default() }
    }
}

/// Features of one photo; keypoints in original pixels (x right, y down, origin at the centre
/// of the top-left pixel).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Features {
    pub width: u32,
    pub height: u32,
    pub keypoints: Vec<[f32; 2]>,
    pub scores: Vec<f32>,
    /// Row-major, `keypoints.len() x descriptor_dim`, rows L2-normalised.
    pub descriptors: Vec<f32>,
    pub descriptor_dim: usize,
    /// L2-normalised global descriptor for retrieval.
    pub global: Vec<f32>,
    #[serde(default)]
    pub timings: ExtractTimings,
    /// Dense stride-4 and stride-2 features for match-time refinement (coarse to fine); not
    /// serialised, so features read back from JSON match without refinement.
    #[serde(skip)]
    pub fine: Vec<FineMap>,
}

impl Features {
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    pub fn descriptor(&self, i: usize) -> &[f32] {
        &self.descriptors[i * self.descriptor_dim..(i + 1) * self.descriptor_dim]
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

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct VerifyConfig {
    pub model: GeometryModel,
    pub threshold_px: f64,
}

impl Default for VerifyConfig {
    fn default() -> Self {
        Self { model: GeometryModel::Fundamental, threshold_px: 3.0 }
    }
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
    pub model_kind: GeometryModel,
    /// Row-major 3x3 homography (A -> B) or fundamental matrix (x_Bᵀ F x_A = 0).
    pub model: Option<[f64; 9]>,
    /// Cosine similarity of the global descriptors.
    pub retrieval_score: f32,
    pub match_ms: f64,
    pub verify_ms: f64,
}

/// The guided pass needs enough inliers for their local affine maps to mean anything.
const GUIDED_MIN_INLIERS: usize = 12;
const GUIDED_NEIGHBOURS: usize = 10;
/// Matches this many thresholds off the first model also get the guided pass (Oxford MMA@3:
/// inliers only 0.534, 2x 0.556, 3x 0.565, 5x 0.570).
const GUIDED_REACH: f64 = 3.0;

/// The network and its settings.
pub struct Ur2kid {
    backbone: Backbone,
    variant: Variant,
    device: Device,
    pub config: ExtractConfig,
}

impl Ur2kid {
    /// From the bytes of a backbone weights file (see `scripts/fetch-weights`).
    pub fn from_bytes(bytes: &[u8], device: Device) -> Result<Self> {
        let (backbone, variant) = weights::load_backbone(bytes, &device)?;
        Ok(Self { backbone, variant, device, config: ExtractConfig::default() })
    }

    pub fn variant(&self) -> Variant {
        self.variant
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn backbone(&self) -> &Backbone {
        &self.backbone
    }

    /// Network input tensor [1,3,H,W].
    pub fn input_tensor(&self, input: &NetInput) -> Tensor<4> {
        let data = TensorData::new(input.chw.clone(), [1, 3, input.height, input.width]);
        Tensor::from_data(data, &self.device)
    }

    /// Keypoints, descriptors and the global descriptor of one photo.
    pub async fn extract(&self, img: &RgbImage) -> Result<Features> {
        let t0 = now_ms();
        let input = NetInput::new(img, self.config.max_size);
        let x = self.input_tensor(&input);
        let t1 = now_ms();
        let stride = if self.config.local_stride <= 4 { 4 } else { 8 };
        let undilated = self.config.local_stride >= 16;
        let mut stages = self.backbone.forward(x, if undilated { 16 } else { stride });
        if undilated {
            stages.c3 = local::upsample2_aligned(stages.c3);
        }
        let global = readback::floats(global::global_descriptor(&[
            stages.c1.clone(),
            stages.c2.clone(),
            stages.c3.clone(),
            stages.c4,
        ]))
        .await?;
        let t2 = now_ms();

        let teacher = Tensor::cat(vec![stages.c2.clone(), stages.c3.clone()], 1);
        let [_, c, h, w] = teacher.dims();
        let det = &self.config.detector;
        let grid = match det.detection {
            Detection::GcDad { groups } => {
                let responses = readback::floats(local::group_responses(&teacher, groups)).await?;
                let n = responses.len() / (h * w);
                detect::detect_peaks(&Planes { data: &responses, n, h, w }, det)
            }
            Detection::Dad => {
                let raw = readback::floats(teacher).await?;
                detect::detect_dad(&Planes { data: &raw, n: c, h, w }, det)
            }
        };
        let t3 = now_ms();

        // Channels last, so that sampling a point reads contiguous memory.
        let hwc = |t: Tensor<4>| l2_normalize(t).permute([0, 2, 3, 1]);
        let desc_map = readback::floats(Tensor::cat(vec![hwc(stages.c2), hwc(stages.c3)], 3)).await?;
        let mut fine = Vec::with_capacity(3);
        fine.push(FineMap { data: desc_map.clone(), channels: c, height: h, width: w, stride, scale: input.scale });
        for (map, stride) in [(stages.c1, 4), (stages.c0, 2)] {
            let [_, channels, height, width] = map.dims();
            let data = readback::floats(hwc(map)).await?;
            fine.push(FineMap { data, channels, height, width, stride, scale: input.scale });
        }
        let mut features = Features {
            width: input.original[0],
            height: input.original[1],
            descriptor_dim: c,
            global,
            fine,
            ..Default::default()
        };
        features.descriptors = vec![0f32; grid.len() * c];
        for (kp, row) in grid.iter().zip(features.descriptors.chunks_exact_mut(c)) {
            local::sample_bilinear(&desc_map, c, h, w, kp.x, kp.y, row);
            local::normalize(row);
        }
        for kp in &grid {
            let [x, y] = grid_to_original(&input, kp, stride);
            features.keypoints.push([x as f32, y as f32]);
            features.scores.push(kp.score);
        }
        let t4 = now_ms();
        features.timings = ExtractTimings {
            preprocess_ms: t1 - t0,
            network_ms: t2 - t1,
            detect_ms: t3 - t2,
            describe_ms: t4 - t3,
            total_ms: t4 - t0,
        };
        Ok(features)
    }

    /// Mutual-nearest-neighbour matches of `a` and `b`, verified with RANSAC.
    pub async fn match_features(
        &self,
        a: &Features,
        b: &Features,
        matching: &MatchConfig,
        verify: &VerifyConfig,
    ) -> Result<MatchResult> {
        let t0 = now_ms();
        let dim = a.descriptor_dim;
        if dim != b.descriptor_dim && !(a.is_empty() || b.is_empty()) {
            return Err(crate::Error::InvalidArgument(format!(
                "descriptor sizes differ: {} and {}",
                a.descriptor_dim, b.descriptor_dim
            )));
        }
        let corr = matching::mutual_nearest(&a.descriptors, &b.descriptors, dim, matching, &self.device).await?;
        let t1 = now_ms();
        let mut points1: Vec<[f32; 2]> = corr
            .pairs
            .iter()
            .map(|&[i, j]| {
                let (p, q) = (a.keypoints[i as usize], b.keypoints[j as usize]);
                match &matching.refine {
                    Some(cfg) => refine_point(&a.fine, p, &b.fine, q, cfg, None),
                    None => q,
                }
            })
            .collect();
        let to64 = |p: [f32; 2]| [p[0] as f64, p[1] as f64];
        let src: Vec<_> = corr.pairs.iter().map(|&[i, _]| to64(a.keypoints[i as usize])).collect();
        let mut dst: Vec<_> = points1.iter().map(|&q| to64(q)).collect();
        let ransac = Ransac::new(verify.model, verify.threshold_px);
        let mut fit = ransac.fit(&src, &dst);
        // Guided pass: refine the inliers and near misses again with A's patches mapped onto B
        // by the local affine map of their inlier neighbours, which lines the patches up under
        // rotation and zoom; then fit again.
        if let (Some(cfg), Some(first)) = (&matching.refine, &fit)
            && cfg.guided
            && first.num_inliers >= GUIDED_MIN_INLIERS
        {
            let (in_src, in_dst): (Vec<_>, Vec<_>) =
                (0..src.len()).filter(|&k| first.inliers[k]).map(|k| (src[k], dst[k])).unzip();
            let reach = GUIDED_REACH * verify.threshold_px;
            for (k, &[i, _]) in corr.pairs.iter().enumerate() {
                if verify.model.error(&first.model, src[k], dst[k]) > reach {
                    continue;
                }
                if let Some(m) = local_affine(&in_src, &in_dst, src[k], GUIDED_NEIGHBOURS) {
                    points1[k] = refine_point(&a.fine, a.keypoints[i as usize], &b.fine, points1[k], cfg, Some(m));
                    dst[k] = to64(points1[k]);
                }
            }
            fit = ransac.fit(&src, &dst);
        }
        let t2 = now_ms();
        let (inliers, num_inliers, model) = match fit {
            Some(r) => {
                let m: [f64; 9] = std::array::from_fn(|k| r.model[(k / 3, k % 3)]);
                (r.inliers, r.num_inliers, Some(m))
            }
            None => (vec![false; corr.pairs.len()], 0, None),
        };
        Ok(MatchResult {
            matches: corr.pairs,
            points1,
            similarity: corr.similarity,
            inliers,
            num_inliers,
            model_kind: verify.model,
            model,
            retrieval_score: global::cosine(&a.global, &b.global),
            match_ms: t1 - t0,
            verify_ms: t2 - t1,
        })
    }
}

/// A cell of a stride-`s` map sits at network pixel `s*g + s - 1`: each stride-2 layer with
/// "same" padding on even input centres output `j` on input `2j + 1`.
pub fn grid_to_original(input: &NetInput, kp: &GridKeypoint, stride: usize) -> [f64; 2] {
    let s = stride as f64;
    input.to_original(s * kp.x as f64 + s - 1.0, s * kp.y as f64 + s - 1.0)
}
