//! The one pipeline: photo -> keypoints, local and global descriptors -> matches and
//! verified geometry. The CLI, the benchmarks, training and the wasm bindings all call this.

use ::image::RgbImage;
use burn::tensor::{Device, Tensor, TensorData, s};

use crate::config::Config;
use crate::error::{Error, Result};
use crate::features::detect::{self, Detection, GridKeypoint, Planes};
use crate::features::refine::{FineMap, RefineConfig, refine_point};
use crate::features::{global, l2_normalize, local, unit_channels_last};
use crate::geometry::{LOCAL_AFFINE_NEIGHBOURS, Ransac, RansacResult, local_affine};
use crate::heads::{GlobalHead, Heads, HeadsInfo, LocalHead};
use crate::image::NetInput;
use crate::matching;
use crate::model::{Backbone, Stages, Variant};
use crate::timing::now_ms;
use crate::types::{ExtractTimings, Features, MatchResult, SparseFeatures, TeacherSample};
use crate::{readback, weights};
use rayon::prelude::*;

/// The guided pass needs enough inliers for their local affine maps to mean anything.
const GUIDED_MIN_INLIERS: usize = 12;
/// Matches this many thresholds off the first model also get the guided pass (Oxford MMA@3:
/// inliers only 0.534, 2x 0.556, 3x 0.565, 5x 0.570).
const GUIDED_REACH: f64 = 3.0;
/// Rounds of [`Ur2kid::densify`]: the second searches with the first's matches as guides.
const DENSIFY_ROUNDS: usize = 2;
/// Levels of the first refinement when a guided pass follows (the teacher map, stride 4).
const FIRST_PASS_LEVELS: usize = 2;
/// Without a calibrated rule (no heads for this backbone): same place when this many matches
/// agree with the geometry.
const FALLBACK_SAME_PLACE_INLIERS: usize = 60;

/// The network, its heads and its settings.
pub struct Ur2kid {
    backbone: Backbone,
    variant: Variant,
    heads: Option<(Heads, HeadsInfo)>,
    /// The seals of the weights and heads files ([`weights::seal_hash`]), for [`Ur2kid::features_id`].
    weights_seal: u64,
    heads_seal: u64,
    device: Device,
    config: Config,
}

impl Ur2kid {
    /// From the bytes of a backbone weights file (see `scripts/fetch-weights`), with the heads
    /// shipped for that backbone when there are any. Without heads the defaults fall back to
    /// the teacher descriptor and GeM.
    pub fn from_bytes(bytes: &[u8], device: Device) -> Result<Self> {
        let (backbone, variant) = weights::load_backbone(bytes, &device)?;
        let weights_seal = weights::seal_hash(bytes).unwrap_or(0);
        let mut model =
            Self { backbone, variant, heads: None, weights_seal, heads_seal: 0, device, config: Config::default() };
        match crate::heads::shipped(variant) {
            Some(heads) => model.set_heads(heads)?,
            None => {
                model.config.descriptor = LocalHead::Teacher;
                model.config.detect_on = LocalHead::Teacher;
                model.config.global = GlobalHead::Gem;
            }
        }
        Ok(model)
    }

    /// Replaces the heads with those of a heads file (from `ur2kid train`).
    pub fn set_heads(&mut self, bytes: &[u8]) -> Result<()> {
        let heads = Heads::from_bytes(bytes, &self.device)?;
        self.install_heads(heads, weights::seal_hash(bytes).unwrap_or(0))
    }

    /// `seal`: the heads file's [`weights::seal_hash`] (0 for heads that are no file).
    pub(crate) fn install_heads(&mut self, (heads, info): (Heads, HeadsInfo), seal: u64) -> Result<()> {
        if info.config.variant != self.variant {
            return Err(Error::Weights(format!(
                "heads file was trained on {}, the backbone is {}",
                info.config.variant.name(),
                self.variant.name()
            )));
        }
        self.heads = Some((heads, info));
        self.heads_seal = seal;
        Ok(())
    }

