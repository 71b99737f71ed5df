// What the camera test (tests/e2e/camera.mjs) and bench (bench/camera.mjs) share: the clip of
// known path (`cargo run --release --example clip`), a site serving a harness page that sends
// the fake camera's frames through ur2kid/camera's startCamera to a Tracker in a worker, and
// the corner error of a frame's result against the clip's truth.
import { execFileSync } from "node:child_process";
import fs from "node:fs";
import os from "node:os";
import path from "node:path";
import { CHROMIUM, CHROMIUM_ARGS, chromium, startServer } from "./local.mjs";

const root = path.resolve(import.meta.dirname, "../..");
const www = path.join(root, "www");

const HARNESS = `<!doctype html><meta charset="utf-8"><link rel="icon" href="data:,"><video id="v" muted playsinline></video>
<script type="module">
  import { startCamera } from "./pkg/camera.js";
  const code = new OffscreenCanvas(640, 8).getContext("2d", { willReadFrequently: true });
  // The clip's frame number, from its bottom rows (ur2kid::track::clip::frame_number).
  const frameNumber = (bitmap) => {
    code.drawImage(bitmap, 0, bitmap.height - 8, 640, 8, 0, 0, 640, 8);
    const px = code.getImageData(0, 4, 640, 1).data;
    let n = 0;
    for (let bit = 0; bit < 16; bit++) {
      const x = bit * 40 + 20;
      if ((px[4 * x] + px[4 * x + 1] + px[4 * x + 2]) / 3 > 128) n |= 1 << bit;
    }
    return n;
  };
  const longest = { ms: 0 };
  new PerformanceObserver((l) => { for (const e of l.getEntries()) longest.ms = Math.max(longest.ms, e.duration); })
    .observe({ type: "longtask", buffered: true });
  window.run = async (options, seconds) => {
    const worker = new Worker("./harness-worker.js", { type: "module" });
    const answers = [];
    worker.onmessage = ({ data }) => answers.shift()?.(data);
    const ask = (m, t = []) => new Promise((r) => { answers.push(r); worker.postMessage(m, t); });
    const ready = await ask({ type: "init", ...options });
    if (ready.error) return { error: ready.error };
    const frames = [];
    let inFlight = 0, maxInFlight = 0;
    longest.ms = 0;
    const camera = await startCamera({
      video: document.getElementById("v"),
      process: async (bitmap) => {
        const frame = frameNumber(bitmap);
        maxInFlight = Math.max(maxInFlight, ++inFlight);
        const r = await ask({ type: "frame", bitmap }, [bitmap]);
        inFlight--;
        if (r.error) throw new Error(r.error);
        frames.push({ frame, ...r.result });
        return r.result;
      },
    });
    const t0 = performance.now();
    await new Promise((r) => setTimeout(r, seconds * 1000));
    camera.stop();
    const ms = performance.now() - t0;
    const tracks = camera.stream.getTracks().map((t) => t.readyState);
    worker.terminate();
    return { ready, frames, ms, maxInFlight, longTaskMs: longest.ms, tracks };
  };
</script>`;

