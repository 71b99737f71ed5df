//! A photo collection searched by the global descriptor and re-ranked by verified local
//! matches (the paper's protocol 2). One code path for native and wasm.
//!
//! Per photo the index keeps an id, a stamp (what the CLI uses to skip unchanged files), the
//! global descriptor and its sparse features packed for re-ranking ([`packed`]): the strongest
//! keypoints, positions in 16 bits, scores in f16, descriptors in a few bits a component.
//! [`file`] is its versioned binary form, which a page can also read over HTTP; [`store`]
//! keeps one natively, each photo's record written on its own. A photo's record may be held
//! in memory or kept elsewhere (the store, a server): search needs only the global
//! descriptors, re-ranking the records of its first hits ([`Shortlist::wanted`]).

pub mod file;
pub mod globals;
pub mod packed;
#[cfg(feature = "native")]
pub mod store;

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
    record: Stored,
}

enum Stored {
    Held(Vec<u8>),
    Elsewhere(RecordRef),
}

/// Where a record kept out of memory is, and what it must be: `offset` into a file's records
/// (0 in a store, which finds it by id), its length and [`file::record_hash`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RecordRef {
    pub offset: u64,
    pub len: u32,
    pub hash: u32,
}

impl Entry {
    fn reference(&self, offset: u64) -> RecordRef {
        match &self.record {
            Stored::Held(r) => RecordRef { offset, len: r.len() as u32, hash: file::record_hash(r) },
            Stored::Elsewhere(r) => *r,
        }
    }
}

/// Bytes of an [`Index::row`] before its global descriptor.
const ROW_HEAD: usize = 16;

/// [`Index::header`]: what a collection of rows needs to be read back.
#[derive(Serialize, Deserialize)]
struct Header {
    settings: Option<IndexSettings>,
    packing: Packing,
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
    candidates: Vec<Candidate>,
    top: usize,
    /// How the wanted records are unpacked: descriptor dimension and packing.
    unpacking: (usize, Packing),
}

enum Candidate {
    Ready(SparseFeatures),
    /// A record that could not be had or was damaged: the hit keeps its global rank.
    Skipped,
    /// A record still to be fetched, and the photo's global descriptor to unpack it with.
    Wanted(RecordRef, Vec<f32>),
}

impl Shortlist {
    /// `hits` of a global search, best first, and the sparse features of the first of them,
    /// to be re-ranked; `top` hits are kept.
    pub fn new(hits: Vec<Hit>, candidates: Vec<SparseFeatures>, top: usize) -> Self {
        let candidates = candidates.into_iter().map(Candidate::Ready).collect();
        Shortlist { hits, candidates, top, unpacking: (0, Packing::DEFAULT) }
    }

    /// The hits to re-rank whose records are kept elsewhere: their ids and where the records are.
    pub fn wanted(&self) -> Vec<(String, RecordRef)> {
        let wanted = self.hits.iter().zip(&self.candidates);
        wanted
            .filter_map(|(h, c)| if let Candidate::Wanted(r, _) = c { Some((h.id.clone(), *r)) } else { None })
            .collect()
    }

    /// Leaves hit `id` out of the re-ranking (its record could not be had), in its global rank.
    pub fn skip(&mut self, id: &str) {
        if let Some(k) = self.hits.iter().take(self.candidates.len()).position(|h| h.id == id) {
            self.candidates[k] = Candidate::Skipped;
        }
    }

    /// Gives the record of hit `id` that [`Shortlist::wanted`] asked for, refused unless it is
    /// the record the index knows (length and hash) and unpacks.
    pub fn supply(&mut self, id: &str, record: &[u8]) -> Result<()> {
        let k = self.hits.iter().take(self.candidates.len()).position(|h| h.id == id);
        let Some(slot) = k.map(|k| &mut self.candidates[k]) else {
            return Err(Error::InvalidArgument(format!("{id:?} is not a hit waiting to be re-ranked")));
        };
        let Candidate::Wanted(reference, global) = slot else { return Ok(()) };
        let damaged = |what: String| Error::Damaged(format!("index: photo {id:?}: {what}"));
        if record.len() != reference.len as usize || file::record_hash(record) != reference.hash {
            return Err(damaged(format!(
                "its record ({} bytes) is not the one the index knows ({} bytes of another hash): damaged, or the \
                 wrong bytes",
                record.len(),
                reference.len
            )));
        }
        let (dim, packing) = self.unpacking;
        let features =
            packed::unpack(record, dim, &packing, std::mem::take(global)).map_err(|e| damaged(e.to_string()))?;
        *slot = Candidate::Ready(features);
        Ok(())
    }

