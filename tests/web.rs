//! The JavaScript API, run as wasm under node and in headless Chromium (scripts/test-web).
//! Real weights and a real photo pair, embedded at build time by build.rs.
#![cfg(target_arch = "wasm32")]

use js_sys::{Float32Array, Object, Reflect, Uint8Array, Uint32Array};
use ur2kid::features::global::cosine;
use ur2kid::web::Matcher;
use wasm_bindgen::{JsCast, JsValue};
use wasm_bindgen_futures::JsFuture;
use wasm_bindgen_test::*;

mod fixtures {
    include!(concat!(env!("OUT_DIR"), "/fixtures.rs"));
}

// Floors for the dsc pair at max size 640.
const MIN_INLIERS: u32 = 150;
/// The trained FPN, whitened, scores held-out same-place pairs 0.56 in the median, other places
/// 0.08 (docs/training/verdict-pairs.csv); this pair 0.68 natively at 640.
const MIN_RETRIEVAL: f64 = 0.5;

fn fixture(f: Result<&'static [u8], &'static str>) -> JsValue {
    Uint8Array::from(f.unwrap_or_else(|e| panic!("{e}"))).into()
}

fn options(pairs: &[(&str, JsValue)]) -> JsValue {
    let o = Object::new();
    for (k, v) in pairs {
        Reflect::set(&o, &(*k).into(), v).unwrap();
    }
    o.into()
}

fn field(o: &JsValue, key: &str) -> JsValue {
    Reflect::get(o, &key.into()).unwrap()
}

fn num(o: &JsValue, key: &str) -> f64 {
    field(o, key).as_f64().unwrap_or_else(|| panic!("{key} is not a number"))
}

fn error_message(e: JsValue) -> String {
    e.dyn_into::<js_sys::Error>().map(|e| String::from(e.message())).expect("a JS Error")
}

/// The `code` of a library exception, which also has the name "Ur2kidError".
fn error_code(e: &JsValue) -> String {
    let name = e.dyn_ref::<js_sys::Error>().map(|e| String::from(e.name()));
    assert_eq!(name.as_deref(), Some("Ur2kidError"), "{e:?}");
    field(e, "code").as_string().expect("a code")
}

/// The message of a promise that must reject (without printing a large resolved value).
async fn rejection(what: &str, p: js_sys::Promise) -> String {
    match JsFuture::from(p).await {
        Ok(_) => panic!("{what}: resolved, expected an error"),
        Err(e) => error_message(e),
    }
}

async fn matcher(backend: &str) -> Result<Matcher, JsValue> {
    let opts =
        options(&[("weights", fixture(fixtures::WEIGHTS)), ("backend", backend.into()), ("maxSize", 640.into())]);
    Matcher::create(opts).await
}

fn in_browser() -> bool {
    Reflect::has(&js_sys::global(), &"document".into()).unwrap_or(false)
        || Reflect::has(&js_sys::global(), &"WorkerGlobalScope".into()).unwrap_or(false)
}

#[wasm_bindgen_test]
async fn cpu_matcher_matches_the_pair() {
    let m = matcher("cpu").await.expect("create");
    assert_eq!(m.backend(), "cpu");
    // The one-thread build (tests/e2e/threads.mjs checks the threaded one).
    assert_eq!(m.threads(), 1);
    assert!(m.adapter().contains("1 thread"), "{}", m.adapter());
    let r = JsFuture::from(m.match_(fixture(fixtures::PHOTO_A), fixture(fixtures::PHOTO_B), JsValue::UNDEFINED))
        .await
        .expect("match");
    let inliers = num(&r, "numInliers") as u32;
    let score = num(&r, "retrievalScore");
    web_sys::console::log_1(&format!("cpu: {inliers} inliers, retrieval {score:.3}").into());
    assert!(inliers >= MIN_INLIERS, "{inliers} inliers < {MIN_INLIERS}");
    assert!(score >= MIN_RETRIEVAL, "retrieval score {score}");
    assert_eq!(field(&r, "samePlace").as_bool(), Some(true), "the verdict on the sample pair");
    let keys: Vec<String> = Object::keys(r.unchecked_ref::<Object>()).iter().filter_map(|k| k.as_string()).collect();
    let listed: Vec<&str> = ur2kid::output::MATCH_FIELDS.iter().map(|f| f.js).collect();
    assert_eq!(keys, listed, "the object's fields are the table's (output::MATCH_FIELDS), in its order");

    // Keypoints are in original pixels of the 1000-ish wide photo, not the 640 network input.
    let k0: Float32Array = field(&r, "keypoints0").dyn_into().unwrap();
    let width0 = num(&r, "width0") as f32;
    let max_x = k0.to_vec().chunks(2).map(|p| p[0]).fold(0f32, f32::max);
    assert!(width0 > 640.0 && max_x > 640.0 && max_x < width0, "max x {max_x} of {width0}");
    let matches: Uint32Array = field(&r, "matches").dyn_into().unwrap();
    let inlier_flags: Uint8Array = field(&r, "inliers").dyn_into().unwrap();
    assert_eq!(matches.length(), 2 * inlier_flags.length());
    assert_eq!(inlier_flags.to_vec().iter().map(|&f| f as u32).sum::<u32>(), inliers);
    assert_eq!(field(&field(&r, "model"), "kind").as_string().as_deref(), Some("fundamental"));
    // The verdict's evidence, counted before the search where the model puts matches.
    let mutual = num(&r, "mutualInliers") as u32;
    assert!(mutual > 0 && mutual <= inliers, "{mutual} mutual of {inliers}");

    // An unrelated photo scores lower and verifies far fewer matches.
    let u = JsFuture::from(m.match_(fixture(fixtures::PHOTO_A), fixture(fixtures::UNRELATED), JsValue::UNDEFINED))
        .await
        .expect("match unrelated");
    assert!(num(&u, "retrievalScore") < score);
    assert!((num(&u, "numInliers") as u32) < inliers / 3);
    assert_eq!(num(&u, "numInliers"), num(&u, "mutualInliers"), "no search without the verdict");
    assert_eq!(field(&r, "samePlace").as_bool(), Some(true));
    assert_eq!(field(&u, "samePlace").as_bool(), Some(false));
}

