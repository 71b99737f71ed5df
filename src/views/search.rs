//! The search over views: the first match, then the schedule (with `thorough`'s coarse pass),
//! each view matched against A, the best kept, the pair aligned by a match that finds it.

use super::*;

/// Sparse features of the views extracted so far in a pass, by a hash of their pixels and
/// input size.
pub(super) type Extracted = Vec<(u64, Features)>;

/// A photo views are made of: its features, and its pixels where they are at hand.
pub(super) struct Photo<'a> {
    pub(super) features: &'a Features,
    pub(super) source: Option<ViewSource<'a>>,
}

/// What the steps of one search over views share: the two photos, the settings, and when the
/// views started (for `viewsBudget`).
pub(super) struct Pass<'p> {
    pub(super) a: &'p Photo<'p>,
    pub(super) b: &'p Photo<'p>,
    pub(super) config: &'p Config,
    pub(super) t0: f64,
}

/// A view's pixels, the map from the photo's pixels to them, and the settings to extract them
/// with.
pub(super) struct Synthesised {
    pub(super) img: RgbImage,
    pub(super) to_view: Affine,
    pub(super) config: Config,
}

/// One view tried: the match (A first, as `match_with` gives it), the view's features, the
/// maps between the photo's pixels and the view's, and whether the view was made of A.
pub(super) struct Tried {
    pub(super) result: MatchResult,
    pub(super) features: Features,
    pub(super) to_view: Affine,
    pub(super) from_view: Affine,
    pub(super) of_a: bool,
}

/// RANSAC's iterations in the coarse pass: a fifth of the default (on sacre_coeur, whose views
/// all fail, 1.1 s of the pass's 4.4 s went to RANSAC).
pub(super) const COARSE_RANSAC_ITERATIONS: usize = 1000;
/// Views of the coarse pass that `thorough` tries again at full size, most inliers first.
pub(super) const FULL_SIZE_VIEWS: usize = 2;

pub(super) fn coarse_size(max_size: u32) -> u32 {
    (max_size / 2).max(COARSE_SIZE).min(max_size)
}

fn confident(r: &MatchResult) -> bool {
    r.num_inliers >= CONFIDENT_INLIERS
}

/// Whether the views started at `t0` have spent `config.views_budget`.
pub(super) fn out_of_time(config: &Config, t0: f64) -> bool {
    config.views_budget > 0.0 && now_ms() - t0 >= config.views_budget * 1e3
}

/// The views still to try, and whether the default schedule grows zoomed turns as they go.
struct Planned {
    views: Vec<View>,
    adaptive: bool,
}

impl Ur2kid {
    pub(super) async fn match_views(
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
        let (first, undo, wanted) = self.first_match(a, b, b_image, config).await?;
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
        let pass = Pass { a: &photo_a, b: &photo_b, config, t0 };
        let mut planned = self.planned_views(&pass, a_image, b_image, &mut best, &mut on_view).await?;
        if undo.is_some() {
            best = self.align(best, as_is, &pass, planned.views.len(), &mut on_view, &adopt).await?;
        }
        if best.aligned && config.views == ViewMode::Auto {
            best.views_ms = now_ms() - t0;
            return done(best);
        }
        if let Some(view) = undo.filter(|_| !best.aligned) {
            // First; `auto` stops after it, the first match being confident already.
            planned.views.retain(|v| *v != view);
            planned.views.insert(0, view);
        }
        best = self.try_views(&pass, planned, as_is, best, &mut on_view, &adopt).await?;
        best.views_ms = now_ms() - t0;
        done(best)
    }

    /// The first match of the photos as they are; the view that would undo a turn or a zoom
    /// it shows; and whether views are wanted after it.
    async fn first_match(
        &self,
        a: &Features,
        b: &Features,
        b_image: &RgbImage,
        config: &Config,
    ) -> Result<(MatchResult, Option<View>, bool)> {
        let mut first = self.match_with(a, b, config).await?;
        let b_size = [b_image.width(), b_image.height()];
        let undo = match config.views {
            ViewMode::Fast => None,
            _ => view_undoing_match(&first, &a.sparse, b_size, config.max_size, None),
        };
        let mut wanted = match config.views {
            ViewMode::Fast => false,
            ViewMode::Auto => !confident(&first) || undo.is_some(),
            ViewMode::Thorough => true,
        };
        // A match judged the same place with a fair share of inliers that guided matching
        // makes confident needs no views in `auto` (sacre_coeur, day and night: 33 inliers,
        // then 127).
        let densifiable = config.densify && first.same_place && first.num_inliers >= ALIGN_MIN_INLIERS;
        if wanted && config.views == ViewMode::Auto && undo.is_none() && densifiable {
            let mut densified = first.clone();
            self.densify((&a.sparse, &a.dense), (&b.sparse, &b.dense), &mut densified, config);
            if confident(&densified) {
                (first, wanted) = (densified, false);
            }
        }
        Ok((first, undo, wanted))
    }

