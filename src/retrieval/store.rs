//! An index kept natively in an embedded database (redb: pure Rust, ACID, copy-on-write pages
//! with checksummed commits, so a crash or `kill -9` leaves the last committed state; why
//! this one: docs/collections.md). Photos are added, replaced and removed each in a
//! transaction of their own, without rewriting the rest; opening reads the ids, stamps and
//! 8-bit global descriptors alone, and a search reads the records of the hits it re-ranks.
//!
//! Tables, keyed by photo id: `photos` (stamp u64, record length u32, record hash u32, the
//! global descriptor's row, [`super::globals`]) and `records` ([`super::packed`]); `meta`
//! holds the store's version, the index's settings and packing.

use std::path::{Path, PathBuf};

use redb::{Database, ReadableDatabase, ReadableTable, ReadableTableMetadata, TableDefinition};
use serde::Deserialize;

use super::packed::Packing;
use super::{Hit, Index, Shortlist, Stored};
use crate::config::Config;
use crate::error::{Error, Result};
use crate::pipeline::Ur2kid;
use crate::types::SparseFeatures;

/// Bumped whenever the tables change meaning.
pub const STORE_VERSION: u32 = 1;
const META: TableDefinition<&str, &[u8]> = TableDefinition::new("meta");
const PHOTOS: TableDefinition<&str, &[u8]> = TableDefinition::new("photos");
const RECORDS: TableDefinition<&str, &[u8]> = TableDefinition::new("records");
/// redb's page cache: records are read once per search, so a small one bounds memory.
const CACHE_BYTES: usize = 32 << 20;
/// The first bytes of a redb file.
const REDB_MAGIC: &[u8] = b"redb\x1a\x0a\xa9\x0d\x0a";

/// The `meta` row: [`Index::header`]'s fields and the store's version.
#[derive(Deserialize)]
struct Meta {
    version: u32,
}

pub struct Store {
    db: Database,
    index: Index,
    path: PathBuf,
}

/// Whether the file at `path` is a store (else an index file or something else).
pub fn is_store(path: &Path) -> bool {
    use std::io::Read;
    let mut start = [0u8; 9];
    std::fs::File::open(path).and_then(|mut f| f.read_exact(&mut start)).is_ok() && start == REDB_MAGIC
}

impl Store {
    /// A new, empty store at `path` (which must not exist), packing features with `packing`.
    pub fn create(path: &Path, packing: Packing) -> Result<Store> {
        packing.check()?;
        if path.exists() {
            return Err(Error::InvalidArgument(format!("{}: already exists", path.display())));
        }
        let db = builder().create(path).map_err(|e| written(path, e))?;
        let mut store = Store { db, index: Index::with_packing(packing)?, path: path.to_path_buf() };
        store.commit_changes(|tx, index| {
            tx.open_table(PHOTOS)?;
            tx.open_table(RECORDS)?;
            write_meta(tx, index)
        })?;
        Ok(store)
    }

    /// A new store at `path` of the photos of `index` (read from a file: their records held),
    /// in one transaction.
    pub fn from_index(path: &Path, index: &Index) -> Result<Store> {
        let mut store = Store::create(path, index.packing())?;
        store.commit_changes(|tx, own| {
            let (mut rows, mut records) = (tx.open_table(PHOTOS)?, tx.open_table(RECORDS)?);
            for e in &index.entries {
                let Stored::Held(record) = &e.record else {
                    return Err(Failed::Ours(Error::InvalidArgument(format!(
                        "photo {:?}: its record is elsewhere",
                        e.id
                    ))));
                };
                rows.insert(e.id.as_str(), &index.row(&e.id).expect("an entry")[..])?;
                records.insert(e.id.as_str(), &record[..])?;
            }
            drop((rows, records));
            *own = Index::with_packing(index.packing()).map_err(Failed::Ours)?;
            own.settings = index.settings.clone();
            write_meta(tx, own)
        })?;
        store.index = load(&store.db).map_err(|e| e.in_file(path))?;
        Ok(store)
    }

    /// The store at `path`: its settings, ids, stamps and global descriptors in memory, its
    /// records left on disk.
    pub fn open(path: &Path) -> Result<Store> {
        if !is_store(path) {
            std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
            return Err(Error::Damaged(format!("{}: not a ur2kid store", path.display())));
        }
        guarded(path, || {
            let db = builder().open(path).map_err(|e| read_error(path, e))?;
            let index = load(&db).map_err(|e| e.in_file(path))?;
            Ok(Store { db, index, path: path.to_path_buf() })
        })
    }

    /// The index of the store's photos (records kept in the store).
    pub fn index(&self) -> &Index {
        &self.index
    }

