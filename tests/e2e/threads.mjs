// The threaded wasm build (pkg/threads) against the one-thread build, in headless Chromium:
// - on a cross-origin isolated page its pool starts with the threads asked for, and the CPU
//   backend gives the same keypoints, descriptors, matches and inliers as on one thread;
// - its errors still reach JavaScript as exceptions, and WebGPU is refused with a reason;
// - the demo page runs it on the CPU when isolated, and falls back to one thread when not.
// Run from the repo root after scripts/build-web: npm ci --prefix tests/e2e && node tests/e2e/threads.mjs
import fs from "node:fs";
import os from "node:os";
import path from "node:path";
import { chromium } from "playwright-core";
import { CHROMIUM, CHROMIUM_ARGS, startServer } from "./local.mjs";

const root = path.resolve(import.meta.dirname, "../..");
const www = path.join(root, "www");
const THREADS = 2;

class Failure extends Error {}
const check = (ok, message) => { if (!ok) throw new Failure(message); };
const log = (...a) => console.log("[threads]", ...a);

// Runs in a module worker: both builds on the sample pair at 640x480, on the CPU.
const WORKER = (origin, threads) => `
  const photo = async (name) => createImageBitmap(await (await fetch("${origin}/samples/" + name)).blob(),
    { resizeWidth: 640, resizeHeight: 480, resizeQuality: "high" });
  const run = async (build) => {
    const m = await import("${origin}/pkg/" + (build === "threads" ? "threads/" : "") + "ur2kid.js");
    await m.default();
    if (build === "threads") await m.initThreadPool(${threads});
    const weights = new Uint8Array(await (await fetch("${origin}/weights/ur2kid-lite0.bpk")).arrayBuffer());
    const matcher = await m.Matcher.create({ weights, backend: "cpu" });
    const [a, b] = [await photo("a.jpg"), await photo("b.jpg")];
    const fa = await matcher.extract(a);
    const t0 = performance.now();
    const r = await matcher.match(fa, b);
    const ms = performance.now() - t0;
    const errors = {};
    for (const [what, call] of [["garbage", () => matcher.extract(new Uint8Array([1, 2, 3, 4]))],
                                ["webgpu", () => m.Matcher.create({ weights, backend: "webgpu" })]]) {
      errors[what] = await call().then(() => "no error", (e) => (e instanceof Error ? e.message : "not an Error: " + String(e)));
    }
    return { threads: matcher.threads, adapter: matcher.adapter, ms, errors,
      keypoints: Array.from(fa.keypoints), descriptors: Array.from(fa.descriptors), global: Array.from(fa.global),
      matches: Array.from(r.matches), inliers: r.numInliers, score: r.retrievalScore };
  };
  onmessage = async () => {
    try {
      postMessage({ single: await run("single"), threads: await run("threads"), isolated: self.crossOriginIsolated });
    } catch (e) { postMessage({ error: String(e && e.message || e) }); }
  };`;

const same = (x, y) => x.length === y.length && x.every((v, i) => v === y[i]);

async function builds(context, url) {
  const page = await context.newPage();
  // A blank page of the isolated server's origin, with its headers, so that nothing else runs.
  await page.route("**/threads-test.html", (route) => route.fulfill({
    contentType: "text/html", body: "<!doctype html><title>threads</title>",
    headers: { "Cross-Origin-Opener-Policy": "same-origin", "Cross-Origin-Embedder-Policy": "require-corp" },
  }));
  await page.goto(`${url}threads-test.html`);
  check(await page.evaluate(() => self.crossOriginIsolated), "the test page is not cross-origin isolated");
  const r = await page.evaluate(async (source) => {
    const worker = new Worker(URL.createObjectURL(new Blob([source], { type: "text/javascript" })), { type: "module" });
    const reply = await new Promise((resolve) => { worker.onmessage = (e) => resolve(e.data); worker.postMessage(0); });
    worker.terminate();
    return reply;
  }, WORKER(new URL(url).origin, THREADS));
  await page.close();
  check(!r.error, `a build failed: ${r.error}`);
  return r;
}

