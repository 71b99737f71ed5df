//! A photo collection searched by the global descriptor and re-ranked by verified local
//! matches (the paper's protocol 2). One code path for native and wasm.
//!
//! Per photo the index keeps an id, a stamp (what the CLI uses to skip unchanged files), the
//! global descriptor and the sparse features: keypoints in f32, scores in f16 and local
//! descriptors as 8-bit directions (or 4-bit, two to a byte), 10 B a keypoint plus 1 B (or
//! half a byte) a descriptor dimension. A photo of 2048 keypoints costs about 330 KB with the
//! 152-d teacher descriptor at 8 bits, 178 KB at 4 bits.

use std::collections::HashMap;

use half::f16;
use serde::{Deserialize, Serialize};

use crate::config::Config;
use crate::error::{Error, Result};
use crate::geometry::GeometryModel;
use crate::pipeline::Ur2kid;
use crate::types::{Features, SparseFeatures};

const MAGIC: &[u8; 8] = b"UR2KIDIX";
/// What `search` returns and re-ranks unless told otherwise (the CLI's and JavaScript's defaults).
pub const DEFAULT_TOP: usize = 10;
pub const DEFAULT_RERANK: usize = 20;
/// Bumped whenever the layout changes, so an older file is refused by name, not misread.
/// Version 1 kept descriptors in f16 and scores in f32.
pub const FORMAT_VERSION: u32 = 2;

/// What the features of an index were extracted with; a query must share it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct IndexSettings {
    pub descriptor_dim: usize,
    pub global_dim: usize,
    /// `Config::summary()` of the extraction, for the error when a query does not fit.
    pub extraction: String,
    /// [`Ur2kid::features_id`] of the extraction: features of another id are refused (an
    /// index written before there was one has none, and takes no new features).
    #[serde(default)]
    pub features: String,
}

/// The header: the settings, the bits a descriptor component is kept in, the photo count.
#[derive(Serialize, Deserialize)]
struct Header {
    settings: IndexSettings,
    descriptor_bits: u8,
    photos: usize,
}

struct Entry {
    id: String,
    stamp: u64,
    width: u32,
    height: u32,
    keypoints: Vec<[f32; 2]>,
    scores: Vec<f16>,
    /// Row-major, [`quantise`]d.
    descriptors: Vec<u8>,
}

/// Bytes a descriptor of `dim` components takes at `bits` (8, or 4: two to a byte).
fn row_bytes(dim: usize, bits: u8) -> usize {
    if bits == 4 { dim.div_ceil(2) } else { dim }
}

/// A descriptor as a direction in `bits` bits: scaled so that its largest component is ±127
/// (±7 at 4 bits, stored offset by 8, two to a byte). Matching compares unit-length
/// descriptors, so the scale is not kept; [`dequantise`] normalises.
fn quantise(row: &[f32], bits: u8, out: &mut Vec<u8>) {
    let top = if bits == 4 { 7.0 } else { 127.0 };
    let max = row.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let scale = if max > 0.0 { top / max } else { 0.0 };
    let q = |v: f32| (v * scale).round() as i8;
    if bits == 4 {
        let nibble = |v: Option<&f32>| v.map_or(8, |&v| (q(v) + 8) as u8);
        out.extend(row.chunks(2).map(|p| nibble(p.first()) | nibble(p.get(1)) << 4));
    } else {
        out.extend(row.iter().map(|&v| q(v) as u8));
    }
}

fn dequantise(row: &[u8], dim: usize, bits: u8, out: &mut Vec<f32>) {
    let start = out.len();
    if bits == 4 {
        out.extend(row.iter().flat_map(|&b| [(b & 15) as f32 - 8.0, (b >> 4) as f32 - 8.0]).take(dim));
    } else {
        out.extend(row.iter().map(|&b| b as i8 as f32));
    }
    let q = &mut out[start..];
    let norm = q.iter().map(|v| v * v).sum::<f32>().sqrt();
    let inv = if norm > 0.0 { 1.0 / norm } else { 0.0 };
    q.iter_mut().for_each(|v| *v *= inv);
}

/// One search result.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Hit {
    pub id: String,
    /// Cosine similarity of the global descriptors.
    pub score: f32,
    /// Verified inliers (RANSAC fundamental matrix on the sparse features), for re-ranked hits.
    pub inliers: Option<usize>,
    pub same_place: Option<bool>,
}

/// Hits of a global search, the first of them waiting to be re-ranked.
pub struct Shortlist {
    hits: Vec<Hit>,
    candidates: Vec<SparseFeatures>,
    top: usize,
}

