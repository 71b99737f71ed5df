//! The JavaScript API (the npm package): a thin wasm-bindgen shell over [`Ur2kid`].
//! Results are plain objects with typed arrays, so they cross `postMessage` unchanged.

use std::cell::RefCell;
use std::rc::Rc;

use js_sys::{Array, Float32Array, Float64Array, Object, Promise, Reflect, Uint8Array, Uint32Array};
use wasm_bindgen::JsCast;
use wasm_bindgen::prelude::*;
use wasm_bindgen_futures::{JsFuture, future_to_promise};

use crate::backend::{Backend, BackendChoice};
use crate::config::ViewMode;
use crate::features::refine::FineMap;
use crate::pipeline::{ExtractTimings, Features, SparseFeatures, Ur2kid};
use crate::retrieval::{self, DEFAULT_RERANK, DEFAULT_TOP, Hit};
use crate::views::{ViewMatch, ViewProgress};
use crate::{Config, Error, Result};

/// `await initThreadPool(n)` before `Matcher.create`: the threaded build's rayon pool of `n` Web
/// Workers (the page must be cross-origin isolated for the shared memory).
#[cfg(feature = "threads")]
pub use wasm_bindgen_rayon::init_thread_pool;

#[wasm_bindgen(typescript_custom_section)]
const TYPES: &str = r#"
export type ImageInput = Uint8Array | ArrayBuffer | Blob | ImageData | ImageBitmap;
/** The options of `ur2kid::Config` (README: Options); each is checked as the CLI checks it. */
export interface Options {
  /** Decoded pixels accepted (width x height), 1024..=268435456 (default 64000000); larger photos are refused before decoding. */
  maxPixels?: number;
  /** Longer side of the network input, 32..=8192 (default 1024). */
  maxSize?: number;
  /** Keypoints kept per photo, 1..=65536 (default 2048). */
  maxKeypoints?: number;
  /** 16 (default, undilated); 8: dilated as in the paper, slower, a little better localised; 4: finer, slower again. */
  localStride?: 4 | 8 | 16;
  detection?: "gc-dad" | "dad";
  groups?: number;
  responseThreshold?: number;
  edgeRatio?: number;
  /** The map keypoints are detected on (default "teacher"). */
  detectOn?: "teacher" | "student";
  /** "teacher" (default: the backbone's stages, 152-d) or "student" (trained, 128-d). */
  descriptor?: "teacher" | "student";
  b2Weight?: number;
  /** "fpn" (default: trained) or "gem" (the backbone's stages as they are). */
  global?: "gem" | "fpn";
  ratio?: number | null;
  refine?: boolean;
  guided?: boolean;
  refineRadius?: number;
  refineStep?: number;
  refineTemperature?: number;
  refineLevels?: number;
  model?: "fundamental" | "homography";
  /** RANSAC inlier threshold in pixels (default 3). */
  threshold?: number;
  /** RANSAC's most iterations (default 5000); fewer is faster on pairs that fail. */
  ransacIterations?: number;
  densify?: boolean;
  /** Synthesised views of the second photo (rotations, zoom, tilts): "fast" (default: none), "auto" (when the first match has fewer than 50 inliers) or "thorough" (all). Needs the second photo as an image. */
  views?: "fast" | "auto" | "thorough";
  /** Seconds the views of one match may take (default 10); 0: no limit. */
  viewsBudget?: number;
  /** The views to try, in order; null (default): rotations, zoomed turns, then tilts. */
  viewsSchedule?: View[] | null;
  /** "thorough" screens its views with both photos at 512 px first, then tries the best at full size (default true, about a third of the time); false: every view at full size. */
  viewsCoarse?: boolean;
}
/** A synthesised view: turned counter-clockwise by `degrees`; zoomed (the network sees it `factor` times larger), then turned; or stretched `t` times along the direction `degrees`. */
export type View = { kind: "rotate"; degrees: number } | { kind: "zoom"; factor: number; degrees?: number } | { kind: "tilt"; t: number; degrees: number };
export interface CreateOptions extends Options {
  /** The weights file: bytes or a URL. */
  weights: Uint8Array | ArrayBuffer | string;
  /** A heads file from `ur2kid train` (default: the heads built in). */
  heads?: Uint8Array | ArrayBuffer | string;
  backend?: "auto" | "webgpu" | "cpu";
}
export interface ExtractTimings { preprocessMs: number; networkMs: number; detectMs: number; describeMs: number; totalMs: number }
export interface Features {
  width: number;
  height: number;
  /** x,y interleaved, original pixels (origin at the centre of the top-left pixel). */
  keypoints: Float32Array;
  scores: Float32Array;
  /** keypoints x descriptorDim, rows L2-normalised. */
  descriptors: Float32Array;
  descriptorDim: number;
  global: Float32Array;
  timings: ExtractTimings;
  /** Dense maps for match-time refinement, coarse to fine; pass back unchanged (or drop them to match without refinement). */
  dense?: { data: Float32Array; channels: number; height: number; width: number; stride: number; scale: Float64Array }[];
}
/** Options for this call on top of the matcher's (those of extraction apply to images passed here). */
export interface MatchOptions extends Options {
  /** Called as each synthesised view starts; an exception thrown here stops the match with it. */
  onView?: (progress: ViewProgress) => void;
}
/** Where a match with views stands as it starts a view. */
export interface ViewProgress {
  /** The view about to be tried; with `aligning`, the view whose match aligns the pair (`null`: the photo as it is). */
  view: View | null;
  /** The try is one photo warped onto the other by the best match so far. */
  aligning: boolean;
  /** The view's place in the schedule, from 1. */
  index: number;
  /** The schedule's length as it stands: it may still grow, and "auto" stops at the first confident view. */
  planned: number;
  /** Inliers of the best match so far (the photo as it is included). */
  bestInliers: number;
  elapsedMs: number;
}
export interface MatchResult {
  width0: number; height0: number; width1: number; height1: number;
  keypoints0: Float32Array;
  keypoints1: Float32Array;
  /** i0,j0,i1,j1,...: indices into keypoints0 and keypoints1. */
  matches: Uint32Array;
  /** x,y per match: where it lands in the second image after refinement. */
  points1: Float32Array;
  similarity: Float32Array;
  /** 1 for the matches the model accepts. */
  inliers: Uint8Array;
  numInliers: number;
  /** Inliers among the mutual nearest neighbours alone: the verdict's evidence. `numInliers` also counts the matches that `densify` found where the model puts them. */
  mutualInliers: number;
  model: { kind: "fundamental" | "homography"; matrix: Float64Array } | null;
  /** Cosine similarity of the global descriptors. */
  retrievalScore: number;
  /** Same place or not, from the retrieval score and the inliers together (calibrated with the heads). */
  samePlace: boolean;
  timings: { extract0: ExtractTimings | null; extract1: ExtractTimings | null; matchMs: number; verifyMs: number; viewsMs: number };
  /** The view of the second photo that won (`null`: the photo as it is); keypoints1, points1 and the model are in its own pixels either way. */
  view: View | null;
  /** Whether one photo was then warped onto the other by that view's match, and the match made again. */
  aligned: boolean;
  viewsTried: number;
}
export interface IndexOptions {
  /** Bits a descriptor component is kept in: 8 (default) or 4 (half the size, re-ranking a little worse). */
  descriptorBits?: 4 | 8;
}
export interface SearchOptions {
  /** Hits returned, best first (default 10). */
  top?: number;
  /** The first hits re-ranked by verified local matches; 0: global descriptor only (default 20). */
  rerank?: number;
}
export interface SearchHit {
  id: string;
  /** Cosine similarity of the global descriptors. */
  score: number;
  /** Verified inliers with the query (RANSAC fundamental matrix), for re-ranked hits. */
  inliers: number | null;
  reranked: boolean;
  /** The same-place verdict, for re-ranked hits. */
  samePlace: boolean | null;
}
export interface Added { id: string; width: number; height: number; numKeypoints: number; timings: ExtractTimings | null }
"#;

