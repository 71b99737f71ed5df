//! One training step after another: the losses of a batch of tuples, Adam on the heads,
//! checkpoints.

use super::*;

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
    pub(super) fn add(&mut self, l: &Losses, weight: f64) {
        self.matching += l.matching * weight;
        self.contrastive += l.contrastive * weight;
        self.distillation += l.distillation * weight;
        self.total += l.total * weight;
    }

    pub(super) fn divided(self, n: f64) -> Losses {
        Losses {
            matching: self.matching / n,
            contrastive: self.contrastive / n,
            distillation: self.distillation / n,
            total: self.total / n,
        }
    }
}

pub(super) fn nan_if_null<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// The heads being trained, their optimiser and the settings of the losses.
pub struct Trainer {
    pub heads: Heads,
    pub(super) optim: ModuleOptimizer,
    pub(super) config: TrainConfig,
    pub(super) device: Device,
    pub(super) rng: Rng,
}

pub(super) fn adam(config: &TrainConfig) -> ModuleOptimizer {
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
    pub(super) fn batch_losses(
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

    pub(super) fn read(losses: &[Tensor<1>; 3], weight: f32) -> Losses {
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
        // No tuples: NaN figures, not zeros that would read as a result.
        let n = tuples.len() as f64;
        let losses = sum.divided(n);
        let globals = photos.iter().map(|&i| global(i).into_data().iter::<f32>().collect()).collect();
        Evaluation { losses, tuple_accuracy: wins as f64 / n, globals }
    }

    /// The heads as they are now, on the plain device.
    pub fn snapshot(&self) -> Heads {
        self.heads.valid()
    }

    pub(super) fn save_checkpoint(&self, dir: &Path, state: &Checkpoint) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let fail = |e: String| Error::Weights(format!("checkpoint: {e}"));
        self.heads.clone().save_file(dir.join("heads.bpk")).map_err(|e| fail(format!("{e}")))?;
        self.optim.save(dir.join("optim.bpk")).map_err(|e| fail(format!("{e}")))?;
        let text = serde_json::to_string_pretty(state).map_err(|e| fail(e.to_string()))?;
        std::fs::write(dir.join("state.json"), text).map_err(|e| Error::io(dir, e))
    }

    pub(super) fn load_checkpoint(&mut self, dir: &Path) -> Result<Checkpoint> {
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

pub(super) fn first(t: Tensor<1>) -> f32 {
    t.into_data().iter::<f32>().next().unwrap_or(f32::NAN)
}

/// What a checkpoint keeps besides the weights and the optimiser state.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub(super) struct Checkpoint {
    pub(super) epochs_done: usize,
    pub(super) rng: Rng,
    pub(super) history: Vec<EpochLog>,
    pub(super) seconds: f64,
    /// The epochs whose student (best MMA on the warped held-out photos) and pyramid (best
    /// validation mAP) are kept; 0 is the untrained start.
    pub(super) best_student_epoch: usize,
    pub(super) best_fpn_epoch: usize,
}
