//! Descriptor matching: mutual nearest neighbours on the backend's similarity matrix.

use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::backend::{matmul_parts, on_cpu, split_matmul};
use crate::error::Result;
use crate::features::refine::RefineConfig;
use crate::readback;
use rayon::prelude::*;

#[cfg(target_arch = "x86_64")]
mod avx2;
pub mod guided;

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MatchConfig {
    /// Lowe's ratio on descriptor distances (best / second best); `None` keeps every mutual match.
    pub ratio: Option<f32>,
    /// Match-time refinement of the points in B on the dense maps; `None` keeps keypoints.
    pub refine: Option<RefineConfig>,
}

impl Default for MatchConfig {
    fn default() -> Self {
        Self { ratio: None, refine: Some(RefineConfig::default()) }
    }
}

/// Index pairs `(i in A, j in B)` of mutual nearest neighbours and their cosine similarity.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Correspondences {
    pub pairs: Vec<[u32; 2]>,
    pub similarity: Vec<f32>,
}

/// `a` is `na x dim`, `b` is `nb x dim`, both rows L2-normalised.
pub async fn mutual_nearest(
    a: &[f32],
    b: &[f32],
    dim: usize,
    config: &MatchConfig,
    device: &Device,
) -> Result<Correspondences> {
    let (na, nb) = (a.len() / dim.max(1), b.len() / dim.max(1));
    if na == 0 || nb == 0 {
        return Ok(Correspondences::default());
    }
    let want_second = config.ratio.is_some() && nb > 1;
    let cpu = on_cpu(device);
    let fused = if cpu && !want_second { fused_nearest(a, b, dim) } else { None };
    let nearest = match fused {
        Some(nearest) => nearest,
        None => {
            let ta = Tensor::<2>::from_data(TensorData::new(a.to_vec(), [na, dim]), device);
            let tb = Tensor::<2>::from_data(TensorData::new(b.to_vec(), [nb, dim]), device);
            let sim = split_matmul(ta, tb.transpose(), matmul_parts(device));
            match cpu {
                true => nearest_on_cpu(&readback::floats(sim).await?, nb, want_second),
                false => nearest_on_device(sim, want_second).await?,
            }
        }
    };
    let Nearest { best, best_j, best_i, second } = nearest;
    let mut out = Correspondences::default();
    for (i, (&j, &s)) in best_j.iter().zip(&best).enumerate() {
        if best_i[j as usize] != i as u32 {
            continue;
        }
        if let (Some(ratio), Some(second)) = (config.ratio, &second) {
            let d1 = (2.0 - 2.0 * s).max(0.0).sqrt();
            let d2 = (2.0 - 2.0 * second[i]).max(0.0).sqrt();
            if d1 >= ratio * d2 {
                continue;
            }
        }
        out.pairs.push([i as u32, j]);
        out.similarity.push(s);
    }
    Ok(out)
}

/// The similarity and its reductions in one pass on the CPU backends, where this CPU has a
/// kernel for it (`avx2::nearest`); `None` leaves them to the backend's matmul.
#[cfg_attr(not(target_arch = "x86_64"), allow(unused_variables))] // no kernel there
fn fused_nearest(a: &[f32], b: &[f32], dim: usize) -> Option<Nearest> {
    #[cfg(target_arch = "x86_64")]
    if avx2::available() {
        return Some(avx2::nearest(a, b, dim));
    }
    None
}

/// Per row of the similarity matrix its best value, that value's column and (for the ratio
/// test) the second best; per column the row of its best value. Ties go to the first index.
struct Nearest {
    best: Vec<f32>,
    best_j: Vec<u32>,
    best_i: Vec<u32>,
    second: Option<Vec<f32>>,
}

/// The reductions as tensor operations, where the matrix stays on the GPU.
async fn nearest_on_device(sim: Tensor<2>, want_second: bool) -> Result<Nearest> {
    let [na, nb] = sim.dims();
    let (best, best_j) = sim.clone().max_dim_with_indices(1);
    let best_i = sim.clone().argmax(0);
    let second = match want_second {
        true => {
            let is_best = sim.clone().equal(best.clone().expand([na, nb]));
            Some(readback::floats(sim.mask_fill(is_best, -2.0).max_dim(1)).await?)
        }
        false => None,
    };
    let index = |v: Vec<i64>| v.into_iter().map(|k| k as u32).collect();
    Ok(Nearest {
        best: readback::floats(best).await?,
        best_j: index(readback::ints(best_j).await?),
        best_i: index(readback::ints(best_i).await?),
        second,
    })
}

