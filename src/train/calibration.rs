//! The same-place verdict: a rule on the global score and the inliers, fitted on pairs of
//! held-out photos and validated across folds; and the calibration of a heads file anew.

use super::*;

/// A held-out pair for the verdict's calibration.
#[derive(Clone, Copy, Debug)]
pub struct VerdictPair {
    pub score: f32,
    pub inliers: usize,
    pub same_place: bool,
    /// The places of its two photos (the same twice for a same-place pair).
    pub places: [usize; 2],
    /// The half of the held-out photos both belong to (each place's photos alternate between
    /// halves); `None` for a pair across halves, which only the final fit uses.
    pub half: Option<usize>,
}

impl VerdictPair {
    pub(super) fn evidence(&self, inlier_weight: f64) -> f64 {
        crate::heads::evidence(inlier_weight, self.score, self.inliers)
    }
}

/// The verdict rule that separates `pairs` best, grid-searched, and two honest figures of its
/// accuracy: each half of the photos judged by the rule fitted on the other half, and each
/// place's pairs judged by the rule fitted on the pairs of the other places only.
pub fn calibrate(pairs: &[VerdictPair]) -> SamePlaceRule {
    let (inlier_weight, threshold) = fit_rule(&pairs.iter().collect::<Vec<_>>());
    // Each fold's pairs judged by the rule fitted on the pairs apart from that fold.
    let cross_validated = |folds: &[usize],
                           in_fold: &dyn Fn(&VerdictPair, usize) -> bool,
                           apart: &dyn Fn(&VerdictPair, usize) -> bool| {
        let mut judged = Vec::new();
        for &fold in folds {
            let (w, t) = fit_rule(&pairs.iter().filter(|p| apart(p, fold)).collect::<Vec<_>>());
            judged.extend(pairs.iter().filter(|p| in_fold(p, fold)).map(|p| (p.evidence(w) >= t, p.same_place)));
        }
        balanced_accuracy(&judged)
    };
    let by_halves = cross_validated(&[0, 1], &|p, h| p.half == Some(h), &|p, h| p.half == Some(1 - h));
    let mut places: Vec<usize> = pairs.iter().flat_map(|p| p.places).collect();
    places.sort();
    places.dedup();
    let by_places = cross_validated(&places, &|p, k| p.places.contains(&k), &|p, k| !p.places.contains(&k));
    SamePlaceRule { inlier_weight, threshold, accuracy: by_halves, accuracy_new_places: Some(by_places) }
}

/// The inlier weight and threshold with the best balanced accuracy on `set`.
pub(super) fn fit_rule(set: &[&VerdictPair]) -> (f64, f64) {
    let mut best = (f64::NEG_INFINITY, 0.0, f64::INFINITY);
    for w in (0..=40).map(|k| k as f64 * 0.01) {
        let mut values: Vec<f64> = set.iter().map(|p| p.evidence(w)).collect();
        values.sort_by(f64::total_cmp);
        values.dedup();
        for pair in values.windows(2) {
            let t = (pair[0] + pair[1]) / 2.0;
            let acc = balanced_accuracy(&set.iter().map(|p| (p.evidence(w) >= t, p.same_place)).collect::<Vec<_>>());
            if acc > best.0 {
                best = (acc, w, t);
            }
        }
    }
    (best.1, best.2)
}

/// Where and how the verdict is calibrated: the collection, where its pairs are written, how
/// many pairs per label and the seed they are drawn with.
pub(super) struct VerdictSettings<'a> {
    pub(super) data: &'a Path,
    pub(super) log_dir: &'a Path,
    pub(super) pairs: usize,
    pub(super) seed: u64,
}

