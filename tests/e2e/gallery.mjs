// End-to-end test of the page's Gallery in headless Chromium: adds UKBench photos (and two bad
// files) through the multi-file input, checks the collection survives a reload (IndexedDB) and
// a damaged saved index (indexed again), adds a folder with a subfolder through the folder
// picker, runs a query by clicking a photo, checks that the best result shows the same object,
// opens it in the two-photo view, then clears the collection. Then a small collection as a new
// user meets it: the page served by plain `python3 -m http.server` (not cross-origin isolated,
// so the first visit runs the one-thread build and the reload, isolated by the service worker,
// the threaded one), four photos of two objects (each photo's index record stored as it is added),
// a search by clicking a photo, a reload, the same search again, and a search by a photo
// dropped on the query zone.
// Run from the repo root after scripts/build-web and `npm ci --prefix tests/e2e`:
//   node tests/e2e/gallery.mjs
// Env: CHROMIUM, UR2KID_DATA (default ../shared/data), E2E_BACKEND (default cpu),
//      GALLERY_PHOTOS (default 12: the first groups of four of ukbench-56), GALLERY_SCENARIO
//      (large or small: that one alone).
import fs from "node:fs";
import os from "node:os";
import path from "node:path";
import { fileURLToPath } from "node:url";
import { chromium } from "playwright-core";
import { CHROMIUM, CHROMIUM_ARGS, startServer, ukbenchGroups } from "./local.mjs";

const root = path.resolve(path.dirname(fileURLToPath(import.meta.url)), "../..");
const data = path.resolve(root, process.env.UR2KID_DATA || "../shared/data");
const ukbench = path.join(data, "retrieval/ukbench-56");
const count = Number(process.env.GALLERY_PHOTOS ?? 12);
const backend = process.env.E2E_BACKEND || "cpu";
const INDEX_TIMEOUT = 30_000 + count * 10_000;
const MAX_GAP_MS = 500;
// Two photos of each of two objects, and a third photo of the first object to drop as a query.
const PHOTOS = ["ukbench00000.jpg", "ukbench00001.jpg", "ukbench00004.jpg", "ukbench00005.jpg"];
const DROPPED = "ukbench00002.jpg";
const SEARCH_TIMEOUT = 60_000;

class Failure extends Error {}
const check = (ok, message) => { if (!ok) throw new Failure(message); };
const log = (...a) => console.log("[gallery]", ...a);

const labels = () => ukbenchGroups(ukbench);

const view = (page) => page.evaluate(() => ({
  state: document.getElementById("gallery-view").dataset.state,
  status: document.getElementById("gallery-status").textContent,
  error: document.getElementById("gallery-error").textContent,
  isolated: self.crossOriginIsolated,
}));

async function galleryState(page, want, timeout, what) {
  try {
    await page.waitForFunction((w) => [w, "error"].includes(document.getElementById("gallery-view").dataset.state),
      want, { timeout, polling: 250 });
  } catch {
    const s = await view(page);
    throw new Failure(`${what}: the gallery did not reach "${want}" within ${timeout / 1000} s (state "${s.state}": ${s.status})`);
  }
  const s = await view(page);
  check(s.state === want, `${what}: the gallery is in state "${s.state}": ${s.error}`);
}

async function pageReady(page) {
  await page.waitForFunction(() => ["ready", "error"].includes(document.body.dataset.state), null, { timeout: 120_000 });
  const state = await page.evaluate(() => document.body.dataset.state);
  check(state === "ready", `the matcher did not start: ${await page.textContent("#error")}`);
}

const paths = (page, testid) => page.locator(`[data-testid="${testid}"]`).evaluateAll((els) => els.map((e) => e.dataset.path));