impl Shortlist {
    /// Matches the query with each candidate (mutual nearest neighbours, RANSAC fundamental
    /// matrix, no refinement) and orders them by what the same-place verdict weighs,
    /// `score + w ln(1 + inliers)` with the calibrated `w` (inliers alone without trained
    /// heads), ties by the global score; the rest follow in global order. Each re-ranked hit
    /// carries its inliers and the verdict.
    pub async fn rerank(self, model: &Ur2kid, query: &SparseFeatures) -> Result<Vec<Hit>> {
        let Shortlist { mut hits, candidates, top } = self;
        let config =
            Config { refine: false, guided: false, model: GeometryModel::Fundamental, ..model.config().clone() };
        let q = Features::from(query.clone());
        let mut evidence = Vec::with_capacity(candidates.len());
        for (hit, candidate) in hits.iter_mut().zip(candidates) {
            let r = model.match_with(&q, &Features::from(candidate), &config).await?;
            hit.inliers = Some(r.num_inliers);
            hit.same_place = Some(r.same_place);
            evidence.push((model.same_place_evidence(config.global, hit.score, r.num_inliers), hit.clone()));
        }
        evidence.sort_by(|a, b| b.0.total_cmp(&a.0).then(b.1.score.total_cmp(&a.1.score)));
        for (slot, (_, hit)) in hits.iter_mut().zip(evidence) {
            *slot = hit;
        }
        hits.truncate(top);
        Ok(hits)
    }
}

pub struct Index {
    settings: Option<IndexSettings>,
    descriptor_bits: u8,
    entries: Vec<Entry>,
    /// Row-major, one global descriptor per entry: search is one pass over contiguous memory.
    globals: Vec<f32>,
    positions: HashMap<String, usize>,
}

impl Default for Index {
    fn default() -> Self {
        Index {
            settings: None,
            descriptor_bits: 8,
            entries: Vec::new(),
            globals: Vec::new(),
            positions: HashMap::new(),
        }
    }
}

impl Index {
    /// An empty index keeping descriptors in 8 bits.
    pub fn new() -> Self {
        Self::default()
    }

    /// An empty index keeping descriptor components in `bits` bits: 8, or 4 (half the size;
    /// re-ranking the held-out places 0.947 against 0.949 mAP, docs/benchmarks.md).
    pub fn with_descriptor_bits(bits: u8) -> Result<Self> {
        Self::check_bits(bits)?;
        Ok(Index { descriptor_bits: bits, ..Self::default() })
    }

    fn check_bits(bits: u8) -> Result<()> {
        match bits {
            4 | 8 => Ok(()),
            _ => Err(Error::InvalidArgument(format!("descriptor bits must be 4 or 8, not {bits}"))),
        }
    }

