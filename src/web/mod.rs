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

/// `await warpOnto(image, homography, width, height)`: the photo warped by a homography onto a
/// `width` x `height` canvas (`homography` maps the canvas's pixels to the photo's: a match's
/// `model.matrix` warps its second photo onto the first), transparent outside, as
/// `{ width, height, data }` (RGBA, for `new ImageData`).
#[wasm_bindgen(js_name = warpOnto, unchecked_return_type = "Promise<{ width: number; height: number; data: Uint8ClampedArray }>")]
pub fn warp_onto(
    #[wasm_bindgen(unchecked_param_type = "ImageInput")] image: JsValue,
    homography: Vec<f64>,
    width: u32,
    height: u32,
) -> js_sys::Promise {
    wasm_bindgen_futures::future_to_promise(async move {
        let h: [f64; 9] = homography.try_into().map_err(|_| {
            js_error(Error::InvalidArgument("warpOnto: the homography must be 9 numbers, row-major".into()))
        })?;
        if width == 0 || height == 0 {
            return Err(js_error(Error::InvalidArgument("warpOnto: the canvas has no size".into())));
        }
        let img = input::decode(&image, crate::image::DEFAULT_MAX_PIXELS).await.map_err(js_error)?;
        let warped = crate::image::warp::warp_homography(&img, &h, [width, height]).map_err(js_error)?;
        let mut rgba = ::image::DynamicImage::ImageRgb8(warped).to_rgba8();
        // Transparent where the photo is not, so that the warp can be laid over the first photo.
        let (w, h_img) = (img.width() as f64 - 0.5, img.height() as f64 - 0.5);
        for (x, y, px) in rgba.enumerate_pixels_mut() {
            let (x, y) = (x as f64, y as f64);
            let z = h[6] * x + h[7] * y + h[8];
            let (sx, sy) = ((h[0] * x + h[1] * y + h[2]) / z, (h[3] * x + h[4] * y + h[5]) / z);
            if z <= 1e-12 || !(-0.5..=w).contains(&sx) || !(-0.5..=h_img).contains(&sy) {
                px.0[3] = 0;
            }
        }
        let o = Object::new();
        set(&o, "width", width);
        set(&o, "height", height);
        set(&o, "data", js_sys::Uint8ClampedArray::from(rgba.as_raw().as_slice()));
        Ok(o.into())
    })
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
