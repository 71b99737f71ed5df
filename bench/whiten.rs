//! Learned whitening of the global descriptor, as in GeM retrieval practice: PCA fitted on
//! the global descriptors of the training photos (the split's training part only, never the
//! held-out or evaluation photos), then each descriptor centred, projected, scaled by
//! `λ^(-β/2)` and L2-normalised. Global mAP on UKBench-56 and the held-out places and street
//! photos for each β (0: the projection alone, 1: full whitening) and dimensions kept.
//!
//! cargo bench --bench whiten -- [OPTIONS] [--betas 0,0.25,0.5,1] [--dims 256,128,64]
//! [--fit-photos 600]
//! OPTIONS: any option of `ur2kid::Config` as `--name value`.

#[path = "common.rs"]
mod common;

use nalgebra::{DVector, SymmetricEigen};
use ur2kid::train::data::Label;

fn list<T: std::str::FromStr>(rest: &[String], name: &str, default: &str) -> Vec<T> {
    common::value::<String>(rest, name)
        .unwrap_or_else(|| default.into())
        .split(',')
        .map(|s| s.trim().parse().ok().unwrap_or_else(|| panic!("{name}: {s}")))
        .collect()
}

fn main() {
    let (config, rest) = common::config(&common::args());
    let betas: Vec<f64> = list(&rest, "--betas", "0,0.25,0.5,0.75,1");
    let dims: Vec<usize> = list(&rest, "--dims", "256,128");
    let fit_photos: usize = common::value(&rest, "--fit-photos").unwrap_or(600);
    let (model, adapter) = common::model(config);
    let (photos, split) = common::held_out(&model);
    let global = |path: &std::path::Path| -> Vec<f32> {
        let img = ur2kid::image::open(path).unwrap_or_else(|e| panic!("{e}"));
        pollster::block_on(model.extract(&img)).expect("extract").sparse.global
    };
    // Every k-th training photo, up to `fit_photos`.
    let step = split.train.len().div_ceil(fit_photos).max(1);
    let fit: Vec<Vec<f32>> = split.train.iter().step_by(step).map(|&i| global(&photos[i].path)).collect();
    let d = fit[0].len();
    let (mean, cov) = common::moments(&fit);
    let eig = SymmetricEigen::new(cov);
    let mut order: Vec<usize> = (0..d).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));

    let ukbench = common::ukbench();
    let uk: Vec<(Vec<f32>, usize)> = ukbench.iter().map(|(p, l)| (global(p), *l)).collect();
    let (places, streets): (Vec<usize>, Vec<usize>) =
        split.val.iter().partition(|&&i| matches!(photos[i].label, Label::Place(_)));
    let place_set: Vec<(Vec<f32>, usize)> = places.iter().map(|&i| (global(&photos[i].path), i)).collect();
    let street_set: Vec<(Vec<f32>, usize)> = streets.iter().map(|&i| (global(&photos[i].path), i)).collect();
    println!("ur2kid {} on {adapter}; PCA fitted on {} training photos ({d}-d)\n", model.variant().name(), fit.len());
    println!("| whitening | dims | ukbench-56 | held-out places | held-out sf-streets |");
    println!("|---|---:|---:|---:|---:|");
    let map = |set: &[(Vec<f32>, usize)], relevant: &dyn Fn(usize, usize) -> bool, f: &dyn Fn(&[f32]) -> Vec<f32>| {
        let mapped: Vec<Vec<f32>> = set.iter().map(|(g, _)| f(g)).collect();
        common::global_map(&mapped, &mapped, &|a, b| relevant(set[a].1, set[b].1))
    };
    let same = |a: usize, b: usize| a == b;
    let overlap = |a: usize, b: usize| photos[a].may_overlap(&photos[b]);
    let row = |name: String, keep: usize, f: &dyn Fn(&[f32]) -> Vec<f32>| {
        println!(
            "| {name} | {keep} | {:.3} | {:.3} | {:.3} |",
            map(&uk, &same, f),
            map(&place_set, &overlap, f),
            map(&street_set, &overlap, f)
        );
    };
    row("none".into(), d, &|g| g.to_vec());
    for &keep in &dims {
        for &beta in &betas {
            let top = eig.eigenvalues[order[0]];
            let whiten = |g: &[f32]| -> Vec<f32> {
                let x = DVector::from_fn(d, |k, _| g[k] as f64) - &mean;
                let mut out: Vec<f32> = order[..keep.min(d)]
                    .iter()
                    .map(|&k| {
                        let scale = (eig.eigenvalues[k].max(1e-12) / top).powf(-beta / 2.0);
                        (eig.eigenvectors.column(k).dot(&x) * scale) as f32
                    })
                    .collect();
                let norm = out.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
                out.iter_mut().for_each(|v| *v /= norm);
                out
            };
            row(format!("PCA, β = {beta}"), keep, &whiten);
        }
    }
}
