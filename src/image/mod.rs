//! Decoding photos and turning them into network input.

use std::io::Cursor;

use ::image::{DynamicImage, ImageDecoder, ImageReader, Limits, RgbImage, imageops};

use crate::error::{Error, Result};

pub mod warp;

/// Photos smaller than this on a side carry too little for stride-32 features.
pub const MIN_SIDE: u32 = 32;
/// Larger sides are refused before decoding, so a hostile header cannot exhaust memory.
pub const MAX_SIDE: u32 = 16384;
const MAX_DECODE_BYTES: u64 = 1 << 30;

/// Decodes JPEG, PNG, WebP, GIF (first frame), BMP or PNM bytes, applying EXIF orientation.
pub fn decode(bytes: &[u8]) -> Result<RgbImage> {
    let mut reader =
        ImageReader::new(Cursor::new(bytes)).with_guessed_format().map_err(|e| Error::Decode(e.to_string()))?;
    match reader.format() {
        None => return Err(Error::Decode("unknown file format".into())),
        // The JPEG decoder fills a truncated scan with grey instead of failing.
        Some(::image::ImageFormat::Jpeg) if !jpeg_is_complete(bytes) => {
            return Err(Error::Decode("truncated JPEG (no end-of-image marker)".into()));
        }
        Some(_) => {}
    }
    let mut limits = Limits::default();
    limits.max_image_width = Some(MAX_SIDE);
    limits.max_image_height = Some(MAX_SIDE);
    limits.max_alloc = Some(MAX_DECODE_BYTES);
    reader.limits(limits);
    let mut decoder = reader.into_decoder().map_err(decode_error)?;
    let (width, height) = decoder.dimensions();
    check_size(width, height)?;
    let orientation = decoder.orientation().map_err(decode_error)?;
    let mut img = DynamicImage::from_decoder(decoder).map_err(decode_error)?;
    img.apply_orientation(orientation);
    Ok(img.into_rgb8())
}

/// Walks the JPEG marker segments and entropy-coded scans up to the end-of-image marker.
/// Data after it (some phones append a video) is ignored.
fn jpeg_is_complete(bytes: &[u8]) -> bool {
    const EOI: u8 = 0xD9;
    const SOS: u8 = 0xDA;
    let mut i = 2; // after SOI
    while i + 1 < bytes.len() {
        if bytes[i] != 0xFF {
            return false;
        }
        let marker = bytes[i + 1];
        match marker {
            EOI => return true,
            0xFF => i += 1, // fill byte
            0x01 | 0xD0..=0xD7 => i += 2,
            _ => {
                let Some(len) = bytes.get(i + 2..i + 4).map(|b| u16::from_be_bytes([b[0], b[1]]) as usize) else {
                    return false;
                };
                i += 2 + len;
                if marker == SOS {
                    // Entropy-coded data runs to the next marker other than a stuffed 0xFF00 or a restart.
                    while i + 1 < bytes.len() && (bytes[i] != 0xFF || matches!(bytes[i + 1], 0x00 | 0xD0..=0xD7)) {
                        i += 1;
                    }
                }
            }
        }
    }
    false
}

/// Reads and decodes an image file.
pub fn open(path: impl AsRef<std::path::Path>) -> Result<RgbImage> {
    let bytes = std::fs::read(path.as_ref()).map_err(|e| Error::io(path.as_ref(), e))?;
    decode(&bytes)
}

/// Wraps raw RGBA pixels (e.g. a canvas's `ImageData`).
pub fn from_rgba(width: u32, height: u32, rgba: &[u8]) -> Result<RgbImage> {
    check_size(width, height)?;
    if rgba.len() != width as usize * height as usize * 4 {
        return Err(Error::InvalidArgument(format!(
            "{} bytes of RGBA data do not make a {width}x{height} image",
            rgba.len()
        )));
    }
    let rgb = rgba.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect();
    Ok(RgbImage::from_raw(width, height, rgb).expect("length checked above"))
}

fn check_size(width: u32, height: u32) -> Result<()> {
    if width < MIN_SIDE || height < MIN_SIDE {
        return Err(Error::ImageTooSmall { width, height, min: MIN_SIDE });
    }
    if width > MAX_SIDE || height > MAX_SIDE {
        return Err(Error::ImageTooLarge { width, height, max: MAX_SIDE });
    }
    Ok(())
}

fn decode_error(e: ::image::ImageError) -> Error {
    match e {
        ::image::ImageError::Limits(l) => Error::Decode(format!("image too large to decode ({l})")),
        other => Error::Decode(other.to_string()),
    }
}

/// A photo resized for the network: both sides multiples of [`NetInput::ALIGN`], so every
/// stride-2 layer with TensorFlow "same" padding pads alike and feature cells sit at known
/// input positions.
pub struct NetInput {
    /// Normalised CHW planes, ImageNet mean/std.
    pub chw: Vec<f32>,
    pub width: usize,
    pub height: usize,
    /// Original pixels per network pixel, per axis.
    pub scale: [f64; 2],
    pub original: [u32; 2],
}

impl NetInput {
    pub const ALIGN: u32 = 32;
    const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
    const STD: [f32; 3] = [0.229, 0.224, 0.225];

    /// Downscales so the longer side is at most `max_size` (never upscales) and rounds each
    /// side to a multiple of 32.
    pub fn new(img: &RgbImage, max_size: u32) -> Self {
        let (w, h) = img.dimensions();
        let factor = (max_size as f64 / w.max(h) as f64).min(1.0);
        let align = |v: u32| -> u32 {
            let a = Self::ALIGN as f64;
            ((v as f64 * factor / a).round() as u32).max(1) * Self::ALIGN
        };
        let (nw, nh) = (align(w), align(h));
        let resized;
        let src = if (nw, nh) == (w, h) {
            img
        } else {
            resized = imageops::resize(img, nw, nh, imageops::FilterType::Triangle);
            &resized
        };
        let plane = (nw * nh) as usize;
        let mut chw = vec![0f32; 3 * plane];
        for (i, p) in src.pixels().enumerate() {
            for c in 0..3 {
                chw[c * plane + i] = (p[c] as f32 / 255.0 - Self::MEAN[c]) / Self::STD[c];
            }
        }
        Self {
            chw,
            width: nw as usize,
            height: nh as usize,
            scale: [w as f64 / nw as f64, h as f64 / nh as f64],
            original: [w, h],
        }
    }

    /// Network-pixel coordinates to original-pixel coordinates (pixel-centre convention).
    pub fn to_original(&self, x: f64, y: f64) -> [f64; 2] {
        [(x + 0.5) * self.scale[0] - 0.5, (y + 0.5) * self.scale[1] - 0.5]
    }
}
