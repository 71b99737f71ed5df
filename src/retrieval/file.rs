//! The index's versioned binary form (little endian):
//!
//! | part | bytes |
//! |---|---|
//! | magic `UR2KIDIX`, format version (u32), header length (u32) | 16 |
//! | header (JSON: settings, packing, photo count, ids' length) | header length |
//! | per photo: id length (u32), id (UTF-8), stamp (u64) | `ids_bytes` |
//! | global descriptors, 8 bits a component ([`super::globals`]), contiguous | photos x global dim |
//! | per photo: its record's offset in the records (u64), length (u32), FNV-1a (u32) | photos x 16 |
//! | records ([`packed::pack`]) | the rest |
//!
//! A reader that has the first parts (one request for a page over HTTP) can search, and needs
//! a photo's record only to re-rank it; the hash tells a wrong or damaged record.
//! Version 2 files (the whole features per photo, descriptors at 8 or 4 bits) are read and
//! converted; version 1 is refused.

use half::f16;
use serde::{Deserialize, Serialize};

use super::globals::Globals;
use super::packed::{self, Packing};
use super::{Entry, Index, IndexSettings, RecordRef, Stored};
use crate::error::{Error, Result};
use crate::types::SparseFeatures;

const MAGIC: &[u8; 8] = b"UR2KIDIX";
/// Bumped whenever the layout changes, so an older file is converted or refused by name, not
/// misread. Version 1 kept descriptors in f16 and scores in f32; version 2 every keypoint, in
/// f32, with 8- or 4-bit descriptors.
pub const FORMAT_VERSION: u32 = 3;
/// Bytes of a record's entry in the table: offset, length, hash.
pub const TABLE_ENTRY: usize = 16;

/// What a file says of itself before its photos.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Header {
    pub settings: IndexSettings,
    pub packing: Packing,
    pub photos: usize,
    /// Bytes of the ids' part, so that a reader knows where the global descriptors start.
    pub ids_bytes: usize,
}

/// A record's hash, as the table keeps it.
pub fn record_hash(record: &[u8]) -> u32 {
    let h = crate::weights::fnv1a_extend(crate::weights::FNV1A_START, record);
    (h ^ (h >> 32)) as u32
}

