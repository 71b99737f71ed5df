// Loads the build that suits where it runs: the threaded CPU build (./threads/) where shared
// memory is allowed (a Web Worker of a cross-origin isolated page) and the CPU will run
// (backend "cpu", or "auto" without a hardware WebGPU adapter); else the one-thread build,
// which has WebGPU. Each build is loaded once. Resolves to the build's exports (Matcher, Index,
// probeImage, ...) with `memory` (its wasm memory) and `threaded`.
const builds = {};

function start(name, threads) {
  builds[name] ??= (async () => {
    const module = name === "threads" ? await import("./threads/ur2kid.js") : await import("./ur2kid.js");
    const { memory } = await module.default();
    if (name === "threads") await module.initThreadPool(threads);
    return Object.freeze({ ...module, memory, threaded: name === "threads" });
  })();
  builds[name].catch(() => delete builds[name]);
  return builds[name];
}

export async function load({ backend = "auto", threads } = {}) {
  const n = Math.max(1, Math.floor(threads ?? Math.min(8, globalThis.navigator?.hardwareConcurrency || 1)));
  // The pool blocks the thread that waits for it, which a page's main thread may not do.
  const inWorker = typeof WorkerGlobalScope !== "undefined" && globalThis instanceof WorkerGlobalScope;
  if (globalThis.crossOriginIsolated && inWorker && backend !== "webgpu" && n > 1 &&
      (backend === "cpu" || !(await (await start("single")).autoPicksWebgpu()))) {
    try {
      return await start("threads", n);
    } catch (e) {
      console.warn(`ur2kid: the threaded build did not start (${e?.message ?? e}); running on one thread`);
    }
  }
  return start("single");
}
