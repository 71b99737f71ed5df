import type { TrackFrame } from "./ur2kid.js";

export interface CameraFrame extends TrackFrame {
  /** Frames processed a second, over the last two seconds. */
  fps: number;
  /** From the video frame to its result, in ms. */
  latencyMs: number;
  /** Frames processed since the start. */
  processed: number;
}
export interface CameraOptions {
  /** Matches one frame: `tracker.frame(bitmap)`, here or in a worker; null: the frame was dropped. */
  process: (bitmap: ImageBitmap) => Promise<TrackFrame | null>;
  onFrame?: (frame: CameraFrame) => void;
  onError?: (error: unknown) => void;
  /** The <video> to play the camera in (made when not given). */
  video?: HTMLVideoElement;
  /** A stream already open (else the camera is asked for). */
  stream?: MediaStream;
  width?: number;
  height?: number;
  /** "environment" (default: the rear camera on phones) or "user". */
  facingMode?: string;
}
export interface Camera {
  video: HTMLVideoElement;
  stream: MediaStream;
  readonly processed: number;
  /** Stops the frames and releases the camera. */
  stop(): void;
}
/** Thrown when the camera cannot start; `code`: "camera-denied", "no-camera", "camera-busy" or "camera-failed". */
export interface CameraError extends Error { name: "CameraError"; code: "camera-denied" | "no-camera" | "camera-busy" | "camera-failed" }
export function cameraError(e: unknown): CameraError;
export function startCamera(options: CameraOptions): Promise<Camera>;
