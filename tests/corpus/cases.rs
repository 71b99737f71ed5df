//! The bad-input corpus: every case is made here from code (no binary is committed), with the
//! outcome every entry point must give. `cargo run --release --example corpus [DIR]` writes
//! the files and `cases.json` for the JavaScript tests; `tests/corpus.rs` runs them natively.

#![allow(dead_code)]

use std::io::Cursor;

use image::codecs::gif::{GifEncoder, Repeat};
use image::{Delay, DynamicImage, Frame, ImageBuffer, ImageFormat, Luma, LumaA, Rgb, RgbImage, Rgba, RgbaImage};
use serde::Serialize;

/// What an entry point must give for a case.
#[derive(Clone, Debug, Serialize)]
#[serde(tag = "outcome", rename_all = "lowercase")]
pub enum Expect {
    /// Features of a photo of this size (after EXIF orientation), with at least `min_keypoints`
    /// and at most `max_keypoints` keypoints.
    Ok { width: u32, height: u32, min_keypoints: usize, max_keypoints: usize },
    /// An error whose message contains this text.
    Error { reason: &'static str },
    /// Either, but an error must say something (damaged bytes may still decode).
    Either,
}

#[derive(Clone, Debug, Serialize)]
pub struct Case {
    /// The file name, which tells the format by its extension.
    pub name: String,
    /// What the case is, for the README's table.
    pub group: &'static str,
    #[serde(flatten)]
    pub expect: Expect,
    #[serde(skip)]
    pub bytes: Vec<u8>,
}

/// Keypoints a textured photo of at least 200x150 gets at the default settings.
const TEXTURED: usize = 50;

fn ok(width: u32, height: u32) -> Expect {
    Expect::Ok {
        width,
        height,
        min_keypoints: if width.min(height) >= 150 { TEXTURED } else { 0 },
        max_keypoints: 2048,
    }
}

fn error(reason: &'static str) -> Expect {
    Expect::Error { reason }
}

/// A deterministic textured photo: smooth value noise, stripes and discs, so the network finds
/// keypoints in it.
pub fn photo(width: u32, height: u32, seed: u64) -> RgbImage {
    let mut rng = Lcg(seed);
    let cell = 24u32;
    let (gw, gh) = (width / cell + 2, height / cell + 2);
    let grid: Vec<[f32; 3]> = (0..gw * gh).map(|_| [rng.unit(), rng.unit(), rng.unit()]).collect();
    let discs: Vec<(f32, f32, f32, [u8; 3])> = (0..(width as u64 * height as u64 / 6000).clamp(4, 4000))
        .map(|_| {
            let c = [rng.byte(), rng.byte(), rng.byte()];
            (rng.unit() * width as f32, rng.unit() * height as f32, 3.0 + rng.unit() * 14.0, c)
        })
        .collect();
    let mut img = RgbImage::from_fn(width, height, |x, y| {
        let (fx, fy) = (x as f32 / cell as f32, y as f32 / cell as f32);
        let (ix, iy) = (fx as u32, fy as u32);
        let (tx, ty) = (fx - ix as f32, fy - iy as f32);
        let at = |dx: u32, dy: u32| grid[((iy + dy) * gw + ix + dx) as usize];
        let mut p = [0u8; 3];
        for (c, v) in p.iter_mut().enumerate() {
            let top = at(0, 0)[c] * (1.0 - tx) + at(1, 0)[c] * tx;
            let bottom = at(0, 1)[c] * (1.0 - tx) + at(1, 1)[c] * tx;
            let stripes = ((x as f32 * 0.21 + y as f32 * 0.13 + c as f32).sin() * 0.5 + 0.5) * 0.25;
            *v = ((top * (1.0 - ty) + bottom * ty) * 190.0 + stripes * 255.0).min(255.0) as u8;
        }
        Rgb(p)
    });
    for (cx, cy, r, colour) in discs {
        let (x0, x1) = ((cx - r).max(0.0) as u32, ((cx + r) as u32 + 1).min(width));
        let (y0, y1) = ((cy - r).max(0.0) as u32, ((cy + r) as u32 + 1).min(height));
        for y in y0..y1 {
            for x in x0..x1 {
                if (x as f32 - cx).powi(2) + (y as f32 - cy).powi(2) <= r * r {
                    img.put_pixel(x, y, Rgb(colour));
                }
            }
        }
    }
    img
}

struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        self.0 >> 33
    }
    fn unit(&mut self) -> f32 {
        (self.next() % 10_000) as f32 / 10_000.0
    }
    fn byte(&mut self) -> u8 {
        self.next() as u8
    }
}

