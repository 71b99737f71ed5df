// Browser benchmark: two photos resized to 640x480 matched end to end (extract both + match +
// RANSAC) in headless Chromium, inside a Web Worker as the page runs it, per backend, and on the
// CPU with the threaded build for each thread count asked for (on a cross-origin isolated page).
// Run after scripts/build-web and `npm ci --prefix tests/e2e` (for playwright-core):
//   node bench/web.mjs [--runs N] [--rounds R] [--backends cpu,webgpu] [--threads 2,4] [--size 640x480] [--options '{"localStride":8}']
// --rounds R repeats the rows R times, interleaved, so that their ratios see the same machine.
// --pkgs pkg,pkg-old runs every row with each build folder under www/ (an A/B of two builds:
// copy the older www/pkg to www/pkg-old first).
// TIMINGS=1 also prints one more run's timings per stage.
// --layers prints each row's layer table instead (Matcher.profileLayers on photo a, median of
// --runs; CPU backend): how each layer scales with the threads.
import os from "node:os";
import fs from "node:fs";
import path from "node:path";

const root = path.resolve(import.meta.dirname, "..");
const { chromium, CHROMIUM, CHROMIUM_ARGS, cliArg: arg, startServer } = await import(path.join(root, "tests/e2e/local.mjs"));
const runs = Number(arg("--runs", 3));
const backends = arg("--backends", "cpu,webgpu").split(",");
const threadCounts = arg("--threads", "2").split(",").filter(Boolean).map(Number);
const rounds = Number(arg("--rounds", 1));
const pkgs = arg("--pkgs", "pkg").split(",");
// [backend, threads, build folder]: 0 threads is the one-thread build.
const rows = Array.from({ length: rounds }, () => pkgs.flatMap((pkg) =>
  [...backends.map((b) => [b, 0, pkg]), ...threadCounts.map((n) => ["cpu", n, pkg])])).flat();
const [width, height] = arg("--size", "640x480").split("x").map(Number);
const options = JSON.parse(arg("--options", "{}"));
const layers = process.argv.includes("--layers");
for (const pkg of pkgs) if (!fs.existsSync(path.join(root, "www", pkg, "ur2kid.js"))) throw new Error(`www/${pkg}/ur2kid.js is missing: run scripts/build-web first`);

const server = await startServer(path.join(root, "www"));
const userDir = fs.mkdtempSync(path.join(os.tmpdir(), "ur2kid-bench-"));
const browser = await chromium.launchPersistentContext(userDir, {
  executablePath: CHROMIUM,
  headless: true,
  args: CHROMIUM_ARGS,
});
try {
  const page = await browser.newPage();
  // A blank page of the server's origin, cross-origin isolated, so that nothing else runs.
  await page.route("**/bench.html", (route) => route.fulfill({
    contentType: "text/html", body: "<!doctype html><title>bench</title>",
    headers: { "Cross-Origin-Opener-Policy": "same-origin", "Cross-Origin-Embedder-Policy": "require-corp" },
  }));
  await page.goto(`${server.url}bench.html`);
  console.log(`${await browser.browser()?.version() ?? "chromium"}, ${os.cpus().length} cores; two ${width}x${height} photos (sample pair), median of ${runs} after a warm-up, options ${JSON.stringify(options)}`);
  console.log("| build | backend | adapter | end to end (ms) | network A + B (ms) | matching (ms) | refinement + RANSAC (ms) | inliers | retrieval |");
  console.log("|---|---|---|---:|---:|---:|---:|---:|---:|");
  for (const [backend, threads, pkg] of rows) {
    const r = await page.evaluate(async ({ backend, threads, pkg, runs, width, height, options, timings, layers }) => {
      const source = `
        import * as ur2kid from "${location.origin}/${pkg}/${threads ? "threads/" : ""}ur2kid.js";
        const { default: init, Matcher } = ur2kid;
        onmessage = async ({ data: { backend, runs, width, height, options, timings, layers } }) => {
          try {
            await init();
            if (${threads}) await ur2kid.initThreadPool(${threads});
            const weights = new Uint8Array(await (await fetch("${location.origin}/weights/ur2kid-lite0.bpk")).arrayBuffer());
            const matcher = await Matcher.create({ ...options, weights, backend });
            const photo = async (name) => createImageBitmap(await (await fetch("${location.origin}/samples/" + name)).blob(),
              { resizeWidth: width, resizeHeight: height, resizeQuality: "high" });
            const [a, b] = [await photo("a.jpg"), await photo("b.jpg")];
            if (layers) return postMessage({ adapter: matcher.adapter, table: await matcher.profileLayers(a, runs) });
            const out = [];
            for (let i = 0; i <= runs; i++) {
              const t0 = performance.now();
              const r = await matcher.match(a, b);
              const ms = performance.now() - t0;
              if (i > 0) out.push({ ms, network: r.timings.extract0.networkMs + r.timings.extract1.networkMs,
                match: r.timings.matchMs, verify: r.timings.verifyMs, inliers: r.numInliers, retrieval: r.retrievalScore });
            }
            const last = timings ? (await matcher.match(a, b)).timings : null;
            postMessage({ adapter: matcher.adapter, out, last });
          } catch (e) { postMessage({ error: String(e.message || e) }); }
        };`;
      const worker = new Worker(URL.createObjectURL(new Blob([source], { type: "text/javascript" })), { type: "module" });
      const reply = await new Promise((resolve) => { worker.onmessage = (e) => resolve(e.data); worker.postMessage({ backend, runs, width, height, options, timings, layers }); });
      worker.terminate();
      return reply;
    }, { backend, threads, pkg, runs, width, height, options, timings: Boolean(process.env.TIMINGS), layers });
    const build = `${pkgs.length > 1 ? `${pkg}: ` : ""}${threads ? "threads" : "one thread"}`;
    if (r.error) { console.log(`| ${build} | ${backend} | ${r.error} | | | | | | |`); continue; }
    if (r.table) { console.log(`\n${build}, ${r.adapter}:\n${r.table}`); continue; }
    if (r.last) console.log(JSON.stringify(r.last));
    const median = (k) => r.out.map((o) => o[k]).sort((x, y) => x - y)[Math.floor(r.out.length / 2)];
    console.log(`| ${build} | ${backend} | ${r.adapter} | ${median("ms").toFixed(0)} | ${median("network").toFixed(0)} | ${median("match").toFixed(0)} | ${median("verify").toFixed(0)} | ${median("inliers")} | ${median("retrieval").toFixed(3)} |`);
  }
} finally {
  await browser.close();
  server.kill();
  fs.rmSync(userDir, { recursive: true, force: true });
}
