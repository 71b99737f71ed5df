// What the browser tests and bench/web.mjs share: a static server on a free localhost port, and
// Debian's Chromium with the flags this machine's closed network needs.
import { spawn } from "node:child_process";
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