// init: { backend, threads, collection?: names of photos in ./ukbench/, copies?: the collection
// filled up to this many with copies of its photos' features (said so by who asks), graf?:
// whether graf is in the collection (default true) }. Without a collection the session follows graf.
const HARNESS_WORKER = `
  import { load } from "./pkg/load.js";
  let tracker;
  const bytes = async (url) => new Uint8Array(await (await fetch(url)).arrayBuffer());
  onmessage = async ({ data }) => {
    try {
      if (data.type === "init") {
        const api = await load({ backend: data.backend, threads: data.threads });
        const matcher = await api.Matcher.create({ weights: await bytes("./weights/ur2kid-lite0.bpk"), backend: data.backend });
        const graf = await bytes("./graf.png");
        let warmupMs = 0;
        if (data.collection) {
          const index = matcher.createIndex();
          const photos = new Map();
          if (data.graf !== false) { await index.add("graf", graf); photos.set("graf", graf); }
          const extracted = [];
          for (const name of data.collection) {
            const photo = await bytes("./ukbench/" + name);
            photos.set(name, photo);
            extracted.push([name, await matcher.extract(photo)]);
            await index.add(name, extracted.at(-1)[1]);
          }
          for (let k = 0; index.size < (data.copies ?? 0); k++) {
            const [name, f] = extracted[k % extracted.length];
            photos.set(name + "#" + k, photos.get(name));
            await index.add(name + "#" + k, f);
          }
          tracker = await matcher.track();
          // The photos themselves, to verify hits and track them precisely (as the page gives its Gallery's).
          tracker.searchIn(index, { photo: (id) => photos.get(id) });
        } else {
          const t0 = performance.now();
          tracker = await matcher.track({ reference: graf, id: "graf" });
          warmupMs = performance.now() - t0;
        }
        postMessage({ threads: matcher.threads, backend: matcher.backend, adapter: matcher.adapter,
          isolated: self.crossOriginIsolated, warmupMs });
      } else {
        const result = await tracker.frame(data.bitmap);
        data.bitmap.close();
        postMessage({ result });
      }
    } catch (e) { postMessage({ error: String(e && e.message || e) }); }
  };`;

// The clip and the site: { dir, clip, truth, graf, server } (`server.kill()` when done).
export async function cameraSite(data) {
  const ukbench = path.join(data, "retrieval/ukbench-56/images");
  for (const f of ["pkg/camera.js", "pkg/threads/ur2kid.js", "weights/ur2kid-lite0.bpk"]) {
    if (!fs.existsSync(path.join(www, f))) throw new Error(`www/${f} is missing: run scripts/build-web first`);
  }
  if (!fs.existsSync(ukbench)) throw new Error(`${ukbench} is missing (set UR2KID_DATA)`);
  const dir = fs.mkdtempSync(path.join(os.tmpdir(), "ur2kid-camera-"));
  execFileSync("cargo", ["run", "--release", "--quiet", "--example", "clip", "--", dir], {
    cwd: root, stdio: "inherit", env: { ...process.env, UR2KID_DATA: data } });
  const truth = JSON.parse(fs.readFileSync(path.join(dir, "truth.json"), "utf8"));
  const site = path.join(dir, "site");
  fs.mkdirSync(site);
  for (const [link, target] of [["pkg", path.join(www, "pkg")], ["weights", path.join(www, "weights")], ["ukbench", ukbench]]) {
    fs.symlinkSync(target, path.join(site, link));
  }
  fs.copyFileSync(path.join(dir, "graf.png"), path.join(site, "graf.png"));
  fs.writeFileSync(path.join(site, "index.html"), HARNESS);
  fs.writeFileSync(path.join(site, "harness-worker.js"), HARNESS_WORKER);
  const names = fs.readdirSync(ukbench).filter((n) => /\.(jpe?g|png)$/i.test(n)).sort();
  return { dir, clip: path.join(dir, "clip.y4m"), truth, graf: path.join(dir, "graf.png"), names, ukbench,
    server: await startServer(site) };
}

// Chromium with the clip as its camera; `extra`: more flags (a granted permission, WebGPU's).
export const fakeCamera = (clip) => ["--use-fake-device-for-media-stream", `--use-file-for-fake-video-capture=${clip}`];
export const launch = (args) => chromium.launch({ executablePath: CHROMIUM, headless: true, args: [...CHROMIUM_ARGS, ...args] });

// The worst of the four corners' distances (px) from the truth, Infinity without a homography.
export function cornerError(truth, frame) {
  const H = truth.homographies[frame.frame % truth.frames];
  const [w, h] = truth.photo;
  const corners = [[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]];
  const project = (m, [x, y]) => {
    const z = m[6] * x + m[7] * y + m[8];
    return [(m[0] * x + m[1] * y + m[2]) / z, (m[3] * x + m[4] * y + m[5]) / z];
  };
  if (!frame.homography) return Infinity;
  return Math.max(...corners.map((c) => {
    const [a, b] = [project(frame.homography, c), project(H, c)];
    return Math.hypot(a[0] - b[0], a[1] - b[1]);
  }));
}

export const median = (v) => (v.length ? [...v].sort((a, b) => a - b)[v.length >> 1] : NaN);
