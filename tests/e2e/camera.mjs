// The camera session in headless Chromium with a fake camera fed by a clip whose every frame's
// homography is known (`cargo run --release --example clip`: graf's first photo turning 90° and
// back, zooming 2x and back, drifting and tilting, over another photo; each frame's number in
// its bottom rows):
// 1. the npm API (ur2kid/camera's startCamera, a Tracker in a worker, CPU, threaded build on 2
//    threads): the tracked corners within 5 px of the truth on >= 90% of processed frames,
//    no frame queued, the main thread never paused over 50 ms;
// 2. recognition: no reference, an index of 50 photos (graf's among 49 UKBench photos): the
//    session names graf and tracks it;
// 3. the page's Camera mode, following photo A, then anything in the Gallery (screenshots);
// 4. the camera permission refused: the page says so in words.
// Its last line: the frames a second processed while tracking (`N fps`).
// Run from the repo root after scripts/build-web: npm ci --prefix tests/e2e && node tests/e2e/camera.mjs
// Env: CHROMIUM, UR2KID_DATA, E2E_OUT (screenshots' folder, default target/e2e).
import { execFileSync } from "node:child_process";
import fs from "node:fs";
import os from "node:os";
import path from "node:path";
import { chromium } from "playwright-core";
import { CHROMIUM, CHROMIUM_ARGS, startServer } from "./local.mjs";

const root = path.resolve(import.meta.dirname, "../..");
const www = path.join(root, "www");
const data = path.resolve(root, process.env.UR2KID_DATA || "../shared/data");
const out = path.resolve(root, process.env.E2E_OUT || "target/e2e");
const TRACK_SECONDS = 12;
const THREADS = 2;

class Failure extends Error {}
const check = (ok, message) => { if (!ok) throw new Failure(message); };
const log = (...a) => console.log("[camera]", ...a);

// The harness: frames from the fake camera through startCamera to a Tracker in a worker.
const HARNESS = `<!doctype html><meta charset="utf-8"><video id="v" muted playsinline></video>
<script type="module">
  import { startCamera } from "./pkg/camera.js";
  const code = new OffscreenCanvas(640, 8).getContext("2d", { willReadFrequently: true });
  // The clip's frame number, from its bottom rows (ur2kid::track::clip::frame_number).
  const frameNumber = (bitmap) => {
    code.drawImage(bitmap, 0, bitmap.height - 8, 640, 8, 0, 0, 640, 8);
    const px = code.getImageData(0, 4, 640, 1).data;
    let n = 0;
    for (let bit = 0; bit < 16; bit++) {
      const x = bit * 40 + 20;
      if ((px[4 * x] + px[4 * x + 1] + px[4 * x + 2]) / 3 > 128) n |= 1 << bit;
    }
    return n;
  };
  const longest = { ms: 0 };
  new PerformanceObserver((l) => { for (const e of l.getEntries()) longest.ms = Math.max(longest.ms, e.duration); })
    .observe({ type: "longtask", buffered: true });
  window.run = async (options, seconds) => {
    const worker = new Worker("./harness-worker.js", { type: "module" });
    const answers = [];
    worker.onmessage = ({ data }) => answers.shift()?.(data);
    const ask = (m, t = []) => new Promise((r) => { answers.push(r); worker.postMessage(m, t); });
    const ready = await ask({ type: "init", ...options });
    if (ready.error) return { error: ready.error };
    const frames = [];
    let inFlight = 0, maxInFlight = 0;
    const camera = await startCamera({
      video: document.getElementById("v"),
      process: async (bitmap) => {
        const frame = frameNumber(bitmap);
        maxInFlight = Math.max(maxInFlight, ++inFlight);
        const r = await ask({ type: "frame", bitmap }, [bitmap]);
        inFlight--;
        if (r.error) throw new Error(r.error);
        frames.push({ frame, ...r.result });
        return r.result;
      },
    });
    const t0 = performance.now();
    await new Promise((r) => setTimeout(r, seconds * 1000));
    camera.stop();
    const ms = performance.now() - t0;
    const tracks = camera.stream.getTracks().map((t) => t.readyState);
    worker.terminate();
    return { ready, frames, ms, maxInFlight, longTaskMs: longest.ms, tracks };
  };
</script>`;

