//! Retrieval benchmark: mAP and recall@1/5 of the global descriptor (untrained GeM against
//! the trained FPN) on UKBench-56 (14 objects x 4 views) and on the photos held out when the
//! heads were trained (their places, and the GPS band of sf-streets), and the same-place
//! verdict's balanced accuracy on held-out place pairs through the whole pipeline.
//!
//! cargo bench --bench retrieval -- [OPTIONS] [--pairs N] [--seed S]
//! OPTIONS: any option of `ur2kid::Config` as `--name value`, applied to every row.

use std::path::PathBuf;

#[path = "common.rs"]
mod common;

use ur2kid::Ur2kid;
use ur2kid::config::parse_value;
use ur2kid::metrics::{balanced_accuracy, rank_each_against_the_rest};
use ur2kid::train::data::{Label, Photo};

fn globals(model: &Ur2kid, paths: &[PathBuf]) -> Vec<Vec<f32>> {
    paths
        .iter()
        .map(|p| {
            let img = ur2kid::image::open(p).unwrap_or_else(|e| panic!("{e}"));
            pollster::block_on(model.extract(&img)).expect("extract").sparse.global
        })
        .collect()
}

fn main() {
    let (base, rest) = common::config(&common::args());
    let n_pairs = common::value(&rest, "--pairs").unwrap_or(150);
    let seed = common::value(&rest, "--seed").unwrap_or(11);
    let data = common::data_dir();
    let (mut model, adapter) = common::model(base.clone());
    let info = model.heads_info().cloned().expect("the benchmark compares the trained heads with GeM: no heads loaded");

    let ukbench: Vec<PathBuf> = common::ukbench().into_iter().map(|(path, _)| path).collect();
    let (photos, split) = common::held_out(&model);
    let (places, streets): (Vec<usize>, Vec<usize>) =
        split.val.iter().partition(|&&i| matches!(photos[i].label, Label::Place(_)));
    let paths = |idx: &[usize]| idx.iter().map(|&i| photos[i].path.clone()).collect::<Vec<_>>();
    fn overlap(idx: Vec<usize>, photos: &[Photo]) -> impl Fn(usize, usize) -> bool + '_ {
        move |a, b| photos[idx[a]].may_overlap(&photos[idx[b]])
    }
    println!(
        "ur2kid {} on {}, {}; held out: {} place photos ({}), {} sf-streets photos",
        model.variant().name(),
        adapter,
        base.summary(),
        places.len(),
        info.validation.places.join(", "),
        streets.len()
    );
    println!("\n| global head | set | queries | mAP | recall@1 | recall@5 | recall@10 |");
    println!("|---|---|---:|---:|---:|---:|---:|");
    for head in ["gem", "fpn"] {
        model.configure([("global", parse_value(head))]).expect("global head");
        type Relevant<'a> = Box<dyn Fn(usize, usize) -> bool + 'a>;
        let sets: [(&str, Vec<Vec<f32>>, Relevant); 3] = [
            ("ukbench-56", globals(&model, &ukbench), Box::new(|a, b| a / 4 == b / 4)),
            ("held-out places", globals(&model, &paths(&places)), Box::new(overlap(places.clone(), &photos))),
            ("held-out sf-streets", globals(&model, &paths(&streets)), Box::new(overlap(streets.clone(), &photos))),
        ];
        for (name, g, relevant) in &sets {
            let s = rank_each_against_the_rest(g, relevant);
            let (r1, r5, r10) = (s.recall(1), s.recall(5), s.recall(10));
            println!("| {head} | {name} | {} | {:.3} | {r1:.3} | {r5:.3} | {r10:.3} |", s.queries, s.map());
        }
    }

    // The verdict through the whole pipeline, each global head with its calibrated rule.
    let (same, other) = ur2kid::train::validation_pairs(&photos, &places, n_pairs, seed);
    println!(
        "\n| global head | pairs (same + other) | balanced accuracy | same judged same | other judged other | rule's cross-validated accuracy (halves of the photos / places left out) |"
    );
    println!("|---|---:|---:|---:|---:|---:|");
    let needed: std::collections::BTreeSet<usize> = same.iter().chain(&other).flat_map(|&(i, j)| [i, j]).collect();
    for head in ["gem", "fpn"] {
        model.configure([("global", parse_value(head))]).expect("global head");
        let features: std::collections::HashMap<usize, ur2kid::Features> = needed
            .iter()
            .map(|&i| {
                let img = ur2kid::image::open(&photos[i].path).unwrap_or_else(|e| panic!("{e}"));
                (i, pollster::block_on(model.extract(&img)).expect("extract"))
            })
            .collect();
        let verdicts: Vec<(bool, bool)> = same
            .iter()
            .map(|p| (p, true))
            .chain(other.iter().map(|p| (p, false)))
            .map(|(&(i, j), label)| {
                (
                    pollster::block_on(model.match_features(&features[&i], &features[&j])).expect("match").same_place,
                    label,
                )
            })
            .collect();
        let rate = |label: bool| {
            let v: Vec<_> = verdicts.iter().filter(|v| v.1 == label).collect();
            v.iter().filter(|v| v.0 == v.1).count() as f64 / v.len().max(1) as f64
        };
        let rule = info.same_place(model.config().global);
        let (halves, places) =
            rule.map_or((f64::NAN, f64::NAN), |r| (r.accuracy, r.accuracy_new_places.unwrap_or(f64::NAN)));
        println!(
            "| {head} | {} + {} | {:.3} | {:.3} | {:.3} | {halves:.3} / {places:.3} |",
            same.len(),
            other.len(),
            balanced_accuracy(&verdicts),
            rate(true),
            rate(false)
        );
    }

    // The two pairs a new user tries first.
    println!("\n| pair | global head | retrieval score | inliers | same place |");
    println!("|---|---|---:|---:|---|");
    for head in ["gem", "fpn"] {
        model.configure([("global", parse_value(head))]).expect("global head");
        let f = |name: &str| {
            let img = ur2kid::image::open(data.join("pairs").join(name)).expect("pair photo");
            pollster::block_on(model.extract(&img)).expect("extract")
        };
        let (s1, s2, d) = (f("sacre_coeur1.jpg"), f("sacre_coeur2.jpg"), f("dsc_0410.jpg"));
        for (name, a, b) in [("sacre_coeur1 / sacre_coeur2", &s1, &s2), ("sacre_coeur1 / dsc_0410", &s1, &d)] {
            let r = pollster::block_on(model.match_features(a, b)).expect("match");
            println!("| {name} | {head} | {:.3} | {} | {} |", r.retrieval_score, r.num_inliers, r.same_place);
        }
    }
}
