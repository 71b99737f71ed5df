// Makes the demo work offline after its first load. Network first, refreshing the cache, so a
// new build is never mixed with a cached one (ur2kid.js and ur2kid_bg.wasm go together);
// the cache answers only when the network does not.
const VERSION = "v5";
const CACHE = `ur2kid-${VERSION}`;
const FILES = [
  "./", "index.html", "style.css", "app.js", "gallery.js", "worker.js", "extractor.js", "photo.js",
  "pkg/ur2kid.js", "pkg/ur2kid_bg.wasm", "weights/ur2kid-lite0.bpk",
  "samples/a.jpg", "samples/b.jpg",
];

self.addEventListener("install", (event) => {
  // "no-cache" revalidates with the server rather than trusting a possibly stale HTTP cache.
  const requests = FILES.map((f) => new Request(f, { cache: "no-cache" }));
  event.waitUntil(caches.open(CACHE).then((c) => c.addAll(requests)).then(() => self.skipWaiting()));
});

self.addEventListener("activate", (event) => {
  event.waitUntil(caches.keys()
    .then((keys) => Promise.all(keys.filter((k) => k.startsWith("ur2kid-") && k !== CACHE).map((k) => caches.delete(k))))
    .then(() => self.clients.claim()));
});

self.addEventListener("fetch", (event) => {
  const request = event.request;
  if (request.method !== "GET" || new URL(request.url).origin !== self.location.origin) return;
  event.respondWith(fetch(request)
    .then((response) => {
      if (response.ok) {
        const copy = response.clone();
        event.waitUntil(caches.open(CACHE).then((c) => c.put(request, copy)));
      }
      return response;
    })
    .catch(() => caches.open(CACHE)
      .then((c) => c.match(request, { ignoreSearch: true }))
      .then((hit) => hit || Response.error())));
});
