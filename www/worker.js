// @ts-check
// Runs the matcher off the main thread so the page never freezes.
// Protocol (page -> worker, answers worker -> page, each with `channel`: "pair" or "gallery"):
//   { type: "init", id, backend, detail, descriptor } -> { type: "progress", loaded, total }*,
//                                                then { type: "ready", id, backend, adapter, threads } | { type: "error", op: "init", message }
//   { type: "extract", id, slot, bytes }      -> { type: "extracted", id, slot, numKeypoints, timings } | { type: "error", op: "extract", id, slot, message }
//   { type: "match", id, views?, budget?, model } -> { type: "view", id, progress }*, then
//                                                { type: "result", id, result } | { type: "error", op: "match", id, message }
//   { type: "warp", id, matrix, width, height } -> { type: "warped", id, width, height, data } (photo B warped onto A
//                                                by a homography, RGBA, transparent outside B)
// "match" matches the features last extracted for slots "a" and "b"; with views ("auto" or
// "thorough") photo B is also tried turned, zoomed and tilted, for at most `budget` seconds,
// with a "view" message (the library's ViewProgress) as each view starts. Messages are handled one
// at a time, in order, so a "match" always sees the extractions sent before it.
// The gallery: its own matcher at the fast setting, and an Index whose records this worker keeps
// in IndexedDB, one per photo (db.js); errors: { type: "error", op, id, message }.
//   { type: "gallery-open", id }              -> { type: "gallery-opened", id, ids, workers, bytes, memory, warning? }
//                                                (the index from IndexedDB; one that cannot be read, or
//                                                version 1's single blob, is emptied with a warning, and the
//                                                page indexes its photos again; bytes: what the index keeps there)
//   { type: "gallery-add", id, key, blob }    -> { type: "gallery-added", id, key, numKeypoints, thumb, work, ms, memory, bytes }
//                                                (memory: the wasm heaps of this worker and its extractors;
//                                                bytes: the photo's row and record, stored before the answer)
// Photos are extracted by a pool of extractor.js workers, `workers` of them (one per core, at
// most four; one on WebGPU), so up to that many adds run at once and may finish out of order;
// the pool stops when idle, to give back its memory.
//   { type: "gallery-search", id, query, top, rerank } -> { type: "gallery-results", id, hits, remote?, ms }
//                                                (query: { key } of an indexed photo, or { blob }; remote:
//                                                { hits, bytes } of the collection opened from a URL, bytes
//                                                its requests fetched for this search)
//   { type: "gallery-open-remote", id, url }  -> { type: "gallery-remote-opened", id, url, size, bytes, ms }
//                                                (an index file on a web server, `ur2kid export`, searched
//                                                beside the user's photos; read-only, kept until reopened)
//   { type: "gallery-remove", id, keys }      -> { type: "gallery-removed", id, size, bytes }
// Errors carry the library's `code` (ErrorCode in the package's types) where it has one, and
// may carry `fatal` (a wasm trap) or `gpu` (WebGPU failed): the page then starts a new
// worker, on the CPU for `gpu`. { type: "debug-fault", kind } makes such faults for tests.
// pkg/load.js picks the build: the threaded CPU one when this page is cross-origin isolated
// and the CPU runs, else the one-thread build (WebGPU, and the CPU on one thread).
// The camera (channel "camera"): a Tracker of the gallery's matcher (its fast setting) on
// photo A, or recognising the gallery's photos (its index; each hit verified and tracked with
// its working copy from IndexedDB).
//   { type: "camera-start", id, reference: "a" | "gallery" } -> { type: "camera-started", id, backend, threads }
//   { type: "camera-frame", id, bitmap }      -> { type: "camera-result", id, result, name, bitmap }
//                                                (result: the library's TrackFrame; name: the recognised photo's;
//                                                the frame itself back, to draw the outline on)
//   { type: "camera-stop" }                   -> { type: "camera-stopped" } (the Tracker freed)
import { load } from "./pkg/load.js";
import { openDb, transaction } from "./db.js";
import { GALLERY_OPTIONS, withGalleryImage } from "./photo.js";
import { errorText, postFromWorker } from "./ui.js";

const WEIGHTS_URL = "weights/ur2kid-lite0.bpk";
// "accurate": the paper's dilated backbone; "fast": the default undilated backbone on a
// smaller network input (docs/benchmarks.md).
const DETAIL = { accurate: { localStride: 8 }, fast: GALLERY_OPTIONS };
const POOL_MAX = 4;
const POOL_IDLE_MS = 20000;

