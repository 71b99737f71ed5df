//! The fuzz targets' checks (`fuzz/inputs.rs`, run by `cargo fuzz`; docs/hardening.md) in the
//! normal suite: over the bad-input corpus, damaged copies of real index and features files,
//! and every input a fuzzer found failing once (`fuzz/regressions/<target>/`).

#[path = "corpus/cases.rs"]
mod cases;
#[path = "../fuzz/inputs.rs"]
mod inputs;

use ur2kid::SparseFeatures;

fn regressions(target: &str) -> Vec<Vec<u8>> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/regressions").join(target);
    let Ok(entries) = std::fs::read_dir(&dir) else { return Vec::new() };
    entries.map(|e| std::fs::read(e.unwrap().path()).unwrap()).collect()
}

/// Cut at every 97th byte and with bytes flipped, as a fuzzer would start.
fn damaged(bytes: &[u8]) -> Vec<Vec<u8>> {
    let mut out: Vec<Vec<u8>> = (0..bytes.len()).step_by(97).map(|n| bytes[..n].to_vec()).collect();
    for i in (0..bytes.len()).step_by(53) {
        let mut b = bytes.to_vec();
        b[i] ^= 0x5a;
        out.push(b);
    }
    out
}

fn features(n: usize, dim: usize) -> SparseFeatures {
    let unit = |i: usize| {
        let v: Vec<f32> = (0..dim).map(|k| ((i * 31 + k * 7) % 13) as f32 - 6.0).collect();
        let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.into_iter().map(|x| x / norm).collect::<Vec<_>>()
    };
    SparseFeatures {
        width: 640,
        height: 480,
        keypoints: (0..n).map(|i| [i as f32 * 3.5, i as f32 * 1.25]).collect(),
        scores: (0..n).map(|i| 1.0 + i as f32).collect(),
        descriptors: (0..n).flat_map(unit).collect(),
        descriptor_dim: dim,
        global: unit(99),
    }
}

#[test]
fn decoding_takes_the_corpus_and_the_fuzzers_finds() {
    for case in cases::cases() {
        inputs::decode(&case.bytes);
    }
    regressions("decode").iter().for_each(|r| inputs::decode(r));
}

#[test]
fn the_index_reader_takes_damaged_files() {
    for bits in [8, 4] {
        let mut index = ur2kid::retrieval::Index::with_descriptor_bits(bits).unwrap();
        index.add("a.jpg", &features(5, 16), 1, &ur2kid::Config::default(), "test").unwrap();
        index.add("b/c.png", &features(3, 16), 2, &ur2kid::Config::default(), "test").unwrap();
        let bytes = index.to_bytes().unwrap();
        inputs::index(&bytes);
        damaged(&bytes).iter().for_each(|d| inputs::index(d));
    }
    regressions("index").iter().for_each(|r| inputs::index(r));
}

#[test]
fn the_features_reader_takes_damaged_json() {
    let f = features(4, 8);
    let json = serde_json::json!({
        "width": f.width, "height": f.height, "keypoints": f.keypoints, "scores": f.scores,
        "descriptors": f.descriptors.chunks(8).collect::<Vec<_>>(), "global": f.global,
    })
    .to_string();
    assert_eq!(SparseFeatures::from_json(json.as_bytes()).unwrap(), f);
    inputs::features_json(json.as_bytes());
    damaged(json.as_bytes()).iter().for_each(|d| inputs::features_json(d));
    regressions("features_json").iter().for_each(|r| inputs::features_json(r));
}