    /// The hits to re-rank and their features, best first, for a caller that verifies them
    /// itself (a camera session, by a homography); those skipped are left out.
    pub fn into_candidates(self) -> Vec<(Hit, SparseFeatures)> {
        let ready = self.hits.into_iter().zip(self.candidates);
        ready.filter_map(|(h, c)| if let Candidate::Ready(f) = c { Some((h, f)) } else { None }).collect()
    }

    /// Matches the query with each candidate (mutual nearest neighbours, RANSAC fundamental
    /// matrix, no refinement) and orders them by [`reranked_order`]; the rest follow in global
    /// order. Each re-ranked hit carries its inliers and the same-place verdict.
    pub async fn rerank(self, model: &Ur2kid, query: &SparseFeatures) -> Result<Vec<Hit>> {
        let Shortlist { hits, candidates, top, .. } = self;
        let (mut ready, mut rest) = (Vec::with_capacity(candidates.len()), Vec::new());
        let mut hits = hits.into_iter();
        for c in candidates {
            let hit = hits.next().expect("a hit per candidate");
            match c {
                Candidate::Ready(f) => ready.push((hit, f)),
                Candidate::Skipped => rest.push(hit),
                Candidate::Wanted(..) => {
                    return Err(Error::InvalidArgument(format!(
                        "re-ranking: the record of {:?} was not given",
                        hit.id
                    )));
                }
            }
        }
        let config =
            Config { refine: false, guided: false, model: GeometryModel::Fundamental, ..model.config().clone() };
        let q = Features::from(query.clone());
        let mut reranked = Vec::with_capacity(ready.len());
        for (mut hit, candidate) in ready {
            let r = model.match_with(&q, &Features::from(candidate), &config).await?;
            hit.inliers = Some(r.num_inliers);
            hit.same_place = Some(r.same_place);
            reranked.push(hit);
        }
        reranked.sort_by(reranked_order);
        // Re-ranked first, then the skipped and the rest in global order.
        let mut hits: Vec<Hit> = reranked.into_iter().chain(rest).chain(hits).collect();
        hits.truncate(top);
        Ok(hits)
    }
}

