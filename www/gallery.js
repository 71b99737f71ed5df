// @ts-check
// The gallery: a photo collection indexed in the worker (protocol in worker.js) and kept in
// IndexedDB (db.js: thumbnails and working copies here, the index one record per photo in the
// worker), so that a reload, or a visit offline, finds it again. Photos go to the worker a few at a time (one more than it has
// extraction workers, so none waits): the page stays responsive and Cancel stops at once.
// `?index=URL` opens a collection on a web server as well (an index file from `ur2kid
// export`, read by range requests): searches run on it beside the user's photos, and its
// photos are shown from beside the index (ids are paths relative to its folder).
import { openDb, request } from "./db.js";
import { $, dropZone, errorText } from "./ui.js";

const TOP = 12;
const RERANK = 12;
const IMAGE_NAME = /\.(jpe?g|png|gif|webp|bmp|tiff?|avif)$/i;

// One request in its own transaction; resolves once the transaction is committed.
const idb = (db, store, mode, op) => request(db, store, mode, op);

// Files of a drop, folders walked recursively.
async function droppedFiles(dataTransfer) {
  const entries = [...dataTransfer.items].map((i) => i.webkitGetAsEntry?.()).filter(Boolean);
  if (!entries.length) return [...dataTransfer.files];
  const out = [];
  const walk = async (entry, dir) => {
    if (entry.isFile) {
      const file = await new Promise((res, rej) => entry.file(res, rej));
      out.push({ file, key: dir + file.name });
    } else if (entry.isDirectory) {
      const reader = entry.createReader();
      for (;;) {
        const batch = await new Promise((res, rej) => reader.readEntries(res, rej));
        if (!batch.length) break;
        for (const e of batch) await walk(e, `${dir}${entry.name}/`);
      }
    }
  };
  for (const e of entries) await walk(e, "");
  return out;
}

