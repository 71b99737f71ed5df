//! Training the heads without point correspondences (the paper's second half): from
//! image-level tuples (query, verified positive, hard negatives), the student descriptor with
//! the matching loss and the cross-dimension distillation, and the FPN global head with the
//! contrastive loss, `L = LM(student) + LC + 0.1 LDis`, the backbone frozen (so its own
//! matching losses, `LM(B2) + LM(B3)`, are constants and left out).
//!
//! `ur2kid train` runs [`run`]: scan and split the collection, cache the frozen backbone's
//! features, verify positives, then epochs of mining and Adam steps with validation, and at the
//! end the calibration of the same-place verdict and the heads file.

pub mod cache;
pub mod data;
pub mod loss;
mod plot;
pub mod tuples;
pub mod warp;

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::{Module, Param};
use burn::optim::decay::WeightDecayConfig;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use self::cache::{CacheSettings, Cached};
use self::data::Photo;
use self::tuples::{Positive, Tuple};
use crate::config::Config;
use crate::error::{Error, Result};
use crate::heads::GlobalHead;
use crate::heads::{Fpn, Heads, HeadsConfig, HeadsInfo, SamePlaceRule, Student, ValidationSplit};
use crate::metrics::{RetrievalScores, balanced_accuracy, rank_each_against_the_rest};
use crate::pipeline::Ur2kid;
use crate::rng::Rng;

/// Where `ur2kid train` and `ur2kid calibrate` read and write by default.
pub const DEFAULT_DATA: &str = "../shared/data/train";
pub const DEFAULT_HEADS: &str = "heads/ur2kid-lite0-heads.bpk";
pub const DEFAULT_LOG_DIR: &str = "docs/training";

/// `ur2kid train`'s options.
#[derive(clap::Args, Clone, Debug, Serialize, Deserialize)]
pub struct TrainConfig {
    /// The collection: places/<place>/*.jpg and optionally sf-streets/*.jpg with gps.tsv.
    #[arg(long, default_value = DEFAULT_DATA)]
    pub data: PathBuf,
    /// The heads file to write.
    #[arg(long, default_value = DEFAULT_HEADS)]
    pub out: PathBuf,
    /// Cached features, verified pairs and checkpoints (default: $HOME/.cache/ur2kid/train).
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// Loss curves and validation figures (CSV and PNG).
    #[arg(long, default_value = DEFAULT_LOG_DIR)]
    pub log_dir: PathBuf,
    #[arg(long, default_value_t = 10)]
    pub epochs: usize,
    /// Tuples per epoch (queries drawn afresh each epoch).
    #[arg(long, default_value_t = 400)]
    pub queries: usize,
    /// Tuples per batch.
    #[arg(long, default_value_t = 5)]
    pub batch: usize,
    /// Negatives per tuple.
    #[arg(long, default_value_t = 5)]
    pub negatives: usize,
    /// Photos a query's negatives are mined from, drawn afresh each epoch.
    #[arg(long, default_value_t = 500)]
    pub pool: usize,
    /// Student dimensions per teacher block (stage 3, stage 5).
    #[arg(long, value_delimiter = ',', default_value = "16,112")]
    pub student_dims: Vec<usize>,
    /// Channels of each pyramid level (the global descriptor has 4x as many).
    #[arg(long, default_value_t = 64)]
    pub fpn_dim: usize,
    /// Average-pool the pyramid's stages over this many cells a side first (cost / pool²).
    #[arg(long, default_value_t = 2)]
    pub fpn_pool: usize,
    /// Adam's learning rate, decayed by exp(-0.1 epoch).
    #[arg(long, default_value_t = 1e-4)]
    pub lr: f64,
    /// Margin of the matching loss between the positive's and each negative's similarity.
    #[arg(long, default_value_t = 0.1)]
    pub margin: f32,
    /// Margin of the contrastive loss on global descriptors (the paper's 0.85).
    #[arg(long, default_value_t = 0.85)]
    pub contrastive_margin: f32,
    /// Weight of the distillation loss (the paper's 0.1).
    #[arg(long, default_value_t = 0.1)]
    pub distill_weight: f32,
    /// Dropout2d rate on the teacher features before the student.
    #[arg(long, default_value_t = 0.1)]
    pub dropout: f32,
    /// Adam's L2 weight decay.
    #[arg(long, default_value_t = 0.0)]
    pub weight_decay: f32,
    /// Start the pyramid's convolutions from the training photos' principal components
    /// (`pca`: each level's centre tap projects onto its stage's top components, both signs)
    /// or at random (`random`).
    #[arg(long, default_value = "pca")]
    pub fpn_init: String,
    /// Start the student from each teacher block's principal directions (`pca`: the
    /// projection that keeps the most of the teacher's inner products) or at random (`random`).
    #[arg(long, default_value = "pca")]
    pub student_init: String,
    /// Whitening of the principal start: direction k is scaled by `(λ_k / λ_1)^(-β/2)`, so
    /// 0 keeps the teacher's inner products and 1 whitens fully (each direction weighs alike).
    #[arg(long, default_value_t = 0.0)]
    pub student_whiten: f64,
    /// Weight of block B2 against B3 in the teacher's and the student's descriptors: the
    /// extraction option `--b2-weight`, which the CLI copies here.
    #[arg(skip = Config::default().b2_weight)]
    #[serde(default = "default_b2_weight")]
    pub b2_weight: f32,
    /// Longer side at which the teacher's keypoints and descriptors are extracted.
    #[arg(long, default_value_t = 640)]
    pub local_size: u32,
    /// Teacher keypoints cached per photo (the strongest).
    #[arg(long, default_value_t = 1024)]
    pub keypoints: usize,
    /// Longer side at which the pyramid's input is cached.
    #[arg(long, default_value_t = 512)]
    pub global_size: u32,
    /// Positive candidates verified per photo (the most similar by untrained GeM).
    #[arg(long, default_value_t = 5)]
    pub candidates: usize,
    /// RANSAC inliers a positive needs.
    #[arg(long, default_value_t = 30)]
    pub min_inliers: usize,
    /// Places held out for validation (default: drawn with the seed).
    #[arg(long, value_delimiter = ',')]
    pub val_places: Vec<String>,
    /// Share of the place photos (if no places are named) and of the GPS photos held out.
    #[arg(long, default_value_t = 0.2)]
    pub val_share: f64,
    /// Held-out place photos matched against a warped copy of themselves each epoch (MMA of
    /// the student against the teacher).
    #[arg(long, default_value_t = 60)]
    pub warp_photos: usize,
    /// Validation pairs per label (same place, other place) for the verdict's calibration.
    #[arg(long, default_value_t = 300)]
    pub verdict_pairs: usize,
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Continue from the last checkpoint in the cache folder.
    #[arg(long)]
    pub resume: bool,
}

fn default_b2_weight() -> f32 {
    Config::default().b2_weight
}

impl TrainConfig {
    fn block_weights(&self) -> [f32; 2] {
        Config { b2_weight: self.b2_weight, ..Config::default() }.block_weights()
    }
}

