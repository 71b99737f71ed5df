//! A photo's sparse features packed for re-ranking: the strongest keypoints only, positions in
//! 16 bits a coordinate (a 65,536th of the photo's side), scores in f16, and each descriptor
//! as a direction in 8, 4, 2 or 1 bits a component. Matching compares unit-length
//! descriptors, so a row's scale is not kept and [`unpack`] normalises.

use half::f16;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::types::SparseFeatures;

/// How much of a photo's sparse features is kept.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Packing {
    /// The strongest keypoints kept (by detection score); the rest are dropped.
    pub keypoints: usize,
    /// Bits a descriptor component is kept in: 8, 4, 2 or 1 (its sign).
    pub descriptor_bits: u8,
}

impl Packing {
    /// What an index keeps unless told otherwise (docs/benchmarks.md, "Compact re-ranking
    /// features": re-ranked mAP against bytes a photo).
    pub const DEFAULT: Packing = Packing { keypoints: 1024, descriptor_bits: 1 };

    pub fn check(&self) -> Result<()> {
        if !matches!(self.descriptor_bits, 1 | 2 | 4 | 8) {
            return Err(Error::InvalidArgument(format!(
                "descriptor bits must be 8, 4, 2 or 1, not {}",
                self.descriptor_bits
            )));
        }
        if self.keypoints == 0 || self.keypoints > u16::MAX as usize {
            return Err(Error::InvalidArgument(format!(
                "keypoints kept must be in 1..={}, not {}",
                u16::MAX,
                self.keypoints
            )));
        }
        Ok(())
    }

    /// Bytes a descriptor of `dim` components takes.
    pub fn row_bytes(&self, dim: usize) -> usize {
        (dim * self.descriptor_bits as usize).div_ceil(8)
    }

    /// Bytes a keypoint takes: its position, its score and its descriptor.
    pub fn keypoint_bytes(&self, dim: usize) -> usize {
        4 + 2 + self.row_bytes(dim)
    }
}

/// The TypeScript `IndexOptions`, with the defaults of [`Packing::DEFAULT`].
pub fn index_options_typescript() -> String {
    let d = Packing::DEFAULT;
    format!(
        "export interface IndexOptions {{\n  /** The strongest keypoints of each photo kept for re-ranking (default {}). */\n  keypoints?: number;\n  \
         /** Bits a descriptor component is kept in: 8, 4, 2 or 1 (its sign; default {}). */\n  descriptorBits?: 1 | 2 | 4 | 8;\n  \
         /** \"external\": the caller keeps each photo's record (`add` gives it and the photo's row, `search` asks for \
         it through `records`, `Index.restore` reopens it); default \"held\", in the index. */\n  \
         records?: \"held\" | \"external\";\n}}\n",
        d.keypoints, d.descriptor_bits
    )
}

/// The indices of the `k` strongest keypoints, strongest first (ties by position in the list).
fn strongest(f: &SparseFeatures, k: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..f.len()).collect();
    order.sort_by(|&a, &b| f.scores[b].total_cmp(&f.scores[a]).then(a.cmp(&b)));
    order.truncate(k);
    order
}

/// A coordinate in [-0.5, side - 0.5] (pixel centres at integers) as a 65,536th of the side.
fn position(v: f32, side: u32) -> u16 {
    (((v as f64 + 0.5) / side as f64) * 65535.0).round().clamp(0.0, 65535.0) as u16
}

fn coordinate(q: u16, side: u32) -> f32 {
    (q as f64 / 65535.0 * side as f64 - 0.5) as f32
}

