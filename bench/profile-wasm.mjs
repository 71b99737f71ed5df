// Where the browser's CPU backend spends its time: the one-thread wasm build run in Node (V8,
// the engine Chromium runs it with), the sample pair matched end to end, sampled by V8's CPU
// profiler; prints the functions with the most self time and their share.
// Run after scripts/build-web (it re-runs wasm-bindgen on that build, keeping the function
// names the page's wasm drops):
//   node bench/profile-wasm.mjs [--runs N] [--top N] [--max-size PX] [--options '{"localStride":8}'] [--wasm FILE] [--layers]
// --layers prints the backbone's layer table instead (Matcher.profileLayers on photo a, median
// of --runs; the same table as `cargo bench --bench extract -- --layers`).
// --wasm profiles another build of the one-thread wasm (e.g. a copy kept from before a change).
// The photos are decoded in wasm at their size (1024x682) and scaled to --max-size (default 640,
// as the browser benchmark's 640x480 pair).
import fs from "node:fs";
import os from "node:os";
import path from "node:path";
import { execFileSync } from "node:child_process";
import { Session } from "node:inspector/promises";

const root = path.resolve(import.meta.dirname, "..");
const arg = (name, fallback) => {
  const i = process.argv.indexOf(name);
  return i > 0 ? process.argv[i + 1] : fallback;
};
const runs = Number(arg("--runs", 3));
const top = Number(arg("--top", 40));
const options = { maxSize: Number(arg("--max-size", 640)), ...JSON.parse(arg("--options", "{}")) };

const target = JSON.parse(execFileSync("cargo", ["metadata", "--format-version", "1", "--no-deps"], { cwd: root })).target_directory;
const wasm = arg("--wasm", path.join(target, "wasm32-unknown-unknown/web/ur2kid.wasm"));
if (!fs.existsSync(wasm)) throw new Error(`${wasm} is missing: run scripts/build-web first`);
if (!fs.existsSync(path.join(root, "www/samples/a.jpg"))) throw new Error("www/samples is missing: run scripts/build-web first");
const out = fs.mkdtempSync(path.join(os.tmpdir(), "ur2kid-names-"));
execFileSync("wasm-bindgen", ["--target", "web", "--out-dir", out, "--out-name", "ur2kid", wasm]);
const { default: init, Matcher } = await import(path.join(out, "ur2kid.js"));
await init({ module_or_path: fs.readFileSync(path.join(out, "ur2kid_bg.wasm")) });

const read = (p) => new Uint8Array(fs.readFileSync(p));
const weights = read(path.join(root, "www/weights/ur2kid-lite0.bpk"));
const [a, b] = ["a.jpg", "b.jpg"].map((f) => read(path.join(root, "www/samples", f)));
const matcher = await Matcher.create({ ...options, weights, backend: "cpu" });
if (process.argv.includes("--layers")) {
  console.log(`one-thread wasm in Node ${process.version}, photo a at max size ${options.maxSize}, median of ${runs} runs:`);
  console.log(await matcher.profileLayers(a, runs));
  fs.rmSync(out, { recursive: true, force: true });
  process.exit(0);
}
await matcher.match(a, b);

const session = new Session();
session.connect();
await session.post("Profiler.enable");
await session.post("Profiler.setSamplingInterval", { interval: 100 });
await session.post("Profiler.start");
const times = [];
let last;
for (let i = 0; i < runs; i++) {
  const t0 = performance.now();
  last = await matcher.match(a, b);
  times.push(performance.now() - t0);
}
const { profile } = await session.post("Profiler.stop");
session.disconnect();
fs.rmSync(out, { recursive: true, force: true });

// Self time per function: each sample is charged to the node it landed in, and also to the
// nearest ur2kid function above it (which layer or stage called a library's loop).
const byId = new Map(profile.nodes.map((n) => [n.id, n]));
const parent = new Map();
for (const n of profile.nodes) for (const c of n.children ?? []) parent.set(c, n.id);
const nameOf = (n) => n.callFrame.functionName || (n.callFrame.url ? path.basename(n.callFrame.url) : "(program)");
const short = (name) => name.replace(/::h[0-9a-f]{16}$/, "");
// The two nearest ur2kid frames, e.g. "ConvBn::forward < MbConv::forward".
const caller = (id) => {
  const chain = [];
  for (let p = parent.get(id); p !== undefined && chain.length < 2; p = parent.get(p)) {
    const name = nameOf(byId.get(p));
    if (name.startsWith("ur2kid::")) chain.push(short(name).replace(/^ur2kid::/, "").replace(/^.*::(\w+::\w+)$/, "$1"));
  }
  return chain.join(" < ") || "(none)";
};
const self = new Map();
const callers = new Map();
let total = 0;
profile.samples.forEach((id, i) => {
  const dt = profile.timeDeltas[i] ?? 0;
  const name = short(nameOf(byId.get(id)));
  self.set(name, (self.get(name) ?? 0) + dt);
  const by = callers.get(name) ?? new Map();
  const c = caller(id);
  by.set(c, (by.get(c) ?? 0) + dt);
  callers.set(name, by);
  total += dt;
});
const t = last.timings;
console.log(`Node ${process.version}, one-thread wasm, cpu backend, options ${JSON.stringify(options)}; ${runs} runs: ${times.map((x) => x.toFixed(0)).join(", ")} ms`);
console.log(`last run: network ${(t.extract0.networkMs + t.extract1.networkMs).toFixed(0)} ms, matching ${t.matchMs.toFixed(0)}, verify ${t.verifyMs.toFixed(0)}; ${last.numInliers} inliers`);
console.log("| function | self ms per pair | share | called from (ms per pair) |");
console.log("|---|---:|---:|---|");
const ms = (us) => (us / 1e3 / runs).toFixed(1);
for (const [name, us] of [...self].sort((x, y) => y[1] - x[1]).slice(0, top)) {
  const from = [...callers.get(name)].sort((x, y) => y[1] - x[1]).slice(0, 3).map(([c, t]) => `${c} ${ms(t)}`).join("; ");
  console.log(`| \`${name.replaceAll("|", "\\|").slice(0, 90)}\` | ${ms(us)} | ${((100 * us) / total).toFixed(1)}% | ${from} |`);
}
