//! The converted ImageNet weights are right: real photos land in their ImageNet classes.
//! Needs weights/ (scripts/fetch-weights) and the shared data.

mod common;

use ur2kid::model::Variant;
use ur2kid::{Error, Ur2kid, classify, weights};

fn top5(model: &Ur2kid, head: &ur2kid::model::Classifier, rel: &str) -> Vec<(usize, f32)> {
    pollster::block_on(classify::top_k(model, head, &common::open(rel), 5)).unwrap()
}

#[test]
fn photos_are_classified_into_their_imagenet_classes() {
    let model = common::model();
    assert_eq!(model.variant(), Variant::Lite0);
    let bytes = std::fs::read(common::weights_dir().join(weights::classifier_file(Variant::Lite0))).unwrap();
    let head = weights::load_classifier(&bytes, Variant::Lite0, model.device()).unwrap();
    // ImageNet: 497 church, 538 dome, 536 dock, 449 boathouse, 670 motor scooter, 665 moped.
    let church = top5(&model, &head, "pairs/sacre_coeur1.jpg");
    assert_eq!(church[0].0, 497, "{church:?}");
    assert!(church[0].1 > 0.3, "{church:?}");
    assert!(church.iter().any(|c| c.0 == 538), "{church:?}");
    let boat = top5(&model, &head, "homography/oxford-affine/boat/img1.png");
    assert!([536, 449].contains(&boat[0].0), "{boat:?}");
    let bikes = top5(&model, &head, "homography/oxford-affine/bikes/img1.png");
    assert!([670, 665].contains(&bikes[0].0) && [670, 665].contains(&bikes[1].0), "{bikes:?}");
}

#[test]
fn weights_file_is_small_and_fp16() {
    let size = std::fs::metadata(common::weights_dir().join("ur2kid-lite0.bpk")).unwrap().len();
    assert!(size <= 5_000_000, "{size} bytes");
    // 2.3 M parameters at 2 bytes each, plus the header.
    assert!(size > 4_000_000, "{size} bytes");
}

#[test]
fn corrupt_weights_are_an_error() {
    let bytes = std::fs::read(common::weights_dir().join("ur2kid-lite0.bpk")).unwrap();
    let device = burn::tensor::Device::flex();
    for bad in [vec![], b"not a weights file".to_vec(), bytes[..bytes.len() / 2].to_vec()] {
        match Ur2kid::from_bytes(&bad, device.clone()) {
            Err(Error::Weights(_)) => {}
            Err(other) => panic!("expected a weights error, got {other:?}"),
            Ok(_) => panic!("{} bytes of garbage loaded", bad.len()),
        }
    }
    let head = std::fs::read(common::weights_dir().join(weights::classifier_file(Variant::Lite0))).unwrap();
    assert!(Ur2kid::from_bytes(&head, device).is_err(), "the classifier file is not a backbone");
}
