// Memory over a long run in one page session (headless Chromium, CPU backend, in a Web Worker
// as the page runs it): --extractions N (default 1000) of the two sample photos at --max-size
// (default 640), then
// --matches N (default 500) of them; prints the wasm heap (the worker's memory that grows with
// the work; a worker has no performance.memory) after a warm-up and at the end. Run after scripts/build-web and `npm ci --prefix tests/e2e`:
//   node bench/soak.mjs [--extractions 1000] [--matches 500] [--max-size 640]
import path from "node:path";

const root = path.resolve(import.meta.dirname, "..");
const { chromium, CHROMIUM, CHROMIUM_ARGS, cliArg: arg, startServer } = await import(path.join(root, "tests/e2e/local.mjs"));
const extractions = Number(arg("--extractions", 1000));
const matches = Number(arg("--matches", 500));
const maxSize = Number(arg("--max-size", 640));
const server = await startServer(path.join(root, "www"));
const browser = await chromium.launch({ executablePath: CHROMIUM, args: CHROMIUM_ARGS });
try {
  const page = await browser.newPage();
  await page.goto(`${server.url}index.html`);
  const r = await page.evaluate(async ({ extractions, matches, maxSize }) => {
    const source = `
      import init, { Matcher } from "${location.origin}/pkg/ur2kid.js";
      onmessage = async ({ data: { extractions, matches, maxSize } }) => {
        try {
          const wasm = await init();
          const weights = new Uint8Array(await (await fetch("${location.origin}/weights/ur2kid-lite0.bpk")).arrayBuffer());
          const matcher = await Matcher.create({ weights, backend: "cpu", maxSize });
          const photos = await Promise.all(["a", "b"].map(async (s) =>
            new Uint8Array(await (await fetch("${location.origin}/samples/" + s + ".jpg")).arrayBuffer())));
          const heap = () => ({ wasm: wasm.memory.buffer.byteLength });
          const rows = [];
          const t0 = performance.now();
          for (let i = 0; i < extractions; i++) {
            await matcher.extract(photos[i % 2]);
            if (i + 1 === Math.min(20, extractions) || (i + 1) % 250 === 0) rows.push({ after: (i + 1) + " extractions", ...heap() });
          }
          const [fa, fb] = [await matcher.extract(photos[0]), await matcher.extract(photos[1])];
          for (let i = 0; i < matches; i++) await matcher.match(fa, fb);
          rows.push({ after: matches + " matches", ...heap() });
          postMessage({ rows, seconds: (performance.now() - t0) / 1000 });
        } catch (e) { postMessage({ error: String(e.stack || e) }); }
      };`;
    const worker = new Worker(URL.createObjectURL(new Blob([source], { type: "text/javascript" })), { type: "module" });
    return new Promise((resolve) => {
      worker.onmessage = ({ data }) => resolve(data);
      worker.postMessage({ extractions, matches, maxSize });
    });
  }, { extractions, matches, maxSize });
  if (r.error) throw new Error(r.error);
  const mb = (b) => (b / 1e6).toFixed(0);
  console.log(`${extractions} extractions and ${matches} matches of the sample pair at ${maxSize} px, CPU backend, one worker, ${r.seconds.toFixed(0)} s`);
  console.log("| after | wasm heap (MB) |\n|---|---:|");
  for (const row of r.rows) console.log(`| ${row.after} | ${mb(row.wasm)} |`);
  const [first, last] = [r.rows[0], r.rows[r.rows.length - 1]];
  console.log(`growth since the warm-up: ${((last.wasm / first.wasm - 1) * 100).toFixed(1)}%`);
} finally {
  await browser.close();
  server.kill();
}
