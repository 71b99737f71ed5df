//! Keypoint detection on dense response maps: 3x3 non-maximum suppression, a response
//! threshold, the Hessian edge test and second-order sub-pixel refinement (as in SIFT and
//! D2-Net). Runs on the CPU over maps already reduced on the backend.

use serde::{Deserialize, Serialize};

/// How responses are formed from the feature channels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum Detection {
    /// UR2KiD's group-concept detection: the channels split into `groups`, each group's
    /// response the L2 norm over its channels, keypoints of all groups combined.
    GcDad { groups: usize },
    /// D2-Net's detection: a cell is a keypoint when its strongest channel peaks there.
    Dad,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DetectorConfig {
    pub detection: Detection,
    /// Minimum response, relative to the map's mean response.
    pub threshold: f32,
    /// SIFT's edge ratio r: keep peaks with tr(H)²/det(H) < (r + 1)² / r.
    pub edge_ratio: f32,
    pub max_keypoints: usize,
    /// Cells this close to the border are skipped: their features see the padding.
    pub border: usize,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        Self {
            detection: Detection::GcDad { groups: 6 },
            threshold: 1.0,
            edge_ratio: 5.0,
            max_keypoints: 2048,
            border: 1,
        }
    }
}

/// A detection in feature-grid coordinates (cell units, sub-pixel).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GridKeypoint {
    pub x: f32,
    pub y: f32,
    pub score: f32,
}

/// `maps` holds `n` planes of `h x w` values (row-major, plane after plane).
pub struct Planes<'a> {
    pub data: &'a [f32],
    pub n: usize,
    pub h: usize,
    pub w: usize,
}

impl Planes<'_> {
    fn plane(&self, k: usize) -> &[f32] {
        &self.data[k * self.h * self.w..(k + 1) * self.h * self.w]
    }
}

/// GC-DAD: every plane is one group's response; peaks of all planes combined, one per cell.
pub fn detect_peaks(maps: &Planes, config: &DetectorConfig) -> Vec<GridKeypoint> {
    let mut best: Vec<Option<GridKeypoint>> = vec![None; maps.h * maps.w];
    for k in 0..maps.n {
        let plane = maps.plane(k);
        let mean = plane.iter().sum::<f32>() / plane.len() as f32;
        // Scores relative to the plane's mean make groups of different scale comparable.
        let norm = if mean.abs() > 1e-12 { 1.0 / mean.abs() } else { 1.0 };
        for_each_peak(plane, maps.h, maps.w, config, norm, |cell, kp| {
            if best[cell].is_none_or(|b| kp.score > b.score) {
                best[cell] = Some(kp);
            }
        });
    }
    top_k(best.into_iter().flatten().collect(), config.max_keypoints)
}

/// DAD: each cell's strongest channel decides; the cell is a keypoint when that channel also
/// peaks spatially there. `maps` holds all feature channels.
pub fn detect_dad(maps: &Planes, config: &DetectorConfig) -> Vec<GridKeypoint> {
    let (h, w) = (maps.h, maps.w);
    let mut argmax = vec![0usize; h * w];
    let mut maxval = vec![f32::NEG_INFINITY; h * w];
    for k in 0..maps.n {
        for (cell, &v) in maps.plane(k).iter().enumerate() {
            if v > maxval[cell] {
                maxval[cell] = v;
                argmax[cell] = k;
            }
        }
    }
    let mean = maxval.iter().sum::<f32>() / maxval.len() as f32;
    let norm = if mean.abs() > 1e-12 { 1.0 / mean.abs() } else { 1.0 };
    let mut out = Vec::new();
    for k in 0..maps.n {
        let plane = maps.plane(k);
        for_each_peak(plane, h, w, config, norm, |cell, kp| {
            if argmax[cell] == k {
                out.push(kp);
            }
        });
    }
    top_k(out, config.max_keypoints)
}

