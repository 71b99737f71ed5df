// Runs the matcher off the main thread so the page never freezes.
// Protocol (page -> worker, answers worker -> page):
//   { type: "init", id, backend, detail, descriptor } -> { type: "progress", loaded, total }*,
//                                                then { type: "ready", id, backend, adapter } | { type: "error", op: "init", message }
//   { type: "extract", id, slot, bytes }      -> { type: "extracted", id, slot, numKeypoints, timings } | { type: "error", op: "extract", id, slot, message }
//   { type: "match", id }                     -> { type: "result", id, result } | { type: "error", op: "match", id, message }
// "match" matches the features last extracted for slots "a" and "b". Messages are handled one
// at a time, in order, so a "match" always sees the extractions sent before it.
// The gallery: its own matcher at the fast setting, and an Index (errors: { type: "error", op, id, message }).
//   { type: "gallery-open", id, bytes? }      -> { type: "gallery-opened", id, ids }   (bytes: a saved index)
//   { type: "gallery-add", id, key, blob }    -> { type: "gallery-added", id, key, numKeypoints, thumb, work, ms, memory }
//                                                (memory: the wasm heap's size in bytes)
//   { type: "gallery-search", id, query, top, rerank } -> { type: "gallery-results", id, hits, ms }
//                                                (query: { key } of an indexed photo, or { blob })
//   { type: "gallery-remove", id, keys }      -> { type: "gallery-removed", id, size }
//   { type: "gallery-save", id }              -> { type: "gallery-saved", id, bytes }
import init, { Index, Matcher } from "./pkg/ur2kid.js";

const WEIGHTS_URL = "weights/ur2kid-lite0.bpk";
// "accurate": the paper's dilated backbone; "fast": the default undilated backbone on a
// smaller network input (see the README's benchmarks).
const DETAIL = { accurate: { localStride: 8 }, fast: { maxSize: 640 } };
// Photos are decoded by the browser and scaled to the network input here: decoding a 12 MP JPEG
// in wasm costs more than the network. The stored working copy is what the two-photo view opens.
const GALLERY_SIZE = DETAIL.fast.maxSize;
const WORK_SIZE = 1024;
const THUMB_SIZE = 240;

let weights = null;   // kept so that switching backends does not download them again
let matcher = null;
const features = {};  // slot -> Features
let backendChoice = "auto";
let gallery = null;   // { matcher, index, backend }
let wasm = null;      // the module's exports, for its memory size

const messageOf = (e) => (e && e.message) || String(e);

async function downloadWeights() {
  const res = await fetch(WEIGHTS_URL);
  if (!res.ok) throw new Error(`could not download the weights ${WEIGHTS_URL}: HTTP ${res.status} ${res.statusText}`);
  const total = Number(res.headers.get("Content-Length")) || 0;
  const reader = res.body.getReader();
  const chunks = [];
  let loaded = 0;
  for (;;) {
    const { done, value } = await reader.read();
    if (done) break;
    chunks.push(value);
    loaded += value.length;
    postMessage({ type: "progress", loaded, total });
  }
  const bytes = new Uint8Array(loaded);
  let at = 0;
  for (const c of chunks) { bytes.set(c, at); at += c.length; }
  return bytes;
}

const handlers = {
  async init({ id, backend, detail, descriptor }) {
    matcher?.free?.();
    matcher = null;
    for (const k of Object.keys(features)) delete features[k];
    wasm ??= await init();
    weights ??= await downloadWeights();
    backendChoice = backend;
    matcher = await Matcher.create({ ...DETAIL[detail], descriptor, weights, backend });
    // The collection stays; only its matcher follows a new backend.
    if (gallery && gallery.backend !== backend) await openGallery(gallery.index.toBytes());
    postMessage({ type: "ready", id, backend: matcher.backend, adapter: matcher.adapter });
  },
  async extract({ id, slot, bytes }) {
    delete features[slot];
    if (!matcher) throw new Error("the matcher is not ready");
    const f = await matcher.extract(new Uint8Array(bytes));
    features[slot] = f;
    postMessage({ type: "extracted", id, slot, numKeypoints: f.keypoints.length / 2, timings: f.timings });
  },
  async match({ id }) {
    if (!matcher) throw new Error("the matcher is not ready");
    if (!features.a || !features.b) throw new Error("both photos must be extracted first");
    const result = await matcher.match(features.a, features.b);
    postMessage({ type: "result", id, result });
  },
};

