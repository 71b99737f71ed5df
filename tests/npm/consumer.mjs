// The npm package as front-end apps get it: `npm pack` pkg/, install the tarball into fresh
// projects and import it by name.
// 1. node: match the sample pair (auto must fall back to the CPU there); index and search
//    UKBench photos, which must rank as the native CLI ranks them.
// 2. Vite: build a page that imports the package and its weights, serve it (cross-origin
//    isolated), run it in headless Chromium on the CPU backend, and in a module worker through
//    ur2kid/load, which must pick the threaded build there and match alike.
// Run from the repo root after scripts/build-web and `npm ci --prefix tests/e2e`.
import { execFileSync } from "node:child_process";
import { cpSync, existsSync, mkdirSync, mkdtempSync, readdirSync, readFileSync, rmSync, statSync } from "node:fs";
import { createRequire } from "node:module";
import { cpus, tmpdir } from "node:os";
import { join, resolve } from "node:path";

const root = resolve(import.meta.dirname, "../..");
const tools = createRequire(join(root, "tests/e2e/package.json"));
const { CHROMIUM, CHROMIUM_ARGS, startServer } = await import(join(root, "tests/e2e/local.mjs"));
const data = process.env.UR2KID_DATA ?? join(root, "../shared/data");
const [photoA, photoB] = ["pairs/dsc_0410.jpg", "pairs/dsc_0411.jpg"].map((p) => join(data, p));
// The whitened global descriptor scores held-out same-place pairs 0.56 in the median, other
// places 0.08; this pair about 0.68.
const MIN_RETRIEVAL = 0.5;
const work = mkdtempSync(join(tmpdir(), "ur2kid-apps-"));
const failures = [];
const check = (ok, message) => { if (!ok) failures.push(message); };

function install(dir, tarball) {
  execFileSync("npm", ["install", "--silent", "--no-audit", "--no-fund", "--offline", tarball], { cwd: dir });
}

// The same 16 photos (4 objects) indexed by the package in node and by the native CLI, searched
// with one photo of each object: the global order must agree (but for near ties: the native
// CPU backend and wasm's ndarray round differently), and re-ranking must put the same photo first.
function sameOrderAsNative(nodeApp) {
  const target = JSON.parse(execFileSync("cargo", ["metadata", "--format-version", "1", "--no-deps"], { cwd: root, encoding: "utf8" })).target_directory;
  const cli = join(target, "release/ur2kid");
  check(existsSync(cli), `${cli} is missing (scripts/test builds it)`);
  const photos = join(work, "ukbench");
  mkdirSync(photos);
  const names = readdirSync(join(data, "retrieval/ukbench-56/images")).sort().slice(0, 16);
  for (const n of names) cpSync(join(data, "retrieval/ukbench-56/images", n), join(photos, n));
  const paths = names.map((n) => join(photos, n));
  const queries = [1, 6, 11, 12].map((i) => paths[i]);
  const idx = join(work, "photos.idx");
  const native = (q, top, rerank) => {
    const json = join(work, "hits.json");
    execFileSync(cli, ["--max-size", "640", "search", idx, q, "--top", String(top), "--rerank", String(rerank), "--json", json], { stdio: "ignore" });
    return JSON.parse(readFileSync(json, "utf8")).results;
  };
  execFileSync(cli, ["--max-size", "640", "index", photos, "--out", idx], { stdio: "ignore" });
  const t0 = performance.now();
  const wasm = JSON.parse(execFileSync("node", ["search.mjs", "--searches", "16:0,5:4", "--queries", queries.join(","), ...paths],
    { cwd: nodeApp, encoding: "utf8" }).trim().split("\n").pop());
  const [globalOnly, reranked] = [wasm["16:0"], wasm["5:4"]];
  let worst = 0;
  for (const q of queries) {
    const n = native(q, 16, 0);
    const w = globalOnly[q];
    check(w.length === n.length, `${q}: ${w.length} hits in wasm, ${n.length} natively`);
    for (let k = 0; k < n.length; k++) {
      const other = w.find((h) => h.id === n[k].path);
      worst = Math.max(worst, Math.abs((other?.score ?? -9) - n[k].score));
      const tie = w[k] && Math.abs(w[k].score - n[k].score) < 2e-3;
      check(w[k]?.id === n[k].path || tie, `${q}: hit ${k + 1} is ${w[k]?.id} in wasm, ${n[k].path} natively`);
    }
    const nr = native(q, 5, 4);
    check(reranked[q][0].id === nr[0].path, `${q}: re-ranked first ${reranked[q][0].id} in wasm, ${nr[0].path} natively`);
  }
  check(worst < 5e-3, `global scores differ by up to ${worst} between wasm and native`);
  console.log(`index in node and natively: the same order for ${queries.length} queries over ${paths.length} photos ` +
    `(largest score difference ${worst.toExponential(1)}; wasm ${((performance.now() - t0) / 1000).toFixed(0)} s)`);
}

