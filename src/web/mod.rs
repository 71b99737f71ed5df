//! The JavaScript API (the npm package): a thin wasm-bindgen shell over [`Ur2kid`].
//! Results are plain objects with typed arrays, so they cross `postMessage` unchanged.
//!
//! [`Matcher`] (`matcher`) extracts and matches, [`Index`] (`index`) searches a collection,
//! [`Tracker`] (`track`) follows a photo through a camera's frames;
//! `convert` turns results into plain objects and back, `input` reads images and weights,
//! `http` reads an index file from a server by ranges; the
//! TypeScript declarations are in `types.d.ts`.

mod convert;
mod http;
mod index;
mod input;
mod matcher;
mod track;

use js_sys::Object;
use wasm_bindgen::prelude::*;

pub use index::Index;
pub use matcher::Matcher;
pub use track::Tracker;

use crate::Error;
use crate::backend::{Backend, BackendChoice};
use convert::set;

/// `await initThreadPool(n)` before `Matcher.create`: the threaded build's rayon pool of `n` Web
/// Workers (the page must be cross-origin isolated for the shared memory).
#[cfg(feature = "threads")]
pub use wasm_bindgen_rayon::init_thread_pool;

#[wasm_bindgen(typescript_custom_section)]
const TYPES: &str = include_str!("types.d.ts");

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
    DONE.call_once(|| {
        // SAFETY: wasm-ld's constructor function, run once (the `Once`) before anything it
        // registers is looked up.
        unsafe { __wasm_call_ctors() }
    });
}

#[wasm_bindgen(start)]
fn start() {
    run_constructors_once();
    // Only diagnostics: every expected failure is returned as an Error, not a panic.
    console_error_panic_hook::set_once();
}

/// `confidentInliers()`: inliers at which a match needs no synthesised views
/// ([`crate::config::CONFIDENT_INLIERS`]); below it, or not the same place, views may help.
#[wasm_bindgen(js_name = confidentInliers)]
pub fn confident_inliers() -> u32 {
    crate::config::CONFIDENT_INLIERS as u32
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

/// An exception JavaScript can branch on: `name` "Ur2kidError", `code` [`Error::code`], and
/// the message.
fn js_error(e: Error) -> JsValue {
    let error = js_sys::Error::new(&e.to_string());
    error.set_name("Ur2kidError");
    set(&error, "code", e.code());
    error.into()
}
