// @ts-check
// Page logic: picks photos, talks to the matcher in worker.js (protocol described there), draws.
// Everything shown is derived from the variables below by render() and draw(); every message
// carries an id, and answers to anything superseded since (a new photo, a new backend) are dropped.
import { createCameraView } from "./camera-view.js";
import { createGallery } from "./gallery.js";
import initWasm, { confidentInliers, probeImage } from "./pkg/ur2kid.js";
import { $, dropZone, errorText } from "./ui.js";

const SLOTS = ["a", "b"];
const ms = (t) => (t == null ? "–" : `${Math.round(t)} ms`);

let worker = null;
let seq = 0;             // source of message ids
let initId = 0;          // id of the current "init"
let ready = false;       // the matcher answered the current "init"
let initError = null;
let pageError = null;    // failures outside the worker (sample download, worker script)
let progress = null;     // { loaded, total } of the weights download
let engine = null;       // { backend, adapter, threads }
const photos = { a: null, b: null };  // { file, bitmap, noPreview, id, startedAt, numKeypoints, timings, error }
let match = null;        // { id, result, error, ms, views, progress, warp: { pending } | { bitmap } }
let pointer = null;      // [x, y] over the canvas, in CSS pixels, for the epipolar line
// Synthesised views of photo B ("Try harder" and the Views setting), for at most this many seconds.
const VIEWS_BUDGET = { auto: 10, thorough: 60 };
let swRegistered = false;
let everReady = false;   // a matcher has started in this page: a worker error now is a crash
let restarts = [];       // when the worker was last restarted
let notice = null;       // a fault the page recovered from, shown until the next photo
// The module here only reads photo headers (probeImage): a decompression bomb is refused
// before the browser decodes it for the preview.
const wasmReady = initWasm();

function startWorker() {
  worker = new Worker("worker.js", { type: "module" });
  worker.onmessage = ({ data }) => {
    if (data.channel === "gallery") {
      gallery.on[data.type](data);
      return;
    }
    if (data.channel === "camera") {
      cameraView.on[data.type](data);
      return;
    }
    on[data.type](data);
    render();
  };
  // A module worker that fails to load (missing pkg/, syntax error) only gets a bare event;
  // one that was running has crashed, and is started again.
  worker.onerror = (e) => {
    e.preventDefault();
    if (everReady) restartWorker(`The matcher stopped (${e.message || "the worker failed"}) and was restarted.`);
    else initError = `The matcher could not be loaded (${e.message || "worker.js or pkg/ur2kid.js failed to load"}).`;
    render();
  };
}

// A new worker after a fault; the photos are extracted again and the collection reopened.
// More than three restarts in a minute is a fault that restarting does not cure.
function restartWorker(why, { cpu = false } = {}) {
  const now = performance.now();
  restarts = restarts.filter((t) => now - t < 60_000).concat(now);
  worker.onmessage = worker.onerror = null;
  worker.terminate();
  if (restarts.length > 3) {
    initError = `The matcher keeps failing (${why}); reload the page.`;
    render();
    return;
  }
  if (cpu) $("backend-select").value = "cpu";
  notice = why;
  startWorker();
  startMatcher();
  gallery.restart();
}

function startMatcher() {
  initId = ++seq;
  ready = false; initError = null; progress = null; engine = null; match = null;
  for (const p of Object.values(photos)) if (p) Object.assign(p, { id: 0, numKeypoints: null, timings: null, error: null });
  worker.postMessage({
    type: "init", id: initId, backend: $("backend-select").value, detail: $("detail-select").value,
    descriptor: $("descriptor-select").value,
  });
  render(); draw();
}