/// A descriptor row as a direction in `bits` bits a component: scaled so that its largest
/// component is the largest level (±127 at 8 bits, ±7 at 4, ±1.5 at 2 in steps of 1), or its
/// sign at 1 bit; LSB first within a byte.
fn quantise(row: &[f32], bits: u8, out: &mut Vec<u8>) {
    if bits == 1 {
        out.extend(row.chunks(8).map(|c| c.iter().enumerate().fold(0u8, |b, (k, &v)| b | ((v > 0.0) as u8) << k)));
        return;
    }
    if bits == 8 {
        let max = row.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let scale = if max > 0.0 { 127.0 / max } else { 0.0 };
        out.extend(row.iter().map(|&v| (v * scale).round() as i8 as u8));
        return;
    }
    // 4 bits: levels -7..=7 stored offset by 8; 2 bits: levels -1.5, -0.5, 0.5, 1.5 as 0..=3.
    let (levels, per_byte) = (1u32 << bits, 8 / bits as usize);
    let max = row.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let code = |v: f32| -> u8 {
        let x = if max > 0.0 { v / max } else { 0.0 };
        match bits {
            4 => ((x * 7.0).round() as i8 + 8) as u8,
            _ => ((x + 1.0) * 0.5 * levels as f32).floor().clamp(0.0, (levels - 1) as f32) as u8,
        }
    };
    out.extend(
        row.chunks(per_byte).map(|c| c.iter().enumerate().fold(0u8, |b, (k, &v)| b | code(v) << (k * bits as usize))),
    );
}

fn dequantise(row: &[u8], dim: usize, bits: u8, out: &mut Vec<f32>) {
    let start = out.len();
    let per_byte = 8 / bits as usize;
    let mask = ((1u16 << bits) - 1) as u8;
    let level = |c: u8| -> f32 {
        match bits {
            8 => c as i8 as f32,
            4 => c as f32 - 8.0,
            2 => c as f32 - 1.5,
            _ => {
                if c == 1 {
                    1.0
                } else {
                    -1.0
                }
            }
        }
    };
    out.extend(
        row.iter().flat_map(|&b| (0..per_byte).map(move |k| (b >> (k * bits as usize)) & mask)).take(dim).map(level),
    );
    let q = &mut out[start..];
    let norm = q.iter().map(|v| v * v).sum::<f32>().sqrt();
    let inv = if norm > 0.0 { 1.0 / norm } else { 0.0 };
    q.iter_mut().for_each(|v| *v *= inv);
}

/// The record of a photo's sparse features (the global descriptor is kept apart): width,
/// height and keypoint count, then positions, scores and descriptors (little endian).
pub fn pack(f: &SparseFeatures, packing: &Packing) -> Vec<u8> {
    let kept = strongest(f, packing.keypoints);
    let dim = f.descriptor_dim;
    let mut out = Vec::with_capacity(12 + kept.len() * packing.keypoint_bytes(dim));
    for v in [f.width, f.height, kept.len() as u32] {
        out.extend_from_slice(&v.to_le_bytes());
    }
    for &i in &kept {
        let [x, y] = f.keypoints[i];
        out.extend_from_slice(&position(x, f.width).to_le_bytes());
        out.extend_from_slice(&position(y, f.height).to_le_bytes());
    }
    for &i in &kept {
        let s = f16::from_f32(f.scores[i].clamp(-f16::MAX.to_f32(), f16::MAX.to_f32()));
        out.extend_from_slice(&s.to_bits().to_le_bytes());
    }
    for &i in &kept {
        quantise(f.descriptor(i), packing.descriptor_bits, &mut out);
    }
    out
}

