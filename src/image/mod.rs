//! Decoding photos and turning them into network input.

use std::io::Cursor;

use ::image::metadata::Orientation;
use ::image::{DynamicImage, ImageDecoder, ImageFormat, ImageReader, Limits, RgbImage, imageops};

use crate::error::{Error, Result};

mod jpeg_scan;
pub mod warp;

/// Photos smaller than this on a side carry too little for stride-32 features.
pub const MIN_SIDE: u32 = 32;
/// Larger sides are refused before decoding, so a hostile header cannot exhaust memory.
pub const MAX_SIDE: u32 = 16384;
/// Decoded pixels accepted by default (the `maxPixels` option): 64 megapixels, a 9800x6500
/// photo, about 190 MB as RGB.
pub const DEFAULT_MAX_PIXELS: u64 = 64_000_000;
/// Files larger than this are not read: no photo the pixel limit accepts needs more.
pub const MAX_FILE_BYTES: u64 = 512 << 20;
/// A decoder may allocate this many bytes per accepted pixel (RGBA at 16 bits).
const DECODE_BYTES_PER_PIXEL: u64 = 8;

/// Decodes JPEG, PNG, WebP, GIF (first frame), BMP or PNM bytes, applying EXIF orientation,
/// with the default pixel limit.
pub fn decode(bytes: &[u8]) -> Result<RgbImage> {
    decode_with(bytes, DEFAULT_MAX_PIXELS)
}

/// [`decode`] with a limit on decoded pixels, checked on the header before any pixel is
/// decoded.
pub fn decode_with(bytes: &[u8], max_pixels: u64) -> Result<RgbImage> {
    let (format, width, height) = probe(bytes)?;
    check_size(width, height, max_pixels)?;
    if format == ImageFormat::Jpeg {
        return decode_jpeg(bytes);
    }
    let mut reader = ImageReader::with_format(Cursor::new(bytes), format);
    reader.limits(limits(max_pixels));
    let mut decoder = reader.into_decoder().map_err(decode_error)?;
    let orientation = decoder.orientation().map_err(decode_error)?;
    let mut img = DynamicImage::from_decoder(decoder).map_err(decode_error)?;
    img.apply_orientation(orientation);
    Ok(img.into_rgb8())
}

/// The format and stored size of encoded bytes, from the header alone.
pub fn probe(bytes: &[u8]) -> Result<(ImageFormat, u32, u32)> {
    if bytes.is_empty() {
        return Err(Error::Decode("empty file".into()));
    }
    let mut reader =
        ImageReader::new(Cursor::new(bytes)).with_guessed_format().map_err(|e| Error::Decode(e.to_string()))?;
    let format = reader.format().ok_or_else(|| Error::Decode("unknown file format".into()))?;
    // Read directly: in 32-bit wasm the PNG decoder's buffer size for a huge header overflows
    // into a "memory limit" error that hides the size.
    if format == ImageFormat::Png && bytes.len() >= 24 && &bytes[12..16] == b"IHDR" {
        let side = |at: usize| u32::from_be_bytes(bytes[at..at + 4].try_into().expect("4 bytes"));
        return Ok((format, side(16), side(20)));
    }
    // The header only: sizes are judged by `check_size`, with a message that says which.
    let mut header_limits = Limits::no_limits();
    header_limits.max_alloc = Some(64 << 20);
    reader.limits(header_limits);
    let (width, height) = reader.into_dimensions().map_err(decode_error)?;
    Ok((format, width, height))
}

fn limits(max_pixels: u64) -> Limits {
    let mut limits = Limits::default();
    limits.max_image_width = Some(MAX_SIDE);
    limits.max_image_height = Some(MAX_SIDE);
    limits.max_alloc = Some(max_pixels.min(MAX_SIDE as u64 * MAX_SIDE as u64).saturating_mul(DECODE_BYTES_PER_PIXEL));
    limits
}

