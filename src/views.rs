//! Matching under synthesised views (ASIFT, Morel and Yu; MODS, Mishkin et al.): ImageNet
//! features are neither rotation- nor tilt-invariant, so when the first match is not confident
//! photo B is turned, zoomed and tilted, each view is matched against A's features (computed
//! once), and the view with the most verified inliers is kept, its matches and model carried
//! back to the photos' own pixels. A tilt that would stretch B past the network's input is made
//! as A compressed instead (ASIFT compresses too): the same geometry at a fraction of the
//! pixels. One code path for native and wasm.
//!
//! Confident: at least [`CONFIDENT_INLIERS`] inliers (mutual nearest neighbours; for the first
//! match, or after guided matching of a same-place match with [`ALIGN_MIN_INLIERS`]). `auto`
//! tries views only when the first match is not confident and stops at the first view that is, or when it is confident but its
//! inliers say B is turned or zoomed against A. A view that finds the pair is followed by the
//! pair aligned by its match ([`alignment`]), which undoes what the views' coarse steps leave;
//! failing that, by the view that undoes it ([`undoing_view`]). `thorough` tries them all;
//! `viewsBudget` bounds the time either spends on views (checked before each). The same-place
//! verdict follows a view only when the view is confident.

use std::borrow::Cow;
use std::hash::{Hash, Hasher};

use ::image::RgbImage;
use serde::Serialize;

use crate::config::{Config, View, ViewMode};
use crate::error::{Error, Result};
use crate::geometry::{Affine, Linear2, local_affine, model_in_original};
use crate::image::warp::{canvas_size, resize, singular, warp_affine, warp_affine_averaged, warp_onto};
use crate::image::{MIN_SIDE, NetInput};
use crate::pipeline::Ur2kid;
use crate::timing::now_ms;
use crate::types::{Features, MatchResult, SparseFeatures};

/// Inliers above which a match needs no other view: unrelated photos reach 20-30 with the
/// fundamental matrix.
pub const CONFIDENT_INLIERS: usize = 50;
/// Turns and scale changes (B against A) that a confident match leaves as they are: beyond
/// them ImageNet features still match, but less precisely (a photo matched with itself turned
/// 90° keeps 69-170 inliers with its corners 8-13 px off). The scales are where `fast` still
/// solves the zoom curve of `bench/views.rs` (B at half size: all four photos; twice: one).
const UPRIGHT_DEGREES: f64 = 30.0;
const SCALES_KEPT: std::ops::RangeInclusive<f64> = 0.5..=1.5;

/// Keypoints of a view closer than this to B's border (in B's pixels) are dropped: the black
/// canvas around a turned or tilted photo makes edges that are not in the photo.
const BORDER_MARGIN: f64 = 8.0;

/// What a try or a winning match was: `view` (`None`: B as it is), then with `aligned` the
/// pair aligned by its match ([`alignment`]).
pub fn try_name(view: Option<&View>, aligned: bool) -> String {
    let name = view.map_or("the photo as it is".to_string(), View::name);
    if aligned { format!("{name}, then the pair aligned by its match") } else { name }
}

/// The views tried, cheapest and likeliest first: quarter turns, B at half size (a quarter of
/// an extraction: a close-up of what A shows from afar), the other eighth turns, then ASIFT's
/// tilts t = 2 and 4 along directions 45° and 22.5° apart (ASIFT: 72°/t). After the last turn,
/// [`zoomed_turns`] of the best turn so far (B as it is included) go before the tilts.
pub fn schedule() -> Vec<View> {
    let mut views: Vec<View> = [90.0, 180.0, 270.0].map(|degrees| View::Rotate { degrees }).to_vec();
    views.push(View::Zoom { factor: 0.5, degrees: 0.0 });
    views.extend([45.0, 135.0, 225.0, 315.0].map(|degrees| View::Rotate { degrees }));
    views.extend([0.0, 45.0, 90.0, 135.0].map(|degrees| View::Tilt { t: 2.0, degrees }));
    views.extend((0..8).map(|k| View::Tilt { t: 4.0, degrees: 22.5 * k as f64 }));
    views
}

/// The view of B that undoes the turn and scale of `m` (A pixels -> B pixels as the network
/// saw them, the linear part of a match's affine fit), when `current` (the view that gave the
/// match; `None`: B as it is) leaves more of them than a confident match should keep. `None`
/// as well after a tilt, which is no similarity to undo.
pub fn undoing_view(m: Linear2, current: Option<&View>) -> Option<View> {
    let [a, b, c, d] = m;
    // The closest similarity [k cos, k sin; -k sin, k cos]: B is A turned counter-clockwise
    // by `turn` and `scale` times larger.
    let turn = (b - c).atan2(a + d).to_degrees();
    let scale = (a * d - b * c).abs().sqrt();
    if !(turn.is_finite() && scale.is_finite() && scale > 0.0) {
        return None;
    }
    let (view_turn, view_scale) = match current {
        None => (0.0, 1.0),
        Some(View::Rotate { degrees }) => (*degrees, 1.0),
        Some(View::Zoom { factor, degrees }) => (*degrees, *factor),
        Some(View::Tilt { .. }) => return None,
    };
    let left_turn = (turn + view_turn + 180.0).rem_euclid(360.0) - 180.0;
    let left_scale = scale * view_scale;
    let turned = left_turn.abs() > UPRIGHT_DEGREES;
    let rescaled = !SCALES_KEPT.contains(&left_scale);
    let degrees = (-turn).round().rem_euclid(360.0);
    match (turned, rescaled) {
        (_, true) => Some(View::Zoom { factor: ((1.0 / scale).clamp(1.0 / 3.0, 3.0) * 4.0).round() / 4.0, degrees }),
        (true, false) if SCALES_KEPT.contains(&scale) => Some(View::Rotate { degrees }),
        // A turn at the current zoom.
        (true, false) => Some(View::Zoom { factor: view_scale, degrees }),
        (false, false) => None,
    }
}