const on = {
  progress({ loaded, total }) { progress = { loaded, total }; },
  ready({ id, backend, adapter, threads }) {
    if (id !== initId) return;
    ready = true;
    everReady = true;
    engine = { backend, adapter, threads };
    for (const slot of SLOTS) if (photos[slot] && !photos[slot].error) extract(slot);
    // Registering only now lets the service worker's copy of the weights come from the HTTP
    // cache instead of competing with the first download.
    if (!swRegistered && "serviceWorker" in navigator) {
      swRegistered = true;
      navigator.serviceWorker.register("sw.js").catch((e) => console.warn("no offline mode:", e));
    }
  },
  extracted({ id, slot, numKeypoints, timings }) {
    const p = photos[slot];
    if (p?.id !== id) return;
    Object.assign(p, { numKeypoints, timings });
    if (SLOTS.every((s) => photos[s]?.timings)) startMatch($("views-select").value);
  },
  view({ id, progress }) {
    if (match?.id === id) match.progress = progress;
  },
  result({ id, result }) {
    if (match?.id !== id) return;
    match.result = result;
    match.ms = performance.now() - (match.startedAt ?? Math.max(photos.a.startedAt, photos.b.startedAt));
    askWarp();
    draw();
  },
  async warped({ id, width, height, data }) {
    if (match?.id !== id) return;
    match.warp = { bitmap: await createImageBitmap(new ImageData(new Uint8ClampedArray(data.buffer), width, height)) };
    draw();
  },
  error({ op, id, slot, message, fatal, gpu }) {
    if (gpu) {
      restartWorker(`WebGPU failed (${message}); the matcher now runs on the CPU.`, { cpu: true });
      return;
    }
    if (fatal) {
      restartWorker(`The matcher failed (${message}) and was restarted.`);
      return;
    }
    if (op === "init" && id === initId) initError = `The matcher could not start: ${message}`;
    const p = photos[slot];
    if (op === "extract" && p?.id === id) p.error = `Photo ${slot.toUpperCase()} (${p.file.name}): ${message}`;
    if (op === "match" && match?.id === id) match.error = `Matching failed: ${message}`;
  },
};

async function extract(slot) {
  const p = photos[slot];
  const id = p.id = ++seq;
  p.startedAt = performance.now();
  match = null;
  try {
    const bytes = await p.file.arrayBuffer();
    // Posting after a newer choice would let stale features overwrite the new ones.
    if (photos[slot] !== p || p.id !== id) return;
    worker.postMessage({ type: "extract", id, slot, bytes }, [bytes]);
  } catch (e) {
    if (photos[slot] === p && p.id === id) p.error = `Photo ${slot.toUpperCase()} (${p.file.name}) could not be read: ${errorText(e)}`;
  }
  render();
}

async function choose(slot, file) {
  pageError = null;
  notice = null;
  const p = photos[slot] = { file, bitmap: null, noPreview: false, id: 0, error: null };
  match = null;
  $(`name-${slot}`).textContent = `${file.name} (${(file.size / 1e6).toFixed(1)} MB)`;
  render(); draw();
  try {
    await wasmReady;
    probeImage(new Uint8Array(await file.arrayBuffer()));
  } catch (e) {
    if (photos[slot] !== p) return;
    p.error = `Photo ${slot.toUpperCase()} (${file.name}): ${errorText(e)}`;
    p.noPreview = true;
    render(); draw();
    return;
  }
  if (photos[slot] !== p) return;
  // The engine honours EXIF orientation too, so keypoints line up with this bitmap.
  createImageBitmap(file, { imageOrientation: "from-image" }).then(
    (bitmap) => { if (photos[slot] === p) { p.bitmap = bitmap; draw(); } else bitmap.close(); },
    () => { p.noPreview = true; draw(); });
  if (ready) extract(slot);
  render(); draw();
}

async function loadSamples() {
  try {
    const files = await Promise.all(SLOTS.map(async (s) => {
      const res = await fetch(`samples/${s}.jpg`);
      if (!res.ok) throw new Error(`samples/${s}.jpg: HTTP ${res.status}`);
      return new File([await res.blob()], `sample-${s}.jpg`, { type: "image/jpeg" });
    }));
    SLOTS.forEach((s, i) => choose(s, files[i]));
  } catch (e) {
    pageError = `Could not load the sample photos: ${errorText(e)}`;
    render();
  }
}

