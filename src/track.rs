//! Following a reference photo through a camera's frames, and recognising which photo of a
//! collection the camera sees.
//!
//! While tracking, each frame is first rectified by the last homography: the region where the
//! reference should be is warped back into the reference's own frame, so that the network sees
//! it upright and at the reference's scale however the camera has turned, zoomed or tilted
//! since (the views' undoing rule, applied every frame). Matches are then searched near where
//! they were (`matching::guided`, the identity as the model), and the new homography is the
//! last one composed with the rectified frame's. When that fails, the whole frame is matched
//! (mutual nearest neighbours, RANSAC homography) and tracking starts again from it.

use std::rc::Rc;

use nalgebra::Matrix3;
use rayon::prelude::*;
use serde::Serialize;

use crate::config::{Config, ViewMode};
use crate::features::refine::{FineMap, refine_point};
use crate::geometry::{Affine, GeometryModel, Point, project};
use crate::matching::guided::{Guide, guided_matches};
use crate::pipeline::Ur2kid;
use crate::timing::now_ms;
use crate::types::{Features, SparseFeatures};
use crate::{Error, Result};

pub mod clip;

/// How a session works on its frames.
#[derive(Clone, Debug, PartialEq)]
pub struct TrackConfig {
    /// Longer side, in pixels, of the rectified region the network sees while tracking (and of
    /// a reference the session extracts itself).
    pub size: u32,
    /// Longer side, in pixels, at which the whole frame is searched for the reference: larger
    /// than `size`, as the reference may fill only a part of the frame.
    pub find_size: u32,
    /// Milliseconds between searches of the collection while tracking (a search also runs
    /// whenever there is no reference or it is lost).
    pub search_every_ms: f64,
    /// Hits of the collection's global search verified against the frame.
    pub verify: usize,
}

impl Default for TrackConfig {
    fn default() -> Self {
        TrackConfig { size: 384, find_size: 640, search_every_ms: 3000.0, verify: 3 }
    }
}

/// Inliers that keep a tracked reference.
pub const MIN_TRACKED_INLIERS: usize = 12;
/// Inliers that find a reference in the whole frame: unrelated frames reach 10-15 with a
/// homography among a few hundred matches.
pub const MIN_FOUND_INLIERS: usize = 20;
/// How far, as a share of the rectified region's longer side, a point may have moved since
/// the last frame.
const WINDOW: f64 = 0.08;
/// Outlines covering less of the frame than this are not believed.
const MIN_AREA: f64 = 0.002;

/// How a frame was matched.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "camelCase")]
pub enum TrackState {
    /// Found near the last frame's homography.
    Tracking,
    /// Found in the whole frame (the first frame, or after losing it).
    Found,
    /// Not found in this frame.
    Lost,
    /// No reference to look for (and no collection, or nothing in it verified).
    NoReference,
}

/// What one processed frame gives.
#[derive(Clone, Debug, Serialize)]
#[serde(rename_all = "camelCase")]
pub struct FrameReport {
    pub state: TrackState,
    /// The reference's id: the collection's photo, or the caller's.
    pub reference: Option<String>,
    /// Row-major homography from the reference's pixels to the frame's.
    pub homography: Option<[f64; 9]>,
    /// The reference's corners in the frame (top-left, top-right, bottom-right, bottom-left).
    pub corners: Option<[Point; 4]>,
    pub inliers: usize,
    /// Inliers among mutual nearest neighbours: of the whole frame when found, of their search
    /// windows while tracking (where every match is mutual within its window).
    pub mutual_inliers: usize,
    pub matches: usize,
    pub retrieval_score: f32,
    pub same_place: bool,
    /// Whether this frame searched the collection.
    pub searched: bool,
    pub frame_width: u32,
    pub frame_height: u32,
    pub timings: FrameTimings,
}

#[derive(Clone, Copy, Debug, Default, Serialize)]
#[serde(rename_all = "camelCase")]
pub struct FrameTimings {
    pub rectify_ms: f64,
    pub extract_ms: f64,
    pub match_ms: f64,
    pub search_ms: f64,
    pub total_ms: f64,
}

struct Reference {
    id: Option<String>,
    /// Shared with the collection's [`PhotoCache`]: a photo's features with their dense maps are MBs.
    features: Rc<Features>,
}