/// The affine fit to the inliers of `r` (A's keypoints `a` -> B's matched points, in B's own
/// pixels) as a view that undoes it, if the match is confident and leaves B turned or zoomed
/// as the network saw the two (each photo scaled to at most `max_size`) and `current` made it.
fn view_undoing_match(
    r: &MatchResult,
    a: &SparseFeatures,
    b_size: [u32; 2],
    max_size: u32,
    current: Option<&View>,
) -> Option<View> {
    if r.num_inliers < CONFIDENT_INLIERS {
        return None;
    }
    let [a0, b0, _, c0, d0, _] = inlier_fit(r, a)?.0;
    let k = net_scale_ratio(a, b_size, max_size);
    undoing_view([a0, b0, c0, d0].map(|v| v * k), current)
}

/// The affine map that the inliers of `r` fit, from A's keypoints `a` to B's matched points
/// (in B's own pixels).
fn inlier_fit(r: &MatchResult, a: &SparseFeatures) -> Option<Affine> {
    let pairs = r.matches.iter().zip(&r.points1).zip(&r.inliers).filter(|(_, inlier)| **inlier);
    let to64 = |p: [f32; 2]| [p[0] as f64, p[1] as f64];
    let (src, dst): (Vec<_>, Vec<_>) = pairs.map(|((m, q), _)| (to64(a.keypoints[m[0] as usize]), to64(*q))).unzip();
    // A fit to all the inliers: the query point that picks the nearest ones does not matter.
    let [a, b, c, d] = local_affine(&src, &dst, src[0], src.len())?;
    let mean = |pts: &[[f64; 2]], i: usize| pts.iter().map(|p| p[i]).sum::<f64>() / pts.len() as f64;
    let (ms, md) = ([mean(&src, 0), mean(&src, 1)], [mean(&dst, 0), mean(&dst, 1)]);
    Some(Affine([a, b, md[0] - a * ms[0] - b * ms[1], c, d, md[1] - c * ms[0] - d * ms[1]]))
}

/// How much larger the network sees B's pixels than A's (each photo scaled to `max_size`).
fn net_scale_ratio(a: &SparseFeatures, b_size: [u32; 2], max_size: u32) -> f64 {
    NetInput::scale_for(b_size[0], b_size[1], max_size) / NetInput::scale_for(a.width, a.height, max_size)
}

/// Zoom, and zoom with a turn (Oxford's bark and boat: a quarter of the size, and turned),
/// which the turns alone only half undo: zoom in at the best turn and without one, zoom out at
/// the best turn, then zoom in at its neighbours 45° either side; with `every_turn`, then at the
/// other turns too (a turn that fails at zoom 1 tells little: bark 1-4, at 0.4 of the size and
/// turned 120°, is best at 135° by noise, and is found zoomed in at 225° or 270°).
pub fn zoomed_turns(best_turn: f64, every_turn: bool) -> Vec<View> {
    let turn = |d: f64| (best_turn + d).rem_euclid(360.0);
    let zoom = |factor: f64, degrees: f64| View::Zoom { factor, degrees };
    let mut views = vec![zoom(2.0, turn(0.0)), zoom(2.0, 0.0), zoom(0.5, turn(0.0))];
    views.extend([45.0, -45.0].map(|d| zoom(2.0, turn(d))));
    if every_turn {
        views.extend([90.0, -90.0, 135.0, -135.0, 180.0].map(|d| zoom(2.0, turn(d))));
    }
    let mut unique = Vec::with_capacity(views.len());
    views.into_iter().for_each(|v| {
        if !unique.contains(&v) {
            unique.push(v)
        }
    });
    unique
}

/// A photo to synthesise views of: zoom reads the original's detail; turns and tilts start
/// from its copy at the network's size (no more detail reaches the network), made once.
pub struct ViewSource<'a> {
    original: &'a RgbImage,
    base: Cow<'a, RgbImage>,
    to_base: Affine,
}

impl<'a> ViewSource<'a> {
    pub fn new(img: &'a RgbImage, max_size: u32) -> Self {
        let (w, h) = img.dimensions();
        let r = NetInput::scale_for(w, h, max_size);
        let size = [((w as f64 * r).round() as u32).max(1), ((h as f64 * r).round() as u32).max(1)];
        let (base, to_base) = if size == [w, h] {
            (Cow::Borrowed(img), Affine::IDENTITY)
        } else {
            let (small, map) = resize(img, size);
            (Cow::Owned(small), map)
        };
        ViewSource { original: img, base, to_base }
    }

    /// The photo under `view`, the map from its pixels to the view's, and the extraction
    /// settings for the view (zoom and tilts change the network's input size).
    pub fn synthesise(&self, view: &View, config: &Config) -> Result<(RgbImage, Affine, Config)> {
        view.check().map_err(|why| Error::InvalidArgument(format!("view {}: {why}", view.name())))?;
        match *view {
            View::Rotate { degrees } => {
                let (out, turn) = warp_affine(&self.base, &Affine::rotation(degrees))?;
                Ok((out, self.to_base.then(&turn), config.clone()))
            }
            View::Zoom { factor, degrees } => {
                let (size, target) = self.zoomed_size(factor);
                let (zoomed, map) = resize(self.original, size);
                let max_size = (target.round() as u32).clamp(32, 8192);
                let (out, map) = if degrees.rem_euclid(360.0) == 0.0 {
                    (zoomed, map)
                } else {
                    let (out, turn) = warp_affine(&zoomed, &Affine::rotation(degrees))?;
                    (out, map.then(&turn))
                };
                Ok((out, map, Config { max_size, ..config.clone() }))
            }
            View::Tilt { t, degrees } => {
                let (out, map) = warp_affine(&self.base, &stretch(t, degrees))?;
                // A larger input keeps the photo's detail at about the scale it had (at sqrt(t)
                // the cost; up to t for axis-aligned tilts).
                let max_size = ((config.max_size as f64 * t.sqrt()).round() as u32).min(8192);
                Ok((out, self.to_base.then(&map), Config { max_size, ..config.clone() }))
            }
        }
    }

