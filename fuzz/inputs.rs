//! What each fuzz target does with its input, shared with `tests/fuzzed.rs`, which replays the
//! inputs the fuzzers found. Any outcome is fine but a panic, a hang or an allocation beyond
//! the limits.

/// Decoding and preprocessing, with a pixel limit small enough (256x256) to keep runs fast.
pub fn decode(data: &[u8]) {
    if let Ok(img) = ur2kid::image::decode_with(data, 1 << 16) {
        let input = ur2kid::image::NetInput::new(&img, 64);
        let contrast = ur2kid::image::Contrast::new(&input);
        let _ = contrast.std_around(input.width as f64 / 2.0, input.height as f64 / 2.0, 8);
    }
    let _ = ur2kid::image::probe(data);
}

/// The index file format: whatever reads back must write back the same bytes and search.
pub fn index(data: &[u8]) {
    if let Ok(index) = ur2kid::retrieval::Index::from_bytes(data) {
        let bytes = index.to_bytes().unwrap();
        let again = ur2kid::retrieval::Index::from_bytes(&bytes).expect("an index reads back what it wrote");
        assert_eq!(again.to_bytes().unwrap(), bytes);
        if let Some(id) = index.ids().next() {
            let features = index.features(id).expect("listed id");
            let _ = index.search(&features.global, 3);
        }
    }
}

/// The features JSON reader (`ur2kid extract`'s output, read by `ur2kid match`).
pub fn features_json(data: &[u8]) {
    if let Ok(f) = ur2kid::SparseFeatures::from_json(data) {
        f.check().expect("features read are checked");
        for i in 0..f.len() {
            assert_eq!(f.descriptor(i).len(), f.descriptor_dim);
        }
    }
}
