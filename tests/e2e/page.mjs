// End-to-end test of the demo page in headless Chromium: loads the page, matches two photos
// through the file inputs, checks the figures and that the page stayed responsive, then a broken
// photo (clear error, page recovers) and offline reload (service worker).
// Run from the repo root: npm ci --prefix tests/e2e && node tests/e2e/page.mjs
// Env: CHROMIUM, UR2KID_DATA (default ../shared/data), E2E_MIN_INLIERS (default 100),
//      E2E_OUT (screenshot, default target/e2e/page.png), E2E_BACKEND (auto|webgpu|cpu).
import fs from "node:fs";
import os from "node:os";
import path from "node:path";
import { fileURLToPath } from "node:url";
import { chromium } from "playwright-core";
import { CHROMIUM, CHROMIUM_ARGS, startServer } from "./local.mjs";

const root = path.resolve(path.dirname(fileURLToPath(import.meta.url)), "../..");
const www = path.join(root, "www");
const data = path.resolve(root, process.env.UR2KID_DATA || "../shared/data");
const photoA = path.join(data, "pairs/dsc_0410.jpg");
const photoB = path.join(data, "pairs/dsc_0411.jpg");
const minInliers = Number(process.env.E2E_MIN_INLIERS ?? 100);
const corpus = path.join(root, "tests/corpus/out");
const shot = path.resolve(root, process.env.E2E_OUT || "target/e2e/page.png");
const phoneShot = shot.replace(/(\.png)?$/i, "-phone.png");
const MATCH_TIMEOUT = 240_000;  // CPU wasm on 2 cores
const MAX_GAP_MS = 500;

class Failure extends Error {}
const check = (ok, message) => { if (!ok) throw new Failure(message); };
const log = (...a) => console.log("[e2e]", ...a);

// Waits for body[data-state] to be `want`; an unexpected "error" state fails at once, with the message.
async function waitState(page, want, timeout) {
  try {
    await page.waitForFunction((w) => [w, "error"].includes(document.body.dataset.state), want, { timeout, polling: 250 });
  } catch {
    const now = await page.evaluate(() => [document.body.dataset.state, document.getElementById("status-text").textContent]);
    throw new Failure(`page did not reach state "${want}" within ${timeout / 1000} s (state "${now[0]}": ${now[1]})`);
  }
  const [state, error] = await page.evaluate(() => [document.body.dataset.state, document.getElementById("error").textContent]);
  check(state === want, `page reached state "${state}" instead of "${want}": ${error}`);
}

const text = (page, id) => page.locator(`#${id}`).textContent();

// Starts a setTimeout loop on the page's main thread; stopProbe returns the longest gap between ticks.
const startProbe = (page) => page.evaluate(() => {
  const p = (window.__probe = { max: 0, last: performance.now(), stop: false });
  const tick = () => {
    const now = performance.now();
    p.max = Math.max(p.max, now - p.last);
    p.last = now;
    if (!p.stop) setTimeout(tick, 16);
  };
  setTimeout(tick, 16);
});
const stopProbe = (page) => page.evaluate(() => { window.__probe.stop = true; return window.__probe.max; });

async function figures(page) {
  const f = {};
  for (const id of ["backend", "adapter", "keypoints-a", "keypoints-b", "matches", "inliers", "retrieval", "verdict"]) f[id] = (await text(page, id)).trim();
  return f;
}

