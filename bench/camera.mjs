// A camera session in headless Chromium with a fake camera fed by the clip of known path
// (tests/e2e/camera-harness.mjs): frames processed a second while tracking graf, and while
// recognising against a collection of --photos photos that does not hold it (every frame then
// searches: the slowest case), the worker's time a frame, the longest main-thread task, the
// warm-up (Matcher.create, the reference's extraction: on WebGPU the shaders' compilation).
// The collection: the UKBench photos, extracted in the worker, then their features copied
// under new ids up to --photos (said so in the output).
// Run after scripts/build-web and `npm ci --prefix tests/e2e`:
//   node bench/camera.mjs [--backend cpu|webgpu] [--threads 2] [--seconds 15] [--photos 1000]
import path from "node:path";
import { cameraSite, cornerError, fakeCamera, launch, median } from "../tests/e2e/camera-harness.mjs";
import { cliArg } from "../tests/e2e/local.mjs";

const root = path.resolve(import.meta.dirname, "..");
const data = path.resolve(root, process.env.UR2KID_DATA || "../shared/data");
const backend = cliArg("--backend", "cpu");
const threads = Number(cliArg("--threads", 2));
const seconds = Number(cliArg("--seconds", 15));
const photos = Number(cliArg("--photos", 1000));

const site = await cameraSite(data);
const browser = await launch([...fakeCamera(site.clip), "--use-fake-ui-for-media-stream"]);
try {
  const page = await browser.newPage();
  await page.goto(site.server.url);
  const run = (options, s) => page.evaluate(([o, s]) => window.run(o, s), [options, s]);
  const report = (what, r) => {
    if (r.error) throw new Error(`${what}: ${r.error}`);
    const f = r.frames;
    const within = f.filter((x) => cornerError(site.truth, x) <= 5).length;
    const totals = f.map((x) => x.timings.totalMs);
    console.log(`| ${what} | ${r.ready.backend}, ${r.ready.threads} thread(s), ${r.ready.adapter} | ${(f.length / (r.ms / 1000)).toFixed(1)} | ` +
      `${median(totals).toFixed(0)} | ${Math.max(...totals).toFixed(0)} | ${r.longTaskMs.toFixed(0)} | ${within} of ${f.length} |` +
      (r.ready.warmupMs ? ` warm-up ${(r.ready.warmupMs / 1000).toFixed(2)} s |` : " |"));
  };
  console.log(`camera bench: the clip's 640x480 frames at 30 fps, ${seconds} s a row; Chromium headless, ${backend}`);
  console.log("| what | backend | frames a second | worker ms a frame (median) | worst | longest main-thread task ms | corners within 5 px | |");
  console.log("|---|---|---:|---:|---:|---:|---:|---|");
  report("tracking graf", await run({ backend, threads }, seconds));
  const names = site.names;
  report(`recognising among ${photos} (${names.length} UKBench photos, copies of their features up to ${photos}; graf not among them)`,
    await run({ backend, threads, collection: names, copies: photos, graf: false }, seconds));
  report(`recognising graf among ${photos} (the same, graf added)`,
    await run({ backend, threads, collection: names, copies: photos }, seconds));
} finally {
  await browser.close();
  site.server.kill();
}