/// The reductions over the matrix in memory, blocks of rows in parallel: the backend's column
/// reduction walks it a row's stride apart, several times slower. The loops are branch-free so
/// that they vectorise.
fn nearest_on_cpu(sim: &[f32], nb: usize, want_second: bool) -> Nearest {
    const ROWS: usize = 64;
    struct Block {
        rows: Vec<(f32, u32, f32)>,
        column_best: Vec<f32>,
        column_row: Vec<u32>,
    }
    let blocks: Vec<Block> = sim
        .par_chunks(ROWS * nb)
        .enumerate()
        .map(|(b, chunk)| {
            let mut column_best = vec![f32::NEG_INFINITY; nb];
            let mut column_row = vec![0u32; nb];
            let rows = chunk
                .chunks_exact(nb)
                .enumerate()
                .map(|(r, row)| {
                    let i = (b * ROWS + r) as u32;
                    for ((best, at), &v) in column_best.iter_mut().zip(column_row.iter_mut()).zip(row) {
                        let better = v > *best;
                        *best = if better { v } else { *best };
                        *at = if better { i } else { *at };
                    }
                    let best = max_where(row, |_| true);
                    let j = row.iter().position(|&v| v == best).unwrap_or(0) as u32;
                    let second = match want_second {
                        true => max_where(row, |v| v < best),
                        false => f32::NEG_INFINITY,
                    };
                    (best, j, second)
                })
                .collect();
            Block { rows, column_best, column_row }
        })
        .collect();
    let best_i = column_rows(blocks.iter().map(|b| (&b.column_best[..], &b.column_row[..])), nb);
    let rows = blocks.iter().flat_map(|b| &b.rows);
    Nearest {
        best: rows.clone().map(|r| r.0).collect(),
        best_j: rows.clone().map(|r| r.1).collect(),
        best_i,
        second: want_second.then(|| rows.map(|r| r.2).collect()),
    }
}

/// Per column, the row of its best value over blocks of rows, each given as its columns' best
/// values and their rows; blocks in row order, so that a tie keeps the first row.
fn column_rows<'a>(blocks: impl Iterator<Item = (&'a [f32], &'a [u32])>, nb: usize) -> Vec<u32> {
    let (mut column_best, mut best_i) = (vec![f32::NEG_INFINITY; nb], vec![0u32; nb]);
    for (values, rows) in blocks {
        for j in 0..nb {
            if values[j] > column_best[j] {
                column_best[j] = values[j];
                best_i[j] = rows[j];
            }
        }
    }
    best_i
}

/// The largest of the values that pass `keep`, in eight lanes, as float max does not
/// reassociate and one running maximum stays scalar.
fn max_where(v: &[f32], keep: impl Fn(f32) -> bool) -> f32 {
    let mut lanes = [f32::NEG_INFINITY; 8];
    let mut chunks = v.chunks_exact(8);
    for chunk in &mut chunks {
        for (m, &x) in lanes.iter_mut().zip(chunk) {
            *m = if keep(x) && x > *m { x } else { *m };
        }
    }
    let rest = chunks.remainder().iter().copied().filter(|&x| keep(x));
    lanes.into_iter().chain(rest).fold(f32::NEG_INFINITY, f32::max)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn the_fused_similarity_finds_the_same_neighbours() {
        if !avx2::available() {
            eprintln!("skipped: this CPU lacks AVX2 or FMA");
            return;
        }
        let mut rng = crate::rng::Rng(5);
        // Sizes that fill no tile, panel or task exactly; and a copy of a row of B in A (a tie).
        for (na, nb, dim) in [(1, 1, 3), (37, 53, 19), (100, 130, 152), (60, 300, 24), (7, 2, 8)] {
            let mut unit = |n: usize| -> Vec<f32> {
                let mut v: Vec<f32> = (0..n * dim).map(|_| rng.unit() - 0.5).collect();
                v.chunks_exact_mut(dim).for_each(crate::features::local::normalize);
                v
            };
            let (mut a, b) = (unit(na), unit(nb));
            a[..dim].copy_from_slice(&b[(nb - 1) * dim..]);
            let sim: Vec<f32> = a
                .chunks_exact(dim)
                .flat_map(|u| {
                    b.chunks_exact(dim)
                        .map(|v| u.iter().zip(v).map(|(x, y)| (*x as f64) * (*y as f64)).sum::<f64>() as f32)
                })
                .collect();
            let want = nearest_on_cpu(&sim, nb, false);
            let got = avx2::nearest(&a, &b, dim);
            assert_eq!(got.best_j, want.best_j, "{na}x{nb}x{dim}");
            assert_eq!(got.best_i, want.best_i, "{na}x{nb}x{dim}");
            for (g, w) in got.best.iter().zip(&want.best) {
                assert!((g - w).abs() < 1e-5, "{g} vs {w}");
            }
            assert!(got.second.is_none());
        }
    }

    #[test]
    #[allow(deprecated)]
    fn the_one_pass_reduction_agrees_with_the_tensor_one() {
        let device = Device::ndarray();
        let (na, nb) = (150, 97);
        let mut rng = crate::rng::Rng(3);
        let sim: Vec<f32> = (0..na * nb).map(|_| rng.below(1 << 20) as f32 / (1 << 20) as f32).collect();
        let tensor = Tensor::<2>::from_data(TensorData::new(sim.clone(), [na, nb]), &device);
        let cpu = nearest_on_cpu(&sim, nb, true);
        let gpu = pollster::block_on(nearest_on_device(tensor, true)).unwrap();
        assert_eq!(cpu.best, gpu.best);
        assert_eq!(cpu.second, gpu.second);
        assert_eq!(cpu.best_i, gpu.best_i);
        assert_eq!(cpu.best_j, gpu.best_j);
    }
}