    /// The photo under the inverse of a tilt (compressed `t` times along `degrees`, each pixel
    /// averaging those it merges), for A while B stays as it is: the same geometry between the
    /// two as the tilt of B.
    pub fn squeeze(&self, t: f64, degrees: f64) -> Result<(RgbImage, Affine)> {
        View::Tilt { t, degrees }.check().map_err(|why| Error::InvalidArgument(format!("tilt: {why}")))?;
        let squeeze = stretch(t, degrees).inverse().ok_or_else(singular)?;
        let (out, map) = warp_affine_averaged(&self.base, &squeeze)?;
        Ok((out, self.to_base.then(&map)))
    }

    /// Whether `view` is better made of A, by its inverse: a tilt or a zoom-in that would
    /// stretch this photo past the network's input (`max_size`), which shrinking A undoes at a
    /// fraction of the pixels. A tilt stays as precise (each photo keeps its detail across the
    /// slant). A zoom-in loses the detail that places A's keypoints (corners 3-4 px off on the
    /// tilt curve of `bench/views.rs`) but finds more (bark 1-4 zoomed in at 225°: 39 inliers
    /// of B enlarged, a confident match of A shrunk), and the alignment that follows a match
    /// found so ([`alignment`]) brings both photos' detail back.
    pub fn better_of_a(&self, view: &View, max_size: u32) -> bool {
        match *view {
            View::Rotate { .. } => false,
            View::Zoom { factor, .. } => factor > 1.0 && self.zoomed_size(factor).1 > max_size as f64,
            View::Tilt { t, degrees } => {
                let [w, h] = canvas_size([self.base.width(), self.base.height()], &stretch(t, degrees));
                w.max(h) > max_size as f64
            }
        }
    }

    /// The original's size zoomed by `factor` from the network's size, and its longer side.
    fn zoomed_size(&self, factor: f64) -> ([u32; 2], f64) {
        let (w, h) = self.original.dimensions();
        let longer = w.max(h) as f64;
        let target = (self.base.width().max(self.base.height()) as f64 * factor).clamp(MIN_SIDE as f64, 8192.0);
        let r = target / longer;
        ([((w as f64 * r).round() as u32).max(MIN_SIDE), ((h as f64 * r).round() as u32).max(MIN_SIDE)], target)
    }
}

/// ASIFT's tilt as a map: stretched `t` times along the direction `degrees` from x.
fn stretch(t: f64, degrees: f64) -> Affine {
    Affine::rotation(-degrees).then(&Affine::scale(t, 1.0)).then(&Affine::rotation(degrees))
}

/// A match that may have come from a synthesised view.
#[derive(Clone, Debug)]
pub struct ViewMatch {
    /// Matches, points and model in the photos' own pixels.
    pub result: MatchResult,
    /// A's keypoints that `result.matches` index, in A's own pixels: A's, or the winning view's
    /// where the view was made of A.
    pub a: SparseFeatures,
    /// B's keypoints that `result.matches` index, in B's own pixels (the winning view's where
    /// it was made of B).
    pub b: SparseFeatures,
    /// The view that won (of B, or its inverse of A: the same geometry); `None`: B as it is.
    pub view: Option<View>,
    /// Whether the match is then of one photo warped onto the other by the match of `view`
    /// ([`alignment`]).
    pub aligned: bool,
    pub views_tried: usize,
    pub views_ms: f64,
}

impl ViewMatch {
    /// A match of the photos as they are.
    pub fn as_is(result: MatchResult, a: SparseFeatures, b: SparseFeatures) -> Self {
        ViewMatch { result, a, b, view: None, aligned: false, views_tried: 0, views_ms: 0.0 }
    }
}

/// Where [`Ur2kid::match_pair`] stands as it starts a view.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(rename_all = "camelCase")]
pub struct ViewProgress {
    /// The view about to be tried; with `aligning`, the view whose match aligns the pair
    /// (`None`: B as it is).
    pub view: Option<View>,
    /// The try is one photo warped onto the other by the best match so far ([`alignment`]).
    pub aligning: bool,
    /// Its place in the schedule, from 1.
    pub index: usize,
    /// The schedule's length as it stands (zoomed turns and undoing views may still be added;
    /// `auto` stops at the first confident view).
    pub planned: usize,
    /// Inliers of the best match so far (B as it is included).
    pub best_inliers: usize,
    pub elapsed_ms: f64,
}

impl ViewProgress {
    /// The report for the next try after `best` (its `views_tried`), `remaining` more planned.
    fn next(view: Option<View>, aligning: bool, best: &ViewMatch, remaining: usize, t0: f64) -> Self {
        let index = best.views_tried + 1;
        let (planned, best_inliers, elapsed_ms) = (index + remaining, best.result.num_inliers, now_ms() - t0);
        ViewProgress { view, aligning, index, planned, best_inliers, elapsed_ms }
    }
}

impl Ur2kid {
    /// With `config.densify`, [`Ur2kid::densify`] for a match judged the same place, on the
    /// dense maps of `a` and `b` where it is of the photos as they are (the views keep none).
    pub fn densify_view(&self, vm: &mut ViewMatch, a: &Features, b: &Features, config: &Config) {
        let densified = vm.result.num_inliers != vm.result.mutual_inliers;
        if !config.densify || !vm.result.same_place || densified {
            return;
        }
        let as_is = vm.view.is_none() && !vm.aligned;
        let (da, db): (&[_], &[_]) = if as_is { (&a.dense, &b.dense) } else { (&[], &[]) };
        self.densify((&vm.a, da), (&vm.b, db), &mut vm.result, config);
    }

