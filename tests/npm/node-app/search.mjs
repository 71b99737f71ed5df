// Builds an Index of the photos with the installed package and searches it with each query:
//   node search.mjs --searches TOP:RERANK,... --queries Q1,Q2 PHOTO...
// Ids are the paths as given. Prints {"TOP:RERANK": {"<query>": [{"id", "score", "inliers"}, ...]}} as JSON.
import { readFileSync } from "node:fs";
import { fileURLToPath } from "node:url";
import init, { Matcher } from "ur2kid";

const file = (spec) => readFileSync(fileURLToPath(import.meta.resolve(spec)));
const args = process.argv.slice(2);
const opt = (name) => args.splice(args.indexOf(name), 2)[1];
const [searches, queries] = [opt("--searches").split(","), opt("--queries").split(",")];
await init({ module_or_path: file("ur2kid/ur2kid_bg.wasm") });
const matcher = await Matcher.create({ weights: file("ur2kid/weights"), backend: "cpu", maxSize: 640 });
const index = matcher.createIndex();
for (const p of args) await index.add(p, readFileSync(p));
const out = {};
for (const s of searches) {
  const [top, rerank] = s.split(":").map(Number);
  out[s] = {};
  for (const q of queries) {
    out[s][q] = (await index.search(readFileSync(q), { top, rerank })).map(({ id, score, inliers }) => ({ id, score, inliers }));
  }
}
console.log(JSON.stringify(out));