#[wasm_bindgen_test]
async fn views_turn_the_second_photo_back() {
    let m = matcher("cpu").await.expect("create");
    let b = image::load_from_memory(fixtures::PHOTO_B.unwrap()).expect("decode").to_rgb8();
    let mut png = Vec::new();
    image::imageops::rotate90(&b).write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
    let turned: JsValue = Uint8Array::from(&png[..]).into();
    let auto = options(&[("views", "auto".into()), ("viewsBudget", 0.into())]);
    let fast = JsFuture::from(m.match_(fixture(fixtures::PHOTO_A), turned.clone(), JsValue::UNDEFINED)).await.unwrap();
    let reports = js_sys::Array::new();
    let push = js_sys::Function::new_with_args("p", "this.push(p)").bind0(&reports);
    let reporting = options(&[("views", "auto".into()), ("viewsBudget", 0.into()), ("onView", push.into())]);
    let r = JsFuture::from(m.match_(fixture(fixtures::PHOTO_A), turned.clone(), reporting)).await.expect("match views");
    // Each view tried was announced as it started, the winner last.
    assert_eq!(reports.length() as f64, num(&r, "viewsTried"));
    let last = reports.get(reports.length() - 1);
    assert_eq!(num(&last, "index"), num(&r, "viewsTried"));
    assert!(num(&last, "planned") >= num(&last, "index") && num(&last, "bestInliers") >= 0.0);
    assert_eq!(num(&field(&last, "view"), "degrees"), 90.0);
    // A confident view is followed by the photos aligned by its match, announced as such.
    let aligned = field(&r, "aligned").as_bool().expect("`aligned` is a boolean");
    assert!(!aligned || field(&last, "aligning").as_bool() == Some(true), "aligned unannounced");
    // A callback that throws stops the match with its message.
    let stop = js_sys::Function::new_no_args("throw new Error('enough')");
    let stopping = options(&[("views", "auto".into()), ("onView", stop.into())]);
    let e = rejection("a throwing onView", m.match_(fixture(fixtures::PHOTO_A), turned.clone(), stopping)).await;
    assert!(e.contains("onView: enough"), "{e}");
    let e = rejection(
        "onView not a function",
        m.match_(fixture(fixtures::PHOTO_A), turned, options(&[("onView", 3.into())])),
    )
    .await;
    assert!(e.contains("`onView` must be a function"), "{e}");
    let (before, after) = (num(&fast, "numInliers") as u32, num(&r, "numInliers") as u32);
    web_sys::console::log_1(&format!("turned 90° clockwise: {before} inliers as it is, {after} with views").into());
    assert!(field(&fast, "view").is_null() && num(&fast, "viewsTried") == 0.0);
    let view = field(&r, "view");
    assert_eq!(field(&view, "kind").as_string().as_deref(), Some("rotate"));
    assert_eq!(num(&view, "degrees"), 90.0, "a quarter turn counter-clockwise undoes it");
    assert!(after >= MIN_INLIERS && after > 3 * before, "{after} inliers with views, {before} without");
    assert!(num(&r, "viewsTried") >= 1.0 && num(&field(&r, "timings"), "viewsMs") > 0.0);
    // Features cannot be turned: a clear error.
    let f = JsFuture::from(m.extract(fixture(fixtures::PHOTO_B))).await.unwrap();
    let e = rejection("views of features", m.match_(fixture(fixtures::PHOTO_A), f, auto)).await;
    assert!(e.contains("need photo B as an image"), "{e}");
}

