//! `Index`: a photo collection searched by the global descriptor and re-ranked by local matches.

use std::cell::RefCell;
use std::rc::Rc;

use js_sys::{Array, Function, Object, Promise, Reflect, Uint8Array};
use wasm_bindgen::JsCast;
use wasm_bindgen::prelude::*;
use wasm_bindgen_futures::future_to_promise;

use super::convert::{features_to_js, option_pairs, set, timings_to_js};
use super::http::{self, Remote};
use super::input::bytes_of;
use super::js_error;
use super::matcher::{Inner, Matcher};
use crate::retrieval::{self, DEFAULT_RERANK, DEFAULT_TOP, Hit};
use crate::types::Features;
use crate::{Error, Result};

/// A photo collection: global search, re-ranked by verified local matches. Keeps per photo its
/// global descriptor and sparse features (8-bit descriptors), not the dense maps.
#[wasm_bindgen]
pub struct Index {
    /// Borrowed only between awaits, so that calls made while another one waits never clash.
    pub(super) index: Rc<RefCell<retrieval::Index>>,
    pub(super) matcher: Rc<Inner>,
    /// Where the records are of an index opened from a URL by parts.
    pub(super) remote: Option<Rc<Remote>>,
    /// Its records are the caller's to keep (`createIndex({ records: "external" })`,
    /// `Index.restore`): `add` gives them, `search` asks for them.
    pub(super) external: bool,
}

#[wasm_bindgen]
impl Index {
    /// `Index.fromBytes(bytes, matcher)`: an index saved by `toBytes` (or the CLI's
    /// `ur2kid index`), searched with `matcher`; refused when its features are not the
    /// matcher's (other weights, heads or descriptor settings: build it again).
    #[wasm_bindgen(js_name = "fromBytes")]
    pub fn from_bytes(
        #[wasm_bindgen(unchecked_param_type = "Uint8Array | ArrayBuffer")] bytes: JsValue,
        matcher: &Matcher,
    ) -> std::result::Result<Index, JsValue> {
        let bytes = bytes_of(&bytes)
            .ok_or_else(|| js_error(Error::InvalidArgument("expected a Uint8Array or an ArrayBuffer".into())))?;
        let index = retrieval::Index::from_bytes(&bytes).map_err(js_error)?;
        let engine = &matcher.inner.engine;
        index.expect_features(&engine.features_id(engine.config())).map_err(js_error)?;
        Ok(Index { index: Rc::new(RefCell::new(index)), matcher: matcher.inner.clone(), remote: None, external: false })
    }

    /// `await Index.open(url, matcher)`: an index file on a web server (`ur2kid export`),
    /// read-only. Its first parts (ids, global descriptors) come in one or two range
    /// requests; a search fetches the records of the hits it re-ranks, a range each. A server
    /// that ignores ranges sends the whole file, which then serves as well. Cross-origin, the
    /// server must allow it (CORS) and expose `Content-Range`.
    #[wasm_bindgen(js_name = "open", unchecked_return_type = "Promise<Index>")]
    pub fn open(url: String, matcher: &Matcher) -> Promise {
        let inner = matcher.inner.clone();
        future_to_promise(async move {
            let (index, remote) = http::open(&url).await.map_err(js_error)?;
            let engine = &inner.engine;
            index.expect_features(&engine.features_id(engine.config())).map_err(js_error)?;
            let remote = remote.map(Rc::new);
            Ok(Index { index: Rc::new(RefCell::new(index)), matcher: inner, remote, external: false }.into())
        })
    }

    /// `Index.restore(header, rows, matcher)`: an index whose records the caller keeps, from its
    /// `header()` and each photo's `[id, row]` (as `add` gave them); memory grows with the
    /// photos' global descriptors only.
    #[wasm_bindgen(js_name = "restore")]
    pub fn restore(
        header: &[u8],
        #[wasm_bindgen(unchecked_param_type = "[string, Uint8Array][]")] rows: Array,
        matcher: &Matcher,
    ) -> std::result::Result<Index, JsValue> {
        let mut index = retrieval::Index::from_header(header).map_err(js_error)?;
        let engine = &matcher.inner.engine;
        index.expect_features(&engine.features_id(engine.config())).map_err(js_error)?;
        for pair in rows.iter() {
            let pair: Array = pair.dyn_into().map_err(|_| js_error(bad_row()))?;
            let id = pair.get(0).as_string().ok_or_else(|| js_error(bad_row()))?;
            let row: Uint8Array = pair.get(1).dyn_into().map_err(|_| js_error(bad_row()))?;
            index.restore(&id, &row.to_vec()).map_err(js_error)?;
        }
        Ok(Index { index: Rc::new(RefCell::new(index)), matcher: matcher.inner.clone(), remote: None, external: true })
    }