unsafe extern "C" {
    /// Synthesised by wasm-ld: runs the static constructors (`inventory`'s, from burn's stack).
    fn __wasm_call_ctors();
}

/// Unless an export calls the constructors itself, wasm-ld wraps every export in a call to
/// them: 0.2-15 ms on each call from JavaScript (a getter, each poll of a future). Once, from
/// the start function and from `Matcher.create` (test harnesses may skip the start function;
/// cubecl's WebGPU kernels need the registrations).
fn run_constructors_once() {
    static DONE: std::sync::Once = std::sync::Once::new();
    DONE.call_once(|| unsafe { __wasm_call_ctors() });
}

#[wasm_bindgen(start)]
fn start() {
    run_constructors_once();
    // Only diagnostics: every expected failure is returned as an Error, not a panic.
    console_error_panic_hook::set_once();
}

/// `probeImage(bytes, maxPixels?)`: the format and size of an encoded photo from its header
/// alone, or an exception saying why it would be refused (unknown format, too small, more
/// pixels than `maxPixels`), so that a page can refuse a decompression bomb before the
/// browser decodes it.
#[wasm_bindgen(js_name = probeImage, unchecked_return_type = "{ format: string; width: number; height: number }")]
pub fn probe_image(bytes: &[u8], max_pixels: Option<f64>) -> std::result::Result<JsValue, JsValue> {
    let max_pixels = max_pixels.map_or(crate::image::DEFAULT_MAX_PIXELS, |m| m.max(0.0) as u64);
    let (format, width, height) = crate::image::probe(bytes).map_err(js_error)?;
    crate::image::check_size(width, height, max_pixels).map_err(js_error)?;
    let o = Object::new();
    set(&o, "format", format!("{format:?}").to_lowercase());
    set(&o, "width", width);
    set(&o, "height", height);
    Ok(o.into())
}

