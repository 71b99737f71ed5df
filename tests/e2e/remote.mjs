// End-to-end test of a collection on a web server: photos indexed natively (`ur2kid index` at
// the Gallery's setting, then `ur2kid export`), served with the index file by a range server on
// another origin (as a CDN would), opened by the page's Gallery from `?index=URL` in headless
// Chromium, searched with a dropped photo; the bytes each step fetched are counted at the
// server. Then the same file from a server that ignores ranges (read whole), and from one that
// corrupts every record it sends (the hits stay, in their global order, not re-ranked).
// Run from the repo root after scripts/build-web, `cargo build --release` and
// `npm ci --prefix tests/e2e`:   node tests/e2e/remote.mjs
// Env: CHROMIUM, UR2KID_DATA (default ../shared/data), UR2KID_BIN (default the release build).
import { execFileSync } from "node:child_process";
import fs from "node:fs";
import os from "node:os";
import path from "node:path";
import { fileURLToPath } from "node:url";
import { chromium } from "playwright-core";
import { CHROMIUM, CHROMIUM_ARGS, startRangeServer, startServer, ukbenchGroups } from "./local.mjs";

const root = path.resolve(path.dirname(fileURLToPath(import.meta.url)), "../..");
const data = path.resolve(root, process.env.UR2KID_DATA || "../shared/data");
const ukbench = path.join(data, "retrieval/ukbench-56");
const targetDir = process.env.CARGO_TARGET_DIR ? path.resolve(root, process.env.CARGO_TARGET_DIR) : path.join(root, "target");
const bin = process.env.UR2KID_BIN || path.join(targetDir, "release/ur2kid");
const QUERY = "ukbench00002.jpg";   // object 0; its three other photos are in the collection
const PHOTOS = 40;
// The Gallery's search (gallery.js): 12 hits, all re-ranked; the budget is 2 MB for 20.
const MAX_SEARCH_BYTES = 2e6;

class Failure extends Error {}
const check = (ok, message) => { if (!ok) throw new Failure(message); };
const log = (...a) => console.log("[remote]", ...a);

const groups = () => ukbenchGroups(ukbench);

// The collection as a site: site/photos/*.jpg and site/collection.ur2kid (ids are relative to
// the index's folder, so the page finds each photo beside it).
function buildSite(tmp) {
  const site = path.join(tmp, "site");
  const photos = path.join(site, "photos");
  fs.mkdirSync(photos, { recursive: true });
  const names = [...groups().keys()].slice(0, PHOTOS).filter((n) => n !== QUERY);
  for (const n of names) fs.copyFileSync(path.join(ukbench, "images", n), path.join(photos, n));
  const weights = path.join(root, "weights/ur2kid-lite0.bpk");
  const run = (...args) => execFileSync(bin, [...args, "--weights", weights], { stdio: ["ignore", "pipe", "pipe"] }).toString();
  log(run("index", photos, "--out", path.join(site, "store.idx"), "--max-size", "640").trim());
  log(run("export", path.join(site, "store.idx"), "--out", path.join(site, "collection.ur2kid")).trim());
  fs.rmSync(path.join(site, "store.idx"));
  return { site, size: fs.statSync(path.join(site, "collection.ur2kid")).size };
}

async function pageReady(page) {
  await page.waitForFunction(() => ["ready", "error"].includes(document.body.dataset.state), null, { timeout: 120_000 });
  const state = await page.evaluate(() => document.body.dataset.state);
  check(state === "ready", `the matcher did not start: ${await page.textContent("#error")}`);
}

// Opens the Gallery with ?index= the file as `mode` serves it, searches with the query photo;
// returns the remote hits, the bytes sent for opening and for the search, and the page's words.
async function searchRemote(browserDir, pageServer, range, mode) {
  const context = await chromium.launchPersistentContext(path.join(browserDir, mode), {
    executablePath: CHROMIUM, headless: true, args: CHROMIUM_ARGS, viewport: { width: 1280, height: 900 },
  });
  const warnings = [];
  try {
    const page = context.pages()[0] || (await context.newPage());
    page.on("pageerror", (e) => log("page error:", e.message));
    page.on("console", (m) => { if (m.type() === "warning" || m.type() === "error") warnings.push(m.text()); });
    const indexUrl = `${range.url}${mode}/collection.ur2kid`;
    await page.goto(`${pageServer.url}?index=${encodeURIComponent(indexUrl)}`);
    await pageReady(page);
    await page.selectOption("#backend-select", "cpu");
    await pageReady(page);
    const before = range.sent[mode];
    const t0 = Date.now();
    await page.click("#tab-gallery");
    await page.waitForFunction(() => ["ready", "error"].includes(document.getElementById("remote-status").dataset.state),
      null, { timeout: 60_000, polling: 100 });
    const opened = { ms: Date.now() - t0, bytes: range.sent[mode] - before, text: await page.textContent("#remote-status") };
    check(await page.evaluate(() => document.getElementById("remote-status").dataset.state) === "ready", `${mode}: ${opened.text}`);
    const afterOpen = range.sent[mode];
    await page.setInputFiles("#gallery-query", path.join(ukbench, "images", QUERY));
    await page.waitForSelector('[data-testid="gallery-remote-result"]', { timeout: 120_000 });
    const hits = await page.locator('[data-testid="gallery-remote-result"]').evaluateAll((els) => els.map((e) => ({
      id: e.dataset.id, facts: e.querySelector(".facts").textContent, thumb: e.querySelector("img").naturalWidth,
    })));
    const searched = { bytes: range.sent[mode] - afterOpen, text: await page.textContent("#remote-facts") };
    // A result opens in the two-photo view, fetched from beside the index.
    await page.locator('[data-testid="gallery-remote-result"]').first().click();
    const best = path.basename(hits[0]?.id ?? "");
    await page.waitForFunction((n) => location.hash === "#pair" && document.getElementById("name-b").textContent.includes(n),
      best, { timeout: 30_000 }).catch(() => {});
    const pairB = await page.evaluate(() => (location.hash === "#pair" ? document.getElementById("name-b")?.textContent : null));
    return { hits, opened, searched, pairB, warnings };
  } finally {
    await context.close().catch(() => {});
  }
}

