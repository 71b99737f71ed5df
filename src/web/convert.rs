//! Features and results as plain JavaScript objects with typed arrays (they cross
//! `postMessage` unchanged), and back, every size checked.

use js_sys::{Array, Float32Array, Float64Array, Object, Reflect, Uint8Array, Uint32Array};
use wasm_bindgen::JsCast;
use wasm_bindgen::prelude::*;

use crate::features::refine::FineMap;
use crate::types::{ExtractTimings, Features, SparseFeatures};
use crate::views::ViewMatch;
use crate::{Error, Result};

/// Whether a value is a features object (from `extract`) rather than an image.
pub(super) fn is_features(value: &JsValue) -> bool {
    value.is_object() && Reflect::has(value, &"descriptors".into()).unwrap_or(false)
}

/// The options of an options object as `(key, JSON value)` pairs for `Config::apply`, but
/// those in `skip` (read by hand: serde would walk the large weights array too).
pub(super) fn option_pairs(options: &JsValue, skip: &[&str]) -> Result<Vec<(String, serde_json::Value)>> {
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

pub(super) fn set(obj: &Object, key: &str, value: impl Into<JsValue>) {
    // Cannot fail on a plain object.
    let _ = Reflect::set(obj, &key.into(), &value.into());
}

fn flat_points(points: &[[f32; 2]]) -> Float32Array {
    Float32Array::from(points.as_flattened())
}

pub(super) fn timings_to_js(t: &ExtractTimings) -> Object {
    let o = Object::new();
    set(&o, "preprocessMs", t.preprocess_ms);
    set(&o, "networkMs", t.network_ms);
    set(&o, "detectMs", t.detect_ms);
    set(&o, "describeMs", t.describe_ms);
    set(&o, "totalMs", t.total_ms);
    o
}

pub(super) fn features_to_js(f: &Features) -> Object {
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
pub(super) fn features_from_js(o: &JsValue) -> Result<Features> {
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

pub(super) fn match_to_js(a: &Features, b: &Features, vm: &ViewMatch, extracted_a: bool, extracted_b: bool) -> Object {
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