    /// Matches a pair: the one entry point of the CLI, the JavaScript API and the benchmarks.
    /// With `b_image` (the photo `b` was extracted from with `config`), B is also tried in
    /// synthesised views as `config.views` says ([`schedule`]), `on_view` told before each (an
    /// error from it ends the match with that error); without it (stored features) the pair is
    /// matched as it is, and views other than `fast` are refused. Then guided matching
    /// ([`Self::densify_view`]). A tilt that would stretch B past the network's input is made
    /// of A instead, compressed, when `a_image` (the photo of `a`) is given.
    pub async fn match_pair(
        &self,
        a: &Features,
        a_image: Option<&RgbImage>,
        b: &Features,
        b_image: Option<&RgbImage>,
        config: &Config,
        on_view: impl FnMut(&ViewProgress) -> Result<()>,
    ) -> Result<ViewMatch> {
        match b_image {
            Some(b_image) => self.match_views(a, a_image, b, b_image, config, on_view).await,
            None if config.views != ViewMode::Fast => Err(Error::InvalidArgument(
                "views other than `fast` need photo B as an image: its features cannot be turned or tilted".into(),
            )),
            None => {
                let result = self.match_with(a, b, config).await?;
                let mut vm = ViewMatch::as_is(result, a.sparse.clone(), b.sparse.clone());
                self.densify_view(&mut vm, a, b, config);
                Ok(vm)
            }
        }
    }

    async fn match_views(
        &self,
        a: &Features,
        a_image: Option<&RgbImage>,
        b: &Features,
        b_image: &RgbImage,
        config: &Config,
        mut on_view: impl FnMut(&ViewProgress) -> Result<()>,
    ) -> Result<ViewMatch> {
        let done = |mut vm: ViewMatch| {
            self.densify_view(&mut vm, a, b, config);
            Ok(vm)
        };
        let first = self.match_with(a, b, config).await?;
        let confident = |r: &MatchResult| r.num_inliers >= CONFIDENT_INLIERS;
        let b_size = [b_image.width(), b_image.height()];
        let undoing = |r: &MatchResult, a: &SparseFeatures, view: Option<&View>| {
            view_undoing_match(r, a, b_size, config.max_size, view)
        };
        let undo = match config.views {
            ViewMode::Fast => None,
            _ => undoing(&first, &a.sparse, None),
        };
        let mut wanted = match config.views {
            ViewMode::Fast => false,
            ViewMode::Auto => !confident(&first) || undo.is_some(),
            ViewMode::Thorough => true,
        };
        // A match judged the same place with a fair share of inliers that guided matching
        // makes confident needs no views in `auto` (sacre_coeur, day and night: 33 inliers,
        // then 127).
        let mut first = first;
        let densifiable = config.densify && first.same_place && first.num_inliers >= ALIGN_MIN_INLIERS;
        if wanted && config.views == ViewMode::Auto && undo.is_none() && densifiable {
            let mut densified = first.clone();
            self.densify((&a.sparse, &a.dense), (&b.sparse, &b.dense), &mut densified, config);
            if confident(&densified) {
                (first, wanted) = (densified, false);
            }
        }
        let (score, verdict) = (first.retrieval_score, first.same_place);
        let adopt = |mut vm: ViewMatch| {
            vm.result.retrieval_score = score;
            // The best of many views has more inliers than one try by chance alone: a view
            // changes the verdict only when it is confident.
            vm.result.same_place = match confident(&vm.result) {
                true => self.same_place(config.global, score, vm.result.num_inliers),
                false => verdict,
            };
            vm
        };
        let as_is = first.num_inliers;
        let mut best = ViewMatch::as_is(first, a.sparse.clone(), b.sparse.clone());
        if !wanted {
            return done(best);
        }
        let t0 = now_ms();
        let photo_a = Photo { features: a, source: a_image.map(|img| ViewSource::new(img, config.max_size)) };
        let photo_b = Photo { features: b, source: Some(ViewSource::new(b_image, config.max_size)) };
        // A schedule given is tried as it is; the default one grows zoomed turns.
        let mut views = config.views_schedule.clone().unwrap_or_else(schedule);
        let mut adaptive = config.views_schedule.is_none();
        let coarse_size = coarse_size(config.max_size);
        // Only a schedule longer than the views taken on at full size has something to screen,
        // and only photos larger than the coarse size would shrink (one alone would change the
        // scale between them).
        let larger = |img: &RgbImage| img.width().max(img.height()).min(config.max_size) > coarse_size;
        let screened = config.views_coarse && views.len() > FULL_SIZE_VIEWS && larger(b_image);
        if config.views == ViewMode::Thorough && a_image.is_some_and(larger) && screened {
            // Counting inliers needs no refinement of the matched points, and the views that
            // fail, most of them, spend RANSAC's iterations to the last.
            let coarse = Config {
                max_size: coarse_size,
                refine: false,
                guided: false,
                ransac_iterations: COARSE_RANSAC_ITERATIONS,
                ..config.clone()
            };
            let full = [&photo_a, &photo_b];
            let ranked =
                self.coarse_pass(full, config.max_size, &coarse, views, adaptive, t0, &mut best, &mut on_view).await?;
            views = ranked.into_iter().take(FULL_SIZE_VIEWS).collect();
            adaptive = false;
        }
        if undo.is_some() {
            best = self.align(best, as_is, &photo_a, &photo_b, config, t0, views.len(), &mut on_view, &adopt).await?;
        }
        if best.aligned && config.views == ViewMode::Auto {
            best.views_ms = now_ms() - t0;
            return done(best);
        }
        if let Some(view) = undo.filter(|_| !best.aligned) {
            // First; `auto` stops after it, the first match being confident already.
            views.retain(|v| *v != view);
            views.insert(0, view);
        }
        // Inliers of each turn at zoom 1 (0: B as it is), for the zoomed turns; at every turn
        // when zoom-ins are made of A, at a quarter of an extraction.
        let mut turns = vec![(0.0, best.result.num_inliers)];
        let zoom_in = View::Zoom { factor: 2.0, degrees: 0.0 };
        let zoom_ins_of_a = photo_a.source.is_some()
            && photo_b.source.as_ref().is_some_and(|s| s.better_of_a(&zoom_in, config.max_size));
        let mut k = 0;
        while let Some(&view) = views.get(k) {
            k += 1;
            if out_of_time(config, t0) {
                break;
            }
            on_view(&ViewProgress::next(Some(view), false, &best, views.len() - k, t0))?;
            let of_a = photo_a.source.is_some()
                && photo_b.source.as_ref().is_some_and(|s| s.better_of_a(&view, config.max_size));
            let tried = self.try_view(&view, &photo_a, &photo_b, of_a, config, None).await?;
            best.views_tried += 1;
            if adaptive {
                grow_zoomed_turns(&mut views, k, &view, tried.result.num_inliers, &mut turns, zoom_ins_of_a);
            }
            if tried.result.num_inliers > best.result.num_inliers {
                best = adopt(carry_back(tried, Some(view), a, b, best)?);
                let planned = views.len() - k;
                best = self.align(best, as_is, &photo_a, &photo_b, config, t0, planned, &mut on_view, &adopt).await?;
                // A confident view can still leave B turned (a photo turned 180° against
                // another keeps 100-170 inliers): unless aligned, the view that undoes the
                // rest comes next.
                let next =
                    undoing(&best.result, &best.a, Some(&view)).filter(|v| !best.aligned && !views[..k].contains(v));
                if let Some(next) = next {
                    views.retain(|v| *v != next);
                    views.insert(k, next);
                    continue;
                }
            }
            if config.views == ViewMode::Auto && confident(&best.result) {
                break;
            }
        }
        best.views_ms = now_ms() - t0;
        done(best)
    }