/// Checks a [`pack`]ed record of `dim`-d descriptors without decoding it: sizes that fit, a
/// photo of some size, finite scores (positions and descriptors are finite by their coding).
/// Returns its keypoint count; [`unpack`] of a record that passes fails only on `global`.
pub fn check_record(bytes: &[u8], dim: usize, packing: &Packing) -> Result<usize> {
    let damaged = |what: String| Err(Error::Damaged(format!("packed features: {what}")));
    if !(1..=SparseFeatures::MAX_DIM).contains(&dim) {
        return damaged(format!("descriptors of {dim} components"));
    }
    let Some(head) = bytes.get(..12) else { return damaged("cut short".into()) };
    let u32_at = |i: usize| u32::from_le_bytes(head[i..i + 4].try_into().expect("4 bytes"));
    let (width, height, n) = (u32_at(0), u32_at(4), u32_at(8) as usize);
    if n > packing.keypoints || bytes.len() as u64 != 12 + n as u64 * packing.keypoint_bytes(dim) as u64 {
        return damaged(format!("{} bytes for {n} keypoints of {} B", bytes.len(), packing.keypoint_bytes(dim)));
    }
    if width == 0 || height == 0 {
        return damaged(format!("the photo's size is {width}x{height}"));
    }
    let scores = &bytes[12 + 4 * n..12 + 6 * n];
    if scores.chunks_exact(2).any(|b| !f16::from_bits(u16::from_le_bytes([b[0], b[1]])).is_finite()) {
        return damaged("scores that are not finite numbers".into());
    }
    Ok(n)
}

/// The sparse features of a [`pack`]ed record of `dim`-d descriptors, with `global` beside.
pub fn unpack(bytes: &[u8], dim: usize, packing: &Packing, global: Vec<f32>) -> Result<SparseFeatures> {
    let n = check_record(bytes, dim, packing)?;
    let u32_at = |i: usize| u32::from_le_bytes(bytes[i..i + 4].try_into().expect("4 bytes"));
    let (width, height) = (u32_at(0), u32_at(4));
    let u16s = |from: usize, count: usize| {
        bytes[from..from + 2 * count].chunks_exact(2).map(|b| u16::from_le_bytes([b[0], b[1]]))
    };
    let positions: Vec<u16> = u16s(12, 2 * n).collect();
    let keypoints = positions.chunks_exact(2).map(|p| [coordinate(p[0], width), coordinate(p[1], height)]).collect();
    let scores = u16s(12 + 4 * n, n).map(|b| f16::from_bits(b).to_f32()).collect();
    let mut descriptors = Vec::with_capacity(n * dim);
    for r in bytes[12 + 6 * n..].chunks_exact(packing.row_bytes(dim).max(1)).take(n) {
        dequantise(r, dim, packing.descriptor_bits, &mut descriptors);
    }
    let features = SparseFeatures { width, height, keypoints, scores, descriptors, descriptor_dim: dim, global };
    features.check().map_err(|e| Error::Damaged(format!("packed features: {e}")))?;
    Ok(features)
}

/// Rows of `dim` components in `bits` bits each, back at unit length.
pub(super) fn dequantise_rows(bytes: &[u8], dim: usize, bits: u8) -> Vec<f32> {
    let row = (dim * bits as usize).div_ceil(8).max(1);
    let mut out = Vec::with_capacity(bytes.len() / row * dim);
    for r in bytes.chunks_exact(row) {
        dequantise(r, dim, bits, &mut out);
    }
    out
}

/// A global descriptor in 16 bits a component (f16) or 8 (a direction, scaled so that its
/// largest component is ±127); [`unpack_global`] gives it back (at unit length from 8 bits).
pub fn pack_global(g: &[f32], bits: u8, out: &mut Vec<u8>) {
    match bits {
        16 => out.extend(g.iter().flat_map(|&v| f16::from_f32(v).to_bits().to_le_bytes())),
        _ => quantise(g, 8, out),
    }
}