    /// Adds photos (id, features, stamp), replacing those of the same ids, in one
    /// transaction: all of them or, on an error, none.
    pub fn add(
        &mut self,
        photos: &[(&str, &SparseFeatures, u64)],
        extraction: &Config,
        features_id: &str,
    ) -> Result<()> {
        self.commit_changes(|tx, index| {
            let (mut rows, mut records) = (tx.open_table(PHOTOS)?, tx.open_table(RECORDS)?);
            for &(id, f, stamp) in photos {
                let record = index.add_elsewhere(id, f, stamp, extraction, features_id).map_err(Failed::Ours)?;
                rows.insert(id, &index.row(id).expect("just added")[..])?;
                records.insert(id, &record[..])?;
            }
            drop((rows, records));
            write_meta(tx, index)
        })
    }

    /// Removes photos; returns how many were there.
    pub fn remove(&mut self, ids: &[&str]) -> Result<usize> {
        let mut removed = 0;
        self.commit_changes(|tx, index| {
            let (mut rows, mut records) = (tx.open_table(PHOTOS)?, tx.open_table(RECORDS)?);
            for id in ids {
                if index.remove(id) {
                    rows.remove(id)?;
                    records.remove(id)?;
                    removed += 1;
                }
            }
            Ok(())
        })?;
        Ok(removed)
    }

    /// Gives photo `from` the id `to`, unless `to` is taken; returns whether it did.
    pub fn rename(&mut self, from: &str, to: &str) -> Result<bool> {
        let mut renamed = false;
        self.commit_changes(|tx, index| {
            if !index.rename(from, to) {
                return Ok(());
            }
            for table in [PHOTOS, RECORDS] {
                let mut t = tx.open_table(table)?;
                let value = t.remove(from)?.map(|v| v.value().to_vec());
                if let Some(v) = value {
                    t.insert(to, &v[..])?;
                }
            }
            renamed = true;
            Ok(())
        })?;
        Ok(renamed)
    }

    /// Removes every photo, keeping the packing (features of another extraction are indexed
    /// afresh).
    pub fn clear(&mut self) -> Result<()> {
        let packing = self.index.packing();
        self.commit_changes(|tx, index| {
            tx.delete_table(PHOTOS)?;
            tx.delete_table(RECORDS)?;
            tx.open_table(PHOTOS)?;
            tx.open_table(RECORDS)?;
            *index = Index::with_packing(packing).map_err(Failed::Ours)?;
            write_meta(tx, index)
        })
    }

    /// Gives the file's free pages back (redb leaves them after commits), as far as that is
    /// cheap; returns whether it shrank.
    pub fn compact(&mut self) -> Result<bool> {
        self.db.compact(redb::CompactionMode::Balanced).map_err(|e| written(&self.path, e))
    }

    /// A photo's record, checked against the length and hash kept beside it.
    pub fn record(&self, id: &str) -> Result<Vec<u8>> {
        let read = || -> std::result::Result<Option<Vec<u8>>, redb::Error> {
            let tx = self.db.begin_read()?;
            Ok(tx.open_table(RECORDS)?.get(id)?.map(|v| v.value().to_vec()))
        };
        let record = guarded(&self.path, || read().map_err(|e| read_error(&self.path, e)))?;
        let record =
            record.ok_or_else(|| Error::Damaged(format!("{}: photo {id:?} has no record", self.path.display())))?;
        Ok(record)
    }

    /// [`Index::shortlist`] with the records of the hits to re-rank read from the store; a
    /// record that cannot be read or is damaged leaves its hit out of the re-ranking, and
    /// its error is returned beside.
    pub fn shortlist(&self, global: &[f32], top: usize, rerank: usize) -> Result<(Shortlist, Vec<Error>)> {
        let mut shortlist = self.index.shortlist(global, top, rerank)?;
        let mut skipped = Vec::new();
        for (id, _) in shortlist.wanted() {
            if let Err(e) = self.record(&id).and_then(|record| shortlist.supply(&id, &record)) {
                shortlist.skip(&id);
                skipped.push(e.in_file(&self.path));
            }
        }
        Ok((shortlist, skipped))
    }

    /// [`Index::search_and_rerank`] over the store, and the errors of hits whose records
    /// could not be had (left in their global rank).
    pub async fn search_and_rerank(
        &self,
        model: &Ur2kid,
        query: &SparseFeatures,
        top: usize,
        rerank: usize,
    ) -> Result<(Vec<Hit>, Vec<Error>)> {
        self.index.expect_features(&model.features_id(model.config()))?;
        let (shortlist, skipped) = self.shortlist(&query.global, top, rerank)?;
        Ok((shortlist.rerank(model, query).await?, skipped))
    }