#[wasm_bindgen_test]
async fn trained_heads_are_built_in_and_options_are_checked() {
    let m = matcher("cpu").await.expect("create");
    let teacher = JsFuture::from(m.extract(fixture(fixtures::PHOTO_A))).await.expect("extract");
    let with_student = options(&[
        ("weights", fixture(fixtures::WEIGHTS)),
        ("backend", "cpu".into()),
        ("maxSize", 640.into()),
        ("descriptor", "student".into()),
        ("global", "fpn".into()),
    ]);
    let s = Matcher::create(with_student).await.expect("create with the student");
    let student = JsFuture::from(s.extract(fixture(fixtures::PHOTO_A))).await.expect("extract");
    let (student_dim, teacher_dim) = (num(&student, "descriptorDim"), num(&teacher, "descriptorDim"));
    web_sys::console::log_1(&format!("student {student_dim}-d, teacher {teacher_dim}-d").into());
    assert_eq!(teacher_dim, 152.0, "stage 3 + stage 5 of Lite0");
    assert_eq!(student_dim, 128.0, "the shipped heads' student");
    // Teacher features cannot be matched against student ones; per-call options apply.
    let e = rejection("teacher against student", m.match_(teacher.clone(), student.clone(), JsValue::UNDEFINED)).await;
    assert!(e.contains("descriptor sizes differ"), "{e}");
    let as_student = options(&[("descriptor", "student".into())]);
    let r = JsFuture::from(m.match_(fixture(fixtures::PHOTO_B), student, as_student)).await.expect("per-call student");
    assert!(num(&r, "numInliers") as u32 >= MIN_INLIERS);
    for (key, value, named) in [
        ("maxKeypoints", JsValue::from(0), "max-keypoints"),
        ("localStride", JsValue::from(3), "local-stride"),
        ("ratio", JsValue::from(2.0), "ratio"),
        ("descriptor", JsValue::from("sift"), "descriptor"),
        ("colour", JsValue::from("red"), "colour"),
    ] {
        let e = rejection(key, m.match_(teacher.clone(), teacher.clone(), options(&[(key, value.clone())]))).await;
        assert!(e.contains(named), "{key}: {e}");
        let create = options(&[("weights", fixture(fixtures::WEIGHTS)), (key, value)]);
        let e = Matcher::create(create).await.err().expect("a bad option must fail");
        assert_eq!(error_code(&e), "invalid-option", "{key}");
        let e = error_message(e);
        assert!(e.contains(named), "{key}: {e}");
    }
}

#[wasm_bindgen_test]
async fn extracted_features_match_like_images() {
    let m = matcher("cpu").await.expect("create");
    let a = JsFuture::from(m.extract(fixture(fixtures::PHOTO_A))).await.expect("extract a");
    let b = JsFuture::from(m.extract(fixture(fixtures::PHOTO_B))).await.expect("extract b");
    let n = field(&a, "keypoints").dyn_into::<Float32Array>().unwrap().length() / 2;
    let dim = num(&a, "descriptorDim") as u32;
    assert!(n > 500, "{n} keypoints");
    assert_eq!(field(&a, "descriptors").dyn_into::<Float32Array>().unwrap().length(), n * dim);
    let from_features = JsFuture::from(m.match_(a.clone(), b, JsValue::UNDEFINED)).await.expect("match features");
    let from_images =
        JsFuture::from(m.match_(fixture(fixtures::PHOTO_A), fixture(fixtures::PHOTO_B), JsValue::UNDEFINED))
            .await
            .expect("match images");
    assert_eq!(num(&from_features, "numInliers"), num(&from_images, "numInliers"));
    assert!(field(&field(&from_features, "timings"), "extract0").is_null());

    // A homography can be asked for; broken feature objects are errors, not panics.
    let opts = options(&[("model", "homography".into())]);
    let h = JsFuture::from(m.match_(a.clone(), a.clone(), opts)).await.expect("self match");
    assert_eq!(field(&field(&h, "model"), "kind").as_string().as_deref(), Some("homography"));
    assert!(num(&h, "numInliers") as u32 >= n * 9 / 10);
    Reflect::set(&a, &"descriptorDim".into(), &7.into()).unwrap();
    let e = rejection("wrong descriptorDim", m.match_(a, fixture(fixtures::PHOTO_B), JsValue::UNDEFINED)).await;
    assert!(e.contains("descriptor"), "{e}");
}

