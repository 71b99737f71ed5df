// Browser benchmark of retrieval, in headless Chromium on the CPU backend (wasm, one thread):
// 1. exact search over N synthetic 256-d global descriptors (as bench/search.rs natively),
//    ms per query, median of 21, in a Web Worker;
// 2. the page's Gallery indexing the photos under --dir through its file input: photos/s, the
//    index's size per photo, the wasm heaps of its workers, the longest main-thread pause, and one
//    query (ms, best results).
// Run after scripts/build-web and `npm ci --prefix tests/e2e`:
// 3. with --fill N: the collection's IndexedDB records copied under new keys up to N photos
//    (their thumbnails, rows and records; the photos' variety is not copied), the page reloaded:
//    seconds to open, the wasm heaps, one query.
//   node bench/gallery.mjs [--dir DIR] [--count 500] [--sizes 1000,10000,100000] [--fill 20000]
// (default DIR: $UR2KID_DATA/train/places, photos of 15 places; only speed and memory are read).
import fs from "node:fs";
import os from "node:os";
import path from "node:path";

const root = path.resolve(import.meta.dirname, "..");
const { chromium, CHROMIUM, CHROMIUM_ARGS, cliArg: arg, startServer } = await import(path.join(root, "tests/e2e/local.mjs"));
const data = path.resolve(root, process.env.UR2KID_DATA || "../shared/data");
const dir = arg("--dir", path.join(data, "train/places"));
const count = Number(arg("--count", 500));
const sizes = arg("--sizes", "1000,10000,100000").split(",").map(Number);
const fill = Number(arg("--fill", 0));
if (!fs.existsSync(path.join(root, "www/pkg/ur2kid.js"))) throw new Error("run scripts/build-web first");

const photos = [];
const walk = (d) => {
  for (const e of fs.readdirSync(d, { withFileTypes: true }).sort((a, b) => a.name.localeCompare(b.name))) {
    const p = path.join(d, e.name);
    if (e.isDirectory()) walk(p);
    else if (/\.(jpe?g|png)$/i.test(e.name)) photos.push(p);
  }
};
walk(dir);
// Spread over the folders rather than the first ones only; names made unique by their folder.
const step = Math.max(1, photos.length / count);
const chosen = Array.from({ length: Math.min(count, photos.length) }, (_, i) => photos[Math.floor(i * step)]);