/// JPEG through zune-jpeg in strict mode: a scan cut short or corrupted is an error, where
/// the lenient decoder paints the rest grey or flat (`jpeg_scan` finds the scans that a forged
/// end marker closes early). Strict mode also refuses harmless oddities (bytes between
/// headers) that cameras write; those are decoded leniently.
fn decode_jpeg(bytes: &[u8]) -> Result<RgbImage> {
    let decode = |strict: bool| -> std::result::Result<RgbImage, zune_jpeg::errors::DecodeErrors> {
        let options = zune_core::options::DecoderOptions::default()
            .set_strict_mode(strict)
            .set_max_width(MAX_SIDE as usize)
            .set_max_height(MAX_SIDE as usize)
            .jpeg_set_out_colorspace(zune_core::colorspace::ColorSpace::RGB);
        let mut decoder = zune_jpeg::JpegDecoder::new_with_options(zune_core::bytestream::ZCursor::new(bytes), options);
        let pixels = decoder.decode()?;
        let (w, h) = decoder.dimensions().expect("headers decoded");
        let orientation =
            decoder.exif().and_then(|e| Orientation::from_exif_chunk(e)).unwrap_or(Orientation::NoTransforms);
        let rgb = RgbImage::from_raw(w as u32, h as u32, pixels)
            .ok_or(zune_jpeg::errors::DecodeErrors::FormatStatic("decoded size does not match the header"))?;
        let mut img = DynamicImage::ImageRgb8(rgb);
        img.apply_orientation(orientation);
        Ok(img.into_rgb8())
    };
    use zune_jpeg::errors::DecodeErrors as E;
    // Baseline JPEG (nearly every camera's): the scans are walked; a whole file that strict
    // mode refuses anyway (bytes appended after the end) is decoded leniently.
    let whole = jpeg_scan::scans_are_complete(bytes);
    if whole == Some(false) {
        return Err(Error::Decode("truncated or damaged JPEG: a scan ends before its last block".into()));
    }
    match decode(true) {
        Ok(img) => Ok(img),
        Err(e @ (E::FormatStatic(_) | E::ExhaustedData | E::HuffmanDecode(_) | E::MCUError(_)))
            if whole.is_none() && !e.to_string().contains("[strict-mode]") =>
        {
            Err(Error::Decode(format!("truncated or damaged JPEG: {e}")))
        }
        Err(_) => decode(false).map_err(|e| Error::Decode(format!("JPEG: {e}"))),
    }
}

/// Reads a file of at most `max_bytes`, refusing what is not a regular file (a pipe, a
/// device) before opening it, so that neither can hang or exhaust memory.
pub fn read_file(path: &std::path::Path, max_bytes: u64) -> Result<Vec<u8>> {
    use std::io::Read;
    let fail = |message: String| Error::io(path, std::io::Error::other(message));
    let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if !meta.is_file() {
        return Err(fail(if meta.is_dir() { "is a folder".into() } else { "not a regular file".into() }));
    }
    let too_big = |len: u64| fail(format!("{:.0} MB; at most {} MB are read", len as f64 / 1e6, max_bytes >> 20));
    if meta.len() > max_bytes {
        return Err(too_big(meta.len()));
    }
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    file.take(max_bytes + 1).read_to_end(&mut bytes).map_err(|e| Error::io(path, e))?;
    if bytes.len() as u64 > max_bytes {
        return Err(too_big(bytes.len() as u64));
    }
    Ok(bytes)
}

/// Reads and decodes an image file with the default pixel limit.
pub fn open(path: impl AsRef<std::path::Path>) -> Result<RgbImage> {
    open_with(path, DEFAULT_MAX_PIXELS)
}

/// Reads and decodes an image file; a decoding error names the file.
pub fn open_with(path: impl AsRef<std::path::Path>, max_pixels: u64) -> Result<RgbImage> {
    let path = path.as_ref();
    let bytes = read_file(path, MAX_FILE_BYTES)?;
    decode_with(&bytes, max_pixels).map_err(|e| e.in_file(path))
}