// [state, status text, error message or null], in order of precedence.
function currentState() {
  const { a, b } = photos;
  const failed = pageError || initError || a?.error || b?.error || match?.error;
  if (failed) return ["error", "Something went wrong", failed];
  if (!ready) {
    if (!progress) return ["loading", "Loading the matcher…"];
    const mb = (n) => (n / 1e6).toFixed(1);
    return progress.loaded < progress.total || !progress.total
      ? ["loading", `Downloading the weights… ${mb(progress.loaded)}${progress.total ? ` / ${mb(progress.total)}` : ""} MB`]
      : ["loading", "Starting the matcher…"];
  }
  for (const s of SLOTS) {
    if (photos[s] && !photos[s].timings) return ["working", `Finding keypoints in photo ${s.toUpperCase()}…`];
  }
  if (match && !match.result) {
    if (!match.views) return ["working", "Matching…"];
    const p = match.progress;
    if (!p) return ["working", `Matching photo B as it is, then turned, zoomed and tilted (up to ${VIEWS_BUDGET[match.views]} s)…`];
    const trying = p.aligning ? "the photos aligned by the best match so far" : viewName(p.view);
    return ["working", `Trying ${trying} (view ${p.index} of ${p.planned} planned; best so far `
      + `${p.bestInliers} inliers; ${(p.elapsedMs / 1000).toFixed(1)} s of at most ${VIEWS_BUDGET[match.views]} s)…`];
  }
  if (match?.result) return ["done", `Done in ${(match.ms / 1000).toFixed(1)} s`];
  if (a || b) return ["ready", `Now pick photo ${a ? "B" : "A"}`];
  return ["ready", "Pick or drop two photos, or use the sample pair"];
}

function viewName(v) {
  if (v.kind === "rotate") return `photo B turned ${v.degrees}°`;
  if (v.kind === "zoom") return `photo B zoomed ${v.factor}x${v.degrees ? `, turned ${v.degrees}°` : ""}`;
  return `photo B stretched ${v.t}x at ${v.degrees}°`;
}

// Matches the photos last extracted; `views` other than "fast" tries views of photo B too.
function startMatch(views, startedAt) {
  match = { id: ++seq, views: views === "fast" ? null : views, startedAt };
  const model = /** @type {HTMLSelectElement} */ ($("model-select")).value;
  worker.postMessage({ type: "match", id: match.id, views: match.views, budget: VIEWS_BUDGET[views], model });
}

// Photo B warped onto A by the verified homography, asked for once a match has one and it is shown.
function askWarp() {
  const r = match?.result;
  if (!r || r.model?.kind !== "homography" || match.warp || !/** @type {HTMLInputElement} */ ($("show-warp")).checked) return;
  match.warp = { pending: true };
  worker.postMessage({ type: "warp", id: match.id, matrix: Array.from(r.model.matrix), width: r.width0, height: r.height0 });
}

function tryHarder() {
  if (!match?.result) return;
  startMatch("auto", performance.now());
  render();
}

// A new Views setting applies to the photos shown at once: no new extraction is needed.
function changeViews() {
  if (ready && SLOTS.every((s) => photos[s]?.timings && !photos[s].error)) {
    startMatch($("views-select").value, performance.now());
    render();
  }
}