#[wasm_bindgen_test]
async fn bad_input_throws_errors_with_messages() {
    let m = matcher("cpu").await.expect("create");
    let not_an_image = Uint8Array::from(&b"definitely not a JPEG"[..]).into();
    let e = JsFuture::from(m.extract(not_an_image)).await.err().expect("text bytes");
    assert_eq!(error_code(&e), "unsupported-image");
    let e = error_message(e);
    assert!(e.contains("not a supported image"), "{e}");
    let photo = fixtures::PHOTO_A.unwrap();
    let e = rejection("truncated JPEG", m.extract(Uint8Array::from(&photo[..photo.len() / 2]).into())).await;
    assert!(e.contains("truncated"), "{e}");
    let e = rejection("a number", m.extract(42.into())).await;
    assert!(e.contains("expected encoded bytes"), "{e}");

    let corrupt = options(&[("weights", Uint8Array::from(&[1u8, 2, 3][..]).into()), ("backend", "cpu".into())]);
    let e = Matcher::create(corrupt).await.err().expect("corrupt weights must fail");
    assert!(error_message(e).contains("weights"));
    let e = matcher("quantum").await.err().expect("unknown backend must fail");
    assert!(error_message(e).contains("unknown backend"));
    let e = Matcher::create(options(&[])).await.err().expect("no weights must fail");
    assert!(error_message(e).contains("weights"));
    if !in_browser() {
        let e = error_message(matcher("webgpu").await.err().expect("node has no WebGPU: forcing it must fail"));
        assert!(e.contains("WebGPU"), "{e}");
    }
}

#[wasm_bindgen_test]
async fn webgpu_agrees_with_cpu() {
    if !in_browser() {
        web_sys::console::log_1(&"webgpu_agrees_with_cpu: node has no WebGPU; checked in the browser run".into());
        return;
    }
    let gpu = matcher("webgpu").await.unwrap_or_else(|e| panic!("WebGPU in headless Chromium: {}", error_message(e)));
    assert_eq!(gpu.backend(), "webgpu");
    web_sys::console::log_1(&format!("webgpu adapter: {}", gpu.adapter()).into());
    let cpu = matcher("cpu").await.expect("cpu");
    let a = fixture(fixtures::PHOTO_A);
    let fg = JsFuture::from(gpu.extract(a.clone())).await.expect("gpu extract");
    let fc = JsFuture::from(cpu.extract(a)).await.expect("cpu extract");
    let global = |f: &JsValue| field(f, "global").dyn_into::<Float32Array>().unwrap().to_vec();
    let cos = cosine(&global(&fg), &global(&fc));
    assert!(cos > 0.999, "global descriptors differ: cosine {cos}");
    let kps = |f: &JsValue| field(f, "keypoints").dyn_into::<Float32Array>().unwrap().to_vec();
    let (kg, kc) = (kps(&fg), kps(&fc));
    let same = kg.chunks(2).filter(|p| kc.chunks(2).any(|q| (p[0] - q[0]).abs() < 0.5 && (p[1] - q[1]).abs() < 0.5));
    let share = same.count() as f32 / (kg.len() / 2).max(1) as f32;
    assert!(share > 0.95, "only {share} of WebGPU keypoints within 0.5 px of a CPU keypoint");
    let r = JsFuture::from(gpu.match_(fg, fixture(fixtures::PHOTO_B), JsValue::UNDEFINED)).await.expect("gpu match");
    assert!(num(&r, "numInliers") as u32 >= MIN_INLIERS);
}

#[wasm_bindgen_test]
async fn blob_image_bitmap_and_image_data_work_like_bytes() {
    if !in_browser() {
        web_sys::console::log_1(&"browser image types: checked in the browser run".into());
        return;
    }
    let m = matcher("cpu").await.expect("create");
    let bytes = fixture(fixtures::PHOTO_A);
    let make = js_sys::Function::new_with_args(
        "bytes",
        "const blob = new Blob([bytes], { type: 'image/jpeg' });
         return createImageBitmap(blob).then((bitmap) => {
           const ctx = new OffscreenCanvas(bitmap.width, bitmap.height).getContext('2d');
           ctx.drawImage(bitmap, 0, 0);
           return [blob, bitmap, ctx.getImageData(0, 0, bitmap.width, bitmap.height)];
         });",
    );
    let inputs = JsFuture::from(js_sys::Promise::from(make.call1(&JsValue::NULL, &bytes).unwrap())).await.unwrap();
    let reference = JsFuture::from(m.extract(bytes)).await.expect("bytes");
    let global = |f: &JsValue| field(f, "global").dyn_into::<Float32Array>().unwrap().to_vec();
    let count = |f: &JsValue| field(f, "keypoints").dyn_into::<Float32Array>().unwrap().length() as f64 / 2.0;
    for (name, input) in ["Blob", "ImageBitmap", "ImageData"].into_iter().zip(js_sys::Array::from(&inputs).iter()) {
        let f = JsFuture::from(m.extract(input)).await.unwrap_or_else(|e| panic!("{name}: {}", error_message(e)));
        assert_eq!(
            (num(&f, "width"), num(&f, "height")),
            (num(&reference, "width"), num(&reference, "height")),
            "{name}"
        );
        // The browser's JPEG decoder differs from the image crate's by a grey level here and there.
        let cos = cosine(&global(&f), &global(&reference));
        assert!(cos > 0.99, "{name}: global cosine {cos}");
        let ratio = count(&f) / count(&reference);
        assert!((0.9..=1.1).contains(&ratio), "{name}: {} keypoints against {}", count(&f), count(&reference));
    }
}