/// D2-Net's soft detection score at each of `cells` (rounded to the grid), scaled so that the
/// largest is 1: per channel, the local softmax of the map (divided by its maximum) over the
/// 3x3 neighbourhood times the channel's share of the cell's strongest channel, maximised over
/// channels. `maps` holds every feature channel (ReLU'd here).
pub fn soft_detection_scores(maps: &Planes, cells: &[[f32; 2]]) -> Vec<f32> {
    let (h, w) = (maps.h, maps.w);
    let max_all = maps.data.iter().fold(1e-12f32, |m, &v| m.max(v));
    let at = |k: usize, y: usize, x: usize| maps.plane(k)[y * w + x].max(0.0);
    let scores: Vec<f32> = cells
        .iter()
        .map(|c| {
            let x = (c[0].round().max(0.0) as usize).min(w - 1);
            let y = (c[1].round().max(0.0) as usize).min(h - 1);
            let depth_max = (0..maps.n).map(|k| at(k, y, x)).fold(1e-12f32, f32::max);
            (0..maps.n)
                .map(|k| {
                    let v = at(k, y, x);
                    let mut sum = 0.0;
                    for yy in y.saturating_sub(1)..(y + 2).min(h) {
                        for xx in x.saturating_sub(1)..(x + 2).min(w) {
                            sum += (at(k, yy, xx) / max_all).exp();
                        }
                    }
                    // Zero padding outside the map, as D2-Net pads the sum with exp(0) = 1.
                    let outside = 9 - ((y + 2).min(h) - y.saturating_sub(1)) * ((x + 2).min(w) - x.saturating_sub(1));
                    sum += outside as f32;
                    (v / max_all).exp() / sum * v / depth_max
                })
                .fold(0.0, f32::max)
        })
        .collect();
    let top = scores.iter().fold(1e-12f32, |m, &v| m.max(v));
    scores.into_iter().map(|s| s / top).collect()
}

fn top_k(mut kps: Vec<GridKeypoint>, k: usize) -> Vec<GridKeypoint> {
    kps.sort_by(|a, b| b.score.total_cmp(&a.score));
    kps.truncate(k);
    kps
}

fn for_each_peak(
    r: &[f32],
    h: usize,
    w: usize,
    config: &DetectorConfig,
    norm: f32,
    mut emit: impl FnMut(usize, GridKeypoint),
) {
    let b = config.border.max(1);
    if h <= 2 * b || w <= 2 * b {
        return;
    }
    let edge = (config.edge_ratio + 1.0).powi(2) / config.edge_ratio;
    for y in b..h - b {
        for x in b..w - b {
            let at = |dy: isize, dx: isize| r[(y as isize + dy) as usize * w + (x as isize + dx) as usize];
            let c = at(0, 0);
            if c * norm < config.threshold {
                continue;
            }
            let is_peak = (-1..=1).all(|dy| (-1..=1).all(|dx| (dy == 0 && dx == 0) || at(dy, dx) < c));
            if !is_peak {
                continue;
            }
            let Some(kp) = refine(&at, edge) else { continue };
            emit(y * w + x, GridKeypoint { x: x as f32 + kp.0, y: y as f32 + kp.1, score: kp.2 * norm });
        }
    }
}