const HARNESS_WORKER = `
  import { load } from "./pkg/load.js";
  let tracker;
  const bytes = async (url) => new Uint8Array(await (await fetch(url)).arrayBuffer());
  onmessage = async ({ data }) => {
    try {
      if (data.type === "init") {
        const api = await load({ backend: "cpu", threads: data.threads });
        const matcher = await api.Matcher.create({ weights: await bytes("./weights/ur2kid-lite0.bpk"), backend: "cpu" });
        const graf = await bytes("./graf.png");
        if (data.collection) {
          const index = matcher.createIndex();
          await index.add("graf", graf);
          for (const name of data.collection) await index.add(name, await bytes("./ukbench/" + name));
          tracker = await matcher.track();
          // The recognised photo itself, for precise tracking (as the page gives its Gallery's).
          tracker.searchIn(index, { photo: (id) => (id === "graf" ? graf : undefined) });
        } else {
          tracker = await matcher.track({ reference: graf, id: "graf" });
        }
        postMessage({ threads: matcher.threads, backend: matcher.backend, isolated: self.crossOriginIsolated });
      } else {
        const result = await tracker.frame(data.bitmap);
        data.bitmap.close();
        postMessage({ result });
      }
    } catch (e) { postMessage({ error: String(e && e.message || e) }); }
  };`;

const errorOf = (truth, frame) => {
  const H = truth.homographies[frame.frame % truth.frames];
  const [w, h] = truth.photo;
  const corners = [[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]];
  const project = (m, [x, y]) => {
    const z = m[6] * x + m[7] * y + m[8];
    return [(m[0] * x + m[1] * y + m[2]) / z, (m[3] * x + m[4] * y + m[5]) / z];
  };
  if (!frame.homography) return Infinity;
  return Math.max(...corners.map((c) => {
    const [a, b] = [project(frame.homography, c), project(H, c)];
    return Math.hypot(a[0] - b[0], a[1] - b[1]);
  }));
};

async function launch(dir, args) {
  const browser = await chromium.launch({ executablePath: CHROMIUM, headless: true, args: [...CHROMIUM_ARGS, ...args] });
  return browser;
}

const FAKE_CAMERA = (clip) => ["--use-fake-device-for-media-stream", `--use-file-for-fake-video-capture=${clip}`];

