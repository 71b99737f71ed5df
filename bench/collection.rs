//! A collection of real size in the store and as the file a page reads: the features of real
//! photos (three of each four UKBench-56 photos and 200 of the training split, extracted
//! here) copied under new ids up to `--photos` (no 20,000 distinct photos are at hand: the
//! copies have the real photos' sizes and search costs, not their variety). The queries are
//! the fourth UKBench photo of each object, so the hits re-ranked are other photos of it. Measures writing the store (500 photos a
//! transaction), its bytes a photo, opening it (time, memory), a query (global search and 20
//! re-ranked: time, memory), and the exported file: its size, the bytes a page fetches to
//! open it and to re-rank 20 hits. Leaves the store and the file in `--out` for the CLI and
//! the browser bench (bench/remote.mjs).
//!
//! cargo bench --bench collection -- [--photos 20000] [--out target/collection]

#[path = "common.rs"]
mod common;

use std::path::PathBuf;
use std::time::Instant;

use ur2kid::SparseFeatures;
use ur2kid::retrieval::file::prefix_len;
use ur2kid::retrieval::packed::Packing;
use ur2kid::retrieval::store::Store;

/// (resident, peak resident) in MB.
fn memory_mb() -> (f64, f64) {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let field = |name: &str| {
        let line = status.lines().find(|l| l.starts_with(name));
        line.and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok()).unwrap_or(0.0) / 1024.0
    };
    (field("VmRSS:"), field("VmHWM:"))
}

fn main() {
    let (config, rest) = common::config(&common::args());
    let photos: usize = common::value(&rest, "--photos").unwrap_or(20_000);
    let out: PathBuf = common::value(&rest, "--out").unwrap_or_else(|| "target/collection".into());
    let (model, adapter) = common::model(config);
    let features_id = model.features_id(model.config());
    let extract = |path: &std::path::Path| {
        let img = ur2kid::image::open(path).unwrap_or_else(|e| panic!("{e}"));
        pollster::block_on(model.extract(&img)).expect("extract").sparse
    };
    let (queries, stored): (Vec<_>, Vec<_>) = common::ukbench().into_iter().enumerate().partition(|(i, _)| i % 4 == 2);
    let queries: Vec<PathBuf> = queries.into_iter().map(|(_, (p, _))| p).collect();
    let (train, split) = common::held_out(&model);
    let t0 = Instant::now();
    let mut real: Vec<(String, SparseFeatures)> =
        stored.iter().map(|(_, (p, _))| (p.file_name().unwrap().to_string_lossy().into(), extract(p))).collect();
    real.extend(split.train.iter().take(200).map(|&i| (format!("train{i}.jpg"), extract(&train[i].path))));
    println!(
        "ur2kid {} on {adapter}: {} real photos extracted in {:.0} s (UKBench-56 and training photos), copied under new ids \
         to {photos} photos",
        model.variant().name(),
        real.len(),
        t0.elapsed().as_secs_f64()
    );

    std::fs::create_dir_all(&out).expect("the output folder");
    let path = out.join(format!("store-{photos}.idx"));
    let _ = std::fs::remove_file(&path);
    let (before, _) = memory_mb();
    let t0 = Instant::now();
    let mut store = Store::create(&path, Packing::DEFAULT).expect("a new store");
    let ids: Vec<String> = (0..photos).map(|k| format!("photos/{:06}-{}", k, real[k % real.len()].0)).collect();
    for chunk in (0..photos).collect::<Vec<_>>().chunks(500) {
        let batch: Vec<(&str, &SparseFeatures, u64)> =
            chunk.iter().map(|&k| (ids[k].as_str(), &real[k % real.len()].1, k as u64)).collect();
        store.add(&batch, model.config(), &features_id).expect("add");
    }
    store.compact().expect("compact");
    let written = t0.elapsed().as_secs_f64();
    drop(store);
    let bytes = std::fs::metadata(&path).expect("the store").len();
    println!("\n| step | figure |\n|---|---:|");
    println!("| store written ({photos} photos, 500 a transaction) | {written:.1} s |");
    println!("| store size | {:.1} MB, {:.1} KB a photo |", bytes as f64 / 1e6, bytes as f64 / 1e3 / photos as f64);

    let t0 = Instant::now();
    let store = Store::open(&path).expect("open");
    let opened = t0.elapsed().as_secs_f64() * 1e3;
    println!("| open (ids, stamps, 8-bit global descriptors) | {opened:.0} ms |");
    let mut global_ms = Vec::new();
    let mut rerank_ms = Vec::new();
    for p in queries.iter().take(11) {
        let q = extract(p);
        let t0 = Instant::now();
        let hits = store.index().search(&q.global, 10).expect("search");
        global_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        assert_eq!(hits.len(), 10);
        let t0 = Instant::now();
        let (hits, skipped) = pollster::block_on(store.search_and_rerank(&model, &q, 10, 20)).expect("rerank");
        rerank_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        assert!(skipped.is_empty() && hits.iter().take(10).all(|h| h.inliers.is_some()));
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (_, peak) = memory_mb();
    println!("| a query, global search (median of 11) | {:.2} ms |", median(&mut global_ms));
    println!(
        "| a query, 20 re-ranked (median of 11; the query's extraction apart) | {:.0} ms |",
        median(&mut rerank_ms)
    );
    // The bench's own copies of the real features are most of it: `ur2kid search` gives the
    // search's own peak.
    println!(
        "| memory: resident before the store / peak while searching | {before:.0} MB / {peak:.0} MB (global descriptors: {:.1} MB) |",
        photos as f64 * 256.0 / 1e6
    );

    let file = out.join(format!("collection-{photos}.ur2kid"));
    let t0 = Instant::now();
    let mut w = std::io::BufWriter::new(std::fs::File::create(&file).expect("the file"));
    store.export(&mut w, &file).expect("export");
    drop(w);
    let size = std::fs::metadata(&file).expect("the file").len();
    let start = std::fs::read(&file).expect("read back");
    let prefix = prefix_len(&start).expect("a header").expect("whole");
    let index = ur2kid::retrieval::Index::from_prefix(&start[..prefix], Some(size - prefix as u64)).expect("by parts");
    let q = extract(&queries[0]);
    let shortlist = index.shortlist(&q.global, 10, 20).expect("shortlist");
    let record_bytes: u64 = shortlist.wanted().iter().map(|(_, r)| r.len as u64).sum();
    println!(
        "| exported file (`ur2kid export`) | {:.1} MB in {:.1} s |",
        size as f64 / 1e6,
        t0.elapsed().as_secs_f64()
    );
    println!("| a page opening it: bytes before the records | {:.2} MB |", prefix as f64 / 1e6);
    println!("| a page re-ranking 20 hits: the records' bytes | {:.0} KB |", record_bytes as f64 / 1e3);
    println!("\nstore: {}\nfile: {}", path.display(), file.display());
}
