//! The views tried and in what order: the schedule, the zoomed turns of the best turn, the view
//! that undoes what a match found, and when a match is worth aligning the pair by.

use super::*;

/// Turns and scale changes (B against A) that a confident match leaves as they are: beyond
/// them ImageNet features still match, but less precisely (a photo matched with itself turned
/// 90° keeps 69-170 inliers with its corners 8-13 px off). The scales are where `fast` still
/// solves the zoom curve of `bench/views.rs` (B at half size: all four photos; twice: one).
const UPRIGHT_DEGREES: f64 = 30.0;
const SCALES_KEPT: std::ops::RangeInclusive<f64> = 0.5..=1.5;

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
pub(super) fn view_undoing_match(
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
pub(super) fn inlier_fit(r: &MatchResult, a: &SparseFeatures) -> Option<Affine> {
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
pub(super) fn net_scale_ratio(a: &SparseFeatures, b_size: [u32; 2], max_size: u32) -> f64 {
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

/// After the schedule's last turn, the zoomed turns of the best one (see [`zoomed_turns`])
/// go next; `turns` holds each turn's inliers so far, B as it is first.
pub(super) fn grow_zoomed_turns(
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

/// A view short of confident that still clearly beats the photos as they are is aligned by
/// when it has this many inliers.
pub(super) const ALIGN_MIN_INLIERS: usize = 25;

/// After a view that finds the pair (or a confident match as it is that finds B turned or
/// zoomed): the affine map its inliers fit, from the photo that shows the
/// scene smaller (as the network sees the two) to the other's pixels, and whether that photo
/// is A. Under the map it lands on the other's canvas at the other's scale and turn, with none
/// of the views' steps of 45° and quarter zooms left, and neither photo's detail lost (a view
/// shrinking B 2x for B zoomed 3x: 118-184 inliers, corners 1.4-5.1 px off, on the curves of
/// `bench/views.rs`).
pub(super) fn alignment(best: &ViewMatch, as_is: usize, b_size: [u32; 2], max_size: u32) -> Option<(bool, Affine)> {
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

/// Whether a view's inliers beat those of the photos as they are by more than noise: half as
/// many again, and at least five more.
pub(super) fn clearly_beats(inliers: usize, as_is: usize) -> bool {
    inliers as f64 >= (1.5 * as_is as f64).max(as_is as f64 + 5.0)
}