/// Same-place and other-place pairs of the held-out photos matched with the library's default
/// settings and scored by both global heads; the rules fitted to them and a line for the report.
pub(super) fn calibrate_verdicts(
    model: &mut Ur2kid,
    photos: &[Photo],
    val: &[usize],
    settings: &VerdictSettings,
) -> Result<(SamePlaceRule, SamePlaceRule, String)> {
    // Places only: GPS neighbours facing different ways are "the same place" by label alone.
    let places: Vec<usize> =
        val.iter().copied().filter(|&i| matches!(photos[i].label, data::Label::Place(_))).collect();
    let (same, other) = validation_pairs(photos, &places, settings.pairs, settings.seed ^ 0x5a3e);
    let mut needed: Vec<usize> = same.iter().chain(&other).flat_map(|&(i, j)| [i, j]).collect();
    needed.sort();
    needed.dedup();
    let features = calibration_features(model, photos, &needed)?;
    let place_and_half = places_and_halves(photos, &places);
    let t = Instant::now();
    let (mut fpn_pairs, mut gem_pairs) = (Vec::new(), Vec::new());
    let mut csv = String::from("photo_a,photo_b,same_place,fpn_score,gem_score,inliers,matches\n");
    let all: Vec<((usize, usize), bool)> =
        same.iter().map(|&p| (p, true)).chain(other.iter().map(|&p| (p, false))).collect();
    for (k, &((i, j), same_place)) in all.iter().enumerate() {
        let (fi, gi) = &features[&i];
        let (fj, gj) = &features[&j];
        let r = pollster::block_on(model.match_features(fi, fj))?;
        let gem_score = crate::features::global::cosine(gi, gj);
        csv.push_str(&format!(
            "{},{},{},{:.4},{:.4},{},{}\n",
            relative(&photos[i].path, settings.data),
            relative(&photos[j].path, settings.data),
            same_place as u8,
            r.retrieval_score,
            gem_score,
            r.num_inliers,
            r.matches.len()
        ));
        let ((place_i, half_i), (place_j, half_j)) = (place_and_half[&i], place_and_half[&j]);
        let pair = |score: f32| VerdictPair {
            score,
            inliers: r.num_inliers,
            same_place,
            places: [place_i, place_j],
            half: Some(half_i).filter(|&h| h == half_j),
        };
        fpn_pairs.push(pair(r.retrieval_score));
        gem_pairs.push(pair(gem_score));
        progress("calibration pairs", k + 1, all.len(), "", t);
    }
    let path = settings.log_dir.join("verdict-pairs.csv");
    std::fs::write(&path, csv).map_err(|e| Error::io(&path, e))?;
    let (fpn, gem) = (calibrate(&fpn_pairs), calibrate(&gem_pairs));
    let score_alone = |pairs: &[VerdictPair]| {
        calibrate(&pairs.iter().map(|p| VerdictPair { inliers: 0, ..*p }).collect::<Vec<_>>()).accuracy
    };
    let new_places = |rule: &SamePlaceRule| rule.accuracy_new_places.unwrap_or(f64::NAN);
    let report = format!(
        "same-place verdict on {} + {} held-out pairs (balanced accuracy, halves of the photos / places left out): \
         FPN + inliers {:.3} / {:.3} (score alone {:.3}), GeM + inliers {:.3} / {:.3} (score alone {:.3})",
        same.len(),
        other.len(),
        fpn.accuracy,
        new_places(&fpn),
        score_alone(&fpn_pairs),
        gem.accuracy,
        new_places(&gem),
        score_alone(&gem_pairs)
    );
    Ok((fpn, gem, report))
}

/// Each photo's features with the library's default settings (the pyramid's global
/// descriptor), and its GeM descriptor: the verdict will be given with these settings.
fn calibration_features(
    model: &mut Ur2kid,
    photos: &[Photo],
    needed: &[usize],
) -> Result<std::collections::HashMap<usize, (crate::types::Features, Vec<f32>)>> {
    let gem_config = Config { global: GlobalHead::Gem, ..Config::default() };
    model.set_config(Config { global: GlobalHead::Fpn, ..Config::default() })?;
    let t = Instant::now();
    let mut features = std::collections::HashMap::new();
    for (k, &i) in needed.iter().enumerate() {
        let img = crate::image::open(&photos[i].path)?;
        let f = pollster::block_on(model.extract(&img))?;
        let gem = pollster::block_on(model.extract_with(&img, &gem_config))?.sparse.global;
        features.insert(i, (f, gem));
        progress("calibration features", k + 1, needed.len(), "", t);
    }
    Ok(features)
}

/// Each photo's place, and its half: each place's photos alternate between the halves, so
/// both halves hold every place.
fn places_and_halves(photos: &[Photo], places: &[usize]) -> std::collections::HashMap<usize, (usize, usize)> {
    let mut groups: Vec<String> = places.iter().map(|&i| photos[i].group()).collect();
    groups.sort();
    groups.dedup();
    let mut seen = vec![0; groups.len()];
    let mut place_and_half = std::collections::HashMap::new();
    for &i in places {
        let place = groups.binary_search(&photos[i].group()).expect("a held-out place");
        place_and_half.insert(i, (place, seen[place] % 2));
        seen[place] += 1;
    }
    place_and_half
}

/// Training photos a whitening is fitted on, at most (every k-th of the split's training part).
pub const WHITENING_PHOTOS: usize = 600;

/// Fits the whitening of the pyramid's descriptor (`beta`) on training photos (`train`:
/// indices into `photos`, never held-out ones) and puts it in the heads and their config;
/// `false` (the heads left without one) when there are no more photos than dimensions.
pub(super) fn fit_whitening(
    model: &mut Ur2kid,
    (heads, info): (&mut Heads, &mut HeadsInfo),
    (photos, train): (&[Photo], &[usize]),
    beta: f64,
) -> Result<bool> {
    heads.whitening = None;
    info.config.whitening = None;
    model.install_heads((heads.clone(), info.clone()), 0)?;
    let step = train.len().div_ceil(WHITENING_PHOTOS).max(1);
    let config = Config { global: GlobalHead::Fpn, ..model.config().clone() };
    let mut globals = Vec::new();
    for &i in train.iter().step_by(step) {
        let img = crate::image::open_with(&photos[i].path, config.max_pixels)?;
        globals.push(pollster::block_on(model.extract_with(&img, &config))?.sparse.global);
    }
    if globals.len() <= globals.first().map_or(0, Vec::len) {
        return Ok(false);
    }
    let (whitening, fitted) = crate::heads::Whitening::fit(&globals, beta, model.device())?;
    heads.whitening = Some(whitening);
    info.config.whitening = Some(fitted);
    Ok(true)
}

