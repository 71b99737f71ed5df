//! The backends agree: burn-flex (native default), burn-ndarray (the wasm fallback) and burn's
//! wgpu (the GPU path; Vulkan here, on Mesa's lavapipe when there is no GPU) give the same
//! features for the same photo, through the trained heads (student detection and description,
//! the FPN) as through the teacher.

mod common;

use burn::tensor::Device;
use ur2kid::config::parse_value;
use ur2kid::features::global::cosine;
use ur2kid::{Features, Ur2kid};

fn extract(device: Device, heads: &str) -> Features {
    let bytes = std::fs::read(common::weights_dir().join("ur2kid-lite0.bpk")).unwrap();
    let mut model = Ur2kid::from_bytes(&bytes, device).unwrap();
    let (detect_on, descriptor, global) = match heads {
        "teacher" => ("teacher", "teacher", "gem"),
        _ => ("student", "student", "fpn"),
    };
    let pairs = [("maxSize", "512"), ("detectOn", detect_on), ("descriptor", descriptor), ("global", global)];
    model.configure(pairs.map(|(k, v)| (k, parse_value(v)))).unwrap();
    pollster::block_on(model.extract(&common::open("homography/oxford-affine/boat/img1.png"))).unwrap()
}

/// Same global descriptor, and the keypoints away from the score cut-off coincide with
/// the same descriptors.
fn assert_agree(a: &Features, b: &Features, name: &str) {
    let (a, b) = (&a.sparse, &b.sparse);
    let g = cosine(&a.global, &b.global);
    assert!(g > 0.9999, "{name}: global cosine {g}");
    let mut same = 0;
    for (i, p) in a.keypoints.iter().enumerate() {
        let hit = b.keypoints.iter().position(|q| (p[0] - q[0]).abs() < 0.05 && (p[1] - q[1]).abs() < 0.05);
        if let Some(j) = hit {
            let cos = cosine(a.descriptor(i), b.descriptor(j));
            assert!(cos > 0.999, "{name}: descriptor cosine {cos}");
            same += 1;
        }
    }
    assert!(same as f64 >= 0.98 * a.len() as f64, "{name}: {same} of {} keypoints coincide", a.len());
}

#[test]
fn flex_and_ndarray_agree() {
    for heads in ["teacher", "trained"] {
        #[allow(deprecated)]
        assert_agree(&extract(Device::flex(), heads), &extract(Device::ndarray(), heads), &format!("ndarray, {heads}"));
    }
}

#[test]
fn wgpu_agrees_with_the_cpu() {
    let backend = pollster::block_on(ur2kid::Backend::new(ur2kid::BackendChoice::Wgpu))
        .unwrap_or_else(|e| panic!("{e} (no GPU: install Mesa's Vulkan drivers, Debian package mesa-vulkan-drivers)"));
    eprintln!("wgpu adapter: {}", backend.adapter);
    for heads in ["teacher", "trained"] {
        assert_agree(
            &extract(Device::flex(), heads),
            &extract(backend.device.clone(), heads),
            &format!("wgpu, {heads}"),
        );
    }
}
