// @ts-check
// The Camera view: the camera's frames matched in the worker (its "camera" channel, protocol in
// worker.js) against photo A or the Gallery's photos, the photo's outline drawn over the video.
import { startCamera } from "./pkg/camera.js";
import { $, errorText } from "./ui.js";

const STATES = { tracking: "tracking", found: "found", lost: "looking for it", noReference: "looking for a Gallery photo" };

/** @param {{ post: (message: any, transfer?: Transferable[]) => void }} options */
export function createCameraView({ post }) {
  /** @type {import("./pkg/camera.js").Camera | null} */
  let camera = null;
  let nextId = 0;
  const waiting = new Map();   // id -> resolve, for each message awaiting its answer
  const view = $("camera-view");
  const video = /** @type {HTMLVideoElement} */ ($("camera-video"));
  const overlay = /** @type {HTMLCanvasElement} */ ($("camera-overlay"));

  const ask = (message, transfer = []) => new Promise((resolve, reject) => {
    const id = ++nextId;
    waiting.set(id, { resolve, reject });
    post({ ...message, id }, transfer);
  });
  const answer = (id, value, error) => {
    const w = waiting.get(id);
    waiting.delete(id);
    if (w) error ? w.reject(error) : w.resolve(value);
  };
  const setState = (state, error = "") => {
    view.dataset.state = state;
    $("camera-error").hidden = !error;
    $("camera-error").textContent = error;
    $("camera-start").hidden = state === "running" || state === "starting";
    $("camera-stop").hidden = !($("camera-start").hidden);
  };

  // The processed frame and its outline: drawn over the live video, the outline would trail it.
  function draw(frame) {
    const rect = video.getBoundingClientRect();
    overlay.width = Math.round(rect.width);
    overlay.height = Math.round(rect.height);
    const ctx = overlay.getContext("2d");
    if (!ctx) return;
    ctx.clearRect(0, 0, overlay.width, overlay.height);
    const s = Math.min(overlay.width / frame.frameWidth, overlay.height / frame.frameHeight);
    const [ox, oy] = [(overlay.width - s * frame.frameWidth) / 2, (overlay.height - s * frame.frameHeight) / 2];
    if (frame.bitmap) {
      ctx.drawImage(frame.bitmap, ox, oy, s * frame.frameWidth, s * frame.frameHeight);
      frame.bitmap.close();
    }
    if (!frame.corners) return;
    ctx.lineWidth = 4;
    ctx.strokeStyle = frame.state === "tracking" ? "#2ecc40" : "#ffdc00";
    ctx.beginPath();
    frame.corners.forEach(([x, y], k) => (k ? ctx.lineTo : ctx.moveTo).call(ctx, ox + s * (x + 0.5), oy + s * (y + 0.5)));
    ctx.closePath();
    ctx.stroke();
  }

  function show(frame) {
    draw(frame);
    $("camera-state").textContent = STATES[frame.state] ?? frame.state;
    $("camera-photo").textContent = frame.corners ? frame.name ?? "–" : "–";
    $("camera-inliers").textContent = frame.corners ? `${frame.inliers} of ${frame.matches}` : "–";
    $("camera-fps").textContent = frame.fps.toFixed(1);
  }

  async function start() {
    setState("starting");
    try {
      const reference = /** @type {HTMLSelectElement} */ ($("camera-reference")).value;
      // The camera first: its permission is what people are asked for.
      camera = await startCamera({
        video,
        process: (bitmap) => ask({ type: "camera-frame", bitmap }, [bitmap]),
        onFrame: show,
        onError: (e) => setState("running", errorText(e)),
      });
      const started = await ask({ type: "camera-start", reference });
      $("camera-backend").textContent = `${started.backend}${started.threads > 1 ? `, ${started.threads} threads` : ""}`;
      setState("running");
    } catch (e) {
      camera?.stop();
      camera = null;
      post({ type: "camera-stop" });
      setState("error", errorText(e));
    }
  }

  function stop() {
    camera?.stop();
    camera = null;
    post({ type: "camera-stop" });
    overlay.getContext("2d")?.clearRect(0, 0, overlay.width, overlay.height);
    setState("idle");
  }

  $("camera-start").addEventListener("click", start);
  $("camera-stop").addEventListener("click", stop);
  return {
    stop: () => { if (camera || view.dataset.state === "starting") stop(); },
    on: {
      "camera-started": (data) => answer(data.id, data),
      "camera-result": (data) => {
        if (data.result) answer(data.id, { ...data.result, name: data.name, bitmap: data.bitmap });
        else { data.bitmap?.close(); answer(data.id, null); }
      },
      "camera-stopped": () => {},
      error: (data) => answer(data.id, null, new Error(data.message)),
    },
  };
}