async function run() {
  for (const f of ["pkg/ur2kid.js", "pkg/ur2kid_bg.wasm", "weights/ur2kid-lite0.bpk"]) {
    check(fs.existsSync(path.join(www, f)), `www/${f} is missing: run scripts/build-web first`);
  }
  for (const f of [photoA, photoB]) check(fs.existsSync(f), `test photo ${f} is missing (set UR2KID_DATA)`);

  const tmp = fs.mkdtempSync(path.join(os.tmpdir(), "ur2kid-e2e-"));
  const server = await startServer(www);
  let context;
  const cleanup = () => { server.kill(); };
  process.once("exit", cleanup);
  try {
    context = await chromium.launchPersistentContext(path.join(tmp, "profile"), {
      executablePath: CHROMIUM,
      headless: true,
      args: CHROMIUM_ARGS,
      viewport: { width: 1280, height: 900 },
    });
    const page = context.pages()[0] || (await context.newPage());
    page.on("pageerror", (e) => log("page error:", e.message));
    page.on("console", (m) => { if (m.type() === "error" || m.type() === "warning") log(`console ${m.type()}:`, m.text()); });

    // The first download of the weights arrives damaged (bytes flipped): the page must fetch
    // them again by itself, never start on the damaged copy, and come up ready.
    let weightRequests = 0;
    await context.route("**/weights/ur2kid-lite0.bpk", async (route) => {
      if (++weightRequests > 1) return route.continue();
      const real = await route.fetch();
      const body = Buffer.from(await real.body());
      for (let i = 1000; i < body.length; i += 100_000) body[i] ^= 0x40;
      await route.fulfill({ response: real, body });
    });
    const url = server.url;
    await page.goto(url);
    await waitState(page, "ready", 120_000);
    check(weightRequests >= 2, `damaged weights: ${weightRequests} download, no retry`);
    await context.unroute("**/weights/ur2kid-lite0.bpk");
    log("damaged weights on the first download: fetched again, matcher ready");
    // A download that breaks off, in a fresh browser (no service worker yet): fetched again too.
    {
      const other = await chromium.launch({ executablePath: CHROMIUM, args: CHROMIUM_ARGS });
      try {
        const fresh = await other.newPage();
        let tries = 0;
        await fresh.route("**/weights/ur2kid-lite0.bpk", (route) => (++tries > 1 ? route.continue() : route.abort("connectionreset")));
        await fresh.goto(url);
        await waitState(fresh, "ready", 120_000);
        check(tries >= 2, `an interrupted download was not tried again (${tries})`);
        log("weights download broken off: fetched again, matcher ready");
      } finally {
        await other.close();
      }
    }
    if (process.env.E2E_BACKEND) {
      await page.selectOption("#backend-select", process.env.E2E_BACKEND);
      await waitState(page, "ready", 120_000);
    }

    // 1. Match the pair through the file inputs, with the main thread under watch.
    await startProbe(page);
    const t0 = Date.now();
    await page.setInputFiles("#file-a", photoA);
    await page.setInputFiles("#file-b", photoB);
    await page.waitForFunction(() => document.body.dataset.state === "working", null, { timeout: 10_000 }).catch(() => {});
    // The controls must answer while the worker computes.
    const c0 = Date.now();
    await page.click("#show-outliers", { timeout: MAX_GAP_MS * 4 }).catch(() => {
      throw new Failure(`the show-outliers checkbox did not take a click within ${MAX_GAP_MS * 4} ms during the match`);
    });
    const clickMs = Date.now() - c0;
    await waitState(page, "done", MATCH_TIMEOUT);
    const endToEnd = (Date.now() - t0) / 1000;
    const gap = await stopProbe(page);
    const f = await figures(page);
    check(await page.isChecked("#show-outliers"), "the show-outliers checkbox did not respond to a click during the match");
    check(Number(f.inliers) >= minInliers, `inliers ${f.inliers} < ${minInliers} (E2E_MIN_INLIERS)`);
    const score = Number(f.retrieval);
    check(score > 0.5 && score <= 1.0, `retrieval score ${f.retrieval} is not in (0.5, 1.0]`);
    check(f.backend === "cpu" || f.backend === "webgpu", `backend shown is "${f.backend}"`);
    check(f.verdict.startsWith("Yes"), `the sample pair (one building) is not judged the same place: "${f.verdict}"`);
    check(await page.locator("#error").isHidden(), "the error box is visible after a successful match");
    fs.mkdirSync(path.dirname(shot), { recursive: true });
    await page.screenshot({ path: shot, fullPage: true });
    check(gap < MAX_GAP_MS, `the page froze: longest main-thread gap ${gap.toFixed(0)} ms during the match (limit ${MAX_GAP_MS} ms)`);

    // The same result laid out on a phone: stacked, no sideways scrolling.
    await page.setViewportSize({ width: 390, height: 844 });
    await page.evaluate(() => new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r))));
    const overflow = await page.evaluate(() => document.documentElement.scrollWidth - window.innerWidth);
    await page.screenshot({ path: phoneShot, fullPage: true });
    check(overflow <= 0, `the page is ${overflow} px wider than a 390 px phone screen`);
    await page.setViewportSize({ width: 1280, height: 900 });

    // 2. A file that is not an image: a clear error, then the page still works.
    const bad = path.join(tmp, "not-a-photo.jpg");
    fs.writeFileSync(bad, "this is text, not a JPEG\n".repeat(20));
    await page.setInputFiles("#file-a", bad);
    await waitState(page, "error", 60_000);
    const message = (await text(page, "error")).trim();
    check(await page.locator("#error").isVisible() && message.length > 0, "no visible error message for a non-image file");
    log(`error shown for a non-image file: ${message}`);
    // Cases of the bad-input corpus (tests/corpus, written by scripts/test-web): a
    // decompression bomb is refused from its header, before the browser decodes it.
    for (const [name, reason] of [["bomb-65535-png.png", "at most 16384"], ["bomb-16000-gif.gif", "max-pixels"],
      ["tiny-1x5000.png", "at least 32x32"], ["truncated-50pct-png.png", "unexpected end of file"]]) {
      await page.setInputFiles("#file-a", path.join(corpus, name));
      await waitState(page, "error", 60_000);
      const said = (await text(page, "error")).trim();
      check(said.includes(name) && said.includes(reason), `${name}: the page said "${said}", not "${reason}"`);
    }
    await page.setInputFiles("#file-a", photoA);
    await waitState(page, "done", MATCH_TIMEOUT);
    check(await page.locator("#error").isHidden(), "the error message stayed after a good photo replaced the bad one");
    const again = await figures(page);
    check(Number(again.inliers) >= minInliers, `after the error: inliers ${again.inliers} < ${minInliers}`);

    // The "fast" detail setting re-extracts both photos with a smaller network input.
    const tFast = Date.now();
    await page.selectOption("#detail-select", "fast");
    await waitState(page, "done", MATCH_TIMEOUT);
    const fastSeconds = (Date.now() - tFast) / 1000;
    const fast = await figures(page);
    check(Number(fast.inliers) >= minInliers / 2, `fast detail: inliers ${fast.inliers} < ${minInliers / 2}`);
    log(`fast detail: ${fast.inliers} inliers, retrieval ${fast.retrieval}, ${fastSeconds.toFixed(1)} s`);

    // Faults: a worker that crashes, a wasm trap, a lost WebGPU device (made by the page's test
    // hook): the page says so, starts a new matcher (on the CPU after WebGPU) and matches again.
    for (const [kind, says] of [["crash", "stopped"], ["trap", "failed"], ["gpu-lost", "WebGPU failed"]]) {
      await page.evaluate((k) => window.ur2kidTest.fault(k), kind);
      if (kind !== "crash") await page.setInputFiles("#file-a", photoA);   // the next extraction meets the fault
      await page.waitForFunction((s) => document.getElementById("notice").textContent.includes(s), says, { timeout: 60_000 });
      await waitState(page, "done", MATCH_TIMEOUT);
      const after = await figures(page);
      check(Number(after.inliers) >= minInliers / 2, `after the ${kind} fault: ${after.inliers} inliers`);
      log(`${kind}: "${(await text(page, "notice")).trim()}"; matched again, ${after.inliers} inliers`);
    }
    check(await page.$eval("#backend-select", (s) => s.value) === "cpu", "after WebGPU failed the backend is not the CPU");

    // "Try harder": photo B turned a quarter, which the features do not survive; the views do.
    const turned = await page.evaluate(async (b64) => {
      const bitmap = await createImageBitmap(new Blob([Uint8Array.from(atob(b64), (c) => c.charCodeAt(0))]));
      const canvas = new OffscreenCanvas(bitmap.height, bitmap.width);
      const g = canvas.getContext("2d");
      g.translate(bitmap.height, 0);
      g.rotate(Math.PI / 2);
      g.drawImage(bitmap, 0, 0);
      return Array.from(new Uint8Array(await (await canvas.convertToBlob({ type: "image/jpeg", quality: 0.92 })).arrayBuffer()));
    }, fs.readFileSync(photoB).toString("base64"));
    await page.setInputFiles("#file-b", { name: "turned.jpg", mimeType: "image/jpeg", buffer: Buffer.from(turned) });
    await waitState(page, "done", MATCH_TIMEOUT);
    const weak = await figures(page);
    check(await page.locator('[data-testid="try-harder"]').isVisible(), `no "Try harder" button for a turned photo (${weak.inliers} inliers)`);
    const tViews = Date.now();
    // Every status shown while the views run, to see their progress.
    await page.evaluate(() => {
      const status = document.getElementById("status-text");
      window.__statuses = [];
      new MutationObserver(() => window.__statuses.push(status.textContent))
        .observe(status, { childList: true, characterData: true, subtree: true });
    });
    await page.click('[data-testid="try-harder"]');
    await waitState(page, "done", MATCH_TIMEOUT + 30_000);
    const harder = await figures(page);
    const view = (await text(page, "view")).trim();
    const statuses = await page.evaluate(() => window.__statuses);
    const perView = statuses.filter((t) => /^Trying photo B .* \(view \d+ of \d+ planned; best so far \d+ inliers/.test(t));
    log(`turned photo B: ${weak.inliers} inliers, after trying harder ${harder.inliers} (${view}), ${((Date.now() - tViews) / 1000).toFixed(1)} s; progress shown: "${perView.join('", "')}"`);
    check(view.includes("turned 90°") && Number(harder.inliers) >= Math.max(minInliers / 2, 3 * Number(weak.inliers)),
      `trying harder did not undo the quarter turn: ${harder.inliers} inliers, ${view}`);
    check(perView.some((t) => t.startsWith("Trying photo B turned 90° (view 1 of")),
      `no progress per view while trying harder; statuses: ${JSON.stringify(statuses)}`);
    check(await page.locator('[data-testid="try-harder"]').isHidden(), "the button stays after trying harder");
    // The Views setting: "auto" matches the photos shown again at once, and every new pair with views.
    await page.selectOption("#views-select", "auto");
    await waitState(page, "done", MATCH_TIMEOUT);
    await page.setInputFiles("#file-b", { name: "turned-auto.jpg", mimeType: "image/jpeg", buffer: Buffer.from(turned) });
    await waitState(page, "done", MATCH_TIMEOUT + 30_000);
    const withSetting = await figures(page);
    const settingView = (await text(page, "view")).trim();
    log(`views setting "auto", turned photo B: ${withSetting.inliers} inliers (${settingView})`);
    check(settingView.includes("turned 90°") && Number(withSetting.inliers) >= 3 * Number(weak.inliers),
      `the auto setting did not undo the quarter turn: ${withSetting.inliers} inliers, ${settingView}`);
    check(await page.locator('[data-testid="try-harder"]').isHidden(), "a Try harder button with the auto setting");
    await page.selectOption("#views-select", "fast");
    await waitState(page, "done", MATCH_TIMEOUT);
    // A new photo while the last one is still being matched: only the newest pair is shown.
    await page.setInputFiles("#file-b", { name: "turned-again.jpg", mimeType: "image/jpeg", buffer: Buffer.from(turned) });
    await page.setInputFiles("#file-b", photoB);
    await waitState(page, "done", MATCH_TIMEOUT);
    const newest = await figures(page);
    check(Number(newest.inliers) >= minInliers && (await text(page, "name-b")).includes(path.basename(photoB)),
      `two photos B in a row: ${newest.inliers} inliers shown for ${await text(page, "name-b")}`);

    // 3. Offline: with the server gone, a reload must come up from the service worker's cache.
    const installed = await page.evaluate(() => Promise.race([
      navigator.serviceWorker.ready.then(() => true),
      new Promise((r) => setTimeout(() => r(false), 60_000)),
    ]));
    check(installed, "the service worker did not install (is every file in pkg/build.js served?)");
    server.kill();
    await server.stopped;
    await page.reload();
    await waitState(page, "ready", 120_000);
    check(await page.evaluate(() => !!navigator.serviceWorker.controller), "the reloaded page is not controlled by the service worker");
    // Offline too the threaded build runs (its files are cached, and the service worker keeps
    // the page cross-origin isolated); "auto" is the CPU here (WebGPU is a software adapter).
    const offlineAdapter = (await text(page, "adapter")).trim();
    check(os.cpus().length < 2 || / [2-8] threads/.test(offlineAdapter), `offline, the page runs ${offlineAdapter}`);

    console.log(`e2e ok: backend ${f.backend} ${f.adapter}, keypoints ${f["keypoints-a"]}/${f["keypoints-b"]}, ` +
      `matches ${f.matches}, inliers ${f.inliers}, retrieval ${f.retrieval}, end to end ${endToEnd.toFixed(1)} s, ` +
      `longest main-thread gap ${gap.toFixed(0)} ms, click ${clickMs} ms; error case ok; ` +
      `fast detail ${fast.inliers} inliers in ${fastSeconds.toFixed(1)} s; offline reload ok (${offlineAdapter}); ` +
      `screenshots ${path.relative(root, shot)}, ${path.relative(root, phoneShot)}`);
  } finally {
    await context?.close().catch(() => {});
    cleanup();
    process.removeListener("exit", cleanup);
    fs.rmSync(tmp, { recursive: true, force: true });
  }
}

// The last line in cargo's format, so that scripts/test counts this test with the others.
run().then(() => console.log("test result: ok. 1 passed; 0 failed"), (e) => {
  console.error(`e2e FAILED: ${e instanceof Failure ? e.message : e.stack || e}`);
  console.log("test result: FAILED. 0 passed; 1 failed");
  process.exitCode = 1;
});