/// A camera session's state: the reference and where it was last seen.
pub struct Tracker {
    config: TrackConfig,
    reference: Option<Reference>,
    /// Reference pixels to frame pixels, after a frame that found it.
    last: Option<Matrix3<f64>>,
    last_search_ms: Option<f64>,
}

/// A verified match of the reference in a frame.
struct Seen {
    model: Matrix3<f64>,
    inliers: usize,
    mutual_inliers: usize,
    matches: usize,
    score: f32,
    same_place: bool,
}

impl Tracker {
    pub fn new(config: TrackConfig) -> Result<Self> {
        for (name, v) in [("size", config.size), ("findSize", config.find_size)] {
            if !(64..=4096).contains(&v) {
                return Err(Error::InvalidArgument(format!("track: `{name}` is 64 to 4096 pixels, not {v}")));
            }
        }
        if config.verify == 0 || config.verify > 20 {
            return Err(Error::InvalidArgument(format!("track: `verify` is 1 to 20 hits, not {}", config.verify)));
        }
        if config.search_every_ms.is_nan() || config.search_every_ms < 0.0 {
            return Err(Error::InvalidArgument("track: `searchEvery` must be a number of milliseconds >= 0".into()));
        }
        Ok(Tracker { config, reference: None, last: None, last_search_ms: None })
    }

    pub fn config(&self) -> &TrackConfig {
        &self.config
    }

    /// The settings frames are extracted and matched with: the engine's, at `max_size`,
    /// verified by a homography, without refinement (the frame's dense maps are not kept).
    pub fn frame_config(engine: &Ur2kid, max_size: u32) -> Config {
        Config {
            max_size,
            model: GeometryModel::Homography,
            refine: false,
            guided: false,
            densify: false,
            views: ViewMode::Fast,
            ..engine.config().clone()
        }
    }

    /// [`Tracker::frame_config`] for whole frames.
    pub fn find_config(&self, engine: &Ur2kid) -> Config {
        Self::frame_config(engine, self.config.find_size)
    }

    /// Looks for `features` from now on (lost until a frame finds it). With their dense maps
    /// (features extracted here, not read back), tracked matches are refined on them.
    pub fn set_reference(&mut self, id: Option<String>, features: impl Into<Rc<Features>>) -> Result<()> {
        let features = features.into();
        Self::check_reference(&features)?;
        self.reference = Some(Reference { id, features });
        self.last = None;
        Ok(())
    }

    /// Refuses features that cannot be a reference: no size, or not made by an extractor.
    pub fn check_reference(features: &Features) -> Result<()> {
        if features.sparse.width == 0 || features.sparse.height == 0 {
            return Err(Error::InvalidArgument("track: the reference has no size".into()));
        }
        features.sparse.check()
    }

    pub fn reference_id(&self) -> Option<&str> {
        self.reference.as_ref()?.id.as_deref()
    }

    /// Whether this frame should search the collection: nothing to track, lost, or the
    /// search interval has passed.
    pub fn wants_search(&self, now: f64) -> bool {
        self.reference.is_none()
            || self.last.is_none()
            || self.last_search_ms.is_none_or(|t| now - t >= self.config.search_every_ms)
    }

    /// Matches a frame with the reference: near the last homography when there is one, over
    /// the whole frame otherwise or when that fails.
    pub async fn track(&mut self, engine: &Ur2kid, frame: &::image::RgbImage) -> Result<FrameReport> {
        let t0 = now_ms();
        let mut timings = FrameTimings::default();
        let report = |state, seen: Option<&Seen>, timings: FrameTimings, tracker: &Tracker| {
            frame_report(state, seen, timings, tracker, [frame.width(), frame.height()])
        };
        if self.reference.is_none() {
            timings.total_ms = now_ms() - t0;
            return Ok(report(TrackState::NoReference, None, timings, self));
        }
        if let Some(seen) = self.near_last(engine, frame, &mut timings).await? {
            self.last = Some(seen.model);
            timings.total_ms = now_ms() - t0;
            return Ok(report(TrackState::Tracking, Some(&seen), timings, self));
        }
        let t = now_ms();
        let whole = engine.extract_with(frame, &self.find_config(engine)).await?;
        timings.extract_ms += now_ms() - t;
        let seen = self.in_whole(engine, &whole, &mut timings).await?;
        let seen = self.sharpen(engine, frame, seen, &mut timings).await?;
        self.last = seen.as_ref().map(|s| s.model);
        timings.total_ms = now_ms() - t0;
        let state = if seen.is_some() { TrackState::Found } else { TrackState::Lost };
        Ok(report(state, seen.as_ref(), timings, self))
    }

