// What the browser tests and bench/web.mjs share: a static server on a free localhost port, and
// Debian's Chromium with the flags this machine's closed network needs.
import { spawn } from "node:child_process";
import fs from "node:fs";
import net from "node:net";
import path from "node:path";

// Resolved here, beside package.json, for the benches outside this folder too.
export { chromium } from "playwright-core";

// `--name value` on the command line of a bench, or `fallback`.
export function cliArg(name, fallback) {
  const i = process.argv.indexOf(name);
  return i > 0 ? process.argv[i + 1] : fallback;
}

export const CHROMIUM = process.env.CHROMIUM || "/usr/bin/chromium";
export const CHROMIUM_ARGS = ["--no-sandbox", "--disable-background-networking", "--disable-component-update",
  "--disable-sync", "--no-first-run", "--enable-unsafe-webgpu"];

// UKBench's labels (`dir`/labels.tsv): photo name -> its object's group.
export function ukbenchGroups(dir) {
  const group = new Map();
  for (const line of fs.readFileSync(path.join(dir, "labels.tsv"), "utf8").split("\n")) {
    if (!line.trim() || line.startsWith("#")) continue;
    const [name, g] = line.split("\t");
    group.set(name, g.trim());
  }
  return group;
}

export function freePort() {
  return new Promise((resolve, reject) => {
    const s = net.createServer().once("error", reject).listen(0, "127.0.0.1", () => {
      const { port } = s.address();
      s.close(() => resolve(port));
    });
  });
}

// The demo's server (scripts/serve: cross-origin isolated) on `dir`, once it answers, or with
// `isolated: false` plain `python3 -m http.server`; `server.url`, `server.stopped` (a promise).
export async function startServer(dir, { isolated = true } = {}) {
  const port = await freePort();
  const serve = path.resolve(import.meta.dirname, "../../scripts/serve");
  const args = isolated ? [serve, "--port", String(port), "--dir", dir]
    : ["-m", "http.server", String(port), "--bind", "127.0.0.1", "--directory", dir];
  const server = spawn("python3", args, { stdio: ["ignore", "ignore", "pipe"] });
  let stderr = "";
  server.stderr.on("data", (d) => { stderr = (stderr + d).slice(-2000); });
  server.stopped = new Promise((resolve) => server.once("exit", resolve));
  server.url = `http://127.0.0.1:${port}/`;
  for (const t0 = Date.now(); Date.now() - t0 < 15_000;) {
    if (server.exitCode !== null) break;
    try {
      if ((await fetch(server.url)).ok) return server;
    } catch { /* not listening yet */ }
    await new Promise((r) => setTimeout(r, 200));
  }
  server.kill();
  throw new Error(`the test server did not start on port ${port}: ${stderr.trim()}`);
}

// A static server as a CDN serves an index file: byte ranges (206), CORS with Content-Range
// exposed, and resources readable cross-origin (the page is cross-origin isolated). Each
// top-level folder of the URL picks a behaviour over the same files of `dir`: /ok/ as said,
// /noranges/ ignores Range (whole files, 200), /corrupt/ flips one byte of each range that does
// not start at 0 (a record). `server.sent` counts the bytes of index files (not photos) sent
// per mode; `server.url`.
export async function startRangeServer(dir) {
  const http = await import("node:http");
  const sent = { ok: 0, noranges: 0, corrupt: 0 };
  const server = http.createServer((req, res) => {
    const headers = {
      "Access-Control-Allow-Origin": "*",
      "Access-Control-Allow-Headers": "Range",
      "Access-Control-Expose-Headers": "Content-Range, Content-Length",
      "Cross-Origin-Resource-Policy": "cross-origin",
    };
    if (req.method === "OPTIONS") { res.writeHead(204, headers); res.end(); return; }
    const [, mode, ...rest] = decodeURIComponent(new URL(req.url, "http://x").pathname).split("/");
    const file = path.join(dir, ...rest);
    if (!(mode in sent) || !file.startsWith(dir) || !fs.existsSync(file) || !fs.statSync(file).isFile()) {
      res.writeHead(404, headers); res.end(); return;
    }
    const size = fs.statSync(file).size;
    const type = file.endsWith(".jpg") ? "image/jpeg" : "application/octet-stream";
    const m = /^bytes=(\d+)-(\d*)$/.exec(req.headers.range ?? "");
    if (!m || mode === "noranges") {
      const body = fs.readFileSync(file);
      if (!file.endsWith(".jpg")) sent[mode] += body.length;
      res.writeHead(200, { ...headers, "Content-Type": type, "Content-Length": size, "Accept-Ranges": mode === "noranges" ? "none" : "bytes" });
      res.end(body);
      return;
    }
    const from = Number(m[1]);
    const to = Math.min(size - 1, m[2] ? Number(m[2]) : size - 1);
    if (from >= size || to < from) { res.writeHead(416, { ...headers, "Content-Range": `bytes */${size}` }); res.end(); return; }
    const fd = fs.openSync(file, "r");
    const body = Buffer.alloc(to - from + 1);
    fs.readSync(fd, body, 0, body.length, from);
    fs.closeSync(fd);
    if (mode === "corrupt" && from > 0) body[body.length >> 1] ^= 0x20;
    if (!file.endsWith(".jpg")) sent[mode] += body.length;
    res.writeHead(206, { ...headers, "Content-Type": type, "Content-Length": body.length, "Content-Range": `bytes ${from}-${to}/${size}` });
    res.end(body);
  });
  const port = await freePort();
  await new Promise((resolve) => server.listen(port, "127.0.0.1", resolve));
  return Object.assign(server, { url: `http://127.0.0.1:${port}/`, sent });
}
