// The camera session in headless Chromium with a fake camera fed by a clip whose every frame's
// homography is known (`cargo run --release --example clip`: graf's first photo turning 90° and
// back, zooming 2x and back, drifting and tilting, over another photo; each frame's number in
// its bottom rows):
// 1. the npm API (ur2kid/camera's startCamera, a Tracker in a worker, CPU, threaded build on 2
//    threads): the tracked corners within 5 px of the truth on >= 90% of processed frames,
//    no frame queued, the main thread never paused over 50 ms;
// 2. recognition: no reference, an index of 50 photos (graf's among 49 UKBench photos): the
//    session names graf and tracks it (and in the page's Gallery of 50);
// 3. the page's Camera mode, following photo A, then anything in the Gallery, and the warp view
//    of two photos verified by a homography, the epipolar line with the fundamental matrix
//    (screenshots);
// 4. the camera permission refused: the page says so in words (and no camera, or one held by
//    another tab, in cameraError's words).
// Its last line: the frames a second processed while tracking (`N fps`).
// Run from the repo root after scripts/build-web: npm ci --prefix tests/e2e && node tests/e2e/camera.mjs
// Env: CHROMIUM, UR2KID_DATA, E2E_OUT (screenshots' folder, default target/e2e).
import fs from "node:fs";
import path from "node:path";
import { cameraSite, cornerError, fakeCamera, launch, median } from "./camera-harness.mjs";
import { startServer } from "./local.mjs";

const root = path.resolve(import.meta.dirname, "../..");
const www = path.join(root, "www");
const data = path.resolve(root, process.env.UR2KID_DATA || "../shared/data");
const out = path.resolve(root, process.env.E2E_OUT || "target/e2e");
const TRACK_SECONDS = 12;
const THREADS = 2;

class Failure extends Error {}
const check = (ok, message) => { if (!ok) throw new Failure(message); };
const log = (...a) => console.log("[camera]", ...a);