/// Wraps raw RGBA pixels (e.g. a canvas's `ImageData`).
pub fn from_rgba(width: u32, height: u32, rgba: &[u8], max_pixels: u64) -> Result<RgbImage> {
    check_size(width, height, max_pixels)?;
    if rgba.len() != width as usize * height as usize * 4 {
        return Err(Error::InvalidArgument(format!(
            "{} bytes of RGBA data do not make a {width}x{height} image",
            rgba.len()
        )));
    }
    let rgb = rgba.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect();
    Ok(RgbImage::from_raw(width, height, rgb).expect("length checked above"))
}

/// Refuses sizes the network cannot use or the pixel limit does not allow.
pub fn check_size(width: u32, height: u32, max_pixels: u64) -> Result<()> {
    if width < MIN_SIDE || height < MIN_SIDE {
        return Err(Error::ImageTooSmall { width, height, min: MIN_SIDE });
    }
    if width > MAX_SIDE || height > MAX_SIDE {
        return Err(Error::ImageTooLarge { width, height, max: MAX_SIDE });
    }
    if width as u64 * height as u64 > max_pixels {
        return Err(Error::TooManyPixels { width, height, max_pixels });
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
    pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
    pub const STD: [f32; 3] = [0.229, 0.224, 0.225];

    /// How much a `w` x `h` photo is scaled for the network: its longer side to at most
    /// `max_size`, never up (before each side is rounded to a multiple of 32).
    pub fn scale_for(w: u32, h: u32, max_size: u32) -> f64 {
        (max_size as f64 / w.max(h).max(1) as f64).min(1.0)
    }

    /// Downscales so the longer side is at most `max_size` (never upscales) and rounds each
    /// side to a multiple of 32.
    pub fn new(img: &RgbImage, max_size: u32) -> Self {
        let (w, h) = img.dimensions();
        let factor = Self::scale_for(w, h, max_size);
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

/// Grey-level spread of the network input over squares, from integral images: detection
/// keeps no keypoint where the photo is flat (a blank image, a border of padding), whose
/// responses would otherwise come from the network's zero padding alone.
pub struct Contrast {
    sum: Vec<f64>,
    squares: Vec<f64>,
    width: usize,
    height: usize,
}

impl Contrast {
    /// Below this standard deviation, in grey levels of 0..=255, a square is flat.
    pub const FLAT: f64 = 0.5;

    pub fn new(input: &NetInput) -> Self {
        let (w, h) = (input.width, input.height);
        let plane = w * h;
        let (mut sum, mut squares) = (vec![0f64; (w + 1) * (h + 1)], vec![0f64; (w + 1) * (h + 1)]);
        for y in 0..h {
            let (mut row, mut row_sq) = (0f64, 0f64);
            for x in 0..w {
                let i = y * w + x;
                let grey = (0..3)
                    .map(|c| (input.chw[c * plane + i] * NetInput::STD[c] + NetInput::MEAN[c]) as f64 * 85.0)
                    .sum::<f64>();
                row += grey;
                row_sq += grey * grey;
                let at = (y + 1) * (w + 1) + x + 1;
                sum[at] = sum[at - w - 1] + row;
                squares[at] = squares[at - w - 1] + row_sq;
            }
        }
        Self { sum, squares, width: w, height: h }
    }

    /// Standard deviation of grey levels in the square of `radius` around network pixel (x, y).
    pub fn std_around(&self, x: f64, y: f64, radius: usize) -> f64 {
        let clamp = |v: f64, n: usize| (v.round().max(0.0) as usize).min(n);
        let (x0, x1) = (clamp(x - radius as f64, self.width), clamp(x + radius as f64 + 1.0, self.width));
        let (y0, y1) = (clamp(y - radius as f64, self.height), clamp(y + radius as f64 + 1.0, self.height));
        let n = ((x1 - x0) * (y1 - y0)) as f64;
        if n == 0.0 {
            return 0.0;
        }
        let w = self.width + 1;
        let area = |t: &[f64]| t[y1 * w + x1] - t[y0 * w + x1] - t[y1 * w + x0] + t[y0 * w + x0];
        let mean = area(&self.sum) / n;
        (area(&self.squares) / n - mean * mean).max(0.0).sqrt()
    }
}
