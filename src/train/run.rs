//! `ur2kid train` stage by stage: the collection, the frozen backbone's features, verified
//! positives, validation baselines, the epochs, and the calibrated heads file.

use super::*;

/// The whole training run; returns a report for people to read.
pub fn run(config: &TrainConfig, device: &Device, weights: PathBuf) -> Result<String> {
    let started = Instant::now();
    let mut run = Run::open(config, device, &weights)?;
    let features = run.cache_features()?;
    let positives = run.verified_positives(&features.cached)?;
    let validation = run.validation(&features, &positives)?;
    let epochs = run.epochs(&features, &positives, &validation)?;
    run.finish(
        epochs,
        &validation.baseline,
        Seconds { started, features: features.seconds, positives: positives.seconds },
    )
}

/// What every stage reads: the settings, the model, the collection and its split.
struct Run<'a> {
    config: &'a TrainConfig,
    device: Device,
    model: Ur2kid,
    cache_dir: PathBuf,
    features_dir: PathBuf,
    settings: CacheSettings,
    photos: Vec<Photo>,
    split: data::Split,
}

/// The backbone's features of the training and held-out photos (indexed like the photos), and
/// the held-out photos' warped copies.
struct Cache {
    cached: Vec<Cached>,
    sets: ValidationSets,
    warps: Vec<WarpCheck>,
    seconds: f64,
}

/// Verified positive pairs, as the queries of each part of the split that have one.
struct Positives {
    train: Vec<(usize, Vec<usize>)>,
    val: Vec<(usize, Vec<usize>)>,
    seconds: f64,
}

/// The fixed validation tuples and what the untrained heads score on the held-out photos.
struct Validation {
    tuples: Vec<Tuple>,
    baseline: Baseline,
}

/// The heads picked after the epochs, and the state they were picked from.
struct Epochs {
    best: Heads,
    state: Checkpoint,
    heads_config: HeadsConfig,
}

struct Seconds {
    started: Instant,
    features: f64,
    positives: f64,
}

impl<'a> Run<'a> {
    fn open(config: &'a TrainConfig, device: &Device, weights: &Path) -> Result<Self> {
        let device = device.clone().without_autodiff();
        let bytes = std::fs::read(weights).map_err(|e| Error::io(weights, e))?;
        let model = Ur2kid::from_bytes(&bytes, device.clone())?;
        let cache_dir = config.cache.clone().unwrap_or_else(|| {
            std::env::var_os("HOME").map(PathBuf::from).unwrap_or_default().join(".cache/ur2kid/train")
        });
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
        let settings = CacheSettings {
            local_size: config.local_size,
            keypoints: config.keypoints,
            global_size: config.global_size,
            b2_weight: config.b2_weight,
            weights: cache::fnv1a(&[&bytes]),
        };
        Ok(Self { config, device, model, cache_dir, features_dir, settings, photos, split })
    }

    /// The frozen backbone's features, once (computed or read from the cache); held-out place
    /// photos' warped copies under known homographies.
    fn cache_features(&self) -> Result<Cache> {
        let (config, photos) = (self.config, &self.photos);
        let t = Instant::now();
        let used: Vec<usize> = self.split.train.iter().chain(&self.split.val).copied().collect();
        let mut cached: Vec<Cached> = vec![Cached::default(); photos.len()];
        let mut computed = 0;
        for (k, &i) in used.iter().enumerate() {
            let (c, fresh) = cache::load_or_compute(&self.model, &self.features_dir, &photos[i].path, &self.settings)?;
            computed += fresh as usize;
            cached[i] = c;
            progress("features", k + 1, used.len(), &format!("({computed} computed)"), t);
        }
        let sets = ValidationSets::new(photos, &self.split.val);
        let mut warps = Vec::new();
        let mut rng = Rng(config.seed ^ 0x3a7b);
        for (k, &i) in sets.places.iter().take(config.warp_photos).enumerate() {
            let (w, h) = (cached[i].teacher.width, cached[i].teacher.height);
            let hom = warp::random_homography(w, h, &mut rng, 25.0, 0.6);
            let key: Vec<u8> = hom.iter().flat_map(|v| v.to_le_bytes()).collect();
            let warped = |img| warp::warp(&img, &hom);
            let (c, _) = cache::load_or_compute_with(
                &self.model,
                &self.features_dir,
                &photos[i].path,
                &self.settings,
                &key,
                warped,
            )?;
            warps.push(WarpCheck { photo: i, homography: hom, warped: c });
            progress("warped copies", k + 1, sets.places.len().min(config.warp_photos), "", t);
        }
        Ok(Cache { cached, sets, warps, seconds: t.elapsed().as_secs_f64() })
    }

