// @ts-check
// What the page's views and workers share: element lookup, drop zones, the text of an error.
/** An element of the page; untyped, as each is an input, a canvas, a progress bar... @type {(id: string) => any} */
export const $ = (id) => document.getElementById(id);

/** @param {unknown} e */
export const errorText = (e) => /** @type {any} */ (e)?.message || String(e);

// A worker's postMessage (the page's types are the window's, whose second argument differs).
/** @type {(message: any, transfer?: Transferable[]) => void} */
export const postFromWorker = (message, transfer = []) => /** @type {any} */ (globalThis).postMessage(message, transfer);

// A drop zone, highlighted while something is dragged over it; `onDrop(dataTransfer)` on a drop.
export function dropZone(zone, onDrop) {
  zone.addEventListener("dragover", (e) => { e.preventDefault(); zone.classList.add("over"); });
  zone.addEventListener("dragleave", () => zone.classList.remove("over"));
  zone.addEventListener("drop", (e) => {
    e.preventDefault();
    zone.classList.remove("over");
    onDrop(e.dataTransfer);
  });
}