fn encode(img: &DynamicImage, format: ImageFormat) -> Vec<u8> {
    let mut out = Cursor::new(Vec::new());
    img.write_to(&mut out, format).expect("encode");
    out.into_inner()
}

fn jpeg(img: &RgbImage, progressive: bool, exif: Option<u16>) -> Vec<u8> {
    jpeg_of(img.as_raw(), img.width(), img.height(), jpeg_encoder::ColorType::Rgb, progressive, exif)
}

fn jpeg_of(
    data: &[u8],
    width: u32,
    height: u32,
    colour: jpeg_encoder::ColorType,
    progressive: bool,
    orientation: Option<u16>,
) -> Vec<u8> {
    let mut out = Vec::new();
    let mut encoder = jpeg_encoder::Encoder::new(&mut out, 90);
    encoder.set_progressive(progressive);
    if let Some(o) = orientation {
        encoder.add_app_segment(1, exif_orientation(o)).expect("EXIF segment");
    }
    encoder.encode(data, width as u16, height as u16, colour).expect("JPEG");
    out
}

/// An EXIF APP1 payload holding only the orientation tag.
fn exif_orientation(orientation: u16) -> Vec<u8> {
    let mut e = b"Exif\0\0MM\0\x2a\0\0\0\x08\0\x01".to_vec();
    e.extend_from_slice(&[0x01, 0x12, 0x00, 0x03, 0, 0, 0, 1]);
    e.extend_from_slice(&orientation.to_be_bytes());
    e.extend_from_slice(&[0, 0, 0, 0, 0, 0]);
    e
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 != 0 { (crc >> 1) ^ 0xEDB8_8320 } else { crc >> 1 };
        }
    }
    !crc
}

fn png_chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    let start = out.len();
    out.extend_from_slice(kind);
    out.extend_from_slice(data);
    let crc = crc32(&out[start..]);
    out.extend_from_slice(&crc.to_be_bytes());
}

/// A PNG whose header declares `width x height` with a few bytes of pixel data: a decoder
/// that believes the header allocates gigabytes.
fn png_bomb(width: u32, height: u32) -> Vec<u8> {
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&width.to_be_bytes());
    ihdr.extend_from_slice(&height.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    png_chunk(&mut out, b"IHDR", &ihdr);
    png_chunk(&mut out, b"IDAT", &[0x78, 0x9c, 0x63, 0x00, 0x00, 0x00, 0x01, 0x00, 0x01]);
    png_chunk(&mut out, b"IEND", &[]);
    out
}

fn palette_png(img: &RgbImage) -> Vec<u8> {
    let palette: Vec<u8> = (0..=255u8).flat_map(|i| [i, 255 - i, i / 2]).collect();
    let indices: Vec<u8> = img.pixels().map(|p| p[0]).collect();
    let mut out = Vec::new();
    let mut encoder = png::Encoder::new(&mut out, img.width(), img.height());
    encoder.set_color(png::ColorType::Indexed);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.set_palette(palette);
    let mut writer = encoder.write_header().expect("PNG header");
    writer.write_image_data(&indices).expect("PNG data");
    writer.finish().expect("PNG end");
    out
}

fn gif(frames: &[RgbaImage]) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut encoder = GifEncoder::new_with_speed(&mut out, 30);
        if frames.len() > 1 {
            encoder.set_repeat(Repeat::Infinite).expect("GIF repeat");
        }
        for f in frames {
            encoder.encode_frame(Frame::from_parts(f.clone(), 0, 0, Delay::from_numer_denom_ms(100, 1))).expect("GIF");
        }
    }
    out
}