    /// Positives verified by matching, kept in a file keyed by everything they depend on.
    fn verified_positives(&self, cached: &[Cached]) -> Result<Positives> {
        let (config, photos, split) = (self.config, &self.photos, &self.split);
        let t = Instant::now();
        let pools: Vec<u8> = split.train.iter().chain(&split.val).flat_map(|i| i.to_le_bytes()).collect();
        let key = format!(
            "positives v2 candidates {} min inliers {} weights {:016x} b2 {} local {} keypoints {} photos {} split {:016x}",
            config.candidates,
            config.min_inliers,
            self.settings.weights,
            config.b2_weight,
            config.local_size,
            config.keypoints,
            photos.len(),
            cache::fnv1a(&[&pools, &split.train.len().to_le_bytes()])
        );
        let pairs_file = self.cache_dir.join("positives.tsv");
        let positives = match tuples::read_positives(&pairs_file, &key, photos) {
            Some(p) => p,
            None => {
                let mut all = Vec::new();
                for pool in [&split.train, &split.val] {
                    let t0 = Instant::now();
                    all.extend(tuples::verify_positives(
                        &self.model,
                        photos,
                        cached,
                        pool,
                        config.candidates,
                        config.min_inliers,
                        |d, n| progress("verifying", d, n, "", t0),
                    )?);
                }
                tuples::write_positives(&pairs_file, &key, photos, &all)?;
                all
            }
        };
        let seconds = t.elapsed().as_secs_f64();
        let (train, val) = (positives_within(&positives, &split.train), positives_within(&positives, &split.val));
        eprintln!(
            "{} verified pairs; {} training and {} validation queries have a positive",
            positives.len(),
            train.len(),
            val.len()
        );
        if train.is_empty() {
            return Err(Error::InvalidArgument("no verified positive pairs to train on".into()));
        }
        Ok(Positives { train, val, seconds })
    }

    /// Validation tuples, fixed and mined by the untrained GeM, and the untrained baselines.
    fn validation(&self, features: &Cache, positives: &Positives) -> Result<Validation> {
        let (cached, val) = (&features.cached, &self.split.val);
        let gem = |i: usize| cached[i].teacher.global.clone();
        let mut rng = Rng(self.config.seed);
        let tuples = tuples::mine(&self.photos, &gem, &positives.val, val, self.config.negatives, |n| rng.below(n));
        let val_gem: Vec<Vec<f32>> = val.iter().map(|&i| gem(i)).collect();
        let (gem_places, gem_gps) = features.sets.scores(&self.photos, val, &val_gem);
        let teacher_accuracy = teacher_tuple_accuracy(&tuples, cached, &self.device);
        let teacher_mma = warp_mma(&features.warps, cached, &self.device, None)?;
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
        Ok(Validation { tuples, baseline })
    }