    /// What the descriptors extracted with `config` depend on beyond their sizes: the weights
    /// and heads files and the settings that change the vectors. Features of two ids do not
    /// compare, so an index refuses features of another id than its own.
    pub fn features_id(&self, config: &Config) -> String {
        let heads = match config.descriptor == LocalHead::Student || config.global == GlobalHead::Fpn {
            true => format!("{:016x}", self.heads_seal),
            false => "none".into(),
        };
        format!(
            "{} weights {:016x}, heads {heads}, {:?} descriptor (b2 weight {}), {:?} global",
            self.variant.name(),
            self.weights_seal,
            config.descriptor,
            config.b2_weight,
            config.global
        )
        .to_lowercase()
    }

    pub fn heads_info(&self) -> Option<&HeadsInfo> {
        self.heads.as_ref().map(|h| &h.1)
    }

    pub fn config(&self) -> &Config {
        &self.config
    }

    /// Checks `config` (and that the heads it asks for are loaded) before taking it.
    pub fn set_config(&mut self, config: Config) -> Result<()> {
        self.check(&config)?;
        self.config = config;
        Ok(())
    }

    /// A valid configuration whose heads are loaded.
    fn check(&self, config: &Config) -> Result<()> {
        config.validate()?;
        let uses_heads = config.descriptor == LocalHead::Student
            || config.detect_on == LocalHead::Student
            || config.global == GlobalHead::Fpn;
        if uses_heads && self.heads.is_none() {
            return Err(Error::InvalidArgument(format!(
                "the student descriptor and the FPN global head need trained heads, and there are none for {}; \
                 use `descriptor: teacher`, `detect-on: teacher` and `global: gem`, or load a heads file",
                self.variant.name()
            )));
        }
        Ok(())
    }