/// Edge test and quadratic sub-pixel step at a 3x3 peak; `None` when the peak is an edge or
/// the step leaves the cell. Returns (dx, dy, refined response).
fn refine(at: &impl Fn(isize, isize) -> f32, edge: f32) -> Option<(f32, f32, f32)> {
    let c = at(0, 0);
    let dxx = at(0, 1) - 2.0 * c + at(0, -1);
    let dyy = at(1, 0) - 2.0 * c + at(-1, 0);
    let dxy = (at(1, 1) - at(1, -1) - at(-1, 1) + at(-1, -1)) / 4.0;
    let det = dxx * dyy - dxy * dxy;
    let tr = dxx + dyy;
    if det <= 0.0 || tr * tr / det >= edge {
        return None;
    }
    let gx = (at(0, 1) - at(0, -1)) / 2.0;
    let gy = (at(1, 0) - at(-1, 0)) / 2.0;
    let ox = -(dyy * gx - dxy * gy) / det;
    let oy = -(dxx * gy - dxy * gx) / det;
    if ox.abs() > 0.5 || oy.abs() > 0.5 {
        return None;
    }
    Some((ox, oy, c + 0.5 * (gx * ox + gy * oy)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn blob(h: usize, w: usize, cx: f32, cy: f32, sx: f32, sy: f32) -> Vec<f32> {
        (0..h * w)
            .map(|i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                1.0 + 10.0 * (-((x - cx) / sx).powi(2) / 2.0 - ((y - cy) / sy).powi(2) / 2.0).exp()
            })
            .collect()
    }

    fn config() -> DetectorConfig {
        DetectorConfig { threshold: 0.0, ..Default::default() }
    }

    #[test]
    fn subpixel_peak_of_a_blob() {
        let data = blob(20, 24, 10.3, 7.8, 1.5, 1.5);
        let kps = detect_peaks(&Planes { data: &data, n: 1, h: 20, w: 24 }, &config());
        assert_eq!(kps.len(), 1, "{kps:?}");
        assert!((kps[0].x - 10.3).abs() < 0.1 && (kps[0].y - 7.8).abs() < 0.1, "{kps:?}");
    }

    #[test]
    fn edges_fail_the_hessian_test() {
        // An elongated ridge: strong curvature across, almost none along.
        let data = blob(20, 40, 20.0, 10.0, 12.0, 1.0);
        let kps = detect_peaks(&Planes { data: &data, n: 1, h: 20, w: 40 }, &config());
        assert!(kps.is_empty(), "{kps:?}");
        let round = blob(20, 40, 20.0, 10.0, 1.5, 1.0);
        assert_eq!(detect_peaks(&Planes { data: &round, n: 1, h: 20, w: 40 }, &config()).len(), 1);
    }

    #[test]
    fn nms_threshold_and_top_k() {
        let mut data = blob(30, 30, 8.0, 8.0, 1.2, 1.2);
        for (v, b) in data.iter_mut().zip(blob(30, 30, 20.0, 21.0, 1.2, 1.2)) {
            *v += 0.5 * (b - 1.0);
        }
        let maps = Planes { data: &data, n: 1, h: 30, w: 30 };
        let all = detect_peaks(&maps, &config());
        assert_eq!(all.len(), 2);
        assert!(all[0].score > all[1].score && (all[0].x - 8.0).abs() < 0.05);
        let one = detect_peaks(&maps, &DetectorConfig { max_keypoints: 1, ..config() });
        assert_eq!(one, all[..1]);
        let strict = detect_peaks(&maps, &DetectorConfig { threshold: 1e6, ..config() });
        assert!(strict.is_empty());
    }

    #[test]
    fn groups_are_combined_one_per_cell() {
        let mut data = blob(20, 20, 5.0, 5.0, 1.3, 1.3);
        data.extend(blob(20, 20, 14.0, 12.0, 1.3, 1.3));
        data.extend(blob(20, 20, 5.0, 5.0, 1.3, 1.3));
        let kps = detect_peaks(&Planes { data: &data, n: 3, h: 20, w: 20 }, &config());
        assert_eq!(kps.len(), 2, "{kps:?}");
    }

    #[test]
    fn dad_takes_the_strongest_channel() {
        // Channel 0 peaks at (5,5) but channel 1 is stronger there; channel 1 peaks at (5,5).
        let mut data = blob(16, 16, 5.0, 5.0, 1.3, 1.3);
        data.extend(blob(16, 16, 5.0, 5.0, 1.3, 1.3).iter().map(|v| v * 2.0));
        let kps = detect_dad(&Planes { data: &data, n: 2, h: 16, w: 16 }, &config());
        assert_eq!(kps.len(), 1);
        assert!((kps[0].x - 5.0).abs() < 0.05);
    }

    #[test]
    fn soft_detection_favours_sharp_peaks_of_the_strongest_channel() {
        // Channel 0: a sharp blob at (5, 5); channel 1: a flat plateau of the same height.
        let mut data: Vec<f32> = blob(12, 12, 5.0, 5.0, 0.8, 0.8).iter().map(|v| v - 1.0).collect();
        data.extend(vec![10.0; 144]);
        let maps = Planes { data: &data, n: 2, h: 12, w: 12 };
        let s = soft_detection_scores(&maps, &[[5.0, 5.0], [9.0, 9.0], [5.2, 4.9]]);
        assert_eq!(s[0], 1.0, "{s:?}");
        assert!(s[1] < s[0], "a plateau is less of a peak: {s:?}");
        assert_eq!(s[2], s[0], "cells are rounded to the grid");
        // By hand at the peak: channel 0 = 10 = the map's max, so exp(1) over the 3x3 sum.
        let e = |v: f32| (v / 10.0).exp();
        let ring: f32 = [(4, 4), (4, 5), (4, 6), (5, 4), (5, 6), (6, 4), (6, 5), (6, 6)]
            .iter()
            .map(|&(y, x)| e(data[y * 12 + x]))
            .sum();
        let peak = e(10.0) / (e(10.0) + ring);
        let plateau = e(10.0) / (9.0 * e(10.0));
        assert!((s[1] - plateau / peak).abs() < 1e-5, "{} vs {}", s[1], plateau / peak);
    }
}
