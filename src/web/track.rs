//! `Tracker`: a camera session's frames matched with a reference, or with a collection's
//! photos ([`crate::track`]).

use std::cell::{Cell, RefCell};
use std::rc::Rc;

use js_sys::{Function, Promise, Reflect};
use serde::Serialize;
use wasm_bindgen::JsCast;
use wasm_bindgen::prelude::*;
use wasm_bindgen_futures::{JsFuture, future_to_promise};

use super::convert::{features_from_js, is_features, option_pairs};
use super::http::Remote;
use super::index::{Index, supply_from};
use super::input::{decode, describe};
use super::js_error;
use super::matcher::Inner;
use crate::retrieval;
use crate::track::{FrameReport, PhotoCache, TrackConfig};
use crate::types::Features;
use crate::{Error, Result};

/// A camera session: `frame(image)` for each frame, at most one at a time.
#[wasm_bindgen]
pub struct Tracker {
    matcher: Rc<Inner>,
    /// Out while a frame is matched (one at a time: `busy`), so that no borrow spans an await.
    state: Rc<RefCell<Option<crate::track::Tracker>>>,
    /// The session's `size`, at which references given between frames are extracted.
    size: u32,
    /// The reference's id after the last frame.
    reference: Rc<RefCell<Option<String>>>,
    /// Set while a frame is being matched: a frame given meanwhile is dropped.
    busy: Rc<Cell<bool>>,
    /// A reference given while a frame was in flight, taken up by the next frame.
    pending: Rc<RefCell<Pending>>,
    collection: Rc<RefCell<Option<Collection>>>,
}

/// A reference and its id, waiting for the next frame.
type Pending = Option<(Option<String>, Features)>;

/// The collection a session recognises photos in, and how it gets their records and photos.
#[derive(Clone)]
struct Collection {
    index: Rc<RefCell<retrieval::Index>>,
    remote: Option<Rc<Remote>>,
    records: Option<Function>,
    photo: Option<Function>,
    photos: Rc<RefCell<PhotoCache>>,
}

/// Clears `busy` however the frame ends.
struct Busy(Rc<Cell<bool>>);

impl Drop for Busy {
    fn drop(&mut self) {
        self.0.set(false);
    }
}

pub(super) async fn create(matcher: Rc<Inner>, options: JsValue) -> Result<Tracker> {
    let mut config = TrackConfig::default();
    let (mut reference, mut id) = (JsValue::UNDEFINED, None);
    if !(options.is_undefined() || options.is_null()) {
        reference = Reflect::get(&options, &"reference".into()).unwrap_or(JsValue::UNDEFINED);
        for (key, value) in option_pairs(&options, &["reference"])? {
            let number = || {
                value.as_f64().filter(|v| *v >= 0.0).ok_or_else(|| {
                    Error::InvalidArgument(format!("track: `{key}` must be a non-negative number, got {value}"))
                })
            };
            match key.as_str() {
                "id" => {
                    id =
                        Some(value.as_str().map(str::to_owned).ok_or_else(|| {
                            Error::InvalidArgument(format!("track: `id` must be a string, got {value}"))
                        })?)
                }
                "size" => config.size = number()?.min(u32::MAX as f64) as u32,
                "findSize" => config.find_size = number()?.min(u32::MAX as f64) as u32,
                "searchEvery" => config.search_every_ms = number()?,
                "verify" => config.verify = number()? as usize,
                _ => {
                    return Err(Error::InvalidArgument(format!(
                        "track: unknown option `{key}` (reference, id, size, findSize, searchEvery, verify)"
                    )));
                }
            }
        }
    }
    let size = config.size;
    let mut state = crate::track::Tracker::new(config)?;
    if !(reference.is_undefined() || reference.is_null()) {
        state.set_reference(id, reference_features(&matcher, size, &reference).await?)?;
    }
    Ok(Tracker {
        matcher,
        size,
        reference: Rc::new(RefCell::new(state.reference_id().map(str::to_owned))),
        state: Rc::new(RefCell::new(Some(state))),
        busy: Rc::new(Cell::new(false)),
        pending: Rc::new(RefCell::new(None)),
        collection: Rc::new(RefCell::new(None)),
    })
}

