//! The CPU backends agree: burn-flex (native default) and burn-ndarray (the wasm fallback)
//! give the same features for the same photo.

mod common;

use burn::tensor::Device;
use ur2kid::{Features, Ur2kid};

fn extract(device: Device) -> Features {
    let bytes = std::fs::read(common::weights_dir().join("ur2kid-lite0.bpk")).unwrap();
    let mut model = Ur2kid::from_bytes(&bytes, device).unwrap();
    model.config.max_size = 512;
    pollster::block_on(model.extract(&common::open("homography/oxford-affine/boat/img1.png"))).unwrap()
}

#[test]
fn flex_and_ndarray_agree() {
    let flex = extract(Device::flex());
    #[allow(deprecated)]
    let nd = extract(Device::ndarray());
    let g: f32 = flex.global.iter().zip(&nd.global).map(|(a, b)| a * b).sum();
    assert!(g > 0.9999, "global cosine {g}");
    // Keypoints near the score cut-off may swap; the rest must coincide.
    let mut same = 0;
    for (i, p) in flex.keypoints.iter().enumerate() {
        let hit = nd.keypoints.iter().position(|q| (p[0] - q[0]).abs() < 0.05 && (p[1] - q[1]).abs() < 0.05);
        if let Some(j) = hit {
            let cos: f32 = flex.descriptor(i).iter().zip(nd.descriptor(j)).map(|(a, b)| a * b).sum();
            assert!(cos > 0.999, "descriptor cosine {cos}");
            same += 1;
        }
    }
    assert!(same as f64 >= 0.98 * flex.len() as f64, "{same} of {} keypoints coincide", flex.len());
}