    /// `best` aligned (see [`alignment`]) where it promises enough and time is left, if that
    /// verifies more inliers; else `best` as it is. `planned`: the views still scheduled.
    #[allow(clippy::too_many_arguments)]
    async fn align(
        &self,
        mut best: ViewMatch,
        as_is: usize,
        a: &Photo<'_>,
        b: &Photo<'_>,
        config: &Config,
        t0: f64,
        planned: usize,
        on_view: &mut impl FnMut(&ViewProgress) -> Result<()>,
        adopt: &impl Fn(ViewMatch) -> ViewMatch,
    ) -> Result<ViewMatch> {
        let b_size = [b.features.sparse.width, b.features.sparse.height];
        let align = alignment(&best, as_is, b_size, config.max_size).filter(|_| !out_of_time(config, t0));
        let Some((of_a, to_other)) = align.filter(|(of_a, _)| !of_a || a.source.is_some()) else { return Ok(best) };
        on_view(&ViewProgress::next(best.view, true, &best, planned, t0))?;
        let (photo, other) = if of_a { (a, b) } else { (b, a) };
        let tried = self.try_aligned(&to_other, photo, other.features, of_a, config).await?;
        best.views_tried += 1;
        if tried.result.num_inliers <= best.result.num_inliers {
            return Ok(best);
        }
        let view = best.view;
        let mut aligned = adopt(carry_back(tried, view, a.features, b.features, best)?);
        aligned.aligned = true;
        Ok(aligned)
    }

    /// `photo` (A where `of_a` says so) warped by `to_other` (its pixels to the other photo's)
    /// onto the other's canvas as the network saw it, its features extracted and matched
    /// against the other's.
    async fn try_aligned(
        &self,
        to_other: &Affine,
        photo: &Photo<'_>,
        other: &Features,
        of_a: bool,
        config: &Config,
    ) -> Result<Tried> {
        let source = photo.source.as_ref().ok_or_else(|| Error::InvalidArgument("views need the photo".into()))?;
        let size = [other.sparse.width, other.sparse.height];
        let r = NetInput::scale_for(size[0], size[1], config.max_size);
        let canvas = size.map(|n| ((n as f64 * r).round() as u32).max(1));
        let to_view = to_other.then(&Affine::resize(size, canvas));
        let img = warp_onto(source.original, &to_view, canvas)?;
        self.match_view(img, to_view, config.clone(), photo, other, of_a, config, None).await
    }

