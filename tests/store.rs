//! The native store and the file read by parts: photos added, replaced, renamed and removed
//! survive reopening; a store exports the same file as an index of the same photos; a file's
//! first parts search, and its records are refused when they are the wrong bytes; damaged and
//! foreign stores are clear errors, a damaged record leaves the rest usable.

mod common;

use std::path::PathBuf;

use ur2kid::retrieval::file::prefix_len;
use ur2kid::retrieval::store::Store;
use ur2kid::retrieval::{Index, packed::Packing};
use ur2kid::{Config, SparseFeatures};

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("ur2kid-store-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    let _ = std::fs::remove_file(&path);
    path
}

fn features(axis: usize, n: usize) -> SparseFeatures {
    common::sparse_features(axis, n, 16, -3.2)
}

#[test]
fn a_store_keeps_its_photos_across_opening_and_exports_the_index_file() {
    let config = Config::default();
    let path = tmp("photos.store");
    let mut store = Store::create(&path, Packing::DEFAULT).unwrap();
    assert!(Store::create(&path, Packing::DEFAULT).is_err(), "an existing file is not overwritten");
    let photos: Vec<(String, SparseFeatures)> = (0..6).map(|a| (format!("p{a}.jpg"), features(a, 20 + a))).collect();
    let batch: Vec<(&str, &SparseFeatures, u64)> = photos.iter().map(|(id, f)| (id.as_str(), f, 7)).collect();
    store.add(&batch[..4], &config, "test").unwrap();
    store.add(&batch[4..], &config, "test").unwrap();
    // Replaced, renamed, removed; then reopened.
    store.add(&[("p1.jpg", &features(1, 9), 99)], &config, "test").unwrap();
    assert!(store.rename("p2.jpg", "q2.jpg").unwrap() && !store.rename("p3.jpg", "q2.jpg").unwrap());
    assert_eq!(store.remove(&["p5.jpg", "nothing"]).unwrap(), 1);
    drop(store);
    let store = Store::open(&path).unwrap();
    let index = store.index();
    assert_eq!(index.len(), 5);
    assert_eq!((index.stamp("p1.jpg"), index.stamp("p5.jpg"), index.stamp("q2.jpg")), (Some(99), None, Some(7)));
    assert!(index.features("p0.jpg").is_none(), "records stay in the store");

    // The same photos added to an index in the store's order write the same file.
    let mut same = Index::new();
    for id in index.ids() {
        let f = match id {
            "p1.jpg" => features(1, 9),
            "q2.jpg" => photos[2].1.clone(),
            _ => photos.iter().find(|(i, _)| i == id).unwrap().1.clone(),
        };
        same.add(id, &f, index.stamp(id).unwrap(), &config, "test").unwrap();
    }
    let mut exported = Vec::new();
    store.export(&mut exported, &path).unwrap();
    assert_eq!(exported, same.to_bytes().unwrap());
    let (stored, held) =
        (store.shortlist(&photos[3].1.global, 3, 2).unwrap(), same.shortlist(&photos[3].1.global, 3, 2));
    assert!(stored.1.is_empty() && stored.0.wanted().is_empty(), "the store supplied its records");
    assert_eq!(held.unwrap().wanted().len(), 0);

    // An index file made into a store keeps its photos, packing and settings.
    let converted = tmp("converted.store");
    let from_file = Store::from_index(&converted, &Index::from_bytes(&exported).unwrap()).unwrap();
    let mut again = Vec::new();
    from_file.export(&mut again, &converted).unwrap();
    assert_eq!(again, exported);
    assert!(from_file.index().expect_features("test").is_ok() && from_file.index().expect_features("other").is_err());
}