/// `await autoPicksWebgpu()`: whether `backend: "auto"` runs on WebGPU here (a hardware
/// adapter), so that a page can load the threaded CPU build instead when it would not.
#[wasm_bindgen(js_name = autoPicksWebgpu)]
pub async fn auto_picks_webgpu() -> bool {
    Backend::new(BackendChoice::Auto).await.is_ok_and(|b| b.kind != "cpu")
}

/// Extracts features from photos and matches them, on WebGPU or the CPU.
#[wasm_bindgen]
pub struct Matcher {
    inner: Rc<Inner>,
}

struct Inner {
    engine: Ur2kid,
    backend: Backend,
}

fn js_error(e: Error) -> JsValue {
    js_sys::Error::new(&e.to_string()).into()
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
        #[wasm_bindgen(unchecked_param_type = "MatchOptions | undefined")] options: JsValue,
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
    /// An empty photo collection searched with this matcher's features;
    /// `{ descriptorBits: 4 }` keeps descriptors in half the space (default 8).
    #[wasm_bindgen(js_name = "createIndex")]
    pub fn create_index(
        &self,
        #[wasm_bindgen(unchecked_param_type = "IndexOptions | undefined")] options: JsValue,
    ) -> std::result::Result<Index, JsValue> {
        let mut bits = 8;
        let pairs = if options.is_undefined() || options.is_null() {
            Vec::new()
        } else {
            option_pairs(&options, &[]).map_err(js_error)?
        };
        for (key, value) in pairs {
            match (key.as_str(), value.as_u64()) {
                ("descriptorBits", Some(b)) if b <= 255 => bits = b as u8,
                _ => {
                    return Err(js_error(Error::InvalidArgument(format!(
                        "createIndex: unknown or bad option `{key}`"
                    ))));
                }
            }
        }
        let index = retrieval::Index::with_descriptor_bits(bits).map_err(js_error)?;
        Ok(Index { index: Rc::new(RefCell::new(index)), matcher: self.inner.clone() })
    }
}

