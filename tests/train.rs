//! Training: a few Adam steps on a handful of shared training photos lower the loss, and a
//! heads file keeps what it was given.

mod common;

use std::path::Path;

use burn::tensor::{Device, Tensor};
use clap::Parser;
use ur2kid::heads::{Heads, HeadsConfig, HeadsInfo, SamePlaceRule};
use ur2kid::model::Variant;
use ur2kid::train::cache::{self, CacheSettings};
use ur2kid::train::tuples::Tuple;
use ur2kid::train::{TrainConfig, Trainer};

#[derive(Parser)]
struct Args {
    #[command(flatten)]
    train: TrainConfig,
}

fn config(args: &[&str]) -> TrainConfig {
    Args::parse_from(std::iter::once("train").chain(args.iter().copied())).train
}

/// The largest difference between two students' descriptors of the same random teacher rows.
fn student_difference(a: &Heads, b: &Heads, device: &Device) -> f32 {
    let x = Tensor::<2>::random([5, 152], burn::tensor::Distribution::Normal(0.0, 1.0), device);
    (a.student.describe(x.clone(), [0.1, 0.9]) - b.student.describe(x, [0.1, 0.9])).abs().max().into_scalar()
}

#[test]
fn a_few_steps_lower_the_loss() {
    let model = common::model();
    let dir = std::env::temp_dir().join(format!("ur2kid-train-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let settings = CacheSettings { local_size: 320, keypoints: 256, global_size: 256, b2_weight: 0.1, weights: 1 };
    let photos = [
        "south-building/000.jpg",
        "south-building/001.jpg",
        "sakharov-monument/000.jpg",
        "sakharov-monument/001.jpg",
        "lund-street/000.jpg",
        "lund-street/001.jpg",
    ];
    let cached: Vec<_> = photos
        .iter()
        .map(|p| {
            cache::load_or_compute(&model, &dir, &common::data(&format!("train/places/{p}")), &settings).unwrap().0
        })
        .collect();
    // Loaded again from the files just written.
    let again =
        cache::load_or_compute(&model, &dir, &common::data("train/places/lund-street/001.jpg"), &settings).unwrap();
    assert!(!again.1, "the second time comes from the cache");
    assert_eq!(again.0.teacher, cached[5].teacher);
    // Another block weight makes another teacher: computed afresh, not read from these files.
    let reweighed = CacheSettings { b2_weight: 0.5, ..settings };
    let other =
        cache::load_or_compute(&model, &dir, &common::data("train/places/lund-street/001.jpg"), &reweighed).unwrap();
    assert!(other.1, "another block weight is not read from the cache");
    assert_ne!(other.0.teacher.descriptors, cached[5].teacher.descriptors);
    assert!(cached.iter().all(|c| c.teacher.len() > 50 && c.soft.len() == c.teacher.len() && c.levels.len() == 4));
    let batch = vec![
        Tuple { query: 0, positive: 1, negatives: vec![2, 4] },
        Tuple { query: 2, positive: 3, negatives: vec![0, 5] },
        Tuple { query: 4, positive: 5, negatives: vec![1, 3] },
    ];
    let train = config(&["--dropout", "0", "--fpn-dim", "16"]);
    let heads_config =
        HeadsConfig::for_variant(Variant::Lite0, train.student_dims.clone(), train.fpn_dim, train.fpn_pool);
    let mut trainer = Trainer::new(&heads_config, &train, &Device::flex(), &cached, &[0, 2, 4]);
    let before = trainer.evaluate(&batch, &cached, &[]).losses;
    for _ in 0..12 {
        trainer.step(&batch, &cached, 1e-2);
    }
    let after = trainer.evaluate(&batch, &cached, &[]).losses;
    eprintln!("loss {:.4} -> {:.4} ({before:?} -> {after:?})", before.total, after.total);
    assert!(before.total.is_finite() && before.total > 0.0);
    assert!(after.total < 0.8 * before.total, "{before:?} -> {after:?}");
    assert!(after.contrastive < before.contrastive, "{before:?} -> {after:?}");

    // The same steps on burn's wgpu backend (Mesa's lavapipe here), as `--backend wgpu` trains.
    let wgpu = pollster::block_on(ur2kid::Backend::new(ur2kid::BackendChoice::Wgpu))
        .unwrap_or_else(|e| panic!("{e} (install Mesa's Vulkan drivers, Debian package mesa-vulkan-drivers)"));
    let mut on_gpu = Trainer::new(&heads_config, &train, &wgpu.device, &cached, &[0, 2, 4]);
    let start = on_gpu.evaluate(&batch, &cached, &[]).losses;
    for _ in 0..3 {
        on_gpu.step(&batch, &cached, 1e-2);
    }
    let end = on_gpu.evaluate(&batch, &cached, &[]).losses;
    eprintln!("wgpu ({}): loss {:.4} -> {:.4}", wgpu.adapter, start.total, end.total);
    assert!(start.total.is_finite() && end.total < start.total, "{start:?} -> {end:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn heads_files_round_trip_and_refuse_garbage() {
    let device = Device::flex();
    let config = HeadsConfig::for_variant(Variant::Lite0, vec![32, 64], 64, 2);
    assert_eq!(config.teacher_blocks, vec![40, 112]);
    assert_eq!(config.stage_channels, vec![24, 40, 112, 192]);
    let heads = Heads::random(&config, &device);
    let rule = SamePlaceRule { inlier_weight: 0.05, threshold: 0.9, accuracy: 0.95, accuracy_new_places: Some(0.9) };
    let info = HeadsInfo {
        config: config.clone(),
        same_place_fpn: Some(rule),
        same_place_gem: None,
        validation: Default::default(),
        training: "test".into(),
    };
    let bytes = heads.to_bytes(&info).unwrap();
    assert!(bytes.len() < 2_000_000, "{} bytes", bytes.len());
    let (back, back_info) = Heads::from_bytes(&bytes, &device).unwrap();
    assert_eq!(back_info, info);
    let x = Tensor::<2>::random([5, 152], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
    let (a, b) = (heads.student.describe(x.clone(), [0.1, 0.9]), back.student.describe(x, [0.1, 0.9]));
    let diff: f32 = (a - b).abs().max().into_scalar();
    assert!(diff < 1e-2, "fp16 storage keeps the student: {diff}");
    assert!(rule.judge(0.95, 0) && !rule.judge(0.5, 10) && rule.judge(0.8, 20));
    assert!(Heads::from_bytes(b"garbage", &device).is_err());
    assert!(Heads::from_bytes(&bytes[..bytes.len() / 2], &device).is_err());
    let other = HeadsConfig::for_variant(Variant::Lite0, vec![16, 16], 8, 2);
    let wrong = HeadsInfo { config: other, ..info };
    let mismatched = heads.to_bytes(&wrong).unwrap();
    assert!(Heads::from_bytes(&mismatched, &device).is_err(), "shapes that do not fit the metadata");
}

#[test]
fn calibrate_fits_the_verdict_again_on_the_photos_the_heads_held_out() {
    let dir = std::env::temp_dir().join(format!("ur2kid-calibrate-test-{}", std::process::id()));
    for (place, names) in [("lund-street", ["000", "001", "002"]), ("sakharov-monument", ["000", "001", "002"])] {
        std::fs::create_dir_all(dir.join("places").join(place)).unwrap();
        for name in names {
            let from = common::data(&format!("train/places/{place}/{name}.jpg"));
            std::fs::copy(from, dir.join(format!("places/{place}/{name}.jpg"))).unwrap();
        }
    }
    let device = Device::flex();
    let shipped = ur2kid::heads::shipped(Variant::Lite0).expect("the shipped heads");
    let (heads, mut info) = Heads::from_bytes(shipped, &device).unwrap();
    info.validation.places = vec!["lund-street".into(), "sakharov-monument".into()];
    info.same_place_fpn = None;
    let weights = common::weights_dir().join("ur2kid-lite0.bpk");
    let file = heads.to_bytes(&info).unwrap();
    let (bytes, report) =
        ur2kid::train::recalibrate(&file, (&dir, &dir.join("logs")), (3, None), &device, &weights).unwrap();
    eprintln!("{report}");
    let (back, back_info) = Heads::from_bytes(&bytes, &device).unwrap();
    let rule = back_info.same_place_fpn.expect("a rule for the pyramid");
    assert!((0.0..=1.0).contains(&rule.accuracy), "{rule:?}");
    assert!(rule.accuracy_new_places.is_some_and(|a| (0.0..=1.0).contains(&a)), "{rule:?}");
    assert!(back_info.training.ends_with("(ur2kid calibrate)"), "{}", back_info.training);
    assert_eq!(back_info.config, info.config);
    assert_eq!(student_difference(&heads, &back, &device), 0.0, "the heads themselves are not touched");
    assert!(info.config.whitening.is_some() && back.whitening.is_some(), "the shipped whitening is kept");
    // A whitening is fitted only on more training photos than dimensions.
    let e = ur2kid::train::recalibrate(&file, (&dir, &dir.join("logs")), (3, Some(0.25)), &device, &weights);
    assert!(e.is_err_and(|e| e.to_string().contains("too few training photos")));
    let csv = std::fs::read_to_string(dir.join("logs/verdict-pairs.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines[0], "photo_a,photo_b,same_place,fpn_score,gem_score,inliers,matches");
    // Three photos a place: 3 + 3 same-place pairs, at most 3 of them drawn; 3 of the 9 others.
    assert_eq!(lines.len(), 1 + 3 + 3, "{csv}");
    assert!(lines[1..].iter().all(|l| l.split(',').count() == 7 && l.starts_with("places/")), "{csv}");

    let mut nowhere = info.clone();
    nowhere.validation.places.clear();
    let err = ur2kid::train::recalibrate(
        &heads.to_bytes(&nowhere).unwrap(),
        (&dir, &dir),
        (3, None),
        &device,
        Path::new("x"),
    );
    assert!(err.is_err_and(|e| e.to_string().contains("no held-out places")));
    let _ = std::fs::remove_dir_all(&dir);
}

/// `ur2kid train` end to end on a tiny collection: the heads file it writes loads, keeps the
/// run's settings and both verdict rules, its logs are written, and a resumed run (every epoch
/// already done) picks the same heads.
#[test]
fn a_tiny_run_trains_calibrates_and_writes_heads_that_load() {
    let dir = std::env::temp_dir().join(format!("ur2kid-train-run-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    for place in ["south-building", "sakharov-monument", "lund-street", "sceaux-castle"] {
        std::fs::create_dir_all(dir.join("data/places").join(place)).unwrap();
        for k in 0..5 {
            let name = format!("{k:03}.jpg");
            std::fs::copy(
                common::data(&format!("train/places/{place}/{name}")),
                dir.join("data/places").join(place).join(&name),
            )
            .unwrap();
        }
    }
    let path = |p: &str| dir.join(p).to_str().unwrap().to_string();
    let (data, out, cache, logs) = (path("data"), path("heads.bpk"), path("cache"), path("logs"));
    let args = [
        "--data",
        &data,
        "--out",
        &out,
        "--cache",
        &cache,
        "--log-dir",
        &logs,
        "--epochs",
        "2",
        "--queries",
        "6",
        "--batch",
        "3",
        "--negatives",
        "2",
        "--pool",
        "10",
        "--fpn-dim",
        "16",
        "--local-size",
        "320",
        "--keypoints",
        "256",
        "--global-size",
        "256",
        "--candidates",
        "2",
        "--min-inliers",
        "15",
        "--val-places",
        "lund-street,sceaux-castle",
        "--warp-photos",
        "2",
        "--verdict-pairs",
        "4",
        "--lr",
        "1e-2",
    ];
    let weights = common::weights_dir().join("ur2kid-lite0.bpk");
    let device = Device::flex();
    let report = ur2kid::train::run(&config(&args), &device, weights.clone()).unwrap();
    eprintln!("{report}");
    assert!(
        report.contains("--epochs 2") && report.contains("validation places: lund-street,sceaux-castle"),
        "{report}"
    );
    let bytes = std::fs::read(&out).unwrap();
    let (heads, info) = Heads::from_bytes(&bytes, &device).unwrap();
    assert_eq!(info.config.fpn_dim, 16);
    // 16 training photos are too few to whiten a 64-d descriptor: skipped, and said.
    assert!(info.config.whitening.is_none() && info.training.contains("no whitening"), "{}", info.training);
    assert_eq!(info.validation.places, ["lund-street", "sceaux-castle"]);
    assert!(info.same_place_fpn.is_some() && info.same_place_gem.is_some(), "{info:?}");
    assert!(report.starts_with(&info.training), "the report is kept in the file");
    let mut model = common::model();
    model.set_heads(&bytes).expect("the pipeline takes the heads it trained");
    for log in ["training.csv", "training.png", "verdict-pairs.csv"] {
        let text = std::fs::read(dir.join("logs").join(log)).unwrap_or_else(|e| panic!("{log}: {e}"));
        assert!(text.len() > 100, "{log}: {} bytes", text.len());
    }
    let epochs = std::fs::read_to_string(dir.join("logs/training.csv")).unwrap();
    assert_eq!(epochs.lines().count(), 1 + 3, "epochs 0, 1 and 2: {epochs}");

    let resumed = [&args[..], &["--resume"]].concat();
    ur2kid::train::run(&config(&resumed), &device, weights).unwrap();
    let (again, _) = Heads::from_bytes(&std::fs::read(&out).unwrap(), &device).unwrap();
    assert_eq!(student_difference(&heads, &again, &device), 0.0, "resumed after the last epoch: the same best student");
    let _ = std::fs::remove_dir_all(&dir);
}