async function main() {
  check(fs.existsSync(path.join(root, "www/pkg/ur2kid.js")), "www/pkg is missing: run scripts/build-web first");
  check(fs.existsSync(bin), `${bin} is missing: cargo build --release`);
  check(fs.existsSync(ukbench), `${ukbench} is missing (set UR2KID_DATA)`);
  const tmp = fs.mkdtempSync(path.join(os.tmpdir(), "ur2kid-remote-"));
  const { site, size } = buildSite(tmp);
  const range = await startRangeServer(site);
  const pageServer = await startServer(path.join(root, "www"));
  const group = groups();
  const same = (id) => group.get(path.basename(id)) === group.get(QUERY);
  try {
    const ok = await searchRemote(tmp, pageServer, range, "ok");
    log(`by ranges: opened in ${ok.opened.ms} ms with ${ok.opened.bytes} bytes of the file's ${size}; the search fetched ${ok.searched.bytes} bytes`);
    log(`page: "${ok.opened.text}"; results: ${ok.searched.text}`);
    check(ok.hits.length === 12, `12 remote hits expected, got ${ok.hits.length}`);
    check(ok.hits.slice(0, 3).every((h) => same(h.id)), `the three other photos of the query's object first: ${JSON.stringify(ok.hits.slice(0, 4))}`);
    check(ok.hits.every((h) => h.facts.includes("re-ranked")), `every hit re-ranked: ${JSON.stringify(ok.hits)}`);
    check(ok.hits[0].thumb > 0, "the best hit's photo is shown from beside the index");
    check(ok.opened.bytes < size / 4, `opening fetched ${ok.opened.bytes} of ${size} bytes: the records should stay on the server`);
    check(ok.searched.bytes > 0 && ok.searched.bytes <= MAX_SEARCH_BYTES, `a search fetched ${ok.searched.bytes} bytes`);
    check(ok.pairB?.includes(path.basename(ok.hits[0].id)), `the best hit opens in the two-photo view: ${ok.pairB}`);

    const whole = await searchRemote(tmp, pageServer, range, "noranges");
    log(`without ranges: opened with ${whole.opened.bytes} bytes, the search fetched ${whole.searched.bytes}`);
    check(whole.opened.bytes === size && whole.searched.bytes === 0, "a server without ranges: the file once, whole");
    check(JSON.stringify(whole.hits.map((h) => h.id)) === JSON.stringify(ok.hits.map((h) => h.id)), "the same hits read whole");

    const corrupt = await searchRemote(tmp, pageServer, range, "corrupt");
    log(`corrupted records: ${corrupt.hits.length} hits, warnings: ${corrupt.warnings.length}`);
    check(corrupt.hits.length === 12 && corrupt.hits.every((h) => !h.facts.includes("re-ranked")),
      `hits whose records are wrong stay, not re-ranked: ${JSON.stringify(corrupt.hits)}`);
    check(corrupt.warnings.some((w) => w.includes("not re-ranked") && w.includes("wrong bytes")), `said: ${corrupt.warnings.slice(0, 2)}`);
    check(same(corrupt.hits[0].id), "the global order still finds the object");
    console.log(`test result: ok. 3 passed; 0 failed (remote index: opened with ${(ok.opened.bytes / 1e3).toFixed(0)} KB of ${(size / 1e6).toFixed(1)} MB, a search fetched ${(ok.searched.bytes / 1e3).toFixed(0)} KB)`);
  } finally {
    range.close();
    pageServer.kill();
    fs.rmSync(tmp, { recursive: true, force: true });
  }
}

main().catch((e) => {
  console.error(e instanceof Failure ? `[remote] FAILED: ${e.message}` : e);
  process.exit(1);
});
