// @ts-check
// One extraction worker of the gallery's pool (started by worker.js, one per core up to four):
// decodes a photo, extracts its sparse features at the gallery's setting and makes its
// thumbnail and working copy, so that photos are indexed in parallel; the gallery worker only
// adds the features to its Index.
// Protocol (gallery worker -> extractor, answers back):
//   { type: "init", weights, backend }  -> { type: "ready", backend } | { type: "error", message }
//   { type: "extract", id, blob }       -> { type: "extracted", id, features, thumb, work, memory }
//                                          | { type: "error", id, message }
// features: the sparse part of Features (no dense maps), its arrays transferred.
// The one-thread build: the pool already runs a photo per core.
import * as build from "./pkg/ur2kid.js";
import { GALLERY_OPTIONS, copies, withGalleryImage } from "./photo.js";
import { errorText, postFromWorker } from "./ui.js";

let wasm = null;
/** @type {build.Matcher | null} */
let matcher = null;

const handlers = {
  async init({ weights, backend }) {
    wasm = await build.default();
    matcher = await build.Matcher.create({ ...GALLERY_OPTIONS, weights, backend });
    postMessage({ type: "ready", backend: matcher.backend });
  },
  async extract({ id, blob }) {
    const { features, thumb, work } = await withGalleryImage(build, blob, async (input, full) => {
      const { width, height, keypoints, scores, descriptors, descriptorDim, global } = await matcher.extract(input);
      return { features: { width, height, keypoints, scores, descriptors, descriptorDim, global }, ...await copies(full, blob) };
    });
    const buffers = [features.keypoints, features.scores, features.descriptors, features.global].map((a) => a.buffer);
    postFromWorker({ type: "extracted", id, features, thumb, work, memory: wasm.memory.buffer.byteLength }, buffers);
  },
};

let queue = Promise.resolve();
onmessage = ({ data }) => {
  queue = queue.then(() => handlers[data.type](data)).catch((e) => {
    postMessage({ type: "error", id: data.id, code: e?.code, message: errorText(e) });
  });
};