    /// `thorough`'s first pass, as MODS does: the whole schedule with both photos at the
    /// `coarse` size (a quarter of the pixels), each view made of whichever photo is cheaper,
    /// counted in `best.views_tried` (whose match it leaves as it is). Returns the views that
    /// verified clearly more inliers than the two photos as they are at that size, most first.
    #[allow(clippy::too_many_arguments)]
    async fn coarse_pass(
        &self,
        full: [&Photo<'_>; 2],
        max_size: u32,
        coarse: &Config,
        mut views: Vec<View>,
        adaptive: bool,
        t0: f64,
        best: &mut ViewMatch,
        on_view: &mut impl FnMut(&ViewProgress) -> Result<()>,
    ) -> Result<Vec<View>> {
        let (Some(a_image), Some(b_image)) = (full[0].source.as_ref(), full[1].source.as_ref()) else {
            return Err(Error::InvalidArgument("views need the photo".into()));
        };
        // Zoom views are as cheap at full size (of the photo that shrinks) and find more there.
        let zoom_config = Config { max_size, ..coarse.clone() };
        let (a_image, b_image) = (a_image.original, b_image.original);
        let a = self.extract_with(a_image, coarse).await?;
        let b = self.extract_with(b_image, coarse).await?;
        let as_is = self.match_with(&a, &b, coarse).await?.num_inliers;
        let photo_a = Photo { features: &a, source: Some(ViewSource::new(a_image, coarse.max_size)) };
        let photo_b = Photo { features: &b, source: Some(ViewSource::new(b_image, coarse.max_size)) };
        let (mut turns, mut counts, mut extracted) = (vec![(0.0, as_is)], Vec::new(), Extracted::new());
        let mut k = 0;
        while let Some(&view) = views.get(k) {
            k += 1;
            if out_of_time(coarse, t0) {
                break;
            }
            on_view(&ViewProgress::next(Some(view), false, best, views.len() - k, t0))?;
            let ([pa, pb], config, baseline) = match view {
                View::Zoom { .. } => (full, &zoom_config, best.result.num_inliers),
                _ => ([&photo_a, &photo_b], coarse, as_is),
            };
            // Turns of A: a turn of A at the coarse size is also the zoom-in at that turn, made
            // of A at half size, when A fills the network's input.
            let of_a = matches!(view, View::Rotate { .. })
                || pb.source.as_ref().is_some_and(|s| s.better_of_a(&view, config.max_size));
            let memo = matches!(view, View::Rotate { .. } | View::Zoom { .. }).then_some(&mut extracted);
            let n = self.try_view(&view, pa, pb, of_a, config, memo).await?.result.num_inliers;
            best.views_tried += 1;
            if adaptive {
                // Both photos are larger than the coarse size here: zoom-ins are made of A.
                grow_zoomed_turns(&mut views, k, &view, n, &mut turns, true);
            }
            counts.push((view, n, baseline));
        }
        counts.retain(|c| clearly_beats(c.1, c.2));
        counts.sort_by_key(|c| std::cmp::Reverse(c.1));
        Ok(counts.into_iter().map(|c| c.0).collect())
    }

    /// Makes `view` of B, or where `of_a` says of A by its inverse, extracts the view's
    /// features with `config` and matches them against the other photo's.
    async fn try_view(
        &self,
        view: &View,
        a: &Photo<'_>,
        b: &Photo<'_>,
        of_a: bool,
        config: &Config,
        memo: Option<&mut Extracted>,
    ) -> Result<Tried> {
        let photo = if of_a { a } else { b };
        let source = photo.source.as_ref().ok_or_else(|| Error::InvalidArgument("views need the photo".into()))?;
        let (img, to_view, view_config) = match (of_a, *view) {
            (true, View::Tilt { t, degrees }) => {
                let (img, map) = source.squeeze(t, degrees)?;
                (img, map, config.clone())
            }
            (true, View::Zoom { factor, degrees }) => {
                source.synthesise(&View::Zoom { factor: 1.0 / factor, degrees: -degrees }, config)?
            }
            (true, View::Rotate { degrees }) => source.synthesise(&View::Rotate { degrees: -degrees }, config)?,
            (false, _) => source.synthesise(view, config)?,
        };
        let other = if of_a { b.features } else { a.features };
        self.match_view(img, to_view, view_config, photo, other, of_a, config, memo).await
    }

    /// Extracts the features of `img`, a view of `photo` (`to_view`: the photo's pixels to the
    /// view's) with `view_config` (or finds them in `memo`), and matches them against `other`'s
    /// with `config`.
    #[allow(clippy::too_many_arguments)]
    async fn match_view(
        &self,
        img: RgbImage,
        to_view: Affine,
        view_config: Config,
        photo: &Photo<'_>,
        other: &Features,
        of_a: bool,
        config: &Config,
        memo: Option<&mut Extracted>,
    ) -> Result<Tried> {
        let from_view = to_view.inverse().ok_or_else(singular)?;
        let key = memo.is_some().then(|| {
            let mut hasher = std::collections::hash_map::DefaultHasher::new();
            (img.dimensions(), img.as_raw(), view_config.max_size).hash(&mut hasher);
            hasher.finish()
        });
        let known = memo.as_ref().and_then(|m| m.iter().find(|e| Some(e.0) == key)).map(|e| e.1.clone());
        let mut features = match known {
            Some(features) => features,
            None => {
                let features = self.extract_with(&img, &view_config).await?;
                // Matched without refinement where a memo is kept: the dense maps are not.
                if let (Some(memo), Some(key)) = (memo, key) {
                    memo.push((key, Features::from(features.sparse.clone())));
                }
                features
            }
        };
        let (w, h) = (photo.features.sparse.width as f64, photo.features.sparse.height as f64);
        retain(&mut features.sparse, |p| {
            let [x, y] = from_view.apply(p);
            x >= BORDER_MARGIN && y >= BORDER_MARGIN && x <= w - 1.0 - BORDER_MARGIN && y <= h - 1.0 - BORDER_MARGIN
        });
        let result = match of_a {
            true => self.match_with(&features, other, config).await?,
            false => self.match_with(other, &features, config).await?,
        };
        Ok(Tried { result, features, to_view, from_view, of_a })
    }
}

/// A view short of confident that still clearly beats the photos as they are is aligned by
/// when it has this many inliers.
const ALIGN_MIN_INLIERS: usize = 25;

/// After a view that finds the pair (or a confident match as it is that finds B turned or
/// zoomed): the affine map its inliers fit, from the photo that shows the
/// scene smaller (as the network sees the two) to the other's pixels, and whether that photo
/// is A. Under the map it lands on the other's canvas at the other's scale and turn, with none
/// of the views' steps of 45° and quarter zooms left, and neither photo's detail lost (a view
/// shrinking B 2x for B zoomed 3x: 118-184 inliers, corners 1.4-5.1 px off, on the curves of
/// `bench/views.rs`).
fn alignment(best: &ViewMatch, as_is: usize, b_size: [u32; 2], max_size: u32) -> Option<(bool, Affine)> {
    let n = best.result.num_inliers;
    let promising = n >= CONFIDENT_INLIERS || (n >= ALIGN_MIN_INLIERS && clearly_beats(n, as_is));
    if best.aligned || !promising {
        return None;
    }
    let to_b = inlier_fit(&best.result, &best.a)?;
    let [a, b, _, c, d, _] = to_b.0;
    match (a * d - b * c).abs().sqrt() * net_scale_ratio(&best.a, b_size, max_size) >= 1.0 {
        true => Some((true, to_b)),
        false => Some((false, to_b.inverse()?)),
    }
}

/// Sparse features of the views extracted so far in a pass, by a hash of their pixels and
/// input size.
type Extracted = Vec<(u64, Features)>;

/// A photo views are made of: its features, and its pixels where they are at hand.
struct Photo<'a> {
    features: &'a Features,
    source: Option<ViewSource<'a>>,
}

