// The bad-input corpus (tests/corpus, written by `cargo run --release --example corpus`)
// through the npm package's API under node and in headless Chromium: corpus-check.mjs's
// checks, then the wasm heap's size after all of them.
// Run from the repo root after scripts/build-web: node tests/e2e/corpus.mjs [DIR]
import { readFileSync, writeFileSync } from "node:fs";
import { join, resolve } from "node:path";
import { chromium } from "playwright-core";
import { CHROMIUM, CHROMIUM_ARGS, startServer } from "./local.mjs";
import { checkCorpus } from "./corpus-check.mjs";

const root = resolve(import.meta.dirname, "../..");
const dir = resolve(process.argv[2] ?? join(root, "tests/corpus/out"));
const cases = JSON.parse(readFileSync(join(dir, "cases.json"), "utf8"));
const OPTIONS = { backend: "cpu", maxSize: 640 };
const HEAP_BUDGET = 1 << 30;
const failures = [];
const mb = (b) => (b / 1048576).toFixed(0);

// 1. node
{
  const api = await import(join(root, "pkg/ur2kid.js"));
  const wasm = await api.default({ module_or_path: readFileSync(join(root, "pkg/ur2kid_bg.wasm")) });
  const matcher = await api.Matcher.create({ weights: readFileSync(join(root, "pkg/ur2kid-lite0.bpk")), ...OPTIONS });
  const t0 = performance.now();
  const { wrong, added } = await checkCorpus(api, matcher, cases, async (name) => readFileSync(join(dir, name)));
  const heap = wasm.memory.buffer.byteLength;
  console.log(`node: ${cases.length} cases, ${added} added to the index, ${wrong.length} wrong, wasm heap ${mb(heap)} MB, ${((performance.now() - t0) / 1000).toFixed(0)} s`);
  failures.push(...wrong.map((w) => `node: ${w}`));
  if (heap > HEAP_BUDGET) failures.push(`node: the wasm heap grew to ${mb(heap)} MB`);
}

// 2. Chromium: the same module in a page served from the repo root.
const page = `<!doctype html><script type="module">
import init, * as api from "/pkg/ur2kid.js";
import { checkCorpus } from "/tests/e2e/corpus-check.mjs";
const get = async (url) => new Uint8Array(await (await fetch(url)).arrayBuffer());
try {
  const wasm = await init();
  const cases = await (await fetch("/corpus/cases.json")).json();
  const matcher = await api.Matcher.create({ weights: await get("/pkg/ur2kid-lite0.bpk"), ...${JSON.stringify(OPTIONS)} });
  const r = await checkCorpus(api, matcher, cases, (name) => get("/corpus/" + encodeURIComponent(name)));
  window.result = { ...r, heap: wasm.memory.buffer.byteLength, cases: cases.length };
} catch (e) { window.result = { error: String(e.stack || e) }; }
</script>`;
const site = join(root, "target/e2e-corpus");
const { mkdirSync, rmSync, symlinkSync } = await import("node:fs");
rmSync(site, { recursive: true, force: true });
mkdirSync(join(site, "tests"), { recursive: true });
symlinkSync(join(root, "pkg"), join(site, "pkg"));
symlinkSync(join(root, "tests/e2e"), join(site, "tests/e2e"));
symlinkSync(dir, join(site, "corpus"));
writeFileSync(join(site, "index.html"), page);
const server = await startServer(site);
const browser = await chromium.launch({ executablePath: CHROMIUM, args: CHROMIUM_ARGS });
try {
  const tab = await browser.newPage();
  tab.on("pageerror", (e) => failures.push(`chromium page error: ${e.message}`));
  const t0 = performance.now();
  await tab.goto(server.url);
  await tab.waitForFunction(() => window.result, null, { timeout: 600_000, polling: 1000 });
  const r = await tab.evaluate(() => window.result);
  if (r.error) failures.push(`chromium: ${r.error}`);
  else {
    console.log(`chromium: ${r.cases} cases, ${r.added} added to the index, ${r.wrong.length} wrong, wasm heap ${mb(r.heap)} MB, ${((performance.now() - t0) / 1000).toFixed(0)} s`);
    failures.push(...r.wrong.map((w) => `chromium: ${w}`));
    if (r.heap > HEAP_BUDGET) failures.push(`chromium: the wasm heap grew to ${mb(r.heap)} MB`);
  }
} finally {
  await browser.close();
  server.kill();
}
if (failures.length) {
  console.error(`corpus FAILED:\n${failures.join("\n")}`);
  console.log("test result: FAILED. 0 passed; 1 failed");
  process.exit(1);
}
console.log("test result: ok. 1 passed; 0 failed");
