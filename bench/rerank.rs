//! Retrieval with re-ranking (the paper's protocol 2) through `ur2kid::retrieval::Index`:
//! mAP and recall@1/5/10 of each photo as a query against the others, by the global descriptor
//! alone and with the first K hits re-ranked by verified sparse matches, on UKBench-56 and on
//! the place photos held out when the heads were trained. Milliseconds per query.
//!
//! cargo bench --bench rerank -- [OPTIONS] [--rerank 10,20,50] [--descriptor-bits 8|4|2|1]
//!     [--keypoints-kept N]   (default: the index's default packing)
//! OPTIONS: any option of `ur2kid::Config` as `--name value`.

#[path = "common.rs"]
mod common;

use std::path::PathBuf;

use ur2kid::metrics::RetrievalScores;
use ur2kid::retrieval::{Hit, Index};
use ur2kid::train::data::Label;

/// Photos with a label each, and which labels count as relevant to which.
struct Set<'a> {
    name: &'a str,
    photos: &'a [(PathBuf, usize)],
    relevant: Box<dyn Fn(usize, usize) -> bool + 'a>,
}

fn main() {
    let (base, rest) = common::config(&common::args());
    let depths: Vec<usize> = common::value::<String>(&rest, "--rerank")
        .unwrap_or_else(|| "10,20,50".into())
        .split(',')
        .map(|s| s.trim().parse().expect("--rerank"))
        .collect();
    let deepest = depths.iter().copied().max().unwrap_or(0);
    let default = ur2kid::retrieval::packed::Packing::DEFAULT;
    let packing = ur2kid::retrieval::packed::Packing {
        descriptor_bits: common::value(&rest, "--descriptor-bits").unwrap_or(default.descriptor_bits),
        keypoints: common::value(&rest, "--keypoints-kept").unwrap_or(default.keypoints),
    };
    let (model, adapter) = common::model(base);
    let (photos, split) = common::held_out(&model);
    let places: Vec<usize> =
        split.val.iter().copied().filter(|&i| matches!(photos[i].label, Label::Place(_))).collect();
    let ukbench = common::ukbench();
    println!(
        "ur2kid {} on {adapter}, {}; the index keeps {} keypoints a photo at {} bits",
        model.variant().name(),
        model.config().summary(),
        packing.keypoints,
        packing.descriptor_bits
    );
    println!("\n| set | re-ranked | queries | mAP | recall@1 | recall@5 | recall@10 | ms per query |");
    println!("|---|---:|---:|---:|---:|---:|---:|---:|");

    let place_set: Vec<(PathBuf, usize)> = places.iter().map(|&i| (photos[i].path.clone(), i)).collect();
    let sets = [
        Set { name: "ukbench-56", photos: &ukbench, relevant: Box::new(|a, b| a == b) },
        Set {
            name: "held-out places",
            photos: &place_set,
            relevant: Box::new(|a, b| photos[a].may_overlap(&photos[b])),
        },
    ];
    let mut sizes = Vec::new();
    for Set { name, photos: set, relevant } in &sets {
        let mut index = Index::with_packing(packing).unwrap_or_else(|e| panic!("{e}"));
        let mut queries = Vec::new();
        for (k, (path, _)) in set.iter().enumerate() {
            let img = ur2kid::image::open(path).unwrap_or_else(|e| panic!("{e}"));
            let f = pollster::block_on(model.extract(&img)).expect("extract").sparse;
            index.add(&k.to_string(), &f, 0, model.config(), &model.features_id(model.config())).expect("add");
            queries.push(f);
        }
        let keypoints: usize = queries.iter().map(|f| f.len().min(packing.keypoints)).sum();
        sizes.push((name, index.to_bytes().unwrap().len(), set.len(), keypoints));
        let label = |hit: &Hit| set[hit.id.parse::<usize>().expect("ids are positions")].1;
        // Each query once, re-ranked as deep as the deepest row; shallower rows re-sort the
        // first K global hits in the same order.
        let mut per_depth = vec![(RetrievalScores::default(), 0.0f64); depths.len() + 1];
        // What a perfect re-ranking of the first K hits would reach: the ceiling of each row.
        let mut ceilings = vec![RetrievalScores::default(); depths.len()];
        for (q, f) in queries.iter().enumerate() {
            let t = std::time::Instant::now();
            let global: Vec<Hit> =
                index.search(&f.global, set.len()).unwrap().into_iter().filter(|h| h.id != q.to_string()).collect();
            let global_ms = t.elapsed().as_secs_f64() * 1e3;
            let t = std::time::Instant::now();
            let deep = pollster::block_on(index.search_and_rerank(&model, f, set.len(), deepest + 1)).unwrap();
            let deep_ms = t.elapsed().as_secs_f64() * 1e3;
            let inliers: std::collections::HashMap<&str, usize> =
                deep.iter().filter_map(|h| Some((h.id.as_str(), h.inliers?))).collect();
            let with_inliers = |h: &Hit| Hit { inliers: inliers.get(h.id.as_str()).copied(), ..h.clone() };
            for (row, depth) in std::iter::once(0).chain(depths.iter().copied()).enumerate() {
                let mut ranked = global.clone();
                let k = depth.min(ranked.len());
                ranked[..k].sort_by(|a, b| ur2kid::retrieval::reranked_order(&with_inliers(a), &with_inliers(b)));
                let rel: Vec<bool> = ranked.iter().map(|h| relevant(set[q].1, label(h))).collect();
                let total = rel.iter().filter(|&&r| r).count();
                if total > 0 {
                    per_depth[row].0.add(&rel, total);
                }
                per_depth[row].1 += if depth == 0 { global_ms } else { deep_ms };
                if depth > 0 && total > 0 {
                    let mut perfect: Vec<bool> = global.iter().map(|h| relevant(set[q].1, label(h))).collect();
                    perfect[..k].sort_by_key(|&r| !r);
                    ceilings[row - 1].add(&perfect, total);
                }
            }
        }
        for (row, depth) in std::iter::once(0).chain(depths.iter().copied()).enumerate() {
            let (s, ms) = &per_depth[row];
            // Timed are the global search and the deepest re-ranking; the rows between reuse it.
            let ms = if depth == 0 || depth == deepest {
                format!("{:.1}", ms / queries.len() as f64)
            } else {
                "-".to_string()
            };
            println!(
                "| {name} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {ms} |",
                if depth == 0 { "none (global only)".to_string() } else { format!("top {depth}") },
                s.queries,
                s.map(),
                s.recall(1),
                s.recall(5),
                s.recall(10),
            );
        }
        for (s, depth) in ceilings.iter().zip(&depths) {
            println!(
                "| {name} | top {depth}, perfectly (ceiling) | {} | {:.3} | {:.3} | {:.3} | {:.3} | - |",
                s.queries,
                s.map(),
                s.recall(1),
                s.recall(5),
                s.recall(10),
            );
        }
    }
    for (name, bytes, photos, keypoints) in sizes {
        println!(
            "\nindex of {name}: {:.1} KB a photo ({:.0} keypoints kept on average), {:.1} B a keypoint kept",
            bytes as f64 / photos as f64 / 1e3,
            keypoints as f64 / photos as f64,
            bytes as f64 / keypoints as f64
        );
    }
}
