//! Exact search over an index of N photos: milliseconds per query (median of 21), global
//! descriptors as the shipped FPN gives them (256-d), no local features.
//!
//! cargo bench --bench search -- [--sizes 1000,10000,100000] [--dim 256]

#[path = "common.rs"]
mod common;

use ur2kid::retrieval::Index;
use ur2kid::{Config, SparseFeatures};

fn main() {
    let (_, rest) = common::config(&common::args());
    let sizes: String = common::value(&rest, "--sizes").unwrap_or_else(|| "1000,10000,100000".into());
    let dim: usize = common::value(&rest, "--dim").unwrap_or(256);
    let mut rng = ur2kid::rng::Rng(5);
    let mut unit = || {
        let v: Vec<f32> = (0..dim).map(|_| rng.unit() - 0.5).collect();
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.into_iter().map(|x| x / n).collect::<Vec<f32>>()
    };
    let config = Config::default();
    println!("exact search, {dim}-d global descriptors, top 10, one thread");
    println!("| photos | ms per query |");
    println!("|---:|---:|");
    for n in sizes.split(',').map(|s| s.trim().parse::<usize>().expect("--sizes")) {
        let mut index = Index::new();
        for i in 0..n {
            let f = SparseFeatures { descriptor_dim: 8, global: unit(), ..Default::default() };
            index.add(&i.to_string(), &f, 0, &config, "search bench").expect("add");
        }
        let mut ms: Vec<f64> = (0..21)
            .map(|_| {
                let q = unit();
                let t = std::time::Instant::now();
                std::hint::black_box(index.search(&q, 10).expect("search"));
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        ms.sort_by(f64::total_cmp);
        println!("| {n} | {:.2} |", ms[ms.len() / 2]);
    }
}