#[wasm_bindgen_test]
async fn index_adds_searches_reranks_and_round_trips() {
    use ur2kid::web::Index;
    let m = matcher("cpu").await.expect("create");
    let index = m.create_index(JsValue::UNDEFINED).expect("an index");
    assert!(m.create_index(options(&[("descriptorBits", 5.into())])).is_err(), "5-bit descriptors");
    let extract = |f| JsFuture::from(m.extract(fixture(f)));
    let (a, b, u) =
        (extract(fixtures::PHOTO_A).await, extract(fixtures::PHOTO_B).await, extract(fixtures::UNRELATED).await);
    let (a, b, u) = (a.expect("a"), b.expect("b"), u.expect("unrelated"));
    // An image is extracted with the matcher's options; features are taken as they are.
    let added = JsFuture::from(index.add("a.jpg".into(), fixture(fixtures::PHOTO_A))).await.expect("add an image");
    assert!(num(&added, "numKeypoints") > 500.0 && !field(&added, "timings").is_null());
    JsFuture::from(index.add("unrelated.jpg".into(), u.clone())).await.expect("add features");
    assert_eq!(index.size(), 2);

    let ids = |hits: &JsValue| -> Vec<String> {
        js_sys::Array::from(hits).iter().map(|h| field(&h, "id").as_string().unwrap()).collect()
    };
    let global_only = options(&[("rerank", 0.into())]);
    let hits = JsFuture::from(index.search(b.clone(), global_only.clone())).await.expect("search");
    assert_eq!(ids(&hits), ["a.jpg", "unrelated.jpg"]);
    let first = js_sys::Array::from(&hits).get(0);
    assert!(field(&first, "inliers").is_null() && field(&first, "reranked").as_bool() == Some(false));

    let reranked = JsFuture::from(index.search(b.clone(), JsValue::UNDEFINED)).await.expect("search and rerank");
    let best = js_sys::Array::from(&reranked).get(0);
    assert_eq!(field(&best, "id").as_string().as_deref(), Some("a.jpg"));
    assert!(num(&best, "inliers") as u32 >= MIN_INLIERS, "{} inliers", num(&best, "inliers"));
    assert_eq!(field(&best, "samePlace").as_bool(), Some(true));
    let other = js_sys::Array::from(&reranked).get(1);
    assert_eq!(field(&other, "samePlace").as_bool(), Some(false));

    // A failing add (bad bytes, a bad id) leaves the index as it was.
    let before = index.to_bytes().unwrap().to_vec();
    let bad = Uint8Array::from(&b"not a photo at all"[..]).into();
    let e = rejection("bad image", index.add("bad.jpg".into(), bad)).await;
    assert!(e.contains("not a supported image"), "{e}");
    let e = rejection("no id", index.add(JsValue::from(7), a.clone())).await;
    assert!(e.contains("id"), "{e}");
    assert_eq!(index.to_bytes().unwrap().to_vec(), before);
    let e = rejection("bad option", index.search(b.clone(), options(&[("top", (-1).into())]))).await;
    assert!(e.contains("top"), "{e}");

    // Saved and loaded, it answers alike; remove takes a photo out.
    let copy =
        Index::from_bytes(index.to_bytes().unwrap().into(), &m).unwrap_or_else(|e| panic!("{}", error_message(e)));
    assert_eq!(copy.ids(), ["a.jpg", "unrelated.jpg"]);
    let again = JsFuture::from(copy.search(b.clone(), global_only.clone())).await.expect("search the copy");
    let score = |hits: &JsValue, i| num(&js_sys::Array::from(hits).get(i), "score");
    assert!((score(&again, 0) - score(&hits, 0)).abs() < 1e-6);
    assert!(copy.get("a.jpg", None).unwrap().is_object() && copy.get("nope", None).unwrap().is_undefined());
    assert!(copy.remove("a.jpg").unwrap() && !copy.remove("a.jpg").unwrap() && !copy.has("a.jpg"));
    let left = JsFuture::from(copy.search(b.clone(), global_only)).await.expect("search after remove");
    assert_eq!(ids(&left), ["unrelated.jpg"]);
    assert_eq!(index.size(), 2, "the copy is independent");

    let bytes = index.to_bytes().unwrap().to_vec();
    let truncated = Uint8Array::from(&bytes[..bytes.len() - 9]).into();
    let e = Index::from_bytes(truncated, &m).err().expect("truncated");
    assert_eq!(error_code(&e), "damaged-file");
    let e = error_message(e);
    assert!(e.contains("truncated"), "{e}");
    // A matcher whose features do not compare (another block weight) refuses the index.
    let reweighed =
        options(&[("weights", fixture(fixtures::WEIGHTS)), ("backend", "cpu".into()), ("b2Weight", 0.5.into())]);
    let other = Matcher::create(reweighed).await.expect("create");
    let e = Index::from_bytes(index.to_bytes().unwrap().into(), &other).err().expect("other features");
    assert_eq!(error_code(&e), "other-extraction");
    let e = error_message(e);
    assert!(e.contains("another extraction"), "{e}");
    let mut newer = bytes.clone();
    newer[8] = 99;
    let e = error_message(Index::from_bytes(Uint8Array::from(&newer[..]).into(), &m).err().expect("version"));
    assert!(e.contains("version 99"), "{e}");
    records_the_caller_keeps(&m, [&a, &u], &b).await;
}

