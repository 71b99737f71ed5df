//! `ur2kid`: extract features, match photos, convert weights.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use serde::Serialize;
use ur2kid::model::Variant;
use ur2kid::types::FeaturesFile;
use ur2kid::views::ViewProgress;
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
        /// A photo, or the JSON `extract` wrote of one.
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
    /// Calibrate the same-place verdict of a heads file (--heads, default the shipped ones)
    /// again on the photos it held out, and write the file with the new rules.
    Calibrate {
        #[arg(long, default_value = ur2kid::train::DEFAULT_DATA)]
        data: PathBuf,
        #[arg(long, default_value = ur2kid::train::DEFAULT_HEADS)]
        out: PathBuf,
        /// Where the pairs' scores and inliers are written (verdict-pairs.csv).
        #[arg(long, default_value = ur2kid::train::DEFAULT_LOG_DIR)]
        log_dir: PathBuf,
        /// Pairs per label (same place, other place).
        #[arg(long, default_value_t = 300)]
        pairs: usize,
    },
    /// Convert an efficientnet-liteN PyTorch checkpoint into weights/ files.
    Convert {
        checkpoint: PathBuf,
        #[arg(long, default_value = "lite0")]
        variant: String,
        #[arg(long, default_value = "weights")]
        out_dir: PathBuf,
    },
}

/// Exit codes (docs/cli.md): 0 done; 2 an error, told in one line on stderr; 3 a batch
/// (`extract --out-dir`, `index`) finished its good inputs but some were bad, each told.
const EXIT_ERROR: u8 = 2;
const EXIT_SOME_BAD: u8 = 3;

fn main() -> ExitCode {
    ur2kid::backend::retain_freed_memory();
    std::panic::set_hook(Box::new(|info| {
        eprintln!("ur2kid: internal error: {info}");
    }));
    let matches = match with_config_flags(<Cli as clap::CommandFactory>::command()).try_get_matches() {
        Ok(m) => m,
        Err(e) => return usage_error(e),
    };
    let cli = match <Cli as clap::FromArgMatches>::from_arg_matches(&matches) {
        Ok(cli) => cli,
        Err(e) => return usage_error(e),
    };
    let pairs = config_pairs(&matches);
    match std::panic::catch_unwind(|| run(cli, pairs)) {
        Ok(Ok(0)) => ExitCode::SUCCESS,
        Ok(Ok(bad)) => {
            eprintln!("ur2kid: {bad} input{} could not be used (see above)", if bad == 1 { "" } else { "s" });
            ExitCode::from(EXIT_SOME_BAD)
        }
        Ok(Err(e)) => {
            eprintln!("ur2kid: {e}");
            ExitCode::from(EXIT_ERROR)
        }
        Err(_) => ExitCode::from(EXIT_ERROR),
    }
}

/// Help and version as clap prints them; a wrong command line in one line, not a page of usage.
fn usage_error(e: clap::Error) -> ExitCode {
    use clap::error::ErrorKind;
    if matches!(
        e.kind(),
        ErrorKind::DisplayHelp | ErrorKind::DisplayVersion | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
    ) {
        e.exit();
    }
    let text = e.render().to_string();
    let first = text.lines().next().unwrap_or_default().trim_start_matches("error: ");
    eprintln!("ur2kid: {first} (ur2kid --help)");
    ExitCode::from(EXIT_ERROR)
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
    ur2kid::image::read_file(path, ur2kid::image::MAX_FILE_BYTES)
}

/// Writes into a temporary file beside `path`, then renames it: a failing write (a full
/// disk, a missing folder, an interrupted run) leaves any file already at `path` as it was.
fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    // Through a symbolic link to the file it names, so that the link stays a link.
    let linked = std::fs::symlink_metadata(path).is_ok_and(|m| m.file_type().is_symlink());
    let resolved = if linked { path.canonicalize().ok() } else { None };
    let target = resolved.as_deref().unwrap_or(path);
    // A device or a pipe (/dev/stdout, /dev/full) is written as it is: a rename would replace it.
    if let Ok(meta) = std::fs::metadata(target)
        && !meta.is_file()
    {
        if meta.is_dir() {
            return Err(Error::write(path, std::io::Error::other("is a folder")));
        }
        return std::fs::OpenOptions::new()
            .write(true)
            .open(path)
            .and_then(|mut f| f.write_all(bytes))
            .map_err(|e| Error::write(path, e));
    }
    let name =
        path.file_name().ok_or_else(|| Error::InvalidArgument(format!("{}: not a file name", path.display())))?;
    let dir = target.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let tmp = dir.join(format!(".{}.{}.tmp", name.to_string_lossy(), std::process::id()));
    let written = std::fs::File::create(&tmp).and_then(|mut f| {
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, target)
    });
    written.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::write(path, e)
    })
}