/// `bytes` with its 16-bit big-endian fields at `at` (height, width) set, as in a JPEG SOF.
fn with_sof_size(mut bytes: Vec<u8>, width: u16, height: u16) -> Vec<u8> {
    let sof = bytes.windows(2).position(|w| w[0] == 0xFF && matches!(w[1], 0xC0 | 0xC2)).expect("SOF");
    bytes[sof + 5..sof + 7].copy_from_slice(&height.to_be_bytes());
    bytes[sof + 7..sof + 9].copy_from_slice(&width.to_be_bytes());
    bytes
}

fn flipped(bytes: &[u8], flips: usize, seed: u64) -> Vec<u8> {
    let mut out = bytes.to_vec();
    let mut rng = Lcg(seed);
    for _ in 0..flips {
        let i = rng.next() as usize % out.len();
        out[i] ^= 1 << (rng.next() % 8);
    }
    out
}

/// Every case. Large ones (the 9000x6000 photo, the 64-megapixel PNG) make this take a few
/// seconds.
pub fn cases() -> Vec<Case> {
    let mut cases = Vec::new();
    let mut add = |name: String, group: &'static str, expect: Expect, bytes: Vec<u8>| {
        cases.push(Case { name, group, expect, bytes });
    };
    let (w, h) = (640, 480);
    let base = photo(w, h, 1);
    let dynamic = DynamicImage::ImageRgb8(base.clone());
    let originals: Vec<(&str, Vec<u8>)> = vec![
        ("jpg", jpeg(&base, false, None)),
        ("png", encode(&dynamic, ImageFormat::Png)),
        ("webp", encode(&dynamic, ImageFormat::WebP)),
        ("gif", gif(&[DynamicImage::ImageRgb8(base.clone()).into_rgba8()])),
        ("bmp", encode(&dynamic, ImageFormat::Bmp)),
        ("ppm", encode(&dynamic, ImageFormat::Pnm)),
    ];
    for (ext, bytes) in &originals {
        add(format!("photo.{ext}"), "well-formed photo", ok(w, h), bytes.clone());
    }

    // Truncated: at several cut points, and a JPEG cut short with its end marker put back.
    for (ext, bytes) in &originals {
        for percent in [1, 10, 50, 90, 99] {
            let cut = bytes.len() * percent / 100;
            add(format!("truncated-{percent}pct.{ext}"), "truncated", error(""), bytes[..cut].to_vec());
        }
    }
    let jpg = &originals[0].1;
    let mut cut_with_end = jpg[..jpg.len() / 2].to_vec();
    cut_with_end.extend_from_slice(&[0xFF, 0xD9]);
    add("truncated-end-marker-restored.jpg".into(), "truncated", error("truncated or damaged JPEG"), cut_with_end);

    // Damaged bytes: any outcome but a panic, a hang or a silent empty message.
    for (ext, bytes) in originals.iter().take(4) {
        for (flips, seed) in [(1, 11), (8, 12), (64, 13)] {
            add(format!("flipped-{flips}.{ext}"), "bytes flipped", Expect::Either, flipped(bytes, flips, seed));
        }
    }

    // Not images.
    add("empty.jpg".into(), "not an image", error("empty file"), Vec::new());
    add("text.jpg".into(), "not an image", error("unknown file format"), b"this is not a photo\n".to_vec());
    add("page.png".into(), "not an image", error("unknown file format"), b"<!doctype html><title>x</title>".to_vec());
    add(
        "drawing.svg".into(),
        "unsupported format",
        error("unknown file format"),
        br#"<svg xmlns="http://www.w3.org/2000/svg" width="64" height="64"><rect width="64" height="64"/></svg>"#
            .to_vec(),
    );
    add(
        "scan.tiff".into(),
        "unsupported format",
        error("not supported"),
        b"II*\0\x08\0\0\0\x01\0\x00\x01\x03\0\x01\0\0\0\x40\0\0\0\0\0\0\0".to_vec(),
    );
    let ftyp = |brand: &[u8; 4]| {
        let mut b = vec![0, 0, 0, 24];
        b.extend_from_slice(b"ftyp");
        b.extend_from_slice(brand);
        b.extend_from_slice(&[0, 0, 0, 0]);
        b.extend_from_slice(b"mif1");
        b.extend_from_slice(brand);
        b.extend_from_slice(&[0; 32]);
        b
    };
    add("phone.heic".into(), "unsupported format", error(""), ftyp(b"heic"));
    add("photo.avif".into(), "unsupported format", error(""), ftyp(b"avif"));

    // Decompression bombs: small files that declare huge images.
    add("bomb-20000.png".into(), "decompression bomb", error("at most 16384"), png_bomb(20000, 20000));
    add("bomb-65535.png".into(), "decompression bomb", error("at most 16384"), png_bomb(65535, 65535));
    add("bomb-16000.png".into(), "decompression bomb", error("max-pixels"), png_bomb(16000, 16000));
    let small_jpeg = jpeg(&photo(64, 64, 2), false, None);
    add(
        "bomb-20000.jpg".into(),
        "decompression bomb",
        error("at most 16384"),
        with_sof_size(small_jpeg.clone(), 20000, 20000),
    );
    add("bomb-65535.jpg".into(), "decompression bomb", error("at most 16384"), with_sof_size(small_jpeg, 65535, 65535));
    let mut gif_bomb = gif(&[RgbaImage::from_pixel(1, 1, Rgba([9, 9, 9, 255]))]);
    gif_bomb[6..8].copy_from_slice(&16000u16.to_le_bytes());
    gif_bomb[8..10].copy_from_slice(&16000u16.to_le_bytes());
    add("bomb-16000.gif".into(), "decompression bomb", error("max-pixels"), gif_bomb);
    let mut webp_bomb = encode(&DynamicImage::ImageRgb8(photo(64, 64, 3)), ImageFormat::WebP);
    let vp8l = webp_bomb.windows(4).position(|w| w == b"VP8L").expect("VP8L") + 9;
    let header: u32 = 16383 | (16383 << 14);
    webp_bomb[vp8l..vp8l + 4].copy_from_slice(&header.to_le_bytes());
    add("bomb-16384.webp".into(), "decompression bomb", error("max-pixels"), webp_bomb);
    // Real pixels, as many as the default limit allows, and a few more than it.
    let blank_big = DynamicImage::ImageLuma8(ImageBuffer::from_pixel(8000, 8000, Luma([0u8])));
    add("black-8000x8000.png".into(), "large image", ok_blank(8000, 8000), encode(&blank_big, ImageFormat::Png));
    let over = DynamicImage::ImageLuma8(ImageBuffer::from_pixel(9000, 7200, Luma([0u8])));
    add("black-9000x7200.png".into(), "large image", error("max-pixels"), encode(&over, ImageFormat::Png));
    add("photo-9000x6000.jpg".into(), "large image", ok(9000, 6000), jpeg(&photo(9000, 6000, 4), false, None));

    // Sizes at and below the smallest accepted, and strips.
    for (sw, sh) in [(1, 1), (8, 8), (31, 33), (33, 31), (1, 5000), (5000, 1)] {
        add(format!("tiny-{sw}x{sh}.png"), "tiny image or strip", error("at least 32x32"), small_png(sw, sh));
    }
    add("small-32x32.png".into(), "tiny image or strip", ok(32, 32), small_png(32, 32));
    add("strip-16384x32.png".into(), "tiny image or strip", ok(16384, 32), small_png(16384, 32));
    add("strip-32x5000.png".into(), "tiny image or strip", ok(32, 5000), small_png(32, 5000));
    let grey = DynamicImage::ImageRgb8(RgbImage::from_pixel(w, h, Rgb([128, 128, 128])));
    add("blank.png".into(), "blank image", ok_blank(w, h), encode(&grey, ImageFormat::Png));

    // Colour types and encodings.
    let luma = dynamic.to_luma8();
    let rgba = dynamic.to_rgba8();
    let colour_types: Vec<(&str, DynamicImage, ImageFormat)> = vec![
        ("rgb16.png", DynamicImage::ImageRgb16(dynamic.to_rgb16()), ImageFormat::Png),
        ("grey16.png", DynamicImage::ImageLuma16(dynamic.to_luma16()), ImageFormat::Png),
        ("grey.png", DynamicImage::ImageLuma8(luma.clone()), ImageFormat::Png),
        (
            "grey-alpha.png",
            DynamicImage::ImageLumaA8(ImageBuffer::from_fn(w, h, |x, y| LumaA([luma.get_pixel(x, y)[0], 200]))),
            ImageFormat::Png,
        ),
        ("rgba.png", DynamicImage::ImageRgba8(rgba.clone()), ImageFormat::Png),
        ("rgba.webp", DynamicImage::ImageRgba8(rgba), ImageFormat::WebP),
    ];
    for (name, img, format) in colour_types {
        add(format!("colour-{name}"), "colour type", ok(w, h), encode(&img, format));
    }
    add("colour-palette.png".into(), "colour type", ok(w, h), palette_png(&base));
    add(
        "colour-grey.jpg".into(),
        "colour type",
        ok(w, h),
        jpeg_of(luma.as_raw(), w, h, jpeg_encoder::ColorType::Luma, false, None),
    );
    let cmyk: Vec<u8> = base.pixels().flat_map(|p| [255 - p[0], 255 - p[1], 255 - p[2], 0]).collect();
    add(
        "colour-cmyk.jpg".into(),
        "colour type",
        ok(w, h),
        jpeg_of(&cmyk, w, h, jpeg_encoder::ColorType::Cmyk, false, None),
    );
    add("progressive.jpg".into(), "colour type", ok(w, h), jpeg(&base, true, None));
    let frames: Vec<RgbaImage> = (0..3).map(|i| DynamicImage::ImageRgb8(photo(w, h, 20 + i)).into_rgba8()).collect();
    add("animated.gif".into(), "colour type", ok(w, h), gif(&frames));

    // EXIF orientations: 5 to 8 turn the photo a quarter.
    let portrait = photo(400, 300, 5);
    for o in 1..=8u16 {
        let (ow, oh) = if o >= 5 { (300, 400) } else { (400, 300) };
        add(format!("exif-orientation-{o}.jpg"), "EXIF orientation", ok(ow, oh), jpeg(&portrait, false, Some(o)));
    }
    // Names unique without their extension, so that `extract --out-dir` writes one file each.
    let stem = |n: &str| n.rsplit_once('.').map_or(n.to_string(), |(s, _)| s.to_string());
    let stems: Vec<String> = cases.iter().map(|c| stem(&c.name)).collect();
    for c in &mut cases {
        let s = stem(&c.name);
        if stems.iter().filter(|t| **t == s).count() > 1 {
            let ext = c.name.rsplit_once('.').map_or("", |(_, e)| e).to_string();
            c.name = format!("{s}-{ext}.{ext}");
        }
    }
    cases
}

fn ok_blank(width: u32, height: u32) -> Expect {
    Expect::Ok { width, height, min_keypoints: 0, max_keypoints: 0 }
}

fn small_png(width: u32, height: u32) -> Vec<u8> {
    encode(&DynamicImage::ImageRgb8(photo(width, height, 7)), ImageFormat::Png)
}

/// Writes every case into `dir` with `cases.json`, the list the JavaScript tests read.
pub fn write(dir: &std::path::Path) -> std::io::Result<Vec<Case>> {
    std::fs::create_dir_all(dir)?;
    let cases = cases();
    for c in &cases {
        std::fs::write(dir.join(&c.name), &c.bytes)?;
    }
    std::fs::write(dir.join("cases.json"), serde_json::to_string_pretty(&cases).expect("JSON"))?;
    Ok(cases)
}