/// `createIndex({ records: "external" })`: `add` gives each photo's record and row, `search`
/// asks for the records of its hits, `Index.restore` reopens the index from the rows alone; a
/// wrong or missing record leaves its hit in global rank.
async fn records_the_caller_keeps(m: &Matcher, [a, u]: [&JsValue; 2], query: &JsValue) {
    use std::cell::RefCell;
    use std::collections::HashMap;
    use std::rc::Rc;
    use ur2kid::web::Index;
    use wasm_bindgen::closure::Closure;
    let index = m.create_index(options(&[("records", "external".into())])).expect("an external index");
    assert!(m.create_index(options(&[("records", "nowhere".into())])).is_err());
    let kept: Rc<RefCell<HashMap<String, (Uint8Array, Uint8Array)>>> = Default::default();
    for (id, f) in [("a.jpg", a), ("unrelated.jpg", u)] {
        let added = JsFuture::from(index.add(id.into(), f.clone())).await.expect("add");
        let part = |k| field(&added, k).dyn_into::<Uint8Array>().expect(k);
        kept.borrow_mut().insert(id.into(), (part("record"), part("row")));
    }
    assert!(index.get("a.jpg", None).unwrap().is_undefined(), "the record is the caller's");
    assert!(index.to_bytes().is_err(), "no file without the records");
    // `records(ids)`: what a store gives, or (`swap`) each photo the other's record.
    let search = |index: &Index, swap: bool| {
        let kept = kept.clone();
        let records = Closure::<dyn FnMut(js_sys::Array) -> js_sys::Promise>::new(move |ids: js_sys::Array| {
            let kept = kept.borrow();
            let pick = |id: String| {
                let other = if id == "a.jpg" { "unrelated.jpg" } else { "a.jpg" };
                kept.get(if swap { other } else { &id }).map_or(JsValue::UNDEFINED, |(r, _)| r.clone().into())
            };
            let out: JsValue = ids.iter().map(|id| pick(id.as_string().unwrap())).collect::<js_sys::Array>().into();
            js_sys::Promise::resolve(&out).unchecked_into::<js_sys::Promise>()
        });
        let opts = Object::new();
        Reflect::set(&opts, &"records".into(), records.as_ref()).unwrap();
        let found = JsFuture::from(index.search(query.clone(), opts.into()));
        async move {
            let hits = found.await.expect("search with the caller's records");
            drop(records);
            js_sys::Array::from(&hits)
                .iter()
                .map(|h| (field(&h, "id").as_string().unwrap(), field(&h, "inliers").as_f64()))
                .collect::<Vec<_>>()
        }
    };
    let hits = search(&index, false).await;
    assert_eq!(hits[0].0, "a.jpg");
    assert!(hits[0].1.is_some_and(|n| n as u32 >= MIN_INLIERS), "{hits:?}");
    let rows: js_sys::Array = kept
        .borrow()
        .iter()
        .map(|(id, (_, row))| JsValue::from(js_sys::Array::of2(&JsValue::from(id.as_str()), row)))
        .collect::<js_sys::Array>();
    let back = Index::restore(&index.header().to_vec(), rows, m).unwrap_or_else(|e| panic!("{}", error_message(e)));
    assert_eq!(back.size(), 2);
    assert_eq!(search(&back, false).await, hits, "reopened from its rows, it answers alike");
    let swapped = search(&back, true).await;
    assert!(swapped.iter().all(|(_, inliers)| inliers.is_none()), "wrong records: not re-ranked {swapped:?}");
    let (record, other) = (kept.borrow()["a.jpg"].0.clone(), kept.borrow()["unrelated.jpg"].0.clone());
    assert!(back.get("a.jpg", Some(record)).unwrap().is_object());
    assert!(back.get("a.jpg", Some(other)).is_err(), "another photo's record");
    let e = Index::restore(b"{ not a header", js_sys::Array::new(), m).err().expect("a bad header");
    assert_eq!(error_code(&e), "damaged-file");
}