try {
  const tarball = join(work, execFileSync("npm", ["pack", "--silent", "--pack-destination", work, join(root, "pkg")], { encoding: "utf8" }).trim());
  console.log(`packed ${tarball}: ${(statSync(tarball).size / 1048576).toFixed(2)} MiB`);

  // 1. node
  const nodeApp = join(work, "node-app");
  cpSync(join(root, "tests/npm/node-app"), nodeApp, { recursive: true });
  install(nodeApp, tarball);
  const out = execFileSync("node", ["main.mjs", photoA, photoB], { cwd: nodeApp, encoding: "utf8" });
  const r = JSON.parse(out.trim().split("\n").pop());
  console.log(`node app: backend ${r.backend} (${r.adapter}), ${r.inliers} inliers of ${r.matches}, retrieval ${r.retrieval.toFixed(3)}, ${r.ms.toFixed(0)} ms`);
  check(r.backend === "cpu", `node has no WebGPU, so auto must fall back to cpu, got ${r.backend}`);
  check(r.inliers >= 150, `node app: ${r.inliers} inliers < 150`);
  check(r.retrieval > MIN_RETRIEVAL && r.samePlace === true, `node app: retrieval ${r.retrieval}, same place ${r.samePlace}`);
  check(r.error.includes("not a supported image"), `node app: bad bytes gave "${r.error}"`);
  sameOrderAsNative(nodeApp);

  // 2. Vite, in Chromium
  const viteApp = join(work, "vite-app");
  cpSync(join(root, "tests/npm/vite-app"), viteApp, { recursive: true });
  cpSync(photoA, join(viteApp, "a.jpg"));
  cpSync(photoB, join(viteApp, "b.jpg"));
  install(viteApp, tarball);
  const { build } = await import(tools.resolve("vite"));
  // Module workers, so that the worker's dynamic import of the threaded build is a chunk.
  await build({ root: viteApp, logLevel: "warn", build: { outDir: join(viteApp, "dist") }, worker: { format: "es" } });
  const server = await startServer(join(viteApp, "dist"));
  const { chromium } = tools("playwright-core");
  const browser = await chromium.launch({ executablePath: CHROMIUM, args: CHROMIUM_ARGS });
  try {
    const page = await browser.newPage();
    await page.goto(server.url);
    await page.waitForFunction(() => document.getElementById("out").dataset.done, null, { timeout: 240_000 });
    const v = JSON.parse(await page.textContent("#out"));
    console.log(`vite app in Chromium: ${v.error ? `error ${v.error}` : `backend ${v.backend}, ${v.inliers} inliers, retrieval ${v.retrieval.toFixed(3)}`}`);
    check(!v.error, `vite app: ${v.error}`);
    check(v.inliers >= 100, `vite app: ${v.inliers} inliers < 100`);
    check(v.retrieval > MIN_RETRIEVAL && v.samePlace === true, `vite app: retrieval ${v.retrieval}, same place ${v.samePlace}`);
    // ur2kid/load in the app's bundled worker, on the isolated server: the threaded build.
    const w = v.worker ?? {};
    console.log(`vite app's worker: ${w.error ? `error ${w.error}` : `${w.threaded ? "threaded" : "one-thread"} build, ${w.threads} threads, ${w.inliers} inliers`}`);
    check(v.isolated === true, "the vite app's page is not cross-origin isolated");
    check(!w.error && w.threaded === true && w.threads === Math.min(8, cpus().length) && w.inliers === v.inliers,
      `vite app's worker: ${JSON.stringify(w)} (the page: ${v.inliers} inliers)`);
  } finally {
    await browser.close();
    server.kill();
  }
} catch (e) {
  failures.push(e.stack || String(e));
} finally {
  rmSync(work, { recursive: true, force: true });
}
if (failures.length) {
  console.error(`npm package FAILED: ${failures.join("; ")}`);
  console.log("test result: FAILED. 0 passed; 1 failed");
  process.exit(1);
}
console.log("test result: ok. 1 passed; 0 failed");