/// Fisher-Yates with the crate's seeded generator.
pub fn shuffle<T>(v: &mut [T], seed: u64) {
    let mut rng = Rng(seed);
    for i in (1..v.len()).rev() {
        v.swap(i, rng.below(i + 1));
    }
}

/// The three losses of a batch, averaged over its tuples (NaN where not measured, `null` in
/// JSON).
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize)]
pub struct Losses {
    #[serde(deserialize_with = "nan_if_null")]
    pub matching: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub contrastive: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub distillation: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub total: f64,
}

impl Losses {
    fn add(&mut self, l: &Losses, weight: f64) {
        self.matching += l.matching * weight;
        self.contrastive += l.contrastive * weight;
        self.distillation += l.distillation * weight;
        self.total += l.total * weight;
    }

    fn divided(self, n: f64) -> Losses {
        Losses {
            matching: self.matching / n,
            contrastive: self.contrastive / n,
            distillation: self.distillation / n,
            total: self.total / n,
        }
    }
}

fn nan_if_null<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// The heads being trained, their optimiser and the settings of the losses.
pub struct Trainer {
    pub heads: Heads,
    optim: ModuleOptimizer,
    config: TrainConfig,
    device: Device,
    rng: Rng,
}

fn adam(config: &TrainConfig) -> ModuleOptimizer {
    let decay = (config.weight_decay > 0.0).then_some(WeightDecayConfig { penalty: config.weight_decay });
    AdamConfig::new().with_beta_1(0.9).with_beta_2(0.99).with_weight_decay(decay).init()
}

impl Trainer {
    /// Heads initialised at random, or for the pyramid from the principal components of the
    /// stages of `photos` (when `config.fpn_init` is `pca`).
    pub fn new(
        heads_config: &HeadsConfig,
        config: &TrainConfig,
        device: &Device,
        cache: &[Cached],
        photos: &[usize],
    ) -> Self {
        let device = device.clone().without_autodiff();
        device.seed(config.seed);
        let mut heads = Heads::random(heads_config, &device);
        if config.fpn_init == "pca" && !photos.is_empty() {
            heads.fpn = principal_fpn(&heads.fpn, cache, photos, &device);
        }
        if config.student_init == "pca" && !photos.is_empty() {
            heads.student = principal_student(&heads.student, cache, photos, config.student_whiten, &device);
        }
        let heads = heads.train();
        Self { heads, optim: adam(config), config: config.clone(), device, rng: Rng(config.seed ^ 0xd1ce) }
    }

    /// The losses of `batch` from each photo's student descriptors and global descriptor, on
    /// `device`: (matching, contrastive, distillation), and each tuple's similarities (the
    /// positive's first).
    fn batch_losses(
        &self,
        batch: &[Tuple],
        cache: &[Cached],
        device: &Device,
        student: &mut dyn FnMut(usize) -> Tensor<2>,
        global: &mut dyn FnMut(usize) -> Tensor<2>,
    ) -> ([Tensor<1>; 3], Vec<Tensor<1>>) {
        let c = &self.config;
        let plain = device.clone().without_autodiff();
        let soft =
            |i: usize| Tensor::<1>::from_data(TensorData::new(cache[i].soft.clone(), [cache[i].soft.len()]), device);
        let (mut lm, mut lc, mut ld, mut all_sims) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for t in batch {
            let sq = student(t.query);
            let teacher_q = cache[t.query].teacher_on(&plain);
            let (mut sims, mut distill) = (Vec::new(), Vec::new());
            for o in std::iter::once(t.positive).chain(t.negatives.iter().copied()) {
                let affinity = sq.clone().matmul(student(o).transpose());
                sims.push(loss::matching_similarity(affinity.clone()));
                // The teacher's affinity is a constant: computed without autodiff.
                let teacher = teacher_q.clone().matmul(cache[o].teacher_on(&plain).transpose());
                let teacher = Tensor::<2>::from_data(teacher.into_data(), device);
                distill.push(loss::distillation_loss(teacher, soft(t.query), soft(o), affinity));
            }
            lm.push(loss::matching_loss(sims[0].clone(), &sims[1..], c.margin));
            ld.push(Tensor::cat(distill, 0).mean());
            let gq = global(t.query);
            let mut contrast = vec![loss::contrastive_loss(gq.clone(), global(t.positive), true, c.contrastive_margin)];
            for &n in &t.negatives {
                contrast.push(loss::contrastive_loss(gq.clone(), global(n), false, c.contrastive_margin));
            }
            lc.push(Tensor::cat(contrast, 0).sum());
            all_sims.push(Tensor::cat(sims, 0));
        }
        ([Tensor::cat(lm, 0).mean(), Tensor::cat(lc, 0).mean(), Tensor::cat(ld, 0).mean()], all_sims)
    }

    fn read(losses: &[Tensor<1>; 3], weight: f32) -> Losses {
        let v: Vec<f64> = losses.iter().map(|t| first(t.clone()) as f64).collect();
        Losses { matching: v[0], contrastive: v[1], distillation: v[2], total: v[0] + v[1] + weight as f64 * v[2] }
    }

    /// One Adam step on `batch` at learning rate `lr`, with Dropout2d on the student's input;
    /// the losses before the step.
    pub fn step(&mut self, batch: &[Tuple], cache: &[Cached], lr: f64) -> Losses {
        let ad = self.device.clone().autodiff();
        let (rate, heads, weights) = (self.config.dropout, self.heads.clone(), self.config.block_weights());
        let mut rng = self.rng.clone();
        let mut student = |i: usize| -> Tensor<2> {
            let x = cache[i].teacher_on(&ad);
            if rate <= 0.0 {
                return heads.student.describe(x, weights);
            }
            let dim = x.dims()[1];
            let keep: Vec<f32> = (0..dim).map(|_| if rng.unit() < rate { 0.0 } else { 1.0 / (1.0 - rate) }).collect();
            heads.student.describe(x * Tensor::<2>::from_data(TensorData::new(keep, [1, dim]), &ad), weights)
        };
        let mut globals = std::collections::HashMap::new();
        let mut global =
            |i: usize| globals.entry(i).or_insert_with(|| heads.fpn.global(&cache[i].levels_on(&ad))).clone();
        let (parts, _) = self.batch_losses(batch, cache, &ad, &mut student, &mut global);
        self.rng = rng;
        let losses = Self::read(&parts, self.config.distill_weight);
        let [lm, lc, ld] = parts;
        let total = lm + lc + ld * self.config.distill_weight;
        let grads = GradientsParams::from_grads(total.backward(), &self.heads);
        self.heads = self.optim.step(lr, self.heads.clone(), grads);
        losses
    }

