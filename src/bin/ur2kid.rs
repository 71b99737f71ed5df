//! `ur2kid`: extract features, match photos, convert weights.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use serde::Serialize;
use ur2kid::features::Detection;
use ur2kid::geometry::GeometryModel;
use ur2kid::matching::MatchConfig;
use ur2kid::model::Variant;
use ur2kid::{Error, Features, Result, Ur2kid, VerifyConfig, weights};

#[derive(Parser)]
#[command(name = "ur2kid", version, about = "UR2KiD image matching and retrieval")]
struct Cli {
    /// Backbone weights file (default: $UR2KID_WEIGHTS, else weights/ur2kid-lite0.bpk).
    #[arg(long, global = true)]
    weights: Option<PathBuf>,
    /// Longer side the photo is downscaled to before the network.
    #[arg(long, global = true)]
    max_size: Option<u32>,
    #[arg(long, global = true)]
    max_keypoints: Option<usize>,
    /// Local features: 16 (default, undilated), 8 (dilated as in the paper, 1.5x slower), 4 (slower again).
    #[arg(long, global = true)]
    local_stride: Option<usize>,
    /// Detection: "gc-dad" (with --groups) or "dad".
    #[arg(long, global = true, default_value = "gc-dad")]
    detection: String,
    #[arg(long, global = true)]
    groups: Option<usize>,
    /// Backend: "cpu" (burn-flex, default), "ndarray", "wgpu" or "auto" (default: $UR2KID_BACKEND).
    #[arg(long, global = true)]
    backend: Option<String>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Keypoints, descriptors and the global descriptor of photos, as JSON.
    Extract {
        /// IMG OUT.json, or with --out-dir any number of photos.
        #[arg(required = true)]
        paths: Vec<PathBuf>,
        /// Write DIR/<photo name>.json for each photo.
        #[arg(long)]
        out_dir: Option<PathBuf>,
    },
    /// Match two photos: matches, inliers, model, retrieval score, timings.
    Match {
        a: PathBuf,
        b: PathBuf,
        #[arg(long)]
        json: Option<PathBuf>,
        /// Draw both photos side by side with the inlier matches.
        #[arg(long)]
        viz: Option<PathBuf>,
        /// "fundamental" (general scenes) or "homography" (planes).
        #[arg(long, default_value = "fundamental")]
        model: String,
        /// RANSAC inlier threshold in pixels.
        #[arg(long, default_value_t = 3.0)]
        threshold: f64,
        /// Lowe's ratio test on top of mutual nearest neighbours.
        #[arg(long)]
        ratio: Option<f32>,
        /// Keep matches at the keypoints (no match-time refinement on the dense maps).
        #[arg(long)]
        no_refine: bool,
    },
    /// Top-5 ImageNet classes of a photo (checks the converted weights).
    Classify { image: PathBuf },
    /// Convert an efficientnet-liteN PyTorch checkpoint into weights/ files.
    Convert {
        checkpoint: PathBuf,
        #[arg(long, default_value = "lite0")]
        variant: String,
        #[arg(long, default_value = "weights")]
        out_dir: PathBuf,
    },
}

fn main() -> ExitCode {
    ur2kid::backend::retain_freed_memory();
    std::panic::set_hook(Box::new(|info| {
        eprintln!("ur2kid: internal error: {info}");
    }));
    let cli = Cli::parse();
    match std::panic::catch_unwind(|| run(cli)) {
        Ok(Ok(())) => ExitCode::SUCCESS,
        Ok(Err(e)) => {
            eprintln!("ur2kid: {e}");
            ExitCode::from(2)
        }
        Err(_) => ExitCode::from(2),
    }
}

fn device(cli: &Cli) -> Result<burn::tensor::Device> {
    let backend = match &cli.backend {
        Some(name) => pollster::block_on(ur2kid::Backend::new(name.parse()?))?,
        None => pollster::block_on(ur2kid::Backend::from_env())?,
    };
    Ok(backend.device)
}

fn weights_path(cli: &Cli, file: &str) -> PathBuf {
    if let Some(p) = &cli.weights {
        return p.clone();
    }
    if let Some(p) = std::env::var_os("UR2KID_WEIGHTS") {
        return p.into();
    }
    let local = Path::new("weights").join(file);
    if local.exists() {
        return local;
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join("weights").join(file)
}

fn read(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

fn load(cli: &Cli) -> Result<Ur2kid> {
    let path = weights_path(cli, &weights::backbone_file(Variant::Lite0));
    let bytes = read(&path).map_err(|e| match e {
        Error::Io { path, message } => Error::Weights(format!("{path}: {message} (run scripts/fetch-weights)")),
        other => other,
    })?;
    let mut model = Ur2kid::from_bytes(&bytes, device(cli)?)?;
    if let Some(s) = cli.max_size {
        if !(32..=8192).contains(&s) {
            return Err(Error::InvalidArgument(format!("--max-size {s} is outside 32..=8192")));
        }
        model.config.max_size = s;
    }
    match cli.local_stride {
        None => {}
        Some(s @ (4 | 8 | 16)) => model.config.local_stride = s,
        Some(s) => return Err(Error::InvalidArgument(format!("--local-stride {s} is not 4, 8 or 16"))),
    }
    if let Some(k) = cli.max_keypoints {
        model.config.detector.max_keypoints = k;
    }
    model.config.detector.detection = match cli.detection.as_str() {
        "dad" => Detection::Dad,
        "gc-dad" => Detection::GcDad { groups: cli.groups.unwrap_or(6).max(1) },
        other => return Err(Error::InvalidArgument(format!("unknown detection {other:?}"))),
    };
    Ok(model)
}

#[derive(Serialize)]
struct ExtractJson<'a> {
    width: u32,
    height: u32,
    keypoints: &'a [[f32; 2]],
    scores: &'a [f32],
    descriptors: Vec<&'a [f32]>,
    global: &'a [f32],
    timings: &'a ur2kid::pipeline::ExtractTimings,
}

fn extract_json(f: &Features) -> ExtractJson<'_> {
    ExtractJson {
        width: f.width,
        height: f.height,
        keypoints: &f.keypoints,
        scores: &f.scores,
        descriptors: (0..f.len()).map(|i| f.descriptor(i)).collect(),
        global: &f.global,
        timings: &f.timings,
    }
}

fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    let text = serde_json::to_string(value).map_err(|e| Error::InvalidArgument(e.to_string()))?;
    std::fs::write(path, text).map_err(|e| Error::io(path, e))
}

fn extract(model: &Ur2kid, path: &Path) -> Result<(Features, image::RgbImage)> {
    let img = ur2kid::image::open(path).map_err(|e| match e {
        Error::Decode(m) => Error::Decode(format!("{}: {m}", path.display())),
        other => other,
    })?;
    Ok((pollster::block_on(model.extract(&img))?, img))
}

#[derive(Serialize)]
struct MatchJson<'a> {
    keypoints0: &'a [[f32; 2]],
    keypoints1: &'a [[f32; 2]],
    #[serde(flatten)]
    result: &'a ur2kid::MatchResult,
    extract_ms: [f64; 2],
}

fn run(cli: Cli) -> Result<()> {
    match &cli.command {
        Command::Extract { paths, out_dir } => {
            let model = load(&cli)?;
            match out_dir {
                Some(dir) => {
                    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
                    for p in paths {
                        let (f, _) = extract(&model, p)?;
                        let name = p.file_stem().unwrap_or_default().to_string_lossy();
                        write_json(&dir.join(format!("{name}.json")), &extract_json(&f))?;
                    }
                }
                None => {
                    let [img, out] = paths.as_slice() else {
                        return Err(Error::InvalidArgument("expected IMG OUT.json, or --out-dir DIR IMG...".into()));
                    };
                    let (f, _) = extract(&model, img)?;
                    write_json(out, &extract_json(&f))?;
                }
            }
        }
        Command::Match { a, b, json, viz, model: kind, threshold, ratio, no_refine } => {
            let model_kind: GeometryModel = kind.parse()?;
            let model = load(&cli)?;
            let (fa, ia) = extract(&model, a)?;
            let (fb, ib) = extract(&model, b)?;
            let verify = VerifyConfig { model: model_kind, threshold_px: *threshold };
            let mut matching = MatchConfig { ratio: *ratio, ..Default::default() };
            if *no_refine {
                matching.refine = None;
            }
            let r = pollster::block_on(model.match_features(&fa, &fb, &matching, &verify))?;
            println!(
                "keypoints {} / {}, matches {}, inliers {}, retrieval score {:.3}, extract {:.0} + {:.0} ms, match {:.0} ms, verify {:.0} ms",
                fa.len(), fb.len(), r.matches.len(), r.num_inliers, r.retrieval_score,
                fa.timings.total_ms, fb.timings.total_ms, r.match_ms, r.verify_ms
            );
            if let Some(path) = json {
                let out = MatchJson {
                    keypoints0: &fa.keypoints,
                    keypoints1: &fb.keypoints,
                    result: &r,
                    extract_ms: [fa.timings.total_ms, fb.timings.total_ms],
                };
                write_json(path, &out)?;
            }
            if let Some(path) = viz {
                let lines: Vec<_> = r
                    .matches
                    .iter()
                    .zip(&r.points1)
                    .zip(&r.inliers)
                    .map(|((&[i, _], &q), &inl)| (fa.keypoints[i as usize], q, inl))
                    .collect();
                let canvas = ur2kid::viz::draw_matches(&ia, &ib, &lines, ia.height().max(ib.height()).min(800), false);
                canvas.save(path).map_err(|e| Error::InvalidArgument(format!("{}: {e}", path.display())))?;
            }
        }
        Command::Classify { image } => {
            let model = load(&cli)?;
            let head_path = weights_path(&cli, &weights::classifier_file(model.variant()))
                .with_file_name(weights::classifier_file(model.variant()));
            let head = weights::load_classifier(&read(&head_path)?, model.variant(), model.device())?;
            let img = ur2kid::image::open(image)?;
            let top = pollster::block_on(ur2kid::classify::top_k(&model, &head, &img, 5))?;
            for (class, p) in top {
                println!("{class}\t{p:.3}");
            }
        }
        Command::Convert { checkpoint, variant, out_dir } => {
            let variant = Variant::parse(variant)
                .ok_or_else(|| Error::InvalidArgument(format!("unknown variant {variant:?} (lite0, lite1, lite2)")))?;
            let (backbone, classifier) = weights::convert_pytorch(checkpoint, variant, &burn::tensor::Device::flex())?;
            std::fs::create_dir_all(out_dir).map_err(|e| Error::io(out_dir, e))?;
            for (file, bytes) in [
                (weights::backbone_file(variant), weights::to_bytes(&backbone)?),
                (weights::classifier_file(variant), weights::to_bytes(&classifier)?),
            ] {
                let path = out_dir.join(&file);
                std::fs::write(&path, &bytes).map_err(|e| Error::io(&path, e))?;
                println!("{} ({:.2} MB)", path.display(), bytes.len() as f64 / 1e6);
            }
        }
    }
    Ok(())
}