/// `ur2kid calibrate`: the verdict of a heads file fitted again on the photos it held out
/// (its metadata names them), with the report's verdict line replaced; with `whiten`, the
/// global descriptor's whitening fitted anew first (that β, on its training photos). Returns
/// the file's bytes and the report.
pub fn recalibrate(
    file: &[u8],
    (data, log_dir): (&Path, &Path),
    (pairs, whiten): (usize, Option<f64>),
    device: &Device,
    weights: &Path,
) -> Result<(Vec<u8>, String)> {
    let started = Instant::now();
    let device = device.clone().without_autodiff();
    let (mut heads, mut info) = Heads::from_bytes(file, &device)?;
    let v = info.validation.clone();
    if v.places.is_empty() {
        return Err(Error::InvalidArgument("the heads file names no held-out places to calibrate on".into()));
    }
    let backbone = std::fs::read(weights).map_err(|e| Error::io(weights, e))?;
    let mut model = Ur2kid::from_bytes(&backbone, device.clone())?;
    let photos = data::scan(data)?;
    let split = data::split(&photos, &v.places, v.share, v.seed);
    let mut whitened = String::new();
    if let Some(beta) = whiten {
        if !fit_whitening(&mut model, (&mut heads, &mut info), (&photos, &split.train), beta)? {
            return Err(Error::InvalidArgument("too few training photos to fit a whitening".into()));
        }
        whitened = format!(
            "; whitening β = {beta} on {} training photos",
            info.config.whitening.as_ref().map_or(0, |w| w.photos)
        );
    }
    model.install_heads((heads.clone(), info.clone()), 0)?;
    // The seed the heads were trained with draws the same pairs as their training did.
    let settings = VerdictSettings { data, log_dir, pairs, seed: v.seed };
    std::fs::create_dir_all(log_dir).map_err(|e| Error::io(log_dir, e))?;
    let (fpn, gem, report) = calibrate_verdicts(&mut model, &photos, &split.val, &settings)?;
    (info.same_place_fpn, info.same_place_gem) = (Some(fpn), Some(gem));
    let trained = info.training.split("; same-place verdict").next().unwrap_or_default();
    let trained = trained.split("; whitening").next().unwrap_or_default().to_string();
    info.training = format!("{trained}{whitened}; {report} (ur2kid calibrate)");
    let minutes = started.elapsed().as_secs_f64() / 60.0;
    Ok((heads.to_bytes(&info)?, format!("{report}{whitened}\n{minutes:.1} min")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn calibration_finds_the_rule_and_validates_it_across_folds() {
        // Same-place pairs: a high score or many inliers; other places: neither.
        let pair = |score, inliers, same_place, places: [usize; 2], half| VerdictPair {
            score,
            inliers,
            same_place,
            places,
            half,
        };
        let mut pairs = Vec::new();
        for k in 0..20 {
            let (place, half) = (k % 4, Some(k / 4 % 2));
            pairs.push(pair(0.9, 5, true, [place; 2], half));
            pairs.push(pair(0.6, 200, true, [place; 2], half));
            pairs.push(pair(0.6, 3, false, [place, (place + 1) % 4], half));
            pairs.push(pair(0.7, 0, false, [place, (place + 2) % 4], None));
        }
        let rule = calibrate(&pairs);
        assert_eq!(rule.accuracy, 1.0, "{rule:?}");
        assert_eq!(rule.accuracy_new_places, Some(1.0), "{rule:?}");
        assert!(pairs.iter().all(|p| rule.judge(p.score, p.inliers) == p.same_place), "{rule:?}");
        assert!(rule.inlier_weight > 0.0, "the score alone cannot separate these: {rule:?}");
    }

    #[test]
    fn a_place_unlike_the_others_lowers_only_the_new_place_accuracy() {
        // Places 0-2 separate at a score of 0.8; place 3's same-place pairs score 0.75, as
        // its photos look less alike: rules fitted without it misjudge them.
        let mut pairs = Vec::new();
        for k in 0..40 {
            let (place, half) = (k % 4, Some(k / 4 % 2));
            let score = if place == 3 { 0.75 } else { 0.85 };
            pairs.push(VerdictPair { score, inliers: 0, same_place: true, places: [place; 2], half });
            let other = [place, (place + 1) % 3];
            pairs.push(VerdictPair { score: 0.7, inliers: 0, same_place: false, places: other, half });
        }
        let rule = calibrate(&pairs);
        assert_eq!(rule.accuracy, 1.0, "both halves hold place 3: {rule:?}");
        let new_places = rule.accuracy_new_places.expect("places left out");
        assert!(new_places < 1.0, "{rule:?}");
    }
}
