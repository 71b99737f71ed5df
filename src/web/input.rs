//! What JavaScript hands in: images (bytes, `Blob`, `ImageData`, `ImageBitmap`) and weights
//! (bytes or a URL).

use js_sys::{Promise, Reflect, Uint8Array};
use wasm_bindgen::JsCast;
use wasm_bindgen::prelude::*;
use wasm_bindgen_futures::JsFuture;

use crate::{Error, Result};

pub(super) async fn weight_bytes(weights: JsValue, what: &str) -> Result<Vec<u8>> {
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

pub(super) fn describe(e: &JsValue) -> String {
    e.dyn_ref::<js_sys::Error>()
        .map(|e| String::from(e.message()))
        .or_else(|| e.as_string())
        .unwrap_or_else(|| format!("{e:?}"))
}

pub(super) fn bytes_of(value: &JsValue) -> Option<Vec<u8>> {
    if let Some(a) = value.dyn_ref::<Uint8Array>() {
        return Some(a.to_vec());
    }
    if let Some(b) = value.dyn_ref::<js_sys::ArrayBuffer>() {
        return Some(Uint8Array::new(b).to_vec());
    }
    None
}

pub(super) async fn decode(value: &JsValue, max_pixels: u64) -> Result<::image::RgbImage> {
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
        return drawn_pixels(bitmap, bitmap.width(), bitmap.height(), max_pixels);
    }
    if let Some((w, h)) = video_frame_size(value) {
        return drawn_pixels(value, w, h, max_pixels);
    }
    Err(Error::InvalidArgument(
        "image: expected encoded bytes (Uint8Array, ArrayBuffer, Blob), ImageData, ImageBitmap or VideoFrame".into(),
    ))
}

/// A `VideoFrame`'s display size (web-sys has the type only behind its unstable APIs).
fn video_frame_size(value: &JsValue) -> Option<(u32, u32)> {
    let class = Reflect::get(&js_sys::global(), &"VideoFrame".into()).ok()?;
    let constructor = value.is_object().then(|| Reflect::get(value, &"constructor".into()).ok()).flatten()?;
    if class.is_undefined() || !js_sys::Object::is(&constructor, &class) {
        return None;
    }
    let size = |key: &str| Reflect::get(value, &key.into()).ok()?.as_f64().map(|v| v as u32);
    Some((size("displayWidth")?, size("displayHeight")?))
}

/// The pixels of a canvas image source (`ImageBitmap`, `VideoFrame`) of `w` x `h`.
fn drawn_pixels(source: &JsValue, w: u32, h: u32, max_pixels: u64) -> Result<::image::RgbImage> {
    crate::image::check_size(w, h, max_pixels)?;
    let fail = |e: JsValue| Error::Decode(format!("frame: {}", describe(&e)));
    let canvas = web_sys::OffscreenCanvas::new(w, h).map_err(fail)?;
    let ctx: web_sys::OffscreenCanvasRenderingContext2d = canvas
        .get_context("2d")
        .map_err(fail)?
        .ok_or_else(|| Error::Decode("frame: no 2d context".into()))?
        .unchecked_into();
    let draw = Reflect::get(&ctx, &"drawImage".into()).map_err(fail)?.unchecked_into::<js_sys::Function>();
    draw.call3(&ctx, source, &0.0.into(), &0.0.into()).map_err(fail)?;
    let data = ctx.get_image_data(0.0, 0.0, w as f64, h as f64).map_err(fail)?;
    crate::image::from_rgba(w, h, &data.data(), max_pixels)
}
