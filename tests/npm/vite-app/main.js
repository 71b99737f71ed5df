// A Vite app using the installed package; the wasm and the weights become hashed assets.
import init, { Matcher } from "ur2kid";
import weightsUrl from "ur2kid/weights?url";
import photoA from "./a.jpg?url";
import photoB from "./b.jpg?url";

const out = document.getElementById("out");
try {
  await init();
  const matcher = await Matcher.create({ weights: weightsUrl, backend: "cpu", maxSize: 512 });
  const bytes = async (url) => new Uint8Array(await (await fetch(url)).arrayBuffer());
  const r = await matcher.match(await bytes(photoA), await bytes(photoB));
  const worker = new Worker(new URL("./worker.js", import.meta.url), { type: "module" });
  const inWorker = await new Promise((resolve) => {
    worker.onmessage = (e) => resolve(e.data);
    worker.onerror = (e) => resolve({ error: `worker: ${e.message}` });
    Promise.all([bytes(photoA), bytes(photoB)]).then(([a, b]) => worker.postMessage({ a, b }));
  });
  out.textContent = JSON.stringify({ backend: matcher.backend, inliers: r.numInliers, retrieval: r.retrievalScore,
    samePlace: r.samePlace, isolated: self.crossOriginIsolated, worker: inWorker });
} catch (e) {
  out.textContent = JSON.stringify({ error: String(e.message || e) });
}
out.dataset.done = "1";
