//! Held-out photos under known homographies, for validating local descriptors by MMA
//! (never for training, which sees image-level labels only).

use image::{Rgb, RgbImage};
use nalgebra::Matrix3;

use crate::rng::Rng;

/// A homography about the centre of a `w x h` photo: rotation within ±`max_deg`, zoom in
/// [`min_scale`, 1] and a mild perspective tilt.
pub fn random_homography(w: u32, h: u32, rng: &mut Rng, max_deg: f64, min_scale: f64) -> Matrix3<f64> {
    let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
    let mut uniform = |lo: f64, hi: f64| lo + (hi - lo) * rng.unit() as f64;
    let theta = uniform(-max_deg, max_deg).to_radians();
    let s = uniform(min_scale, 1.0);
    let (px, py) = (uniform(-0.25, 0.25) / w as f64, uniform(-0.25, 0.25) / h as f64);
    let to_centre = Matrix3::new(1.0, 0.0, -cx, 0.0, 1.0, -cy, 0.0, 0.0, 1.0);
    let back = Matrix3::new(1.0, 0.0, cx, 0.0, 1.0, cy, 0.0, 0.0, 1.0);
    let (c, sn) = (theta.cos() * s, theta.sin() * s);
    let similarity = Matrix3::new(c, -sn, 0.0, sn, c, 0.0, 0.0, 0.0, 1.0);
    let tilt = Matrix3::new(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, px, py, 1.0);
    back * tilt * similarity * to_centre
}

/// The photo seen through `h` (pixel p of `img` lands at h·p), bilinear, black outside.
pub fn warp(img: &RgbImage, h: &Matrix3<f64>) -> RgbImage {
    let inv = h.try_inverse().unwrap_or_else(Matrix3::identity);
    let (w, hh) = img.dimensions();
    RgbImage::from_fn(w, hh, |x, y| {
        let p = inv * nalgebra::Vector3::new(x as f64, y as f64, 1.0);
        let (sx, sy) = (p[0] / p[2], p[1] / p[2]);
        if !(sx >= 0.0 && sy >= 0.0 && sx <= (w - 1) as f64 && sy <= (hh - 1) as f64) {
            return Rgb([0, 0, 0]);
        }
        let (x0, y0) = (sx.floor() as u32, sy.floor() as u32);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(hh - 1));
        let (fx, fy) = (sx - x0 as f64, sy - y0 as f64);
        let at = |x: u32, y: u32, c: usize| img.get_pixel(x, y)[c] as f64;
        Rgb(std::array::from_fn(|c| {
            let top = at(x0, y0, c) * (1.0 - fx) + at(x1, y0, c) * fx;
            let bottom = at(x0, y1, c) * (1.0 - fx) + at(x1, y1, c) * fx;
            (top * (1.0 - fy) + bottom * fy).round() as u8
        }))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warping_moves_pixels_where_the_homography_says() {
        let img = RgbImage::from_fn(40, 30, |x, y| Rgb([(x * 6) as u8, (y * 8) as u8, 0]));
        let shift = Matrix3::new(1.0, 0.0, 3.0, 0.0, 1.0, 2.0, 0.0, 0.0, 1.0);
        let out = warp(&img, &shift);
        assert_eq!(out.get_pixel(13, 12), img.get_pixel(10, 10));
        assert_eq!(out.get_pixel(0, 0), &Rgb([0, 0, 0]), "nothing maps there");
        let mut rng = Rng(3);
        let h = random_homography(640, 480, &mut rng, 20.0, 0.7);
        let centre = crate::geometry::project(&h, [320.0, 240.0]);
        assert!((centre[0] - 320.0).abs() < 40.0 && (centre[1] - 240.0).abs() < 40.0, "{centre:?}");
    }
}