impl Index {
    /// The file, for photos whose records are all held (not one opened from a server).
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        let elsewhere = |id: &str| {
            Err(Error::InvalidArgument(format!("photo {id:?}: its features are kept elsewhere (a server, or the app)")))
        };
        self.write_to(&mut out, elsewhere).map_err(|e| e.into_inner())?;
        Ok(out)
    }

    /// Writes the file to `out` record after record; `elsewhere` gives the records the index
    /// does not hold (a store's), by id.
    pub fn write_to<W: std::io::Write>(
        &self,
        out: &mut W,
        mut elsewhere: impl FnMut(&str) -> Result<Vec<u8>>,
    ) -> std::result::Result<(), WriteError> {
        let settings = self.settings.clone().unwrap_or(IndexSettings {
            descriptor_dim: 0,
            global_dim: 0,
            extraction: String::new(),
            features: String::new(),
        });
        let mut ids = Vec::new();
        for e in &self.entries {
            ids.extend_from_slice(&(e.id.len() as u32).to_le_bytes());
            ids.extend_from_slice(e.id.as_bytes());
            ids.extend_from_slice(&e.stamp.to_le_bytes());
        }
        let header = Header { settings, packing: self.packing, photos: self.len(), ids_bytes: ids.len() };
        let header = serde_json::to_vec(&header).expect("plain header");
        let mut prefix = Vec::with_capacity(16 + header.len() + ids.len() + (self.globals.dim() + 16) * self.len());
        prefix.extend_from_slice(MAGIC);
        prefix.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        prefix.extend_from_slice(&(header.len() as u32).to_le_bytes());
        prefix.extend_from_slice(&header);
        prefix.extend_from_slice(&ids);
        prefix.extend(self.globals.as_bytes());
        let mut offset = 0u64;
        for e in &self.entries {
            let r = e.reference(offset);
            prefix.extend_from_slice(&offset.to_le_bytes());
            prefix.extend_from_slice(&r.len.to_le_bytes());
            prefix.extend_from_slice(&r.hash.to_le_bytes());
            offset += r.len as u64;
        }
        out.write_all(&prefix).map_err(WriteError::Io)?;
        for e in &self.entries {
            match &e.record {
                Stored::Held(r) => out.write_all(r).map_err(WriteError::Io)?,
                Stored::Elsewhere(reference) => {
                    let r = elsewhere(&e.id).map_err(WriteError::Record)?;
                    if r.len() != reference.len as usize || record_hash(&r) != reference.hash {
                        let what = format!("photo {:?}: its record does not match its hash (damaged)", e.id);
                        return Err(WriteError::Record(Error::Damaged(what)));
                    }
                    out.write_all(&r).map_err(WriteError::Io)?;
                }
            }
        }
        Ok(())
    }

    /// Reads a file of this format version, or converts one of version 2 (with the default
    /// packing for its descriptor bits; [`Index::read_version`] then says 2).
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let (version, header, mut r) = open(bytes)?;
        if version == 2 {
            return read_version_2(header, &mut r);
        }
        let (mut index, ids, table) = read_prefix(header, &mut r)?;
        let d = index.descriptor_dim();
        let records = r.rest();
        for (k, (id, stamp)) in ids.into_iter().enumerate() {
            let record = table_record(records, &table[TABLE_ENTRY * k..TABLE_ENTRY * (k + 1)])
                .map_err(|e| Error::Damaged(format!("index: photo {id:?}: {e}")))?;
            packed::check_record(record, d, &index.packing)
                .map_err(|e| Error::Damaged(format!("index: photo {id:?}: {e}")))?;
            index.insert(Entry { id, stamp, record: Stored::Held(record.to_vec()) })?;
        }
        let end = table_end(table, table.len() / TABLE_ENTRY);
        if end != records.len() as u64 {
            return Err(Error::Damaged(format!("index: {} bytes after the last photo", records.len() as u64 - end)));
        }
        index.read_version = Some(version);
        Ok(index)
    }

    /// An index of the first parts of a file (up to its records, [`prefix_len`] bytes) whose
    /// records are kept where the file is, `records_len` bytes of them when known (a server's
    /// size of the file, less the prefix): search runs on it, and re-ranking asks for the
    /// records of its hits ([`super::Shortlist::wanted`]; offsets from the records' start).
    pub fn from_prefix(prefix: &[u8], records_len: Option<u64>) -> Result<Self> {
        let (version, header, mut r) = open(prefix)?;
        if version == 2 {
            return Err(Error::Damaged(format!(
                "index format version 2 is read whole, not by parts: convert it with `ur2kid index` (version {FORMAT_VERSION})"
            )));
        }
        let (mut index, ids, table) = read_prefix(header, &mut r)?;
        let n = ids.len();
        if let Some(len) = records_len.filter(|&len| table_end(table, n) > len) {
            return Err(Error::Damaged(format!("index: its records end past the file's {len} bytes (truncated)")));
        }
        for (k, (id, stamp)) in ids.into_iter().enumerate() {
            let e = &table[TABLE_ENTRY * k..];
            let reference = RecordRef {
                offset: u64::from_le_bytes(e[0..8].try_into().expect("8 bytes")),
                len: u32::from_le_bytes(e[8..12].try_into().expect("4 bytes")),
                hash: u32::from_le_bytes(e[12..16].try_into().expect("4 bytes")),
            };
            index.insert(Entry { id, stamp, record: Stored::Elsewhere(reference) })?;
        }
        index.read_version = Some(version);
        Ok(index)
    }

    /// Appends an entry read from a file, refusing an id seen before.
    pub(super) fn insert(&mut self, entry: Entry) -> Result<()> {
        if self.positions.insert(entry.id.clone(), self.entries.len()).is_some() {
            return Err(Error::Damaged(format!("index: photo {:?} twice", entry.id)));
        }
        self.entries.push(entry);
        Ok(())
    }
}

/// Writing a file failed on the way out, or a record kept elsewhere could not be had.
#[derive(Debug)]
pub enum WriteError {
    Io(std::io::Error),
    Record(Error),
}

impl WriteError {
    /// The record's error (writing to memory cannot fail otherwise).
    fn into_inner(self) -> Error {
        match self {
            WriteError::Record(e) => e,
            WriteError::Io(e) => Error::InvalidArgument(format!("writing an index: {e}")),
        }
    }
}