    /// What the index is (its settings and packing, JSON), for `Index.restore`.
    pub fn header(&self) -> Uint8Array {
        Uint8Array::from(&self.index.borrow().header()[..])
    }

    /// Bytes this index fetched over HTTP (0 for one made or read here).
    #[wasm_bindgen(getter, js_name = "bytesFetched")]
    pub fn bytes_fetched(&self) -> f64 {
        self.remote.as_ref().map_or(0.0, |r| r.fetched.get() as f64)
    }

    /// The versioned binary form, for `Index.fromBytes` (not of an index opened from a URL by
    /// parts: its records are on the server).
    #[wasm_bindgen(js_name = "toBytes")]
    pub fn to_bytes(&self) -> std::result::Result<Uint8Array, JsValue> {
        Ok(Uint8Array::from(&self.index.borrow().to_bytes().map_err(js_error)?[..]))
    }

    /// The number of photos.
    #[wasm_bindgen(getter)]
    pub fn size(&self) -> u32 {
        self.index.borrow().len() as u32
    }

    /// The photos' ids, in the order they were added.
    pub fn ids(&self) -> Vec<String> {
        self.index.borrow().ids().map(String::from).collect()
    }

    pub fn has(&self, id: &str) -> bool {
        self.index.borrow().stamp(id).is_some()
    }

    /// Removes a photo; false if it was not there.
    pub fn remove(&self, id: &str) -> std::result::Result<bool, JsValue> {
        self.writable().map_err(js_error)?;
        Ok(self.index.borrow_mut().remove(id))
    }

    fn writable(&self) -> Result<()> {
        match self.remote {
            Some(_) => Err(Error::InvalidArgument("an index opened from a URL is read-only".into())),
            None => Ok(()),
        }
    }

    /// Adds a photo (an image, or features from `extract`) under `id`, replacing one of the
    /// same id. A photo that fails leaves the index as it was.
    #[wasm_bindgen(unchecked_return_type = "Promise<Added>")]
    pub fn add(
        &self,
        #[wasm_bindgen(unchecked_param_type = "string")] id: JsValue,
        #[wasm_bindgen(unchecked_param_type = "ImageInput | Features")] image: JsValue,
    ) -> Promise {
        let (index, inner, writable, external) =
            (self.index.clone(), self.matcher.clone(), self.writable(), self.external);
        future_to_promise(async move {
            writable.map_err(js_error)?;
            let id = id_of(&id).map_err(js_error)?;
            let config = inner.engine.config();
            let (f, extracted) =
                inner.features(&image, config).await.map(|(f, img)| (f, img.is_some())).map_err(js_error)?;
            let features_id = inner.engine.features_id(config);
            let o = Object::new();
            if external {
                let record =
                    index.borrow_mut().add_elsewhere(&id, &f.sparse, 0, config, &features_id).map_err(js_error)?;
                let row = index.borrow().row(&id).expect("just added");
                set(&o, "record", Uint8Array::from(&record[..]));
                set(&o, "row", Uint8Array::from(&row[..]));
            } else {
                index.borrow_mut().add(&id, &f.sparse, 0, config, &features_id).map_err(js_error)?;
            }
            set(&o, "id", id);
            set(&o, "width", f.sparse.width);
            set(&o, "height", f.sparse.height);
            set(&o, "numKeypoints", f.sparse.len() as u32);
            let timings: JsValue = if extracted { timings_to_js(&f.timings).into() } else { JsValue::NULL };
            set(&o, "timings", timings);
            Ok(o.into())
        })
    }

    /// The photos most like `query` (an image, or features), best first: `top` by the global
    /// descriptor, the first `rerank` of them re-ranked by verified local matches.
    #[wasm_bindgen(unchecked_return_type = "Promise<SearchHit[]>")]
    pub fn search(
        &self,
        #[wasm_bindgen(unchecked_param_type = "ImageInput | Features")] query: JsValue,
        #[wasm_bindgen(unchecked_optional_param_type = "SearchOptions")] options: JsValue,
    ) -> Promise {
        let (index, inner, remote) = (self.index.clone(), self.matcher.clone(), self.remote.clone());
        future_to_promise(async move {
            let (top, rerank) = search_options(&options).map_err(js_error)?;
            let records: Option<Function> = (!options.is_undefined() && !options.is_null())
                .then(|| Reflect::get(&options, &"records".into()).ok())
                .flatten()
                .and_then(|f| f.dyn_into().ok());
            index.borrow().expect_features(&inner.engine.features_id(inner.engine.config())).map_err(js_error)?;
            let (q, _) = inner.features(&query, inner.engine.config()).await.map_err(js_error)?;
            let mut shortlist = index.borrow().shortlist(&q.sparse.global, top, rerank).map_err(js_error)?;
            match (remote, records) {
                (Some(remote), _) => remote.supply(&mut shortlist).await.map_err(js_error)?,
                (None, Some(records)) => supply_from(&records, &mut shortlist).await?,
                (None, None) => {}
            }
            let hits = shortlist.rerank(&inner.engine, &q.sparse).await.map_err(js_error)?;
            Ok(hits.iter().map(hit_to_js).collect::<Array>().into())
        })
    }

