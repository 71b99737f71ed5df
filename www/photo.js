// @ts-check
// Photos as the gallery's network sees them, decoded and scaled by the browser: decoding a
// 12 MP JPEG in wasm costs more than the network. Shared by worker.js and extractor.js, each
// with the build it runs (the threaded or the one-thread one: only that one is initialised).

export const GALLERY_OPTIONS = { maxSize: 640 };   // the page's "fast" detail setting
const WORK_SIZE = 1024;   // the stored copy that the two-photo view opens
const THUMB_SIZE = 240;

function scaled(bitmap, size) {
  const s = Math.min(1, size / Math.max(bitmap.width, bitmap.height));
  const [w, h] = [Math.max(1, Math.round(bitmap.width * s)), Math.max(1, Math.round(bitmap.height * s))];
  /** @type {ImageBitmapOptions} */
  const resize = { resizeWidth: w, resizeHeight: h, resizeQuality: "high" };
  return s === 1 ? null : resize;
}

async function jpeg(bitmap, size, quality) {
  const resize = scaled(bitmap, size);
  const small = resize ? await createImageBitmap(bitmap, resize) : bitmap;
  const canvas = new OffscreenCanvas(small.width, small.height);
  canvas.getContext("2d").drawImage(small, 0, 0);
  if (small !== bitmap) small.close();
  return canvas.convertToBlob({ type: "image/jpeg", quality });
}

// Runs `use(input)` on the photo at the network's size; closes the bitmaps whatever happens.
// `build`: the wasm build's exports (its probeImage).
export async function withGalleryImage(build, blob, use) {
  // The header first: a decompression bomb or a tiny image is refused with the library's own
  // reason before the browser is asked to decode it.
  build.probeImage(new Uint8Array(await blob.arrayBuffer()));
  let full;
  try {
    full = await createImageBitmap(blob, { imageOrientation: "from-image" });
  } catch {
    throw new Error("not a supported image, or a damaged one");
  }
  let input = full;
  try {
    const resize = scaled(full, GALLERY_OPTIONS.maxSize);
    if (resize) input = await createImageBitmap(full, resize);
    return await use(input, full);
  } finally {
    if (input !== full) input.close();
    full.close();
  }
}

// The thumbnail and the working copy (small photos are kept as they are, EXIF orientation and all).
export async function copies(full, blob) {
  const thumb = await jpeg(full, THUMB_SIZE, 0.8);
  const work = scaled(full, WORK_SIZE) ? await jpeg(full, WORK_SIZE, 0.92) : blob;
  return { thumb, work };
}