    /// Searches a collection with the frame: `candidates`, the first hits of the collection's
    /// global search with the frame's descriptor (best first), are matched with the frame, and
    /// the one with the most inliers, if it passes, becomes the reference. Then the frame is
    /// tracked as [`Tracker::track`] does. A candidate's features are best its photo's own at the
    /// session's size (with their dense maps, for precise tracking); a collection's records
    /// verify photos seen at about the scale they were indexed at.
    pub async fn search(
        &mut self,
        engine: &Ur2kid,
        frame: &::image::RgbImage,
        whole: &Features,
        candidates: Vec<(String, Rc<Features>)>,
    ) -> Result<FrameReport> {
        let t0 = now_ms();
        let mut timings = FrameTimings { extract_ms: whole.timings.total_ms, ..Default::default() };
        self.last_search_ms = Some(t0);
        let mut best: Option<(Seen, String, Rc<Features>)> = None;
        for (id, candidate) in candidates {
            if self.reference_id() == Some(id.as_str()) && self.last.is_some() {
                continue;
            }
            let found = match_whole(engine, &candidate, whole, &self.find_config(engine)).await?;
            if let Some(seen) = found.filter(|s| best.as_ref().is_none_or(|b| s.inliers > b.0.inliers)) {
                best = Some((seen, id, candidate));
            }
        }
        timings.search_ms = now_ms() - t0;
        // The current reference where it was tracked, else in the whole frame.
        let current = match self.near_last(engine, frame, &mut timings).await? {
            Some(seen) => Some((seen, TrackState::Tracking)),
            None => self.in_whole(engine, whole, &mut timings).await?.map(|seen| (seen, TrackState::Found)),
        };
        let (state, kind) = match (best, current) {
            (Some((seen, id, features)), current) if current.as_ref().is_none_or(|c| seen.inliers > c.0.inliers) => {
                self.set_reference(Some(id), features)?;
                (self.sharpen(engine, frame, Some(seen), &mut timings).await?, TrackState::Found)
            }
            (_, Some((seen, TrackState::Tracking))) => (Some(seen), TrackState::Tracking),
            (_, Some((seen, _))) => (self.sharpen(engine, frame, Some(seen), &mut timings).await?, TrackState::Found),
            (_, None) if self.reference.is_some() => (None, TrackState::Lost),
            (_, None) => (None, TrackState::NoReference),
        };
        self.last = state.as_ref().map(|s| s.model);
        timings.total_ms = now_ms() - t0 + timings.extract_ms;
        let mut report = frame_report(kind, state.as_ref(), timings, self, [frame.width(), frame.height()]);
        report.searched = true;
        Ok(report)
    }

    /// A match found in the whole frame made precise: the frame rectified by it and matched
    /// again as when tracking (the whole frame's matches are unrefined, a few pixels off at
    /// the corners), when that holds.
    async fn sharpen(
        &self,
        engine: &Ur2kid,
        frame: &::image::RgbImage,
        seen: Option<Seen>,
        timings: &mut FrameTimings,
    ) -> Result<Option<Seen>> {
        let Some(found) = seen else { return Ok(None) };
        let sharp = self.rectified(engine, frame, found.model, timings).await?;
        Ok(Some(sharp.map(|s| Seen { mutual_inliers: found.mutual_inliers, ..s }).unwrap_or(found)))
    }

    /// The reference in the frame rectified by the last homography, or `None`.
    async fn near_last(
        &self,
        engine: &Ur2kid,
        frame: &::image::RgbImage,
        timings: &mut FrameTimings,
    ) -> Result<Option<Seen>> {
        match self.last {
            Some(last) => self.rectified(engine, frame, last, timings).await,
            None => Ok(None),
        }
    }

