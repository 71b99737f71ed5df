//! Exact search over an index of N photos: milliseconds per query (median of 21 queries) and
//! memory. The global descriptors are real ones (UKBench-56 and photos of the training split,
//! through the shipped FPN head), and beyond those as many as asked drawn from a Gaussian
//! fitted to them (mean and covariance of the real ones, shrunk a little toward the identity),
//! normalised: no million real photos are at hand here. The queries are the UKBench photos;
//! recall@10 of the index's 8-bit search against an exact f32 search over the same vectors.
//!
//! cargo bench --bench search -- [--sizes 10000,100000,1000000] [--fit-photos 400]

#[path = "common.rs"]
mod common;

use nalgebra::{DMatrix, DVector};
use ur2kid::retrieval::Index;
use ur2kid::{Config, SparseFeatures};

fn resident_mb() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let kb = status.lines().find(|l| l.starts_with("VmRSS:")).and_then(|l| l.split_whitespace().nth(1)?.parse().ok());
    kb.unwrap_or(0.0) / 1024.0
}

fn unit(v: Vec<f32>) -> Vec<f32> {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
    v.into_iter().map(|x| x / n).collect()
}

fn main() {
    let (config, rest) = common::config(&common::args());
    let sizes: String = common::value(&rest, "--sizes").unwrap_or_else(|| "10000,100000,1000000".into());
    let fit_photos: usize = common::value(&rest, "--fit-photos").unwrap_or(400);
    let (model, adapter) = common::model(config);
    let global = |path: &std::path::Path| {
        let img = ur2kid::image::open(path).unwrap_or_else(|e| panic!("{e}"));
        pollster::block_on(model.extract(&img)).expect("extract").sparse.global
    };
    let queries: Vec<Vec<f32>> = common::ukbench().iter().map(|(p, _)| global(p)).collect();
    let (photos, split) = common::held_out(&model);
    let step = split.train.len().div_ceil(fit_photos).max(1);
    let mut real: Vec<Vec<f32>> = split.train.iter().step_by(step).map(|&i| global(&photos[i].path)).collect();
    real.extend(queries.iter().cloned());
    let d = real[0].len();
    let (mean, mut cov) = common::moments(&real);
    let shrink = 0.05 * cov.trace() / d as f64;
    cov += DMatrix::identity(d, d) * shrink;
    let root = cov.cholesky().expect("a covariance with shrinkage is positive definite").l();
    let mut rng = ur2kid::rng::Rng(11);
    let mut normal = || {
        // Box-Muller.
        let (u, v) = (rng.unit().max(1e-12) as f64, rng.unit() as f64);
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    };
    println!(
        "ur2kid {} on {adapter}: exact search, {d}-d global descriptors in 8 bits, top 10; {} real descriptors \
         (UKBench-56 and {} training photos), the rest drawn from a Gaussian fitted to them; queries: UKBench-56",
        model.variant().name(),
        real.len(),
        real.len() - queries.len()
    );
    println!(
        "\n| photos | ms per query | recall@10 against f32 | global descriptors (MB) | resident, less the bench's f32 \
         copies (MB) |"
    );
    println!("|---:|---:|---:|---:|---:|");
    let config = Config::default();
    let mut index = Index::new();
    // The same vectors in f32, one flat array, for the exact search that recall is judged by.
    let mut vectors: Vec<f32> = Vec::new();
    let add = |index: &mut Index, vectors: &mut Vec<f32>, g: Vec<f32>| {
        let f = SparseFeatures {
            width: 64,
            height: 64,
            keypoints: vec![[1.0, 1.0]],
            scores: vec![1.0],
            descriptors: vec![1.0],
            descriptor_dim: 1,
            global: g.clone(),
        };
        index.add(&(vectors.len() / g.len()).to_string(), &f, 0, &config, "search bench").expect("add");
        vectors.extend(g);
    };
    for g in real.iter().cloned() {
        add(&mut index, &mut vectors, g);
    }
    for target in sizes.split(',').map(|s| s.trim().parse::<usize>().expect("--sizes")) {
        while vectors.len() / d < target {
            let z = DVector::from_fn(d, |_, _| normal());
            let x = &mean + &root * z;
            add(&mut index, &mut vectors, unit(x.iter().map(|&v| v as f32).collect()));
        }
        let mut ms = Vec::new();
        let mut recall = 0.0;
        for q in queries.iter().take(21) {
            let t = std::time::Instant::now();
            let hits = std::hint::black_box(index.search(q, 10).expect("search"));
            ms.push(t.elapsed().as_secs_f64() * 1e3);
            let mut exact: Vec<(f32, usize)> = vectors
                .chunks_exact(d)
                .enumerate()
                .map(|(i, v)| (v.iter().zip(q).map(|(a, b)| a * b).sum(), i))
                .collect();
            exact.select_nth_unstable_by(9, |a, b| b.0.total_cmp(&a.0));
            let truth: std::collections::HashSet<String> = exact[..10].iter().map(|e| e.1.to_string()).collect();
            recall += hits.iter().filter(|h| truth.contains(&h.id)).count() as f64 / 10.0;
        }
        ms.sort_by(f64::total_cmp);
        println!(
            "| {} | {:.2} | {:.3} | {:.0} | {:.0} |",
            vectors.len() / d,
            ms[ms.len() / 2],
            recall / 21.0,
            vectors.len() as f64 / 1e6,
            resident_mb() - (vectors.len() * 4) as f64 / (1 << 20) as f64
        );
    }
}
