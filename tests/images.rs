//! Decoding: every supported format, EXIF orientation, and bad input failing cleanly.

mod common;

use std::io::Cursor;

use image::{ImageFormat, Rgb, RgbImage};
use ur2kid::Error;
use ur2kid::image::{NetInput, decode};

fn gradient(w: u32, h: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| Rgb([(x * 255 / w) as u8, (y * 255 / h) as u8, 128]))
}

fn encode(img: &RgbImage, format: ImageFormat) -> Vec<u8> {
    let mut out = Cursor::new(Vec::new());
    match format {
        // GIF and some others want RGBA frames.
        ImageFormat::Gif => image::DynamicImage::ImageRgba8(image::DynamicImage::ImageRgb8(img.clone()).to_rgba8())
            .write_to(&mut out, format)
            .unwrap(),
        _ => img.write_to(&mut out, format).unwrap(),
    }
    out.into_inner()
}

#[test]
fn decodes_every_supported_format() {
    let img = gradient(80, 48);
    for format in
        [ImageFormat::Png, ImageFormat::Jpeg, ImageFormat::WebP, ImageFormat::Gif, ImageFormat::Bmp, ImageFormat::Pnm]
    {
        let decoded = decode(&encode(&img, format)).unwrap_or_else(|e| panic!("{format:?}: {e}"));
        assert_eq!(decoded.dimensions(), (80, 48), "{format:?}");
        let p = decoded.get_pixel(60, 40);
        let q = img.get_pixel(60, 40);
        let diff = (0..3).map(|c| (p[c] as i32 - q[c] as i32).abs()).max().unwrap();
        assert!(diff < 40, "{format:?}: {p:?} vs {q:?}");
    }
}

#[test]
fn odd_colour_types_become_rgb() {
    let gray = image::GrayImage::from_fn(40, 40, |x, _| image::Luma([x as u8 * 6]));
    let mut png = Cursor::new(Vec::new());
    gray.write_to(&mut png, ImageFormat::Png).unwrap();
    let rgb = decode(png.get_ref()).unwrap();
    assert_eq!(rgb.get_pixel(10, 3), &Rgb([60, 60, 60]));
    let rgba16 = image::ImageBuffer::<image::Rgba<u16>, _>::from_pixel(40, 40, image::Rgba([65535, 0, 0, 1000]));
    let mut png = Cursor::new(Vec::new());
    rgba16.write_to(&mut png, ImageFormat::Png).unwrap();
    assert_eq!(decode(png.get_ref()).unwrap().get_pixel(0, 0), &Rgb([255, 0, 0]));
}

/// Inserts an EXIF APP1 segment with the given orientation after the JPEG SOI marker.
fn with_orientation(jpeg: &[u8], orientation: u16) -> Vec<u8> {
    let mut tiff = Vec::new();
    tiff.extend_from_slice(b"II*\0");
    tiff.extend_from_slice(&8u32.to_le_bytes()); // IFD offset
    tiff.extend_from_slice(&1u16.to_le_bytes()); // one entry
    tiff.extend_from_slice(&0x0112u16.to_le_bytes()); // Orientation
    tiff.extend_from_slice(&3u16.to_le_bytes()); // SHORT
    tiff.extend_from_slice(&1u32.to_le_bytes());
    tiff.extend_from_slice(&orientation.to_le_bytes());
    tiff.extend_from_slice(&[0, 0]);
    tiff.extend_from_slice(&0u32.to_le_bytes()); // no next IFD
    let mut app1 = b"Exif\0\0".to_vec();
    app1.extend(tiff);
    let mut out = jpeg[..2].to_vec();
    out.extend_from_slice(&[0xFF, 0xE1]);
    out.extend_from_slice(&((app1.len() + 2) as u16).to_be_bytes());
    out.extend(app1);
    out.extend_from_slice(&jpeg[2..]);
    out
}

