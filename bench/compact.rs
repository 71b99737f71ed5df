//! Re-ranked mAP against the bytes a photo's sparse features take in an index: each photo of
//! UKBench-56 and of the held-out place photos a query (its full features, as a search
//! extracts them) against the others, the first K global hits re-ranked
//! (`retrieval::Shortlist::rerank`) against their features packed with each `Packing` tried
//! (`retrieval::packed`), the strongest keypoints kept, descriptors in 8, 4, 2 or 1 bits.
//!
//! cargo bench --bench compact -- [OPTIONS] [--descriptors teacher,student]
//!     [--packings 2048x8,1024x4,512x4,...] [--rerank 20]
//! OPTIONS: any option of `ur2kid::Config` as `--name value`.

#[path = "common.rs"]
mod common;

use std::path::PathBuf;

use ur2kid::heads::LocalHead;
use ur2kid::metrics::RetrievalScores;
use ur2kid::retrieval::packed::{Packing, pack, unpack};
use ur2kid::retrieval::{Hit, Shortlist};
use ur2kid::train::data::Label;
use ur2kid::types::SparseFeatures;

fn main() {
    let (base, rest) = common::config(&common::args());
    let descriptors: Vec<LocalHead> = common::value::<String>(&rest, "--descriptors")
        .unwrap_or_else(|| "teacher,student".into())
        .split(',')
        .map(|s| match s.trim() {
            "teacher" => LocalHead::Teacher,
            "student" => LocalHead::Student,
            other => panic!("--descriptors: {other}"),
        })
        .collect();
    let packings: Vec<Packing> = common::value::<String>(&rest, "--packings")
        .unwrap_or_else(|| "2048x8,2048x1,1024x4,1024x2,1024x1,512x8,512x4,512x2,512x1".into())
        .split(',')
        .map(|s| {
            let (k, b) = s.trim().split_once('x').expect("--packings: KEYPOINTSxBITS");
            let p = Packing { keypoints: k.parse().expect("keypoints"), descriptor_bits: b.parse().expect("bits") };
            p.check().unwrap_or_else(|e| panic!("{e}"));
            p
        })
        .collect();
    let depth: usize = common::value(&rest, "--rerank").unwrap_or(20);
    let (model, adapter) = common::model(base.clone());
    let (photos, split) = common::held_out(&model);
    let places: Vec<(PathBuf, usize)> = split
        .val
        .iter()
        .filter(|&&i| matches!(photos[i].label, Label::Place(_)))
        .map(|&i| (photos[i].path.clone(), i))
        .collect();
    let ukbench = common::ukbench();
    let sets: [Set; 2] = [
        ("ukbench-56", &ukbench, Box::new(|a, b| a == b)),
        ("held-out places", &places, Box::new(|a, b| photos[a].may_overlap(&photos[b]))),
    ];
    println!(
        "ur2kid {} on {adapter}, {}; the first {depth} global hits re-ranked\n",
        model.variant().name(),
        base.summary()
    );
    for &descriptor in &descriptors {
        let model = common::model(ur2kid::Config { descriptor, ..base.clone() }).0;
        let extracted: Vec<Vec<SparseFeatures>> = sets
            .iter()
            .map(|(_, set, _)| {
                set.iter()
                    .map(|(path, _)| {
                        let img = ur2kid::image::open(path).unwrap_or_else(|e| panic!("{e}"));
                        pollster::block_on(model.extract(&img)).expect("extract").sparse
                    })
                    .collect()
            })
            .collect();
        if descriptor == descriptors[0] {
            global_table(&sets, &extracted);
        }
        let name = if descriptor == LocalHead::Teacher { "teacher" } else { "student" };
        let dim = extracted[0][0].descriptor_dim;
        println!(
            "| descriptor | keypoints kept | bits | B a keypoint | KB a photo (sparse) | {} |",
            sets.iter().map(|s| s.0).collect::<Vec<_>>().join(" | ")
        );
        println!("|---|---:|---:|---:|---:|{}", "---:|".repeat(sets.len()));
        // The features as they are (f32), then each packing.
        let rows = std::iter::once(None).chain(packings.iter().copied().map(Some));
        for packing in rows {
            let mut maps = Vec::new();
            let mut bytes = (0usize, 0usize);
            for ((_, set, relevant), features) in sets.iter().zip(&extracted) {
                let stored: Vec<SparseFeatures> = match packing {
                    None => features.clone(),
                    Some(p) => features
                        .iter()
                        .map(|f| {
                            let record = pack(f, &p);
                            bytes = (bytes.0 + record.len(), bytes.1 + 1);
                            unpack(&record, dim, &p, f.global.clone()).expect("unpack")
                        })
                        .collect(),
                };
                maps.push(reranked_map(&model, set, relevant, features, &stored, depth));
            }
            let (kept, bits, per_keypoint, per_photo) = match packing {
                None => ("all".to_string(), "f32".to_string(), format!("{}", 8 + 4 + 4 * dim), "-".to_string()),
                Some(p) => (
                    p.keypoints.to_string(),
                    p.descriptor_bits.to_string(),
                    p.keypoint_bytes(dim).to_string(),
                    format!("{:.1}", bytes.0 as f64 / bytes.1 as f64 / 1e3),
                ),
            };
            let maps: Vec<String> = maps.iter().map(|m| format!("{m:.3}")).collect();
            println!("| {name} {dim}-d | {kept} | {bits} | {per_keypoint} | {per_photo} | {} |", maps.join(" | "));
        }
    }
}

