//! The global descriptors of an index: 8 bits a component, one row a photo, contiguous (a
//! quarter of f32's memory; 256 MB for a million photos at 256-d), each row scaled so that
//! its largest component is ±127. Ranking by them loses nothing measured against f32
//! (docs/benchmarks.md, "Compact re-ranking features"). Search is exact over these rows: one
//! pass, split over rayon's threads where there are some.

use rayon::prelude::*;

/// Rows searched by one task, each keeping its own best `k`.
const CHUNK_ROWS: usize = 16 * 1024;

#[derive(Clone, Debug, Default)]
pub struct Globals {
    dim: usize,
    rows: Vec<i8>,
    /// Each row's inverse length: a row's dot product times its scale is the cosine.
    scales: Vec<f32>,
}

impl Globals {
    pub fn new(dim: usize) -> Self {
        Globals { dim, ..Self::default() }
    }

    /// Rows as a file keeps them (`dim` bytes a row).
    pub fn from_bytes(dim: usize, bytes: &[u8]) -> Self {
        let rows: Vec<i8> = bytes.iter().map(|&b| b as i8).collect();
        let scales = rows.chunks_exact(dim.max(1)).map(inverse_length).collect();
        Globals { dim, rows, scales }
    }

    pub fn as_bytes(&self) -> impl Iterator<Item = u8> + '_ {
        self.rows.iter().map(|&v| v as u8)
    }

    pub fn len(&self) -> usize {
        self.scales.len()
    }

    pub fn is_empty(&self) -> bool {
        self.scales.is_empty()
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    fn quantised(&self, g: &[f32]) -> Vec<i8> {
        let mut bytes = Vec::with_capacity(g.len());
        super::packed::pack_global(g, 8, &mut bytes);
        bytes.into_iter().map(|b| b as i8).collect()
    }

    pub fn push(&mut self, g: &[f32]) {
        let row = self.quantised(g);
        self.scales.push(inverse_length(&row));
        self.rows.extend(row);
    }

    /// Appends a row as [`Globals::as_bytes`] gives it (`dim` bytes).
    pub fn push_bytes(&mut self, row: &[u8]) {
        let row: Vec<i8> = row.iter().map(|&b| b as i8).collect();
        self.scales.push(inverse_length(&row));
        self.rows.extend(row);
    }

    /// Row `i` as stored.
    pub fn row_bytes(&self, i: usize) -> &[u8] {
        let row = &self.rows[i * self.dim..(i + 1) * self.dim];
        // SAFETY: i8 and u8 have the same size and alignment, and every bit pattern is both.
        unsafe { std::slice::from_raw_parts(row.as_ptr().cast::<u8>(), row.len()) }
    }

    pub fn set(&mut self, i: usize, g: &[f32]) {
        let row = self.quantised(g);
        self.scales[i] = inverse_length(&row);
        self.rows[i * self.dim..(i + 1) * self.dim].copy_from_slice(&row);
    }

    pub fn remove(&mut self, i: usize) {
        self.rows.drain(i * self.dim..(i + 1) * self.dim);
        self.scales.remove(i);
    }

    /// Row `i` at unit length.
    pub fn row(&self, i: usize) -> Vec<f32> {
        let s = self.scales[i];
        self.rows[i * self.dim..(i + 1) * self.dim].iter().map(|&v| v as f32 * s).collect()
    }

    /// The `k` rows most similar to `q` (the cosine, `q` at unit length), best first, ties by
    /// row.
    pub fn top(&self, q: &[f32], k: usize) -> Vec<(f32, usize)> {
        let order = |a: &(f32, usize), b: &(f32, usize)| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1));
        let best = |mut v: Vec<(f32, usize)>| {
            if k < v.len() {
                v.select_nth_unstable_by(k.max(1) - 1, order);
                v.truncate(k);
            }
            v
        };
        let dim = self.dim.max(1);
        let chunk_bytes = CHUNK_ROWS * dim;
        let mut found: Vec<(f32, usize)> = self
            .rows
            .par_chunks(chunk_bytes)
            .enumerate()
            .flat_map_iter(|(c, rows)| {
                let first = c * CHUNK_ROWS;
                let scored = rows
                    .chunks_exact(dim)
                    .enumerate()
                    .map(|(r, row)| (dot(row, q) * self.scales[first + r], first + r))
                    .collect();
                best(scored)
            })
            .collect();
        found = best(found);
        found.sort_unstable_by(order);
        found
    }
}

fn inverse_length(row: &[i8]) -> f32 {
    let n = row.iter().map(|&v| (v as i32 * v as i32) as f32).sum::<f32>().sqrt();
    if n > 0.0 { 1.0 / n } else { 0.0 }
}

/// `row · q` with sixteen running sums, which the compiler keeps in vector registers.
fn dot(row: &[i8], q: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let (rows, qs) = (row.chunks_exact(16), q.chunks_exact(16));
    let (row_tail, q_tail) = (rows.remainder(), qs.remainder());
    for (r, q) in rows.zip(qs) {
        for k in 0..16 {
            acc[k] += r[k] as f32 * q[k];
        }
    }
    let tail: f32 = row_tail.iter().zip(q_tail).map(|(&r, &q)| r as f32 * q).sum();
    acc.iter().sum::<f32>() + tail
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit(seed: usize, dim: usize) -> Vec<f32> {
        let mut rng = crate::rng::Rng(seed as u64 * 7919 + 1);
        let v: Vec<f32> = (0..dim).map(|_| rng.unit() - 0.5).collect();
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.into_iter().map(|x| x / n).collect()
    }

    #[test]
    fn the_top_rows_are_those_of_the_exact_cosine() {
        let dim = 37;
        let mut g = Globals::new(dim);
        let rows: Vec<Vec<f32>> = (0..40_000).map(|i| unit(i, dim)).collect();
        rows.iter().for_each(|r| g.push(r));
        let q = unit(7, dim);
        let top = g.top(&q, 10);
        assert_eq!(top.len(), 10);
        assert_eq!(top[0].1, 7, "the row itself first");
        assert!((top[0].0 - 1.0).abs() < 1e-3, "{}", top[0].0);
        let mut exact: Vec<(f32, usize)> =
            rows.iter().enumerate().map(|(i, r)| (r.iter().zip(&q).map(|(a, b)| a * b).sum(), i)).collect();
        exact.sort_by(|a, b| b.0.total_cmp(&a.0));
        for (t, e) in top.iter().zip(&exact) {
            assert!((t.0 - e.0).abs() < 0.01, "{t:?} {e:?}");
        }
        assert!(top.windows(2).all(|w| w[0].0 >= w[1].0));
        let back = g.row(7);
        assert!(back.iter().zip(&rows[7]).map(|(a, b)| a * b).sum::<f32>() > 0.9999);
        let again = Globals::from_bytes(dim, &g.as_bytes().collect::<Vec<u8>>());
        assert_eq!(again.top(&q, 10), top);
        g.remove(7);
        assert!(g.top(&q, 1)[0].0 < 0.999, "row 7 is gone");
        assert_eq!(g.len(), 39_999);
    }
}