    /// The reference in the frame rectified by `last` (reference pixels to frame pixels).
    async fn rectified(
        &self,
        engine: &Ur2kid,
        frame: &::image::RgbImage,
        last: Matrix3<f64>,
        timings: &mut FrameTimings,
    ) -> Result<Option<Seen>> {
        let Some(reference) = &self.reference else { return Ok(None) };
        let r = &reference.features.sparse;
        let scale = self.config.size as f64 / r.width.max(r.height) as f64;
        let size =
            [(r.width as f64 * scale).round().max(1.0) as u32, (r.height as f64 * scale).round().max(1.0) as u32];
        // Rectified pixels to frame pixels: to the reference's pixels (undoing a resize), then
        // the last model.
        let s = Affine::resize([r.width, r.height], size).matrix();
        let to_reference = s.try_inverse().expect("a scale inverts");
        let to_frame = last * to_reference;
        let t = now_ms();
        let h: [f64; 9] = std::array::from_fn(|k| to_frame[(k / 3, k % 3)]);
        let rectified = crate::image::warp::warp_homography(frame, &h, size)?;
        timings.rectify_ms += now_ms() - t;
        let t = now_ms();
        let config = Self::frame_config(engine, self.config.size);
        let mut seen = engine.extract_with(&rectified, &config).await?;
        timings.extract_ms += now_ms() - t;
        let t = now_ms();
        // The rectified keypoints in the reference's pixels, where the reference's should be.
        for p in &mut seen.sparse.keypoints {
            let q = project(&to_reference, [p[0] as f64, p[1] as f64]);
            *p = [q[0] as f32, q[1] as f32];
        }
        let (a, b) = (&r.into(), &(&seen.sparse).into());
        let identity = Matrix3::identity();
        let anchors: Vec<Point> =
            [[0.0, 0.0], [r.width as f64, 0.0], [0.0, r.height as f64], [r.width as f64, r.height as f64]].into();
        let window = WINDOW * r.width.max(r.height) as f64;
        let guide = Guide {
            kind: GeometryModel::Homography,
            model: &identity,
            threshold_px: window,
            src: &anchors,
            dst: &anchors,
        };
        let found = guided_matches(a, b, &vec![false; r.len()], &vec![false; seen.sparse.len()], &guide, window);
        let to64 = |p: [f32; 2]| [p[0] as f64, p[1] as f64];
        // RANSAC in the rectified pixels, where its threshold is in the network's pixels.
        let rectified_at = |p: [f32; 2]| project(&s, to64(p));
        let src: Vec<Point> = found.iter().map(|m| rectified_at(r.keypoints[m.pair[0] as usize])).collect();
        let dense: &[FineMap] = &reference.features.dense;
        let refine = engine.config().matching().refine.filter(|_| !dense.is_empty());
        let dst: Vec<Point> = found
            .par_iter()
            .map(|m| {
                let q = rectified_at(seen.sparse.keypoints[m.pair[1] as usize]);
                let Some(cfg) = &refine else { return q };
                let p = r.keypoints[m.pair[0] as usize];
                let affine = [s[(0, 0)], 0.0, 0.0, s[(1, 1)]];
                to64(refine_point(dense, p, &seen.dense, [q[0] as f32, q[1] as f32], cfg, Some(affine)))
            })
            .collect();
        let fit = config.ransac().fit(&src, &dst);
        timings.match_ms += now_ms() - t;
        let Some(fit) = fit.filter(|f| f.num_inliers >= MIN_TRACKED_INLIERS) else { return Ok(None) };
        let model = to_frame * fit.model * s;
        let score = crate::features::global::cosine(&r.global, &seen.sparse.global);
        Ok(plausible(&model, r, [frame.width(), frame.height()]).then_some(Seen {
            model,
            inliers: fit.num_inliers,
            mutual_inliers: fit.num_inliers,
            matches: found.len(),
            score,
            same_place: engine.same_place(config.global, score, fit.num_inliers),
        }))
    }

    /// The reference in the whole frame's features, or `None`.
    async fn in_whole(&self, engine: &Ur2kid, whole: &Features, timings: &mut FrameTimings) -> Result<Option<Seen>> {
        let Some(reference) = &self.reference else { return Ok(None) };
        let t = now_ms();
        let seen = match_whole(engine, &reference.features, whole, &self.find_config(engine)).await?;
        timings.match_ms += now_ms() - t;
        Ok(seen)
    }
}