#[wasm_bindgen_test]
async fn the_layer_table_times_every_convolution() {
    let m = matcher("cpu").await.expect("create");
    let table = JsFuture::from(m.profile_layers(fixture(fixtures::PHOTO_A), Some(1))).await.expect("profile");
    let table = table.as_string().expect("a Markdown string");
    // The stem, then 15 blocks of depthwise and projecting layers, all but the first expanding.
    let rows: Vec<&str> = table.lines().filter(|l| l.starts_with("| stem") || l.starts_with("| block")).collect();
    assert_eq!(rows.len(), 1 + 2 + 14 * 3, "{table}");
    assert!(rows.last().unwrap().starts_with("| block 14 project 1x1 + residual |"), "{table}");
    for row in &rows {
        // MMAC and milliseconds: the stem at 640 px is 3 * 9 * 32 MACs for each of 320 x ~213 cells.
        let cells: Vec<f64> = row.split('|').skip(2).take(2).map(|c| c.trim().parse().expect("a number")).collect();
        assert!(cells[0] > 0.1 && cells[1] >= 0.0, "{row}");
    }
    assert!(table.contains("input 640x"), "{table}");
    assert!(table.contains("convolutions "), "{table}");
}

/// The network's Rust kernels as wasm runs them (simd128, burn-ndarray's buffers) against burn's
/// own convolutions: MBConv blocks of both kernel sizes and strides with TensorFlow's "same"
/// padding, with and without a residual, and the stem.
#[wasm_bindgen_test]
#[allow(deprecated)] // Device::ndarray: the wasm CPU backend
fn the_cpu_kernels_match_burns_convolutions() {
    use burn::tensor::module::conv2d;
    use burn::tensor::ops::ConvOptions;
    use burn::tensor::{Device, Distribution, Tensor};
    use ur2kid::model::{Backbone, ConvBn, MbConv, Ops, Variant};

    let device = Device::ndarray();
    let ops = Ops::for_device(&device);
    assert!(ops.rust_kernels());
    let random = |shape: [usize; 4], scale: f64| Tensor::<4>::random(shape, Distribution::Normal(0.0, scale), &device);
    let conv = |cin: usize, cout: usize, k: usize, groups: usize| {
        let w = random([cout, cin / groups, k, k], (1.0 / (cin / groups * k * k) as f64).sqrt());
        let b = Tensor::<1>::random([cout], Distribution::Normal(0.0, 0.5), &device);
        ConvBn::from_folded(
            w.into_data().to_vec().unwrap(),
            [cout, cin / groups, k, k],
            b.into_data().to_vec().unwrap(),
            groups,
            &device,
        )
    };
    // TensorFlow's "same": the extra zero after the map.
    let same = |n: usize, k: usize, s: usize| {
        let total = ((n.div_ceil(s) - 1) * s + k).saturating_sub(n);
        (total / 2, total - total / 2)
    };
    let burn_conv = |x: Tensor<4>, layer: &ConvBn, stride: usize| {
        let [_, _, h, w] = x.dims();
        let k = layer.weight.dims()[2];
        let options = ConvOptions {
            stride: [stride, stride],
            padding: [same(h, k, stride), same(w, k, stride)],
            dilation: [1, 1],
            groups: layer.groups,
        };
        conv2d(x, layer.weight.val(), Some(layer.bias.val()), options)
    };
    let max_diff = |a: Tensor<4>, b: Tensor<4>| -> f32 {
        assert_eq!(a.dims(), b.dims());
        (a - b).abs().max().into_scalar()
    };
    for (k, stride, cin, cout, h, w) in
        [(3, 1, 8, 8, 9, 37), (3, 2, 8, 12, 16, 70), (5, 2, 6, 8, 13, 11), (5, 1, 12, 12, 7, 40)]
    {
        let mid = 6 * cin;
        let block = MbConv {
            expand: Some(conv(cin, mid, 1, 1)),
            depthwise: conv(mid, mid, k, mid),
            project: conv(mid, cout, 1, 1),
            stride,
            residual: stride == 1 && cin == cout,
        };
        let x = random([1, cin, h, w], 2.0);
        let e = burn_conv(x.clone(), block.expand.as_ref().unwrap(), 1).clamp(0.0, 6.0);
        let d = burn_conv(e, &block.depthwise, stride).clamp(0.0, 6.0);
        let p = burn_conv(d, &block.project, 1);
        let want = if block.residual { p + x.clone() } else { p };
        let got = block.forward(x, 1, false, ops);
        let diff = max_diff(got, want);
        assert!(diff < 1e-4, "k {k}, stride {stride}, {h}x{w}: {diff}");
    }
    let mut net = Backbone::zeros(Variant::Lite0, &device);
    net.stem = conv(3, 32, 3, 1);
    let x = random([1, 3, 21, 70], 1.0);
    let want = burn_conv(x.clone(), &net.stem, 2).clamp(0.0, 6.0);
    let diff = max_diff(net.stem_stage(x, ops), want);
    assert!(diff < 1e-4, "stem: {diff}");
}

