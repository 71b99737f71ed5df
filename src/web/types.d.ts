export type ImageInput = Uint8Array | ArrayBuffer | Blob | ImageData | ImageBitmap;
/** The options of `ur2kid::Config` (docs/options.md); each is checked as the CLI checks it. Generated from `config::OPTIONS`. */
export interface Options {
  /** decoded pixels accepted (width x height); a larger photo is refused from its header, before decoding: in 1024..=268435456 (default 64000000). */
  maxPixels?: number;
  /** longer side of the network input (larger photos are downscaled; memory grows with its square): in 32..=8192 (default 1024). */
  maxSize?: number;
  /** keypoints kept per photo: in 1..=65536 (default 2048). */
  maxKeypoints?: number;
  /** grid of the local features: 16 (undilated), 8 (stage 5 dilated as in the paper, 1.4x slower) or 4 (stages 3-5 dilated): 4, 8 or 16 (default 16). */
  localStride?: 4 | 8 | 16;
  /** `gc-dad` (per-group L2 responses) or `dad` (D2-Net's channel max): `gc-dad` or `dad` (default gc-dad). */
  detection?: "gc-dad" | "dad";
  /** GC-DAD channel groups: in 1..=64 (default 6). */
  groups?: number;
  /** minimum detection response, relative to the map's mean: a number >= 0 (default 1). */
  responseThreshold?: number;
  /** Hessian edge ratio r of the detector: a number > 1 (default 5). */
  edgeRatio?: number;
  /** the map keypoints are detected on: `teacher` or `student` (default teacher). */
  detectOn?: "teacher" | "student";
  /** local descriptor: `teacher` (the backbone's stages, 152-d) or `student` (trained, 128-d): `teacher` or `student` (default teacher). */
  descriptor?: "teacher" | "student";
  /** weight of block B2 (stage 3) against B3 (stage 5) in the local descriptor (teacher or student); 0.5: the paper's concatenation: in [0, 1] (default 0.1). */
  b2Weight?: number;
  /** global descriptor: `fpn` (trained) or `gem` (the backbone's stages as they are): `gem` or `fpn` (default fpn). */
  global?: "gem" | "fpn";
  /** Lowe's ratio test on top of mutual nearest neighbours; null: none: in (0, 1], or null (default null). */
  ratio?: number | null;
  /** match-time refinement of the matched points on the dense maps: true or false (default true). */
  refine?: boolean;
  /** second refinement with patches warped by the local affine maps of the inliers: true or false (default true). */
  guided?: boolean;
  /** refinement search radius in cells: in 0..=4 (default 1). */
  refineRadius?: number;
  /** refinement candidate spacing in cells: in [0.05, 1] (default 0.5). */
  refineStep?: number;
  /** soft-argmax temperature at the fine levels: a number > 0 (default 0.05). */
  refineTemperature?: number;
  /** refinement levels, coarse first: in 0..=3 (default 3). */
  refineLevels?: number;
  /** geometry verified by RANSAC: `fundamental`, or `homography` for flat scenes: `fundamental` or `homography` (default fundamental). */
  model?: "fundamental" | "homography";
  /** RANSAC inlier threshold in pixels: in (0, 100] (default 3). */
  threshold?: number;
  /** RANSAC's most iterations (it stops sooner once confident); fewer is faster on pairs that fail: in 1..=100000 (default 5000). */
  ransacIterations?: number;
  /** after a match judged the same place, each keypoint still unmatched looks for its match where the verified model puts it (the verdict is made before): true or false (default true). */
  densify?: boolean;
  /** synthesised views of the second photo, which must be an image (rotations, zoom, tilts): `fast` (none), `auto` (while the match has fewer than 50 inliers, or when it finds B turned or zoomed) or `thorough` (all): `fast`, `auto` or `thorough` (default fast). */
  views?: "fast" | "auto" | "thorough";
  /** seconds the views of one match may take; 0: no limit: a number >= 0 (default 10). */
  viewsBudget?: number;
  /** the views to try, in order, as JSON ([{"kind": "rotate", "degrees": 90}, {"kind": "zoom", "factor": 2, "degrees": 45}, {"kind": "tilt", "t": 4, "degrees": 45}]); null: the default schedule: a list of views, or null (default null). */
  viewsSchedule?: View[] | null;
  /** `thorough` screens its views with both photos at 512 px first, then tries the best at full size (about a third of the time); false: every view at full size: true or false (default true). */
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
/** The match of a pair (`Matcher.match`). */
export interface MatchResult {
  /** The first photo's size in pixels. */
  width0: number;
  height0: number;
  /** The second photo's size in pixels. */
  width1: number;
  height1: number;
  /** x,y per keypoint of the first photo (the JSON: [x, y] pairs), in its own pixels. */
  keypoints0: Float32Array;
  /** x,y per keypoint of the second photo, in its own pixels (the winning view's keypoints, mapped back, where the view was made of it). */
  keypoints1: Float32Array;
  /** i0,j0,i1,j1,...: indices into keypoints0 and keypoints1 (the JSON: [i, j] pairs). */
  matches: Uint32Array;
  /** x,y per match: where it lands in the second photo after refinement; the model is fitted to these. */
  points1: Float32Array;
  /** Descriptor similarity per match. */
  similarity: Float32Array;
  /** 1 for the matches the model accepts (the JSON: booleans). */
  inliers: Uint8Array;
  numInliers: number;
  /** Inliers among the mutual nearest neighbours alone: the verdict's evidence. `numInliers` also counts the matches that `densify` found where the model puts them. */
  mutualInliers: number;
  /** Row-major 3x3 homography (first -> second) or fundamental matrix (x1ᵀ F x0 = 0); null when RANSAC found none (the JSON: `model_kind` and `model`, the 9 numbers or null). */
  model: { kind: "fundamental" | "homography"; matrix: Float64Array } | null;
  /** Cosine similarity of the global descriptors. */
  retrievalScore: number;
  /** Same place or not, from the retrieval score and the inliers together (calibrated with the heads). */
  samePlace: boolean;
  /** Milliseconds; a photo's extraction is null when it came as features (the JSON: `extract_ms`, the two totals). */
  timings: { extract0: ExtractTimings | null; extract1: ExtractTimings | null; matchMs: number; verifyMs: number; viewsMs: number };
  /** The view of the second photo that won (`null`: the photo as it is); keypoints1, points1 and the model are in its own pixels either way. */
  view: View | null;
  /** Whether one photo was then warped onto the other by that view's match, and the match made again. */
  aligned: boolean;
  viewsTried: number;
}
export interface IndexOptions {
  /** The strongest keypoints of each photo kept for re-ranking (default 1024). */
  keypoints?: number;
  /** Bits a descriptor component is kept in: 8, 4, 2 or 1 (its sign; default 1). */
  descriptorBits?: 1 | 2 | 4 | 8;
  /** "external": the caller keeps each photo's record (`add` gives it and the photo's row, `search` asks for it through `records`, `Index.restore` reopens it); default "held", in the index. */
  records?: "held" | "external";
}
export interface SearchOptions {
  /** Hits returned, best first (default 10). */
  top?: number;
  /** The first hits re-ranked by verified local matches; 0: global descriptor only (default 20). */
  rerank?: number;
  /** For an index whose records the caller keeps: the records of these photos, one per id
   * (undefined: not had; that hit stays in its global rank, not re-ranked). */
  records?: (ids: string[]) => Promise<(Uint8Array | undefined)[]>;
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
export interface Added {
  id: string; width: number; height: number; numKeypoints: number; timings: ExtractTimings | null;
  /** With `records: "external"`: the photo's packed features, and its row for `Index.restore`, to keep. */
  record?: Uint8Array; row?: Uint8Array;
}
/** A camera frame: what `Tracker.frame` takes. */
export type FrameInput = ImageInput | VideoFrame;
export interface TrackOptions {
  /** The photo to follow: an image (extracted at `size`) or features from `extract` (best at the same `maxSize`). */
  reference?: ImageInput | Features;
  /** The reference's name in the results. */
  id?: string;
  /** Longer side of the rectified region the network sees while tracking (default 384). */
  size?: number;
  /** Longer side at which a whole frame is searched for the reference (default 640). */
  findSize?: number;
  /** Milliseconds between searches of the collection while tracking (default 3000). */
  searchEvery?: number;
  /** Hits of the collection verified against a frame (default 3). */
  verify?: number;
}
export interface TrackSearchOptions {
  /** For an index whose records the caller keeps: as `SearchOptions.records`. */
  records?: (ids: string[]) => Promise<(Uint8Array | undefined)[]>;
  /** The recognised photo itself (or undefined), for precise tracking from then on. */
  photo?: (id: string) => ImageInput | undefined | Promise<ImageInput | undefined>;
}
/** "tracking": found near the last frame's place; "found": in the whole frame; "lost"; "noReference": nothing to look for. */
export type TrackState = "tracking" | "found" | "lost" | "noReference";
export interface TrackFrame {
  state: TrackState;
  /** The reference's id (the collection's photo when recognised). */
  reference: string | null;
  /** Row-major 3x3 homography from the reference's pixels to the frame's. */
  homography: number[] | null;
  /** The reference's corners in the frame: top-left, top-right, bottom-right, bottom-left. */
  corners: [number, number][] | null;
  inliers: number;
  /** Inliers among mutual nearest neighbours (of the whole frame when found, of their search windows when tracking). */
  mutualInliers: number;
  matches: number;
  retrievalScore: number;
  samePlace: boolean;
  /** Whether this frame searched the collection. */
  searched: boolean;
  frameWidth: number;
  frameHeight: number;
  timings: { rectifyMs: number; extractMs: number; matchMs: number; searchMs: number; totalMs: number };
}
/** The kind of a failure, stable across versions: branch on it, not on the message. */
export type ErrorCode = "io" | "write" | "unsupported-image" | "damaged-file" | "image-too-small" | "image-too-large" | "weights" | "other-extraction" | "invalid-option" | "invalid-argument" | "backend" | "stopped";
/** What every function throws, and every promise rejects with, on failure. */
export interface Ur2kidError extends Error { name: "Ur2kidError"; code: ErrorCode }
