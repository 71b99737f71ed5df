// Browser benchmark of a collection on a web server, in headless Chromium on the CPU backend
// (wasm, one thread, in a Web Worker): `Index.open(url)` of an index file served by a range
// server on another origin (tests/e2e/local.mjs), then searches with UKBench photos, the first
// 20 hits re-ranked: ms to open, ms per search (median, the query's extraction apart), and the
// bytes each step fetched, counted at the server.
// Run after scripts/build-web, `npm ci --prefix tests/e2e` and
// `cargo bench --bench collection` (which writes the file):
//   node bench/remote.mjs [--file target/collection/collection-20000.ur2kid] [--queries 5]
import fs from "node:fs";
import os from "node:os";
import path from "node:path";

const root = path.resolve(import.meta.dirname, "..");
const { chromium, CHROMIUM, CHROMIUM_ARGS, cliArg: arg, startRangeServer, startServer } = await import(path.join(root, "tests/e2e/local.mjs"));
const data = path.resolve(root, process.env.UR2KID_DATA || "../shared/data");
const file = path.resolve(arg("--file", path.join(root, "target/collection/collection-20000.ur2kid")));
const queries = Number(arg("--queries", 5));
if (!fs.existsSync(path.join(root, "www/pkg/ur2kid.js"))) throw new Error("run scripts/build-web first");
if (!fs.existsSync(file)) throw new Error(`${file} is missing: cargo bench --bench collection`);

const range = await startRangeServer(path.dirname(file));
const server = await startServer(path.join(root, "www"));
const profile = fs.mkdtempSync(path.join(os.tmpdir(), "ur2kid-bench-remote-"));
const context = await chromium.launchPersistentContext(profile, {
  executablePath: CHROMIUM, headless: true, args: CHROMIUM_ARGS,
});
try {
  const page = context.pages()[0] || (await context.newPage());
  await page.goto(server.url);
  await page.waitForFunction(() => document.body.dataset.state === "ready", null, { timeout: 120_000 });
  console.log(`${context.browser()?.version() ?? "chromium"}, ${os.cpus().length} cores (${os.cpus()[0].model}); ${path.basename(file)}, ${(fs.statSync(file).size / 1e6).toFixed(1)} MB`);
  const photos = Array.from({ length: queries }, (_, i) => `ukbench${String(4 * i + 2).padStart(5, "0")}.jpg`);
  const bytes = photos.map((p) => [...fs.readFileSync(path.join(data, "retrieval/ukbench-56/images", p))]);
  const url = `${range.url}ok/${path.basename(file)}`;
  const result = await page.evaluate(async ({ url, bytes }) => {
    const source = `
      import init, { Matcher, Index } from "${location.origin}/pkg/ur2kid.js";
      onmessage = async ({ data: { url, bytes } }) => {
        try {
          await init();
          const weights = new Uint8Array(await (await fetch("${location.origin}/weights/ur2kid-lite0.bpk")).arrayBuffer());
          const matcher = await Matcher.create({ weights, backend: "cpu" });
          let t0 = performance.now();
          const index = await Index.open(url, matcher);
          const opened = { ms: performance.now() - t0, bytes: index.bytesFetched, size: index.size };
          const searches = [];
          for (const b of bytes) {
            const f = await matcher.extract(new Uint8Array(b));
            const before = index.bytesFetched;
            t0 = performance.now();
            const hits = await index.search(f, { top: 10, rerank: 20 });
            searches.push({ ms: performance.now() - t0, bytes: index.bytesFetched - before, best: hits[0].id, reranked: hits.filter((h) => h.reranked).length });
          }
          postMessage({ opened, searches });
        } catch (e) { postMessage({ error: String(e?.message ?? e) }); }
      };`;
    const worker = new Worker(URL.createObjectURL(new Blob([source], { type: "text/javascript" })), { type: "module" });
    return new Promise((resolve) => { worker.onmessage = ({ data }) => resolve(data); worker.postMessage({ url, bytes }); });
  }, { url, bytes });
  if (result.error) throw new Error(result.error);
  const median = (v) => [...v].sort((a, b) => a - b)[v.length >> 1];
  const { opened, searches } = result;
  console.log(`\n| step | figure |\n|---|---:|`);
  console.log(`| Index.open (${opened.size} photos) | ${(opened.ms / 1000).toFixed(2)} s, ${(opened.bytes / 1e6).toFixed(2)} MB fetched |`);
  console.log(`| a search, 20 re-ranked (median of ${searches.length}; extraction apart) | ${median(searches.map((s) => s.ms)).toFixed(0)} ms, ${(median(searches.map((s) => s.bytes)) / 1e3).toFixed(0)} KB fetched |`);
  console.log(`| bytes the server sent in all | ${(range.sent.ok / 1e6).toFixed(2)} MB |`);
  for (const s of searches) console.log(`  best ${s.best}, ${s.reranked} re-ranked, ${s.ms.toFixed(0)} ms, ${(s.bytes / 1e3).toFixed(0)} KB`);
} finally {
  await context.close();
  server.kill();
  range.close();
  fs.rmSync(profile, { recursive: true, force: true });
}
