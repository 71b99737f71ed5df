//! `Matcher`: extraction and pair matching, on WebGPU or the CPU.

use std::cell::RefCell;
use std::rc::Rc;

use js_sys::{Promise, Reflect};
use wasm_bindgen::JsCast;
use wasm_bindgen::prelude::*;
use wasm_bindgen_futures::future_to_promise;

use super::convert::{features_from_js, features_to_js, is_features, match_to_js, option_pairs};
use super::index::Index;
use super::input::{decode, describe, weight_bytes};
use super::{js_error, run_constructors_once};
use crate::backend::{Backend, BackendChoice};
use crate::config::ViewMode;
use crate::pipeline::Ur2kid;
use crate::retrieval;
use crate::types::Features;
use crate::views::ViewProgress;
use crate::{Config, Error, Result};

/// Extracts features from photos and matches them, on WebGPU or the CPU.
#[wasm_bindgen]
pub struct Matcher {
    pub(super) inner: Rc<Inner>,
}

pub(super) struct Inner {
    pub(super) engine: Ur2kid,
    pub(super) backend: Backend,
}

#[wasm_bindgen]
impl Matcher {
    /// `await Matcher.create({ weights, heads, backend = "auto", ...options })`; `weights` and
    /// `heads` are a `Uint8Array`, an `ArrayBuffer` or a URL.
    pub async fn create(
        #[wasm_bindgen(unchecked_param_type = "CreateOptions")] options: JsValue,
    ) -> std::result::Result<Matcher, JsValue> {
        run_constructors_once();
        if !options.is_object() {
            return Err(js_error(Error::InvalidArgument("Matcher.create expects an options object".into())));
        }
        // Read by hand: serde would walk the (large) weights array too.
        let weights = Reflect::get(&options, &"weights".into()).unwrap_or(JsValue::UNDEFINED);
        let backend = Reflect::get(&options, &"backend".into()).ok().and_then(|v| v.as_string());
        let choice: BackendChoice = backend.as_deref().unwrap_or("auto").parse().map_err(js_error)?;
        let pairs = option_pairs(&options, &["weights", "heads", "backend"]).map_err(js_error)?;
        // Options first: a bad value is reported before anything is downloaded.
        crate::Config::default().apply(pairs.iter().map(|(k, v)| (k.as_str(), v.clone()))).map_err(js_error)?;
        let bytes = weight_bytes(weights, "weights").await.map_err(js_error)?;
        let heads = Reflect::get(&options, &"heads".into()).unwrap_or(JsValue::UNDEFINED);
        let heads = match heads.is_undefined() || heads.is_null() {
            true => None,
            false => Some(weight_bytes(heads, "heads").await.map_err(js_error)?),
        };
        let backend = Backend::new(choice).await.map_err(js_error)?;
        let mut engine = Ur2kid::from_bytes(&bytes, backend.device.clone()).map_err(js_error)?;
        if let Some(heads) = heads {
            engine.set_heads(&heads).map_err(js_error)?;
        }
        engine.configure(pairs.iter().map(|(k, v)| (k.as_str(), v.clone()))).map_err(js_error)?;
        Ok(Matcher { inner: Rc::new(Inner { engine, backend }) })
    }

    /// "webgpu" or "cpu".
    #[wasm_bindgen(getter)]
    pub fn backend(&self) -> String {
        self.inner.backend.kind.into()
    }

    /// The library and adapter doing the work, for people to read.
    #[wasm_bindgen(getter)]
    pub fn adapter(&self) -> String {
        self.inner.backend.adapter.clone()
    }

    /// The CPU threads the work runs on: 1 in the single-threaded build, the pool's size in the
    /// threaded one (after `initThreadPool(n)`).
    #[wasm_bindgen(getter)]
    pub fn threads(&self) -> usize {
        rayon::current_num_threads()
    }

    /// Keypoints, descriptors and the global descriptor of an image: encoded bytes
    /// (`Uint8Array`, `ArrayBuffer`, `Blob`), `ImageData` or `ImageBitmap`. Resolves to a
    /// plain object.
    #[wasm_bindgen(unchecked_return_type = "Promise<Features>")]
    pub fn extract(&self, #[wasm_bindgen(unchecked_param_type = "ImageInput")] image: JsValue) -> Promise {
        let inner = self.inner.clone();
        future_to_promise(async move {
            let features = inner.extract(&image, inner.engine.config()).await.map_err(js_error)?;
            Ok(features_to_js(&features).into())
        })
    }

    /// Matches two images or two feature objects from `extract`, and verifies them with RANSAC.
    /// `options`: any of the create options but `weights`, `heads` and `backend`, for this call.
    #[wasm_bindgen(js_name = "match", unchecked_return_type = "Promise<MatchResult>")]
    pub fn match_(
        &self,
        #[wasm_bindgen(unchecked_param_type = "ImageInput | Features")] a: JsValue,
        #[wasm_bindgen(unchecked_param_type = "ImageInput | Features")] b: JsValue,
        #[wasm_bindgen(unchecked_optional_param_type = "MatchOptions")] options: JsValue,
    ) -> Promise {
        let inner = self.inner.clone();
        future_to_promise(async move { inner.match_pair(&a, &b, &options).await.map_err(js_error) })
    }