    /// Without dropout or a step: the mean losses over `tuples`, the share of tuples whose
    /// positive beats every negative by the matching similarity, and the global descriptors of
    /// `photos` (each photo's descriptors computed once).
    pub fn evaluate(&self, tuples: &[Tuple], cache: &[Cached], photos: &[usize]) -> Evaluation {
        let heads = self.snapshot();
        let device = &self.device;
        let mut descs = std::collections::HashMap::new();
        let weights = self.config.block_weights();
        let mut student = |i: usize| {
            descs.entry(i).or_insert_with(|| heads.student.describe(cache[i].teacher_on(device), weights)).clone()
        };
        let mut globals = std::collections::HashMap::new();
        let mut global =
            |i: usize| globals.entry(i).or_insert_with(|| heads.fpn.global(&cache[i].levels_on(device))).clone();
        let (mut sum, mut wins) = (Losses::default(), 0);
        for batch in tuples.chunks(self.config.batch.max(1)) {
            let (parts, sims) = self.batch_losses(batch, cache, device, &mut student, &mut global);
            sum.add(&Self::read(&parts, self.config.distill_weight), batch.len() as f64);
            for s in sims {
                let v: Vec<f32> = s.into_data().iter::<f32>().collect();
                wins += v[1..].iter().all(|&n| n < v[0]) as usize;
            }
        }
        let n = tuples.len().max(1) as f64;
        let losses = sum.divided(n);
        let globals = photos.iter().map(|&i| global(i).into_data().iter::<f32>().collect()).collect();
        Evaluation { losses, tuple_accuracy: wins as f64 / n, globals }
    }

    /// The heads as they are now, on the plain device.
    pub fn snapshot(&self) -> Heads {
        self.heads.valid()
    }

    fn save_checkpoint(&self, dir: &Path, state: &Checkpoint) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let fail = |e: String| Error::Weights(format!("checkpoint: {e}"));
        self.heads.clone().save_file(dir.join("heads.bpk")).map_err(|e| fail(format!("{e}")))?;
        self.optim.save(dir.join("optim.bpk")).map_err(|e| fail(format!("{e}")))?;
        let text = serde_json::to_string_pretty(state).map_err(|e| fail(e.to_string()))?;
        std::fs::write(dir.join("state.json"), text).map_err(|e| Error::io(dir, e))
    }

    fn load_checkpoint(&mut self, dir: &Path) -> Result<Checkpoint> {
        let fail = |e: String| Error::Weights(format!("checkpoint in {}: {e}", dir.display()));
        let text = std::fs::read_to_string(dir.join("state.json")).map_err(|e| fail(e.to_string()))?;
        let state: Checkpoint = serde_json::from_str(&text).map_err(|e| fail(e.to_string()))?;
        self.heads = self.heads.clone().try_load_file(dir.join("heads.bpk")).map_err(|e| fail(format!("{e}")))?;
        self.optim = adam(&self.config).load(dir.join("optim.bpk")).map_err(|e| fail(format!("{e}")))?;
        self.rng = state.rng.clone();
        Ok(state)
    }
}

pub struct Evaluation {
    pub losses: Losses,
    pub tuple_accuracy: f64,
    pub globals: Vec<Vec<f32>>,
}

fn first(t: Tensor<1>) -> f32 {
    t.into_data().iter::<f32>().next().unwrap_or(f32::NAN)
}

/// What a checkpoint keeps besides the weights and the optimiser state.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct Checkpoint {
    epochs_done: usize,
    rng: Rng,
    history: Vec<EpochLog>,
    seconds: f64,
    /// The epochs whose student (best MMA on the warped held-out photos) and pyramid (best
    /// validation mAP) are kept; 0 is the untrained start.
    best_student_epoch: usize,
    best_fpn_epoch: usize,
}

/// What the heads are measured against.
#[derive(Clone, Copy, Debug)]
struct Baseline {
    gem_places: f64,
    gem_gps: f64,
    teacher_tuple_accuracy: f64,
    teacher_warp_mma: f64,
}

/// A held-out photo and its copy under a known homography.
struct WarpCheck {
    photo: usize,
    homography: nalgebra::Matrix3<f64>,
    warped: Cached,
}