/// How re-ranked hits are ordered: by verified inliers, ties by the global score. (The
/// same-place rule's `score + w ln(1 + inliers)` ranked worse once the global descriptor was
/// whitened: UKBench-56 0.974 against 0.995, docs/benchmarks.md.)
pub fn reranked_order(a: &Hit, b: &Hit) -> std::cmp::Ordering {
    b.inliers.cmp(&a.inliers).then(b.score.total_cmp(&a.score))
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
        let record = self.pack_checked(id, features, extraction, features_id)?;
        self.put(id, stamp, &features.global, Stored::Held(record));
        Ok(())
    }

    /// [`Index::add`], the record kept elsewhere: returned, for the caller to store.
    pub fn add_elsewhere(
        &mut self,
        id: &str,
        features: &SparseFeatures,
        stamp: u64,
        extraction: &Config,
        features_id: &str,
    ) -> Result<Vec<u8>> {
        let record = self.pack_checked(id, features, extraction, features_id)?;
        let reference = RecordRef { offset: 0, len: record.len() as u32, hash: file::record_hash(&record) };
        self.put(id, stamp, &features.global, Stored::Elsewhere(reference));
        Ok(record)
    }

    /// The record of `features` once they are checked against the index (taking its
    /// settings when it has none yet).
    fn pack_checked(
        &mut self,
        id: &str,
        f: &SparseFeatures,
        extraction: &Config,
        features_id: &str,
    ) -> Result<Vec<u8>> {
        let settings = IndexSettings {
            descriptor_dim: f.descriptor_dim,
            global_dim: f.global.len(),
            extraction: extraction.summary(),
            features: features_id.to_string(),
        };
        f.check().map_err(|e| Error::InvalidArgument(format!("{id:?}: {e}")))?;
        self.check(&settings)?;
        self.settings.get_or_insert(settings);
        if self.globals.is_empty() {
            self.globals = Globals::new(f.global.len());
        }
        Ok(packed::pack(f, &self.packing))
    }

    fn put(&mut self, id: &str, stamp: u64, global: &[f32], record: Stored) {
        let entry = Entry { id: id.to_string(), stamp, record };
        match self.position(id) {
            Some(i) => {
                self.globals.set(i, global);
                self.entries[i] = entry;
            }
            None => {
                self.globals.push(global);
                self.positions.insert(entry.id.clone(), self.entries.len());
                self.entries.push(entry);
            }
        }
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

    /// The sparse features of a photo as stored, back in f32 (descriptors of unit length);
    /// `None` for a photo not in the index or whose record is kept elsewhere.
    pub fn features(&self, id: &str) -> Option<SparseFeatures> {
        let i = self.position(id)?;
        let Stored::Held(record) = &self.entries[i].record else { return None };
        // Records are checked as they are added or read: unpacking them again cannot fail.
        packed::unpack(record, self.descriptor_dim(), &self.packing, self.globals.row(i)).ok()
    }

    /// The sparse features of a photo whose record is kept elsewhere, from that record
    /// (refused unless it is the one the index knows: length and hash).
    pub fn features_from(&self, id: &str, record: &[u8]) -> Result<SparseFeatures> {
        let i = self.position(id).ok_or_else(|| Error::InvalidArgument(format!("{id:?} is not in the index")))?;
        let r = self.entries[i].reference(0);
        if record.len() != r.len as usize || file::record_hash(record) != r.hash {
            return Err(Error::Damaged(format!("index: photo {id:?}: its record is not the one the index knows")));
        }
        packed::unpack(record, self.descriptor_dim(), &self.packing, self.globals.row(i))
            .map_err(|e| Error::Damaged(format!("index: photo {id:?}: {e}")))
    }

    /// A photo's row, what a store keeps of it beside its record: its stamp, its record's
    /// length and hash (u64, u32, u32), its global descriptor in 8 bits.
    pub fn row(&self, id: &str) -> Option<Vec<u8>> {
        let i = self.position(id)?;
        let e = &self.entries[i];
        let r = e.reference(0);
        let mut row = Vec::with_capacity(ROW_HEAD + self.globals.dim());
        row.extend_from_slice(&e.stamp.to_le_bytes());
        row.extend_from_slice(&r.len.to_le_bytes());
        row.extend_from_slice(&r.hash.to_le_bytes());
        row.extend_from_slice(self.globals.row_bytes(i));
        Some(row)
    }

    /// Puts a photo back from its [`Index::row`], its record kept elsewhere (replacing one of
    /// the same id); the index must know its settings ([`Index::from_header`]).
    pub fn restore(&mut self, id: &str, row: &[u8]) -> Result<()> {
        let g = self.global_dim();
        let damaged = |what: String| Error::Damaged(format!("index: photo {id:?}: {what}"));
        if self.settings.is_none() {
            return Err(damaged("restored into an index without settings".into()));
        }
        if row.len() != ROW_HEAD + g {
            return Err(damaged(format!("a row of {} bytes, not {}", row.len(), ROW_HEAD + g)));
        }
        let u32_at = |k: usize| u32::from_le_bytes(row[k..k + 4].try_into().expect("4 bytes"));
        let stamp = u64::from_le_bytes(row[0..8].try_into().expect("8 bytes"));
        let reference = RecordRef { offset: 0, len: u32_at(8), hash: u32_at(12) };
        let global = packed::unpack_global(&row[ROW_HEAD..], g, 8);
        self.put(id, stamp, &global, Stored::Elsewhere(reference));
        Ok(())
    }

    /// What the index is, as JSON: its settings (none while empty) and packing.
    pub fn header(&self) -> Vec<u8> {
        let header = Header { settings: self.settings.clone(), packing: self.packing };
        serde_json::to_vec(&header).expect("plain header")
    }

    /// An empty index of a [`Index::header`], for [`Index::restore`].
    pub fn from_header(bytes: &[u8]) -> Result<Self> {
        let header: Header = serde_json::from_slice(bytes).map_err(|e| Error::Damaged(format!("index header: {e}")))?;
        header.packing.check().map_err(|e| Error::Damaged(format!("index header: {e}")))?;
        let mut index = Index::with_packing(header.packing)?;
        if let Some(s) = &header.settings {
            if !(1..=SparseFeatures::MAX_DIM).contains(&s.global_dim)
                || !(1..=SparseFeatures::MAX_DIM).contains(&s.descriptor_dim)
            {
                return Err(Error::Damaged(format!(
                    "index header: {}-d global and {}-d local descriptors",
                    s.global_dim, s.descriptor_dim
                )));
            }
            index.globals = Globals::new(s.global_dim);
        }
        index.settings = header.settings;
        Ok(index)
    }

    fn descriptor_dim(&self) -> usize {
        self.settings.as_ref().map_or(0, |s| s.descriptor_dim)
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
    /// the matching does not hold the index (JavaScript may add to it meanwhile); records
    /// kept elsewhere are left for the caller to [`Shortlist::supply`].
    pub fn shortlist(&self, global: &[f32], top: usize, rerank: usize) -> Result<Shortlist> {
        let hits = self.search(global, top.max(rerank))?;
        let candidates = hits[..rerank.min(hits.len())]
            .iter()
            .map(|h| {
                let i = self.position(&h.id).expect("a hit is in the index");
                match &self.entries[i].record {
                    Stored::Held(_) => Candidate::Ready(self.features(&h.id).expect("a held record")),
                    Stored::Elsewhere(r) => Candidate::Wanted(*r, self.globals.row(i)),
                }
            })
            .collect();
        Ok(Shortlist { hits, candidates, top, unpacking: (self.descriptor_dim(), self.packing) })
    }
}