/// Refuses an output that is one of the inputs (`extract IMG IMG`).
fn check_output(output: &Path, inputs: &[&Path]) -> Result<()> {
    let Ok(out) = output.canonicalize() else { return Ok(()) };
    match inputs.iter().any(|i| i.canonicalize().is_ok_and(|i| i == out)) {
        true => Err(Error::InvalidArgument(format!("{} is an input; it would be overwritten", output.display()))),
        false => Ok(()),
    }
}

/// Errors that concern one input of a batch, which the batch reports and goes past.
fn is_per_input(e: &Error) -> bool {
    matches!(e, Error::File { .. } | Error::Io { .. } | Error::Write { .. })
}

fn load(cli: &Cli, pairs: &[(&str, serde_json::Value)]) -> Result<Ur2kid> {
    // Options first: a bad value is reported before the weights are read.
    let mut config = ur2kid::Config::default();
    config.apply(pairs.iter().cloned())?;
    let path = weights_path(cli, &weights::backbone_file(Variant::Lite0));
    let bytes = read(&path).map_err(|e| match e {
        Error::Io { path, source } => Error::Weights(format!("{path}: {source} (run scripts/fetch-weights)")),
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

fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    let text = serde_json::to_string(value).map_err(|e| Error::InvalidArgument(e.to_string()))?;
    write_file(path, text.as_bytes())
}

fn extract(model: &Ur2kid, path: &Path) -> Result<(Features, image::RgbImage)> {
    let img = ur2kid::image::open_with(path, model.config().max_pixels)?;
    Ok((pollster::block_on(model.extract(&img))?, img))
}

/// A photo's features: read from `extract`'s JSON (then with no photo, so no refinement,
/// views or drawing), or extracted from the photo.
fn features_of(model: &Ur2kid, path: &Path) -> Result<(Features, Option<image::RgbImage>)> {
    if path.extension().is_some_and(|e| e.eq_ignore_ascii_case("json")) {
        let sparse = ur2kid::SparseFeatures::from_json(&read(path)?).map_err(|e| e.in_file(path))?;
        return Ok((sparse.into(), None));
    }
    extract(model, path).map(|(f, img)| (f, Some(img)))
}

/// Names that announce a photo: such a file that cannot be decoded is a bad input, any other
/// file in an indexed folder is passed over with a note.
fn looks_like_photo(path: &Path) -> bool {
    const EXTENSIONS: &[&str] = &[
        "jpg", "jpeg", "jpe", "jfif", "png", "webp", "gif", "bmp", "pnm", "ppm", "pgm", "pbm", "tif", "tiff", "heic",
        "heif", "avif",
    ];
    path.extension().is_some_and(|e| EXTENSIONS.contains(&e.to_string_lossy().to_ascii_lowercase().as_str()))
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

fn index(model: &Ur2kid, dirs: &[PathBuf], out: &Path, bits: Option<u8>) -> Result<usize> {
    use ur2kid::retrieval::Index;
    let mut index = match out.exists() {
        true => Index::from_bytes(&read(out)?).map_err(|e| e.in_file(out))?,
        false => Index::with_descriptor_bits(bits.unwrap_or(8))?,
    };
    // Features of other weights or heads would not compare with new ones: start afresh.
    let features_id = model.features_id(model.config());
    if let Err(e) = index.expect_features(&features_id) {
        eprintln!("{}: {e} (doing so now: indexing every photo again)", out.display());
        index = Index::with_descriptor_bits(index.descriptor_bits())?;
    }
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
    let own = out.canonicalize().ok();
    files.retain(|p| p.canonicalize().ok() != own);
    let todo: Vec<(PathBuf, u64)> = files
        .into_iter()
        .filter_map(|p| {
            let s = stamp(&std::fs::metadata(&p).ok()?);
            (index.stamp(&p.display().to_string()) != Some(s)).then_some((p, s))
        })
        .collect();
    eprintln!("{} photos in the index, {} new or changed files", index.len(), todo.len());
    let started = std::time::Instant::now();
    let (mut added, mut passed, mut bad) = (0, 0, 0);
    for (k, (path, s)) in todo.iter().enumerate() {
        match extract(model, path) {
            Ok((f, _)) => {
                index.add(&path.display().to_string(), &f.sparse, *s, model.config(), &features_id)?;
                added += 1;
            }
            Err(e) if is_per_input(&e) && !looks_like_photo(path) => {
                eprintln!("\rskipped, not a photo: {}", path.display());
                passed += 1;
            }
            Err(e) if is_per_input(&e) => {
                eprintln!("\rur2kid: {e}");
                bad += 1;
            }
            Err(e) => return Err(e),
        }
        let rate = (k + 1) as f64 / started.elapsed().as_secs_f64();
        eprint!("\rindexing {}/{} ({rate:.1} photos/s)   ", k + 1, todo.len());
        // Written as it goes, so that an interrupted run resumes where it stopped.
        if (k + 1) % 50 == 0 {
            write_file(out, &index.to_bytes())?;
        }
    }
    write_file(out, &index.to_bytes())?;
    eprintln!();
    println!("{}: {} photos ({added} added, {bad} bad, {passed} not photos)", out.display(), index.len());
    Ok(bad)
}

#[derive(Serialize)]
struct MatchJson<'a> {
    keypoints0: &'a [[f32; 2]],
    keypoints1: &'a [[f32; 2]],
    #[serde(flatten)]
    result: &'a ur2kid::MatchResult,
    extract_ms: [f64; 2],
    /// The synthesised view of the second photo that won (`null`: the photo as it is).
    view: Option<ur2kid::config::View>,
    /// Whether the first photo was then warped onto the second by that view's match.
    aligned: bool,
    views_tried: usize,
    views_ms: f64,
}

/// Runs a command; returns how many inputs of a batch were bad.
fn run(cli: Cli, pairs: Vec<(&str, serde_json::Value)>) -> Result<usize> {
    match &cli.command {
        Command::Extract { paths, out_dir: Some(dir) } => {
            let outputs = batch_outputs(paths, dir)?;
            let model = load(&cli, &pairs)?;
            std::fs::create_dir_all(dir).map_err(|e| Error::write(dir, e))?;
            let mut bad = 0;
            for (p, out) in paths.iter().zip(&outputs) {
                match extract(&model, p).and_then(|(f, _)| write_json(out, &FeaturesFile::from(&f))) {
                    Ok(()) => {}
                    Err(e) if is_per_input(&e) => {
                        eprintln!("ur2kid: {e}");
                        bad += 1;
                    }
                    Err(e) => return Err(e),
                }
            }
            return Ok(bad);
        }
        Command::Extract { paths, out_dir: None } => {
            let [img, out] = paths.as_slice() else {
                return Err(Error::InvalidArgument("expected IMG OUT.json, or --out-dir DIR IMG...".into()));
            };
            check_output(out, &[img])?;
            let model = load(&cli, &pairs)?;
            let (f, _) = extract(&model, img)?;
            write_json(out, &FeaturesFile::from(&f))?;
        }
        Command::Match { a, b, json, viz } => {
            for out in json.iter().chain(viz) {
                check_output(out, &[a, b])?;
            }
            let model = load(&cli, &pairs)?;
            let (fa, ia) = features_of(&model, a)?;
            let (fb, ib) = features_of(&model, b)?;
            // Views may take seconds each: say which one runs, on stderr.
            let report = |p: &ViewProgress| {
                let name = ur2kid::views::try_name(p.view.as_ref(), p.aligning);
                eprintln!(
                    "view {}/{}: {name} ({} inliers so far, {:.1} s)",
                    p.index,
                    p.planned,
                    p.best_inliers,
                    p.elapsed_ms / 1e3
                );
                Ok(())
            };
            let vm = pollster::block_on(model.match_pair(&fa, ia.as_ref(), &fb, ib.as_ref(), model.config(), report))?;
            let r = &vm.result;
            println!(
                "keypoints {} / {}, matches {}, inliers {}{}, retrieval score {:.3}: {}; extract {:.0} + {:.0} ms, match {:.0} ms, verify {:.0} ms",
                vm.a.len(),
                vm.b.len(),
                r.matches.len(),
                r.num_inliers,
                match r.num_inliers == r.mutual_inliers {
                    true => String::new(),
                    false => format!(" ({} mutual, the rest guided)", r.mutual_inliers),
                },
                r.retrieval_score,
                if r.same_place { "same place" } else { "not the same place" },
                fa.timings.total_ms,
                fb.timings.total_ms,
                r.match_ms,
                r.verify_ms
            );
            if vm.views_tried > 0 {
                let won = match (vm.view, vm.aligned) {
                    (None, false) => "none better than the photo as it is".to_string(),
                    (view, aligned) => ur2kid::views::try_name(view.as_ref(), aligned),
                };
                println!("views: {} tried in {:.0} ms; best: {won}", vm.views_tried, vm.views_ms);
            }
            if let Some(path) = json {
                let out = MatchJson {
                    keypoints0: &vm.a.keypoints,
                    keypoints1: &vm.b.keypoints,
                    result: r,
                    extract_ms: [fa.timings.total_ms, fb.timings.total_ms],
                    view: vm.view,
                    aligned: vm.aligned,
                    views_tried: vm.views_tried,
                    views_ms: vm.views_ms,
                };
                write_json(path, &out)?;
            }
            if let Some(path) = viz {
                let (Some(ia), Some(ib)) = (&ia, &ib) else {
                    return Err(Error::InvalidArgument("--viz needs both photos, not features".into()));
                };
                let lines: Vec<_> = r
                    .matches
                    .iter()
                    .zip(&r.points1)
                    .zip(&r.inliers)
                    .map(|((&[i, _], &q), &inl)| (vm.a.keypoints[i as usize], q, inl))
                    .collect();
                let canvas = ur2kid::viz::draw_matches(ia, ib, &lines, ia.height().max(ib.height()).min(800), false);
                let format = image::ImageFormat::from_path(path)
                    .map_err(|_| Error::InvalidArgument(format!("{}: name a .png or .jpg file", path.display())))?;
                let mut encoded = std::io::Cursor::new(Vec::new());
                canvas
                    .write_to(&mut encoded, format)
                    .map_err(|e| Error::InvalidArgument(format!("{}: {e}", path.display())))?;
                write_file(path, encoded.get_ref())?;
            }
        }
        Command::Index { dirs, out, descriptor_bits } => {
            return index(&load(&cli, &pairs)?, dirs, out, *descriptor_bits);
        }
        Command::Search { index, query, top, rerank, json } => {
            if let Some(out) = json {
                check_output(out, &[index, query])?;
            }
            let index = ur2kid::retrieval::Index::from_bytes(&read(index)?).map_err(|e| e.in_file(index))?;
            let model = load(&cli, &pairs)?;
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
            let img = ur2kid::image::open_with(image, model.config().max_pixels)?;
            let top = pollster::block_on(ur2kid::classify::top_k(&model, &head, &img, 5))?;
            for (class, p) in top {
                println!("{class}\t{p:.3}");
            }
        }
        Command::Train(config) => {
            let mut extraction = ur2kid::Config::default();
            extraction.apply(pairs.iter().cloned())?;
            extraction.validate()?;
            let config = ur2kid::train::TrainConfig { b2_weight: extraction.b2_weight, ..(**config).clone() };
            let report = ur2kid::train::run(
                &config,
                &device(&cli)?,
                weights_path(&cli, &weights::backbone_file(Variant::Lite0)),
            )?;
            println!("{report}");
        }
        Command::Calibrate { data, out, log_dir, pairs } => {
            let heads = match &cli.heads {
                Some(path) => read(path)?,
                None => ur2kid::heads::shipped(Variant::Lite0)
                    .ok_or_else(|| {
                        Error::InvalidArgument("no heads shipped for lite0: name a file with --heads".into())
                    })?
                    .to_vec(),
            };
            let (bytes, report) = ur2kid::train::recalibrate(
                &heads,
                data,
                log_dir,
                *pairs,
                &device(&cli)?,
                &weights_path(&cli, &weights::backbone_file(Variant::Lite0)),
            )?;
            write_file(out, &bytes)?;
            println!("{report}\nwrote {} ({:.2} MB)", out.display(), bytes.len() as f64 / 1e6);
        }
        Command::Convert { checkpoint, variant, out_dir } => {
            let variant = Variant::parse(variant)
                .ok_or_else(|| Error::InvalidArgument(format!("unknown variant {variant:?} (lite0, lite1, lite2)")))?;
            let (backbone, classifier) = weights::convert_pytorch(checkpoint, variant, &burn::tensor::Device::flex())?;
            std::fs::create_dir_all(out_dir).map_err(|e| Error::write(out_dir, e))?;
            for (file, bytes) in [
                (weights::backbone_file(variant), weights::to_bytes(&backbone)?),
                (weights::classifier_file(variant), weights::to_bytes(&classifier)?),
            ] {
                let path = out_dir.join(&file);
                write_file(&path, &bytes)?;
                println!("{} ({:.2} MB)", path.display(), bytes.len() as f64 / 1e6);
            }
        }
    }
    Ok(0)
}

/// DIR/<photo name>.json for each photo; two photos that would write the same file are an
/// error before any work.
fn batch_outputs(paths: &[PathBuf], dir: &Path) -> Result<Vec<PathBuf>> {
    let mut seen = std::collections::HashMap::new();
    let mut outputs = Vec::with_capacity(paths.len());
    for p in paths {
        let name = p.file_stem().unwrap_or_default().to_string_lossy();
        let out = dir.join(format!("{name}.json"));
        if let Some(first) = seen.insert(out.clone(), p) {
            return Err(Error::InvalidArgument(format!(
                "{} and {} would both write {}",
                first.display(),
                p.display(),
                out.display()
            )));
        }
        outputs.push(out);
    }
    Ok(outputs)
}