async function run() {
  fs.mkdirSync(out, { recursive: true });
  const site = await cameraSite(data);
  const { truth, clip, names, ukbench, server: harness } = site;
  const tmp = site.dir;
  const errorOf = cornerError;
  const app = await startServer(www);
  const browsers = [];
  process.once("exit", () => { harness.kill(); app.kill(); });
  try {
    const browser = await launch([...fakeCamera(clip), "--use-fake-ui-for-media-stream"]);
    browsers.push(browser);

    // 1. Tracking through the API.
    const page = await browser.newPage();
    page.on("console", (m) => { if (m.type() === "error") log("page:", m.text()); });
    await page.goto(harness.url);
    const tracked = await page.evaluate(([s, threads]) => window.run({ backend: "cpu", threads }, s), [TRACK_SECONDS, THREADS]);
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
    log(`a tracked frame takes ${median(trackingFrames.map((f) => f.timings.totalMs)).toFixed(0)} ms in the worker (median)`);

    // 2. Recognition among 50 photos.
    await page.goto(harness.url);
    const recognised = await page.evaluate(([s, threads, collection]) => window.run({ backend: "cpu", threads, collection }, s), [8, THREADS, names.slice(0, 49)]);
    check(!recognised.error, `the harness failed: ${recognised.error}`);
    const named = recognised.frames.filter((f) => f.reference === "graf" && f.corners);
    const searched = recognised.frames.filter((f) => f.searched);
    const good = named.filter((f) => errorOf(truth, f) <= 5);
    log(`recognition among 50 photos: ${recognised.frames.length} frames, ${searched.length} searched ` +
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

    // The warp view of two photos: graf 1 and 3 (a wall seen from 40° apart) verified by a
    // homography, B warped onto A with the slider; with the fundamental matrix, the epipolar line.
    await app1.goto(app.url + "#pair");
    await app1.selectOption("#model-select", "homography");
    await app1.setInputFiles("#file-b", path.join(data, "homography/oxford-affine/graf/img3.png"));
    await app1.waitForFunction(() => document.body.dataset.state === "done", null, { timeout: 240_000 });
    await app1.waitForFunction(() => !document.getElementById("warp-controls").hidden, null, { timeout: 10_000 });
    const boxA = async (blend) => {
      await app1.fill("#warp-blend", String(blend));
      await app1.waitForTimeout(300);
      return app1.evaluate(() => {
        const c = /** @type {HTMLCanvasElement} */ (document.getElementById("canvas"));
        // Photo A's box: the left part, as wide as A is for the canvas's height.
        const w = Math.floor(c.height * 800 / 640);
        return Array.from(c.getContext("2d").getImageData(0, 0, w, c.height).data.filter((_, i) => i % 4 === 1));
      });
    };
    const [a0, a100] = [await boxA(0), await boxA(100)];
    const diff = a0.reduce((sum, v, i) => sum + Math.abs(v - a100[i]), 0) / a0.length;
    await app1.screenshot({ path: path.join(out, "warp.png") });
    log(`warp view: photo A against B warped onto it, mean difference ${diff.toFixed(1)} levels (green channel)`);
    check(diff > 0.5 && diff < 40, `B warped onto A differs from A by ${diff.toFixed(1)} levels: not drawn, or not aligned`);
    await app1.selectOption("#model-select", "fundamental");
    await app1.waitForFunction(() => document.body.dataset.state === "done" && !document.getElementById("epipolar-hint").hidden, null, { timeout: 240_000 });
    const canvasBox = await app1.locator("#canvas").boundingBox();
    const shotOf = () => app1.evaluate(() => document.getElementById("canvas").toDataURL());
    const before = await shotOf();
    await app1.mouse.move(canvasBox.x + canvasBox.width * 0.2, canvasBox.y + canvasBox.height * 0.5);
    await app1.waitForTimeout(300);
    check((await shotOf()) !== before, "no epipolar line drawn under the pointer");
    await app1.screenshot({ path: path.join(out, "epipolar.png") });
    log(`screenshots ${path.join(out, "warp.png")}, ${path.join(out, "epipolar.png")}`);

    // Anything in the Gallery: graf among 49 UKBench photos, added through the page.
    await app1.goto(app.url + "#gallery");
    await app1.waitForFunction(() => document.getElementById("gallery-view").dataset.state === "ready", null, { timeout: 120_000 });
    await app1.setInputFiles('[data-testid="gallery-input"]', [path.join(tmp, "graf.png"), ...names.slice(0, 49).map((n) => path.join(ukbench, n))]);
    await app1.waitForFunction(() => document.getElementById("gallery-view").dataset.state === "indexing", null, { timeout: 10_000 }).catch(() => {});
    await app1.waitForFunction(() => document.getElementById("gallery-view").dataset.state === "ready" &&
      document.getElementById("gallery-count").textContent === "50", null, { timeout: 300_000 });
    await app1.goto(app.url + "#camera");
    await app1.selectOption("#camera-reference", "gallery");
    await app1.click("#camera-start");
    await app1.waitForFunction(() => document.getElementById("camera-photo").textContent === "graf.png" &&
      document.getElementById("camera-state").textContent === "tracking", null, { timeout: 60_000 })
      .catch(async () => { throw new Failure(`the Camera view did not recognise graf in the Gallery: ${await app1.locator("#camera-view").innerText()}`); });
    await app1.waitForTimeout(2000);
    const inGallery = await app1.evaluate(() => Object.fromEntries(["state", "photo", "inliers", "fps"]
      .map((k) => [k, document.getElementById(`camera-${k}`).textContent])));
    log("page, anything in the Gallery (50 photos):", JSON.stringify(inGallery));
    await app1.screenshot({ path: path.join(out, "camera-gallery.png") });
    await app1.click("#camera-stop");
    await context.close();

    // 4. The permission refused.
    const denied = await launch(fakeCamera(clip));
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
    // No camera, or one another tab holds: what getUserMedia rejects with then, in words.
    const said = await app2.evaluate(async () => {
      const { cameraError } = await import("./pkg/camera.js");
      return ["NotFoundError", "NotReadableError", "SecurityError", "TypeError"].map((name) => {
        const e = cameraError(Object.assign(new Error("raw"), { name }));
        return [e.code, e.message];
      });
    });
    log("other refusals:", JSON.stringify(said));
    check(said[0][0] === "no-camera" && /no camera was found/.test(said[0][1]) && said[1][0] === "camera-busy" &&
      /another tab/.test(said[1][1]) && said[2][0] === "camera-denied" && said[3][0] === "camera-failed",
      `other refusals: ${JSON.stringify(said)}`);
    console.log(`test result: ok. 4 passed; 0 failed (camera: tracked corners within 5 px on ${within} of ${frames.length} frames; ` +
      "recognised among 50; the page's Camera mode and warp view; a refused permission)");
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
