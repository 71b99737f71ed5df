//! Training: a few Adam steps on a handful of shared training photos lower the loss, and a
//! heads file keeps what it was given.

mod common;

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

#[test]
fn a_few_steps_lower_the_loss() {
    let model = common::model();
    let dir = std::env::temp_dir().join(format!("ur2kid-train-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let settings = CacheSettings { local_size: 320, keypoints: 256, global_size: 256, weights: 1 };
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
    let rule = SamePlaceRule { inlier_weight: 0.05, threshold: 0.9, accuracy: 0.95 };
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
    let (a, b) = (heads.student.describe(x.clone()), back.student.describe(x));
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