/// A camera session: found then tracked, a frame given while one is in flight dropped, a
/// collection searched and its photo named, bad options refused.
#[wasm_bindgen_test]
async fn a_camera_session_finds_tracks_and_recognises() {
    let m = matcher("cpu").await.expect("create");
    // Frames of a flat scene: photo A at the camera's size, and moved a little.
    let a = image::load_from_memory(fixtures::PHOTO_A.unwrap()).expect("decode").to_rgb8();
    let png = |img: &image::RgbImage| -> JsValue {
        let mut bytes = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageFormat::Png).expect("encode");
        Uint8Array::from(&bytes[..]).into()
    };
    let (w, h) = (a.width(), a.height());
    let frame0 = png(&image::imageops::resize(&a, 640, 640 * h / w, image::imageops::FilterType::Triangle));
    let moved = image::imageops::crop_imm(&a, 30, 20, w - 60, h - 40).to_image();
    let frame1 =
        png(&image::imageops::resize(&moved, 640, 640 * (h - 40) / (w - 60), image::imageops::FilterType::Triangle));
    let bad = m.track(options(&[("size", 10.into())]));
    assert!(rejection("size 10", bad).await.contains("`size` is 64 to 4096"));
    let bad = m.track(options(&[("fps", 10.into())]));
    assert!(rejection("unknown option", bad).await.contains("unknown option `fps`"));
    let session = JsFuture::from(m.track(options(&[("reference", fixture(fixtures::PHOTO_A)), ("id", "a".into())])))
        .await
        .expect("a session");
    let session = <ur2kid::web::Tracker as wasm_bindgen::convert::TryFromJsValue>::try_from_js_value(session).unwrap();
    assert_eq!(session.reference().as_deref(), Some("a"));
    let first = session.frame(frame0.clone());
    let dropped = JsFuture::from(session.frame(frame1.clone())).await.expect("dropped");
    assert!(dropped.is_null(), "a frame given while one is in flight is dropped");
    let first = JsFuture::from(first).await.expect("a frame");
    assert_eq!(field(&first, "state").as_string().as_deref(), Some("found"), "{first:?}");
    assert!(num(&first, "inliers") >= 20.0 && field(&first, "samePlace").as_bool() == Some(true));
    assert_eq!(js_sys::Array::from(&field(&first, "corners")).length(), 4);
    assert_eq!(js_sys::Array::from(&field(&first, "homography")).length(), 9);
    let next = JsFuture::from(session.frame(frame1.clone())).await.expect("a frame");
    assert_eq!(field(&next, "state").as_string().as_deref(), Some("tracking"), "{next:?}");
    let lost = JsFuture::from(session.frame(fixture(fixtures::UNRELATED))).await.expect("a frame");
    assert_eq!(field(&lost, "state").as_string().as_deref(), Some("lost"));
    assert!(field(&lost, "corners").is_null());
    let bad = session.frame(JsValue::from(3));
    assert!(rejection("a number", bad).await.contains("expected encoded bytes"));

    // Recognition: no reference, a collection of two photos.
    let index = m.create_index(JsValue::UNDEFINED).expect("an index");
    JsFuture::from(index.add("unrelated".into(), fixture(fixtures::UNRELATED))).await.expect("add");
    JsFuture::from(index.add("a".into(), fixture(fixtures::PHOTO_A))).await.expect("add");
    let session = JsFuture::from(m.track(JsValue::UNDEFINED)).await.expect("a session");
    let session = <ur2kid::web::Tracker as wasm_bindgen::convert::TryFromJsValue>::try_from_js_value(session).unwrap();
    let none = JsFuture::from(session.frame(frame0.clone())).await.expect("a frame");
    assert_eq!(field(&none, "state").as_string().as_deref(), Some("noReference"));
    let asked = std::rc::Rc::new(std::cell::RefCell::new(Vec::<String>::new()));
    let log = asked.clone();
    let photo = wasm_bindgen::closure::Closure::<dyn Fn(String) -> JsValue>::new(move |id: String| {
        let image = if id == "a" { fixture(fixtures::PHOTO_A) } else { JsValue::UNDEFINED };
        log.borrow_mut().push(id);
        image
    });
    session.search_in(&index, options(&[("photo", photo.as_ref().clone())])).expect("searchIn");
    let found = JsFuture::from(session.frame(frame1.clone())).await.expect("a frame");
    assert_eq!(field(&found, "reference").as_string().as_deref(), Some("a"), "{found:?}");
    assert_eq!(field(&found, "searched").as_bool(), Some(true));
    let mut seen = asked.borrow().clone();
    seen.sort();
    assert_eq!(seen, ["a", "unrelated"], "each hit verified was asked for once");
    let tracked = JsFuture::from(session.frame(frame0)).await.expect("a frame");
    assert_eq!(field(&tracked, "state").as_string().as_deref(), Some("tracking"), "{tracked:?}");
    assert_eq!(session.reference().as_deref(), Some("a"));
    session.stop_searching();
    assert_eq!(asked.borrow().len(), 2, "photos are kept, not asked for again");
}