function render() {
  const [state, text, error] = currentState();
  document.body.dataset.state = state;
  $("status-text").textContent = text;
  $("error").textContent = error || "";
  $("error").hidden = !error;
  $("notice").textContent = notice || "";
  $("notice").hidden = !notice;
  const bar = $("progress");
  if (state === "loading" && progress?.total) bar.value = progress.loaded / progress.total;
  else if (state === "working" && match?.progress) bar.value = (match.progress.index - 1) / match.progress.planned;
  else bar.removeAttribute("value");  // indeterminate: it keeps moving while the worker is busy

  const r = match?.result;
  $("backend").textContent = engine?.backend ?? "–";
  // One CPU thread because the server does not isolate the page (the threaded build needs it).
  const why = engine?.backend === "cpu" && engine.threads === 1 && !self.crossOriginIsolated && (navigator.hardwareConcurrency || 1) > 1
    ? "; one thread: the page is not cross-origin isolated" : "";
  $("adapter").textContent = engine ? `(${engine.adapter}${why})` : "";
  $("keypoints-a").textContent = photos.a?.numKeypoints ?? "–";
  $("keypoints-b").textContent = photos.b?.numKeypoints ?? "–";
  $("matches").textContent = r ? String(r.matches.length / 2) : "–";
  $("inliers").textContent = r ? r.numInliers : "–";
  $("guided").textContent = r && r.numInliers !== r.mutualInliers
    ? `${r.mutualInliers} as mutual nearest neighbours, the rest found where the geometry puts them` : "";
  $("model").textContent = r ? (r.model ? `(${r.model.kind})` : "(no model)") : "";
  $("retrieval").textContent = r ? r.retrievalScore.toFixed(3) : "–";
  $("verdict").textContent = r
    ? (r.samePlace ? "Yes: the same place" : "No: not the same place, as far as these photos show")
    : "–";
  $("verdict").dataset.samePlace = r ? String(r.samePlace) : "";
  $("view").textContent = !r ? "–" : r.viewsTried === 0 ? "photo B as it is"
    : `${r.view ? viewName(r.view) : r.aligned ? "photo B as it is" : "photo B as it is (no view did better)"}`
      + `${r.aligned ? ", then the photos aligned by its match" : ""}; ${r.viewsTried} ${r.viewsTried === 1 ? "view" : "views"} tried in ${(r.timings.viewsMs / 1000).toFixed(1)} s`;
  // Offered once per pair, when the match is weak and no view was tried yet.
  $("try-harder").hidden = !(r && !match.views && (r.mutualInliers < confidentInliers() || !r.samePlace));

  const [ta, tb] = [photos.a?.timings, photos.b?.timings];
  const rows = ["preprocess", "network", "detect", "describe", "total"]
    .map((k) => `<tr><td>${k}</td><td>${ms(ta?.[`${k}Ms`])}</td><td>${ms(tb?.[`${k}Ms`])}</td></tr>`);
  if (r) {
    rows.push(`<tr><td>match</td><td colspan="2">${ms(r.timings.matchMs)}</td></tr>`,
      `<tr><td>verify</td><td colspan="2">${ms(r.timings.verifyMs)}</td></tr>`,
      `<tr><td>end to end</td><td colspan="2">${ms(match.ms)}</td></tr>`);
  }
  $("timings").innerHTML = `<tr><th></th><th>A</th><th>B</th></tr>${rows.join("")}`;
}