/** @type {Uint8Array | null} */
let weights = null;   // kept so that switching backends does not download them again
/** @type {import("./pkg/ur2kid.js").Matcher | null} */
let matcher = null;
const features = {};  // slot -> Features
const inputs = {};    // slot -> the photo's bytes, for synthesised views
/** @type {"auto" | "webgpu" | "cpu"} */
let backendChoice = "auto";
/** @type {{ matcher: import("./pkg/ur2kid.js").Matcher, index: import("./pkg/ur2kid.js").Index, db: IDBDatabase, bytes: number, backend: string, api: import("./pkg/load.js").Build, remote: { url: string, index: import("./pkg/ur2kid.js").Index } | null } | null} */
let gallery = null;
const removedSince = new Map();   // key -> when it was last removed
/** The build in use. @type {import("./pkg/load.js").Build | null} */
let api = null;

// Every answer names its channel: "pair" (the two-photo view) or "gallery".
const toPair = (message, transfer = []) => postFromWorker({ channel: "pair", ...message }, transfer);
const toGallery = (message, transfer = []) => postFromWorker({ channel: "gallery", ...message }, transfer);

async function downloadWeights(fresh) {
  const res = await fetch(WEIGHTS_URL, fresh ? { cache: "reload" } : {});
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
    toPair({ type: "progress", loaded, total });
  }
  const bytes = new Uint8Array(loaded);
  let at = 0;
  for (const c of chunks) { bytes.set(c, at); at += c.length; }
  return bytes;
}

// Runs `use(weights)`; a download that breaks off or weights that fail their checksum are
// fetched once more, past every cache (the service worker's copy is dropped first), so that a
// damaged copy is never used twice.
async function withWeights(use) {
  for (let attempt = 0; ; attempt++) {
    let stage = "download";
    try {
      weights ??= await downloadWeights(attempt > 0);
      stage = "load";
      return await use(weights);
    } catch (e) {
      const damaged = stage === "download" || e?.code === "weights";
      if (!damaged || attempt > 0) {
        throw damaged ? new Error(`${errorText(e)} (tried twice: check the connection, then reload)`) : e;
      }
      weights = null;
      for (const key of await caches.keys().catch(() => [])) {
        if (key.startsWith("ur2kid-")) await (await caches.open(key)).delete(WEIGHTS_URL);
      }
    }
  }
}

const handlers = {
  async init({ id, backend, detail, descriptor }) {
    camera?.tracker.free();
    camera = null;
    matcher?.free?.();
    matcher = null;
    for (const k of Object.keys(features)) delete features[k];
    for (const k of Object.keys(inputs)) delete inputs[k];
    api = await load({ backend });
    backendChoice = backend;
    matcher = await withWeights((w) => api.Matcher.create({ ...DETAIL[detail], descriptor, weights: w, backend }));
    // The collection stays; only its matcher follows a new backend.
    if (gallery && (gallery.backend !== backend || gallery.api !== api)) await openGallery();
    toPair({ type: "ready", id, backend: matcher.backend, adapter: matcher.adapter, threads: matcher.threads });
  },
  async extract({ id, slot, bytes }) {
    throwTestFault();
    delete features[slot];
    delete inputs[slot];
    if (!matcher) throw new Error("the matcher is not ready");
    const input = new Uint8Array(bytes);
    const f = await matcher.extract(input);
    features[slot] = f;
    inputs[slot] = input;
    toPair({ type: "extracted", id, slot, numKeypoints: f.keypoints.length / 2, timings: f.timings });
  },
  async match({ id, views, budget, model }) {
    if (!matcher) throw new Error("the matcher is not ready");
    if (!features.a || !features.b) throw new Error("both photos must be extracted first");
    const result = views
      ? await matcher.match(features.a, inputs.b, {
        model, views, viewsBudget: budget, onView: (progress) => toPair({ type: "view", id, progress }),
      })
      : await matcher.match(features.a, features.b, { model });
    toPair({ type: "result", id, result });
  },
  async warp({ id, matrix, width, height }) {
    if (!inputs.b || !api) throw new Error("photo B is not extracted");
    const { data } = await api.warpOnto(inputs.b, matrix, width, height);
    toPair({ type: "warped", id, width, height, data }, [data.buffer]);
  },
};

