//! `ur2kid`: extract features, match photos, convert weights.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use serde::Serialize;
use ur2kid::model::Variant;
use ur2kid::{Error, Features, Result, Ur2kid, weights};

#[derive(Parser)]
#[command(name = "ur2kid", version, about = "UR2KiD image matching and retrieval")]
struct Cli {
    /// Backbone weights file (default: $UR2KID_WEIGHTS, else weights/ur2kid-lite0.bpk).
    #[arg(long, global = true)]
    weights: Option<PathBuf>,
    /// Heads file from `ur2kid train` (default: the heads shipped for the backbone).
    #[arg(long, global = true)]
    heads: Option<PathBuf>,
    /// Backend: "cpu" (burn-flex, default), "ndarray", "wgpu" or "auto" (default: $UR2KID_BACKEND).
    #[arg(long, global = true)]
    backend: Option<String>,
    #[command(subcommand)]
    command: Command,
}

/// The options of `ur2kid::Config`, one flag each, all parsed by `Config::set`.
fn with_config_flags(mut command: clap::Command) -> clap::Command {
    for (name, help) in ur2kid::config::OPTIONS {
        // Built once per run, so leaking the few names is fine (clap keeps `&'static str`s).
        let flag: &'static str = Box::leak(ur2kid::config::kebab_case(name).into_boxed_str());
        command = command.arg(
            clap::Arg::new(*name)
                .long(flag)
                .global(true)
                .allow_hyphen_values(true)
                .value_name("VALUE")
                .help(*help)
                .help_heading("Options"),
        );
    }
    command
}