/// The bytes of a file before its records, from its first 16 bytes and header (`None`: the
/// header is longer than `start`, which needs to hold at least 16 + its length).
pub fn prefix_len(start: &[u8]) -> Result<Option<usize>> {
    if start.len() < 16 {
        return Ok(None);
    }
    let header_len = u32::from_le_bytes(start[12..16].try_into().expect("4 bytes")) as usize;
    if start.len() < 16 + header_len {
        return Ok(None);
    }
    let (version, header, _) = open(start)?;
    if version == 2 {
        return Err(Error::Damaged("index format version 2 is read whole, not by parts".into()));
    }
    let header: Header = serde_json::from_slice(header).map_err(|e| Error::Damaged(format!("index header: {e}")))?;
    let (g, n) = (header.settings.global_dim as u64, header.photos as u64);
    let len = 16 + header_len as u64 + header.ids_bytes as u64 + n.saturating_mul(g + TABLE_ENTRY as u64);
    usize::try_from(len).map(Some).map_err(|_| Error::Damaged(format!("index header: {len} bytes before its records")))
}

/// Photos' ids and stamps, in a file's order.
type Ids = Vec<(String, u64)>;

/// The settings, ids, global descriptors and record table of a version 3 file, `r` left at
/// its records.
fn read_prefix<'a>(header: &[u8], r: &mut Reader<'a>) -> Result<(Index, Ids, &'a [u8])> {
    let header: Header = serde_json::from_slice(header).map_err(|e| Error::Damaged(format!("index header: {e}")))?;
    header.packing.check().map_err(|e| Error::Damaged(format!("index header: {e}")))?;
    let mut index = Index::with_packing(header.packing)?;
    let (g, n) = (header.settings.global_dim, header.photos);
    if n > 0 && !(1..=SparseFeatures::MAX_DIM).contains(&g) {
        return Err(Error::Damaged(format!("index header: global descriptors of {g} components")));
    }
    if n > 0 && !(1..=SparseFeatures::MAX_DIM).contains(&header.settings.descriptor_dim) {
        return Err(Error::Damaged(format!(
            "index header: descriptors of {} components",
            header.settings.descriptor_dim
        )));
    }
    let ids = read_ids(&mut r.sub(header.ids_bytes)?, n)?;
    r.ensure(n.saturating_mul(g + TABLE_ENTRY))?;
    index.globals = Globals::from_bytes(g, r.take(g * n)?);
    let table = r.take(TABLE_ENTRY * n)?;
    index.settings = (n > 0).then_some(header.settings);
    Ok((index, ids, table))
}

/// The magic, the version (2 or this one) and the header's bytes, and a reader after them.
fn open(bytes: &[u8]) -> Result<(u32, &[u8], Reader<'_>)> {
    let mut r = Reader { bytes, at: 0 };
    if r.take(8).ok() != Some(&MAGIC[..]) {
        return Err(Error::Damaged("not a ur2kid index file".into()));
    }
    let version = r.u32()?;
    if version != FORMAT_VERSION && version != 2 {
        return Err(Error::Damaged(format!(
            "index format version {version}; this build reads versions 2 and {FORMAT_VERSION} (rebuild the index)"
        )));
    }
    let header_len = r.u32()? as usize;
    let header = r.take(header_len)?;
    Ok((version, header, r))
}

/// Ids and stamps of `n` photos.
fn read_ids(r: &mut Reader, n: usize) -> Result<Ids> {
    let mut ids = Vec::with_capacity(n.min(r.bytes.len() / 12));
    for _ in 0..n {
        let len = r.u32()? as usize;
        let id = String::from_utf8(r.take(len)?.to_vec())
            .map_err(|_| Error::Damaged("index: a photo id is not UTF-8".into()))?;
        ids.push((id, u64::from_le_bytes(r.take(8)?.try_into().expect("8 bytes"))));
    }
    if r.at != r.bytes.len() {
        return Err(Error::Damaged("index: the ids' part is longer than its photos".into()));
    }
    Ok(ids)
}

/// A record as the table's entry places it in `records`, checked against its hash.
pub fn table_record<'a>(records: &'a [u8], entry: &[u8]) -> std::result::Result<&'a [u8], String> {
    let offset = u64::from_le_bytes(entry[0..8].try_into().expect("8 bytes"));
    let len = u32::from_le_bytes(entry[8..12].try_into().expect("4 bytes")) as u64;
    let hash = u32::from_le_bytes(entry[12..16].try_into().expect("4 bytes"));
    let record = usize::try_from(offset + len)
        .ok()
        .and_then(|end| records.get(offset as usize..end))
        .ok_or_else(|| format!("its record ({len} bytes at {offset}) is past the end (the file is truncated)"))?;
    if record_hash(record) != hash {
        return Err("its record does not match its hash (damaged)".into());
    }
    Ok(record)
}

