export type ImageInput = Uint8Array | ArrayBuffer | Blob | ImageData | ImageBitmap;
/** The options of `ur2kid::Config` (docs/options.md); each is checked as the CLI checks it. */
export interface Options {
  /** Decoded pixels accepted (width x height), 1024..=268435456 (default 64000000); larger photos are refused before decoding. */
  maxPixels?: number;
  /** Longer side of the network input, 32..=8192 (default 1024). */
  maxSize?: number;
  /** Keypoints kept per photo, 1..=65536 (default 2048). */
  maxKeypoints?: number;
  /** 16 (default, undilated); 8: dilated as in the paper, slower, a little better localised; 4: finer, slower again. */
  localStride?: 4 | 8 | 16;
  detection?: "gc-dad" | "dad";
  groups?: number;
  responseThreshold?: number;
  edgeRatio?: number;
  /** The map keypoints are detected on (default "teacher"). */
  detectOn?: "teacher" | "student";
  /** "teacher" (default: the backbone's stages, 152-d) or "student" (trained, 128-d). */
  descriptor?: "teacher" | "student";
  b2Weight?: number;
  /** "fpn" (default: trained) or "gem" (the backbone's stages as they are). */
  global?: "gem" | "fpn";
  ratio?: number | null;
  refine?: boolean;
  guided?: boolean;
  refineRadius?: number;
  refineStep?: number;
  refineTemperature?: number;
  refineLevels?: number;
  model?: "fundamental" | "homography";
  /** RANSAC inlier threshold in pixels (default 3). */
  threshold?: number;
  /** RANSAC's most iterations (default 5000); fewer is faster on pairs that fail. */
  ransacIterations?: number;
  densify?: boolean;
  /** Synthesised views of the second photo (rotations, zoom, tilts): "fast" (default: none), "auto" (when the first match is not confident, fewer than `confidentInliers()` inliers, or finds B turned or zoomed) or "thorough" (all). Needs the second photo as an image. */
  views?: "fast" | "auto" | "thorough";
  /** Seconds the views of one match may take (default 10); 0: no limit. */
  viewsBudget?: number;
  /** The views to try, in order; null (default): rotations, zoomed turns, then tilts. */
  viewsSchedule?: View[] | null;
  /** "thorough" screens its views with both photos at 512 px first, then tries the best at full size (default true, about a third of the time); false: every view at full size. */
  viewsCoarse?: boolean;
}
/** A synthesised view: turned counter-clockwise by `degrees`; zoomed (the network sees it `factor` times larger), then turned; or stretched `t` times along the direction `degrees`. */
export type View = { kind: "rotate"; degrees: number } | { kind: "zoom"; factor: number; degrees?: number } | { kind: "tilt"; t: number; degrees: number };
export interface CreateOptions extends Options {
  /** The weights file: bytes or a URL. */
  weights: Uint8Array | ArrayBuffer | string;
  /** A heads file from `ur2kid train` (default: the heads built in). */
  heads?: Uint8Array | ArrayBuffer | string;
  backend?: "auto" | "webgpu" | "cpu";
}
export interface ExtractTimings { preprocessMs: number; networkMs: number; detectMs: number; describeMs: number; totalMs: number }
export interface Features {
  width: number;
  height: number;
  /** x,y interleaved, original pixels (origin at the centre of the top-left pixel). */
  keypoints: Float32Array;
  scores: Float32Array;
  /** keypoints x descriptorDim, rows L2-normalised. */
  descriptors: Float32Array;
  descriptorDim: number;
  global: Float32Array;
  timings: ExtractTimings;
  /** Dense maps for match-time refinement, coarse to fine; pass back unchanged (or drop them to match without refinement). */
  dense?: { data: Float32Array; channels: number; height: number; width: number; stride: number; scale: Float64Array }[];
}
/** Options for this call on top of the matcher's (those of extraction apply to images passed here). */
export interface MatchOptions extends Options {
  /** Called as each synthesised view starts; an exception thrown here stops the match with it. */
  onView?: (progress: ViewProgress) => void;
}
/** Where a match with views stands as it starts a view. */
export interface ViewProgress {
  /** The view about to be tried; with `aligning`, the view whose match aligns the pair (`null`: the photo as it is). */
  view: View | null;
  /** The try is one photo warped onto the other by the best match so far. */
  aligning: boolean;
  /** The view's place in the schedule, from 1. */
  index: number;
  /** The schedule's length as it stands: it may still grow, and "auto" stops at the first confident view. */
  planned: number;
  /** Inliers of the best match so far (the photo as it is included). */
  bestInliers: number;
  elapsedMs: number;
}
export interface MatchResult {
  width0: number; height0: number; width1: number; height1: number;
  keypoints0: Float32Array;
  keypoints1: Float32Array;
  /** i0,j0,i1,j1,...: indices into keypoints0 and keypoints1. */
  matches: Uint32Array;
  /** x,y per match: where it lands in the second image after refinement. */
  points1: Float32Array;
  similarity: Float32Array;
  /** 1 for the matches the model accepts. */
  inliers: Uint8Array;
  numInliers: number;
  /** Inliers among the mutual nearest neighbours alone: the verdict's evidence. `numInliers` also counts the matches that `densify` found where the model puts them. */
  mutualInliers: number;
  model: { kind: "fundamental" | "homography"; matrix: Float64Array } | null;
  /** Cosine similarity of the global descriptors. */
  retrievalScore: number;
  /** Same place or not, from the retrieval score and the inliers together (calibrated with the heads). */
  samePlace: boolean;
  timings: { extract0: ExtractTimings | null; extract1: ExtractTimings | null; matchMs: number; verifyMs: number; viewsMs: number };
  /** The view of the second photo that won (`null`: the photo as it is); keypoints1, points1 and the model are in its own pixels either way. */
  view: View | null;
  /** Whether one photo was then warped onto the other by that view's match, and the match made again. */
  aligned: boolean;
  viewsTried: number;
}
export interface IndexOptions {
  /** Bits a descriptor component is kept in: 8 (default) or 4 (half the size, re-ranking a little worse). */
  descriptorBits?: 4 | 8;
}
export interface SearchOptions {
  /** Hits returned, best first (default 10). */
  top?: number;
  /** The first hits re-ranked by verified local matches; 0: global descriptor only (default 20). */
  rerank?: number;
}
export interface SearchHit {
  id: string;
  /** Cosine similarity of the global descriptors. */
  score: number;
  /** Verified inliers with the query (RANSAC fundamental matrix), for re-ranked hits. */
  inliers: number | null;
  reranked: boolean;
  /** The same-place verdict, for re-ranked hits. */
  samePlace: boolean | null;
}
export interface Added { id: string; width: number; height: number; numKeypoints: number; timings: ExtractTimings | null }
/** The kind of a failure, stable across versions: branch on it, not on the message. */
export type ErrorCode = "io" | "write" | "unsupported-image" | "damaged-file" | "image-too-small" | "image-too-large" | "weights" | "other-extraction" | "invalid-option" | "invalid-argument" | "backend" | "stopped";
/** What every function throws, and every promise rejects with, on failure. */
export interface Ur2kidError extends Error { name: "Ur2kidError"; code: ErrorCode }