const server = await startServer(path.join(root, "www"));
const profile = fs.mkdtempSync(path.join(os.tmpdir(), "ur2kid-bench-gallery-"));
const staged = fs.mkdtempSync(path.join(os.tmpdir(), "ur2kid-bench-photos-"));
const context = await chromium.launchPersistentContext(profile, {
  executablePath: CHROMIUM, headless: true, args: CHROMIUM_ARGS, viewport: { width: 1280, height: 900 },
});
try {
  const page = context.pages()[0] || (await context.newPage());
  await page.goto(server.url);
  await page.waitForFunction(() => document.body.dataset.state === "ready", null, { timeout: 120_000 });
  console.log(`${context.browser()?.version() ?? "chromium"}, ${os.cpus().length} cores (${os.cpus()[0].model})`);

  // 1. Search.
  const search = await page.evaluate(async (sizes) => {
    const source = `
      import init, { Matcher } from "${location.origin}/pkg/ur2kid.js";
      onmessage = async ({ data: sizes }) => {
        try {
          await init();
          const weights = new Uint8Array(await (await fetch("${location.origin}/weights/ur2kid-lite0.bpk")).arrayBuffer());
          const matcher = await Matcher.create({ weights, backend: "cpu" });
          let seed = 5;
          const rand = () => ((seed = (seed * 1103515245 + 12345) % 2147483648) / 2147483648) - 0.5;
          const unit = () => { const v = Float32Array.from({ length: 256 }, rand); const n = Math.hypot(...v); return v.map((x) => x / n); };
          const empty = { width: 1, height: 1, keypoints: new Float32Array(), scores: new Float32Array(), descriptors: new Float32Array(), descriptorDim: 8 };
          const out = [];
          for (const n of sizes) {
            const index = matcher.createIndex();
            for (let i = 0; i < n; i++) await index.add(String(i), { ...empty, global: unit() });
            const ms = [];
            for (let r = 0; r < 21; r++) {
              const q = { ...empty, global: unit() };
              const t0 = performance.now();
              await index.search(q, { top: 10, rerank: 0 });
              ms.push(performance.now() - t0);
            }
            ms.sort((a, b) => a - b);
            out.push({ n, ms: ms[10] });
            index.free();
          }
          postMessage({ out });
        } catch (e) { postMessage({ error: String(e.message || e) }); }
      };`;
    const worker = new Worker(URL.createObjectURL(new Blob([source], { type: "text/javascript" })), { type: "module" });
    const reply = await new Promise((resolve) => { worker.onmessage = (e) => resolve(e.data); worker.postMessage(sizes); });
    worker.terminate();
    return reply;
  }, sizes);
  if (search.error) throw new Error(search.error);
  console.log("\nexact search in wasm, 256-d global descriptors, top 10 (a query's features given, no extraction)");
  console.log("| photos | ms per query |\n|---:|---:|");
  for (const { n, ms } of search.out) console.log(`| ${n} | ${ms.toFixed(2)} |`);

  // 2. The gallery.
  for (const p of chosen) fs.symlinkSync(p, path.join(staged, `${path.basename(path.dirname(p))}-${path.basename(p)}`));
  const files = fs.readdirSync(staged).map((f) => path.join(staged, f));
  await page.selectOption("#backend-select", "cpu");
  await page.waitForFunction(() => document.body.dataset.state === "ready", null, { timeout: 120_000 });
  await page.click("#tab-gallery");
  await page.waitForFunction(() => document.getElementById("gallery-view").dataset.state === "ready", null, { timeout: 120_000 });
  await page.evaluate(() => {
    const p = (window.__probe = { max: 0, last: performance.now(), stop: false });
    const tick = () => { const now = performance.now(); p.max = Math.max(p.max, now - p.last); p.last = now; if (!p.stop) setTimeout(tick, 16); };
    setTimeout(tick, 16);
  });
  const t0 = Date.now();
  await page.setInputFiles('[data-testid="gallery-input"]', files);
  await page.waitForFunction(() => document.getElementById("gallery-view").dataset.state === "indexing", null, { timeout: 30_000 });
  await page.waitForFunction(() => ["ready", "error"].includes(document.getElementById("gallery-view").dataset.state),
    null, { timeout: files.length * 20_000, polling: 1000 });
  const seconds = (Date.now() - t0) / 1000;
  // The last save is written after the last photo: wait for its size to be known.
  await page.waitForFunction((n) => Number(document.getElementById("gallery-view").dataset.indexBytes) > 0 &&
    document.querySelectorAll('[data-testid="gallery-item"]').length === n, files.length, { timeout: 60_000 }).catch(() => {});
  const r = await page.evaluate(() => {
    window.__probe.stop = true;
    const v = document.getElementById("gallery-view");
    return { gap: window.__probe.max, items: document.querySelectorAll('[data-testid="gallery-item"]').length,
      indexBytes: Number(v.dataset.indexBytes), memoryBytes: Number(v.dataset.memoryBytes),
      status: document.getElementById("gallery-status").textContent, heap: performance.memory?.usedJSHeapSize };
  });
  const tq = Date.now();
  await page.click('[data-testid="gallery-item"] >> nth=0');
  await page.waitForFunction(() => document.getElementById("gallery-view").dataset.state === "ready" &&
    document.querySelectorAll('[data-testid="gallery-result"]').length > 0, null, { timeout: 300_000 });
  const querySeconds = (Date.now() - tq) / 1000;
  const query = await page.locator('[data-testid="gallery-item"] >> nth=0').getAttribute("data-path");
  const results = await page.locator('[data-testid="gallery-result"]').evaluateAll((els) =>
    els.slice(0, 5).map((e) => `${e.dataset.path} (${e.querySelector(".facts").textContent})`));
  const mb = (n) => (n / 1e6).toFixed(1);
  console.log(`\nthe page's Gallery, CPU backend, ${files.length} photos from ${path.relative(root, dir) || dir}`);
  console.log(`| photos indexed | photos/s | index | per photo | wasm heaps (all workers) | page JS heap | longest main-thread pause | one query (top 12, 12 re-ranked) |`);
  console.log(`|---:|---:|---:|---:|---:|---:|---:|---:|`);
  console.log(`| ${r.items} | ${(files.length / seconds).toFixed(2)} | ${mb(r.indexBytes)} MB | ${(r.indexBytes / r.items / 1e3).toFixed(0)} KB | ` +
    `${mb(r.memoryBytes)} MB | ${r.heap ? `${mb(r.heap)} MB` : "–"} | ${r.gap.toFixed(0)} ms | ${querySeconds.toFixed(1)} s |`);
  console.log(`status: ${r.status}`);
  console.log(`query ${query}: ${results.join("; ")}`);

  // 3. A collection of `fill` photos: the stored ones copied under new keys, then reopened.
  if (fill > r.items) {
    const copied = await page.evaluate(async (fill) => {
      const db = await new Promise((res, rej) => { const q = indexedDB.open("ur2kid-gallery", 2); q.onsuccess = () => res(q.result); q.onerror = () => rej(q.error); });
      const all = (store) => new Promise((res, rej) => { const q = db.transaction(store).objectStore(store).getAll(); q.onsuccess = () => res(q.result); q.onerror = () => rej(q.error); });
      const [photos, rows, records] = [await all("photos"), await all("rows"), await all("records")];
      const byKey = (list) => new Map(list.map((x) => [x.key, x]));
      const [r, c] = [byKey(rows), byKey(records)];
      for (let n = photos.length, round = 1; n < fill; round++) {
        const t = db.transaction(["photos", "rows", "records"], "readwrite");
        for (const p of photos) {
          if (n >= fill) break;
          const key = `copy${round}/${p.key}`;
          t.objectStore("photos").put({ ...p, key, work: p.thumb, addedAt: p.addedAt + round });
          t.objectStore("rows").put({ key, row: r.get(p.key).row });
          t.objectStore("records").put({ key, record: c.get(p.key).record });
          n++;
        }
        await new Promise((res, rej) => { t.oncomplete = res; t.onerror = () => rej(t.error); });
      }
      db.close();
      return fill;
    }, fill);
    const t1 = Date.now();
    await page.reload();
    await page.waitForFunction(() => document.body.dataset.state === "ready", null, { timeout: 120_000 });
    await page.waitForFunction(() => document.getElementById("gallery-view").dataset.state === "ready", null, { timeout: 600_000, polling: 500 });
    const openSeconds = (Date.now() - t1) / 1000;
    const opened = await page.evaluate(() => ({ memoryBytes: Number(document.getElementById("gallery-view").dataset.memoryBytes),
      items: document.querySelectorAll('[data-testid="gallery-item"]').length, status: document.getElementById("gallery-status").textContent }));
    const t2 = Date.now();
    await page.click('[data-testid="gallery-item"] >> nth=0');
    await page.waitForFunction(() => document.getElementById("gallery-view").dataset.state === "ready" &&
      document.querySelectorAll('[data-testid="gallery-result"]').length > 0, null, { timeout: 300_000 });
    const q = (Date.now() - t2) / 1000;
    console.log(`\nthe Gallery reopened with ${copied} photos (the ${r.items} above copied under new keys in IndexedDB)`);
    console.log(`| photos | reload to ready | wasm heaps (all workers) | one query (top 12, 12 re-ranked) |\n|---:|---:|---:|---:|`);
    console.log(`| ${opened.items} | ${openSeconds.toFixed(1)} s | ${mb(opened.memoryBytes)} MB | ${q.toFixed(1)} s |`);
    console.log(`status: ${opened.status}`);
  }
} finally {
  await context.close();
  server.kill();
  fs.rmSync(profile, { recursive: true, force: true });
  fs.rmSync(staged, { recursive: true, force: true });
}