/// Where the last record of a table of `n` ends.
fn table_end(table: &[u8], n: usize) -> u64 {
    (0..n)
        .map(|k| {
            let e = &table[TABLE_ENTRY * k..];
            u64::from_le_bytes(e[0..8].try_into().expect("8 bytes"))
                .saturating_add(u32::from_le_bytes(e[8..12].try_into().expect("4 bytes")) as u64)
        })
        .max()
        .unwrap_or(0)
}

/// Version 2's header: the settings, the bits a descriptor component is kept in, the photos.
#[derive(Deserialize)]
struct HeaderV2 {
    settings: IndexSettings,
    descriptor_bits: u8,
    photos: usize,
}

/// A version 2 file (per photo: id, stamp, size, f32 keypoints, f16 scores, 8- or 4-bit
/// descriptors, f32 global descriptor), each photo's features packed anew.
fn read_version_2(header: &[u8], r: &mut Reader) -> Result<Index> {
    let header: HeaderV2 = serde_json::from_slice(header).map_err(|e| Error::Damaged(format!("index header: {e}")))?;
    let bits = header.descriptor_bits;
    if bits != 4 && bits != 8 {
        return Err(Error::Damaged(format!("index header: descriptor bits {bits}")));
    }
    let mut index = Index::with_descriptor_bits(bits)?;
    let (d, g) = (header.settings.descriptor_dim, header.settings.global_dim);
    let row = (d * bits as usize).div_ceil(8);
    for _ in 0..header.photos {
        let (id, stamp) = read_ids(&mut r.entry()?, 1)?.pop().expect("one id");
        let (width, height, n) = (r.u32()?, r.u32()?, r.u32()? as usize);
        // Sizes are checked against what is left before anything is allocated.
        r.ensure(n.saturating_mul(10 + row).saturating_add(4 * g))?;
        let keypoints = r.f32s(2 * n)?.chunks_exact(2).map(|p| [p[0], p[1]]).collect();
        let scores =
            r.take(2 * n)?.chunks_exact(2).map(|b| f16::from_bits(u16::from_le_bytes([b[0], b[1]])).to_f32()).collect();
        let descriptors = packed::dequantise_rows(r.take(n * row)?, d, bits);
        let global = r.f32s(g)?;
        let features = SparseFeatures { width, height, keypoints, scores, descriptors, descriptor_dim: d, global };
        features.check().map_err(|e| Error::Damaged(format!("index: photo {id:?}: {e}")))?;
        let record = packed::pack(&features, &index.packing);
        if index.globals.is_empty() {
            index.globals = Globals::new(g);
        }
        index.globals.push(&features.global);
        index.insert(Entry { id, stamp, record: Stored::Held(record) })?;
    }
    if r.at != r.bytes.len() {
        return Err(Error::Damaged(format!("index: {} bytes after the last photo", r.bytes.len() - r.at)));
    }
    index.settings = (header.photos > 0).then_some(header.settings);
    index.read_version = Some(2);
    Ok(index)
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

    /// A reader of the next `n` bytes alone.
    fn sub(&mut self, n: usize) -> Result<Reader<'a>> {
        Ok(Reader { bytes: self.take(n)?, at: 0 })
    }

    /// A reader of one version 2 id and stamp.
    fn entry(&mut self) -> Result<Reader<'a>> {
        let len = u32::from_le_bytes(
            self.bytes.get(self.at..self.at + 4).ok_or_else(|| self.short())?.try_into().expect("4 bytes"),
        );
        self.sub(4 + len as usize + 8)
    }

    fn short(&self) -> Error {
        Error::Damaged(format!("index file truncated: {} bytes", self.bytes.len()))
    }

    fn rest(&mut self) -> &'a [u8] {
        let out = &self.bytes[self.at..];
        self.at = self.bytes.len();
        out
    }

    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }

    fn f32s(&mut self, n: usize) -> Result<Vec<f32>> {
        Ok(self.take(4 * n)?.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
    }
}