function draw() {
  const canvas = $("canvas");
  const width = $("canvas-box").clientWidth;
  const r = match?.result;
  // Sizes in image pixels: those the keypoints refer to once known, else the preview's.
  const size = (slot, i) => (r ? [r[`width${i}`], r[`height${i}`]]
    : photos[slot]?.bitmap ? [photos[slot].bitmap.width, photos[slot].bitmap.height] : null);
  let sizes = [size("a", 0), size("b", 1)];
  if (!photos.a && !photos.b) { canvas.style.height = "0"; canvas.height = 0; return; }
  sizes = sizes.map((s) => s || sizes.find(Boolean) || [4, 3]);

  const gap = 8;
  const sideBySide = width >= 560;
  const boxes = sideBySide
    ? (() => {
      const h = (width - gap) / (sizes[0][0] / sizes[0][1] + sizes[1][0] / sizes[1][1]);
      const w0 = (h * sizes[0][0]) / sizes[0][1];
      return [{ x: 0, y: 0, s: h / sizes[0][1] }, { x: w0 + gap, y: 0, s: h / sizes[1][1] }];
    })()
    : [{ x: 0, y: 0, s: width / sizes[0][0] }, { x: 0, y: (width * sizes[0][1]) / sizes[0][0] + gap, s: width / sizes[1][0] }];
  const height = sideBySide ? boxes[0].s * sizes[0][1] : boxes[1].y + boxes[1].s * sizes[1][1];

  const dpr = window.devicePixelRatio || 1;
  canvas.width = Math.round(width * dpr);
  canvas.height = Math.round(height * dpr);
  canvas.style.height = `${height}px`;
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);

  SLOTS.forEach((slot, i) => {
    const { x, y, s } = boxes[i];
    const [w, h] = [sizes[i][0] * s, sizes[i][1] * s];
    const p = photos[slot];
    if (p?.bitmap) { ctx.drawImage(p.bitmap, x, y, w, h); return; }
    ctx.fillStyle = "#8883";
    ctx.fillRect(x, y, w, h);
    ctx.fillStyle = "#888";
    ctx.font = "16px system-ui, sans-serif";
    ctx.textAlign = "center";
    ctx.fillText(p ? (p.noPreview ? "no preview" : "…") : `photo ${slot.toUpperCase()}`, x + w / 2, y + h / 2);
  });
  if (!r) return;

  const [A, B] = boxes;
  const kind = r.model?.kind;
  $("warp-controls").hidden = kind !== "homography";
  $("epipolar-hint").hidden = kind !== "fundamental";
  if (kind === "homography" && /** @type {HTMLInputElement} */ ($("show-warp")).checked) {
    if (match.warp?.bitmap) {
      ctx.globalAlpha = Number(/** @type {HTMLInputElement} */ ($("warp-blend")).value) / 100;
      ctx.drawImage(match.warp.bitmap, A.x, A.y, sizes[0][0] * A.s, sizes[0][1] * A.s);
      ctx.globalAlpha = 1;
    }
    return;
  }
  const line = (k) => {
    const i = r.matches[2 * k];
    ctx.moveTo(A.x + r.keypoints0[2 * i] * A.s, A.y + r.keypoints0[2 * i + 1] * A.s);
    ctx.lineTo(B.x + r.points1[2 * k] * B.s, B.y + r.points1[2 * k + 1] * B.s);
  };
  const n = r.matches.length / 2;
  ctx.lineWidth = 1;
  // Inliers go last so that they stay visible on top of the outliers.
  for (const inlier of [0, 1]) {
    if (!inlier && !$("show-outliers").checked) continue;
    ctx.strokeStyle = inlier ? "rgba(40, 220, 90, 0.85)" : "rgba(240, 50, 50, 0.6)";
    ctx.beginPath();
    for (let k = 0; k < n; k++) if (r.inliers[k] === inlier) line(k);
    ctx.stroke();
  }
  if (kind === "fundamental" && pointer) drawEpipolar(ctx, r, boxes, sizes);
}

// The epipolar line of the point under the pointer: in B for a point of A (F x), in A for a
// point of B (Fᵀ x), clipped to the photo.
function drawEpipolar(ctx, r, boxes, sizes) {
  const F = r.model.matrix;
  const inBox = (b, i) => pointer[0] >= b.x && pointer[1] >= b.y &&
    pointer[0] < b.x + sizes[i][0] * b.s && pointer[1] < b.y + sizes[i][1] * b.s;
  const from = inBox(boxes[0], 0) ? 0 : inBox(boxes[1], 1) ? 1 : -1;
  if (from < 0) return;
  const [P, Q] = [boxes[from], boxes[1 - from]];
  const [x, y] = [(pointer[0] - P.x) / P.s, (pointer[1] - P.y) / P.s];
  // l = F x (A to B) or Fᵀ x (B to A): a u + b v + c = 0 in the other photo's pixels.
  const [a, b, c] = from === 0
    ? [F[0] * x + F[1] * y + F[2], F[3] * x + F[4] * y + F[5], F[6] * x + F[7] * y + F[8]]
    : [F[0] * x + F[3] * y + F[6], F[1] * x + F[4] * y + F[7], F[2] * x + F[5] * y + F[8]];
  const [w, h] = sizes[1 - from];
  const ends = [];
  if (Math.abs(b) > 1e-12) for (const u of [0, w]) ends.push([u, -(a * u + c) / b]);
  if (Math.abs(a) > 1e-12) for (const v of [0, h]) ends.push([-(b * v + c) / a, v]);
  const inside = ends.filter(([u, v]) => u >= -1e-6 && u <= w + 1e-6 && v >= -1e-6 && v <= h + 1e-6);
  ctx.save();
  ctx.strokeStyle = "#ffdc00";
  ctx.lineWidth = 2;
  ctx.beginPath();
  ctx.arc(pointer[0], pointer[1], 5, 0, 2 * Math.PI);
  if (inside.length >= 2) {
    ctx.moveTo(Q.x + inside[0][0] * Q.s, Q.y + inside[0][1] * Q.s);
    ctx.lineTo(Q.x + inside[1][0] * Q.s, Q.y + inside[1][1] * Q.s);
  }
  ctx.stroke();
  ctx.restore();
}