// Opens the page's Gallery in a fresh profile (served cross-origin isolated, as scripts/serve
// does, or by plain `python3 -m http.server`), on the CPU backend unless E2E_BACKEND says
// otherwise, runs `scenario({ page, tmp })`, and cleans up whatever happens.
async function inGallery(isolated, scenario) {
  const tmp = fs.mkdtempSync(path.join(os.tmpdir(), "ur2kid-gallery-"));
  const server = await startServer(path.join(root, "www"), { isolated });
  let context;
  try {
    context = await chromium.launchPersistentContext(path.join(tmp, "profile"), {
      executablePath: CHROMIUM, headless: true, args: CHROMIUM_ARGS, viewport: { width: 1280, height: 900 },
    });
    const page = context.pages()[0] || (await context.newPage());
    page.on("pageerror", (e) => log("page error:", e.message));
    page.on("console", (m) => { if (m.type() === "error") log("console error:", m.text()); });
    page.on("dialog", (d) => d.accept());
    await page.goto(server.url);
    await pageReady(page);
    await page.selectOption("#backend-select", backend);
    await pageReady(page);
    await page.click("#tab-gallery");
    await galleryState(page, "ready", 120_000, "opening");
    return await scenario({ page, tmp });
  } finally {
    await context?.close().catch(() => {});
    server.kill();
    fs.rmSync(tmp, { recursive: true, force: true });
  }
}