#[test]
fn a_file_read_by_parts_searches_and_refuses_wrong_records() {
    let config = Config::default();
    let mut index = Index::new();
    for a in 0..5 {
        index.add(&format!("p{a}.jpg"), &features(a, 30), a as u64, &config, "test").unwrap();
    }
    let bytes = index.to_bytes().unwrap();
    assert_eq!(prefix_len(&bytes[..10]).unwrap(), None, "too short to tell");
    let n = prefix_len(&bytes[..bytes.len().min(4096)]).unwrap().expect("the header fits in 4 KB");
    let records = &bytes[n..];
    let remote = Index::from_prefix(&bytes[..n], Some(records.len() as u64)).unwrap();
    assert!(Index::from_prefix(&bytes[..n], Some(records.len() as u64 - 1)).is_err(), "records past the end");
    let query = features(2, 1).global;
    assert_eq!(remote.search(&query, 5).unwrap(), index.search(&query, 5).unwrap());

    let mut shortlist = remote.shortlist(&query, 4, 3).unwrap();
    let wanted = shortlist.wanted();
    assert_eq!(wanted.len(), 3);
    assert_eq!(wanted[0].0, "p2.jpg");
    let range = |r: &ur2kid::retrieval::RecordRef| &records[r.offset as usize..(r.offset + r.len as u64) as usize];
    // Another photo's record, or its own cut or changed, is refused and asked for again.
    let (first, second) = (&wanted[0], &wanted[1]);
    let e = shortlist.supply(&first.0, range(&second.1)).unwrap_err().to_string();
    assert!(e.contains("p2.jpg") && e.contains("wrong bytes"), "{e}");
    let mut changed = range(&first.1).to_vec();
    changed[20] ^= 1;
    assert!(shortlist.supply(&first.0, &changed).is_err());
    assert!(shortlist.supply(&first.0, &range(&first.1)[1..]).is_err());
    assert!(shortlist.supply("p9.jpg", range(&first.1)).is_err(), "not a hit");
    assert_eq!(shortlist.wanted().len(), 3);
    for (id, r) in &wanted {
        shortlist.supply(id, range(r)).unwrap();
    }
    assert!(shortlist.wanted().is_empty());
    assert!(remote.to_bytes().is_err(), "its records are elsewhere");
}

#[test]
fn damaged_and_foreign_stores_are_clear_errors() {
    let config = Config::default();
    let path = tmp("damaged.store");
    let mut store = Store::create(&path, Packing::DEFAULT).unwrap();
    let photos: Vec<(String, SparseFeatures)> = (0..4).map(|a| (format!("p{a}.jpg"), features(a, 200))).collect();
    let batch: Vec<(&str, &SparseFeatures, u64)> = photos.iter().map(|(id, f)| (id.as_str(), f, 1)).collect();
    store.add(&batch, &config, "test").unwrap();
    drop(store);
    let bytes = std::fs::read(&path).unwrap();

    // A record changed on disk: its hit is left in its global rank, and said.
    let record = ur2kid::retrieval::packed::pack(&photos[1].1, &Packing::DEFAULT);
    let at = bytes.windows(record.len()).position(|w| w == &record[..]).expect("the record lies in the file as is");
    let mut flipped = bytes.clone();
    flipped[at + record.len() / 2] ^= 0x10;
    std::fs::write(&path, &flipped).unwrap();
    let store = Store::open(&path).unwrap();
    let (shortlist, skipped) = store.shortlist(&photos[1].1.global, 4, 4).unwrap();
    assert_eq!(skipped.len(), 1);
    let e = skipped[0].to_string();
    assert!(e.contains("p1.jpg") && e.contains("damaged"), "{e}");
    assert!(shortlist.wanted().is_empty());
    drop(store);

    // Cut short, not a store, a store of another program: one clear error each.
    std::fs::write(&path, &bytes[..bytes.len() / 3]).unwrap();
    let e = Store::open(&path).err().expect("a truncated store").to_string();
    assert!(e.contains("damaged.store") && e.contains("truncated"), "{e}");
    std::fs::write(&path, b"GIF89a, not a store").unwrap();
    assert!(Store::open(&path).err().unwrap().to_string().contains("not a ur2kid store"));
    let foreign = tmp("foreign.redb");
    {
        let db = redb::Database::create(&foreign).unwrap();
        let tx = db.begin_write().unwrap();
        tx.open_table(redb::TableDefinition::<&str, u64>::new("other")).unwrap().insert("x", 1).unwrap();
        tx.commit().unwrap();
    }
    let e = Store::open(&foreign).err().expect("a foreign store").to_string();
    assert!(e.contains("not a ur2kid store"), "{e}");
    assert!(Store::open(&tmp("missing.store")).err().unwrap().to_string().contains("cannot read"));
}