/// One view tried: the match (A first, as `match_with` gives it), the view's features, the
/// maps between the photo's pixels and the view's, and whether the view was made of A.
struct Tried {
    result: MatchResult,
    features: Features,
    to_view: Affine,
    from_view: Affine,
    of_a: bool,
}

/// `thorough`'s coarse pass runs at this size (or the network's input, if smaller): half the
/// default input, a quarter of its pixels.
const COARSE_SIZE: u32 = 512;
/// RANSAC's iterations in the coarse pass: a fifth of the default (on sacre_coeur, whose views
/// all fail, 1.1 s of the pass's 4.4 s went to RANSAC).
const COARSE_RANSAC_ITERATIONS: usize = 1000;
/// Views of the coarse pass that `thorough` tries again at full size, most inliers first.
const FULL_SIZE_VIEWS: usize = 2;

fn coarse_size(max_size: u32) -> u32 {
    (max_size / 2).max(COARSE_SIZE).min(max_size)
}

/// After the schedule's last turn, the zoomed turns of the best one (see [`zoomed_turns`])
/// go next; `turns` holds each turn's inliers so far, B as it is first.
fn grow_zoomed_turns(
    views: &mut Vec<View>,
    k: usize,
    view: &View,
    inliers: usize,
    turns: &mut Vec<(f64, usize)>,
    every_turn: bool,
) {
    let View::Rotate { degrees } = *view else { return };
    turns.push((degrees, inliers));
    if views[k..].iter().any(|v| matches!(v, View::Rotate { .. })) {
        return;
    }
    let (turn, n) = turns.iter().copied().max_by_key(|t| t.1).unwrap_or((0.0, 0));
    let best_turn = if clearly_beats(n, turns[0].1) { turn } else { 0.0 };
    let new: Vec<View> = zoomed_turns(best_turn, every_turn).into_iter().filter(|v| !views[..k].contains(v)).collect();
    views.splice(k..k, new);
}

/// Whether the views started at `t0` have spent `config.views_budget`.
fn out_of_time(config: &Config, t0: f64) -> bool {
    config.views_budget > 0.0 && now_ms() - t0 >= config.views_budget * 1e3
}

/// Whether a view's inliers beat those of the photos as they are by more than noise: half as
/// many again, and at least five more.
fn clearly_beats(inliers: usize, as_is: usize) -> bool {
    inliers as f64 >= (1.5 * as_is as f64).max(as_is as f64 + 5.0)
}

/// The match of a view that beat `best`, carried back to the photos' own pixels.
fn carry_back(tried: Tried, view: Option<View>, a: &Features, b: &Features, best: ViewMatch) -> Result<ViewMatch> {
    let Tried { mut result, features, to_view, from_view, of_a } = tried;
    let back = |p: [f32; 2]| {
        let q = from_view.apply([p[0] as f64, p[1] as f64]);
        [q[0] as f32, q[1] as f32]
    };
    let mut sparse = features.sparse;
    sparse.keypoints.iter_mut().for_each(|p| *p = back(*p));
    let original = if of_a { &a.sparse } else { &b.sparse };
    (sparse.width, sparse.height, sparse.global) = (original.width, original.height, original.global.clone());
    let model = result.model.map(|m| nalgebra::Matrix3::from_row_slice(&m));
    let model = match of_a {
        // x_B = H' x_A' and x_Bᵀ F' x_A' = 0 with x_A' = T x_A: both models times T.
        true => model.map(|m| m * to_view.matrix()),
        false => {
            result.points1.iter_mut().for_each(|p| *p = back(*p));
            model.and_then(|m| model_in_original(result.model_kind, &m, &to_view))
        }
    };
    result.model = model.map(|m| std::array::from_fn(|k| m[(k / 3, k % 3)]));
    let (a_kept, b_kept) = match of_a {
        true => (sparse, b.sparse.clone()),
        false => (a.sparse.clone(), sparse),
    };
    Ok(ViewMatch { result, a: a_kept, b: b_kept, view, ..best })
}