// The gallery's index from IndexedDB (its rows; records stay there until a search wants
// them). Returns a warning when it could not be read: the collection then starts from empty,
// and the page indexes its photos again.
async function openGallery() {
  const m = await api.Matcher.create({ ...GALLERY_OPTIONS, weights, backend: backendChoice });
  const db = gallery?.db ?? await openDb();
  const [header, rows, old] = (await transaction(db, ["meta", "rows"], "readonly", (t) => [
    t.objectStore("meta").get("header"), t.objectStore("rows").getAll(), t.objectStore("meta").get("index"),
  ])).map((r) => r.result);
  let index, warning;
  try {
    index = header ? api.Index.restore(header, rows.map((r) => [r.key, r.row]), m) : m.createIndex({ records: "external" });
  } catch (e) {
    index = m.createIndex({ records: "external" });
    warning = `the saved index could not be read (${errorText(e)}); the photos are indexed again`;
  }
  if (old && !warning) warning = "the collection's index is now kept photo by photo: its photos are indexed again, once";
  if (warning) {
    await transaction(db, ["meta", "rows", "records"], "readwrite", (t) => {
      for (const k of ["index", "header"]) t.objectStore("meta").delete(k);
      t.objectStore("rows").clear();
      t.objectStore("records").clear();
    });
  }
  const remoteUrl = gallery?.remote?.url;
  gallery?.remote?.index.free();
  gallery?.index.free();
  gallery?.matcher.free();
  stopPool();
  const bytes = warning ? 0 : rows.reduce((sum, r) => sum + storedBytes(r.row), 0);
  gallery = { matcher: m, index, db, bytes, backend: backendChoice, api, remote: null };
  // A collection opened from a URL follows the new matcher too.
  if (remoteUrl) gallery.remote = { url: remoteUrl, index: await api.Index.open(remoteUrl, m) };
  return warning;
}

// What a photo keeps in IndexedDB: its row, and its record (whose length the row holds).
const storedBytes = (row) => row.length + new DataView(row.buffer, row.byteOffset, row.byteLength).getUint32(8, true);

// The records of `keys` (undefined where there is none), for a search to re-rank them.
async function readRecords(db, keys) {
  const reqs = await transaction(db, "records", "readonly", (t) => keys.map((k) => t.objectStore("records").get(k)));
  return reqs.map((r) => r.result?.record);
}

// The extractor pool: started with the first photo, stopped after POOL_IDLE_MS without one.
let pool = null;   // { workers: [{ worker, busy, memory }], waiting: [job], ready: Promise, idleTimer }

const poolSize = () => Math.max(1, Math.min(POOL_MAX, navigator.hardwareConcurrency || 1));

function startExtractor(p) {
  const e = { worker: new Worker(new URL("./extractor.js", import.meta.url), { type: "module" }), busy: null, memory: 0 };
  const ready = new Promise((resolve, reject) => {
    e.worker.onmessage = ({ data }) => {
      if (data.type === "ready") resolve(data.backend);
      else if (data.type === "error" && data.id == null) reject(new Error(`an extraction worker failed: ${data.message}`));
      else finished(e, data);
    };
    e.worker.onerror = (ev) => {
      const error = new Error(`an extraction worker failed (${ev.message || "extractor.js did not load"})`);
      reject(error);
      lose(p, e, error);
    };
  });
  e.worker.postMessage({ type: "init", weights, backend: backendChoice });
  return { e, ready };
}

function startPool() {
  const p = { workers: [], waiting: [], idleTimer: null };
  // The first tells which backend runs; on WebGPU one extractor is all the GPU can use.
  p.ready = (async () => {
    const first = startExtractor(p);
    const backend = await first.ready;
    p.workers.push(first.e);
    if (backend === "webgpu") return;
    const more = Array.from({ length: poolSize() - 1 }, () => startExtractor(p));
    const started = await Promise.allSettled(more.map((m) => m.ready));
    more.forEach((m, k) => { if (started[k].status === "fulfilled") p.workers.push(m.e); else m.e.worker.terminate(); });
  })();
  p.ready.catch(() => { if (pool === p) pool = null; });
  return p;
}

// An extractor that crashed: its photo fails, the others go on.
function lose(p, e, error) {
  e.worker.terminate();
  p.workers = p.workers.filter((w) => w !== e);
  e.busy?.reject(error);
  e.busy = null;
  if (!p.workers.length && pool === p) {
    for (const job of p.waiting) job.reject(error);
    stopPool();
  }
}

function stopPool() {
  if (!pool) return;
  const p = pool;
  pool = null;
  clearTimeout(p.idleTimer);
  for (const { worker } of p.workers) worker.terminate();
  for (const job of [...p.waiting, ...p.workers.map((w) => w.busy).filter(Boolean)]) job.reject(new Error("the gallery was reopened"));
}

