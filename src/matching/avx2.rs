//! Mutual nearest neighbours on x86-64 with AVX2 and FMA: the similarity computed tile by tile
//! (6 rows of A by 16 of B in registers) and reduced as it is computed, so the 2048 x 2048
//! matrix is never written, read back and scanned again.

use std::arch::x86_64::*;

use rayon::prelude::*;

use super::{Nearest, column_rows};

/// Rows of A and of B per register tile.
const MR: usize = 6;
const NR: usize = 16;
/// Rows of A per parallel task, and rows of B per pass over them (its packed panels stay in L2).
const ROWS_PER_TASK: usize = 8 * MR;
const COLS_PER_PASS: usize = 16 * NR;

pub fn available() -> bool {
    is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")
}

/// Per row of `a` (`na x dim`) its best similarity with a row of `b` and that row's index, per
/// row of `b` the row of `a` it is most similar to; ties go to the first index, as
/// `nearest_on_cpu` has them. Call only where [`available`].
pub fn nearest(a: &[f32], b: &[f32], dim: usize) -> Nearest {
    let (na, nb) = (a.len() / dim, b.len() / dim);
    // B in panels of NR rows, element k of the panel's rows side by side; zero rows pad it.
    let panels = nb.div_ceil(NR);
    let mut packed_b = vec![0f32; panels * dim * NR];
    for (panel, rows) in packed_b.chunks_exact_mut(dim * NR).zip(b.chunks(dim * NR)) {
        for (k, out) in panel.chunks_exact_mut(NR).enumerate() {
            for (o, row) in out.iter_mut().zip(rows.chunks_exact(dim)) {
                *o = row[k];
            }
        }
    }
    let tasks: Vec<Task> = a
        .par_chunks(ROWS_PER_TASK * dim)
        .enumerate()
        // SAFETY: `available()` was checked by the caller.
        .map(|(t, rows)| unsafe { task(rows, t * ROWS_PER_TASK, &packed_b, nb, dim) })
        .collect();
    let best_i = column_rows(tasks.iter().map(|t| (&t.column_best[..], &t.column_row[..])), nb);
    let best = tasks.iter().flat_map(|t| t.row_best.iter().copied()).take(na).collect();
    let best_j = tasks.iter().flat_map(|t| t.row_column.iter().copied()).take(na).collect();
    Nearest { best, best_j, best_i, second: None }
}

struct Task {
    row_best: Vec<f32>,
    row_column: Vec<u32>,
    column_best: Vec<f32>,
    column_row: Vec<u32>,
}