/// Features from `extract`, or extracted here from an image at the session's size.
async fn reference_features(matcher: &Inner, size: u32, value: &JsValue) -> Result<Features> {
    if is_features(value) {
        return features_from_js(value);
    }
    let config = crate::track::Tracker::frame_config(&matcher.engine, size);
    let img = decode(value, config.max_pixels).await?;
    matcher.engine.extract_with(&img, &config).await
}

#[wasm_bindgen]
impl Tracker {
    /// Matches a frame (`ImageBitmap`, `VideoFrame`, `ImageData` or encoded bytes). Resolves
    /// to the frame's result, or to `null` at once when a frame is still being matched (the
    /// frame is dropped, never queued).
    #[wasm_bindgen(unchecked_return_type = "Promise<TrackFrame | null>")]
    pub fn frame(&self, #[wasm_bindgen(unchecked_param_type = "FrameInput")] image: JsValue) -> Promise {
        if self.busy.get() {
            return Promise::resolve(&JsValue::NULL);
        }
        self.busy.set(true);
        let busy = Busy(self.busy.clone());
        let (matcher, state, pending, collection) =
            (self.matcher.clone(), self.state.clone(), self.pending.clone(), self.collection.clone());
        let reference = self.reference.clone();
        future_to_promise(async move {
            let _busy = busy;
            let report = frame(&matcher, &state, &pending, &collection, &image).await.map_err(js_error)?;
            *reference.borrow_mut() = report.reference.clone();
            let serializer = serde_wasm_bindgen::Serializer::new().serialize_missing_as_null(true);
            report.serialize(&serializer).map_err(|e| js_error(Error::InvalidArgument(e.to_string())))
        })
    }

    /// Looks for another reference from the next frame on: an image (extracted at the
    /// session's `size`) or features from `extract`; `id` names it in the results.
    #[wasm_bindgen(js_name = "setReference", unchecked_return_type = "Promise<void>")]
    pub fn set_reference(
        &self,
        #[wasm_bindgen(unchecked_param_type = "ImageInput | Features")] reference: JsValue,
        id: Option<String>,
    ) -> Promise {
        let (matcher, size, pending) = (self.matcher.clone(), self.size, self.pending.clone());
        future_to_promise(async move {
            let features = reference_features(&matcher, size, &reference).await.map_err(js_error)?;
            crate::track::Tracker::check_reference(&features).map_err(js_error)?;
            *pending.borrow_mut() = Some((id, features));
            Ok(JsValue::UNDEFINED)
        })
    }

    /// Recognises photos of `index` in the frames: searched when there is no reference or it
    /// is lost, and every `searchEvery` ms while tracking; the best verified hit becomes the
    /// reference. `options.records(ids)`: the records of an index whose records are the
    /// caller's (as for `search`); `options.photo(id)`: the photo itself (an image, or
    /// undefined), extracted at the session's size to verify a hit and track it precisely (the
    /// records alone verify photos seen at about the scale they were indexed at).
    #[wasm_bindgen(js_name = "searchIn")]
    pub fn search_in(
        &self,
        index: &Index,
        #[wasm_bindgen(unchecked_optional_param_type = "TrackSearchOptions")] options: JsValue,
    ) -> std::result::Result<(), JsValue> {
        let engine = &self.matcher.engine;
        index.index.borrow().expect_features(&engine.features_id(engine.config())).map_err(js_error)?;
        let function = |key: &str| -> Result<Option<Function>> {
            if options.is_undefined() || options.is_null() {
                return Ok(None);
            }
            let f = Reflect::get(&options, &key.into()).unwrap_or(JsValue::UNDEFINED);
            match f.is_undefined() {
                true => Ok(None),
                false => f
                    .dyn_into::<Function>()
                    .map(Some)
                    .map_err(|_| Error::InvalidArgument(format!("searchIn: `{key}` must be a function"))),
            }
        };
        let (records, photo) = (function("records").map_err(js_error)?, function("photo").map_err(js_error)?);
        *self.collection.borrow_mut() = Some(Collection {
            index: index.index.clone(),
            remote: index.remote.clone(),
            records,
            photo,
            photos: Rc::new(RefCell::new(PhotoCache::default())),
        });
        Ok(())
    }