function dispatch() {
  if (!pool) return;
  clearTimeout(pool.idleTimer);
  for (const e of pool.workers) {
    if (e.busy || !pool.waiting.length) continue;
    e.busy = pool.waiting.shift();
    e.worker.postMessage({ type: "extract", id: e.busy.id, blob: e.busy.blob });
  }
  if (pool.workers.every((e) => !e.busy)) pool.idleTimer = setTimeout(stopPool, POOL_IDLE_MS);
}

function finished(e, data) {
  const job = e.busy;
  e.busy = null;
  if (data.memory) e.memory = data.memory;
  if (job) { if (data.type === "error") job.reject(Object.assign(new Error(data.message), { code: data.code })); else job.resolve(data); }
  dispatch();
}

async function extractInPool(id, blob) {
  pool ??= startPool();
  const p = pool;
  await p.ready;
  return new Promise((resolve, reject) => {
    if (pool !== p) { reject(new Error("the gallery was reopened")); return; }
    p.waiting.push({ id, blob, resolve, reject });
    dispatch();
  });
}

const poolMemory = () => (pool ? pool.workers.reduce((sum, e) => sum + e.memory, 0) : 0);

function requireGallery() {
  if (!gallery) throw new Error("the gallery is not open");
  return gallery;
}

const galleryHandlers = {
  async "gallery-open"({ id }) {
    if (!weights) throw new Error("the matcher is not ready");
    const warning = gallery ? undefined : await openGallery();
    toGallery({ type: "gallery-opened", id, ids: gallery.index.ids(), workers: poolSize(), bytes: gallery.bytes, warning,
      memory: api.memory.buffer.byteLength + poolMemory() });
  },
  // Not awaited by the message queue: the next photos go to the other extractors meanwhile.
  "gallery-add"({ id, key, blob }) {
    const g = requireGallery();
    const t0 = performance.now();
    extractInPool(id, blob).then(async ({ features, thumb, work }) => {
      // A photo removed, or a gallery reopened, while it was extracted is dropped.
      if (gallery !== g || removedSince.get(key) > t0) return;
      const added = await g.index.add(key, features);
      // The photo's row, its record and the header (settings come with the first photo) together.
      const header = g.index.header();
      await transaction(g.db, ["rows", "records", "meta"], "readwrite", (t) => {
        t.objectStore("rows").put({ key, row: added.row });
        t.objectStore("records").put({ key, record: added.record });
        t.objectStore("meta").put(header, "header");
      });
      const bytes = added.row.length + added.record.length;
      g.bytes += bytes;
      toGallery({ type: "gallery-added", id, key, numKeypoints: added.numKeypoints, thumb, work, bytes,
        ms: performance.now() - t0, memory: api.memory.buffer.byteLength + poolMemory() });
    }).catch((e) => toGallery({ type: "error", op: "gallery-add", id, code: e?.code, message: errorText(e) }));
  },
  async "gallery-search"({ id, query, top, rerank }) {
    const { index, matcher: m, remote, db } = requireGallery();
    const t0 = performance.now();
    const records = (keys) => readRecords(db, keys);
    let hits, f;
    if (query.key != null) {
      const [record] = await readRecords(db, [query.key]);
      f = record && index.has(query.key) ? index.get(query.key, record) : undefined;
      if (!f) throw new Error(`${query.key} is not in the collection`);
      // One more, as the photo finds itself first.
      hits = (await index.search(f, { top: top + 1, rerank: rerank + 1, records })).filter((h) => h.id !== query.key).slice(0, top);
    } else {
      f = await withGalleryImage(api, query.blob, (input) => m.extract(input));
      hits = await index.search(f, { top, rerank, records });
    }
    let found;
    if (remote) {
      const before = remote.index.bytesFetched;
      found = { hits: await remote.index.search(f, { top, rerank }), bytes: remote.index.bytesFetched - before };
    }
    toGallery({ type: "gallery-results", id, hits, remote: found, ms: performance.now() - t0 });
  },
  async "gallery-open-remote"({ id, url }) {
    const g = requireGallery();
    const t0 = performance.now();
    const index = await api.Index.open(url, g.matcher);
    if (gallery !== g) { index.free(); throw new Error("the gallery was reopened"); }
    g.remote?.index.free();
    g.remote = { url, index };
    toGallery({ type: "gallery-remote-opened", id, url, size: index.size, bytes: index.bytesFetched, ms: performance.now() - t0 });
  },
  async "gallery-remove"({ id, keys }) {
    const g = requireGallery();
    const now = performance.now();
    const gone = keys.filter((k) => g.index.has(k));
    for (const k of keys) { g.index.remove(k); removedSince.set(k, now); }
    const rows = await transaction(g.db, ["rows", "records"], "readwrite", (t) => {
      const before = gone.map((k) => t.objectStore("rows").get(k));
      for (const k of keys) { t.objectStore("rows").delete(k); t.objectStore("records").delete(k); }
      return before;
    });
    for (const r of rows) if (r.result) g.bytes -= storedBytes(r.result.row);
    toGallery({ type: "gallery-removed", id, size: g.index.size, bytes: g.bytes });
  },
};