    pub fn descriptor_bits(&self) -> u8 {
        self.descriptor_bits
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The photos' ids, in the order they were added.
    pub fn ids(&self) -> impl Iterator<Item = &str> {
        self.entries.iter().map(|e| e.id.as_str())
    }

    pub fn stamp(&self, id: &str) -> Option<u64> {
        self.position(id).map(|i| self.entries[i].stamp)
    }

    fn position(&self, id: &str) -> Option<usize> {
        self.positions.get(id).copied()
    }

    /// Adds a photo, replacing one of the same id. Checked first: a failing add leaves the
    /// index as it was.
    /// `features_id`: [`Ur2kid::features_id`] of the extraction.
    pub fn add(
        &mut self,
        id: &str,
        features: &SparseFeatures,
        stamp: u64,
        extraction: &Config,
        features_id: &str,
    ) -> Result<()> {
        let settings = IndexSettings {
            descriptor_dim: features.descriptor_dim,
            global_dim: features.global.len(),
            extraction: extraction.summary(),
            features: features_id.to_string(),
        };
        features.check().map_err(|e| Error::InvalidArgument(format!("{id:?}: {e}")))?;
        self.check(&settings)?;
        let mut descriptors = Vec::with_capacity(features.descriptors.len());
        for row in features.descriptors.chunks_exact(features.descriptor_dim) {
            quantise(row, self.descriptor_bits, &mut descriptors);
        }
        let entry = Entry {
            id: id.to_string(),
            stamp,
            width: features.width,
            height: features.height,
            keypoints: features.keypoints.clone(),
            scores: features
                .scores
                .iter()
                .map(|&v| f16::from_f32(v.clamp(-f16::MAX.to_f32(), f16::MAX.to_f32())))
                .collect(),
            descriptors,
        };
        self.settings.get_or_insert(settings);
        match self.position(id) {
            Some(i) => {
                let g = self.global_dim();
                self.globals[i * g..(i + 1) * g].copy_from_slice(&features.global);
                self.entries[i] = entry;
            }
            None => {
                self.globals.extend_from_slice(&features.global);
                self.positions.insert(entry.id.clone(), self.entries.len());
                self.entries.push(entry);
            }
        }
        Ok(())
    }

    /// Whether `features` fit this index (always, when it is empty).
    fn check(&self, settings: &IndexSettings) -> Result<()> {
        match &self.settings {
            Some(s) if (s.descriptor_dim, s.global_dim) != (settings.descriptor_dim, settings.global_dim) => {
                Err(Error::OtherExtraction(format!(
                    "features of {}-d descriptors and a {}-d global descriptor do not fit an index of {}-d and {}-d \
                     (built with {})",
                    settings.descriptor_dim, settings.global_dim, s.descriptor_dim, s.global_dim, s.extraction
                )))
            }
            _ => self.expect_features(&settings.features),
        }
    }

    /// Refuses to compare features of `features_id` ([`Ur2kid::features_id`]) with the index's
    /// own, e.g. after the weights or the heads changed: their scores would mean nothing.
    pub fn expect_features(&self, features_id: &str) -> Result<()> {
        match &self.settings {
            Some(s) if s.features != features_id => Err(Error::OtherExtraction(format!(
                "the index holds features of another extraction ({}); these are {features_id}: build the index \
                 again",
                if s.features.is_empty() { "an earlier version's" } else { &s.features }
            ))),
            _ => Ok(()),
        }
    }

    fn global_dim(&self) -> usize {
        self.settings.as_ref().map_or(0, |s| s.global_dim)
    }

    pub fn remove(&mut self, id: &str) -> bool {
        let Some(i) = self.position(id) else { return false };
        let g = self.global_dim();
        self.entries.remove(i);
        self.globals.drain(i * g..(i + 1) * g);
        self.positions.remove(id);
        for (k, e) in self.entries.iter().enumerate().skip(i) {
            self.positions.insert(e.id.clone(), k);
        }
        true
    }

    /// The `k` photos whose global descriptors are most similar to `global` (exact cosine:
    /// descriptors are unit length), best first.
    pub fn search(&self, global: &[f32], k: usize) -> Result<Vec<Hit>> {
        let g = self.global_dim();
        if self.is_empty() || k == 0 {
            return Ok(Vec::new());
        }
        if global.len() != g {
            return Err(Error::InvalidArgument(format!(
                "a {}-d global descriptor cannot search an index of {g}-d ones",
                global.len()
            )));
        }
        let mut scored: Vec<(f32, usize)> =
            self.globals.chunks_exact(g).map(|row| crate::features::local::dot(row, global)).zip(0..).collect();
        let k = k.min(scored.len());
        let order = |a: &(f32, usize), b: &(f32, usize)| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1));
        if k < scored.len() {
            scored.select_nth_unstable_by(k - 1, order);
            scored.truncate(k);
        }
        scored.sort_unstable_by(order);
        Ok(scored
            .into_iter()
            .map(|(score, i)| Hit { id: self.entries[i].id.clone(), score, inliers: None, same_place: None })
            .collect())
    }

    /// The sparse features of a photo, back in f32 (descriptors of unit length).
    pub fn features(&self, id: &str) -> Option<SparseFeatures> {
        let i = self.position(id)?;
        let (e, g) = (&self.entries[i], self.global_dim());
        let descriptor_dim = self.settings.as_ref().map_or(0, |s| s.descriptor_dim);
        let mut descriptors = Vec::with_capacity(e.descriptors.len());
        for row in e.descriptors.chunks_exact(row_bytes(descriptor_dim, self.descriptor_bits).max(1)) {
            dequantise(row, descriptor_dim, self.descriptor_bits, &mut descriptors);
        }
        Some(SparseFeatures {
            width: e.width,
            height: e.height,
            keypoints: e.keypoints.clone(),
            scores: e.scores.iter().map(|v| v.to_f32()).collect(),
            descriptors,
            descriptor_dim,
            global: self.globals[i * g..(i + 1) * g].to_vec(),
        })
    }

    /// Global search, then the first `rerank` hits re-ranked by verified local matches
    /// ([`Shortlist::rerank`]).
    pub async fn search_and_rerank(
        &self,
        model: &Ur2kid,
        query: &SparseFeatures,
        top: usize,
        rerank: usize,
    ) -> Result<Vec<Hit>> {
        self.expect_features(&model.features_id(model.config()))?;
        self.shortlist(&query.global, top, rerank)?.rerank(model, query).await
    }

    /// The global search and the sparse features of the hits to re-rank, copied out so that
    /// the matching does not hold the index (JavaScript may add to it meanwhile).
    pub fn shortlist(&self, global: &[f32], top: usize, rerank: usize) -> Result<Shortlist> {
        let hits = self.search(global, top.max(rerank))?;
        let candidates = hits[..rerank.min(hits.len())]
            .iter()
            .map(|h| self.features(&h.id).expect("a hit is in the index"))
            .collect();
        Ok(Shortlist { hits, candidates, top })
    }

    /// The versioned binary form: magic, format version, a JSON header, then per photo its
    /// id, stamp, size, f32 keypoints, f16 scores, 8- or 4-bit descriptors and the f32 global
    /// descriptor (little endian).
    pub fn to_bytes(&self) -> Vec<u8> {
        let settings = self.settings.clone().unwrap_or(IndexSettings {
            descriptor_dim: 0,
            global_dim: 0,
            extraction: String::new(),
            features: String::new(),
        });
        let header =
            serde_json::to_vec(&Header { settings, descriptor_bits: self.descriptor_bits, photos: self.len() })
                .expect("plain header");
        let mut out = Vec::new();
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        out.extend_from_slice(&(header.len() as u32).to_le_bytes());
        out.extend_from_slice(&header);
        let g = self.global_dim();
        for (i, e) in self.entries.iter().enumerate() {
            out.extend_from_slice(&(e.id.len() as u32).to_le_bytes());
            out.extend_from_slice(e.id.as_bytes());
            out.extend_from_slice(&e.stamp.to_le_bytes());
            for v in [e.width, e.height, e.keypoints.len() as u32] {
                out.extend_from_slice(&v.to_le_bytes());
            }
            for v in e.keypoints.iter().flatten() {
                out.extend_from_slice(&v.to_le_bytes());
            }
            for v in &e.scores {
                out.extend_from_slice(&v.to_bits().to_le_bytes());
            }
            out.extend_from_slice(&e.descriptors);
            for v in &self.globals[i * g..(i + 1) * g] {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        out
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let mut r = Reader { bytes, at: 0 };
        if r.take(8)? != MAGIC {
            return Err(Error::Damaged("not a ur2kid index file".into()));
        }
        let version = r.u32()?;
        if version != FORMAT_VERSION {
            return Err(Error::Damaged(format!(
                "index format version {version}; this build reads version {FORMAT_VERSION} (rebuild the index)"
            )));
        }
        let header_len = r.u32()? as usize;
        let header: Header =
            serde_json::from_slice(r.take(header_len)?).map_err(|e| Error::Damaged(format!("index header: {e}")))?;
        Self::check_bits(header.descriptor_bits).map_err(|e| Error::Damaged(format!("index header: {e}")))?;
        let bits = header.descriptor_bits;
        let (d, g) = (header.settings.descriptor_dim, header.settings.global_dim);
        let row = row_bytes(d, bits);
        let mut index = Index {
            settings: (header.photos > 0).then_some(header.settings),
            descriptor_bits: bits,
            entries: Vec::new(),
            globals: Vec::new(),
            positions: HashMap::new(),
        };
        for _ in 0..header.photos {
            let id_len = r.u32()? as usize;
            let id = String::from_utf8(r.take(id_len)?.to_vec())
                .map_err(|_| Error::Damaged("index: a photo id is not UTF-8".into()))?;
            let stamp = u64::from_le_bytes(r.take(8)?.try_into().expect("8 bytes"));
            let (width, height, n) = (r.u32()?, r.u32()?, r.u32()? as usize);
            // Sizes are checked against what is left before anything is allocated.
            r.ensure(n.saturating_mul(10 + row).saturating_add(4 * g))?;
            let keypoints = r.f32s(2 * n)?.chunks_exact(2).map(|p| [p[0], p[1]]).collect();
            let scores =
                r.take(2 * n)?.chunks_exact(2).map(|b| f16::from_bits(u16::from_le_bytes([b[0], b[1]]))).collect();
            let descriptors = r.take(n * row)?.to_vec();
            index.globals.extend(r.f32s(g)?);
            if index.positions.insert(id.clone(), index.entries.len()).is_some() {
                return Err(Error::Damaged(format!("index: photo {id:?} twice")));
            }
            index.entries.push(Entry { id, stamp, width, height, keypoints, scores, descriptors });
        }
        if r.at != bytes.len() {
            return Err(Error::Damaged(format!("index: {} bytes after the last photo", bytes.len() - r.at)));
        }
        Ok(index)
    }
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn ensure(&self, n: usize) -> Result<()> {
        if self.bytes.len() - self.at < n {
            return Err(Error::Damaged(format!(
                "index file truncated: {} bytes, more than {} expected",
                self.bytes.len(),
                self.at.saturating_add(n)
            )));
        }
        Ok(())
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        self.ensure(n)?;
        let out = &self.bytes[self.at..self.at + n];
        self.at += n;
        Ok(out)
    }

    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }

    fn f32s(&mut self, n: usize) -> Result<Vec<f32>> {
        Ok(self.take(4 * n)?.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
    }
}