async function largeCollection() {
  check(fs.existsSync(path.join(root, "www/pkg/ur2kid.js")), "www/pkg is missing: run scripts/build-web first");
  check(fs.existsSync(ukbench), `${ukbench} is missing (set UR2KID_DATA)`);
  const group = labels();
  const names = [...group.keys()].slice(0, count);
  const folderNames = [...group.keys()].slice(count, count + 2);
  check(names.length === count && count >= 8 && folderNames.length === 2, `need at least 10 UKBench photos, have ${group.size}`);

  await inGallery(true, async ({ page, tmp }) => {
    check((await paths(page, "gallery-item")).length === 0, "a fresh profile has photos in its gallery");

    // 1. Add the photos, a broken JPEG and a text file; the page must stay responsive.
    const broken = path.join(tmp, "broken.jpg");
    fs.writeFileSync(broken, fs.readFileSync(path.join(ukbench, "images", names[0])).subarray(0, 300));
    const notes = path.join(tmp, "notes.txt");
    fs.writeFileSync(notes, "not a photo\n");
    await page.evaluate(() => {
      const p = (window.__probe = { max: 0, last: performance.now(), stop: false });
      const tick = () => { const now = performance.now(); p.max = Math.max(p.max, now - p.last); p.last = now; if (!p.stop) setTimeout(tick, 16); };
      setTimeout(tick, 16);
    });
    const t0 = Date.now();
    const files = names.map((n) => path.join(ukbench, "images", n));
    // A decompression bomb of the bad-input corpus (tests/corpus), refused from its header.
    const bomb = path.join(root, "tests/corpus/out/bomb-16000-png.png");
    await page.setInputFiles('[data-testid="gallery-input"]', [...files.slice(0, 2), broken, notes, bomb, ...files.slice(2)]);
    await galleryState(page, "indexing", 10_000, "adding");
    await galleryState(page, "ready", INDEX_TIMEOUT, "indexing");
    const seconds = (Date.now() - t0) / 1000;
    const gap = await page.evaluate(() => { window.__probe.stop = true; return window.__probe.max; });
    const indexed = await paths(page, "gallery-item");
    check(indexed.length === count && names.every((n) => indexed.includes(n)), `indexed ${indexed.length} photos, expected ${count}: ${indexed}`);
    const warnings = await page.locator("#gallery-warnings li").allTextContents();
    check(warnings.some((w) => w.includes("bomb-16000-png.png") && w.includes("max-pixels")),
      `the decompression bomb was not refused for its size: ${JSON.stringify(warnings)}`);
    check(warnings.some((w) => w.includes("broken.jpg")) && warnings.some((w) => w.includes("notes.txt")),
      `the broken JPEG and the text file were not reported as skipped: ${JSON.stringify(warnings)}`);
    check(gap < MAX_GAP_MS, `the page froze: longest main-thread gap ${gap.toFixed(0)} ms while indexing (limit ${MAX_GAP_MS} ms)`);
    const status = await page.textContent("#gallery-status");
    log(`indexed ${count} photos in ${seconds.toFixed(1)} s (${(count / seconds).toFixed(2)} photos/s end to end); status: ${status}`);

    // 2. A reload finds the collection in IndexedDB, without indexing it again.
    await page.reload();
    await galleryState(page, "ready", 120_000, "reopening");
    const kept = await paths(page, "gallery-item");
    check(kept.length === count, `after a reload the gallery shows ${kept.length} photos, expected ${count}`);
    check(!(await page.textContent("#gallery-status")).startsWith("Indexing"), "the reload indexed the photos again");

    // 2b. A saved index that cannot be read: a warning, and the stored photos indexed again.
    await page.evaluate(() => new Promise((resolve, reject) => {
      const req = indexedDB.open("ur2kid-gallery", 2);
      req.onsuccess = () => {
        const t = req.result.transaction("meta", "readwrite");
        t.objectStore("meta").put(new TextEncoder().encode("{ not a header"), "header");
        t.oncomplete = () => { req.result.close(); resolve(); };
        t.onerror = () => reject(t.error);
      };
      req.onerror = () => reject(req.error);
    }));
    await page.reload();
    await galleryState(page, "ready", INDEX_TIMEOUT, "reopening with a damaged index");
    const reindexed = await page.textContent("#gallery-status");
    const damaged = await page.locator("#gallery-warnings li").allTextContents();
    check(damaged.some((w) => w.includes("could not be read")), `no warning about the damaged index: ${JSON.stringify(damaged)}`);
    check(reindexed.includes(`${count} indexed`) && (await paths(page, "gallery-item")).length === count,
      `the photos were not indexed again after the index was damaged: ${reindexed}`);

    // 2c. A folder (with a subfolder and a text file) through the folder picker.
    const folder = path.join(tmp, "trip");
    fs.mkdirSync(path.join(folder, "day2"), { recursive: true });
    fs.copyFileSync(path.join(ukbench, "images", folderNames[0]), path.join(folder, folderNames[0]));
    fs.copyFileSync(path.join(ukbench, "images", folderNames[1]), path.join(folder, "day2", folderNames[1]));
    fs.writeFileSync(path.join(folder, "day2", "list.txt"), "not a photo\n");
    await page.setInputFiles("#gallery-folder", folder);
    await galleryState(page, "indexing", 10_000, "adding a folder");
    await galleryState(page, "ready", INDEX_TIMEOUT, "indexing a folder");
    const withFolder = await paths(page, "gallery-item");
    check(withFolder.length === count + 2 && folderNames.every((n) => withFolder.includes(n)),
      `after adding the folder the gallery shows ${withFolder.length} photos, expected ${count + 2}: ${withFolder}`);
    const folderWarnings = await page.locator("#gallery-warnings li").allTextContents();
    check(folderWarnings.some((w) => w.includes("trip/day2/list.txt")), `the folder's text file was not reported: ${JSON.stringify(folderWarnings)}`);

    // 3. A query by clicking a photo: the best result shows the same object.
    const query = names[4];
    const tq = Date.now();
    await page.click(`[data-testid="gallery-item"][data-path="${query}"]`);
    await page.waitForSelector('[data-testid="gallery-result"]', { timeout: 120_000 });
    await galleryState(page, "ready", 120_000, "searching");
    const results = await paths(page, "gallery-result");
    const searchSeconds = (Date.now() - tq) / 1000;
    check(!results.includes(query), `the query ${query} is among its own results`);
    check(group.get(results[0]) === group.get(query), `best result for ${query} is ${results[0]}, another object (results: ${results})`);
    const same = results.slice(0, 3).filter((r) => group.get(r) === group.get(query)).length;
    const facts = await page.locator('[data-testid="gallery-result"] .facts').first().textContent();
    log(`query ${query}: ${results.slice(0, 5).join(", ")}; ${same}/3 of the top three the same object; best: ${facts}; ${searchSeconds.toFixed(1)} s`);
    check(facts.includes("re-ranked"), `the best result is not marked re-ranked: ${facts}`);

    // 4. The best result opens in the two-photo view with its matches.
    await page.click('[data-testid="gallery-result"] >> nth=0');
    await page.waitForFunction(() => ["done", "error"].includes(document.body.dataset.state) && location.hash === "#pair", null, { timeout: 240_000 });
    const inliers = Number(await page.textContent("#inliers"));
    check(await page.evaluate(() => document.body.dataset.state) === "done", `the pair view failed: ${await page.textContent("#error")}`);
    check(inliers >= 20, `the pair view found ${inliers} inliers for ${query} and ${results[0]}`);

    // 5. The folder's two photos (one in its subfolder) find each other.
    await page.click("#tab-gallery");
    await galleryState(page, "ready", 60_000, "back to the gallery");
    check(group.get(folderNames[0]) === group.get(folderNames[1]), "the folder's photos show one object");
    await page.click(`[data-testid="gallery-item"][data-path="${folderNames[0]}"]`);
    await page.waitForFunction((n) => document.querySelector('[data-testid="gallery-result"]')?.dataset.path === n, folderNames[1], { timeout: 120_000 })
      .catch(async () => { throw new Failure(`the subfolder's ${folderNames[1]} is not the best result for ${folderNames[0]}: ${await paths(page, "gallery-result")}`); });
    await galleryState(page, "ready", 60_000, "searching from the folder");

    // 6. Clear: nothing left, after a reload too.
    await page.click("#gallery-clear");
    await page.waitForFunction(() => document.querySelectorAll('[data-testid="gallery-item"]').length === 0, null, { timeout: 10_000 });
    await page.reload();
    await galleryState(page, "ready", 120_000, "reopening after clear");
    check((await paths(page, "gallery-item")).length === 0, "photos came back after clearing the collection and reloading");

    console.log(`gallery ok: ${count} photos indexed at ${(count / seconds).toFixed(2)} photos/s (backend ${backend}), ` +
      `kept across a reload, query ${query} -> ${results[0]} (${searchSeconds.toFixed(1)} s), pair view ${inliers} inliers, ` +
      `longest main-thread gap ${gap.toFixed(0)} ms, clear ok`);
  });
}

