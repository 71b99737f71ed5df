//! A camera's path around a flat photo with a known homography in every frame, for the
//! tracking tests and benchmarks: the photo turns by 90° and back, zooms 2x and back, drifts
//! and tilts, over a background photo; the path returns to its start, so a looped clip has
//! no jump.

use ::image::{Rgb, RgbImage};
use nalgebra::Matrix3;

use crate::geometry::project;

/// Rows at the bottom of each frame that carry its number (16 bits, least first, each a
/// block of `width / 16` pixels: light for 1, dark for 0), so that a frame that came
/// through a camera can be told apart.
pub const CODE_ROWS: u32 = 8;

pub struct Clip {
    pub width: u32,
    pub height: u32,
    pub frames: usize,
    /// The photo's size.
    pub photo: [u32; 2],
    /// The photo shrunk to the largest size it takes in the clip (against aliasing), and the
    /// map from the photo's pixels to its.
    small: (RgbImage, Matrix3<f64>),
    /// The background stretched to the frame.
    background: RgbImage,
}

impl Clip {
    /// A 640x480 clip of `frames` frames around `photo`, over `background`.
    pub fn new(photo: &RgbImage, background: &RgbImage, frames: usize) -> Self {
        let size = [photo.width(), photo.height()];
        let side = size[0].max(size[1]) as f64;
        let small = |v: u32| ((v as f64 * 520.0 / side).round() as u32).max(1);
        let (shrunk, resize) = crate::image::warp::resize(photo, [small(size[0]), small(size[1])]);
        let (background, _) = crate::image::warp::resize(background, [640, 480]);
        Clip {
            width: 640,
            height: 480,
            frames: frames.max(1),
            photo: size,
            small: (shrunk, resize.matrix()),
            background,
        }
    }

    /// Frame `k`'s homography from the photo's pixels to the frame's.
    pub fn homography(&self, k: usize) -> Matrix3<f64> {
        let t = (k % self.frames) as f64 / self.frames as f64;
        let tau = std::f64::consts::TAU;
        let u = 0.5 * (1.0 - (tau * t).cos());
        let [pw, ph] = self.photo.map(|v| v as f64);
        // The photo's longer side from 260 to 520 pixels of the frame.
        let scale = 260.0 * (1.0 + u) / pw.max(ph);
        let angle = (90.0 * u).to_radians();
        let (c, s) = (angle.cos(), angle.sin());
        let tilt = 0.15 * (tau * t).sin() / pw.max(ph);
        let centre =
            [self.width as f64 / 2.0 + 40.0 * (tau * t).sin(), self.height as f64 / 2.0 + 30.0 * (2.0 * tau * t).sin()];
        let to_centre = Matrix3::new(1.0, 0.0, -(pw - 1.0) / 2.0, 0.0, 1.0, -(ph - 1.0) / 2.0, 0.0, 0.0, 1.0);
        let perspective = Matrix3::new(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, tilt, 0.0, 1.0);
        let turn = Matrix3::new(scale * c, -scale * s, 0.0, scale * s, scale * c, 0.0, 0.0, 0.0, 1.0);
        let place = Matrix3::new(1.0, 0.0, centre[0], 0.0, 1.0, centre[1], 0.0, 0.0, 1.0);
        place * turn * perspective * to_centre
    }

    /// Frame `k`: the photo under its homography over the background, each pixel the mean of
    /// four samples, and the frame's number in its bottom rows.
    pub fn frame(&self, k: usize) -> RgbImage {
        let (w, h) = (self.width, self.height);
        let (photo, resize) = &self.small;
        let to_frame = self.homography(k) * resize.try_inverse().expect("a resize inverts");
        let to_photo = to_frame.try_inverse().expect("the clip's homographies invert");
        let mut out = RgbImage::new(w, h);
        for (x, y, px) in out.enumerate_pixels_mut() {
            let mut sum = [0.0f64; 3];
            for (dx, dy) in [(-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)] {
                let p = project(&to_photo, [x as f64 + dx, y as f64 + dy]);
                let inside = p[0] >= -0.5
                    && p[1] >= -0.5
                    && p[0] <= photo.width() as f64 - 0.5
                    && p[1] <= photo.height() as f64 - 0.5;
                let v = match inside {
                    true => crate::image::warp::bilinear(photo, p[0], p[1]),
                    false => self.background.get_pixel(x, y).0.map(f64::from),
                };
                (0..3).for_each(|c| sum[c] += v[c] / 4.0);
            }
            *px = Rgb(sum.map(|v| v.round().clamp(0.0, 255.0) as u8));
        }
        let block = w / 16;
        for y in h - CODE_ROWS..h {
            for x in 0..w {
                let bit = (k >> (x / block).min(15)) & 1;
                out.put_pixel(x, y, Rgb([if bit == 1 { 235 } else { 16 }; 3]));
            }
        }
        out
    }
}

/// The number [`Clip::frame`] wrote into an RGB(A) frame's bottom rows.
pub fn frame_number(pixels: &[u8], width: u32, height: u32, channels: usize) -> usize {
    let y = height - CODE_ROWS / 2;
    let block = width / 16;
    (0..16).fold(0, |n, bit| {
        let x = bit * block + block / 2;
        let at = (y * width + x) as usize * channels;
        let luma = pixels[at..at + 3].iter().map(|&v| v as u32).sum::<u32>() / 3;
        n | (((luma > 128) as usize) << bit)
    })
}