/// The reductions for one block of A's rows (`first` is the first one's index) against all of B.
#[target_feature(enable = "avx2,fma")]
fn task(rows: &[f32], first: usize, packed_b: &[f32], nb: usize, dim: usize) -> Task {
    let n = rows.len() / dim;
    let groups = n.div_ceil(MR);
    // A in groups of MR rows, element k of the group's rows side by side; zero rows pad it.
    let mut packed_a = vec![0f32; groups * dim * MR];
    for (group, rows) in packed_a.chunks_exact_mut(dim * MR).zip(rows.chunks(dim * MR)) {
        for (k, out) in group.chunks_exact_mut(MR).enumerate() {
            for (o, row) in out.iter_mut().zip(rows.chunks_exact(dim)) {
                *o = row[k];
            }
        }
    }
    let panels = nb.div_ceil(NR);
    let padded = panels * NR;
    // Per row of A, per lane of a tile: the best value and its column, across B's panels.
    let mut lane_best = vec![f32::NEG_INFINITY; groups * MR * NR];
    let mut lane_column = vec![0i32; groups * MR * NR];
    let mut column_best = vec![f32::NEG_INFINITY; padded];
    let mut column_row = vec![0i32; padded];
    let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    for pass in (0..panels).step_by(COLS_PER_PASS / NR) {
        for g in 0..groups {
            let a = &packed_a[g * dim * MR..][..dim * MR];
            let valid_rows = (n - g * MR).min(MR);
            for p in pass..(pass + COLS_PER_PASS / NR).min(panels) {
                let b = &packed_b[p * dim * NR..][..dim * NR];
                let mut acc = [[_mm256_setzero_ps(); 2]; MR];
                for (ak, bk) in a.chunks_exact(MR).zip(b.chunks_exact(NR)) {
                    // SAFETY: `bk` holds NR = 16 floats.
                    let (b0, b1) = unsafe { (_mm256_loadu_ps(bk.as_ptr()), _mm256_loadu_ps(bk.as_ptr().add(8))) };
                    for (acc, &x) in acc.iter_mut().zip(ak) {
                        let x = _mm256_set1_ps(x);
                        acc[0] = _mm256_fmadd_ps(x, b0, acc[0]);
                        acc[1] = _mm256_fmadd_ps(x, b1, acc[1]);
                    }
                }
                // Padding rows of B must not win a row of A.
                let columns = [p * NR, p * NR + 8].map(|j| _mm256_add_epi32(_mm256_set1_epi32(j as i32), lanes));
                let limit = _mm256_set1_epi32(nb as i32);
                let real = columns.map(|c| _mm256_castsi256_ps(_mm256_cmpgt_epi32(limit, c)));
                for (r, acc) in acc.iter().enumerate().take(valid_rows) {
                    let row = (first + g * MR + r) as i32;
                    let at = (g * MR + r) * NR;
                    for h in 0..2 {
                        let v = _mm256_blendv_ps(_mm256_set1_ps(f32::NEG_INFINITY), acc[h], real[h]);
                        // SAFETY: `at + 8h + 8 <= groups * MR * NR` and `p * NR + 8h + 8 <= padded`.
                        unsafe {
                            let best = lane_best.as_mut_ptr().add(at + 8 * h);
                            let column = lane_column.as_mut_ptr().add(at + 8 * h) as *mut __m256i;
                            let better = _mm256_cmp_ps::<_CMP_GT_OQ>(v, _mm256_loadu_ps(best));
                            _mm256_storeu_ps(best, _mm256_max_ps(v, _mm256_loadu_ps(best)));
                            let old = _mm256_loadu_si256(column);
                            _mm256_storeu_si256(column, blend_epi32(old, columns[h], better));
                            let cbest = column_best.as_mut_ptr().add(p * NR + 8 * h);
                            let crow = column_row.as_mut_ptr().add(p * NR + 8 * h) as *mut __m256i;
                            let better = _mm256_cmp_ps::<_CMP_GT_OQ>(v, _mm256_loadu_ps(cbest));
                            _mm256_storeu_ps(cbest, _mm256_blendv_ps(_mm256_loadu_ps(cbest), v, better));
                            let old = _mm256_loadu_si256(crow);
                            _mm256_storeu_si256(crow, blend_epi32(old, _mm256_set1_epi32(row), better));
                        }
                    }
                }
            }
        }
    }
    // Each row's lanes: the best value, the first column among equals.
    let (mut row_best, mut row_column) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for r in 0..n {
        let (best, column) = (&lane_best[r * NR..][..NR], &lane_column[r * NR..][..NR]);
        let top = best.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let j = (0..NR).filter(|&l| best[l] == top).map(|l| column[l]).min().unwrap_or(0);
        row_best.push(top);
        row_column.push(j as u32);
    }
    column_best.truncate(nb);
    Task { row_best, row_column, column_best, column_row: column_row[..nb].iter().map(|&i| i as u32).collect() }
}

#[target_feature(enable = "avx2")]
#[inline]
fn blend_epi32(old: __m256i, new: __m256i, mask: __m256) -> __m256i {
    _mm256_castps_si256(_mm256_blendv_ps(_mm256_castsi256_ps(old), _mm256_castsi256_ps(new), mask))
}
