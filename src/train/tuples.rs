//! Training tuples from image-level labels: a query, a positive that the labels allow and the
//! project's own matcher verifies (enough RANSAC inliers of the teacher's features), and
//! negatives from other places, the hardest by the current global descriptor.

use std::collections::HashSet;
use std::io::Write;
use std::path::Path;

use super::cache::Cached;
use super::data::Photo;
use crate::config::Config;
use crate::error::{Error, Result};
use crate::features::global::cosine;
use crate::pipeline::Ur2kid;
use crate::types::Features;

/// A verified pair: photo indices and the inliers that verified it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Positive {
    pub a: usize,
    pub b: usize,
    pub inliers: usize,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Tuple {
    pub query: usize,
    pub positive: usize,
    pub negatives: Vec<usize>,
}

/// For each photo in `pool`, its `candidates` most similar (untrained GeM) photos of the pool
/// that its labels allow to overlap, verified by matching the teacher's features (mutual
/// nearest neighbours, RANSAC fundamental matrix, no refinement): pairs with at least
/// `min_inliers` inliers. Each unordered pair is matched once; `progress` hears of each.
pub fn verify_positives(
    model: &Ur2kid,
    photos: &[Photo],
    cache: &[Cached],
    pool: &[usize],
    candidates: usize,
    min_inliers: usize,
    mut progress: impl FnMut(usize, usize),
) -> Result<Vec<Positive>> {
    let mut pairs = Vec::new();
    let mut seen = HashSet::new();
    for &i in pool {
        let mut near: Vec<(f32, usize)> = pool
            .iter()
            .copied()
            .filter(|&j| j != i && photos[i].may_overlap(&photos[j]))
            .map(|j| (cosine(&cache[i].teacher.global, &cache[j].teacher.global), j))
            .collect();
        near.sort_by(|a, b| b.0.total_cmp(&a.0));
        for &(_, j) in near.iter().take(candidates) {
            if seen.insert((i.min(j), i.max(j))) {
                pairs.push((i.min(j), i.max(j)));
            }
        }
    }
    let config = Config { refine: false, ..cache_config() };
    let mut out = Vec::new();
    for (k, &(a, b)) in pairs.iter().enumerate() {
        progress(k + 1, pairs.len());
        let fa = Features::from(cache[a].teacher.clone());
        let fb = Features::from(cache[b].teacher.clone());
        let r = pollster::block_on(model.match_with(&fa, &fb, &config))?;
        if r.num_inliers >= min_inliers {
            out.push(Positive { a, b, inliers: r.num_inliers });
        }
    }
    Ok(out)
}

/// Matching settings for the cached teacher features (no heads involved).
fn cache_config() -> Config {
    Config {
        descriptor: crate::heads::LocalHead::Teacher,
        detect_on: crate::heads::LocalHead::Teacher,
        global: crate::heads::GlobalHead::Gem,
        ..Config::default()
    }
}

/// Writes the verified pairs as `photo<TAB>photo<TAB>inliers` lines under a `# key` line.
pub fn write_positives(path: &Path, key: &str, photos: &[Photo], pairs: &[Positive]) -> Result<()> {
    let mut text = format!("# {key}\n");
    for p in pairs {
        text.push_str(&format!("{}\t{}\t{}\n", photos[p.a].path.display(), photos[p.b].path.display(), p.inliers));
    }
    let tmp = path.with_extension("tmp");
    std::fs::File::create(&tmp)
        .and_then(|mut f| f.write_all(text.as_bytes()))
        .and_then(|_| std::fs::rename(&tmp, path))
        .map_err(|e| Error::io(path, e))
}

/// The pairs of [`write_positives`] if the file was written under the same `key`.
pub fn read_positives(path: &Path, key: &str, photos: &[Photo]) -> Option<Vec<Positive>> {
    let text = std::fs::read_to_string(path).ok()?;
    let mut lines = text.lines();
    if lines.next()? != format!("# {key}") {
        return None;
    }
    let index: std::collections::HashMap<String, usize> =
        photos.iter().enumerate().map(|(i, p)| (p.path.display().to_string(), i)).collect();
    lines
        .map(|line| {
            let f: Vec<&str> = line.split('\t').collect();
            match f.as_slice() {
                [a, b, n] => Some(Positive { a: *index.get(*a)?, b: *index.get(*b)?, inliers: n.parse().ok()? }),
                _ => None,
            }
        })
        .collect()
}

/// One tuple per query: a positive drawn with `pick` among its verified ones, and the
/// `negatives` photos of `pool` most similar to the query by `globals` that are of other
/// places, at most one per group. A query with no photo of another place in `pool` makes no
/// tuple: it has nothing to be told apart from.
pub fn mine(
    photos: &[Photo],
    globals: &dyn Fn(usize) -> Vec<f32>,
    queries: &[(usize, Vec<usize>)],
    pool: &[usize],
    negatives: usize,
    mut pick: impl FnMut(usize) -> usize,
) -> Vec<Tuple> {
    let pool_globals: Vec<(usize, Vec<f32>)> = pool.iter().map(|&j| (j, globals(j))).collect();
    queries
        .iter()
        .filter_map(|(q, positives)| {
            let gq = globals(*q);
            let mut ranked: Vec<(f32, usize)> = pool_globals
                .iter()
                .filter(|(j, _)| photos[*q].is_other_place(&photos[*j]))
                .map(|(j, g)| (cosine(&gq, g), *j))
                .collect();
            ranked.sort_by(|a, b| b.0.total_cmp(&a.0));
            let mut groups = HashSet::new();
            let negs = ranked.iter().filter(|(_, j)| groups.insert(photos[*j].group())).take(negatives).map(|x| x.1);
            let negatives: Vec<usize> = negs.collect();
            if negatives.is_empty() {
                return None;
            }
            Some(Tuple { query: *q, positive: positives[pick(positives.len())], negatives })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::super::data::Label;
    use super::*;

    #[test]
    fn mining_takes_the_hardest_negatives_of_distinct_other_places() {
        let place = |n: &str| Photo { path: n.into(), label: Label::Place(n.split('/').next().unwrap().into()) };
        let photos = vec![place("a/0"), place("a/1"), place("b/0"), place("b/1"), place("c/0"), place("d/0")];
        // Similarity to the query (photo 0): b/1 0.9, b/0 0.8, c 0.5, d 0.7, a/1 0.95.
        let g = [[1.0, 0.0], [0.95, 0.31], [0.8, 0.6], [0.9, 0.44], [0.5, 0.87], [0.7, 0.71]];
        let globals = |i: usize| g[i].to_vec();
        let tuples = mine(&photos, &globals, &[(0, vec![1])], &[1, 2, 3, 4, 5], 2, |_| 0);
        assert_eq!(tuples, vec![Tuple { query: 0, positive: 1, negatives: vec![3, 5] }]);
        let alone = mine(&photos, &globals, &[(0, vec![1])], &[1], 2, |_| 0);
        assert!(alone.is_empty(), "no other place in the pool: no tuple, {alone:?}");
    }
}