    /// The schedule to try: the one given as it is, or the default one; in `thorough`, with
    /// photos larger than the coarse size, only the best views of a coarse pass over it.
    async fn planned_views(
        &self,
        pass: &Pass<'_>,
        a_image: Option<&RgbImage>,
        b_image: &RgbImage,
        best: &mut ViewMatch,
        on_view: &mut impl FnMut(&ViewProgress) -> Result<()>,
    ) -> Result<Planned> {
        let config = pass.config;
        // A schedule given is tried as it is; the default one grows zoomed turns.
        let views = config.views_schedule.clone().unwrap_or_else(schedule);
        let adaptive = config.views_schedule.is_none();
        let coarse_size = coarse_size(config.max_size);
        // Only a schedule longer than the views taken on at full size has something to screen,
        // and only photos larger than the coarse size would shrink (one alone would change the
        // scale between them).
        let larger = |img: &RgbImage| img.width().max(img.height()).min(config.max_size) > coarse_size;
        let screened = config.views_coarse && views.len() > FULL_SIZE_VIEWS && larger(b_image);
        if config.views != ViewMode::Thorough || !a_image.is_some_and(larger) || !screened {
            return Ok(Planned { views, adaptive });
        }
        // Counting inliers needs no refinement of the matched points, and the views that
        // fail, most of them, spend RANSAC's iterations to the last.
        let coarse = Config {
            max_size: coarse_size,
            refine: false,
            guided: false,
            ransac_iterations: COARSE_RANSAC_ITERATIONS,
            ..config.clone()
        };
        let ranked = self.coarse_pass(pass, &coarse, views, adaptive, best, on_view).await?;
        Ok(Planned { views: ranked.into_iter().take(FULL_SIZE_VIEWS).collect(), adaptive: false })
    }

    /// Each planned view matched against the other photo until the time, the schedule or (in
    /// `auto`) a confident match ends it; a view with more inliers becomes `best`, is aligned,
    /// and the view that undoes what it leaves comes next.
    async fn try_views(
        &self,
        pass: &Pass<'_>,
        Planned { mut views, adaptive }: Planned,
        as_is: usize,
        mut best: ViewMatch,
        on_view: &mut impl FnMut(&ViewProgress) -> Result<()>,
        adopt: &impl Fn(ViewMatch) -> ViewMatch,
    ) -> Result<ViewMatch> {
        let Pass { a: photo_a, b: photo_b, config, t0 } = *pass;
        let (a, b) = (photo_a.features, photo_b.features);
        let b_size = [b.sparse.width, b.sparse.height];
        // Inliers of each turn at zoom 1 (0: B as it is), for the zoomed turns; at every turn
        // when zoom-ins are made of A, at a quarter of an extraction.
        let mut turns = vec![(0.0, best.result.num_inliers)];
        let zoom_in = View::Zoom { factor: 2.0, degrees: 0.0 };
        let of_a = |view: &View| {
            photo_a.source.is_some() && photo_b.source.as_ref().is_some_and(|s| s.better_of_a(view, config.max_size))
        };
        let zoom_ins_of_a = of_a(&zoom_in);
        let mut k = 0;
        while let Some(&view) = views.get(k) {
            k += 1;
            if out_of_time(config, t0) {
                break;
            }
            on_view(&ViewProgress::next(Some(view), false, &best, views.len() - k, t0))?;
            let tried = self.try_view(&view, photo_a, photo_b, of_a(&view), config, None).await?;
            best.views_tried += 1;
            if adaptive {
                grow_zoomed_turns(&mut views, k, &view, tried.result.num_inliers, &mut turns, zoom_ins_of_a);
            }
            if tried.result.num_inliers > best.result.num_inliers {
                best = adopt(carry_back(tried, Some(view), a, b, best)?);
                let planned = views.len() - k;
                best = self.align(best, as_is, pass, planned, on_view, adopt).await?;
                // A confident view can still leave B turned (a photo turned 180° against
                // another keeps 100-170 inliers): unless aligned, the view that undoes the
                // rest comes next.
                let next = view_undoing_match(&best.result, &best.a, b_size, config.max_size, Some(&view))
                    .filter(|v| !best.aligned && !views[..k].contains(v));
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
        Ok(best)
    }

    /// `best` aligned (see [`alignment`]) where it promises enough and time is left, if that
    /// verifies more inliers; else `best` as it is. `planned`: the views still scheduled.
    async fn align(
        &self,
        mut best: ViewMatch,
        as_is: usize,
        pass: &Pass<'_>,
        planned: usize,
        on_view: &mut impl FnMut(&ViewProgress) -> Result<()>,
        adopt: &impl Fn(ViewMatch) -> ViewMatch,
    ) -> Result<ViewMatch> {
        let Pass { a, b, config, t0 } = *pass;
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
        self.match_view(Synthesised { img, to_view, config: config.clone() }, photo, other, of_a, config, None).await
    }

    /// `thorough`'s first pass, as MODS does: the whole schedule with both photos at the
    /// `coarse` size (a quarter of the pixels), each view made of whichever photo is cheaper,
    /// counted in `best.views_tried` (whose match it leaves as it is). Returns the views that
    /// verified clearly more inliers than the two photos as they are at that size, most first.
    async fn coarse_pass(
        &self,
        pass: &Pass<'_>,
        coarse: &Config,
        mut views: Vec<View>,
        adaptive: bool,
        best: &mut ViewMatch,
        on_view: &mut impl FnMut(&ViewProgress) -> Result<()>,
    ) -> Result<Vec<View>> {
        let (full, max_size, t0) = ([pass.a, pass.b], pass.config.max_size, pass.t0);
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
        self.match_view(Synthesised { img, to_view, config: view_config }, photo, other, of_a, config, memo).await
    }

    /// Extracts the features of `view`, a view of `photo`, with its settings (or finds them in
    /// `memo`), and matches them against `other`'s with `config`.
    async fn match_view(
        &self,
        view: Synthesised,
        photo: &Photo<'_>,
        other: &Features,
        of_a: bool,
        config: &Config,
        memo: Option<&mut Extracted>,
    ) -> Result<Tried> {
        let Synthesised { img, to_view, config: view_config } = view;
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
