// Makes the demo work offline after its first load. Network first, refreshing the cache, so a
// new build is never mixed with a cached one (ur2kid.js and ur2kid_bg.wasm go together);
// the cache answers only when the network does not. Every answer gets the cross-origin isolation
// headers, so that the threaded build runs even where the server does not send them (from the
// second visit on: a page is isolated only when its own answer carries them).
// pkg/build.js (written by scripts/build-web): self.BUILD = { version, files }.
importScripts("pkg/build.js");
const CACHE = `ur2kid-${self.BUILD.version}`;

function isolated(response) {
  if (response.type === "opaque" || response.type === "error") return response;
  const headers = new Headers(response.headers);
  headers.set("Cross-Origin-Opener-Policy", "same-origin");
  headers.set("Cross-Origin-Embedder-Policy", "require-corp");
  return new Response(response.body, { status: response.status, statusText: response.statusText, headers });
}

self.addEventListener("install", (event) => {
  // "no-cache" revalidates with the server rather than trusting a possibly stale HTTP cache.
  event.waitUntil((async () => {
    const requests = self.BUILD.files.map((f) => new Request(f, { cache: "no-cache" }));
    await (await caches.open(CACHE)).addAll(requests);
    await self.skipWaiting();
  })());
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
      // Partial answers (a collection's index read by ranges) cannot be cached.
      if (response.ok && response.status !== 206 && !request.headers.has("range")) {
        const copy = response.clone();
        event.waitUntil(caches.open(CACHE).then((c) => c.put(request, copy)));
      }
      return isolated(response);
    })
    .catch(() => caches.open(CACHE)
      .then((c) => c.match(request, { ignoreSearch: true }))
      .then((hit) => (hit ? isolated(hit) : Response.error()))));
});