const toCamera = (message, transfer = []) => postFromWorker({ channel: "camera", ...message }, transfer);
/** @type {{ tracker: import("./pkg/ur2kid.js").Tracker, names: Map<string, string> } | null} */
let camera = null;

async function readPhoto(db, key) {
  const [r] = await transaction(db, "photos", "readonly", (t) => [t.objectStore("photos").get(key)]);
  return r.result;
}

const cameraHandlers = {
  async "camera-start"({ id, reference }) {
    camera?.tracker.free();
    camera = null;
    if (!matcher) throw new Error("the matcher is not ready");
    // The Gallery's matcher at its fast setting, whatever the pair's Detail: frames must be quick.
    if (!gallery) await openGallery();
    const g = requireGallery();
    const m = g.matcher;
    let tracker;
    if (reference === "a") {
      if (!inputs.a) throw new Error("choose photo A first (Two photos), or follow anything in the Gallery");
      tracker = await m.track({ reference: inputs.a, id: "A" });
    } else {
      if (g.index.size === 0) throw new Error("the Gallery is empty: add photos to it first");
      tracker = await m.track();
      tracker.searchIn(g.index, {
        records: (keys) => readRecords(g.db, keys),
        photo: async (key) => (await readPhoto(g.db, key))?.work,
      });
    }
    camera = { tracker, names: new Map() };
    toCamera({ type: "camera-started", id, backend: m.backend, threads: m.threads });
  },
  async "camera-frame"({ id, bitmap }) {
    // Frames that arrive before the session has started (or after it stopped) are dropped.
    if (!camera) {
      bitmap.close();
      return toCamera({ type: "camera-result", id, result: null });
    }
    let result;
    try {
      result = await camera.tracker.frame(bitmap);
    } catch (e) {
      bitmap.close();
      throw e;
    }
    let name = null;
    const key = result?.reference;
    if (key && key !== "A" && gallery) {
      if (!camera.names.has(key)) camera.names.set(key, (await readPhoto(gallery.db, key))?.name ?? key);
      name = camera.names.get(key);
    }
    // The frame goes back with its result, so that the outline is drawn on the frame it was found in.
    toCamera({ type: "camera-result", id, result, name: key === "A" ? "photo A" : name, bitmap }, [bitmap]);
  },
  "camera-stop"() {
    camera?.tracker.free();
    camera = null;
    toCamera({ type: "camera-stopped" });
  },
};

// Faults the page recovers from by starting a new worker: a trap leaves the wasm module in an
// unknown state (fatal), and an error on WebGPU (a lost device, a failing adapter) is tried
// again on the CPU (gpu).
let testFault = null;   // set by "debug-fault", for the page's tests
function classify(e) {
  const fatal = e instanceof WebAssembly.RuntimeError;
  // The library's own errors carry a code; a lost device may also surface as a browser error.
  const gpuFailed = matcher?.backend === "webgpu" &&
    (fatal || e?.code === "backend" || (!e?.code && /device|lost|gpu|adapter|wgpu/i.test(errorText(e))));
  return { fatal, gpu: Boolean(e?.testGpu || gpuFailed) };
}
handlers["debug-fault"] = ({ kind }) => {
  // "crash": an uncaught error, as a bug in this script would throw; "trap", "gpu-lost": the
  // next extraction fails as a wasm trap or a lost WebGPU device would make it.
  if (kind === "crash") setTimeout(() => { throw new Error("worker crashed (test fault)"); });
  else testFault = kind;
};
function throwTestFault() {
  const fault = testFault;
  testFault = null;
  if (fault === "trap") throw new WebAssembly.RuntimeError("unreachable (test fault)");
  if (fault === "gpu-lost") throw Object.assign(new Error("the GPU device was lost (test fault)"), { testGpu: true });
}

let queue = Promise.resolve();
onmessage = ({ data }) => {
  const [answer, handler] = data.type in galleryHandlers ? [toGallery, galleryHandlers[data.type]]
    : data.type in cameraHandlers ? [toCamera, cameraHandlers[data.type]] : [toPair, handlers[data.type]];
  queue = queue.then(() => handler(data)).catch((e) => {
    answer({ type: "error", op: data.type, id: data.id, slot: data.slot, code: e?.code, message: errorText(e), ...classify(e) });
  });
};