#[test]
fn exif_orientation_is_applied() {
    // A bright top-left corner; orientation 6 means "rotate 90° clockwise to display".
    let mut img = RgbImage::from_pixel(64, 32, Rgb([0, 0, 0]));
    for y in 0..8 {
        for x in 0..8 {
            img.put_pixel(x, y, Rgb([255, 255, 255]));
        }
    }
    let jpeg = encode(&img, ImageFormat::Jpeg);
    let upright = decode(&with_orientation(&jpeg, 1)).unwrap();
    assert_eq!(upright.dimensions(), (64, 32));
    let rotated = decode(&with_orientation(&jpeg, 6)).unwrap();
    assert_eq!(rotated.dimensions(), (32, 64));
    assert!(rotated.get_pixel(28, 3)[0] > 200, "the corner moved to the top right");
    assert!(rotated.get_pixel(3, 3)[0] < 50);
}

#[test]
fn bad_input_is_an_error_not_a_panic() {
    let png = encode(&gradient(64, 64), ImageFormat::Png);
    let jpeg = encode(&gradient(64, 64), ImageFormat::Jpeg);
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("empty", vec![]),
        ("text", b"hello, this is not an image at all".to_vec()),
        ("random bytes", (0..5000u32).map(|i| (i.wrapping_mul(2654435761) >> 13) as u8).collect()),
        ("truncated png", png[..png.len() / 2].to_vec()),
        ("truncated jpeg", jpeg[..jpeg.len() / 3].to_vec()),
        ("tiny", encode(&gradient(8, 8), ImageFormat::Png)),
    ];
    for (name, bytes) in cases {
        match decode(&bytes) {
            Err(Error::Decode(_) | Error::ImageTooSmall { .. }) => {}
            other => panic!("{name}: expected a decode error, got {other:?}"),
        }
    }
}

#[test]
fn absurd_dimensions_are_refused_before_decoding() {
    // A valid PNG header claiming 100000 x 100000 pixels, with no pixel data behind it.
    let mut png = encode(&gradient(64, 64), ImageFormat::Png);
    png[16..20].copy_from_slice(&100_000u32.to_be_bytes());
    png[20..24].copy_from_slice(&100_000u32.to_be_bytes());
    let err = decode(&png).unwrap_err();
    assert!(matches!(err, Error::ImageTooLarge { .. } | Error::Decode(_)), "{err:?}");
}

#[test]
fn network_input_is_aligned_and_maps_back() {
    let input = NetInput::new(&gradient(1000, 700), 640);
    assert_eq!((input.width, input.height), (640, 448));
    assert_eq!(input.chw.len(), 3 * 640 * 448);
    // Pixel centres map through the per-axis scale (1000/640, 700/448): net pixel 639 spans
    // original [998.4375, 1000), whose centre is pixel 998.71875.
    let [x, y] = input.to_original(639.0, 447.0);
    assert!((x - 998.71875).abs() < 1e-9 && (y - 698.71875).abs() < 1e-9, "{x} {y}");
    let [x, y] = input.to_original(-0.5, -0.5);
    assert!((x + 0.5).abs() < 1e-9 && (y + 0.5).abs() < 1e-9, "image edges map to image edges");
    let [x0, y0] = input.to_original(0.0, 0.0);
    assert!(x0 > 0.0 && x0 < 1.0 && y0 > 0.0 && y0 < 1.0);
    // Never upscaled, still aligned.
    let small = NetInput::new(&gradient(100, 50), 1024);
    assert_eq!((small.width, small.height), (96, 64));
}

#[test]
fn truncated_camera_jpegs_are_refused_and_trailing_data_is_not() {
    // Unlike the small encoded gradient, a real photo truncated anywhere decoded "fine" (grey
    // fill) before the marker walk in `decode`.
    let photo = std::fs::read(common::data("pairs/dsc_0410.jpg")).expect("read photo");
    for cut in [5_000, photo.len() / 2, photo.len() - 10] {
        match decode(&photo[..cut]) {
            Err(Error::Decode(m)) => assert!(m.contains("truncated"), "{m}"),
            other => panic!("cut at {cut}: expected a decode error, got {:?}", other.map(|i| i.dimensions())),
        }
    }
    let mut with_trailer = photo.clone();
    with_trailer.extend_from_slice(b"\xFF\xDAappended video bytes");
    assert_eq!(decode(&with_trailer).expect("decodes").dimensions(), decode(&photo).unwrap().dimensions());
}
