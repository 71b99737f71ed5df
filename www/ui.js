// What the page's views and workers share: element lookup, drop zones, the text of an error.
export const $ = (id) => document.getElementById(id);

export const errorText = (e) => (e && e.message) || String(e);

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