// Waits for the results of a search just started (the old ones are cleared first), or fails
// with what the page shows.
async function results(page, what) {
  try {
    await page.waitForFunction(() => {
      const box = document.getElementById("gallery-results-box");
      const state = document.getElementById("gallery-view").dataset.state;
      return (box.dataset.fresh === "1" && !box.hidden && state === "ready") || state === "error" ||
        !document.getElementById("gallery-error").hidden;
    }, null, { timeout: SEARCH_TIMEOUT, polling: 250 });
  } catch {
    const s = await view(page);
    throw new Failure(`${what}: no results within ${SEARCH_TIMEOUT / 1000} s (state "${s.state}": ${s.status})`);
  }
  const s = await view(page);
  check(s.state === "ready" && !s.error, `${what}: ${s.error || s.status}`);
  return paths(page, "gallery-result");
}

// Marks the results shown so far as old, so that `results` waits for the next ones.
const markOld = (page) => page.evaluate(() => { document.getElementById("gallery-results-box").dataset.fresh = "0"; });
const watchResults = (page) => page.evaluate(() => {
  const box = document.getElementById("gallery-results-box");
  const results = [document.getElementById("results-for"), document.getElementById("gallery-results")];
  const observer = new MutationObserver(() => { box.dataset.fresh = "1"; });
  for (const el of results) observer.observe(el, { childList: true, subtree: true, characterData: true });
});

