//! Photos under affine maps, for synthesised views.

use ::image::{Rgb, RgbImage, imageops};

use crate::error::{Error, Result};
use crate::geometry::Affine;

/// The photo under `map`, on the smallest canvas that holds all of it (black elsewhere,
/// bilinear samples), and the map from the photo's pixels to the canvas's.
pub fn warp_affine(img: &RgbImage, map: &Affine) -> Result<(RgbImage, Affine)> {
    warp(img, map, [1, 1])
}

/// [`warp_affine`] for maps that shrink the photo (a tilt's compression): each canvas pixel
/// averages bilinear samples spread over the photo's pixels it covers, so that detail finer
/// than the canvas does not alias into it.
pub fn warp_affine_averaged(img: &RgbImage, map: &Affine) -> Result<(RgbImage, Affine)> {
    warp(img, map, footprint(map)?)
}

/// The photo under `map` (its pixels to the canvas's) on a `size` canvas, each canvas pixel
/// averaging what it covers as in [`warp_affine_averaged`]: what falls outside is cut off.
pub fn warp_onto(img: &RgbImage, map: &Affine, size: [u32; 2]) -> Result<RgbImage> {
    sample(img, map, size, footprint(map)?)
}

/// The photo's pixels along each of the canvas's axes under `map`: the samples a canvas pixel
/// averages.
fn footprint(map: &Affine) -> Result<[usize; 2]> {
    let [a, b, _, c, d, _] = map.inverse().ok_or_else(singular)?.0;
    let along = |x: f64, y: f64| ((x.hypot(y) - 1e-9).ceil() as usize).clamp(1, 16);
    Ok([along(a, c), along(b, d)])
}

/// The size of the smallest canvas that holds a `size` photo under `map`.
pub fn canvas_size(size: [u32; 2], map: &Affine) -> [f64; 2] {
    bounds(size, map).1
}

/// Where the photo's outer corners land under `map`: their least x and y, and the canvas size.
fn bounds(size: [u32; 2], map: &Affine) -> ([f64; 2], [f64; 2]) {
    let (w, h) = (size[0] as f64, size[1] as f64);
    let corners = [[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]].map(|p| map.apply(p));
    let range =
        |k: usize| corners.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p[k]), b.max(p[k])));
    let ([x0, x1], [y0, y1]) = (range(0).into(), range(1).into());
    ([x0, y0], [(x1 - x0).round().max(1.0), (y1 - y0).round().max(1.0)])
}

pub(crate) fn singular() -> Error {
    Error::InvalidArgument("a view's map is singular".into())
}

/// The warp with `samples[0] x samples[1]` bilinear samples a canvas pixel, spread evenly over
/// the pixel's square mapped back into the photo.
fn warp(img: &RgbImage, map: &Affine, samples: [usize; 2]) -> Result<(RgbImage, Affine)> {
    let ([min_x, min_y], [cw, ch]) = bounds([img.width(), img.height()], map);
    let to_canvas = map.then(&Affine::translation(-0.5 - min_x, -0.5 - min_y));
    Ok((sample(img, &to_canvas, [cw as u32, ch as u32], samples)?, to_canvas))
}

/// The canvas of `size` under `to_canvas` with `samples` bilinear samples a pixel.
fn sample(img: &RgbImage, to_canvas: &Affine, size: [u32; 2], samples: [usize; 2]) -> Result<RgbImage> {
    let [cw, ch] = size;
    if cw as f64 * ch as f64 > 100e6 {
        return Err(Error::InvalidArgument(format!("a synthesised view of {cw}x{ch} pixels is too large")));
    }
    let (w, h) = (img.width() as f64, img.height() as f64);
    let back = to_canvas.inverse().ok_or_else(singular)?;
    let [nx, ny] = samples;
    let offsets: Vec<[f64; 2]> = (0..ny)
        .flat_map(|j| (0..nx).map(move |i| [(i as f64 + 0.5) / nx as f64 - 0.5, (j as f64 + 0.5) / ny as f64 - 0.5]))
        .collect();
    let inside = |[sx, sy]: [f64; 2]| sx >= -0.5 && sy >= -0.5 && sx <= w - 0.5 && sy <= h - 0.5;
    let mut out = RgbImage::new(cw, ch);
    for (x, y, px) in out.enumerate_pixels_mut() {
        let (x, y) = (x as f64, y as f64);
        let (mut sum, mut n) = ([0.0; 3], 0usize);
        for o in &offsets {
            let s = back.apply([x + o[0], y + o[1]]);
            if inside(s) {
                let v = bilinear(img, s[0], s[1]);
                (0..3).for_each(|c| sum[c] += v[c]);
                n += 1;
            }
        }
        // Black where less than half the pixel's footprint lies in the photo (with one sample:
        // where it lies outside).
        if 2 * n >= offsets.len() {
            *px = Rgb(sum.map(|v| (v / n as f64).round() as u8));
        }
    }
    Ok(out)
}