/// Keeps the keypoints (with their scores and descriptors) at which `keep` holds.
fn retain(f: &mut SparseFeatures, keep: impl Fn([f64; 2]) -> bool) {
    let d = f.descriptor_dim;
    let kept: Vec<usize> =
        (0..f.len()).filter(|&i| keep([f.keypoints[i][0] as f64, f.keypoints[i][1] as f64])).collect();
    f.descriptors = kept.iter().flat_map(|&i| f.descriptors[i * d..(i + 1) * d].to_vec()).collect();
    f.keypoints = kept.iter().map(|&i| f.keypoints[i]).collect();
    f.scores = kept.iter().map(|&i| f.scores[i]).collect();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_undoing_view_turns_and_zooms_b_back() {
        let linear = |m: Affine| [m.0[0], m.0[1], m.0[3], m.0[4]];
        // B is A turned counter-clockwise by 90°: B is turned back by 270°.
        let quarter = linear(Affine::rotation(90.0));
        assert_eq!(undoing_view(quarter, None), Some(View::Rotate { degrees: 270.0 }));
        assert_eq!(undoing_view(linear(Affine::rotation(-135.0)), None), Some(View::Rotate { degrees: 135.0 }));
        // At 0.6 of A's size only the turn is undone; at a third, turned 40°: zoomed in 3x too.
        let turned = Affine::rotation(40.0).then(&Affine::scale(0.6, 0.6));
        assert_eq!(undoing_view(linear(turned), None), Some(View::Rotate { degrees: 320.0 }));
        let small = Affine::rotation(40.0).then(&Affine::scale(1.0 / 3.0, 1.0 / 3.0));
        let undo = Some(View::Zoom { factor: 3.0, degrees: 320.0 });
        assert_eq!(undoing_view(linear(small), None), undo);
        assert_eq!(undoing_view(linear(Affine::scale(2.0, 2.0)), None), Some(View::Zoom { factor: 0.5, degrees: 0.0 }));
        // Nearly upright and at A's scale: nothing to undo.
        assert_eq!(undoing_view(linear(Affine::rotation(20.0).then(&Affine::scale(1.2, 1.3))), None), None);
        assert_eq!(undoing_view([0.0; 4], None), None);
        // A view that undid most of it leaves nothing; one that turned the wrong way, the rest.
        assert_eq!(undoing_view(quarter, Some(&View::Rotate { degrees: 290.0 })), None);
        assert_eq!(undoing_view(linear(small), undo.as_ref()), None);
        assert_eq!(undoing_view(quarter, Some(&View::Rotate { degrees: 90.0 })), Some(View::Rotate { degrees: 270.0 }));
        assert_eq!(undoing_view(quarter, Some(&View::Tilt { t: 2.0, degrees: 0.0 })), None);
    }

    /// The view undoes the map: B's view under it is A again, up to a shift.
    #[test]
    fn the_undoing_view_composes_to_a_shift() {
        let config = Config::default();
        let img = RgbImage::new(64, 48);
        let source = ViewSource::new(&img, config.max_size);
        let a_to_b = Affine::rotation(-90.0).then(&Affine::scale(0.4, 0.4));
        let view = undoing_view([a_to_b.0[0], a_to_b.0[1], a_to_b.0[3], a_to_b.0[4]], None).unwrap();
        let (_, b_to_view, _) = source.synthesise(&view, &config).unwrap();
        let m = a_to_b.then(&b_to_view).0;
        // The zoom rounds 2.5 to a quarter and keeps the photo's size up to a pixel.
        let k = (m[0] * m[4] - m[1] * m[3]).sqrt();
        assert!(m[1].abs() < 1e-9 && m[3].abs() < 1e-9 && m[0] > 0.0 && (m[0] - m[4]).abs() < 0.05, "{m:?}");
        assert!((k - 1.0).abs() < 0.05, "scale {k}");
    }

    #[test]
    fn views_map_the_photo_where_its_pixels_went() {
        let img = RgbImage::from_fn(96, 64, |x, y| ::image::Rgb([(x * 2) as u8, (y * 3) as u8, 7]));
        let config = Config::default();
        let source = ViewSource::new(&img, config.max_size);
        let synthesise = |view: &View, config: &Config| source.synthesise(view, config);
        for view in schedule().into_iter().chain(zoomed_turns(45.0, true)) {
            let (out, map, view_config) = synthesise(&view, &config).unwrap();
            // The photo's centre lands inside the view, and the map inverts.
            let c = map.apply([47.5, 31.5]);
            assert!(c[0] > 0.0 && c[1] > 0.0 && c[0] < out.width() as f64 && c[1] < out.height() as f64, "{view:?}");
            let back = map.inverse().unwrap().apply(c);
            assert!((back[0] - 47.5).abs() < 1e-9 && (back[1] - 31.5).abs() < 1e-9);
            view_config.validate().unwrap();
        }
        let (zoomed, _, c) = synthesise(&View::Zoom { factor: 2.0, degrees: 0.0 }, &config).unwrap();
        assert_eq!((zoomed.dimensions(), c.max_size), ((192, 128), 192));
        let (tilted, _, _) = synthesise(&View::Tilt { t: 4.0, degrees: 0.0 }, &config).unwrap();
        assert_eq!(tilted.dimensions(), (384, 64));
        let (slanted, map, _) = synthesise(&View::Tilt { t: 2.0, degrees: 90.0 }, &config).unwrap();
        assert_eq!(slanted.dimensions(), (96, 128));
        let d = map.apply([10.0, 20.0]);
        let e = map.apply([10.0, 21.0]);
        assert!((e[1] - d[1] - 2.0).abs() < 1e-9 && (e[0] - d[0]).abs() < 1e-9, "stretched along y only");
        let (turned, _, _) = synthesise(&View::Rotate { degrees: 90.0 }, &config).unwrap();
        assert_eq!(turned.dimensions(), (64, 96));
        assert!(synthesise(&View::Zoom { factor: f64::NAN, degrees: 0.0 }, &config).is_err());
    }

    #[test]
    fn tilts_of_a_full_size_photo_are_made_of_the_other_compressed() {
        let (big, small) = (RgbImage::new(1024, 768), RgbImage::new(200, 150));
        let (big, small) = (ViewSource::new(&big, 1024), ViewSource::new(&small, 1024));
        let tilt = View::Tilt { t: 4.0, degrees: 45.0 };
        assert!(big.better_of_a(&tilt, 1024) && !small.better_of_a(&tilt, 1024));
        for view in [View::Rotate { degrees: 45.0 }, View::Zoom { factor: 0.5, degrees: 0.0 }] {
            assert!(!big.better_of_a(&view, 1024), "{view:?}");
        }
        // Zoom-ins past the input are made of A too.
        let zoom = View::Zoom { factor: 2.0, degrees: 45.0 };
        assert!(big.better_of_a(&zoom, 1024) && !small.better_of_a(&zoom, 1024));
        // A compressed along the diagonal: a quarter of the pixels along it, and the map inverts.
        let a = RgbImage::from_fn(96, 64, |x, y| ::image::Rgb([(x * 2) as u8, (y * 3) as u8, 7]));
        let source = ViewSource::new(&a, 1024);
        let (out, map) = source.squeeze(4.0, 0.0).unwrap();
        assert_eq!(out.dimensions(), (24, 64));
        let p = map.apply([47.5, 31.5]);
        let back = map.inverse().unwrap().apply(p);
        assert!((back[0] - 47.5).abs() < 1e-9 && (back[1] - 31.5).abs() < 1e-9);
        // Composed with the same tilt of B's pixels, the squeeze leaves no slant: a similarity.
        let (_, squeezed) = source.squeeze(4.0, 30.0).unwrap();
        let m = stretch(4.0, 30.0).then(&squeezed).0;
        assert!((m[0] - m[4]).abs() < 1e-9 && (m[1] + m[3]).abs() < 1e-9, "{m:?}");
        assert!(source.squeeze(0.5, 0.0).is_err());
    }
}