$("canvas").addEventListener("pointermove", (e) => {
  if (match?.result?.model?.kind !== "fundamental") return;
  const rect = $("canvas").getBoundingClientRect();
  pointer = [e.clientX - rect.left, e.clientY - rect.top];
  draw();
});
$("canvas").addEventListener("pointerleave", () => { pointer = null; draw(); });
$("model-select").addEventListener("change", changeViews);
$("show-warp").addEventListener("change", () => { askWarp(); draw(); });
$("warp-blend").addEventListener("input", draw);

for (const slot of SLOTS) {
  const input = $(`file-${slot}`);
  const zone = $(`drop-${slot}`);
  input.addEventListener("change", () => {
    if (input.files[0]) choose(slot, input.files[0]);
    input.value = "";  // so that choosing the same file again still counts
  });
  dropZone(zone, (dataTransfer) => { if (dataTransfer.files[0]) choose(slot, dataTransfer.files[0]); });
}
// A photo dropped next to a zone would otherwise replace the page.
for (const type of ["dragover", "drop"]) window.addEventListener(type, (e) => e.preventDefault());
$("sample").addEventListener("click", loadSamples);
$("backend-select").addEventListener("change", startMatcher);
$("detail-select").addEventListener("change", startMatcher);
$("descriptor-select").addEventListener("change", startMatcher);
$("show-outliers").addEventListener("change", draw);
$("views-select").addEventListener("change", changeViews);
$("try-harder").textContent = `Try harder: photo B turned, zoomed and tilted (up to ${VIEWS_BUDGET.auto} s)`;
$("try-harder").addEventListener("click", tryHarder);
let drawnWidth = 0;
new ResizeObserver(() => {
  const w = $("canvas-box").clientWidth;
  if (w !== drawnWidth) { drawnWidth = w; draw(); }
}).observe($("canvas-box"));

const gallery = createGallery({
  post: (message) => worker.postMessage(message),
  openPair(a, b) {
    location.hash = "#pair";
    choose("a", a);
    choose("b", b);
  },
});

const cameraView = createCameraView({ post: (message, transfer = []) => worker.postMessage(message, transfer) });

// The view follows the address (#pair, #gallery, #camera), so a reload stays where it was.
function showView() {
  const view = ["#gallery", "#camera"].includes(location.hash) ? location.hash.slice(1) : "pair";
  $("pair-view").hidden = view !== "pair";
  $("gallery-view").hidden = view !== "gallery";
  $("camera-view").hidden = view !== "camera";
  if (view !== "camera") cameraView.stop();
  for (const v of ["pair", "gallery", "camera"]) {
    if (v === view) $(`tab-${v}`).setAttribute("aria-current", "page"); else $(`tab-${v}`).removeAttribute("aria-current");
  }
  if (view === "gallery") gallery.open();
  else draw();
}
window.addEventListener("hashchange", showView);

// For the page's tests (tests/e2e/page.mjs): faults the page must survive.
/** @type {any} */ (window).ur2kidTest = { fault: (kind) => worker.postMessage({ type: "debug-fault", kind }) };

startWorker();
startMatcher();
showView();
