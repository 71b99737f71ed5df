//! Match-time refinement: a matched point in image B moves to where image A's stride-4
//! feature fits best nearby (soft-argmax of the correlation), as in coarse-to-fine matchers.
//! Keypoints come from a stride-8 grid, so this recovers the relative localisation that the
//! grid loses.

use serde::{Deserialize, Serialize};

use super::local::{normalize, sample_bilinear};

/// Unit-length stride-4 features of one photo (CHW) and how its cells map to original pixels.
#[derive(Clone, Debug, Default)]
pub struct FineMap {
    pub data: Vec<f32>,
    pub channels: usize,
    pub height: usize,
    pub width: usize,
    /// Original pixels per network pixel, per axis.
    pub scale: [f64; 2],
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RefineConfig {
    /// Search radius in stride-4 cells.
    pub radius: isize,
    /// Spacing of the candidate positions in cells, centred on the guess itself: a grid of
    /// whole cells around the rounded guess would pull every point to a cell centre.
    #[serde(default = "default_step")]
    pub step: f32,
    /// Soft-argmax temperature on cosine similarities.
    pub temperature: f32,
}

impl Default for RefineConfig {
    fn default() -> Self {
        Self { radius: 1, step: default_step(), temperature: 0.05 }
    }
}

fn default_step() -> f32 {
    0.5
}

impl FineMap {
    pub const STRIDE: f64 = 4.0;

    /// Original pixel -> fractional cell (a cell g sits at network pixel 4g + 3).
    fn to_cell(&self, p: [f32; 2]) -> [f32; 2] {
        let net = |v: f32, s: f64| (v as f64 + 0.5) / s - 0.5;
        let cell = |n: f64| ((n - (Self::STRIDE - 1.0)) / Self::STRIDE) as f32;
        [cell(net(p[0], self.scale[0])), cell(net(p[1], self.scale[1]))]
    }

    fn to_original(&self, c: [f32; 2]) -> [f32; 2] {
        let net = |g: f32| Self::STRIDE * g as f64 + Self::STRIDE - 1.0;
        let orig = |n: f64, s: f64| ((n + 0.5) * s - 0.5) as f32;
        [orig(net(c[0]), self.scale[0]), orig(net(c[1]), self.scale[1])]
    }

    fn descriptor(&self, cell: [f32; 2]) -> Vec<f32> {
        let mut d = vec![0f32; self.channels];
        sample_bilinear(&self.data, self.channels, self.height, self.width, cell[0], cell[1], &mut d);
        normalize(&mut d);
        d
    }
}

/// Moves `q` (in B, original pixels) to where A's feature at `p` correlates best within the
/// search window. Returns `q` unchanged when the window is off the map.
pub fn refine_point(a: &FineMap, p: [f32; 2], b: &FineMap, q: [f32; 2], config: &RefineConfig) -> [f32; 2] {
    let d = a.descriptor(a.to_cell(p));
    let c = b.to_cell(q);
    let step = config.step.max(0.05);
    let n = (config.radius as f32 / step).round() as isize;
    let (max_x, max_y) = ((b.width - 1) as f32, (b.height - 1) as f32);
    let mut scores = Vec::with_capacity(((2 * n + 1) * (2 * n + 1)) as usize);
    for iy in -n..=n {
        for ix in -n..=n {
            let (x, y) = (c[0] + ix as f32 * step, c[1] + iy as f32 * step);
            if (0.0..=max_x).contains(&x) && (0.0..=max_y).contains(&y) {
                let s: f32 = d.iter().zip(b.descriptor([x, y])).map(|(u, v)| u * v).sum();
                scores.push((x, y, s));
            }
        }
    }
    let Some(best) = scores.iter().map(|s| s.2).reduce(f32::max) else { return q };
    let (mut sw, mut sx, mut sy) = (0f32, 0f32, 0f32);
    for &(x, y, s) in &scores {
        let w = ((s - best) / config.temperature).exp();
        sw += w;
        sx += w * x;
        sy += w * y;
    }
    b.to_original([sx / sw, sy / sw])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One-hot-ish features: channel k peaks at cell k of a row, so correlation is sharp.
    fn map(shift: usize) -> FineMap {
        let (c, h, w) = (12, 3, 12);
        let mut data = vec![0f32; c * h * w];
        for k in 0..c {
            for y in 0..h {
                for x in 0..w {
                    let dist = (x as f32 - (k + shift) as f32).abs();
                    data[k * h * w + y * w + x] = (-dist * dist).exp();
                }
            }
        }
        // Unit length per cell, as extraction stores it.
        for y in 0..h {
            for x in 0..w {
                let n: f32 = (0..c).map(|k| data[k * h * w + y * w + x].powi(2)).sum::<f32>().sqrt();
                (0..c).for_each(|k| data[k * h * w + y * w + x] /= n);
            }
        }
        FineMap { data, channels: c, height: h, width: w, scale: [1.0, 1.0] }
    }

    #[test]
    fn moves_the_point_onto_the_matching_cell() {
        let (a, b) = (map(0), map(1));
        // A's feature at cell 4 is B's at cell 5: B's guess at cell 6 moves back to about 5.
        let p = a.to_original([4.0, 1.0]);
        let q = b.to_original([6.0, 1.0]);
        let config = RefineConfig { radius: 2, step: 1.0, temperature: 0.01 };
        let r = refine_point(&a, p, &b, q, &config);
        let cell = b.to_cell(r);
        assert!((cell[0] - 5.0).abs() < 0.1 && (cell[1] - 1.0).abs() < 0.1, "{cell:?}");
        // Cells map to network pixels 4g + 3.
        assert_eq!(a.to_original([0.0, 0.0]), [3.0, 3.0]);
    }
}