    /// [`Config::apply`] on a copy of the current settings, then [`Ur2kid::set_config`].
    pub fn configure<'a>(&mut self, pairs: impl IntoIterator<Item = (&'a str, serde_json::Value)>) -> Result<()> {
        let mut config = self.config.clone();
        config.apply(pairs)?;
        self.set_config(config)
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

    fn heads(&self) -> Result<&Heads> {
        self.heads
            .as_ref()
            .map(|h| &h.0)
            .ok_or_else(|| Error::Weights("no trained heads loaded (the student and the pyramid need them)".into()))
    }

    /// Network input tensor [1,3,H,W].
    pub fn input_tensor(&self, input: &NetInput) -> Tensor<4> {
        let data = TensorData::new(input.chw.clone(), [1, 3, input.height, input.width]);
        Tensor::from_data(data, &self.device)
    }

    /// The backbone at `local_stride`; returns the stages and the teacher map's stride.
    fn stages(&self, input: &NetInput, local_stride: usize) -> (Stages, usize) {
        let stride = if local_stride <= 4 { 4 } else { 8 };
        let run_at = if local_stride >= 16 { 16 } else { stride };
        (self.backbone.forward(self.input_tensor(input), run_at), stride)
    }

    /// The four stages on the lattices the trained network computes (strides 4, 8, 16, 32),
    /// whatever the local stride: the pyramid's input.
    fn pyramid_input(stages: &Stages) -> Vec<Tensor<4>> {
        let lattice = |t: Tensor<4>, trained: usize| {
            let [_, _, h, _] = t.dims();
            let [_, _, h4, _] = stages.c1.dims();
            let factor = (trained / 4) * h / h4; // dense cells per trained cell
            if factor <= 1 { t } else { t.slice(s![.., .., (factor - 1)..;factor, (factor - 1)..;factor]) }
        };
        vec![stages.c1.clone(), lattice(stages.c2.clone(), 8), lattice(stages.c3.clone(), 16), stages.c4.clone()]
    }

    /// The global descriptor's levels of a photo: the trained pyramid's input, at `max_size`
    /// and with no dilation (what training caches).
    pub fn pyramid_levels(&self, img: &RgbImage, max_size: u32) -> Vec<Tensor<4>> {
        let input = NetInput::new(img, max_size);
        let stages = self.backbone.forward(self.input_tensor(&input), 16);
        Self::pyramid_input(&stages)
    }

    /// Keypoints, descriptors and the global descriptor of one photo.
    pub async fn extract(&self, img: &RgbImage) -> Result<Features> {
        Ok(self.extract_inner(img, &self.config).await?.0)
    }

    /// [`Ur2kid::extract`] with other settings for this one call.
    pub async fn extract_with(&self, img: &RgbImage, config: &Config) -> Result<Features> {
        self.check(config)?;
        Ok(self.extract_inner(img, config).await?.0)
    }

    /// The teacher's features of a photo and D2-Net's soft detection scores at its keypoints,
    /// for training: the settings of `config` but teacher detection and description.
    pub async fn extract_teacher(&self, img: &RgbImage, config: &Config) -> Result<TeacherSample> {
        let config = Config { descriptor: LocalHead::Teacher, detect_on: LocalHead::Teacher, ..config.clone() };
        let (features, detected_on) = self.extract_inner(img, &config).await?;
        Ok(TeacherSample { features, soft_scores: detected_on.soft_scores().await? })
    }

    /// The features, and the map detection ran on (which training's soft scores read).
    async fn extract_inner(&self, img: &RgbImage, config: &Config) -> Result<(Features, DetectedOn)> {
        let t0 = now_ms();
        let input = NetInput::new(img, config.max_size);
        let t1 = now_ms();
        let (stages, stride) = self.stages(&input, config.local_stride);
        // c3 on c2's grid, for GeM and the local features.
        let c3 = match config.local_stride >= 16 {
            true => local::upsample2_aligned(stages.c3.clone()),
            false => stages.c3.clone(),
        };
        let global = self.global_descriptor(&stages, &c3, config).await?;
        let t2 = now_ms();
        let detected_on = self.detect(&input, &stages.c2, &c3, stride, config).await?;
        let t3 = now_ms();
        let grid = &detected_on.keypoints;
        let (descriptors, descriptor_dim, desc_map) = self.describe(grid, stages.c2, c3, config).await?;
        let mut dense = Vec::with_capacity(3);
        dense.push(desc_map.with_scale(stride, input.scale));
        for (map, stride) in [(stages.c1, 4), (stages.c0, 2)] {
            let [_, channels, height, width] = map.dims();
            let data = unit_channels_last(vec![map]).await?;
            dense.push(FineMap { data, channels, height, width, stride, scale: input.scale });
        }
        let sparse = SparseFeatures {
            width: input.original[0],
            height: input.original[1],
            keypoints: grid.iter().map(|kp| grid_to_original(&input, kp, stride).map(|v| v as f32)).collect(),
            scores: grid.iter().map(|kp| kp.score).collect(),
            descriptors,
            descriptor_dim,
            global,
        };
        let t4 = now_ms();
        let timings = ExtractTimings {
            preprocess_ms: t1 - t0,
            network_ms: t2 - t1,
            detect_ms: t3 - t2,
            describe_ms: t4 - t3,
            total_ms: t4 - t0,
        };
        Ok((Features { sparse, dense, timings }, detected_on))
    }

    /// The global descriptor: the trained pyramid's, or GeM of the four stages.
    async fn global_descriptor(&self, stages: &Stages, c3: &Tensor<4>, config: &Config) -> Result<Vec<f32>> {
        let global = match config.global {
            GlobalHead::Fpn => self.heads()?.global(&Self::pyramid_input(stages)),
            GlobalHead::Gem => {
                global::global_descriptor(&[stages.c1.clone(), stages.c2.clone(), c3.clone(), stages.c4.clone()])
            }
        };
        let global = readback::floats(global).await?;
        check_finite(&global)?;
        Ok(global)
    }

    /// Keypoints on the stride's grid: GC-DAD or DAD on the teacher's blocks or the student's
    /// map, where the photo is not flat.
    async fn detect(
        &self,
        input: &NetInput,
        c2: &Tensor<4>,
        c3: &Tensor<4>,
        stride: usize,
        config: &Config,
    ) -> Result<DetectedOn> {
        let [_, _, h, w] = c2.dims();
        // Detection reads the raw blocks; the student reads each block at unit length.
        let map = match config.detect_on {
            LocalHead::Teacher => Tensor::cat(vec![c2.clone(), c3.clone()], 1),
            LocalHead::Student => {
                let teacher = Tensor::cat(vec![l2_normalize(c2.clone()), l2_normalize(c3.clone())], 1);
                self.heads()?.student.dense(teacher)
            }
        };
        let det = config.detector();
        let (mut keypoints, read) = match det.detection {
            Detection::GcDad { groups } => {
                let responses = readback::floats(local::group_responses(&map, groups)).await?;
                let n = responses.len() / (h * w);
                (detect::detect_peaks(&Planes { data: &responses, n, h, w }, &det), None)
            }
            Detection::Dad => {
                let n = map.dims()[1];
                let data = readback::floats(map.clone()).await?;
                (detect::detect_dad(&Planes { data: &data, n, h, w }, &det), Some(data))
            }
        };
        let contrast = crate::image::Contrast::new(input);
        let step = stride as f64;
        keypoints.retain(|kp| {
            let (x, y) = (step * kp.x as f64 + step - 1.0, step * kp.y as f64 + step - 1.0);
            contrast.std_around(x, y, stride) >= crate::image::Contrast::FLAT
        });
        Ok(DetectedOn { keypoints, map, read })
    }

    /// Each keypoint's descriptor (the teacher's, B2 and B3 weighed, or the student's), its
    /// size, and the teacher's unit-length map the samples were read from.
    async fn describe(
        &self,
        grid: &[GridKeypoint],
        c2: Tensor<4>,
        c3: Tensor<4>,
        config: &Config,
    ) -> Result<(Vec<f32>, usize, TeacherMap)> {
        let [_, c2_channels, h, w] = c2.dims();
        let c = c2_channels + c3.dims()[1];
        // Channels last, so that sampling a point reads contiguous memory.
        let desc_map = unit_channels_last(vec![c2, c3]).await?;
        check_finite(&desc_map)?;
        let mut samples = vec![0f32; grid.len() * c];
        // Each block is unit length at each cell, so that 0.5 weighs them as the paper does;
        // other weights scale B2's samples against B3's.
        let b2_scale = match config.b2_weight == 0.5 {
            true => None,
            false => Some(config.block_weights().map(f32::sqrt)),
        };
        for (kp, row) in grid.iter().zip(samples.chunks_exact_mut(c)) {
            local::sample_bilinear(&desc_map, c, h, w, kp.x, kp.y, row);
            if let Some([s2, s3]) = b2_scale {
                let (b2, b3) = row.split_at_mut(c2_channels);
                b2.iter_mut().for_each(|v| *v *= s2);
                b3.iter_mut().for_each(|v| *v *= s3);
            }
            local::normalize(row);
        }
        let map = TeacherMap { data: desc_map, channels: c, height: h, width: w };
        match config.descriptor {
            LocalHead::Teacher => Ok((samples, c, map)),
            LocalHead::Student => {
                let student = &self.heads()?.student;
                let out = match grid.len() {
                    0 => Vec::new(),
                    n => {
                        let rows = Tensor::<2>::from_data(TensorData::new(samples, [n, c]), &self.device);
                        readback::floats(student.describe(rows, config.block_weights())).await?
                    }
                };
                Ok((out, student.dim(), map))
            }
        }
    }

    /// Mutual-nearest-neighbour matches of `a` and `b`, refined on their dense maps when both
    /// have them, verified with RANSAC, with the same-place verdict.
    pub async fn match_features(&self, a: &Features, b: &Features) -> Result<MatchResult> {
        self.match_with(a, b, &self.config).await
    }

    /// [`Ur2kid::match_features`] with other settings for this one call.
    pub async fn match_with(&self, a: &Features, b: &Features, config: &Config) -> Result<MatchResult> {
        self.check(config)?;
        let t0 = now_ms();
        let (sa, sb) = (&a.sparse, &b.sparse);
        let dim = sa.descriptor_dim;
        if dim != sb.descriptor_dim && !(sa.is_empty() || sb.is_empty()) {
            return Err(Error::InvalidArgument(format!(
                "descriptor sizes differ: {} and {} (teacher and student features do not match)",
                sa.descriptor_dim, sb.descriptor_dim
            )));
        }
        let matching = config.matching();
        let corr = matching::mutual_nearest(&sa.descriptors, &sb.descriptors, dim, &matching, &self.device).await?;
        let t1 = now_ms();
        let refine = matching.refine.as_ref().filter(|_| !a.dense.is_empty() && !b.dense.is_empty());
        // Ahead of a guided pass, which refines the points that matter again, the first pass
        // stops at the stride-4 map: Oxford and v_dogman lose nothing, and it saves a tenth.
        let first_pass = refine.map(|cfg| match cfg.guided {
            true => RefineConfig { levels: cfg.levels.min(FIRST_PASS_LEVELS), ..cfg.clone() },
            false => cfg.clone(),
        });
        // Points refine independently: in parallel where rayon has threads (natively; wasm
        // runs them on its one thread).
        let mut points1: Vec<[f32; 2]> = corr
            .pairs
            .par_iter()
            .map(|&[i, j]| {
                let (p, q) = (sa.keypoints[i as usize], sb.keypoints[j as usize]);
                match &first_pass {
                    Some(cfg) => refine_point(&a.dense, p, &b.dense, q, cfg, None),
                    None => q,
                }
            })
            .collect();
        let to64 = |p: [f32; 2]| [p[0] as f64, p[1] as f64];
        let src: Vec<_> = corr.pairs.iter().map(|&[i, _]| to64(sa.keypoints[i as usize])).collect();
        let mut dst: Vec<_> = points1.iter().map(|&q| to64(q)).collect();
        let ransac = config.ransac();
        let mut fit = ransac.fit(&src, &dst);
        if let (Some(cfg), Some(first)) = (refine, &fit)
            && cfg.guided
            && first.num_inliers >= GUIDED_MIN_INLIERS
        {
            let pass = Guided { a, b, pairs: &corr.pairs, src: &src, first, cfg, ransac: &ransac };
            guided_pass(&pass, &mut points1, &mut dst);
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
        let retrieval_score = global::cosine(&sa.global, &sb.global);
        Ok(MatchResult {
            matches: corr.pairs,
            points1,
            similarity: corr.similarity,
            mutual_inliers: num_inliers,
            inliers,
            num_inliers,
            model_kind: ransac.model,
            model,
            retrieval_score,
            same_place: self.same_place(config.global, retrieval_score, num_inliers),
            match_ms: t1 - t0,
            verify_ms: t2 - t1,
        })
    }

    /// More matches for `r`, a match of `a` and `b` judged the same place: each keypoint left
    /// unmatched by its inliers looks for its match where their model puts it
    /// ([`matching::guided`]), refined on the dense maps where both are given; then the model
    /// is refitted on all. The verdict and `r.mutual_inliers` stay as they were.
    pub fn densify(
        &self,
        (a, a_dense): (&SparseFeatures, &[FineMap]),
        (b, b_dense): (&SparseFeatures, &[FineMap]),
        r: &mut MatchResult,
        config: &Config,
    ) {
        let matching = config.matching();
        let refine = matching.refine.as_ref().filter(|_| !a_dense.is_empty() && !b_dense.is_empty());
        let ransac = config.ransac();
        let to64 = |p: [f32; 2]| [p[0] as f64, p[1] as f64];
        // Keypoints are in the photo's pixels, the search radius in the network input's.
        let side = b.width.max(b.height).max(1) as f64;
        let radius = matching::guided::SEARCH_RADIUS * side / side.min(config.max_size as f64);
        for _ in 0..DENSIFY_ROUNDS {
            let t0 = now_ms();
            let Some(model) = r.model.filter(|_| r.num_inliers >= GUIDED_MIN_INLIERS) else { return };
            let model = nalgebra::Matrix3::from_row_slice(&model);
            let (mut taken_a, mut taken_b) = (vec![false; a.len()], vec![false; b.len()]);
            let (mut in_src, mut in_dst) = (Vec::new(), Vec::new());
            for (k, &[i, j]) in r.matches.iter().enumerate().filter(|(k, _)| r.inliers[*k]) {
                taken_a[i as usize] = true;
                taken_b[j as usize] = true;
                in_src.push(to64(a.keypoints[i as usize]));
                in_dst.push(to64(r.points1[k]));
            }
            let guide = matching::guided::Guide {
                kind: ransac.model,
                model: &model,
                threshold_px: ransac.threshold_px,
                src: &in_src,
                dst: &in_dst,
            };
            let found = matching::guided::guided_matches(&a.into(), &b.into(), &taken_a, &taken_b, &guide, radius);
            if found.is_empty() {
                r.verify_ms += now_ms() - t0;
                return;
            }
            // Guided matches replace the matches of their keypoints that the model rejected.
            let (mut freed_a, mut freed_b) = (vec![false; a.len()], vec![false; b.len()]);
            for m in &found {
                freed_a[m.pair[0] as usize] = true;
                freed_b[m.pair[1] as usize] = true;
            }
            let kept: Vec<usize> = (0..r.matches.len())
                .filter(|&k| r.inliers[k] || !(freed_a[r.matches[k][0] as usize] || freed_b[r.matches[k][1] as usize]))
                .collect();
            r.matches = kept.iter().map(|&k| r.matches[k]).collect();
            r.points1 = kept.iter().map(|&k| r.points1[k]).collect();
            r.similarity = kept.iter().map(|&k| r.similarity[k]).collect();
            let points: Vec<[f32; 2]> = found
                .par_iter()
                .map(|m| {
                    let (p, q) = (a.keypoints[m.pair[0] as usize], b.keypoints[m.pair[1] as usize]);
                    match refine {
                        Some(cfg) => refine_point(a_dense, p, b_dense, q, cfg, Some(m.affine)),
                        None => q,
                    }
                })
                .collect();
            for (m, q) in found.iter().zip(points) {
                r.matches.push(m.pair);
                r.similarity.push(m.similarity);
                r.points1.push(q);
            }
            let src: Vec<_> = r.matches.iter().map(|&[i, _]| to64(a.keypoints[i as usize])).collect();
            let dst: Vec<_> = r.points1.iter().map(|&q| to64(q)).collect();
            let fit = ransac.polish(model, &src, &dst);
            r.model = Some(std::array::from_fn(|k| fit.model[(k / 3, k % 3)]));
            (r.inliers, r.num_inliers) = (fit.inliers, fit.num_inliers);
            r.verify_ms += now_ms() - t0;
        }
    }

    /// The same-place verdict for a retrieval score under `global` and a count of inliers.
    pub fn same_place(&self, global: GlobalHead, score: f32, inliers: usize) -> bool {
        match self.same_place_rule(global) {
            Some(rule) => rule.judge(score, inliers),
            None => inliers >= FALLBACK_SAME_PLACE_INLIERS,
        }
    }

    fn same_place_rule(&self, global: GlobalHead) -> Option<crate::heads::SamePlaceRule> {
        self.heads_info()?.same_place(global)
    }
}

/// A cell of a stride-`s` map sits at network pixel `s*g + s - 1`: each stride-2 layer with
/// "same" padding on even input centres output `j` on input `2j + 1`.
/// Damaged weights can pass every shape check and still turn the network's output to NaN.
fn check_finite(values: &[f32]) -> Result<()> {
    match values.iter().all(|v| v.is_finite()) {
        true => Ok(()),
        false => Err(Error::Weights("the network gave non-finite values: the weights file is damaged".into())),
    }
}

pub fn grid_to_original(input: &NetInput, kp: &GridKeypoint, stride: usize) -> [f64; 2] {
    let s = stride as f64;
    input.to_original(s * kp.x as f64 + s - 1.0, s * kp.y as f64 + s - 1.0)
}

/// A first fit's matches for the guided pass.
struct Guided<'a> {
    a: &'a Features,
    b: &'a Features,
    pairs: &'a [[u32; 2]],
    src: &'a [[f64; 2]],
    first: &'a RansacResult,
    cfg: &'a RefineConfig,
    ransac: &'a Ransac,
}

