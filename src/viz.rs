//! Side-by-side drawing of two photos with their matches.

use ::image::{Rgb, RgbImage, imageops};

/// The drawing's widest side: a long strip of a photo is drawn smaller, not as a canvas of
/// gigabytes.
pub const MAX_WIDTH: u32 = 4096;

/// Photo A, photo B warped onto it, and the two blended half and half, side by side (`warped`:
/// B in A's frame, black where B does not reach).
pub fn draw_warp(a: &RgbImage, warped: &RgbImage) -> RgbImage {
    let (w, h) = (a.width(), a.height());
    let mut out = RgbImage::new(3 * w, h);
    imageops::replace(&mut out, a, 0, 0);
    imageops::replace(&mut out, warped, w as i64, 0);
    for (x, y, p) in a.enumerate_pixels() {
        let q = warped.get_pixel(x, y);
        let blend = if q.0 == [0, 0, 0] { p.0 } else { [0, 1, 2].map(|c| ((p[c] as u16 + q[c] as u16) / 2) as u8) };
        out.put_pixel(2 * w + x, y, Rgb(blend));
    }
    out
}

/// Both photos scaled to the same height (at most `height`, less when the two would be wider
/// than [`MAX_WIDTH`]), side by side; inliers green, outliers red.
pub fn draw_matches(
    a: &RgbImage,
    b: &RgbImage,
    lines: &[([f32; 2], [f32; 2], bool)],
    height: u32,
    show_outliers: bool,
) -> RgbImage {
    let aspect = a.width() as f64 / a.height() as f64 + b.width() as f64 / b.height() as f64;
    let height = height.min((MAX_WIDTH as f64 / aspect).floor().max(1.0) as u32);
    let sa = height as f32 / a.height() as f32;
    let sb = height as f32 / b.height() as f32;
    let wa = (a.width() as f32 * sa).round().max(1.0) as u32;
    let wb = (b.width() as f32 * sb).round().max(1.0) as u32;
    let mut canvas = RgbImage::new(wa + wb, height);
    imageops::replace(&mut canvas, &imageops::resize(a, wa, height, imageops::FilterType::Triangle), 0, 0);
    imageops::replace(&mut canvas, &imageops::resize(b, wb, height, imageops::FilterType::Triangle), wa as i64, 0);
    // Outliers first so inliers stay visible on top.
    for pass_inliers in [false, true] {
        for &(p, q, inlier) in lines {
            if inlier != pass_inliers || (!inlier && !show_outliers) {
                continue;
            }
            let color = if inlier { Rgb([40, 220, 60]) } else { Rgb([230, 40, 40]) };
            let from = ((p[0] + 0.5) * sa - 0.5, (p[1] + 0.5) * sa - 0.5);
            let to = ((q[0] + 0.5) * sb - 0.5 + wa as f32, (q[1] + 0.5) * sb - 0.5);
            draw_line(&mut canvas, from, to, color);
        }
    }
    canvas
}

fn draw_line(img: &mut RgbImage, from: (f32, f32), to: (f32, f32), color: Rgb<u8>) {
    let steps = (to.0 - from.0).abs().max((to.1 - from.1).abs()).ceil().max(1.0) as usize;
    for k in 0..=steps {
        let t = k as f32 / steps as f32;
        let (x, y) = (from.0 + t * (to.0 - from.0), from.1 + t * (to.1 - from.1));
        let (x, y) = (x.round() as i64, y.round() as i64);
        if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
            img.put_pixel(x as u32, y as u32, color);
        }
    }
}
