//! Writes the camera test's clip (`ur2kid::track::clip`, graf's first photo over another photo):
//! `clip.y4m` (640x480, 30 fps, 4:2:0) for Chromium's fake camera, `truth.json` (each frame's
//! homography from the photo's pixels), and `graf.png`, the photo.
//!
//! cargo run --release --example clip -- OUT_DIR [FRAMES]

use std::io::Write;

use ur2kid::track::clip::Clip;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let out = std::path::PathBuf::from(args.first().expect("usage: clip OUT_DIR [FRAMES]"));
    let frames: usize = args.get(1).map_or(150, |f| f.parse().expect("FRAMES"));
    let data = std::env::var_os("UR2KID_DATA")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"));
    let photo_path = data.join("homography/oxford-affine/graf/img1.png");
    let photo = ur2kid::image::open(&photo_path).unwrap_or_else(|e| panic!("{}: {e}", photo_path.display()));
    let background = ur2kid::image::open(data.join("pairs/dsc_0410.jpg")).expect("background");
    std::fs::create_dir_all(&out).expect("out dir");
    let clip = Clip::new(&photo, &background, frames);
    let mut y4m = std::io::BufWriter::new(std::fs::File::create(out.join("clip.y4m")).expect("clip.y4m"));
    writeln!(y4m, "YUV4MPEG2 W{} H{} F30:1 Ip A1:1 C420jpeg", clip.width, clip.height).unwrap();
    let mut truth = Vec::new();
    for k in 0..frames {
        let frame = clip.frame(k);
        let (w, h) = (clip.width as usize, clip.height as usize);
        let px = |x: usize, y: usize| frame.get_pixel(x as u32, y as u32).0.map(f64::from);
        let mut planes = vec![0u8; w * h * 3 / 2];
        for y in 0..h {
            for x in 0..w {
                let [r, g, b] = px(x, y);
                planes[y * w + x] = (0.299 * r + 0.587 * g + 0.114 * b).round().clamp(0.0, 255.0) as u8;
            }
        }
        let (cw, ch) = (w / 2, h / 2);
        for y in 0..ch {
            for x in 0..cw {
                let mut rgb = [0.0; 3];
                for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    let p = px(2 * x + dx, 2 * y + dy);
                    (0..3).for_each(|c| rgb[c] += p[c] / 4.0);
                }
                let [r, g, b] = rgb;
                let u = 128.0 - 0.168736 * r - 0.331264 * g + 0.5 * b;
                let v = 128.0 + 0.5 * r - 0.418688 * g - 0.081312 * b;
                planes[w * h + y * cw + x] = u.round().clamp(0.0, 255.0) as u8;
                planes[w * h + cw * ch + y * cw + x] = v.round().clamp(0.0, 255.0) as u8;
            }
        }
        y4m.write_all(b"FRAME\n").unwrap();
        y4m.write_all(&planes).unwrap();
        let m = clip.homography(k);
        truth.push((0..9).map(|i| m[(i / 3, i % 3)]).collect::<Vec<f64>>());
    }
    y4m.flush().unwrap();
    let json = serde_json::json!({ "width": clip.width, "height": clip.height, "photo": clip.photo, "frames": frames, "homographies": truth });
    std::fs::write(out.join("truth.json"), json.to_string()).expect("truth.json");
    std::fs::copy(&photo_path, out.join("graf.png")).expect("graf.png");
    println!("clip: {frames} frames in {}", out.display());
}