/// Mutual nearest neighbours of the reference and a frame, verified by a homography.
async fn match_whole(engine: &Ur2kid, reference: &Features, whole: &Features, config: &Config) -> Result<Option<Seen>> {
    let r = engine.match_with(reference, whole, config).await?;
    let (w, h) = (whole.sparse.width, whole.sparse.height);
    Ok(r.model
        .map(|m| Matrix3::from_row_slice(&m))
        .filter(|m| r.num_inliers >= MIN_FOUND_INLIERS && plausible(m, &reference.sparse, [w, h]))
        .map(|model| Seen {
            model,
            inliers: r.num_inliers,
            mutual_inliers: r.mutual_inliers,
            matches: r.matches.len(),
            score: r.retrieval_score,
            same_place: r.same_place,
        }))
}

/// Photos of a collection extracted to verify its hits, kept for the next frames (their dense
/// maps make each a few MB): the last [`PhotoCache::KEPT`] asked for, `None` for a photo that
/// could not be had (its record verifies it instead).
#[derive(Default)]
pub struct PhotoCache {
    entries: Vec<(String, Option<Rc<Features>>)>,
}

impl PhotoCache {
    pub const KEPT: usize = 6;

    /// The photo's features if it was kept (`Some(None)`: it could not be had).
    pub fn get(&mut self, id: &str) -> Option<Option<Rc<Features>>> {
        let k = self.entries.iter().position(|(kept, _)| kept == id)?;
        let entry = self.entries.remove(k);
        let features = entry.1.clone();
        self.entries.insert(0, entry);
        Some(features)
    }

    pub fn keep(&mut self, id: &str, features: Option<Rc<Features>>) {
        self.entries.retain(|(kept, _)| kept != id);
        self.entries.insert(0, (id.to_owned(), features));
        self.entries.truncate(Self::KEPT);
    }
}

/// The reference's corners: top-left, top-right, bottom-right, bottom-left, at the pixels' outer edges.
pub fn corners(width: u32, height: u32) -> [Point; 4] {
    let (w, h) = (width as f64 - 0.5, height as f64 - 0.5);
    [[-0.5, -0.5], [w, -0.5], [w, h], [-0.5, h]]
}

/// Whether a homography can be a view of the flat reference: every corner in front of the
/// camera, the outline convex and not vanishingly small.
fn plausible(model: &Matrix3<f64>, reference: &SparseFeatures, frame: [u32; 2]) -> bool {
    let c = corners(reference.width, reference.height);
    if c.iter().any(|p| model[(2, 0)] * p[0] + model[(2, 1)] * p[1] + model[(2, 2)] <= 1e-9) {
        return false;
    }
    let q = c.map(|p| project(model, p));
    let cross = |k: usize| {
        let (a, b, c) = (q[k], q[(k + 1) % 4], q[(k + 2) % 4]);
        (b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0])
    };
    let turns: Vec<f64> = (0..4).map(cross).collect();
    let convex = turns.iter().all(|&t| t > 0.0) || turns.iter().all(|&t| t < 0.0);
    let area = 0.5 * (0..4).map(|k| q[k][0] * q[(k + 1) % 4][1] - q[(k + 1) % 4][0] * q[k][1]).sum::<f64>().abs();
    convex && area >= MIN_AREA * frame[0] as f64 * frame[1] as f64 && q.iter().flatten().all(|v| v.is_finite())
}

fn frame_report(
    state: TrackState,
    seen: Option<&Seen>,
    timings: FrameTimings,
    tracker: &Tracker,
    [frame_width, frame_height]: [u32; 2],
) -> FrameReport {
    let r = tracker.reference.as_ref().map(|r| &r.features.sparse);
    let (homography, corners) = match (seen, r) {
        (Some(s), Some(r)) => (
            Some(std::array::from_fn(|k| s.model[(k / 3, k % 3)])),
            Some(corners(r.width, r.height).map(|p| project(&s.model, p))),
        ),
        _ => (None, None),
    };
    let (inliers, mutual_inliers, matches, score, same_place) =
        seen.map_or((0, 0, 0, 0.0, false), |s| (s.inliers, s.mutual_inliers, s.matches, s.score, s.same_place));
    FrameReport {
        state,
        reference: tracker.reference_id().map(str::to_owned),
        homography,
        corners,
        inliers,
        mutual_inliers,
        matches,
        retrieval_score: score,
        same_place,
        searched: false,
        frame_width,
        frame_height,
        timings,
    }
}
