//! The photo index: add, search, remove, save and load; clear errors for files of another
//! format version or cut short; real photos of one place found first.

mod common;

use ur2kid::features::global::cosine;
use ur2kid::retrieval::{FORMAT_VERSION, Index};
use ur2kid::{Config, SparseFeatures};

fn features(axis: usize, n: usize) -> SparseFeatures {
    common::sparse_features(axis, n, 8, 0.5)
}

#[test]
fn add_search_remove_save_load() {
    let config = Config::default();
    // 8-bit descriptors, to compare with what was added (the default 1 bit keeps their signs).
    let mut index = Index::with_descriptor_bits(8).unwrap();
    for axis in 0..6 {
        index.add(&format!("photo{axis}.jpg"), &features(axis, 3 + axis), axis as u64, &config, "test").unwrap();
    }
    assert_eq!(index.len(), 6);
    let hits = index.search(&features(2, 1).global, 3).unwrap();
    assert_eq!(hits.len(), 3);
    assert_eq!(hits[0].id, "photo2.jpg");
    assert!((hits[0].score - 1.0).abs() < 1e-3 && hits[0].score >= hits[1].score && hits[1].score >= hits[2].score);

    // Replacing keeps one entry per id; removing takes it out of the search.
    index.add("photo2.jpg", &features(2, 4), 99, &config, "test").unwrap();
    assert_eq!((index.len(), index.stamp("photo2.jpg")), (6, Some(99)));
    assert!(index.remove("photo2.jpg") && !index.remove("photo2.jpg"));
    assert!(index.search(&features(2, 1).global, 6).unwrap().iter().all(|h| h.id != "photo2.jpg"));

    let bytes = index.to_bytes().unwrap();
    let loaded = Index::from_bytes(&bytes).unwrap();
    assert_eq!(loaded.to_bytes().unwrap(), bytes);
    let query = features(4, 1).global;
    assert_eq!(loaded.search(&query, 5).unwrap(), index.search(&query, 5).unwrap());
    // Strongest first; positions within a 65,536th of the side, descriptors of unit length
    // within 8 bits' rounding of what was added.
    let back = loaded.features("photo4.jpg").unwrap();
    let original = features(4, 7);
    assert_eq!(back.len(), 7);
    assert!(back.scores.windows(2).all(|w| w[0] >= w[1]), "{:?}", back.scores);
    for (k, i) in (0..7).rev().enumerate() {
        let ([x, y], [bx, by]) = (original.keypoints[i], back.keypoints[k]);
        assert!((x - bx).abs() < 0.01 && (y - by).abs() < 0.01, "{:?} {:?}", original.keypoints[i], back.keypoints[k]);
        assert!((back.scores[k] - original.scores[i]).abs() <= 1e-3 * original.scores[i]);
        let (a, b) = (back.descriptor(k), original.descriptor(i));
        let norm: f32 = a.iter().map(|x| x * x).sum();
        assert!((norm - 1.0).abs() < 1e-5 && cosine(a, b) > 0.97, "{a:?} {b:?}");
    }
}

#[test]
fn four_bit_descriptors_take_half_the_space_and_round_trip() {
    let config = Config::default();
    let (mut eight, mut four) = (Index::with_descriptor_bits(8).unwrap(), Index::with_descriptor_bits(4).unwrap());
    assert!(Index::with_descriptor_bits(5).is_err() && Index::with_descriptor_bits(3).is_err());
    // An odd dimension: the last byte of a row holds one component.
    let mut odd = features(1, 40);
    odd.descriptor_dim = 5;
    odd.descriptors =
        (0..40).flat_map(|k| common::unit((0..5).map(|j| ((k + 2 * j) % 6) as f32 - 2.5).collect())).collect();
    eight.add("a", &odd, 1, &config, "test").unwrap();
    four.add("a", &odd, 1, &config, "test").unwrap();
    let (b8, b4) = (eight.to_bytes().unwrap(), four.to_bytes().unwrap());
    assert_eq!(b8.len() - b4.len(), 40 * 2, "5 bytes a keypoint against 3");
    let loaded = Index::from_bytes(&b4).unwrap();
    assert_eq!((loaded.descriptor_bits(), loaded.to_bytes().unwrap()), (4, b4));
    let back = loaded.features("a").unwrap();
    // Strongest first: the last added comes back first.
    for k in 0..40 {
        let (a, b) = (back.descriptor(k), odd.descriptor(39 - k));
        assert!(cosine(a, b) > 0.98, "{a:?} {b:?}");
    }
}