    /// The sparse features of a photo (no dense maps), or undefined (also for a photo whose
    /// record is kept elsewhere: on a server, or by the caller, who may give it as `record`;
    /// a record that is not the photo's throws).
    #[wasm_bindgen(unchecked_return_type = "Features | undefined")]
    pub fn get(&self, id: &str, record: Option<Uint8Array>) -> std::result::Result<JsValue, JsValue> {
        let index = self.index.borrow();
        let sparse = match record {
            Some(r) if index.features(id).is_none() => Some(index.features_from(id, &r.to_vec()).map_err(js_error)?),
            _ => index.features(id),
        };
        Ok(match sparse {
            Some(sparse) => {
                let o = features_to_js(&Features::from(sparse));
                let _ = Reflect::delete_property(&o, &"timings".into());
                o.into()
            }
            None => JsValue::UNDEFINED,
        })
    }
}

/// Gives `shortlist` the records it wants from the caller's `records(ids)` (a promise of one
/// `Uint8Array` or undefined per id); one that is missing or not the photo's leaves its hit in
/// its global rank, said on the console.
pub(super) async fn supply_from(
    records: &Function,
    shortlist: &mut retrieval::Shortlist,
) -> std::result::Result<(), JsValue> {
    let wanted = shortlist.wanted();
    if wanted.is_empty() {
        return Ok(());
    }
    let ids: Array = wanted.iter().map(|(id, _)| JsValue::from(id.as_str())).collect();
    let answer = records.call1(&JsValue::NULL, &ids)?;
    let answer = wasm_bindgen_futures::JsFuture::from(Promise::resolve(&answer)).await?;
    let answer: Array = answer
        .dyn_into()
        .map_err(|_| js_error(Error::InvalidArgument("search: `records` must resolve to an array".into())))?;
    for (k, (id, _)) in wanted.iter().enumerate() {
        let given = answer.get(k as u32).dyn_into::<Uint8Array>().ok();
        let supplied = match given {
            Some(bytes) => shortlist.supply(id, &bytes.to_vec()),
            None => Err(Error::Damaged(format!("index: photo {id:?}: no record given"))),
        };
        if let Err(e) = supplied {
            shortlist.skip(id);
            web_sys::console::warn_1(&format!("ur2kid: not re-ranked: {e}").into());
        }
    }
    Ok(())
}

fn bad_row() -> Error {
    Error::InvalidArgument("Index.restore: rows must be [id, Uint8Array] pairs".into())
}

fn id_of(id: &JsValue) -> Result<String> {
    id.as_string()
        .filter(|s| !s.is_empty())
        .ok_or_else(|| Error::InvalidArgument("index: a photo id must be a non-empty string".into()))
}

fn search_options(options: &JsValue) -> Result<(usize, usize)> {
    let (mut top, mut rerank) = (DEFAULT_TOP, DEFAULT_RERANK);
    if options.is_undefined() || options.is_null() {
        return Ok((top, rerank));
    }
    for (key, value) in option_pairs(options, &["records"])? {
        let n = value.as_u64().filter(|&n| n <= u32::MAX as u64).ok_or_else(|| {
            Error::InvalidArgument(format!("search: `{key}` must be a non-negative integer, got {value}"))
        })? as usize;
        match key.as_str() {
            "top" => top = n,
            "rerank" => rerank = n,
            _ => return Err(Error::InvalidArgument(format!("search: unknown option `{key}` (top, rerank, records)"))),
        }
    }
    Ok((top, rerank))
}

fn hit_to_js(h: &Hit) -> JsValue {
    let o = Object::new();
    set(&o, "id", h.id.as_str());
    set(&o, "score", h.score);
    set(&o, "inliers", h.inliers.map_or(JsValue::NULL, |n| (n as u32).into()));
    set(&o, "reranked", h.inliers.is_some());
    set(&o, "samePlace", h.same_place.map_or(JsValue::NULL, JsValue::from));
    o.into()
}