/** @param {{ post: (message: any) => void, openPair: (a: File, b: File) => void, onChange?: () => void }} page */
export function createGallery({ post, openPair, onChange }) {
  const g = {
    db: null,
    state: "closed",        // closed | loading | ready | error (of opening)
    items: new Map(),        // key -> { key, name, work, url }, in the order added
    queue: [],               // { key, name, blob } waiting for the worker
    inflight: new Map(),     // id -> { key, name } of the photos in the worker
    parallel: 1,             // the worker's extraction workers
    batch: null,             // { total, done, skipped, startedAt }
    indexBytes: 0,           // what the index keeps in IndexedDB
    search: null,            // { id, label, query, hits, remote, ms, error, waiting }: waiting until it can run
    remote: null,            // { url, state: opening | ready | error, size, bytes, ms, error } of ?index=URL
    warnings: [],
    error: null,
  };
  const tiles = new Map();   // key -> its element in the collection grid
  let seq = 0;
  const nextId = () => `g${++seq}`;

  async function open() {
    if (g.state !== "closed") return;
    g.state = "loading";
    render();
    try {
      g.db = await openDb();
      const photos = await idb(g.db, "photos", "readonly", (s) => s.getAll());
      photos.sort((a, b) => a.addedAt - b.addedAt);
      for (const p of photos) showItem(p);
      post({ type: "gallery-open", id: nextId() });
    } catch (e) {
      g.state = "error";
      g.error = `The collection could not be read from this browser's storage: ${errorText(e)}`;
    }
    render();
  }

  function showItem(p) {
    const old = g.items.get(p.key);
    if (old) URL.revokeObjectURL(old.url);
    const it = { key: p.key, name: p.name, work: p.work, url: URL.createObjectURL(p.thumb) };
    g.items.set(p.key, it);
    renderItem(it);
  }

  function add(files) {
    if (g.state !== "ready" && g.state !== "loading") return;
    const todo = [];
    for (const f of files) {
      const { file, key } = f instanceof File ? { file: f, key: f.webkitRelativePath || f.name } : f;
      if (!file.type.startsWith("image/") && !IMAGE_NAME.test(file.name)) {
        g.warnings.push(`skipped ${key}: not an image`);
        continue;
      }
      todo.push({ key, name: file.name, blob: file });
    }
    enqueue(todo);
  }

  function enqueue(todo) {
    if (!todo.length) { render(); return; }
    g.queue.push(...todo);
    if (g.batch?.finishedAt) g.batch = null;
    g.batch ??= { total: 0, done: 0, skipped: 0, startedAt: performance.now() };
    g.batch.total += todo.length;
    pump();
  }

  function pump() {
    if (g.state !== "ready") { render(); return; }
    while (g.queue.length && g.inflight.size <= g.parallel) {
      const next = g.queue.shift();
      const id = nextId();
      g.inflight.set(id, next);
      post({ type: "gallery-add", id, key: next.key, blob: next.blob });
    }
    if (!g.queue.length && !g.inflight.size && g.batch && !g.batch.finishedAt) g.batch.finishedAt = performance.now();
    runWaitingSearch();
    render();
  }

  function cancel() {
    if (!g.batch) return;
    g.batch.total -= g.queue.length;
    g.queue.length = 0;
    pump();
  }

  async function clear() {
    g.queue.length = 0;
    g.inflight.clear();
    g.batch = null;
    g.search = null;
    g.warnings = [];
    post({ type: "gallery-remove", id: nextId(), keys: [...g.items.keys()] });
    for (const it of g.items.values()) URL.revokeObjectURL(it.url);
    g.items.clear();
    tiles.clear();
    $("gallery-items").replaceChildren();
    render();
    try {
      await idb(g.db, "photos", "readwrite", (s) => s.clear());
    } catch (e) {
      g.error = `The collection could not be removed from storage: ${errorText(e)}`;
      render();
    }
  }

  // A search asked for before it can run (the collection still opening, or the photo clicked
  // still being indexed) waits, and says so, rather than being dropped.
  function search(query, label) {
    g.search = { id: nextId(), label, query, hits: null, error: null, waiting: true };
    runWaitingSearch();
    render();
  }

  function canSearch(query) {
    if (g.state !== "ready" || g.remote?.state === "opening") return false;
    const indexing = (key) => g.queue.some((q) => q.key === key) || [...g.inflight.values()].some((q) => q.key === key);
    return query.key == null || !indexing(query.key);
  }

  function runWaitingSearch() {
    const s = g.search;
    if (!s?.waiting || !canSearch(s.query)) return;
    s.waiting = false;
    const q = s.query.key != null ? { key: s.query.key } : { blob: s.query.file };
    post({ type: "gallery-search", id: s.id, query: q, top: TOP, rerank: RERANK });
  }

  const file = (it) => new File([it.work], it.name, { type: it.work.type || "image/jpeg" });

  const remoteUrl = new URLSearchParams(location.search).get("index");

  function openRemote() {
    if (!remoteUrl || g.remote?.state === "opening" || g.remote?.state === "ready") return;
    let url;
    try {
      url = new URL(remoteUrl, location.href).href;
    } catch {
      g.remote = { url: remoteUrl, state: "error", error: "not a URL" };
      return;
    }
    g.remote = { url, state: "opening" };
    post({ type: "gallery-open-remote", id: nextId(), url });
  }

  const on = {
    "gallery-remote-opened"({ url, size, bytes, ms }) {
      g.remote = { url, state: "ready", size, bytes, ms };
      runWaitingSearch();
      render();
    },
    "gallery-opened"({ ids, workers, warning, bytes, memory }) {
      g.state = "ready";
      g.indexBytes = bytes;
      $("gallery-view").dataset.memoryBytes = memory;
      openRemote();
      g.parallel = workers;
      if (warning) g.warnings.push(warning);
      const indexed = new Set(ids);
      const stale = ids.filter((k) => !g.items.has(k));
      if (stale.length) post({ type: "gallery-remove", id: nextId(), keys: stale });
      // Stored without their index record (a reload while it was written): indexed again.
      enqueue([...g.items.values()].filter((it) => !indexed.has(it.key)).map((it) => ({ key: it.key, name: it.name, blob: it.work })));
      pump();
    },
    async "gallery-added"({ id, key, thumb, work, memory, bytes }) {
      const { name } = g.inflight.get(id) ?? {};
      if (!g.inflight.delete(id)) return;
      $("gallery-view").dataset.memoryBytes = memory;
      g.indexBytes += bytes;
      g.batch.done++;
      const record = { key, name, thumb, work, addedAt: Date.now() };
      showItem(record);
      pump();
      try {
        await idb(g.db, "photos", "readwrite", (s) => s.put(record));
      } catch (e) {
        g.warnings.push(`${key} is indexed but could not be stored (${errorText(e)}); it will be gone after a reload`);
      }
      render();
    },
    "gallery-results"({ id, hits, remote, ms }) {
      if (g.search?.id !== id) return;
      Object.assign(g.search, { hits, remote, ms });
      renderResults();
      render();
    },
    "gallery-removed"({ bytes }) { g.indexBytes = bytes; render(); },
    error({ op, id, message }) {
      if (op === "gallery-add" && g.inflight.has(id)) {
        g.warnings.push(`skipped ${g.inflight.get(id).key}: ${message}`);
        g.inflight.delete(id);
        g.batch.done++;
        g.batch.skipped++;
        pump();
      } else if (op === "gallery-search" && g.search?.id === id) {
        g.search.error = `Search failed: ${message}`;
      } else if (op === "gallery-open-remote") {
        g.remote = { ...g.remote, state: "error", error: message };
      } else if (op === "gallery-open") {
        g.state = "error";
        g.error = `The collection could not be opened: ${message}`;
      } else {
        g.warnings.push(`${op}: ${message}`);
      }
      render();
    },
  };

  function status() {
    if (g.error) return ["error", g.error];
    const s = g.search;
    const then = s?.waiting ? `, then searching for ${s.label}` : "";
    if (g.state === "loading") return ["loading", `Opening the collection${then}…`];
    const n = g.items.size;
    const b = g.batch;
    const count = `${n} photo${n === 1 ? "" : "s"} in the collection`;
    if (b && !b.finishedAt) {
      const rate = b.done / ((performance.now() - b.startedAt) / 1000);
      return ["indexing", `Indexing ${b.done + 1} of ${b.total}${b.done ? ` · ${rate.toFixed(1)} photos/s` : ""} · ${count}${then}`];
    }
    if (s && !s.hits && !s.error) return ["searching", `Searching ${count} for ${s.label}…`];
    if (b) {
      const rate = b.done / ((b.finishedAt - b.startedAt) / 1000);
      return ["ready", `${count} · last batch: ${b.done - b.skipped} indexed, ${b.skipped} skipped, ${rate.toFixed(1)} photos/s${size()}`];
    }
    return ["ready", n ? `${count}: click one, or drop a photo, to search` : "Add photos: they are indexed in this browser and stay here"];
  }

  // What the collection costs: its index in IndexedDB, and the wasm heaps of the workers.
  function size() {
    const { indexBytes, memoryBytes } = $("gallery-view").dataset;
    const mb = (n) => `${(Number(n) / 1e6).toFixed(0)} MB`;
    return (indexBytes ? ` · index ${mb(indexBytes)}` : "") + (memoryBytes ? `, workers' memory ${mb(memoryBytes)}` : "");
  }

  function render() {
    const [state, text] = status();
    const view = $("gallery-view");
    view.dataset.state = state;
    view.dataset.indexBytes = String(g.indexBytes);
    $("gallery-status").textContent = text;
    const bar = $("gallery-progress");
    if (state === "indexing") { bar.max = g.batch.total; bar.value = g.batch.done; } else bar.removeAttribute("value");
    $("gallery-cancel").hidden = state !== "indexing";
    $("gallery-count").textContent = String(g.items.size);
    $("gallery-error").textContent = g.search?.error || g.error || "";
    $("gallery-error").hidden = !(g.search?.error || g.error);
    const r = $("remote-status");
    r.hidden = !g.remote;
    r.dataset.state = g.remote?.state ?? "";
    if (g.remote) r.textContent = remoteText(g.remote);
    const w = $("gallery-warnings");
    w.hidden = !g.warnings.length;
    w.replaceChildren(...g.warnings.slice(-20).map((t) => Object.assign(document.createElement("li"), { textContent: t })));
    onChange?.();
  }

  function remoteText(remote) {
    const name = remoteName(remote.url);
    if (remote.state === "opening") return `Opening the collection at ${name}…`;
    if (remote.state === "error") return `The collection at ${remote.url} could not be opened: ${remote.error}`;
    const kb = (remote.bytes / 1e3).toFixed(0);
    return `Also searching the collection at ${name}: ${remote.size} photos (opened in ${(remote.ms / 1000).toFixed(1)} s, ${kb} KB)`;
  }

  const remoteName = (url) => { const u = new URL(url); return u.host + u.pathname; };

  function tile(it, testid) {
    const el = document.createElement("button");
    el.type = "button";
    el.className = "tile";
    el.dataset.testid = testid;
    el.dataset.path = it.name;
    el.title = it.key;
    const img = Object.assign(document.createElement("img"), { src: it.url, alt: it.name, loading: "lazy" });
    const cap = Object.assign(document.createElement("span"), { className: "caption", textContent: it.name });
    el.append(img, cap);
    return el;
  }

  // Tiles are added and replaced one by one: rebuilding 500 of them per photo would not scale.
  function renderItem(it) {
    const el = tile(it, "gallery-item");
    el.addEventListener("click", () => search({ key: it.key, name: it.name }, it.name));
    const old = tiles.get(it.key);
    if (old) old.replaceWith(el); else $("gallery-items").append(el);
    tiles.set(it.key, el);
  }

  function renderResults() {
    const s = g.search;
    $("gallery-results-box").hidden = !s?.hits;
    if (!s?.hits) return;
    // Hits of photos no longer shown (removed meanwhile) are left out, and said to be.
    const shown = s.hits.filter((h) => g.items.has(h.id));
    const left = s.hits.length - shown.length;
    const note = !s.hits.length ? (g.items.size ? ": nothing else in the collection" : "")
      : left ? ` (${left} since removed, not shown)` : "";
    $("results-for").textContent = `${s.label} (${(s.ms / 1000).toFixed(1)} s)${note}`;
    const query = () => (s.query.key != null ? file(g.items.get(s.query.key)) : s.query.file);
    $("gallery-results").replaceChildren(...shown.map((h) => {
      const it = g.items.get(h.id);
      return resultTile(it, h, async () => openPair(query(), file(it)));
    }));
    const remote = s.remote;
    $("remote-results-title").hidden = !remote;
    $("gallery-remote-results").replaceChildren();
    if (!remote || !g.remote) return;
    const base = g.remote.url;
    $("remote-name").textContent = remoteName(base);
    $("remote-facts").textContent = `(${remote.hits.length} best, ${(remote.bytes / 1e3).toFixed(0)} KB fetched)`;
    $("gallery-remote-results").replaceChildren(...remote.hits.map((h) => {
      const url = new URL(h.id, base).href;
      const it = { key: h.id, name: h.id.split("/").pop(), url };
      return resultTile(it, h, async () => {
        const response = await fetch(url);
        if (!response.ok) throw new Error(`HTTP ${response.status} for ${url}`);
        openPair(query(), new File([await response.blob()], it.name, { type: response.headers.get("Content-Type") || "image/jpeg" }));
      }, "gallery-remote-result");
    }));
  }

  function resultTile(it, h, open, testid = "gallery-result") {
    const el = tile(it, testid);
    el.classList.toggle("same-place", h.samePlace === true);
    el.dataset.id = h.id;
    const facts = document.createElement("span");
    facts.className = "facts";
    facts.textContent = `score ${h.score.toFixed(3)}${h.reranked ? ` · ${h.inliers} inliers · re-ranked` : ""}`;
    el.append(facts);
    el.addEventListener("click", () => open().catch((e) => { g.warnings.push(`${it.key}: ${errorText(e)}`); render(); }));
    return el;
  }

  // Wiring.
  const input = $("gallery-input");
  input.addEventListener("change", () => { add([...input.files]); input.value = ""; });
  const folder = $("gallery-folder");
  folder.addEventListener("change", () => { add([...folder.files]); folder.value = ""; });
  const queryInput = $("gallery-query");
  queryInput.addEventListener("change", () => {
    const f = queryInput.files[0];
    if (f) search({ file: f }, f.name);
    queryInput.value = "";
  });
  dropZone($("gallery-drop"), async (dataTransfer) => add(await droppedFiles(dataTransfer)));
  dropZone($("query-drop"), async (dataTransfer) => {
    const [first] = await droppedFiles(dataTransfer);
    const f = first?.file ?? first;
    if (f) search({ file: f }, f.name);
  });
  $("gallery-cancel").addEventListener("click", cancel);
  $("gallery-clear").addEventListener("click", () => {
    if (!g.items.size || confirm(`Remove all ${g.items.size} photos from this browser?`)) clear();
  });

  // After the worker was restarted (it crashed, or WebGPU failed): its index is gone, so the
  // collection is opened again from storage and the photos it was adding are added again.
  function restart() {
    if (g.state === "closed") return;
    g.queue.unshift(...g.inflight.values());
    g.inflight.clear();
    g.search = null;
    g.remote = null;
    g.state = "closed";
    open();
  }

  return { open, restart, on };
}
