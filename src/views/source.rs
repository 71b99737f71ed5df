//! Making a view: the photo turned, zoomed or tilted onto a canvas, and a view's match carried
//! back to the photos' own pixels.

use super::*;

/// Keypoints of a view closer than this to B's border (in B's pixels) are dropped: the black
/// canvas around a turned or tilted photo makes edges that are not in the photo.
pub(super) const BORDER_MARGIN: f64 = 8.0;

/// A photo to synthesise views of: zoom reads the original's detail; turns and tilts start
/// from its copy at the network's size (no more detail reaches the network), made once.
pub struct ViewSource<'a> {
    pub(super) original: &'a RgbImage,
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
pub(super) fn stretch(t: f64, degrees: f64) -> Affine {
    Affine::rotation(-degrees).then(&Affine::scale(t, 1.0)).then(&Affine::rotation(degrees))
}

/// The match of a view that beat `best`, carried back to the photos' own pixels.
pub(super) fn carry_back(
    tried: Tried,
    view: Option<View>,
    a: &Features,
    b: &Features,
    best: ViewMatch,
) -> Result<ViewMatch> {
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
pub(super) fn retain(f: &mut SparseFeatures, keep: impl Fn([f64; 2]) -> bool) {
    let d = f.descriptor_dim;
    let kept: Vec<usize> =
        (0..f.len()).filter(|&i| keep([f.keypoints[i][0] as f64, f.keypoints[i][1] as f64])).collect();
    f.descriptors = kept.iter().flat_map(|&i| f.descriptors[i * d..(i + 1) * d].to_vec()).collect();
    f.keypoints = kept.iter().map(|&i| f.keypoints[i]).collect();
    f.scores = kept.iter().map(|&i| f.scores[i]).collect();
}