#[test]
fn a_failing_add_leaves_the_index_unchanged() {
    let config = Config::default();
    let mut index = Index::new();
    index.add("a", &features(0, 5), 1, &config, "test").unwrap();
    index.add("b", &features(1, 5), 2, &config, "test").unwrap();
    let before = index.to_bytes().unwrap();
    let mut other_dims = features(2, 5);
    other_dims.global.truncate(8);
    let e = index.add("c", &other_dims, 3, &config, "test").unwrap_err().to_string();
    assert!(e.contains("do not fit"), "{e}");
    let mut broken = features(0, 5);
    broken.descriptors.pop();
    assert!(index.add("a", &broken, 4, &config, "test").is_err(), "a bad replacement");
    let mut nan = features(0, 5);
    nan.global[0] = f32::NAN;
    assert!(index.add("d", &nan, 5, &config, "test").is_err());
    assert_eq!(index.to_bytes().unwrap(), before);
    assert!(index.search(&[1.0; 3], 2).is_err(), "a query of the wrong size");
}

#[test]
fn other_versions_and_cut_files_are_clear_errors() {
    let mut index = Index::new();
    index.add("a", &features(0, 50), 1, &Config::default(), "test").unwrap();
    let bytes = index.to_bytes().unwrap();
    let mut newer = bytes.clone();
    newer[8..12].copy_from_slice(&(FORMAT_VERSION + 1).to_le_bytes());
    let e = Index::from_bytes(&newer).err().unwrap().to_string();
    assert!(e.contains(&format!("version {}", FORMAT_VERSION + 1)) && e.contains("rebuild"), "{e}");
    for cut in [3, 10, 20, bytes.len() / 2, bytes.len() - 1] {
        let e = Index::from_bytes(&bytes[..cut]).err().unwrap_or_else(|| panic!("{cut} bytes loaded")).to_string();
        assert!(e.contains("truncated") || e.contains("not a ur2kid index"), "{cut}: {e}");
    }
    let mut longer = bytes.clone();
    longer.push(0);
    assert!(Index::from_bytes(&longer).is_err());
    assert!(Index::from_bytes(b"GIF89a not an index").err().unwrap().to_string().contains("not a ur2kid index"));
    // A count that promises more than the file holds is refused before allocating it.
    let header_len = u32::from_le_bytes(bytes[12..16].try_into().unwrap()) as usize;
    let mut header: serde_json::Value = serde_json::from_slice(&bytes[16..16 + header_len]).unwrap();
    header["photos"] = serde_json::json!(u32::MAX);
    let header = serde_json::to_vec(&header).unwrap();
    let mut huge = bytes[..12].to_vec();
    huge.extend_from_slice(&(header.len() as u32).to_le_bytes());
    huge.extend_from_slice(&header);
    huge.extend_from_slice(&bytes[16 + header_len..]);
    assert!(Index::from_bytes(&huge).err().unwrap().to_string().contains("truncated"));
    // A record that does not match its hash names its photo.
    let mut flipped = bytes.clone();
    let last = flipped.len() - 1;
    flipped[last] ^= 0x40;
    let e = Index::from_bytes(&flipped).err().unwrap().to_string();
    assert!(e.contains("\"a\"") && e.contains("hash"), "{e}");
}

/// An index file of format version 2 (ur2kid before the packed records): per photo id, stamp,
/// size, f32 keypoints, f16 scores, 8-bit descriptors, f32 global descriptor.
fn version_2_file(photos: &[(&str, SparseFeatures)]) -> Vec<u8> {
    let settings = serde_json::json!({
        "descriptor_dim": photos[0].1.descriptor_dim,
        "global_dim": photos[0].1.global.len(),
        "extraction": "test",
        "features": "test",
    });
    let header =
        serde_json::to_vec(&serde_json::json!({ "settings": settings, "descriptor_bits": 8, "photos": photos.len() }))
            .unwrap();
    let mut out = b"UR2KIDIX".to_vec();
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(header.len() as u32).to_le_bytes());
    out.extend_from_slice(&header);
    for (id, f) in photos {
        out.extend_from_slice(&(id.len() as u32).to_le_bytes());
        out.extend_from_slice(id.as_bytes());
        out.extend_from_slice(&7u64.to_le_bytes());
        for v in [f.width, f.height, f.len() as u32] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend(f.keypoints.iter().flatten().flat_map(|v| v.to_le_bytes()));
        out.extend(f.scores.iter().flat_map(|&v| half::f16::from_f32(v).to_bits().to_le_bytes()));
        for row in f.descriptors.chunks(f.descriptor_dim) {
            let max = row.iter().fold(0f32, |m, v| m.max(v.abs()));
            out.extend(row.iter().map(|v| (v * 127.0 / max).round() as i8 as u8));
        }
        out.extend(f.global.iter().flat_map(|v| v.to_le_bytes()));
    }
    out
}