async function openGallery(bytes) {
  const m = await Matcher.create({ ...DETAIL.fast, weights, backend: backendChoice });
  const index = bytes ? Index.fromBytes(bytes, m) : m.createIndex();
  gallery?.index.free();
  gallery?.matcher.free();
  gallery = { matcher: m, index, backend: backendChoice };
}

function scaled(bitmap, size) {
  const s = Math.min(1, size / Math.max(bitmap.width, bitmap.height));
  const [w, h] = [Math.max(1, Math.round(bitmap.width * s)), Math.max(1, Math.round(bitmap.height * s))];
  return s === 1 ? null : { resizeWidth: w, resizeHeight: h, resizeQuality: "high" };
}

async function jpeg(bitmap, size, quality) {
  const resize = scaled(bitmap, size);
  const small = resize ? await createImageBitmap(bitmap, resize) : bitmap;
  const canvas = new OffscreenCanvas(small.width, small.height);
  canvas.getContext("2d").drawImage(small, 0, 0);
  if (small !== bitmap) small.close();
  return canvas.convertToBlob({ type: "image/jpeg", quality });
}

// The photo as the gallery's network sees it, with the full-size bitmap for the copies.
async function galleryImage(blob) {
  let full;
  try {
    full = await createImageBitmap(blob, { imageOrientation: "from-image" });
  } catch {
    throw new Error("not a supported image, or a damaged one");
  }
  const resize = scaled(full, GALLERY_SIZE);
  return { full, input: resize ? await createImageBitmap(full, resize) : full };
}

function requireGallery() {
  if (!gallery) throw new Error("the gallery is not open");
  return gallery;
}

Object.assign(handlers, {
  async "gallery-open"({ id, bytes }) {
    if (!weights) throw new Error("the matcher is not ready");
    if (!gallery || bytes) await openGallery(bytes);
    postMessage({ type: "gallery-opened", id, ids: gallery.index.ids() });
  },
  async "gallery-add"({ id, key, blob }) {
    const { index } = requireGallery();
    const t0 = performance.now();
    const { full, input } = await galleryImage(blob);
    try {
      const added = await index.add(key, input);
      const thumb = await jpeg(full, THUMB_SIZE, 0.8);
      // Small photos are kept as they are (with their EXIF orientation).
      const work = scaled(full, WORK_SIZE) ? await jpeg(full, WORK_SIZE, 0.92) : blob;
      postMessage({ type: "gallery-added", id, key, numKeypoints: added.numKeypoints, thumb, work,
        ms: performance.now() - t0, memory: wasm.memory.buffer.byteLength });
    } finally {
      if (input !== full) input.close();
      full.close();
    }
  },
  async "gallery-search"({ id, query, top, rerank }) {
    const { index } = requireGallery();
    const t0 = performance.now();
    let hits;
    if (query.key != null) {
      const f = index.get(query.key);
      if (!f) throw new Error(`${query.key} is not in the collection`);
      // One more, as the photo finds itself first.
      hits = (await index.search(f, { top: top + 1, rerank: rerank + 1 })).filter((h) => h.id !== query.key).slice(0, top);
    } else {
      const { full, input } = await galleryImage(query.blob);
      try { hits = await index.search(input, { top, rerank }); } finally { if (input !== full) input.close(); full.close(); }
    }
    postMessage({ type: "gallery-results", id, hits, ms: performance.now() - t0 });
  },
  async "gallery-remove"({ id, keys }) {
    const { index } = requireGallery();
    for (const k of keys) index.remove(k);
    postMessage({ type: "gallery-removed", id, size: index.size });
  },
  async "gallery-save"({ id }) {
    const bytes = requireGallery().index.toBytes();
    postMessage({ type: "gallery-saved", id, bytes }, [bytes.buffer]);
  },
});

let queue = Promise.resolve();
onmessage = ({ data }) => {
  queue = queue.then(() => handlers[data.type](data)).catch((e) => {
    postMessage({ type: "error", op: data.type, id: data.id, slot: data.slot, message: messageOf(e) });
  });
};