    /// Writes the store as an index file ([`super::file`]), record after record: the form a
    /// page opens over HTTP.
    pub fn export<W: std::io::Write>(&self, out: &mut W, path: &Path) -> Result<()> {
        self.index.write_to(out, |id| self.record(id)).map_err(|e| match e {
            super::file::WriteError::Io(e) => Error::write(path, e),
            super::file::WriteError::Record(e) => e,
        })
    }

    /// Runs `change` on the index and a write transaction and commits both, or neither: on an
    /// error the index is read back from the store as it was.
    fn commit_changes<F>(&mut self, change: F) -> Result<()>
    where
        F: FnOnce(&redb::WriteTransaction, &mut Index) -> std::result::Result<(), Failed>,
    {
        let (index, path) = (&mut self.index, &self.path);
        let done = guarded(path, || {
            let tx = self.db.begin_write().map_err(|e| written(path, e))?;
            Ok(change(&tx, index).and_then(|()| tx.commit().map_err(|e| Failed::Redb(e.into()))))
        });
        let done = done.map_err(Failed::Ours).and_then(|done| done);
        if let Err(e) = done {
            self.index = load(&self.db).map_err(|e| e.in_file(&self.path))?;
            return Err(match e {
                Failed::Ours(e) => e,
                Failed::Redb(e) => written(&self.path, e),
            });
        }
        Ok(())
    }
}

/// What a change in a transaction failed on.
enum Failed {
    Ours(Error),
    Redb(redb::Error),
}

impl<E: Into<redb::Error>> From<E> for Failed {
    fn from(e: E) -> Self {
        Failed::Redb(e.into())
    }
}

/// `f`, a panic in it (redb's, on pages it finds damaged) made an error.
fn guarded<T>(path: &Path, f: impl FnOnce() -> Result<T>) -> Result<T> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).unwrap_or_else(|panic| {
        let what = panic
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| panic.downcast_ref::<&str>().copied())
            .unwrap_or("a page it cannot read");
        Err(Error::Damaged(format!("{}: the store is damaged ({what}): index the photos again", path.display())))
    })
}

fn builder() -> redb::Builder {
    let mut b = Database::builder();
    b.set_cache_size(CACHE_BYTES);
    b
}

fn write_meta(tx: &redb::WriteTransaction, index: &Index) -> std::result::Result<(), Failed> {
    let mut meta: serde_json::Value = serde_json::from_slice(&index.header()).expect("the index's own header");
    meta["version"] = STORE_VERSION.into();
    let meta = serde_json::to_vec(&meta).expect("plain meta");
    tx.open_table(META)?.insert("meta", &meta[..])?;
    Ok(())
}

/// The index of a store's meta and photo rows.
fn load(db: &Database) -> Result<Index> {
    let damaged = |what: String| Error::Damaged(format!("the store: {what}"));
    let redb = |e: redb::Error| damaged(e.to_string());
    let tx = db.begin_read().map_err(|e| redb(e.into()))?;
    let meta = tx.open_table(META).map_err(|e| match e {
        redb::TableError::TableDoesNotExist(_) => damaged("not a ur2kid store (no meta table)".into()),
        e => redb(e.into()),
    })?;
    let meta = meta.get("meta").map_err(|e| redb(e.into()))?.ok_or_else(|| damaged("no meta".into()))?;
    let version: Meta = serde_json::from_slice(meta.value()).map_err(|e| damaged(format!("meta: {e}")))?;
    if version.version != STORE_VERSION {
        return Err(damaged(format!(
            "store version {}; this build reads version {STORE_VERSION} (index the photos again)",
            version.version
        )));
    }
    let mut index = Index::from_header(meta.value()).map_err(|e| damaged(e.to_string()))?;
    let photos = tx.open_table(PHOTOS).map_err(|e| redb(e.into()))?;
    let n = photos.len().map_err(|e| redb(e.into()))?;
    index.entries.reserve(n as usize);
    for row in photos.iter().map_err(|e| redb(e.into()))? {
        let (id, row) = row.map_err(|e| redb(e.into()))?;
        let id = id.value();
        if index.stamp(id).is_some() {
            return Err(damaged(format!("photo {id:?} twice")));
        }
        index.restore(id, row.value())?;
    }
    // An emptied store takes features of any extraction again.
    if n == 0 {
        index.settings = None;
    }
    Ok(index)
}

fn read_error(path: &Path, e: impl Into<redb::Error>) -> Error {
    match e.into() {
        redb::Error::DatabaseAlreadyOpen => {
            Error::InvalidArgument(format!("{}: open in another ur2kid (wait for it to finish)", path.display()))
        }
        redb::Error::Io(e) => Error::io(path, e),
        e => Error::Damaged(format!("{}: the store: {e}", path.display())),
    }
}

fn written(path: &Path, e: impl Into<redb::Error>) -> Error {
    match e.into() {
        redb::Error::Io(e) => Error::write(path, e),
        e => read_error(path, e),
    }
}