pub fn unpack_global(bytes: &[u8], dim: usize, bits: u8) -> Vec<f32> {
    let mut out = Vec::with_capacity(dim);
    match bits {
        // As stored, not normalised again: f16 of these values gives back the same bits.
        16 => out
            .extend(bytes.chunks_exact(2).take(dim).map(|b| f16::from_bits(u16::from_le_bytes([b[0], b[1]])).to_f32())),
        _ => dequantise(bytes, dim, 8, &mut out),
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn features(n: usize, dim: usize) -> SparseFeatures {
        let mut descriptors = Vec::new();
        for i in 0..n {
            let row: Vec<f32> = (0..dim).map(|k| ((i * 31 + k * 7) as f32 * 0.37).sin()).collect();
            let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt();
            descriptors.extend(row.iter().map(|v| v / norm));
        }
        SparseFeatures {
            width: 1000,
            height: 750,
            keypoints: (0..n).map(|i| [(i * 37 % 1000) as f32 + 0.25, (i * 53 % 750) as f32 - 0.5]).collect(),
            scores: (0..n).map(|i| ((i * 17) % 101) as f32 / 10.0).collect(),
            descriptors,
            descriptor_dim: dim,
            global: vec![1.0],
        }
    }

    #[test]
    fn the_strongest_keypoints_come_back_where_they_were() {
        let f = features(300, 152);
        for bits in [8, 4, 2, 1] {
            let packing = Packing { keypoints: 100, descriptor_bits: bits };
            let bytes = pack(&f, &packing);
            assert_eq!(bytes.len(), 12 + 100 * packing.keypoint_bytes(152));
            let back = unpack(&bytes, 152, &packing, f.global.clone()).unwrap();
            let kept = strongest(&f, 100);
            assert_eq!(back.len(), 100);
            for (k, &i) in kept.iter().enumerate() {
                let ([x, y], [bx, by]) = (f.keypoints[i], back.keypoints[k]);
                assert!(
                    (x - bx).abs() < 0.01 && (y - by).abs() < 0.01,
                    "{:?} -> {:?}",
                    f.keypoints[i],
                    back.keypoints[k]
                );
                assert!((f.scores[i] - back.scores[k]).abs() < 0.01);
                let cos: f32 = f.descriptor(i).iter().zip(back.descriptor(k)).map(|(a, b)| a * b).sum();
                let floor = match bits {
                    8 => 0.999,
                    4 => 0.98,
                    2 => 0.85,
                    _ => 0.7,
                };
                assert!(cos > floor, "{bits} bits: cosine {cos}");
            }
            assert!(back.scores.windows(2).all(|w| w[0] >= w[1]), "strongest first");
        }
    }

    #[test]
    fn global_descriptors_keep_their_direction() {
        let g: Vec<f32> = (0..256).map(|k| (k as f32 * 0.61).cos() / 11.3).collect();
        for (bits, floor) in [(16, 0.99999), (8, 0.9999)] {
            let mut bytes = Vec::new();
            pack_global(&g, bits, &mut bytes);
            assert_eq!(bytes.len(), 256 * bits as usize / 8);
            let back = unpack_global(&bytes, 256, bits);
            let norm = g.iter().map(|v| v * v).sum::<f32>().sqrt();
            let cos: f32 = g.iter().zip(&back).map(|(a, b)| a * b).sum::<f32>() / norm;
            assert!(cos > floor, "{bits} bits: {cos}");
        }
    }

    #[test]
    fn the_typescript_index_options_state_the_defaults() {
        crate::generated::check(
            "src/web/types.d.ts",
            "export interface IndexOptions",
            "export interface SearchOptions",
            &index_options_typescript(),
        );
    }

    #[test]
    fn damaged_records_are_refused() {
        let f = features(50, 128);
        let packing = Packing { keypoints: 64, descriptor_bits: 4 };
        let bytes = pack(&f, &packing);
        assert!(unpack(&bytes[..bytes.len() - 1], 128, &packing, vec![1.0]).is_err());
        assert!(unpack(&bytes, 152, &packing, vec![1.0]).is_err(), "another descriptor size");
        let mut more = bytes.clone();
        more[8] = 200;
        assert!(unpack(&more, 128, &packing, vec![1.0]).is_err());
        assert!(Packing { keypoints: 64, descriptor_bits: 3 }.check().is_err());
        let mut nan_score = bytes.clone();
        let at = 12 + 4 * 50;
        nan_score[at..at + 2].copy_from_slice(&f16::NAN.to_bits().to_le_bytes());
        assert!(check_record(&nan_score, 128, &packing).is_err());
        assert_eq!(check_record(&bytes, 128, &packing).unwrap(), 50);
    }
}