/// `img` seen through the homography `h` (row-major; it maps a canvas pixel `[x, y, 1]` to the
/// photo's pixel it shows) on a `size` canvas, bilinear samples, black where it falls outside
/// the photo or behind the camera.
pub fn warp_homography(img: &RgbImage, h: &[f64; 9], size: [u32; 2]) -> Result<RgbImage> {
    let [cw, ch] = size;
    if cw as f64 * ch as f64 > 100e6 {
        return Err(Error::InvalidArgument(format!("a warped photo of {cw}x{ch} pixels is too large")));
    }
    let (w, h_img) = (img.width() as f64, img.height() as f64);
    let mut out = RgbImage::new(cw, ch);
    for (x, y, px) in out.enumerate_pixels_mut() {
        let (x, y) = (x as f64, y as f64);
        let z = h[6] * x + h[7] * y + h[8];
        if z <= 1e-12 {
            continue;
        }
        let (sx, sy) = ((h[0] * x + h[1] * y + h[2]) / z, (h[3] * x + h[4] * y + h[5]) / z);
        if sx >= -0.5 && sy >= -0.5 && sx <= w - 0.5 && sy <= h_img - 0.5 {
            *px = Rgb(bilinear(img, sx, sy).map(|v| v.round() as u8));
        }
    }
    Ok(out)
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

pub(crate) fn bilinear(img: &RgbImage, x: f64, y: f64) -> [f64; 3] {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let at = |xi: i64, yi: i64| img.get_pixel(xi.clamp(0, w - 1) as u32, yi.clamp(0, h - 1) as u32);
    let (x0, y0) = (x0 as i64, y0 as i64);
    let (p00, p10, p01, p11) = (at(x0, y0), at(x0 + 1, y0), at(x0, y0 + 1), at(x0 + 1, y0 + 1));
    std::array::from_fn(|c| {
        let top = p00[c] as f64 * (1.0 - fx) + p10[c] as f64 * fx;
        let bottom = p01[c] as f64 * (1.0 - fx) + p11[c] as f64 * fx;
        top * (1.0 - fy) + bottom * fy
    })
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

    #[test]
    fn a_compression_averages_what_it_merges() {
        // Every third column white, compressed 4x along x: each pixel averages four columns
        // (one or two white), where one sample a pixel picks some pixels all black.
        let img = RgbImage::from_fn(64, 8, |x, _| Rgb([if x % 3 == 0 { 255 } else { 0 }; 3]));
        let squeeze = Affine::scale(0.25, 1.0);
        let (out, map) = warp_affine_averaged(&img, &squeeze).unwrap();
        assert_eq!(out.dimensions(), (16, 8));
        assert_eq!([out.width() as f64, out.height() as f64], canvas_size([64, 8], &squeeze));
        assert!(out.pixels().all(|p| (60..=130).contains(&p[0])), "{:?}", out.pixels().collect::<Vec<_>>());
        let (plain, plain_map) = warp_affine(&img, &squeeze).unwrap();
        assert_eq!(map, plain_map);
        assert!(plain.pixels().any(|p| p[0] == 0), "one sample a pixel aliases");
        // A map that does not shrink takes one sample a pixel: the plain warp, exactly.
        let turn = Affine::rotation(30.0);
        assert_eq!(warp_affine_averaged(&photo(), &turn).unwrap().0, warp_affine(&photo(), &turn).unwrap().0);
    }

    #[test]
    fn a_fixed_canvas_cuts_off_what_falls_outside() {
        // The photo enlarged 2x about its pixel (3, 2), which lands on the canvas's (1, 1).
        let img = photo();
        let map = Affine::translation(-3.0, -2.0).then(&Affine::scale(2.0, 2.0)).then(&Affine::translation(1.0, 1.0));
        let out = warp_onto(&img, &map, [5, 3]).unwrap();
        assert_eq!(out.dimensions(), (5, 3));
        assert_eq!(out.get_pixel(1, 1), img.get_pixel(3, 2));
        assert_eq!(out.get_pixel(3, 1), img.get_pixel(4, 2), "two canvas pixels a photo pixel");
        // Halfway between two photo pixels: their mean.
        let mid = out.get_pixel(2, 1);
        assert!(
            (0..3)
                .all(|c| mid[c].abs_diff(((img.get_pixel(3, 2)[c] as u16 + img.get_pixel(4, 2)[c] as u16) / 2) as u8)
                    <= 1)
        );
        // Left of the photo's first column: black.
        let left = warp_onto(&img, &Affine::translation(3.0, 0.0), [7, 4]).unwrap();
        assert_eq!(left.get_pixel(0, 0), &Rgb([0, 0, 0]));
        assert_eq!(left.get_pixel(3, 0), img.get_pixel(0, 0));
        assert!(warp_onto(&img, &Affine::scale(0.0, 1.0), [4, 4]).is_err());
    }
}