/// The guided pass: the inliers and near misses refined again with A's patches mapped onto B
/// by the local affine map of their inlier neighbours, which lines the patches up under
/// rotation and zoom.
fn guided_pass(pass: &Guided, points1: &mut [[f32; 2]], dst: &mut [[f64; 2]]) {
    let Guided { a, b, pairs, src, first, cfg, ransac } = *pass;
    let (in_src, in_dst): (Vec<_>, Vec<_>) =
        (0..src.len()).filter(|&k| first.inliers[k]).map(|k| (src[k], dst[k])).unzip();
    let reach = GUIDED_REACH * ransac.threshold_px;
    let again: Vec<Option<[f32; 2]>> = (0..pairs.len())
        .into_par_iter()
        .map(|k| {
            if ransac.model.error(&first.model, src[k], dst[k]) > reach {
                return None;
            }
            let m = local_affine(&in_src, &in_dst, src[k], LOCAL_AFFINE_NEIGHBOURS)?;
            let i = pairs[k][0] as usize;
            Some(refine_point(&a.dense, a.sparse.keypoints[i], &b.dense, points1[k], cfg, Some(m)))
        })
        .collect();
    for (k, q) in again.into_iter().enumerate() {
        if let Some(q) = q {
            points1[k] = q;
            dst[k] = [q[0] as f64, q[1] as f64];
        }
    }
}

/// The teacher's map at the stride, channels last and unit length per block.
struct TeacherMap {
    data: Vec<f32>,
    channels: usize,
    height: usize,
    width: usize,
}

impl TeacherMap {
    fn with_scale(self, stride: usize, scale: [f64; 2]) -> FineMap {
        let TeacherMap { data, channels, height, width } = self;
        FineMap { data, channels, height, width, stride, scale }
    }
}

/// The keypoints on the grid and the map they were detected on (as read back, where the
/// detector read it whole).
struct DetectedOn {
    keypoints: Vec<GridKeypoint>,
    map: Tensor<4>,
    read: Option<Vec<f32>>,
}

impl DetectedOn {
    /// D2-Net's soft detection score of each keypoint, for training.
    async fn soft_scores(self) -> Result<Vec<f32>> {
        let [_, _, h, w] = self.map.dims();
        let data = match self.read {
            Some(data) => data,
            None => readback::floats(self.map).await?,
        };
        let n = data.len() / (h * w);
        let cells: Vec<[f32; 2]> = self.keypoints.iter().map(|k| [k.x, k.y]).collect();
        Ok(detect::soft_detection_scores(&Planes { data: &data, n, h, w }, &cells))
    }
}