/// A photo collection: global search, re-ranked by verified local matches. Keeps per photo its
/// global descriptor and sparse features (8-bit descriptors), not the dense maps.
#[wasm_bindgen]
pub struct Index {
    /// Borrowed only between awaits, so that calls made while another one waits never clash.
    index: Rc<RefCell<retrieval::Index>>,
    matcher: Rc<Inner>,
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
        Ok(Index { index: Rc::new(RefCell::new(index)), matcher: matcher.inner.clone() })
    }

    /// The versioned binary form, for `Index.fromBytes`.
    #[wasm_bindgen(js_name = "toBytes")]
    pub fn to_bytes(&self) -> Uint8Array {
        Uint8Array::from(&self.index.borrow().to_bytes()[..])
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
    pub fn remove(&self, id: &str) -> bool {
        self.index.borrow_mut().remove(id)
    }

    /// Adds a photo (an image, or features from `extract`) under `id`, replacing one of the
    /// same id. A photo that fails leaves the index as it was.
    #[wasm_bindgen(unchecked_return_type = "Promise<Added>")]
    pub fn add(
        &self,
        #[wasm_bindgen(unchecked_param_type = "string")] id: JsValue,
        #[wasm_bindgen(unchecked_param_type = "ImageInput | Features")] image: JsValue,
    ) -> Promise {
        let (index, inner) = (self.index.clone(), self.matcher.clone());
        future_to_promise(async move {
            let id = id_of(&id).map_err(js_error)?;
            let config = inner.engine.config();
            let (f, extracted) =
                inner.features(&image, config).await.map(|(f, img)| (f, img.is_some())).map_err(js_error)?;
            index.borrow_mut().add(&id, &f.sparse, 0, config, &inner.engine.features_id(config)).map_err(js_error)?;
            let o = Object::new();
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
        #[wasm_bindgen(unchecked_param_type = "SearchOptions | undefined")] options: JsValue,
    ) -> Promise {
        let (index, inner) = (self.index.clone(), self.matcher.clone());
        future_to_promise(async move {
            let (top, rerank) = search_options(&options).map_err(js_error)?;
            index.borrow().expect_features(&inner.engine.features_id(inner.engine.config())).map_err(js_error)?;
            let (q, _) = inner.features(&query, inner.engine.config()).await.map_err(js_error)?;
            let shortlist = index.borrow().shortlist(&q.sparse.global, top, rerank).map_err(js_error)?;
            let hits = shortlist.rerank(&inner.engine, &q.sparse).await.map_err(js_error)?;
            Ok(hits.iter().map(hit_to_js).collect::<Array>().into())
        })
    }

    /// The sparse features of a photo (no dense maps), or undefined.
    #[wasm_bindgen(unchecked_return_type = "Features | undefined")]
    pub fn get(&self, id: &str) -> JsValue {
        match self.index.borrow().features(id) {
            Some(sparse) => {
                let o = features_to_js(&Features::from(sparse));
                let _ = Reflect::delete_property(&o, &"timings".into());
                o.into()
            }
            None => JsValue::UNDEFINED,
        }
    }
}

/// Whether a value is a features object (from `extract`) rather than an image.
fn is_features(value: &JsValue) -> bool {
    value.is_object() && Reflect::has(value, &"descriptors".into()).unwrap_or(false)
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
    for (key, value) in option_pairs(options, &[])? {
        let n = value.as_u64().filter(|&n| n <= u32::MAX as u64).ok_or_else(|| {
            Error::InvalidArgument(format!("search: `{key}` must be a non-negative integer, got {value}"))
        })? as usize;
        match key.as_str() {
            "top" => top = n,
            "rerank" => rerank = n,
            _ => return Err(Error::InvalidArgument(format!("search: unknown option `{key}` (top, rerank)"))),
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

impl Inner {
    async fn extract(&self, image: &JsValue, config: &Config) -> Result<Features> {
        let img = decode(image, config.max_pixels).await?;
        self.engine.extract_with(&img, config).await
    }

    /// Features given as a plain object, or extracted here from an image (then returned too).
    async fn features(&self, value: &JsValue, config: &Config) -> Result<(Features, Option<::image::RgbImage>)> {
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
        let (fb, vm) = if is_features(b) {
            if config.views != ViewMode::Fast {
                return Err(Error::InvalidArgument(
                    "`views` needs the second photo as an image: its features cannot be turned or tilted".into(),
                ));
            }
            let fb = features_from_js(b)?;
            let result = self.engine.match_with(&fa, &fb, &config).await?;
            let mut vm = ViewMatch::as_is(result, fa.sparse.clone(), fb.sparse.clone());
            self.engine.densify_view(&mut vm, &fa, &fb, &config);
            (fb, vm)
        } else {
            let img = decode(b, config.max_pixels).await?;
            let fb = self.engine.extract_with(&img, &config).await?;
            let report = |p: &ViewProgress| -> Result<()> {
                let Some(f) = &on_view else { return Ok(()) };
                let value = serde_wasm_bindgen::to_value(p).unwrap_or(JsValue::NULL);
                f.call1(&JsValue::NULL, &value)
                    .map(drop)
                    .map_err(|e| Error::Stopped(format!("onView: {}", describe(&e))))
            };
            let vm = self.engine.match_views_reporting(&fa, a_image.as_ref(), &fb, &img, &config, report).await?;
            (fb, vm)
        };
        Ok(match_to_js(&fa, &fb, &vm, extracted_a, !is_features(b)).into())
    }
}

/// The options of an options object as `(key, JSON value)` pairs for `Config::apply`, but
/// those in `skip` (read by hand: serde would walk the large weights array too).
fn option_pairs(options: &JsValue, skip: &[&str]) -> Result<Vec<(String, serde_json::Value)>> {
    if !options.is_object() {
        return Err(Error::InvalidArgument("options must be an object".into()));
    }
    let mut pairs = Vec::new();
    for key in Object::keys(options.unchecked_ref::<Object>()).iter() {
        let key = key.as_string().unwrap_or_default();
        if skip.contains(&key.as_str()) {
            continue;
        }
        let value = Reflect::get(options, &key.as_str().into()).unwrap_or(JsValue::UNDEFINED);
        if value.is_undefined() {
            continue;
        }
        let value: serde_json::Value =
            serde_wasm_bindgen::from_value(value).map_err(|e| Error::InvalidArgument(format!("`{key}`: {e}")))?;
        pairs.push((key, value));
    }
    Ok(pairs)
}

async fn weight_bytes(weights: JsValue, what: &str) -> Result<Vec<u8>> {
    if let Some(url) = weights.as_string() {
        let resp = fetch(&url).await?;
        let buf = JsFuture::from(resp.array_buffer().map_err(|e| Error::Weights(format!("{url}: {}", describe(&e))))?)
            .await
            .map_err(|e| Error::Weights(format!("{url}: {}", describe(&e))))?;
        return Ok(Uint8Array::new(&buf).to_vec());
    }
    if let Some(bytes) = bytes_of(&weights) {
        return Ok(bytes);
    }
    Err(Error::InvalidArgument(format!("{what}: expected a Uint8Array, an ArrayBuffer or a URL")))
}

/// `fetch` from a window, a worker or node alike.
async fn fetch(url: &str) -> Result<web_sys::Response> {
    let global = js_sys::global();
    let fetch = Reflect::get(&global, &"fetch".into())
        .ok()
        .and_then(|f| f.dyn_into::<js_sys::Function>().ok())
        .ok_or_else(|| Error::Weights("this environment has no fetch; pass the weights as bytes".into()))?;
    let promise = fetch.call1(&global, &url.into()).map_err(|e| Error::Weights(format!("{url}: {}", describe(&e))))?;
    let resp: web_sys::Response = JsFuture::from(Promise::from(promise))
        .await
        .map_err(|e| Error::Weights(format!("cannot download {url}: {}", describe(&e))))?
        .unchecked_into();
    if !resp.ok() {
        return Err(Error::Weights(format!("cannot download {url}: HTTP {}", resp.status())));
    }
    Ok(resp)
}

fn describe(e: &JsValue) -> String {
    e.dyn_ref::<js_sys::Error>()
        .map(|e| String::from(e.message()))
        .or_else(|| e.as_string())
        .unwrap_or_else(|| format!("{e:?}"))
}

fn bytes_of(value: &JsValue) -> Option<Vec<u8>> {
    if let Some(a) = value.dyn_ref::<Uint8Array>() {
        return Some(a.to_vec());
    }
    if let Some(b) = value.dyn_ref::<js_sys::ArrayBuffer>() {
        return Some(Uint8Array::new(b).to_vec());
    }
    None
}

async fn decode(value: &JsValue, max_pixels: u64) -> Result<::image::RgbImage> {
    if let Some(bytes) = bytes_of(value) {
        return crate::image::decode_with(&bytes, max_pixels);
    }
    if let Some(blob) = value.dyn_ref::<web_sys::Blob>() {
        let buf = JsFuture::from(blob.array_buffer())
            .await
            .map_err(|e| Error::Decode(format!("cannot read the Blob: {}", describe(&e))))?;
        return crate::image::decode_with(&Uint8Array::new(&buf).to_vec(), max_pixels);
    }
    if let Some(data) = value.dyn_ref::<web_sys::ImageData>() {
        return crate::image::from_rgba(data.width(), data.height(), &data.data(), max_pixels);
    }
    if let Some(bitmap) = value.dyn_ref::<web_sys::ImageBitmap>() {
        return bitmap_pixels(bitmap, max_pixels);
    }
    Err(Error::InvalidArgument(
        "image: expected encoded bytes (Uint8Array, ArrayBuffer, Blob), ImageData or ImageBitmap".into(),
    ))
}

fn bitmap_pixels(bitmap: &web_sys::ImageBitmap, max_pixels: u64) -> Result<::image::RgbImage> {
    let (w, h) = (bitmap.width(), bitmap.height());
    crate::image::check_size(w, h, max_pixels)?;
    let fail = |e: JsValue| Error::Decode(format!("ImageBitmap: {}", describe(&e)));
    let canvas = web_sys::OffscreenCanvas::new(w, h).map_err(fail)?;
    let ctx: web_sys::OffscreenCanvasRenderingContext2d = canvas
        .get_context("2d")
        .map_err(fail)?
        .ok_or_else(|| Error::Decode("ImageBitmap: no 2d context".into()))?
        .unchecked_into();
    ctx.draw_image_with_image_bitmap(bitmap, 0.0, 0.0).map_err(fail)?;
    let data = ctx.get_image_data(0.0, 0.0, w as f64, h as f64).map_err(fail)?;
    crate::image::from_rgba(w, h, &data.data(), max_pixels)
}

fn set(obj: &Object, key: &str, value: impl Into<JsValue>) {
    // Cannot fail on a plain object.
    let _ = Reflect::set(obj, &key.into(), &value.into());
}

fn flat_points(points: &[[f32; 2]]) -> Float32Array {
    Float32Array::from(points.as_flattened())
}

fn timings_to_js(t: &ExtractTimings) -> Object {
    let o = Object::new();
    set(&o, "preprocessMs", t.preprocess_ms);
    set(&o, "networkMs", t.network_ms);
    set(&o, "detectMs", t.detect_ms);
    set(&o, "describeMs", t.describe_ms);
    set(&o, "totalMs", t.total_ms);
    o
}

fn features_to_js(f: &Features) -> Object {
    let o = Object::new();
    let s = &f.sparse;
    set(&o, "width", s.width);
    set(&o, "height", s.height);
    set(&o, "keypoints", flat_points(&s.keypoints));
    set(&o, "scores", Float32Array::from(&s.scores[..]));
    set(&o, "descriptors", Float32Array::from(&s.descriptors[..]));
    set(&o, "descriptorDim", s.descriptor_dim as u32);
    set(&o, "global", Float32Array::from(&s.global[..]));
    set(&o, "timings", timings_to_js(&f.timings));
    let levels = Array::new();
    for fine in &f.dense {
        let m = Object::new();
        set(&m, "data", Float32Array::from(&fine.data[..]));
        set(&m, "channels", fine.channels as u32);
        set(&m, "height", fine.height as u32);
        set(&m, "width", fine.width as u32);
        set(&m, "stride", fine.stride as u32);
        set(&m, "scale", Float64Array::from(&fine.scale[..]));
        levels.push(&m);
    }
    set(&o, "dense", levels);
    o
}

fn get(obj: &JsValue, key: &str) -> Result<JsValue> {
    Reflect::get(obj, &key.into())
        .ok()
        .filter(|v| !v.is_undefined() && !v.is_null())
        .ok_or_else(|| Error::InvalidArgument(format!("features: `{key}` is missing")))
}

fn get_u32(obj: &JsValue, key: &str) -> Result<u32> {
    get(obj, key)?
        .as_f64()
        .filter(|v| v.fract() == 0.0 && *v >= 0.0 && *v <= u32::MAX as f64)
        .map(|v| v as u32)
        .ok_or_else(|| Error::InvalidArgument(format!("features: `{key}` must be a non-negative integer")))
}

fn get_f32s(obj: &JsValue, key: &str) -> Result<Vec<f32>> {
    get(obj, key)?
        .dyn_into::<Float32Array>()
        .map(|a| a.to_vec())
        .map_err(|_| Error::InvalidArgument(format!("features: `{key}` must be a Float32Array")))
}

/// The inverse of [`features_to_js`], checking every size so that bad input is an error.
fn features_from_js(o: &JsValue) -> Result<Features> {
    let bad = |m: String| Error::InvalidArgument(format!("features: {m}"));
    let keypoints = get_f32s(o, "keypoints")?;
    if keypoints.len() % 2 != 0 {
        return Err(bad("`keypoints` must hold x,y pairs".into()));
    }
    let keypoints: Vec<[f32; 2]> = keypoints.chunks_exact(2).map(|p| [p[0], p[1]]).collect();
    let n = keypoints.len();
    let descriptor_dim = get_u32(o, "descriptorDim")? as usize;
    let descriptors = get_f32s(o, "descriptors")?;
    // Sizes and values are checked by `SparseFeatures::check` below.
    let scores = get_f32s(o, "scores").unwrap_or_else(|_| vec![0.0; n]);
    let mut dense = Vec::new();
    if let Ok(levels) = Reflect::get(o, &"dense".into())
        && !levels.is_undefined()
        && !levels.is_null()
    {
        let levels = levels.dyn_into::<Array>().map_err(|_| bad("`dense` must be an array".into()))?;
        for m in levels.iter() {
            let data = get_f32s(&m, "data")?;
            let (channels, height, width) =
                (get_u32(&m, "channels")? as usize, get_u32(&m, "height")? as usize, get_u32(&m, "width")? as usize);
            let stride = get_u32(&m, "stride")? as usize;
            let scale = get(&m, "scale")?
                .dyn_into::<Float64Array>()
                .map(|a| a.to_vec())
                .ok()
                .filter(|s| s.len() == 2)
                .ok_or_else(|| bad("`dense.scale` must be a Float64Array of 2".into()))?;
            if data.len() != channels * height * width || !stride.is_power_of_two() {
                return Err(bad("`dense.data` does not match its shape".into()));
            }
            dense.push(FineMap { data, channels, height, width, stride, scale: [scale[0], scale[1]] });
        }
    }
    let sparse = SparseFeatures {
        width: get_u32(o, "width")?,
        height: get_u32(o, "height")?,
        keypoints,
        scores,
        descriptors,
        descriptor_dim,
        global: get_f32s(o, "global")?,
    };
    sparse.check()?;
    Ok(Features { sparse, dense, timings: ExtractTimings::default() })
}

fn match_to_js(a: &Features, b: &Features, vm: &ViewMatch, extracted_a: bool, extracted_b: bool) -> Object {
    let r = &vm.result;
    let o = Object::new();
    set(&o, "width0", a.sparse.width);
    set(&o, "height0", a.sparse.height);
    set(&o, "width1", b.sparse.width);
    set(&o, "height1", b.sparse.height);
    set(&o, "keypoints0", flat_points(&vm.a.keypoints));
    set(&o, "keypoints1", flat_points(&vm.b.keypoints));
    set(&o, "matches", Uint32Array::from(r.matches.as_flattened()));
    set(&o, "points1", flat_points(&r.points1));
    set(&o, "similarity", Float32Array::from(&r.similarity[..]));
    let inliers: Vec<u8> = r.inliers.iter().map(|&b| b as u8).collect();
    set(&o, "inliers", Uint8Array::from(&inliers[..]));
    set(&o, "numInliers", r.num_inliers as u32);
    set(&o, "mutualInliers", r.mutual_inliers as u32);
    let model: JsValue = match &r.model {
        Some(m) => {
            let mo = Object::new();
            set(&mo, "kind", r.model_kind.name());
            set(&mo, "matrix", Float64Array::from(&m[..]));
            mo.into()
        }
        None => JsValue::NULL,
    };
    set(&o, "model", model);
    set(&o, "retrievalScore", r.retrieval_score);
    set(&o, "samePlace", r.same_place);
    let timings = Object::new();
    let extract_timings = |f: &Features, extracted: bool| -> JsValue {
        if extracted { timings_to_js(&f.timings).into() } else { JsValue::NULL }
    };
    set(&timings, "extract0", extract_timings(a, extracted_a));
    set(&timings, "extract1", extract_timings(b, extracted_b));
    set(&timings, "matchMs", r.match_ms);
    set(&timings, "verifyMs", r.verify_ms);
    set(&timings, "viewsMs", vm.views_ms);
    set(&o, "timings", timings);
    let view = vm.view.map_or(JsValue::NULL, |v| serde_wasm_bindgen::to_value(&v).unwrap_or(JsValue::NULL));
    set(&o, "view", view);
    set(&o, "aligned", vm.aligned);
    set(&o, "viewsTried", vm.views_tried as u32);
    o
}
