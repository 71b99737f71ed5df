//! Line charts of the training log as a PNG, with a small bitmap font for titles, legends and
//! axis labels (the figures themselves are in the CSV beside it).

use image::{Rgb, RgbImage};

const W: u32 = 640;
const H: u32 = 300;
const MARGIN: u32 = 40;
const COLOURS: [[u8; 3]; 6] =
    [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189], [90, 90, 90]];

/// 5x7 glyphs, one row per byte (low 5 bits, leftmost pixel the highest bit).
fn glyph(c: char) -> [u8; 7] {
    match c.to_ascii_uppercase() {
        '0' => [14, 17, 19, 21, 25, 17, 14],
        '1' => [4, 12, 4, 4, 4, 4, 14],
        '2' => [14, 17, 1, 2, 4, 8, 31],
        '3' => [31, 2, 4, 2, 1, 17, 14],
        '4' => [2, 6, 10, 18, 31, 2, 2],
        '5' => [31, 16, 30, 1, 1, 17, 14],
        '6' => [6, 8, 16, 30, 17, 17, 14],
        '7' => [31, 1, 2, 4, 8, 8, 8],
        '8' => [14, 17, 17, 14, 17, 17, 14],
        '9' => [14, 17, 17, 15, 1, 2, 12],
        'A' => [14, 17, 17, 31, 17, 17, 17],
        'B' => [30, 17, 17, 30, 17, 17, 30],
        'C' => [14, 17, 16, 16, 16, 17, 14],
        'D' => [28, 18, 17, 17, 17, 18, 28],
        'E' => [31, 16, 16, 30, 16, 16, 31],
        'F' => [31, 16, 16, 30, 16, 16, 16],
        'G' => [14, 17, 16, 23, 17, 17, 15],
        'H' => [17, 17, 17, 31, 17, 17, 17],
        'I' => [14, 4, 4, 4, 4, 4, 14],
        'J' => [7, 2, 2, 2, 2, 18, 12],
        'K' => [17, 18, 20, 24, 20, 18, 17],
        'L' => [16, 16, 16, 16, 16, 16, 31],
        'M' => [17, 27, 21, 21, 17, 17, 17],
        'N' => [17, 17, 25, 21, 19, 17, 17],
        'O' => [14, 17, 17, 17, 17, 17, 14],
        'P' => [30, 17, 17, 30, 16, 16, 16],
        'Q' => [14, 17, 17, 17, 21, 18, 13],
        'R' => [30, 17, 17, 30, 20, 18, 17],
        'S' => [15, 16, 16, 14, 1, 1, 30],
        'T' => [31, 4, 4, 4, 4, 4, 4],
        'U' => [17, 17, 17, 17, 17, 17, 14],
        'V' => [17, 17, 17, 17, 17, 10, 4],
        'W' => [17, 17, 17, 21, 21, 21, 10],
        'X' => [17, 17, 10, 4, 10, 17, 17],
        'Y' => [17, 17, 17, 10, 4, 4, 4],
        'Z' => [31, 1, 2, 4, 8, 16, 31],
        '.' => [0, 0, 0, 0, 0, 12, 12],
        '-' => [0, 0, 0, 14, 0, 0, 0],
        '@' => [14, 17, 1, 13, 21, 21, 14],
        _ => [0; 7],
    }
}

fn text(img: &mut RgbImage, x: u32, y: u32, s: &str, colour: [u8; 3]) {
    for (k, c) in s.chars().enumerate() {
        for (row, bits) in glyph(c).iter().enumerate() {
            for col in 0..5 {
                if bits & (16 >> col) != 0 {
                    let (px, py) = (x + k as u32 * 6 + col, y + row as u32);
                    if px < img.width() && py < img.height() {
                        img.put_pixel(px, py, Rgb(colour));
                    }
                }
            }
        }
    }
}

fn line(img: &mut RgbImage, (x0, y0): (f64, f64), (x1, y1): (f64, f64), colour: [u8; 3]) {
    let steps = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
    for s in 0..=steps {
        let t = s as f64 / steps as f64;
        let (x, y) = (x0 + t * (x1 - x0), y0 + t * (y1 - y0));
        for (dx, dy) in [(0, 0), (1, 0), (0, 1)] {
            let (px, py) = (x as i64 + dx, y as i64 + dy);
            if px >= 0 && py >= 0 && (px as u32) < img.width() && (py as u32) < img.height() {
                img.put_pixel(px as u32, py as u32, Rgb(colour));
            }
        }
    }
}

/// A named line over epochs 0..n.
pub type Series<'a> = (&'a str, Vec<f64>);

/// One panel per `(title, series)`, stacked.
pub fn chart(panels: &[(&str, &[Series])]) -> RgbImage {
    let mut img = RgbImage::from_pixel(W, H * panels.len() as u32, Rgb([255, 255, 255]));
    for (p, (title, series)) in panels.iter().enumerate() {
        let top = p as u32 * H;
        let values: Vec<f64> = series.iter().flat_map(|s| s.1.iter().copied()).filter(|v| v.is_finite()).collect();
        let (lo, hi) = values.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
        let (lo, hi) = if lo.is_finite() && hi > lo { (lo.min(0.0), hi) } else { (0.0, 1.0) };
        let n = series.iter().map(|s| s.1.len()).max().unwrap_or(0).max(2);
        let (x0, x1) = (MARGIN as f64, (W - 180) as f64);
        let (y0, y1) = ((top + H - MARGIN) as f64, (top + MARGIN) as f64);
        let px = |i: usize| x0 + (x1 - x0) * i as f64 / (n - 1) as f64;
        let py = |v: f64| y0 + (y1 - y0) * (v - lo) / (hi - lo);
        let grey = [200, 200, 200];
        line(&mut img, (x0, y0), (x1, y0), grey);
        line(&mut img, (x0, y0), (x0, y1), grey);
        text(&mut img, MARGIN, top + 12, title, [0, 0, 0]);
        text(&mut img, 4, y1 as u32 - 3, &format!("{hi:.3}"), [0, 0, 0]);
        text(&mut img, 4, y0 as u32 - 3, &format!("{lo:.3}"), [0, 0, 0]);
        for i in 0..n {
            text(&mut img, px(i) as u32 - 2, y0 as u32 + 6, &i.to_string(), [0, 0, 0]);
        }
        for (k, (name, ys)) in series.iter().enumerate() {
            let colour = COLOURS[k % COLOURS.len()];
            for (i, w) in ys.windows(2).enumerate() {
                if w[0].is_finite() && w[1].is_finite() {
                    line(&mut img, (px(i), py(w[0])), (px(i + 1), py(w[1])), colour);
                }
            }
            for (i, &y) in ys.iter().enumerate().filter(|(_, y)| y.is_finite()) {
                let (cx, cy) = (px(i), py(y));
                line(&mut img, (cx - 2.0, cy - 1.0), (cx + 2.0, cy - 1.0), colour);
                line(&mut img, (cx - 2.0, cy + 1.0), (cx + 2.0, cy + 1.0), colour);
            }
            let ly = top + MARGIN + 14 * k as u32;
            line(&mut img, ((W - 170) as f64, ly as f64 + 3.0), ((W - 155) as f64, ly as f64 + 3.0), colour);
            text(&mut img, W - 150, ly, name, colour);
        }
    }
    img
}
