// Runs the matcher off the main thread so the page never freezes.
// Protocol (page -> worker, answers worker -> page):
//   { type: "init", id, backend, detail, descriptor } -> { type: "progress", loaded, total }*,
//                                                then { type: "ready", id, backend, adapter } | { type: "error", op: "init", message }
//   { type: "extract", id, slot, bytes }      -> { type: "extracted", id, slot, numKeypoints, timings } | { type: "error", op: "extract", id, slot, message }
//   { type: "match", id }                     -> { type: "result", id, result } | { type: "error", op: "match", id, message }
// "match" matches the features last extracted for slots "a" and "b". Messages are handled one
// at a time, in order, so a "match" always sees the extractions sent before it.
import init, { Matcher } from "./pkg/ur2kid.js";

const WEIGHTS_URL = "weights/ur2kid-lite0.bpk";
// "accurate": the paper's dilated backbone; "fast": the default undilated backbone on a
// smaller network input (see the README's benchmarks).
const DETAIL = { accurate: { localStride: 8 }, fast: { maxSize: 640 } };

let weights = null;   // kept so that switching backends does not download them again
let matcher = null;
const features = {};  // slot -> Features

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
    await init();
    weights ??= await downloadWeights();
    matcher = await Matcher.create({ ...DETAIL[detail], descriptor, weights, backend });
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

let queue = Promise.resolve();
onmessage = ({ data }) => {
  queue = queue.then(() => handlers[data.type](data)).catch((e) => {
    postMessage({ type: "error", op: data.type, id: data.id, slot: data.slot, message: messageOf(e) });
  });
};