    /// The held-out figures of the heads as they are now, logged and told.
    fn validate(
        &self,
        trainer: &Trainer,
        (features, validation): (&Cache, &Validation),
        (epoch, lr, train, seconds): (usize, f64, Losses, f64),
    ) -> EpochLog {
        let (cached, val, baseline) = (&features.cached, &self.split.val, &validation.baseline);
        let eval = trainer.evaluate(&validation.tuples, cached, val);
        let (places, gps) = features.sets.scores(&self.photos, val, &eval.globals);
        let student = (&trainer.snapshot().student, self.config.block_weights());
        let log = EpochLog {
            epoch,
            lr,
            train,
            val: eval.losses,
            val_tuple_accuracy: eval.tuple_accuracy,
            val_map_places: places.map(),
            val_map_gps: gps.map(),
            val_recall1_places: places.recall(1),
            val_warp_mma: warp_mma(&features.warps, cached, &self.device, Some(student)).unwrap_or(f64::NAN),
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
    }

    /// The epochs (or what a checkpoint left of them): mining with the current pyramid, Adam
    /// steps, validation, and the best student and pyramid kept apart.
    fn epochs(&self, features: &Cache, positives: &Positives, validation: &Validation) -> Result<Epochs> {
        let (config, cached) = (self.config, &features.cached);
        let variant = self.model.variant();
        let heads_config =
            HeadsConfig::for_variant(variant, config.student_dims.clone(), config.fpn_dim, config.fpn_pool);
        let mut trainer = Trainer::new(&heads_config, config, &self.device, cached, &self.split.train);
        let checkpoint_dir = self.cache_dir.join("checkpoint");
        let mut state = Checkpoint {
            epochs_done: 0,
            rng: Rng(config.seed ^ 0xe90c),
            history: Vec::new(),
            seconds: 0.0,
            best_student_epoch: 0,
            best_fpn_epoch: 0,
        };
        let mut best = trainer.snapshot();
        if config.resume && checkpoint_dir.join("state.json").exists() {
            state = trainer.load_checkpoint(&checkpoint_dir)?;
            let path = checkpoint_dir.join("best.bpk");
            best = Heads::from_bytes(&std::fs::read(&path).map_err(|e| Error::io(&path, e))?, &self.device)?.0;
            eprintln!("resumed after epoch {}", state.epochs_done);
        } else {
            let nan = f64::NAN;
            let start = Losses { matching: nan, contrastive: nan, distillation: nan, total: nan };
            state.history.push(self.validate(&trainer, (features, validation), (0, 0.0, start, 0.0)));
        }
        let mut rng = state.rng.clone();
        for epoch in state.epochs_done..config.epochs {
            let t_epoch = Instant::now();
            let lr = config.lr * (-0.1 * epoch as f64).exp();
            let train = self.epoch(&mut trainer, cached, &positives.train, (epoch, lr), &mut rng);
            let log = self.validate(
                &trainer,
                (features, validation),
                (epoch + 1, lr, train, t_epoch.elapsed().as_secs_f64()),
            );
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
            write_logs(&config.log_dir, &state.history, &validation.baseline)?;
        }
        eprintln!(
            "keeping the student of epoch {} and the pyramid of epoch {}",
            state.best_student_epoch, state.best_fpn_epoch
        );
        Ok(Epochs { best, state, heads_config })
    }

    /// One epoch's tuples mined with the pyramid as it is, then its batches' Adam steps; the
    /// mean training losses.
    fn epoch(
        &self,
        trainer: &mut Trainer,
        cached: &[Cached],
        train_queries: &[(usize, Vec<usize>)],
        (epoch, lr): (usize, f64),
        rng: &mut Rng,
    ) -> Losses {
        let config = self.config;
        let plain = trainer.snapshot();
        let global = |i: usize| -> Vec<f32> {
            let g = plain.fpn.global(&cached[i].levels_on(&self.device));
            pollster::block_on(crate::readback::floats(g)).unwrap_or_default()
        };
        let mut queries = train_queries.to_vec();
        shuffle(&mut queries, rng.next_u64());
        queries.truncate(config.queries);
        let mut pool = self.split.train.clone();
        shuffle(&mut pool, rng.next_u64());
        pool.truncate(config.pool);
        let t_mine = Instant::now();
        let tuples = tuples::mine(&self.photos, &global, &queries, &pool, config.negatives, |n| rng.below(n));
        eprintln!("epoch {}: mined {} tuples in {:.0} s", epoch + 1, tuples.len(), t_mine.elapsed().as_secs_f64());
        let mut sum = Losses::default();
        let batches: Vec<&[Tuple]> = tuples.chunks(config.batch).collect();
        let t_batches = Instant::now();
        for (b, batch) in batches.iter().enumerate() {
            sum.add(&trainer.step(batch, cached, lr), 1.0);
            let m = sum.divided((b + 1) as f64);
            let line = format!(
                "loss {:.4} (matching {:.4}, contrastive {:.4}, distillation {:.4})",
                m.total, m.matching, m.contrastive, m.distillation
            );
            progress(&format!("epoch {}/{}", epoch + 1, config.epochs), b + 1, batches.len(), &line, t_batches);
        }
        sum.divided(batches.len().max(1) as f64)
    }

    /// The same-place verdict, calibrated on held-out pairs through the whole pipeline; the
    /// report, and the heads file written with both.
    fn finish(&mut self, epochs: Epochs, baseline: &Baseline, seconds: Seconds) -> Result<String> {
        let config = self.config;
        let t = Instant::now();
        let Epochs { best: mut heads, state, heads_config } = epochs;
        let validation =
            ValidationSplit { places: self.split.val_places.clone(), share: config.val_share, seed: config.seed };
        let mut info = provisional_info(&heads_config);
        let pool = (&self.photos[..], &self.split.train[..]);
        let whitened = fit_whitening(&mut self.model, (&mut heads, &mut info), pool, config.whiten)?;
        let heads_config = info.config.clone();
        self.model.set_heads(&heads.to_bytes(&info)?)?;
        let verdict = VerdictSettings {
            data: &config.data,
            log_dir: &config.log_dir,
            pairs: config.verdict_pairs,
            seed: config.seed,
        };
        let (fpn_rule, gem_rule, verdict_report) =
            calibrate_verdicts(&mut self.model, &self.photos, &self.split.val, &verdict)?;
        let calibrate_seconds = t.elapsed().as_secs_f64();
        let total_seconds = seconds.started.elapsed().as_secs_f64();
        let logged = |k: usize| state.history.iter().find(|l| l.epoch == k).cloned();
        let (student, fpn) = (logged(state.best_student_epoch), logged(state.best_fpn_epoch));
        let report = format!(
            "ur2kid train --data {} --epochs {} --queries {} --student-dims {} --fpn-dim {} --seed {} (validation places: {}); \
             {:.1} min on {} CPU threads (features {:.0} s, verification {:.0} s, epochs {:.0} s, calibration {:.0} s); \
             student of epoch {}: warped held-out MMA@3 {:.3} (teacher {:.3}), tuple accuracy {:.3} (teacher {:.3}); pyramid of \
             epoch {}: validation mAP {:.3} on \
             places (untrained GeM {:.3}), {:.3} on GPS photos (GeM {:.3}){}; {verdict_report}",
            config.data.display(),
            config.epochs,
            config.queries,
            config.student_dims.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(","),
            config.fpn_dim,
            config.seed,
            self.split.val_places.join(","),
            total_seconds / 60.0,
            std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
            seconds.features,
            seconds.positives,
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
            match &heads_config.whitening {
                Some(w) if whitened => format!("; whitening β = {} on {} training photos", w.beta, w.photos),
                _ => "; no whitening (fewer training photos than dimensions)".into(),
            },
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
}

/// Each photo of `pool` with its verified positives within `pool`.
fn positives_within(positives: &[Positive], pool: &[usize]) -> Vec<(usize, Vec<usize>)> {
    let inside: std::collections::HashSet<usize> = pool.iter().copied().collect();
    let mut map: std::collections::BTreeMap<usize, Vec<usize>> = Default::default();
    for &Positive { a, b, .. } in positives {
        if inside.contains(&a) && inside.contains(&b) {
            map.entry(a).or_default().push(b);
            map.entry(b).or_default().push(a);
        }
    }
    map.into_iter().collect()
}
