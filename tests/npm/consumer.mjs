// The npm package as a front-end app gets it: `npm pack` pkg/, install the tarball into a fresh
// project, import it by name, match the sample pair on the CPU backend under node.
import { execFileSync } from "node:child_process";
import { mkdtempSync, readFileSync, writeFileSync, rmSync, statSync } from "node:fs";
import { tmpdir } from "node:os";
import { join, resolve } from "node:path";

const root = resolve(import.meta.dirname, "../..");
const data = process.env.UR2KID_DATA ?? join(root, "../shared/data");
const app = mkdtempSync(join(tmpdir(), "ur2kid-app-"));
try {
  const tarball = execFileSync("npm", ["pack", "--silent", "--pack-destination", app, join(root, "pkg")], { encoding: "utf8" }).trim();
  console.log(`packed ${tarball}: ${(statSync(join(app, tarball)).size / 1048576).toFixed(2)} MiB`);
  writeFileSync(join(app, "package.json"), JSON.stringify({ name: "app", private: true, type: "module" }));
  execFileSync("npm", ["install", "--silent", "--no-audit", "--no-fund", "--offline", `./${tarball}`], { cwd: app });
  writeFileSync(join(app, "main.mjs"), `
    import { readFileSync } from "node:fs";
    import { fileURLToPath } from "node:url";
    import init, { Matcher } from "ur2kid";
    const file = (spec) => readFileSync(fileURLToPath(import.meta.resolve(spec)));
    await init({ module_or_path: file("ur2kid/ur2kid_bg.wasm") });
    const matcher = await Matcher.create({ weights: file("ur2kid/weights"), backend: "auto", maxSize: 640 });
    const [a, b] = process.argv.slice(2).map((p) => readFileSync(p));
    const t0 = performance.now();
    const r = await matcher.match(a, b);
    let error = "";
    try { await matcher.extract(new Uint8Array([1, 2, 3])); } catch (e) { error = e.message; }
    console.log(JSON.stringify({ backend: matcher.backend, adapter: matcher.adapter, inliers: r.numInliers,
      matches: r.matches.length / 2, retrieval: r.retrievalScore, ms: performance.now() - t0, error }));
  `);
  const out = execFileSync("node", ["main.mjs", join(data, "pairs/dsc_0410.jpg"), join(data, "pairs/dsc_0411.jpg")], { cwd: app, encoding: "utf8" });
  const r = JSON.parse(out.trim().split("\n").pop());
  console.log(`npm consumer: backend ${r.backend} (${r.adapter}), ${r.inliers} inliers of ${r.matches}, retrieval ${r.retrieval.toFixed(3)}, ${r.ms.toFixed(0)} ms`);
  const failures = [];
  if (r.backend !== "cpu") failures.push(`node has no WebGPU, so auto must fall back to cpu, got ${r.backend}`);
  if (r.inliers < 150) failures.push(`${r.inliers} inliers < 150`);
  if (!(r.retrieval > 0.95)) failures.push(`retrieval ${r.retrieval}`);
  if (!r.error.includes("not a supported image")) failures.push(`bad bytes gave "${r.error}"`);
  if (failures.length) {
    console.error(`npm consumer FAILED: ${failures.join("; ")}`);
    console.log("test result: FAILED. 0 passed; 1 failed");
    process.exit(1);
  }
  console.log("test result: ok. 1 passed; 0 failed");
} finally {
  rmSync(app, { recursive: true, force: true });
}
