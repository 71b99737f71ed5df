//! An index file over HTTP: its first parts in one or two range requests, then a range per
//! record a search re-ranks. A server that ignores ranges sends the whole file, which is then
//! read as it is.

use std::cell::Cell;

use js_sys::{Function, Object, Promise, Reflect, Uint8Array};
use wasm_bindgen::JsCast;
use wasm_bindgen::prelude::*;
use wasm_bindgen_futures::JsFuture;

use super::convert::set;
use crate::retrieval::{self, RecordRef, Shortlist, file::prefix_len};
use crate::{Error, Result};

/// What the first request asks for: the header, the ids and the global descriptors of about
/// 200 photos come in it; more takes a second request.
const FIRST_BYTES: u64 = 64 << 10;

/// Where an index opened from a URL keeps its records.
pub(super) struct Remote {
    url: String,
    /// Where the records start in the file.
    records_at: u64,
    /// Bytes the responses carried, all told.
    pub(super) fetched: Cell<u64>,
}

/// The index at `url`, and where its records are (`None`: the server sent the whole file).
pub(super) async fn open(url: &str) -> Result<(retrieval::Index, Option<Remote>)> {
    let fetched = Cell::new(0);
    let first = get(url, Some((0, FIRST_BYTES)), &fetched).await?;
    if first.status == 200 {
        return Ok((retrieval::Index::from_bytes(&first.bytes).map_err(|e| in_url(e, url))?, None));
    }
    let mut prefix = first.bytes;
    // Fewer bytes than asked: the file ends there.
    let whole = (prefix.len() as u64) < FIRST_BYTES;
    let truncated = || in_url(Error::Damaged("index file truncated".into()), url);
    let needed = loop {
        let needed = match prefix_len(&prefix).map_err(|e| in_url(e, url))? {
            Some(n) if prefix.len() >= n => break n,
            Some(n) => n,
            None if prefix.len() < 16 => 16,
            None => 16 + u32::from_le_bytes(prefix[12..16].try_into().expect("4 bytes")) as usize,
        };
        if whole || first.total.is_some_and(|t| t < needed as u64) {
            return Err(truncated());
        }
        let more = get(url, Some((prefix.len() as u64, needed as u64)), &fetched).await?;
        if more.status != 206 || more.bytes.len() != needed - prefix.len() {
            return Err(truncated());
        }
        prefix.extend(more.bytes);
    };
    prefix.truncate(needed);
    let records_len = first.total.map(|t| t.saturating_sub(needed as u64));
    let index = retrieval::Index::from_prefix(&prefix, records_len).map_err(|e| in_url(e, url))?;
    Ok((index, Some(Remote { url: url.to_string(), records_at: needed as u64, fetched })))
}

impl Remote {
    /// Fetches the records `shortlist` wants, all requests at once, and gives them to it; a
    /// record that cannot be had or is not the one the index knows leaves its hit in its
    /// global rank, and is said on the console.
    pub(super) async fn supply(&self, shortlist: &mut Shortlist) -> Result<()> {
        let wanted = shortlist.wanted();
        let started: Vec<(String, RecordRef, Result<Promise>)> = wanted
            .into_iter()
            .map(|(id, r)| {
                let at = self.records_at + r.offset;
                (id, r, start(&self.url, Some((at, at + r.len as u64))))
            })
            .collect();
        for (id, _, request) in started {
            let got = match request {
                Ok(p) => finish(p, &self.url, &self.fetched).await,
                Err(e) => Err(e),
            };
            let supplied = got.and_then(|f| match f.status {
                206 => shortlist.supply(&id, &f.bytes),
                s => {
                    Err(Error::Damaged(format!("photo {id:?}: HTTP {s} for its range (a range request was expected)")))
                }
            });
            if let Err(e) = supplied {
                shortlist.skip(&id);
                web_sys::console::warn_1(&format!("ur2kid: {}: not re-ranked: {e}", self.url).into());
            }
        }
        Ok(())
    }
}

fn in_url(e: Error, url: &str) -> Error {
    Error::File { path: url.to_string(), source: Box::new(e) }
}

fn network(url: &str, what: String) -> Error {
    Error::Io { path: url.to_string(), source: std::io::Error::other(what) }
}

struct Fetched {
    status: u16,
    bytes: Vec<u8>,
    /// The file's size, where the server says it (`Content-Range`).
    total: Option<u64>,
}

async fn get(url: &str, range: Option<(u64, u64)>, fetched: &Cell<u64>) -> Result<Fetched> {
    finish(start(url, range)?, url, fetched).await
}

/// `fetch(url)`, of the bytes `range` (from, to: exclusive) where given; the request starts now.
fn start(url: &str, range: Option<(u64, u64)>) -> Result<Promise> {
    let global = js_sys::global();
    let fetch: Function = Reflect::get(&global, &"fetch".into())
        .ok()
        .and_then(|f| f.dyn_into().ok())
        .ok_or_else(|| network(url, "this context has no fetch()".into()))?;
    let init = Object::new();
    if let Some((from, to)) = range {
        let headers = Object::new();
        set(&headers, "Range", format!("bytes={from}-{}", to.saturating_sub(1)));
        set(&init, "headers", headers);
    }
    let promise = fetch.call2(&global, &url.into(), &init).map_err(|e| network(url, js_text(&e)))?;
    promise.dyn_into().map_err(|_| network(url, "fetch() gave no promise".into()))
}

async fn finish(request: Promise, url: &str, fetched: &Cell<u64>) -> Result<Fetched> {
    let response: web_sys::Response = JsFuture::from(request)
        .await
        .map_err(|e| network(url, js_text(&e)))?
        .dyn_into()
        .map_err(|_| network(url, "not a Response".into()))?;
    let status = response.status();
    if !(200..300).contains(&status) {
        return Err(network(url, format!("HTTP {status} {}", response.status_text())));
    }
    let total = response
        .headers()
        .get("Content-Range")
        .ok()
        .flatten()
        .and_then(|v| v.rsplit('/').next().and_then(|t| t.trim().parse().ok()));
    let body = response.array_buffer().map_err(|e| network(url, js_text(&e)))?;
    let body = JsFuture::from(body).await.map_err(|e| network(url, js_text(&e)))?;
    let bytes = Uint8Array::new(&body).to_vec();
    fetched.set(fetched.get() + bytes.len() as u64);
    Ok(Fetched { status, bytes, total })
}

fn js_text(e: &JsValue) -> String {
    e.dyn_ref::<js_sys::Error>().map_or_else(|| format!("{e:?}"), |e| String::from(e.message()))
}