    /// A benchmark aid: the backbone's layer table on an image (`node bench/profile-wasm.mjs
    /// --layers`), each convolution timed as this build runs it, the median of `runs` (default 3),
    /// as Markdown. The CPU backend only (it times each layer by reading the device back).
    #[wasm_bindgen(js_name = "profileLayers", unchecked_return_type = "Promise<string>")]
    pub fn profile_layers(
        &self,
        #[wasm_bindgen(unchecked_param_type = "ImageInput")] image: JsValue,
        runs: Option<u32>,
    ) -> Promise {
        let inner = self.inner.clone();
        future_to_promise(async move {
            if inner.backend.kind != "cpu" {
                return Err(js_error(Error::InvalidArgument("profileLayers runs on the CPU backend".into())));
            }
            let img = decode(&image, inner.engine.config().max_pixels).await.map_err(js_error)?;
            let runs = runs.unwrap_or(3) as usize;
            let table = crate::profile::layer_table(&inner.engine, &img, runs).map_err(js_error)?;
            Ok(table.markdown().into())
        })
    }
}

#[wasm_bindgen]
impl Matcher {
    /// An empty photo collection searched with this matcher's features; `IndexOptions` say
    /// how much of each photo's features it keeps.
    #[wasm_bindgen(js_name = "createIndex")]
    pub fn create_index(
        &self,
        #[wasm_bindgen(unchecked_optional_param_type = "IndexOptions")] options: JsValue,
    ) -> std::result::Result<Index, JsValue> {
        let mut packing = retrieval::packed::Packing::DEFAULT;
        let pairs = if options.is_undefined() || options.is_null() {
            Vec::new()
        } else {
            option_pairs(&options, &[]).map_err(js_error)?
        };
        let mut external = false;
        for (key, value) in pairs {
            if key == "records" {
                external = match value.as_str() {
                    Some("external") => true,
                    Some("held") => false,
                    _ => {
                        return Err(js_error(Error::InvalidArgument(format!(
                            "createIndex: `records` is \"held\" or \"external\", not {value}"
                        ))));
                    }
                };
                continue;
            }
            match (key.as_str(), value.as_u64()) {
                ("descriptorBits", Some(b)) if b <= 255 => packing.descriptor_bits = b as u8,
                ("keypoints", Some(k)) if k <= u32::MAX as u64 => packing.keypoints = k as usize,
                _ => {
                    return Err(js_error(Error::InvalidArgument(format!(
                        "createIndex: unknown or bad option `{key}` (keypoints, descriptorBits, records)"
                    ))));
                }
            }
        }
        let index = retrieval::Index::with_packing(packing).map_err(js_error)?;
        Ok(Index { index: Rc::new(RefCell::new(index)), matcher: self.inner.clone(), remote: None, external })
    }
}

#[wasm_bindgen]
impl Matcher {
    /// `await matcher.track(options)`: a camera session. `options.reference`: the photo to
    /// follow (an image, extracted at the session's `size`, or features from `extract`), or
    /// none when `searchIn` recognises it in a collection.
    #[wasm_bindgen(unchecked_return_type = "Promise<Tracker>")]
    pub fn track(&self, #[wasm_bindgen(unchecked_optional_param_type = "TrackOptions")] options: JsValue) -> Promise {
        let inner = self.inner.clone();
        future_to_promise(
            async move { super::track::create(inner, options).await.map(JsValue::from).map_err(js_error) },
        )
    }
}

impl Inner {
    async fn extract(&self, image: &JsValue, config: &Config) -> Result<Features> {
        let img = decode(image, config.max_pixels).await?;
        self.engine.extract_with(&img, config).await
    }

    /// Features given as a plain object, or extracted here from an image (then returned too).
    pub(super) async fn features(
        &self,
        value: &JsValue,
        config: &Config,
    ) -> Result<(Features, Option<::image::RgbImage>)> {
        if is_features(value) {
            return Ok((features_from_js(value)?, None));
        }
        let img = decode(value, config.max_pixels).await?;
        Ok((self.engine.extract_with(&img, config).await?, Some(img)))
    }

    async fn match_pair(&self, a: &JsValue, b: &JsValue, options: &JsValue) -> Result<JsValue> {
        let mut config = self.engine.config().clone();
        let mut on_view = None;
        if !(options.is_undefined() || options.is_null()) {
            let pairs = option_pairs(options, &["onView"])?;
            config.apply(pairs.iter().map(|(k, v)| (k.as_str(), v.clone())))?;
            let f = Reflect::get(options, &"onView".into()).unwrap_or(JsValue::UNDEFINED);
            if !f.is_undefined() {
                on_view = Some(
                    f.dyn_into::<js_sys::Function>()
                        .map_err(|_| Error::InvalidArgument("`onView` must be a function".into()))?,
                );
            }
        }
        let (fa, a_image) = self.features(a, &config).await?;
        let extracted_a = a_image.is_some();
        // A's photo is kept for views made of A (tilts of a full-size B, `thorough`'s coarse pass).
        let a_image = a_image.filter(|_| config.views != ViewMode::Fast);
        let (fb, b_image) = self.features(b, &config).await?;
        let report = |p: &ViewProgress| -> Result<()> {
            let Some(f) = &on_view else { return Ok(()) };
            let value = serde_wasm_bindgen::to_value(p).unwrap_or(JsValue::NULL);
            f.call1(&JsValue::NULL, &value).map(drop).map_err(|e| Error::Stopped(format!("onView: {}", describe(&e))))
        };
        let vm = self.engine.match_pair(&fa, a_image.as_ref(), &fb, b_image.as_ref(), &config, report).await?;
        Ok(match_to_js(&fa, &fb, &vm, extracted_a, b_image.is_some()).into())
    }
}