async function searchByClick(page, group, name, what) {
  await markOld(page);
  await page.click(`[data-testid="gallery-item"][data-path="${name}"]`);
  const found = await results(page, what);
  check(found.length > 0 && !found.includes(name), `${what}: results ${JSON.stringify(found)}`);
  check(group.get(found[0]) === group.get(name), `${what}: the best result ${found[0]} shows another object (${found})`);
  return found;
}

async function searchByDrop(page, group, file, what) {
  await markOld(page);
  const dataTransfer = await page.evaluateHandle(({ name, b64 }) => {
    const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
    const dt = new DataTransfer();
    dt.items.add(new File([bytes], name, { type: "image/jpeg" }));
    return dt;
  }, { name: path.basename(file), b64: fs.readFileSync(file).toString("base64") });
  await page.dispatchEvent("#query-drop", "drop", { dataTransfer });
  const found = await results(page, what);
  check(found.length === PHOTOS.length, `${what}: ${found.length} results for ${PHOTOS.length} photos (${found})`);
  check(group.get(found[0]) === group.get(path.basename(file)), `${what}: the best result ${found[0]} shows another object (${found})`);
  return found;
}

async function smallCollection() {
  const group = labels();
  await inGallery(false, async ({ page }) => {
    await watchResults(page);

    await page.setInputFiles('[data-testid="gallery-input"]', PHOTOS.map((n) => path.join(ukbench, "images", n)));
    await galleryState(page, "indexing", 10_000, "adding");
    await galleryState(page, "ready", 120_000, "indexing");
    check((await paths(page, "gallery-item")).length === PHOTOS.length, "not every photo was indexed");
    const before = await searchByClick(page, group, PHOTOS[0], "search before the reload");
    log(`small: before the reload (isolated: ${(await view(page)).isolated}): ${PHOTOS[0]} -> ${before}`);

    // A click at once after the reload, as the photos show from storage while the collection
    // is still opening: the search waits for it rather than being lost.
    await page.reload();
    await page.waitForSelector('[data-testid="gallery-item"]');
    await watchResults(page);
    const clickedIn = await page.evaluate((name) => {
      const state = document.getElementById("gallery-view").dataset.state;
      document.querySelector(`[data-testid="gallery-item"][data-path="${name}"]`).click();
      return state;
    }, PHOTOS[1]);
    const early = await results(page, `a click in state "${clickedIn}" as the page reopens`);
    check(group.get(early[0]) === group.get(PHOTOS[1]), `a click as the page reopens: the best result ${early[0]} shows another object (${early})`);
    log(`small: clicked ${PHOTOS[1]} in state "${clickedIn}" right after the reload -> ${early}`);
    await pageReady(page);
    await galleryState(page, "ready", 120_000, "reopening");
    const reopened = await view(page);
    check((await paths(page, "gallery-item")).length === PHOTOS.length, `after the reload: ${reopened.status}`);
    const after = await searchByClick(page, group, PHOTOS[0], "search by a click after the reload");
    log(`small: after the reload (isolated: ${reopened.isolated}): ${PHOTOS[0]} -> ${after}`);
    const dropped = await searchByDrop(page, group, path.join(ukbench, "images", DROPPED), "search by a dropped photo after the reload");
    log(`small: dropped ${DROPPED} -> ${dropped}`);
    console.log(`gallery ok (small collection): ${PHOTOS.length} photos (backend ${backend}, plain server), ` +
      `searched before and after a reload, by click and by drop`);
  });
}

// The last lines in cargo's format, so that scripts/test counts these tests with the others.
const only = process.env.GALLERY_SCENARIO;   // "large" or "small": that one alone
for (const [name, scenario] of [["large", largeCollection], ["small", smallCollection]]) {
  if (only && only !== name) continue;
  try {
    await scenario();
    console.log(`test result: ok. 1 passed; 0 failed (gallery, ${name} collection)`);
  } catch (e) {
    console.error(`gallery FAILED (${name} collection): ${e instanceof Failure ? e.message : e.stack || e}`);
    console.log(`test result: FAILED. 0 passed; 1 failed (gallery, ${name} collection)`);
    process.exitCode = 1;
  }
}