#[test]
fn a_version_2_file_is_read_and_converted() {
    let photos: Vec<(&str, SparseFeatures)> = vec![("a.jpg", features(0, 30)), ("b.jpg", features(3, 12))];
    let old = version_2_file(&photos);
    let index = Index::from_bytes(&old).unwrap();
    assert_eq!((index.read_version(), index.len(), index.stamp("b.jpg")), (Some(2), 2, Some(7)));
    assert_eq!(index.search(&photos[1].1.global, 1).unwrap()[0].id, "b.jpg");
    let back = index.features("a.jpg").unwrap();
    assert_eq!(back.len(), 30);
    assert!(cosine(back.descriptor(0), photos[0].1.descriptor(29)) > 0.97, "the strongest first");
    let again = Index::from_bytes(&index.to_bytes().unwrap()).unwrap();
    assert_eq!(again.read_version(), Some(FORMAT_VERSION));
    assert_eq!(again.to_bytes().unwrap(), index.to_bytes().unwrap());
    let e = Index::from_bytes(&old[..old.len() - 3]).err().unwrap().to_string();
    assert!(e.contains("truncated"), "{e}");
}

#[test]
fn the_same_place_comes_first_after_reranking() {
    let model = common::model();
    let extract = |name: &str| {
        pollster::block_on(model.extract(&common::open(&format!("pairs/{name}")))).expect("extract").sparse
    };
    let mut index = Index::new();
    let id = model.features_id(model.config());
    for name in ["dsc_0410.jpg", "sacre_coeur2.jpg", "dsc_0411.jpg"] {
        index.add(name, &extract(name), 0, model.config(), &id).unwrap();
    }
    let query = extract("sacre_coeur1.jpg");
    let global = index.search(&query.global, 3).unwrap();
    let reranked = pollster::block_on(index.search_and_rerank(&model, &query, 3, 3)).unwrap();
    eprintln!("global: {global:?}\nreranked: {reranked:?}");
    assert_eq!(global[0].id, "sacre_coeur2.jpg");
    assert_eq!(reranked[0].id, "sacre_coeur2.jpg");
    assert!(reranked.iter().all(|h| h.inliers.is_some()));
    assert_eq!(reranked[0].same_place, Some(true));
    assert!(reranked[1..].iter().all(|h| h.same_place == Some(false)), "{reranked:?}");

    // Features of other heads, or of another block weight, have the same sizes but do not
    // compare: refused when added and when searched with, and the index kept as it was.
    let before = index.to_bytes().unwrap();
    let shipped = ur2kid::heads::shipped(model.variant()).expect("shipped heads");
    let (heads, info) = ur2kid::heads::Heads::from_bytes(shipped, model.device()).unwrap();
    let retrained = ur2kid::heads::HeadsInfo { training: "another run".into(), ..info };
    let mut other = common::model();
    other.set_heads(&heads.to_bytes(&retrained).unwrap()).unwrap();
    let reweighed = ur2kid::Config { b2_weight: 0.5, ..model.config().clone() };
    for (what, other_id) in
        [("other heads", other.features_id(other.config())), ("another block weight", model.features_id(&reweighed))]
    {
        assert_ne!(other_id, id, "{what}");
        let e = index.add("x.jpg", &query, 0, model.config(), &other_id).unwrap_err().to_string();
        assert!(e.contains("another extraction") && e.contains("again"), "{what}: {e}");
        assert!(index.expect_features(&other_id).is_err(), "{what}");
    }
    assert!(pollster::block_on(index.search_and_rerank(&other, &query, 3, 3)).is_err(), "searched with other heads");
    assert_eq!(index.to_bytes().unwrap(), before);
    let loaded = Index::from_bytes(&before).unwrap();
    assert!(loaded.expect_features(&id).is_ok(), "the id survives the file");
    // The teacher with GeM reads no heads: other heads do not change its features.
    let plain = ur2kid::Config { global: ur2kid::heads::GlobalHead::Gem, ..model.config().clone() };
    assert_eq!(model.features_id(&plain), other.features_id(&plain));
}
