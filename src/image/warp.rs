//! Photos under affine maps, for synthesised views.

use ::image::{Rgb, RgbImage, imageops};

use crate::error::{Error, Result};
use crate::geometry::Affine;

/// The photo under `map`, on the smallest canvas that holds all of it (black elsewhere,
/// bilinear samples), and the map from the photo's pixels to the canvas's.
pub fn warp_affine(img: &RgbImage, map: &Affine) -> Result<(RgbImage, Affine)> {
    let (w, h) = (img.width() as f64, img.height() as f64);
    let corners = [[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]].map(|p| map.apply(p));
    let (min_x, max_x) =
        corners.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p[0]), b.max(p[0])));
    let (min_y, max_y) =
        corners.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p[1]), b.max(p[1])));
    let (cw, ch) = ((max_x - min_x).round().max(1.0), (max_y - min_y).round().max(1.0));
    if cw * ch > 100e6 {
        return Err(Error::InvalidArgument(format!("a synthesised view of {cw}x{ch} pixels is too large")));
    }
    let to_canvas = map.then(&Affine::translation(-0.5 - min_x, -0.5 - min_y));
    let back = to_canvas.inverse().ok_or_else(|| Error::InvalidArgument("a view's map is singular".into()))?;
    let mut out = RgbImage::new(cw as u32, ch as u32);
    for (x, y, px) in out.enumerate_pixels_mut() {
        let [sx, sy] = back.apply([x as f64, y as f64]);
        if sx >= -0.5 && sy >= -0.5 && sx <= w - 0.5 && sy <= h - 0.5 {
            *px = bilinear(img, sx, sy);
        }
    }
    Ok((out, to_canvas))
}

/// `img` resized to `size`, and the map from its pixels to the result's.
pub fn resize(img: &RgbImage, size: [u32; 2]) -> (RgbImage, Affine) {
    let from = [img.width(), img.height()];
    if from == size {
        return (img.clone(), Affine::IDENTITY);
    }
    // Triangle widens with the shrink factor, so it also filters the aliasing out.
    let filter = if size[0] * size[1] > from[0] * from[1] {
        imageops::FilterType::CatmullRom
    } else {
        imageops::FilterType::Triangle
    };
    (imageops::resize(img, size[0], size[1], filter), Affine::resize(from, size))
}

fn bilinear(img: &RgbImage, x: f64, y: f64) -> Rgb<u8> {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let at = |xi: i64, yi: i64| img.get_pixel(xi.clamp(0, w - 1) as u32, yi.clamp(0, h - 1) as u32);
    let (x0, y0) = (x0 as i64, y0 as i64);
    let (p00, p10, p01, p11) = (at(x0, y0), at(x0 + 1, y0), at(x0, y0 + 1), at(x0 + 1, y0 + 1));
    Rgb(std::array::from_fn(|c| {
        let top = p00[c] as f64 * (1.0 - fx) + p10[c] as f64 * fx;
        let bottom = p01[c] as f64 * (1.0 - fx) + p11[c] as f64 * fx;
        (top * (1.0 - fy) + bottom * fy).round() as u8
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn photo() -> RgbImage {
        RgbImage::from_fn(7, 4, |x, y| Rgb([(x * 30) as u8, (y * 60) as u8, ((x + y) * 10) as u8]))
    }

    #[test]
    fn quarter_turns_move_pixels_exactly() {
        let img = photo();
        for degrees in [90.0, 180.0, 270.0] {
            let (out, map) = warp_affine(&img, &Affine::rotation(degrees)).unwrap();
            let turned = if degrees == 180.0 { (7, 4) } else { (4, 7) };
            assert_eq!(out.dimensions(), turned, "{degrees}");
            for (x, y, px) in img.enumerate_pixels() {
                let [u, v] = map.apply([x as f64, y as f64]);
                assert!((u - u.round()).abs() < 1e-9 && (v - v.round()).abs() < 1e-9);
                assert_eq!(out.get_pixel(u.round() as u32, v.round() as u32), px, "{degrees}: ({x}, {y})");
            }
        }
    }

    #[test]
    fn a_turned_canvas_holds_the_whole_photo_and_maps_back() {
        let img = photo();
        let (out, map) = warp_affine(&img, &Affine::rotation(30.0)).unwrap();
        let back = map.inverse().unwrap();
        for (x, y) in [(0.0, 0.0), (6.0, 3.0), (6.0, 0.0), (0.0, 3.0)] {
            let [u, v] = map.apply([x, y]);
            assert!(u >= -0.5 && v >= -0.5 && u <= out.width() as f64 - 0.5 && v <= out.height() as f64 - 0.5);
            let [bx, by] = back.apply([u, v]);
            assert!((bx - x).abs() < 1e-9 && (by - y).abs() < 1e-9);
        }
        let (small, m) = resize(&img, [14, 8]);
        assert_eq!(small.dimensions(), (14, 8));
        assert_eq!(m.apply([-0.5, -0.5]), [-0.5, -0.5]);
    }
}