async function run() {
  for (const f of ["pkg/ur2kid.js", "pkg/camera.js", "pkg/threads/ur2kid.js", "weights/ur2kid-lite0.bpk"]) {
    check(fs.existsSync(path.join(www, f)), `www/${f} is missing: run scripts/build-web first`);
  }
  const ukbench = path.join(data, "retrieval/ukbench-56/images");
  check(fs.existsSync(ukbench), `${ukbench} is missing (set UR2KID_DATA)`);
  fs.mkdirSync(out, { recursive: true });
  const tmp = fs.mkdtempSync(path.join(os.tmpdir(), "ur2kid-camera-"));
  execFileSync("cargo", ["run", "--release", "--quiet", "--example", "clip", "--", tmp], { cwd: root, stdio: "inherit" });
  const truth = JSON.parse(fs.readFileSync(path.join(tmp, "truth.json"), "utf8"));
  const clip = path.join(tmp, "clip.y4m");
  const site = path.join(tmp, "site");
  fs.mkdirSync(site);
  for (const [link, target] of [["pkg", path.join(www, "pkg")], ["weights", path.join(www, "weights")], ["ukbench", ukbench]]) {
    fs.symlinkSync(target, path.join(site, link));
  }
  fs.copyFileSync(path.join(tmp, "graf.png"), path.join(site, "graf.png"));
  fs.writeFileSync(path.join(site, "index.html"), HARNESS);
  fs.writeFileSync(path.join(site, "harness-worker.js"), HARNESS_WORKER);
  const harness = await startServer(site);
  const app = await startServer(www);
  const browsers = [];
  process.once("exit", () => { harness.kill(); app.kill(); });
  try {
    const browser = await launch(tmp, [...FAKE_CAMERA(clip), "--use-fake-ui-for-media-stream"]);
    browsers.push(browser);

    // 1. Tracking through the API.
    const page = await browser.newPage();
    page.on("console", (m) => { if (m.type() === "error") log("page:", m.text()); });
    await page.goto(harness.url);
    const tracked = await page.evaluate(([s, threads]) => window.run({ threads }, s), [TRACK_SECONDS, THREADS]);
    check(!tracked.error, `the harness failed: ${tracked.error}`);
    check(tracked.ready.isolated && tracked.ready.threads === THREADS, `not the threaded build on ${THREADS} threads: ${JSON.stringify(tracked.ready)}`);
    const frames = tracked.frames;
    check(frames.length >= 10, `only ${frames.length} frames processed in ${TRACK_SECONDS} s`);
    const errors = frames.map((f) => errorOf(truth, f));
    const within = errors.filter((e) => e <= 5).length;
    const states = frames.reduce((s, f) => ({ ...s, [f.state]: (s[f.state] ?? 0) + 1 }), {});
    const turned = frames.filter((f) => Math.abs((f.frame % truth.frames) - truth.frames / 2) <= truth.frames / 10);
    const sorted = [...errors].sort((a, b) => a - b);
    log(`tracking: ${frames.length} frames in ${(tracked.ms / 1000).toFixed(1)} s, states ${JSON.stringify(states)}, ` +
      `corners within 5 px on ${within} (${(100 * within / frames.length).toFixed(0)}%), median error ${sorted[sorted.length >> 1].toFixed(2)} px; ` +
      `${turned.length} frames near the 90° turn and 2x zoom, their worst ${Math.max(...turned.map((f) => errorOf(truth, f))).toFixed(2)} px; ` +
      `frames in flight at most ${tracked.maxInFlight}; longest main-thread task ${tracked.longTaskMs.toFixed(0)} ms; camera tracks after stop: ${tracked.tracks}`);
    check(within >= 0.9 * frames.length, `corners within 5 px on ${within} of ${frames.length} frames (< 90%)`);
    check(turned.length > 0 && turned.every((f) => errorOf(truth, f) <= 5), "a frame near the 90° turn and 2x zoom lost the photo");
    check(tracked.maxInFlight === 1, `${tracked.maxInFlight} frames were in flight at once`);
    check(tracked.longTaskMs <= 50, `the main thread paused ${tracked.longTaskMs} ms`);
    check(tracked.tracks.every((t) => t === "ended"), "stop() did not release the camera");
    const trackingFrames = frames.filter((f) => f.state === "tracking");
    const fps = frames.length / (tracked.ms / 1000);
    const median = (v) => [...v].sort((a, b) => a - b)[v.length >> 1];
    log(`a tracked frame takes ${median(trackingFrames.map((f) => f.timings.totalMs)).toFixed(0)} ms in the worker (median)`);

    // 2. Recognition among 50 photos.
    const names = fs.readdirSync(ukbench).filter((n) => /\.(jpe?g|png)$/i.test(n)).sort().slice(0, 49);
    await page.goto(harness.url);
    const recognised = await page.evaluate(([s, threads, collection]) => window.run({ threads, collection }, s), [8, THREADS, names]);
    check(!recognised.error, `the harness failed: ${recognised.error}`);
    const named = recognised.frames.filter((f) => f.reference === "graf" && f.corners);
    const searched = recognised.frames.filter((f) => f.searched);
    const good = named.filter((f) => errorOf(truth, f) <= 5);
    log(`recognition among ${names.length + 1} photos: ${recognised.frames.length} frames, ${searched.length} searched ` +
      `(${median(searched.map((f) => f.timings.totalMs)).toFixed(0)} ms each), graf named on ${named.length}, ` +
      `its corners within 5 px on ${good.length}; first named at frame ${recognised.frames.findIndex((f) => f.reference === "graf")}`);
    check(named.length >= 0.5 * recognised.frames.length, `graf named on only ${named.length} of ${recognised.frames.length} frames`);
    check(good.length >= 0.8 * named.length, `graf's corners within 5 px on only ${good.length} of ${named.length} frames`);
    check(recognised.frames.every((f) => !f.reference || f.reference === "graf"), "another photo was named");
    await page.close();

    // 3. The page's Camera mode.
    const context = await browser.newContext({ viewport: { width: 1280, height: 900 } });
    const app1 = await context.newPage();
    await app1.goto(app.url);
    await app1.waitForFunction(() => document.body.dataset.state === "ready" || document.body.dataset.state === "waiting", null, { timeout: 120_000 }).catch(() => {});
    await app1.setInputFiles("#file-a", path.join(tmp, "graf.png"));
    await app1.waitForFunction(() => /\d/.test(document.getElementById("keypoints-a").textContent), null, { timeout: 120_000 });
    await app1.goto(app.url + "#camera");
    await app1.selectOption("#camera-reference", "a");
    await app1.click("#camera-start");
    await app1.waitForFunction(() => document.getElementById("camera-state").textContent === "tracking", null, { timeout: 60_000 })
      .catch(async () => { throw new Failure(`the Camera view did not track photo A: ${await app1.locator("#camera-view").innerText()}`); });
    await app1.waitForTimeout(3000);
    const stats = await app1.evaluate(() => Object.fromEntries(["state", "photo", "inliers", "fps", "backend"]
      .map((k) => [k, document.getElementById(`camera-${k}`).textContent])));
    log("page, following photo A:", JSON.stringify(stats));
    check(stats.photo === "photo A" && /^\d+ of \d+$/.test(stats.inliers) && Number(stats.fps) > 0 && stats.backend.startsWith("cpu"),
      `the Camera view's figures: ${JSON.stringify(stats)}`);
    await app1.screenshot({ path: path.join(out, "camera.png") });
    await app1.click("#camera-stop");
    check(await app1.evaluate(() => document.getElementById("camera-video").srcObject === null), "Stop did not release the camera");
    log(`screenshot ${path.join(out, "camera.png")}`);

    // Anything in the Gallery: graf among UKBench photos, added through the page.
    await app1.goto(app.url + "#gallery");
    await app1.waitForFunction(() => document.getElementById("gallery-view").dataset.state === "ready", null, { timeout: 120_000 });
    await app1.setInputFiles('[data-testid="gallery-input"]', [path.join(tmp, "graf.png"), ...names.slice(0, 7).map((n) => path.join(ukbench, n))]);
    await app1.waitForFunction(() => document.getElementById("gallery-view").dataset.state === "indexing", null, { timeout: 10_000 }).catch(() => {});
    await app1.waitForFunction(() => document.getElementById("gallery-view").dataset.state === "ready" &&
      document.getElementById("gallery-count").textContent === "8", null, { timeout: 240_000 });
    await app1.goto(app.url + "#camera");
    await app1.selectOption("#camera-reference", "gallery");
    await app1.click("#camera-start");
    await app1.waitForFunction(() => document.getElementById("camera-photo").textContent === "graf.png" &&
      document.getElementById("camera-state").textContent === "tracking", null, { timeout: 60_000 })
      .catch(async () => { throw new Failure(`the Camera view did not recognise graf in the Gallery: ${await app1.locator("#camera-view").innerText()}`); });
    await app1.waitForTimeout(2000);
    const inGallery = await app1.evaluate(() => Object.fromEntries(["state", "photo", "inliers", "fps"]
      .map((k) => [k, document.getElementById(`camera-${k}`).textContent])));
    log("page, anything in the Gallery (8 photos):", JSON.stringify(inGallery));
    await app1.screenshot({ path: path.join(out, "camera-gallery.png") });
    await app1.click("#camera-stop");
    await context.close();

    // 4. The permission refused.
    const denied = await launch(tmp, FAKE_CAMERA(clip));
    browsers.push(denied);
    const app2 = await denied.newPage();
    await app2.goto(app.url + "#camera");
    await app2.selectOption("#camera-reference", "gallery");
    await app2.waitForFunction(() => document.body.dataset.state !== "loading", null, { timeout: 120_000 }).catch(() => {});
    await app2.click("#camera-start");
    await app2.waitForFunction(() => document.getElementById("camera-view").dataset.state === "error", null, { timeout: 60_000 });
    const message = await app2.locator("#camera-error").textContent();
    log("permission refused:", message);
    check(/permission was refused/.test(message), `the refusal was not said in words: ${message}`);
    console.log(`${fps.toFixed(1)} fps`);
  } finally {
    for (const b of browsers) await b.close().catch(() => {});
    harness.kill();
    app.kill();
  }
}

run().catch((e) => {
  console.error(e instanceof Failure ? `camera e2e FAILED: ${e.message}` : e);
  process.exit(1);
});