async function pageAdapter(context, url) {
  const page = await context.newPage();
  await page.goto(url);
  await page.waitForFunction(() => ["ready", "error"].includes(document.body.dataset.state), null, { timeout: 120_000 });
  await page.selectOption("#backend-select", "cpu");
  await page.waitForFunction(() => ["ready", "error"].includes(document.body.dataset.state), null, { timeout: 120_000 });
  const [state, adapter, isolated] = await page.evaluate(() =>
    [document.body.dataset.state, document.getElementById("adapter").textContent, self.crossOriginIsolated]);
  await page.close();
  check(state === "ready", `the page did not come up on the CPU (state ${state})`);
  return { adapter, isolated };
}

async function main() {
  for (const f of ["pkg/ur2kid.js", "pkg/threads/ur2kid.js", "pkg/threads/ur2kid_bg.wasm", "weights/ur2kid-lite0.bpk"]) {
    check(fs.existsSync(path.join(www, f)), `www/${f} is missing: run scripts/build-web first`);
  }
  const isolated = await startServer(www);
  const plain = await startServer(www, { isolated: false });
  const tmp = fs.mkdtempSync(path.join(os.tmpdir(), "ur2kid-threads-"));
  const context = await chromium.launchPersistentContext(tmp, { executablePath: CHROMIUM, headless: true, args: CHROMIUM_ARGS });
  try {
    const r = await builds(context, isolated.url);
    const { single, threads } = r;
    check(single.threads === 1, `the one-thread build says ${single.threads} threads`);
    check(threads.threads === THREADS, `initThreadPool(${THREADS}) gave ${threads.threads} threads`);
    check(threads.adapter.includes(`${THREADS} threads`), `the adapter does not say the threads: ${threads.adapter}`);
    for (const k of ["keypoints", "descriptors", "global", "matches"]) {
      check(same(single[k], threads[k]), `${k} differ between the builds (${single[k].length} and ${threads[k].length} values)`);
    }
    check(single.inliers === threads.inliers && single.inliers >= 50, `inliers: ${single.inliers} on one thread, ${threads.inliers} on ${THREADS}`);
    check(threads.errors.garbage.length > 10 && threads.errors.garbage === single.errors.garbage,
      `a non-image: "${threads.errors.garbage}" threaded, "${single.errors.garbage}" on one thread`);
    check(/no wgpu backend/.test(threads.errors.webgpu), `WebGPU in the threaded build: ${threads.errors.webgpu}`);
    log(`same features and ${threads.inliers} inliers on 1 and ${THREADS} threads; B extracted + matched in ` +
      `${single.ms.toFixed(0)} ms on 1 thread, ${threads.ms.toFixed(0)} ms on ${THREADS}; errors reach JS`);

    const want = Math.min(8, os.cpus().length);
    const onIsolated = await pageAdapter(context, isolated.url);
    check(onIsolated.isolated && onIsolated.adapter.includes(want === 1 ? "1 thread" : `${want} threads`),
      `the page on an isolated server: ${onIsolated.adapter} (isolated: ${onIsolated.isolated})`);
    const onPlain = await pageAdapter(context, plain.url);
    check(!onPlain.isolated && onPlain.adapter.includes("1 thread") &&
      (want === 1 || onPlain.adapter.includes("not cross-origin isolated")), `the page on a plain server: ${onPlain.adapter}`);
    log(`the page: ${onIsolated.adapter} when isolated, ${onPlain.adapter} when not`);
  } finally {
    await context.close().catch(() => {});
    isolated.kill();
    plain.kill();
    fs.rmSync(tmp, { recursive: true, force: true });
  }
}

main().then(() => console.log("test result: ok. 1 passed; 0 failed"), (e) => {
  console.error(`threads FAILED: ${e instanceof Failure ? e.message : e.stack}`);
  console.log("test result: FAILED. 0 passed; 1 failed");
  process.exit(1);
});
