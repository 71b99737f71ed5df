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
mod calibration;
mod config;
pub mod data;
mod init;
pub mod loss;
mod plot;
mod report;
mod trainer;
pub mod tuples;
mod validation;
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

pub use calibration::*;
pub use config::*;
use init::*;
use report::*;
pub use trainer::*;
pub use validation::*;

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
