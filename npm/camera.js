// A camera's frames handed to a camera session one at a time. `startCamera` opens the camera
// (the rear one on phones), plays it in a <video>, and for each new video frame, unless the
// last one is still being matched, makes an ImageBitmap and calls `process(bitmap)`: usually a
// round trip to the worker that holds the `Tracker` (`tracker.frame(bitmap)`), the bitmap
// transferred. A frame that arrives while one is in flight is skipped, never queued, so the
// results stay live however slow the backend. `stop()` releases the camera.

const REFUSALS = {
  NotAllowedError: ["camera-denied", "the camera permission was refused: allow it in the browser's site settings, then start again"],
  SecurityError: ["camera-denied", "the camera is not allowed on this page (it needs https or localhost)"],
  NotFoundError: ["no-camera", "no camera was found"],
  OverconstrainedError: ["no-camera", "no camera gives the size asked for"],
  NotReadableError: ["camera-busy", "the camera could not be started: another tab or application may be using it"],
  AbortError: ["camera-busy", "the camera could not be started: another tab or application may be using it"],
};

/** The reason a camera did not start, in words, as an Error with a `code`. */
export function cameraError(e) {
  const [code, message] = REFUSALS[e?.name] ?? ["camera-failed", `the camera could not be started (${e?.message ?? e})`];
  return Object.assign(new Error(message), { name: "CameraError", code, cause: e });
}

export async function startCamera({ process, onFrame, onError, video, stream, width = 640, height = 480,
  facingMode = "environment" } = {}) {
  if (typeof process !== "function") throw new TypeError("startCamera: `process(bitmap)` must be a function");
  if (!stream) {
    if (!globalThis.navigator?.mediaDevices?.getUserMedia) {
      throw cameraError({ name: "SecurityError" });
    }
    try {
      stream = await navigator.mediaDevices.getUserMedia({
        audio: false, video: { facingMode: { ideal: facingMode }, width: { ideal: width }, height: { ideal: height } } });
    } catch (e) {
      throw cameraError(e);
    }
  }
  video ??= document.createElement("video");
  Object.assign(video, { muted: true, playsInline: true, srcObject: stream });
  video.setAttribute("playsinline", "");
  await video.play();
  let running = true;
  let busy = false;
  let processed = 0;
  const times = [];
  const next = () => {
    if (!running) return;
    if (video.requestVideoFrameCallback) video.requestVideoFrameCallback(tick);
    else requestAnimationFrame(tick);
  };
  const tick = async () => {
    next();
    if (busy || video.readyState < 2 || !video.videoWidth) return;
    busy = true;
    const t0 = performance.now();
    try {
      const bitmap = await createImageBitmap(video);
      const result = await process(bitmap);
      if (result && running) {
        const now = performance.now();
        processed += 1;
        times.push(now);
        while (times.length > 1 && now - times[0] > 2000) times.shift();
        const fps = times.length > 1 ? (times.length - 1) / ((now - times[0]) / 1000) : 0;
        onFrame?.({ ...result, fps, latencyMs: now - t0, processed });
      }
    } catch (e) {
      if (onError) onError(e); else console.error("ur2kid camera:", e);
    } finally {
      busy = false;
    }
  };
  next();
  return {
    video,
    stream,
    get processed() { return processed; },
    stop() {
      running = false;
      for (const track of stream.getTracks()) track.stop();
      video.srcObject = null;
    },
  };
}
