//! A photo collection searched by the global descriptor and re-ranked by verified local
//! matches (the paper's protocol 2). One code path for native and wasm.
//!
//! Per photo the index keeps an id, a stamp (what the CLI uses to skip unchanged files), the
//! global descriptor and its sparse features packed for re-ranking ([`packed`]): the strongest
//! keypoints, positions in 16 bits, scores in f16, descriptors in a few bits a component.
//! [`file`] is its versioned binary form, which a page can also read over HTTP.

pub mod file;
pub mod globals;
pub mod packed;

pub use file::FORMAT_VERSION;

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use self::globals::Globals;
use self::packed::Packing;

use crate::config::Config;
use crate::error::{Error, Result};
use crate::geometry::GeometryModel;
use crate::pipeline::Ur2kid;
use crate::types::{Features, SparseFeatures};

/// What `search` returns and re-ranks unless told otherwise (the CLI's and JavaScript's defaults).
pub const DEFAULT_TOP: usize = 10;
pub const DEFAULT_RERANK: usize = 20;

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

/// A photo of the index: its id, its stamp, and its packed sparse features.
struct Entry {
    id: String,
    stamp: u64,
    record: Vec<u8>,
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
    /// `hits` of a global search, best first, and the sparse features of the first of them,
    /// to be re-ranked; `top` hits are kept.
    pub fn new(hits: Vec<Hit>, candidates: Vec<SparseFeatures>, top: usize) -> Self {
        Shortlist { hits, candidates, top }
    }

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
    packing: Packing,
    entries: Vec<Entry>,
    /// One global descriptor per entry, as stored.
    globals: Globals,
    positions: HashMap<String, usize>,
    /// The format version the index was read from, if it was.
    read_version: Option<u32>,
}

impl Default for Index {
    fn default() -> Self {
        Index::with_packing(Packing::DEFAULT).expect("the default packing")
    }
}

impl Index {
    /// An empty index that packs features as [`Packing::DEFAULT`] does.
    pub fn new() -> Self {
        Self::default()
    }

    /// An empty index that packs features with `packing`.
    pub fn with_packing(packing: Packing) -> Result<Self> {
        packing.check()?;
        Ok(Index {
            settings: None,
            packing,
            entries: Vec::new(),
            globals: Globals::default(),
            positions: HashMap::new(),
            read_version: None,
        })
    }

    /// An empty index keeping descriptor components in `bits` bits (8, 4, 2 or 1) and the
    /// default number of keypoints.
    pub fn with_descriptor_bits(bits: u8) -> Result<Self> {
        Self::with_packing(Packing { descriptor_bits: bits, ..Packing::DEFAULT })
    }

    pub fn packing(&self) -> Packing {
        self.packing
    }

    pub fn descriptor_bits(&self) -> u8 {
        self.packing.descriptor_bits
    }

    /// The format version of the file this index was read from (`None`: made here); older
    /// than [`file::FORMAT_VERSION`] means it was converted as it was read.
    pub fn read_version(&self) -> Option<u32> {
        self.read_version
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
        let entry = Entry { id: id.to_string(), stamp, record: packed::pack(features, &self.packing) };
        self.settings.get_or_insert(settings);
        if self.globals.is_empty() {
            self.globals = Globals::new(features.global.len());
        }
        match self.position(id) {
            Some(i) => {
                self.globals.set(i, &features.global);
                self.entries[i] = entry;
            }
            None => {
                self.globals.push(&features.global);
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

    /// Gives photo `from` the id `to`, unless `to` is taken; returns whether it did.
    pub fn rename(&mut self, from: &str, to: &str) -> bool {
        if self.positions.contains_key(to) {
            return false;
        }
        let Some(i) = self.positions.remove(from) else { return false };
        self.entries[i].id = to.to_string();
        self.positions.insert(to.to_string(), i);
        true
    }

    pub fn remove(&mut self, id: &str) -> bool {
        let Some(i) = self.position(id) else { return false };
        self.entries.remove(i);
        self.globals.remove(i);
        self.positions.remove(id);
        for (k, e) in self.entries.iter().enumerate().skip(i) {
            self.positions.insert(e.id.clone(), k);
        }
        true
    }

    /// The `k` photos whose global descriptors are most similar to `global` (exact cosine
    /// over the stored 8-bit descriptors, [`globals`]), best first.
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
        let scored = self.globals.top(global, k);
        Ok(scored
            .into_iter()
            .map(|(score, i)| Hit { id: self.entries[i].id.clone(), score, inliers: None, same_place: None })
            .collect())
    }

    /// The sparse features of a photo as stored, back in f32 (descriptors of unit length).
    pub fn features(&self, id: &str) -> Option<SparseFeatures> {
        let i = self.position(id)?;
        let dim = self.settings.as_ref().map_or(0, |s| s.descriptor_dim);
        let global = self.globals.row(i);
        // Records are checked as they are added or read: unpacking them again cannot fail.
        packed::unpack(&self.entries[i].record, dim, &self.packing, global).ok()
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
}
