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

use crate::config::{COARSE_SIZE, CONFIDENT_INLIERS, Config, View, ViewMode};
use crate::error::{Error, Result};
use crate::geometry::{Affine, Linear2, local_affine, model_in_original};
use crate::image::warp::{canvas_size, resize, singular, warp_affine, warp_affine_averaged, warp_onto};
use crate::image::{MIN_SIDE, NetInput};
use crate::pipeline::Ur2kid;
use crate::timing::now_ms;
use crate::types::{Features, MatchResult, SparseFeatures};

mod schedule;
mod search;
mod source;

use schedule::*;
pub use schedule::{schedule, undoing_view, zoomed_turns};
use search::*;
pub use source::ViewSource;
use source::*;

/// What a try or a winning match was: `view` (`None`: B as it is), then with `aligned` the
/// pair aligned by its match ([`alignment`]).
pub fn try_name(view: Option<&View>, aligned: bool) -> String {
    let name = view.map_or("the photo as it is".to_string(), View::name);
    if aligned { format!("{name}, then the pair aligned by its match") } else { name }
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