fn config_pairs(matches: &clap::ArgMatches) -> Vec<(&'static str, serde_json::Value)> {
    ur2kid::config::OPTIONS
        .iter()
        .filter_map(|(name, _)| matches.get_one::<String>(name).map(|v| (*name, ur2kid::config::parse_value(v))))
        .collect()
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
    },
    /// Index folders of photos for `search` (recursive; re-running adds only new or changed files).
    Index {
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        /// Bits a descriptor component is kept in: 8, or 4 (half the size); a new index only.
        #[arg(long)]
        descriptor_bits: Option<u8>,
    },
    /// Search an index with a photo: global descriptor, then the best hits re-ranked by
    /// verified local matches.
    Search {
        index: PathBuf,
        query: PathBuf,
        #[arg(long, default_value_t = ur2kid::retrieval::DEFAULT_TOP)]
        top: usize,
        /// Hits re-ranked by verified inliers (0: global descriptor only).
        #[arg(long, default_value_t = ur2kid::retrieval::DEFAULT_RERANK)]
        rerank: usize,
        /// Write {"results": [{"path", "score", "inliers", "reranked"}, ...]}, best first.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Top-5 ImageNet classes of a photo (checks the converted weights).
    Classify { image: PathBuf },
    /// Train the student descriptor and the FPN global head on a photo collection
    /// (`places/<place>/*.jpg`, optionally `sf-streets/` with `gps.tsv`) and write a heads file.
    Train(Box<ur2kid::train::TrainConfig>),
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
    let matches = with_config_flags(<Cli as clap::CommandFactory>::command()).get_matches();
    let cli = match <Cli as clap::FromArgMatches>::from_arg_matches(&matches) {
        Ok(cli) => cli,
        Err(e) => e.exit(),
    };
    let pairs = config_pairs(&matches);
    match std::panic::catch_unwind(|| run(cli, pairs)) {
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

fn load(cli: &Cli, pairs: &[(&str, serde_json::Value)]) -> Result<Ur2kid> {
    // Options first: a bad value is reported before the weights are read.
    let mut config = ur2kid::Config::default();
    config.apply(pairs.iter().cloned())?;
    let path = weights_path(cli, &weights::backbone_file(Variant::Lite0));
    let bytes = read(&path).map_err(|e| match e {
        Error::Io { path, message } => Error::Weights(format!("{path}: {message} (run scripts/fetch-weights)")),
        other => other,
    })?;
    let mut model = Ur2kid::from_bytes(&bytes, device(cli)?)?;
    if let Some(heads) = &cli.heads {
        model.set_heads(&read(heads)?)?;
    }
    // The options given on top of the model's defaults (which lack the heads it has none for).
    model.configure(pairs.iter().cloned())?;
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
    let s = &f.sparse;
    ExtractJson {
        width: s.width,
        height: s.height,
        keypoints: &s.keypoints,
        scores: &s.scores,
        descriptors: (0..s.len()).map(|i| s.descriptor(i)).collect(),
        global: &s.global,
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

/// Size and modification time: a file whose stamp is unchanged is not extracted again.
fn stamp(meta: &std::fs::Metadata) -> u64 {
    let modified = meta.modified().ok().and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok());
    modified.map_or(0, |d| d.as_nanos() as u64) ^ meta.len().rotate_left(40)
}

fn photos_under(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    let mut entries: Vec<PathBuf> =
        std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?.filter_map(|e| e.ok().map(|e| e.path())).collect();
    entries.sort();
    for path in entries {
        if path.is_dir() {
            photos_under(&path, out)?;
        } else {
            out.push(path);
        }
    }
    Ok(())
}

fn index(model: &Ur2kid, dirs: &[PathBuf], out: &Path, bits: Option<u8>) -> Result<()> {
    use ur2kid::retrieval::Index;
    let mut index = match std::fs::read(out) {
        Ok(bytes) => {
            Index::from_bytes(&bytes).map_err(|e| Error::InvalidArgument(format!("{}: {e}", out.display())))?
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Index::with_descriptor_bits(bits.unwrap_or(8))?,
        Err(e) => return Err(Error::io(out, e)),
    };
    if let Some(bits) = bits.filter(|&b| b != index.descriptor_bits()) {
        return Err(Error::InvalidArgument(format!(
            "{} keeps {}-bit descriptors, not {bits}: write a new index to change them",
            out.display(),
            index.descriptor_bits()
        )));
    }
    let mut files = Vec::new();
    for dir in dirs {
        photos_under(dir, &mut files)?;
    }
    let todo: Vec<(PathBuf, u64)> = files
        .into_iter()
        .filter_map(|p| {
            let s = stamp(&std::fs::metadata(&p).ok()?);
            (index.stamp(&p.display().to_string()) != Some(s)).then_some((p, s))
        })
        .collect();
    eprintln!("{} photos in the index, {} new or changed files", index.len(), todo.len());
    let started = std::time::Instant::now();
    let (mut added, mut skipped) = (0, 0);
    for (k, (path, s)) in todo.iter().enumerate() {
        match extract(model, path) {
            Ok((f, _)) => {
                index.add(&path.display().to_string(), &f.sparse, *s, model.config())?;
                added += 1;
            }
            Err(
                e @ (Error::Decode(_) | Error::ImageTooSmall { .. } | Error::ImageTooLarge { .. } | Error::Io { .. }),
            ) => {
                eprintln!("\rskipped: {e}");
                skipped += 1;
            }
            Err(e) => return Err(e),
        }
        let rate = (k + 1) as f64 / started.elapsed().as_secs_f64();
        eprint!("\rindexing {}/{} ({rate:.1} photos/s)   ", k + 1, todo.len());
        // Written as it goes, so that an interrupted run resumes where it stopped.
        if (k + 1) % 50 == 0 {
            std::fs::write(out, index.to_bytes()).map_err(|e| Error::io(out, e))?;
        }
    }
    std::fs::write(out, index.to_bytes()).map_err(|e| Error::io(out, e))?;
    eprintln!();
    println!("{}: {} photos ({added} added, {skipped} skipped)", out.display(), index.len());
    Ok(())
}

#[derive(Serialize)]
struct MatchJson<'a> {
    keypoints0: &'a [[f32; 2]],
    keypoints1: &'a [[f32; 2]],
    #[serde(flatten)]
    result: &'a ur2kid::MatchResult,
    extract_ms: [f64; 2],
    /// The synthesised view of the second photo that won (`null`: the photo as it is).
    view: Option<ur2kid::views::View>,
    views_tried: usize,
    views_ms: f64,
}

fn run(cli: Cli, pairs: Vec<(&str, serde_json::Value)>) -> Result<()> {
    match &cli.command {
        Command::Extract { paths, out_dir } => {
            let model = load(&cli, &pairs)?;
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
        Command::Match { a, b, json, viz } => {
            let model = load(&cli, &pairs)?;
            let (fa, ia) = extract(&model, a)?;
            let (fb, ib) = extract(&model, b)?;
            let vm = pollster::block_on(model.match_views(&fa, &fb, &ib, model.config()))?;
            let r = &vm.result;
            println!(
                "keypoints {} / {}, matches {}, inliers {}, retrieval score {:.3}: {}; extract {:.0} + {:.0} ms, match {:.0} ms, verify {:.0} ms",
                fa.sparse.len(),
                vm.b.len(),
                r.matches.len(),
                r.num_inliers,
                r.retrieval_score,
                if r.same_place { "same place" } else { "not the same place" },
                fa.timings.total_ms,
                fb.timings.total_ms,
                r.match_ms,
                r.verify_ms
            );
            if vm.views_tried > 0 {
                let won = vm.view.map_or("none better than the photo as it is".to_string(), |v| v.name());
                println!("views: {} tried in {:.0} ms; best: {won}", vm.views_tried, vm.views_ms);
            }
            if let Some(path) = json {
                let out = MatchJson {
                    keypoints0: &fa.sparse.keypoints,
                    keypoints1: &vm.b.keypoints,
                    result: r,
                    extract_ms: [fa.timings.total_ms, fb.timings.total_ms],
                    view: vm.view,
                    views_tried: vm.views_tried,
                    views_ms: vm.views_ms,
                };
                write_json(path, &out)?;
            }
            if let Some(path) = viz {
                let lines: Vec<_> = r
                    .matches
                    .iter()
                    .zip(&r.points1)
                    .zip(&r.inliers)
                    .map(|((&[i, _], &q), &inl)| (fa.sparse.keypoints[i as usize], q, inl))
                    .collect();
                let canvas = ur2kid::viz::draw_matches(&ia, &ib, &lines, ia.height().max(ib.height()).min(800), false);
                canvas.save(path).map_err(|e| Error::InvalidArgument(format!("{}: {e}", path.display())))?;
            }
        }
        Command::Index { dirs, out, descriptor_bits } => index(&load(&cli, &pairs)?, dirs, out, *descriptor_bits)?,
        Command::Search { index, query, top, rerank, json } => {
            let model = load(&cli, &pairs)?;
            let index = ur2kid::retrieval::Index::from_bytes(&read(index)?)
                .map_err(|e| Error::InvalidArgument(format!("{}: {e}", index.display())))?;
            let (q, _) = extract(&model, query)?;
            let hits = pollster::block_on(index.search_and_rerank(&model, &q.sparse, *top, *rerank))?;
            let mut results = Vec::new();
            for (rank, h) in hits.iter().enumerate() {
                let inliers = h.inliers.map_or("-".to_string(), |n| n.to_string());
                println!("{:>3}  {:.3}  {inliers:>5}  {}", rank + 1, h.score, h.id);
                results.push(serde_json::json!({
                    "path": h.id, "score": h.score, "inliers": h.inliers, "reranked": h.inliers.is_some(),
                }));
            }
            if let Some(path) = json {
                write_json(path, &serde_json::json!({ "results": results }))?;
            }
        }
        Command::Classify { image } => {
            let model = load(&cli, &pairs)?;
            let head_path = weights_path(&cli, &weights::classifier_file(model.variant()))
                .with_file_name(weights::classifier_file(model.variant()));
            let head = weights::load_classifier(&read(&head_path)?, model.variant(), model.device())?;
            let img = ur2kid::image::open(image)?;
            let top = pollster::block_on(ur2kid::classify::top_k(&model, &head, &img, 5))?;
            for (class, p) in top {
                println!("{class}\t{p:.3}");
            }
        }
        Command::Train(config) => {
            let report = ur2kid::train::run(
                config,
                &device(&cli)?,
                weights_path(&cli, &weights::backbone_file(Variant::Lite0)),
            )?;
            println!("{report}");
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