    /// Stops searching the collection of `searchIn` (the reference found in it stays).
    #[wasm_bindgen(js_name = "stopSearching")]
    pub fn stop_searching(&self) {
        *self.collection.borrow_mut() = None;
    }

    /// The reference's id after the last frame, if it has one.
    #[wasm_bindgen(getter)]
    pub fn reference(&self) -> Option<String> {
        self.reference.borrow().clone()
    }
}

async fn frame(
    matcher: &Inner,
    state: &RefCell<Option<crate::track::Tracker>>,
    pending: &RefCell<Pending>,
    collection: &RefCell<Option<Collection>>,
    image: &JsValue,
) -> Result<FrameReport> {
    let img = decode(image, matcher.engine.config().max_pixels).await?;
    let mut tracker = state.borrow_mut().take().expect("one frame at a time (busy)");
    let result = frame_with(matcher, &mut tracker, pending, collection, &img).await;
    *state.borrow_mut() = Some(tracker);
    result
}

async fn frame_with(
    matcher: &Inner,
    tracker: &mut crate::track::Tracker,
    pending: &RefCell<Pending>,
    collection: &RefCell<Option<Collection>>,
    img: &::image::RgbImage,
) -> Result<FrameReport> {
    let engine = &matcher.engine;
    if let Some((id, features)) = pending.borrow_mut().take() {
        tracker.set_reference(id, features)?;
    }
    // Cloned out: `searchIn` may replace it while this frame waits.
    let searched = collection.borrow().clone();
    let Some(Collection { index, remote, records, photo, photos }) = searched else {
        return tracker.track(engine, img).await;
    };
    if !tracker.wants_search(crate::timing::now_ms()) {
        return tracker.track(engine, img).await;
    }
    let whole = engine.extract_with(img, &tracker.find_config(engine)).await?;
    let mut shortlist =
        index.borrow().shortlist(&whole.sparse.global, tracker.config().verify, tracker.config().verify)?;
    match (remote, &records) {
        (Some(remote), _) => remote.supply(&mut shortlist).await?,
        (None, Some(records)) => supply_from(records, &mut shortlist)
            .await
            .map_err(|e| Error::Stopped(format!("records: {}", describe(&e))))?,
        (None, None) => {}
    }
    let mut candidates = Vec::new();
    for (hit, record) in shortlist.into_candidates() {
        let own = match &photo {
            Some(photo) => photo_features(matcher, tracker.config().size, &photos, photo, &hit.id).await?,
            None => None,
        };
        candidates.push((hit.id, own.unwrap_or_else(|| Rc::new(Features::from(record)))));
    }
    tracker.search(engine, img, &whole, candidates).await
}

/// The features of a collection's photo from `photo(id)`, extracted at the session's size, or
/// `None` when it gives none; kept in `photos` for the next frames.
async fn photo_features(
    matcher: &Inner,
    size: u32,
    photos: &RefCell<PhotoCache>,
    photo: &Function,
    id: &str,
) -> Result<Option<Rc<Features>>> {
    if let Some(kept) = photos.borrow_mut().get(id) {
        return Ok(kept);
    }
    let fail = |e: JsValue| Error::Stopped(format!("photo({id:?}): {}", describe(&e)));
    let answer = photo.call1(&JsValue::NULL, &id.into()).map_err(fail)?;
    let image = JsFuture::from(Promise::resolve(&answer)).await.map_err(fail)?;
    let features = match image.is_undefined() || image.is_null() {
        true => None,
        false => Some(Rc::new(reference_features(matcher, size, &image).await?)),
    };
    photos.borrow_mut().keep(id, features.clone());
    Ok(features)
}