/// MMA@3 of mutual nearest neighbours between each photo's keypoints and its warped copy's,
/// with the student's descriptors, or the teacher's when `student` is `None`.
fn warp_mma(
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
fn teacher_tuple_accuracy(tuples: &[Tuple], cache: &[Cached], device: &Device) -> f64 {
    let sim = |a: usize, b: usize| {
        first(loss::matching_similarity(cache[a].teacher_on(device).matmul(cache[b].teacher_on(device).transpose())))
    };
    let wins = tuples.iter().filter(|t| {
        let p = sim(t.query, t.positive);
        t.negatives.iter().all(|&n| sim(t.query, n) < p)
    });
    wins.count() as f64 / tuples.len().max(1) as f64
}

#[derive(Clone, Debug, Serialize, Deserialize)]
struct EpochLog {
    epoch: usize,
    lr: f64,
    train: Losses,
    val: Losses,
    /// Share of validation tuples whose positive beats every negative by the matching similarity.
    val_tuple_accuracy: f64,
    /// mAP of the held-out place photos among themselves, and of the held-out GPS photos.
    val_map_places: f64,
    val_map_gps: f64,
    val_recall1_places: f64,
    /// MMA@3 of the student on the held-out photos' warped copies.
    val_warp_mma: f64,
    seconds: f64,
}

impl EpochLog {
    /// What picks the pyramid's epoch: both held-out sets' mAP alike.
    fn global_score(&self) -> f64 {
        (self.val_map_places + self.val_map_gps) / 2.0
    }
}

/// The held-out photos as two retrieval sets: places, and GPS photos.
struct ValidationSets {
    places: Vec<usize>,
    gps: Vec<usize>,
}

impl ValidationSets {
    fn new(photos: &[Photo], val: &[usize]) -> Self {
        let (places, gps) = val.iter().partition(|&&i| matches!(photos[i].label, data::Label::Place(_)));
        Self { places, gps }
    }

    /// mAP of places, mAP of GPS photos, recall@1 of places, from globals of `val` in order.
    fn scores(&self, photos: &[Photo], val: &[usize], globals: &[Vec<f32>]) -> (RetrievalScores, RetrievalScores) {
        let pick = |set: &[usize]| -> Vec<Vec<f32>> {
            set.iter().map(|i| globals[val.iter().position(|v| v == i).expect("a held-out photo")].clone()).collect()
        };
        (
            retrieval_scores(photos, &self.places, &pick(&self.places)),
            retrieval_scores(photos, &self.gps, &pick(&self.gps)),
        )
    }
}

/// The student projecting each teacher block onto its top eigenvectors of the teacher
/// descriptors' second moment (uncentred: at `whiten` 0, the projection that best keeps inner
/// products), direction k scaled by `(λ_k / λ_1)^(-whiten/2)`.
fn principal_student(student: &Student, cache: &[Cached], photos: &[usize], whiten: f64, device: &Device) -> Student {
    let mut start = 0;
    let projections = student
        .block_sizes()
        .into_iter()
        .map(|(cin, cout)| {
            let mut moment = vec![0f64; cin * cin];
            for &i in photos.iter().take(300) {
                let t = &cache[i].teacher;
                for row in t.descriptors.chunks_exact(t.descriptor_dim) {
                    let x = &row[start..start + cin];
                    for a in 0..cin {
                        for b in 0..cin {
                            moment[a * cin + b] += (x[a] * x[b]) as f64;
                        }
                    }
                }
            }
            start += cin;
            let eig = nalgebra::SymmetricEigen::new(nalgebra::DMatrix::from_row_slice(cin, cin, &moment));
            let mut order: Vec<usize> = (0..cin).collect();
            order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
            let top = eig.eigenvalues[order[0]].max(f64::MIN_POSITIVE);
            let scale: Vec<f64> =
                order.iter().map(|&k| (eig.eigenvalues[k].max(top * 1e-6) / top).powf(-whiten / 2.0)).collect();
            // [in, out]: column k is the k-th direction.
            let w: Vec<f32> = (0..cin)
                .flat_map(|ch| (0..cout).map(move |k| (ch, k)))
                .map(|(ch, k)| if k < cin { (eig.eigenvectors[(ch, order[k])] * scale[k]) as f32 } else { 0.0 })
                .collect();
            Param::from_tensor(Tensor::from_data(TensorData::new(w, [cin, cout]), device))
        })
        .collect();
    Student { projections }
}

/// The pyramid with each level's centre tap set to its stage's principal components, both
/// signs (`relu(p·(x - mean))` and `relu(-p·(x - mean))` keep what the projection says), the
/// other taps and any channels left over as in `fpn`. The untrained pyramid then starts as a
/// GeM of the stages' main directions rather than of random ones.
fn principal_fpn(fpn: &Fpn, cache: &[Cached], photos: &[usize], device: &Device) -> Fpn {
    let dim = fpn.dim();
    let mut weights = Vec::new();
    let mut biases = Vec::new();
    for (level, w) in fpn.weights.iter().enumerate() {
        let [_, c, k, _] = w.dims();
        let (mut sum, mut outer, mut n) = (vec![0f64; c], vec![0f64; c * c], 0usize);
        for &i in photos.iter().take(300) {
            let ([_, _, h, wd], data) = &cache[i].levels[level];
            for cell in 0..h * wd {
                let x: Vec<f64> = (0..c).map(|ch| data[ch * h * wd + cell] as f64).collect();
                for a in 0..c {
                    sum[a] += x[a];
                    for b in 0..c {
                        outer[a * c + b] += x[a] * x[b];
                    }
                }
                n += 1;
            }
        }
        let n = n.max(1) as f64;
        let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
        let cov = nalgebra::DMatrix::from_fn(c, c, |a, b| outer[a * c + b] / n - mean[a] * mean[b]);
        let eig = nalgebra::SymmetricEigen::new(cov);
        let mut order: Vec<usize> = (0..c).collect();
        order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
        let mut wdata: Vec<f32> = w.val().into_data().iter::<f32>().collect();
        let mut bdata = vec![0f32; dim];
        let centre = k / 2;
        for out in 0..dim.min(2 * c) {
            let v = eig.eigenvectors.column(order[out / 2]);
            let sign = if out % 2 == 0 { 1.0 } else { -1.0 };
            for ch in 0..c {
                for ky in 0..k {
                    for kx in 0..k {
                        let tap = if (ky, kx) == (centre, centre) { sign * v[ch] } else { 0.0 };
                        wdata[((out * c + ch) * k + ky) * k + kx] = tap as f32;
                    }
                }
            }
            bdata[out] = -(sign * (0..c).map(|ch| v[ch] * mean[ch]).sum::<f64>()) as f32;
        }
        weights.push(Param::from_tensor(Tensor::from_data(TensorData::new(wdata, [dim, c, k, k]), device)));
        biases.push(Param::from_tensor(Tensor::from_data(TensorData::new(bdata, [dim]), device)));
    }
    Fpn { weights, biases, pool: fpn.pool }
}

/// Heads metadata before the verdict is calibrated.
fn provisional_info(config: &HeadsConfig) -> HeadsInfo {
    HeadsInfo {
        config: config.clone(),
        same_place_fpn: None,
        same_place_gem: None,
        validation: Default::default(),
        training: String::new(),
    }
}

/// Progress on one line of stderr; to a log file (not a terminal) only every tenth.
fn progress(what: &str, done: usize, total: usize, extra: &str, started: Instant) {
    use std::io::IsTerminal;
    let terminal = std::io::stderr().is_terminal();
    if !terminal && done != total && !done.is_multiple_of(total.div_ceil(10).max(1)) {
        return;
    }
    let width = 30;
    let filled = done * width / total.max(1);
    let elapsed = started.elapsed().as_secs_f64();
    let eta = if done > 0 { elapsed / done as f64 * (total - done) as f64 } else { 0.0 };
    let line = format!(
        "{what} [{}{}] {done}/{total} {extra} ({elapsed:.0} s, {eta:.0} s left)",
        "=".repeat(filled),
        " ".repeat(width - filled)
    );
    match (terminal, done == total) {
        (true, false) => eprint!("\r{line}   "),
        (true, true) => eprintln!("\r{line}   "),
        (false, _) => eprintln!("{line}"),
    }
}

/// mAP and recall@1/5 of `globals` over `photos` (each a query against the others; relevant:
/// labels that may overlap, i.e. the same place or a GPS point within 40 m).
pub fn retrieval_scores(photos: &[Photo], indices: &[usize], globals: &[Vec<f32>]) -> RetrievalScores {
    rank_each_against_the_rest(globals, |q, d| photos[indices[q]].may_overlap(&photos[indices[d]]))
}

/// A held-out pair for the verdict's calibration.
#[derive(Clone, Copy, Debug)]
pub struct VerdictPair {
    pub score: f32,
    pub inliers: usize,
    pub same_place: bool,
    /// The places of its two photos (the same twice for a same-place pair).
    pub places: [usize; 2],
    /// The half of the held-out photos both belong to (each place's photos alternate between
    /// halves); `None` for a pair across halves, which only the final fit uses.
    pub half: Option<usize>,
}

impl VerdictPair {
    fn evidence(&self, inlier_weight: f64) -> f64 {
        crate::heads::evidence(inlier_weight, self.score, self.inliers)
    }
}

/// The verdict rule that separates `pairs` best, grid-searched, and two honest figures of its
/// accuracy: each half of the photos judged by the rule fitted on the other half, and each
/// place's pairs judged by the rule fitted on the pairs of the other places only.
pub fn calibrate(pairs: &[VerdictPair]) -> SamePlaceRule {
    let (inlier_weight, threshold) = fit_rule(&pairs.iter().collect::<Vec<_>>());
    // Each fold's pairs judged by the rule fitted on the pairs apart from that fold.
    let cross_validated = |folds: &[usize],
                           in_fold: &dyn Fn(&VerdictPair, usize) -> bool,
                           apart: &dyn Fn(&VerdictPair, usize) -> bool| {
        let mut judged = Vec::new();
        for &fold in folds {
            let (w, t) = fit_rule(&pairs.iter().filter(|p| apart(p, fold)).collect::<Vec<_>>());
            judged.extend(pairs.iter().filter(|p| in_fold(p, fold)).map(|p| (p.evidence(w) >= t, p.same_place)));
        }
        balanced_accuracy(&judged)
    };
    let by_halves = cross_validated(&[0, 1], &|p, h| p.half == Some(h), &|p, h| p.half == Some(1 - h));
    let mut places: Vec<usize> = pairs.iter().flat_map(|p| p.places).collect();
    places.sort();
    places.dedup();
    let by_places = cross_validated(&places, &|p, k| p.places.contains(&k), &|p, k| !p.places.contains(&k));
    SamePlaceRule { inlier_weight, threshold, accuracy: by_halves, accuracy_new_places: Some(by_places) }
}

/// The inlier weight and threshold with the best balanced accuracy on `set`.
fn fit_rule(set: &[&VerdictPair]) -> (f64, f64) {
    let mut best = (f64::NEG_INFINITY, 0.0, f64::INFINITY);
    for w in (0..=40).map(|k| k as f64 * 0.01) {
        let mut values: Vec<f64> = set.iter().map(|p| p.evidence(w)).collect();
        values.sort_by(f64::total_cmp);
        values.dedup();
        for pair in values.windows(2) {
            let t = (pair[0] + pair[1]) / 2.0;
            let acc = balanced_accuracy(&set.iter().map(|p| (p.evidence(w) >= t, p.same_place)).collect::<Vec<_>>());
            if acc > best.0 {
                best = (acc, w, t);
            }
        }
    }
    (best.1, best.2)
}

/// The whole training run; returns a report for people to read.
pub fn run(config: &TrainConfig, device: &Device, weights: PathBuf) -> Result<String> {
    let started = Instant::now();
    let device = device.clone().without_autodiff();
    let bytes = std::fs::read(&weights).map_err(|e| Error::io(&weights, e))?;
    let mut model = Ur2kid::from_bytes(&bytes, device.clone())?;
    let variant = model.variant();
    let cache_dir = config
        .cache
        .clone()
        .unwrap_or_else(|| std::env::var_os("HOME").map(PathBuf::from).unwrap_or_default().join(".cache/ur2kid/train"));
    let features_dir = cache_dir.join("features");
    std::fs::create_dir_all(&features_dir).map_err(|e| Error::io(&features_dir, e))?;
    std::fs::create_dir_all(&config.log_dir).map_err(|e| Error::io(&config.log_dir, e))?;

    let photos = data::scan(&config.data)?;
    let split = data::split(&photos, &config.val_places, config.val_share, config.seed);
    eprintln!(
        "{} photos: {} for training, {} held out (places {})",
        photos.len(),
        split.train.len(),
        split.val.len(),
        split.val_places.join(", ")
    );

    // 1. The frozen backbone's features, once.
    let settings = CacheSettings {
        local_size: config.local_size,
        keypoints: config.keypoints,
        global_size: config.global_size,
        b2_weight: config.b2_weight,
        weights: cache::fnv1a(&[&bytes]),
    };
    let t = Instant::now();
    let used: Vec<usize> = split.train.iter().chain(&split.val).copied().collect();
    let mut cached: Vec<Cached> = vec![Cached::default(); photos.len()];
    let mut computed = 0;
    for (k, &i) in used.iter().enumerate() {
        let (c, fresh) = cache::load_or_compute(&model, &features_dir, &photos[i].path, &settings)?;
        computed += fresh as usize;
        cached[i] = c;
        progress("features", k + 1, used.len(), &format!("({computed} computed)"), t);
    }
    // Held-out place photos and warped copies under known homographies.
    let sets = ValidationSets::new(&photos, &split.val);
    let mut warps = Vec::new();
    let mut rng = Rng(config.seed ^ 0x3a7b);
    for (k, &i) in sets.places.iter().take(config.warp_photos).enumerate() {
        let (w, h) = (cached[i].teacher.width, cached[i].teacher.height);
        let hom = warp::random_homography(w, h, &mut rng, 25.0, 0.6);
        let key: Vec<u8> = hom.iter().flat_map(|v| v.to_le_bytes()).collect();
        let (c, _) = cache::load_or_compute_with(&model, &features_dir, &photos[i].path, &settings, &key, |img| {
            warp::warp(&img, &hom)
        })?;
        warps.push(WarpCheck { photo: i, homography: hom, warped: c });
        progress("warped copies", k + 1, sets.places.len().min(config.warp_photos), "", t);
    }
    let cache_seconds = t.elapsed().as_secs_f64();

    // 2. Positives verified by matching, kept in a file.
    let t = Instant::now();
    let pools: Vec<u8> = split.train.iter().chain(&split.val).flat_map(|i| i.to_le_bytes()).collect();
    let key = format!(
        "positives v2 candidates {} min inliers {} weights {:016x} b2 {} local {} keypoints {} photos {} split {:016x}",
        config.candidates,
        config.min_inliers,
        settings.weights,
        config.b2_weight,
        config.local_size,
        config.keypoints,
        photos.len(),
        cache::fnv1a(&[&pools, &split.train.len().to_le_bytes()])
    );
    let pairs_file = cache_dir.join("positives.tsv");
    let positives = match tuples::read_positives(&pairs_file, &key, &photos) {
        Some(p) => p,
        None => {
            let mut all = Vec::new();
            for pool in [&split.train, &split.val] {
                let t0 = Instant::now();
                all.extend(tuples::verify_positives(
                    &model,
                    &photos,
                    &cached,
                    pool,
                    config.candidates,
                    config.min_inliers,
                    |d, n| progress("verifying", d, n, "", t0),
                )?);
            }
            tuples::write_positives(&pairs_file, &key, &photos, &all)?;
            all
        }
    };
    let verify_seconds = t.elapsed().as_secs_f64();
    let positives_of = |pool: &[usize]| -> Vec<(usize, Vec<usize>)> {
        let inside: std::collections::HashSet<usize> = pool.iter().copied().collect();
        let mut map: std::collections::BTreeMap<usize, Vec<usize>> = Default::default();
        for &Positive { a, b, .. } in &positives {
            if inside.contains(&a) && inside.contains(&b) {
                map.entry(a).or_default().push(b);
                map.entry(b).or_default().push(a);
            }
        }
        map.into_iter().collect()
    };
    let train_queries = positives_of(&split.train);
    let val_queries = positives_of(&split.val);
    eprintln!(
        "{} verified pairs; {} training and {} validation queries have a positive",
        positives.len(),
        train_queries.len(),
        val_queries.len()
    );
    if train_queries.is_empty() {
        return Err(Error::InvalidArgument("no verified positive pairs to train on".into()));
    }

    // Validation tuples: fixed, mined by the untrained GeM.
    let gem = |i: usize| cached[i].teacher.global.clone();
    let mut rng = Rng(config.seed);
    let val_tuples = tuples::mine(&photos, &gem, &val_queries, &split.val, config.negatives, |n| rng.below(n));
    let val_gem: Vec<Vec<f32>> = split.val.iter().map(|&i| gem(i)).collect();
    let (gem_places, gem_gps) = sets.scores(&photos, &split.val, &val_gem);
    let teacher_accuracy = teacher_tuple_accuracy(&val_tuples, &cached, &device);
    let teacher_mma = warp_mma(&warps, &cached, &device, None)?;
    eprintln!(
        "validation baselines: untrained GeM mAP {:.3} on places, {:.3} on GPS photos; teacher tuple accuracy {:.3}, \
         MMA@3 {:.3} on warped copies",
        gem_places.map(),
        gem_gps.map(),
        teacher_accuracy,
        teacher_mma,
    );
    let baseline = Baseline {
        gem_places: gem_places.map(),
        gem_gps: gem_gps.map(),
        teacher_tuple_accuracy: teacher_accuracy,
        teacher_warp_mma: teacher_mma,
    };

    // 3. Epochs.
    let heads_config = HeadsConfig::for_variant(variant, config.student_dims.clone(), config.fpn_dim, config.fpn_pool);
    let mut trainer = Trainer::new(&heads_config, config, &device, &cached, &split.train);
    let checkpoint_dir = cache_dir.join("checkpoint");
    let mut state = Checkpoint {
        epochs_done: 0,
        rng: Rng(config.seed ^ 0xe90c),
        history: Vec::new(),
        seconds: 0.0,
        best_student_epoch: 0,
        best_fpn_epoch: 0,
    };
    let validate = |trainer: &Trainer, epoch: usize, lr: f64, train: Losses, seconds: f64| {
        let eval = trainer.evaluate(&val_tuples, &cached, &split.val);
        let (places, gps) = sets.scores(&photos, &split.val, &eval.globals);
        let log = EpochLog {
            epoch,
            lr,
            train,
            val: eval.losses,
            val_tuple_accuracy: eval.tuple_accuracy,
            val_map_places: places.map(),
            val_map_gps: gps.map(),
            val_recall1_places: places.recall(1),
            val_warp_mma: warp_mma(
                &warps,
                &cached,
                &device,
                Some((&trainer.snapshot().student, config.block_weights())),
            )
            .unwrap_or(f64::NAN),
            seconds,
        };
        eprintln!(
            "epoch {epoch}: train loss {:.4}, validation loss {:.4} (matching {:.4}), tuple accuracy {:.3} (teacher {:.3}), \
             warped MMA@3 {:.3} (teacher {:.3}), mAP {:.3} on places (GeM {:.3}), {:.3} on GPS photos (GeM {:.3})",
            log.train.total,
            log.val.total,
            log.val.matching,
            log.val_tuple_accuracy,
            baseline.teacher_tuple_accuracy,
            log.val_warp_mma,
            baseline.teacher_warp_mma,
            log.val_map_places,
            baseline.gem_places,
            log.val_map_gps,
            baseline.gem_gps,
        );
        log
    };
    let mut best = trainer.snapshot();
    if config.resume && checkpoint_dir.join("state.json").exists() {
        state = trainer.load_checkpoint(&checkpoint_dir)?;
        let path = checkpoint_dir.join("best.bpk");
        best = Heads::from_bytes(&std::fs::read(&path).map_err(|e| Error::io(&path, e))?, &device)?.0;
        eprintln!("resumed after epoch {}", state.epochs_done);
    } else {
        let nan = f64::NAN;
        let start = Losses { matching: nan, contrastive: nan, distillation: nan, total: nan };
        state.history.push(validate(&trainer, 0, 0.0, start, 0.0));
    }
    let mut rng = state.rng.clone();
    for epoch in state.epochs_done..config.epochs {
        let t_epoch = Instant::now();
        let lr = config.lr * (-0.1 * epoch as f64).exp();
        let plain = trainer.snapshot();
        let global = |i: usize| -> Vec<f32> {
            let g = plain.fpn.global(&cached[i].levels_on(&device));
            pollster::block_on(crate::readback::floats(g)).unwrap_or_default()
        };
        let mut queries = train_queries.clone();
        shuffle(&mut queries, rng.next_u64());
        queries.truncate(config.queries);
        let mut pool = split.train.clone();
        shuffle(&mut pool, rng.next_u64());
        pool.truncate(config.pool);
        let t_mine = Instant::now();
        let tuples = tuples::mine(&photos, &global, &queries, &pool, config.negatives, |n| rng.below(n));
        eprintln!("epoch {}: mined {} tuples in {:.0} s", epoch + 1, tuples.len(), t_mine.elapsed().as_secs_f64());
        let mut sum = Losses::default();
        let batches: Vec<&[Tuple]> = tuples.chunks(config.batch).collect();
        let t_batches = Instant::now();
        for (b, batch) in batches.iter().enumerate() {
            sum.add(&trainer.step(batch, &cached, lr), 1.0);
            let m = sum.divided((b + 1) as f64);
            let line = format!(
                "loss {:.4} (matching {:.4}, contrastive {:.4}, distillation {:.4})",
                m.total, m.matching, m.contrastive, m.distillation
            );
            progress(&format!("epoch {}/{}", epoch + 1, config.epochs), b + 1, batches.len(), &line, t_batches);
        }
        let train = sum.divided(batches.len().max(1) as f64);
        let log = validate(&trainer, epoch + 1, lr, train, t_epoch.elapsed().as_secs_f64());
        let now = trainer.snapshot();
        let best_of = |k: usize| state.history.iter().find(|l| l.epoch == k).cloned().expect("logged");
        if log.val_warp_mma > best_of(state.best_student_epoch).val_warp_mma {
            state.best_student_epoch = log.epoch;
            best.student = now.student.clone();
        }
        if log.global_score() > best_of(state.best_fpn_epoch).global_score() {
            state.best_fpn_epoch = log.epoch;
            best.fpn = now.fpn.clone();
        }
        state.history.push(log);
        state.epochs_done = epoch + 1;
        state.rng = rng.clone();
        state.seconds += t_epoch.elapsed().as_secs_f64();
        trainer.save_checkpoint(&checkpoint_dir, &state)?;
        let path = checkpoint_dir.join("best.bpk");
        std::fs::write(&path, best.to_bytes(&provisional_info(&heads_config))?).map_err(|e| Error::io(&path, e))?;
        write_logs(&config.log_dir, &state.history, &baseline)?;
    }

    // 4. The same-place verdict, calibrated on held-out pairs through the whole pipeline.
    let t = Instant::now();
    let heads = best;
    eprintln!(
        "keeping the student of epoch {} and the pyramid of epoch {}",
        state.best_student_epoch, state.best_fpn_epoch
    );
    let validation = ValidationSplit { places: split.val_places.clone(), share: config.val_share, seed: config.seed };
    let provisional = heads.to_bytes(&provisional_info(&heads_config))?;
    model.set_heads(&provisional)?;
    let verdict = VerdictSettings {
        data: &config.data,
        log_dir: &config.log_dir,
        pairs: config.verdict_pairs,
        seed: config.seed,
    };
    let (fpn_rule, gem_rule, verdict_report) = calibrate_verdicts(&mut model, &photos, &split.val, &verdict)?;
    let calibrate_seconds = t.elapsed().as_secs_f64();
    let total_seconds = started.elapsed().as_secs_f64();
    let logged = |k: usize| state.history.iter().find(|l| l.epoch == k).cloned();
    let (student, fpn) = (logged(state.best_student_epoch), logged(state.best_fpn_epoch));
    let report = format!(
        "ur2kid train --data {} --epochs {} --queries {} --student-dims {} --fpn-dim {} --seed {} (validation places: {}); \
         {:.1} min on {} CPU threads (features {:.0} s, verification {:.0} s, epochs {:.0} s, calibration {:.0} s); \
         student of epoch {}: warped held-out MMA@3 {:.3} (teacher {:.3}), tuple accuracy {:.3} (teacher {:.3}); pyramid of \
         epoch {}: validation mAP {:.3} on \
         places (untrained GeM {:.3}), {:.3} on GPS photos (GeM {:.3}); {verdict_report}",
        config.data.display(),
        config.epochs,
        config.queries,
        config.student_dims.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(","),
        config.fpn_dim,
        config.seed,
        split.val_places.join(","),
        total_seconds / 60.0,
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        cache_seconds,
        verify_seconds,
        state.seconds,
        calibrate_seconds,
        state.best_student_epoch,
        student.as_ref().map_or(f64::NAN, |l| l.val_warp_mma),
        baseline.teacher_warp_mma,
        student.as_ref().map_or(f64::NAN, |l| l.val_tuple_accuracy),
        baseline.teacher_tuple_accuracy,
        state.best_fpn_epoch,
        fpn.as_ref().map_or(f64::NAN, |l| l.val_map_places),
        baseline.gem_places,
        fpn.as_ref().map_or(f64::NAN, |l| l.val_map_gps),
        baseline.gem_gps,
    );
    let info = HeadsInfo {
        config: heads_config,
        same_place_fpn: Some(fpn_rule),
        same_place_gem: Some(gem_rule),
        validation,
        training: report.clone(),
    };
    let bytes = heads.to_bytes(&info)?;
    if let Some(dir) = config.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    std::fs::write(&config.out, &bytes).map_err(|e| Error::io(&config.out, e))?;
    Ok(format!("{report}\nwrote {} ({:.2} MB)", config.out.display(), bytes.len() as f64 / 1e6))
}

fn relative(path: &Path, root: &Path) -> String {
    path.strip_prefix(root).unwrap_or(path).display().to_string()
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

/// Where and how the verdict is calibrated: the collection, where its pairs are written, how
/// many pairs per label and the seed they are drawn with.
struct VerdictSettings<'a> {
    data: &'a Path,
    log_dir: &'a Path,
    pairs: usize,
    seed: u64,
}

/// Same-place and other-place pairs of the held-out photos matched with the library's default
/// settings and scored by both global heads; the rules fitted to them and a line for the report.
fn calibrate_verdicts(
    model: &mut Ur2kid,
    photos: &[Photo],
    val: &[usize],
    settings: &VerdictSettings,
) -> Result<(SamePlaceRule, SamePlaceRule, String)> {
    // Places only: GPS neighbours facing different ways are "the same place" by label alone.
    let places: Vec<usize> =
        val.iter().copied().filter(|&i| matches!(photos[i].label, data::Label::Place(_))).collect();
    let (same, other) = validation_pairs(photos, &places, settings.pairs, settings.seed ^ 0x5a3e);
    let mut needed: Vec<usize> = same.iter().chain(&other).flat_map(|&(i, j)| [i, j]).collect();
    needed.sort();
    needed.dedup();
    // The library's default settings, as the verdict will be given with them.
    let gem_config = Config { global: GlobalHead::Gem, ..Config::default() };
    model.set_config(Config { global: GlobalHead::Fpn, ..Config::default() })?;
    let t = Instant::now();
    let mut features = std::collections::HashMap::new();
    for (k, &i) in needed.iter().enumerate() {
        let img = crate::image::open(&photos[i].path)?;
        let f = pollster::block_on(model.extract(&img))?;
        let gem = pollster::block_on(model.extract_with(&img, &gem_config))?.sparse.global;
        features.insert(i, (f, gem));
        progress("calibration features", k + 1, needed.len(), "", t);
    }
    // Each photo's place, and its half: each place's photos alternate between the halves, so
    // both halves hold every place.
    let mut groups: Vec<String> = places.iter().map(|&i| photos[i].group()).collect();
    groups.sort();
    groups.dedup();
    let mut seen = vec![0; groups.len()];
    let mut place_and_half = std::collections::HashMap::new();
    for &i in &places {
        let place = groups.binary_search(&photos[i].group()).expect("a held-out place");
        place_and_half.insert(i, (place, seen[place] % 2));
        seen[place] += 1;
    }
    let t = Instant::now();
    let (mut fpn_pairs, mut gem_pairs) = (Vec::new(), Vec::new());
    let mut csv = String::from("photo_a,photo_b,same_place,fpn_score,gem_score,inliers,matches\n");
    let all: Vec<((usize, usize), bool)> =
        same.iter().map(|&p| (p, true)).chain(other.iter().map(|&p| (p, false))).collect();
    for (k, &((i, j), same_place)) in all.iter().enumerate() {
        let (fi, gi) = &features[&i];
        let (fj, gj) = &features[&j];
        let r = pollster::block_on(model.match_features(fi, fj))?;
        let gem_score = crate::features::global::cosine(gi, gj);
        csv.push_str(&format!(
            "{},{},{},{:.4},{:.4},{},{}\n",
            relative(&photos[i].path, settings.data),
            relative(&photos[j].path, settings.data),
            same_place as u8,
            r.retrieval_score,
            gem_score,
            r.num_inliers,
            r.matches.len()
        ));
        let ((place_i, half_i), (place_j, half_j)) = (place_and_half[&i], place_and_half[&j]);
        let pair = |score: f32| VerdictPair {
            score,
            inliers: r.num_inliers,
            same_place,
            places: [place_i, place_j],
            half: Some(half_i).filter(|&h| h == half_j),
        };
        fpn_pairs.push(pair(r.retrieval_score));
        gem_pairs.push(pair(gem_score));
        progress("calibration pairs", k + 1, all.len(), "", t);
    }
    let path = settings.log_dir.join("verdict-pairs.csv");
    std::fs::write(&path, csv).map_err(|e| Error::io(&path, e))?;
    let (fpn, gem) = (calibrate(&fpn_pairs), calibrate(&gem_pairs));
    let score_alone = |pairs: &[VerdictPair]| {
        calibrate(&pairs.iter().map(|p| VerdictPair { inliers: 0, ..*p }).collect::<Vec<_>>()).accuracy
    };
    let new_places = |rule: &SamePlaceRule| rule.accuracy_new_places.unwrap_or(f64::NAN);
    let report = format!(
        "same-place verdict on {} + {} held-out pairs (balanced accuracy, halves of the photos / places left out): \
         FPN + inliers {:.3} / {:.3} (score alone {:.3}), GeM + inliers {:.3} / {:.3} (score alone {:.3})",
        same.len(),
        other.len(),
        fpn.accuracy,
        new_places(&fpn),
        score_alone(&fpn_pairs),
        gem.accuracy,
        new_places(&gem),
        score_alone(&gem_pairs)
    );
    Ok((fpn, gem, report))
}

/// `ur2kid calibrate`: the verdict of a heads file fitted again on the photos it held out
/// (its metadata names them), with the report's verdict line replaced; returns the file's
/// bytes and the report.
pub fn recalibrate(
    file: &[u8],
    data: &Path,
    log_dir: &Path,
    pairs: usize,
    device: &Device,
    weights: &Path,
) -> Result<(Vec<u8>, String)> {
    let started = Instant::now();
    let device = device.clone().without_autodiff();
    let (heads, mut info) = Heads::from_bytes(file, &device)?;
    let v = info.validation.clone();
    if v.places.is_empty() {
        return Err(Error::InvalidArgument("the heads file names no held-out places to calibrate on".into()));
    }
    let backbone = std::fs::read(weights).map_err(|e| Error::io(weights, e))?;
    let mut model = Ur2kid::from_bytes(&backbone, device.clone())?;
    model.install_heads((heads.clone(), info.clone()), 0)?;
    // The seed the heads were trained with draws the same pairs as their training did.
    let settings = VerdictSettings { data, log_dir, pairs, seed: v.seed };
    let photos = data::scan(data)?;
    let split = data::split(&photos, &v.places, v.share, v.seed);
    std::fs::create_dir_all(log_dir).map_err(|e| Error::io(log_dir, e))?;
    let (fpn, gem, report) = calibrate_verdicts(&mut model, &photos, &split.val, &settings)?;
    (info.same_place_fpn, info.same_place_gem) = (Some(fpn), Some(gem));
    let trained = info.training.split("; same-place verdict").next().unwrap_or_default().to_string();
    info.training = format!("{trained}; {report} (ur2kid calibrate)");
    let minutes = started.elapsed().as_secs_f64() / 60.0;
    Ok((heads.to_bytes(&info)?, format!("{report}\n{minutes:.1} min")))
}

fn write_logs(dir: &Path, history: &[EpochLog], baseline: &Baseline) -> Result<()> {
    let mut csv = String::from(
        "epoch,lr,train_loss,train_matching,train_contrastive,train_distillation,val_loss,val_matching,\
         val_contrastive,val_distillation,val_tuple_accuracy,teacher_tuple_accuracy,val_map_places,gem_map_places,\
         val_map_gps,gem_map_gps,val_recall1_places,val_warp_mma3,teacher_warp_mma3,seconds\n",
    );
    for l in history {
        csv.push_str(&format!(
            "{},{:.6},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.1}\n",
            l.epoch,
            l.lr,
            l.train.total,
            l.train.matching,
            l.train.contrastive,
            l.train.distillation,
            l.val.total,
            l.val.matching,
            l.val.contrastive,
            l.val.distillation,
            l.val_tuple_accuracy,
            baseline.teacher_tuple_accuracy,
            l.val_map_places,
            baseline.gem_places,
            l.val_map_gps,
            baseline.gem_gps,
            l.val_recall1_places,
            l.val_warp_mma,
            baseline.teacher_warp_mma,
            l.seconds
        ));
    }
    let path = dir.join("training.csv");
    std::fs::write(&path, csv).map_err(|e| Error::io(&path, e))?;
    let series = |name: &'static str, f: &dyn Fn(&EpochLog) -> f64| (name, history.iter().map(f).collect::<Vec<_>>());
    let losses = [
        series("train matching", &|l| l.train.matching),
        series("val matching", &|l| l.val.matching),
        series("train contrastive", &|l| l.train.contrastive),
        series("val contrastive", &|l| l.val.contrastive),
        series("val distill x10", &|l| l.val.distillation * 10.0),
    ];
    let figures = [
        series("map places", &|l| l.val_map_places),
        series("gem places", &|_| baseline.gem_places),
        series("map gps", &|l| l.val_map_gps),
        series("gem gps", &|_| baseline.gem_gps),
        series("warped mma3", &|l| l.val_warp_mma),
        series("teacher mma3", &|_| baseline.teacher_warp_mma),
    ];
    let img = plot::chart(&[("losses by epoch", &losses[..]), ("validation by epoch", &figures[..])]);
    let path = dir.join("training.png");
    img.save(&path).map_err(|e| Error::InvalidArgument(format!("{}: {e}", path.display())))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn calibration_finds_the_rule_and_validates_it_across_folds() {
        // Same-place pairs: a high score or many inliers; other places: neither.
        let pair = |score, inliers, same_place, places: [usize; 2], half| VerdictPair {
            score,
            inliers,
            same_place,
            places,
            half,
        };
        let mut pairs = Vec::new();
        for k in 0..20 {
            let (place, half) = (k % 4, Some(k / 4 % 2));
            pairs.push(pair(0.9, 5, true, [place; 2], half));
            pairs.push(pair(0.6, 200, true, [place; 2], half));
            pairs.push(pair(0.6, 3, false, [place, (place + 1) % 4], half));
            pairs.push(pair(0.7, 0, false, [place, (place + 2) % 4], None));
        }
        let rule = calibrate(&pairs);
        assert_eq!(rule.accuracy, 1.0, "{rule:?}");
        assert_eq!(rule.accuracy_new_places, Some(1.0), "{rule:?}");
        assert!(pairs.iter().all(|p| rule.judge(p.score, p.inliers) == p.same_place), "{rule:?}");
        assert!(rule.inlier_weight > 0.0, "the score alone cannot separate these: {rule:?}");
    }

    #[test]
    fn a_place_unlike_the_others_lowers_only_the_new_place_accuracy() {
        // Places 0-2 separate at a score of 0.8; place 3's same-place pairs score 0.75, as
        // its photos look less alike: rules fitted without it misjudge them.
        let mut pairs = Vec::new();
        for k in 0..40 {
            let (place, half) = (k % 4, Some(k / 4 % 2));
            let score = if place == 3 { 0.75 } else { 0.85 };
            pairs.push(VerdictPair { score, inliers: 0, same_place: true, places: [place; 2], half });
            let other = [place, (place + 1) % 3];
            pairs.push(VerdictPair { score: 0.7, inliers: 0, same_place: false, places: other, half });
        }
        let rule = calibrate(&pairs);
        assert_eq!(rule.accuracy, 1.0, "both halves hold place 3: {rule:?}");
        let new_places = rule.accuracy_new_places.expect("places left out");
        assert!(new_places < 1.0, "{rule:?}");
    }
}