type Set<'a> = (&'a str, &'a [(PathBuf, usize)], Box<dyn Fn(usize, usize) -> bool + 'a>);

/// Global-only mAP with the stored global descriptors in f32, f16 and 8 bits (queries in f32).
fn global_table(sets: &[Set], extracted: &[Vec<SparseFeatures>]) {
    println!(
        "| global descriptors stored in | B a photo | {} |",
        sets.iter().map(|s| s.0).collect::<Vec<_>>().join(" | ")
    );
    println!("|---|---:|{}", "---:|".repeat(sets.len()));
    for bits in [32u8, 16, 8] {
        let mut maps = Vec::new();
        let dim = extracted[0][0].global.len();
        for ((_, set, relevant), features) in sets.iter().zip(extracted) {
            let stored: Vec<Vec<f32>> = features
                .iter()
                .map(|f| match bits {
                    32 => f.global.clone(),
                    _ => {
                        let mut bytes = Vec::new();
                        ur2kid::retrieval::packed::pack_global(&f.global, bits, &mut bytes);
                        ur2kid::retrieval::packed::unpack_global(&bytes, dim, bits)
                    }
                })
                .collect();
            let queries: Vec<Vec<f32>> = features.iter().map(|f| f.global.clone()).collect();
            let map = common::global_map(&queries, &stored, &|a, b| relevant(set[a].1, set[b].1));
            maps.push(format!("{map:.3}"));
        }
        println!(
            "| {} | {} | {} |",
            if bits == 32 {
                "f32".into()
            } else if bits == 16 {
                "f16".into()
            } else {
                "8 bits".to_string()
            },
            dim * bits as usize / 8,
            maps.join(" | ")
        );
    }
    println!();
}

/// mAP of each photo of `set` as a query (its `queries` features) against the others, ranked by
/// the global descriptor, the first `depth` re-ranked against their `stored` features.
fn reranked_map(
    model: &ur2kid::Ur2kid,
    set: &[(PathBuf, usize)],
    relevant: &dyn Fn(usize, usize) -> bool,
    queries: &[SparseFeatures],
    stored: &[SparseFeatures],
    depth: usize,
) -> f64 {
    let mut scores = RetrievalScores::default();
    for (q, query) in queries.iter().enumerate() {
        let mut hits: Vec<Hit> = (0..set.len())
            .filter(|&j| j != q)
            .map(|j| Hit {
                id: j.to_string(),
                score: ur2kid::features::global::cosine(&query.global, &stored[j].global),
                inliers: None,
                same_place: None,
            })
            .collect();
        hits.sort_by(|a, b| b.score.total_cmp(&a.score));
        let candidates =
            hits[..depth.min(hits.len())].iter().map(|h| stored[h.id.parse::<usize>().unwrap()].clone()).collect();
        let total = hits.len();
        let ranked = pollster::block_on(Shortlist::new(hits, candidates, total).rerank(model, query)).expect("rerank");
        let rel: Vec<bool> = ranked.iter().map(|h| relevant(set[q].1, set[h.id.parse::<usize>().unwrap()].1)).collect();
        let n = rel.iter().filter(|&&r| r).count();
        if n > 0 {
            scores.add(&rel, n);
        }
    }
    scores.map()
}
