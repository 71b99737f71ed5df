// A node app using the installed package: node main.mjs A.jpg B.jpg
import { readFileSync } from "node:fs";
import { fileURLToPath } from "node:url";
import init, { Matcher } from "ur2kid";

const file = (spec) => readFileSync(fileURLToPath(import.meta.resolve(spec)));
await init({ module_or_path: file("ur2kid/ur2kid_bg.wasm") });
const matcher = await Matcher.create({ weights: file("ur2kid/weights"), backend: "auto", maxSize: 640 });
const [a, b] = process.argv.slice(2).map((p) => readFileSync(p));
const t0 = performance.now();
const r = await matcher.match(a, b);
const ms = performance.now() - t0;
let error = "";
try { await matcher.extract(new Uint8Array([1, 2, 3])); } catch (e) { error = e.message; }
console.log(JSON.stringify({ backend: matcher.backend, adapter: matcher.adapter, inliers: r.numInliers,
  matches: r.matches.length / 2, retrieval: r.retrievalScore, samePlace: r.samePlace, ms, error }));
