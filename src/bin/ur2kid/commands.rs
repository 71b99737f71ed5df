//! The commands, one function each, all over the library's one pipeline.

use std::path::{Path, PathBuf};

use serde_json::Value;
use ur2kid::model::Variant;
use ur2kid::output::MatchFile;
use ur2kid::retrieval::packed::Packing;
use ur2kid::retrieval::store::{self, Store};
use ur2kid::retrieval::{FORMAT_VERSION, Index};
use ur2kid::types::FeaturesFile;
use ur2kid::views::{ViewMatch, ViewProgress};
use ur2kid::{Error, Features, Result, Ur2kid, weights};

use crate::cli::Cli;
use crate::files::{batch_outputs, check_output, looks_like_photo, photos_under, read, stamp, write_file, write_json};

/// `Config` options as `(name, value)` pairs, from the command line.
pub type Pairs<'a> = [(&'a str, Value)];

pub fn device(cli: &Cli) -> Result<burn::tensor::Device> {
    let backend = match &cli.backend {
        Some(name) => pollster::block_on(ur2kid::Backend::new(name.parse()?))?,
        None => pollster::block_on(ur2kid::Backend::from_env())?,
    };
    Ok(backend.device)
}

pub fn weights_path(cli: &Cli, file: &str) -> PathBuf {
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

/// Errors that concern one input of a batch, which the batch reports and goes past.
pub fn is_per_input(e: &Error) -> bool {
    matches!(e, Error::File { .. } | Error::Io { .. } | Error::Write { .. })
}

pub fn load(cli: &Cli, pairs: &Pairs) -> Result<Ur2kid> {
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

pub fn extract(model: &Ur2kid, path: &Path) -> Result<(Features, image::RgbImage)> {
    let img = ur2kid::image::open_with(path, model.config().max_pixels)?;
    Ok((pollster::block_on(model.extract(&img))?, img))
}

/// A photo's features: read from `extract`'s JSON (then with no photo, so no refinement,
/// views or drawing), or extracted from the photo.
pub fn features_of(model: &Ur2kid, path: &Path) -> Result<(Features, Option<image::RgbImage>)> {
    if path.extension().is_some_and(|e| e.eq_ignore_ascii_case("json")) {
        let sparse = ur2kid::SparseFeatures::from_json(&read(path)?).map_err(|e| e.in_file(path))?;
        return Ok((sparse.into(), None));
    }
    extract(model, path).map(|(f, img)| (f, Some(img)))
}

/// Seconds as people read them: `42 s`, `7 min 5 s`, `2 h 13 min`.
fn duration(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    match s {
        0..60 => format!("{s} s"),
        60..3600 => format!("{} min {} s", s / 60, s % 60),
        _ => format!("{} h {} min", s / 3600, s % 3600 / 60),
    }
}

/// The folder an index's ids are relative to: the one that holds the index file.
fn index_root(out: &Path) -> Result<PathBuf> {
    let parent = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    parent.canonicalize().map_err(|e| Error::io(parent, e))
}

/// A photo's id in an index whose folder is `root`: its path relative to `root` where it lies
/// below it, else its canonical path; the same however the folder was named on the command
/// line, and the same after the folder and its index move together.
fn photo_id(path: &Path, root: &Path) -> String {
    let canonical = path.canonicalize().unwrap_or_else(|_| path.to_path_buf());
    canonical.strip_prefix(root).unwrap_or(&canonical).display().to_string()
}

/// Ids of an index written before ids were stable (paths as typed, relative to where it ran)
/// renamed to [`photo_id`] where the file they name is still there; returns how many.
fn rename_to_stable_ids(store: &mut Store, root: &Path) -> Result<usize> {
    let ids: Vec<String> = store.index().ids().map(String::from).collect();
    let mut renamed = 0;
    for id in ids {
        let path = Path::new(&id);
        // A stable id relative to the root names a file there; an old one, relative to the
        // working folder or absolute, names the file where it stands.
        if root.join(path).exists() && path.is_relative() {
            continue;
        }
        let stable = photo_id(path, root);
        if stable != id && path.exists() && store.rename(&id, &stable)? {
            renamed += 1;
        }
    }
    Ok(renamed)
}

/// The store at `out` (an index file there is converted into one, the file kept beside;
/// emptied if its features are of another extraction than `features_id`), or a new one;
/// `packing`: the descriptor bits and keypoints kept asked for, which an existing index must
/// already have.
fn open_store(out: &Path, features_id: &str, packing: (Option<u8>, Option<usize>)) -> Result<Store> {
    let asked = |p: Packing| Packing {
        descriptor_bits: packing.0.unwrap_or(p.descriptor_bits),
        keypoints: packing.1.unwrap_or(p.keypoints),
    };
    let mut store = match (out.exists(), store::is_store(out)) {
        (true, true) => Store::open(out)?,
        (true, false) => convert_to_store(out)?,
        (false, _) => Store::create(out, asked(Packing::DEFAULT))?,
    };
    // Features of other weights or heads would not compare with new ones: start afresh.
    if let Err(e) = store.index().expect_features(features_id) {
        eprintln!("{}: {e} (doing so now: indexing every photo again)", out.display());
        store.clear()?;
    }
    let p = store.index().packing();
    if asked(p) != p {
        return Err(Error::InvalidArgument(format!(
            "{} keeps {} keypoints a photo with {}-bit descriptors: write a new index to change them",
            out.display(),
            p.keypoints,
            p.descriptor_bits
        )));
    }
    Ok(store)
}

/// An index file (of any version read) at `out` made into a store at the same path; the file
/// is kept as `<out>.v<version>`.
fn convert_to_store(out: &Path) -> Result<Store> {
    let index = Index::from_bytes(&read(out)?).map_err(|e| e.in_file(out))?;
    let version = index.read_version().unwrap_or(FORMAT_VERSION);
    let kept = PathBuf::from(format!("{}.v{version}", out.display()));
    let fresh = PathBuf::from(format!("{}.converting", out.display()));
    let _ = std::fs::remove_file(&fresh);
    Store::from_index(&fresh, &index)?;
    std::fs::rename(out, &kept).map_err(|e| Error::write(&kept, e))?;
    std::fs::rename(&fresh, out).map_err(|e| Error::write(out, e))?;
    let p = index.packing();
    eprintln!(
        "{}: an index file of format version {version}, converted to a store of {} photos ({} strongest keypoints, \
         {}-bit descriptors); the file is kept as {}",
        out.display(),
        index.len(),
        p.keypoints,
        p.descriptor_bits,
        kept.display()
    );
    Store::open(out)
}

/// `index DIR... --out FILE`; `packing`: the descriptor bits and keypoints kept asked for.
pub fn index(model: &Ur2kid, dirs: &[PathBuf], out: &Path, packing: (Option<u8>, Option<usize>)) -> Result<usize> {
    let features_id = model.features_id(model.config());
    let mut store = open_store(out, &features_id, packing)?;
    let mut files = Vec::new();
    for dir in dirs {
        photos_under(dir, &mut files)?;
    }
    let own = out.canonicalize().ok();
    files.retain(|p| p.canonicalize().ok() != own);
    let root = index_root(out)?;
    let renamed = rename_to_stable_ids(&mut store, &root)?;
    if renamed > 0 {
        eprintln!("{}: {renamed} photos renamed to ids relative to {}", out.display(), root.display());
    }
    let todo: Vec<(PathBuf, String, u64)> = files
        .into_iter()
        .filter_map(|p| {
            let s = stamp(&std::fs::metadata(&p).ok()?);
            let id = photo_id(&p, &root);
            (store.index().stamp(&id) != Some(s)).then_some((p, id, s))
        })
        .collect();
    eprintln!("{} photos in the index, {} new or changed files", store.index().len(), todo.len());
    let started = std::time::Instant::now();
    let (mut added, mut passed, mut bad) = (0, 0, 0);
    let mut k = 0;
    extract_all(model, &todo, |i, features| {
        let (path, id, s) = &todo[i];
        match features {
            // Each photo is committed as it is done: an interrupted run resumes after it.
            Ok(f) => {
                store.add(&[(id, &f.sparse, *s)], model.config(), &features_id)?;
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
        k += 1;
        let rate = k as f64 / started.elapsed().as_secs_f64();
        let left = (todo.len() - k) as f64 / rate;
        eprint!("\rindexing {k}/{} ({rate:.1} photos/s, {} left)   ", todo.len(), duration(left));
        Ok(())
    })?;
    if added > 0 {
        store.compact()?;
    }
    let seconds = started.elapsed().as_secs_f64();
    if !todo.is_empty() {
        eprintln!("\n{} files in {} ({:.1} photos/s)", todo.len(), duration(seconds), todo.len() as f64 / seconds);
    }
    let n = store.index().len();
    println!("{}: {n} photos ({added} added, {bad} bad, {passed} not photos)", out.display());
    Ok(bad)
}

/// Photos extracted at once, at most: each takes about 110 MB.
const MAX_EXTRACTORS: usize = 4;

/// Decodes and extracts the photos of `todo` on threads of their own (one decoding, then an
/// extractor per core, at most [`MAX_EXTRACTORS`], each on its own share of the cores), and
/// gives each photo's features to `done` on this thread, by its place in `todo`, as they come
/// (not in order). One photo on each core keeps them all busy, where one photo on all of them
/// left a third of the second idle (the network's serial parts): 1.3x the photos a second on
/// two cores (docs/benchmarks.md). At most two photos wait at each step, so memory stays
/// bounded; an error of `done` stops the rest.
fn extract_all(
    model: &Ur2kid,
    todo: &[(PathBuf, String, u64)],
    mut done: impl FnMut(usize, Result<Features>) -> Result<()>,
) -> Result<()> {
    use std::sync::{Arc, Mutex, mpsc};
    let max_pixels = model.config().max_pixels;
    std::thread::scope(|scope| {
        let (decoded, to_extract) = mpsc::sync_channel(2);
        scope.spawn(move || {
            for (i, (path, ..)) in todo.iter().enumerate() {
                if decoded.send((i, ur2kid::image::open_with(path, max_pixels))).is_err() {
                    break;
                }
            }
        });
        // Shared by the extractors, and dropped with the last of them: the decoder then stops.
        let to_extract = Arc::new(Mutex::new(to_extract));
        let (extracted, results) = mpsc::sync_channel(2);
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let extractors = cores.min(MAX_EXTRACTORS);
        for _ in 0..extractors {
            let (to_extract, extracted) = (to_extract.clone(), extracted.clone());
            // The network's parallel loops (rayon's) run on this extractor's own threads.
            let pool = rayon::ThreadPoolBuilder::new().num_threads(cores / extractors).build();
            let pool = pool.map_err(|e| Error::Backend(format!("a thread pool for extraction: {e}")))?;
            scope.spawn(move || {
                loop {
                    let next = to_extract.lock().unwrap_or_else(|e| e.into_inner()).recv();
                    let Ok((i, img)) = next else { break };
                    let features = pool.install(|| img.and_then(|img| pollster::block_on(model.extract(&img))));
                    if extracted.send((i, features)).is_err() {
                        break;
                    }
                }
            });
        }
        drop((to_extract, extracted));
        for (i, features) in results {
            done(i, features)?;
        }
        Ok(())
    })
}

/// `export STORE --out FILE`: the index file a page opens over HTTP (written beside, then
/// moved into place).
pub fn export(store: &Path, out: &Path) -> Result<usize> {
    check_output(out, &[store])?;
    let store = Store::open(store)?;
    let partial = out.with_extension("partial");
    let file = std::fs::File::create(&partial).map_err(|e| Error::write(&partial, e))?;
    let mut w = std::io::BufWriter::new(file);
    let written = store.export(&mut w, &partial).and_then(|()| {
        use std::io::Write;
        w.flush().map_err(|e| Error::write(&partial, e))
    });
    if let Err(e) = written {
        let _ = std::fs::remove_file(&partial);
        return Err(e);
    }
    drop(w);
    std::fs::rename(&partial, out).map_err(|e| Error::write(out, e))?;
    let bytes = std::fs::metadata(out).map_err(|e| Error::io(out, e))?.len();
    println!("{}: {} photos, {:.1} MB", out.display(), store.index().len(), bytes as f64 / 1e6);
    Ok(0)
}

/// `extract --out-dir DIR IMG...`; returns how many photos were bad.
pub fn extract_batch(cli: &Cli, pairs: &Pairs, paths: &[PathBuf], dir: &Path) -> Result<usize> {
    let outputs = batch_outputs(paths, dir)?;
    let model = load(cli, pairs)?;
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
    Ok(bad)
}

/// `extract IMG OUT.json`.
pub fn extract_one(cli: &Cli, pairs: &Pairs, paths: &[PathBuf]) -> Result<usize> {
    let [img, out] = paths else {
        return Err(Error::InvalidArgument("expected IMG OUT.json, or --out-dir DIR IMG...".into()));
    };
    check_output(out, &[img])?;
    let model = load(cli, pairs)?;
    let (f, _) = extract(&model, img)?;
    write_json(out, &FeaturesFile::from(&f))?;
    Ok(0)
}

/// `match A B [--json OUT] [--viz OUT]`: photos or features files.
pub fn match_pair(
    cli: &Cli,
    pairs: &Pairs,
    (a, b): (&Path, &Path),
    json: Option<&Path>,
    [viz, warp]: [Option<&Path>; 2],
) -> Result<usize> {
    for out in json.iter().chain(&viz).chain(&warp) {
        check_output(out, &[a, b])?;
    }
    let model = load(cli, pairs)?;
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
    print_match(&vm, [&fa, &fb]);
    if let Some(path) = json {
        let out = MatchFile::new(&vm, [&fa, &fb]);
        write_json(path, &out)?;
    }
    if let Some(path) = viz {
        let (Some(ia), Some(ib)) = (&ia, &ib) else {
            return Err(Error::InvalidArgument("--viz needs both photos, not features".into()));
        };
        draw_match(&vm, (ia, ib), path)?;
    }
    if let Some(path) = warp {
        let (Some(ia), Some(ib)) = (&ia, &ib) else {
            return Err(Error::InvalidArgument("--warp needs both photos, not features".into()));
        };
        let h = match (&vm.result.model_kind, vm.result.model) {
            (ur2kid::geometry::GeometryModel::Homography, Some(h)) => h,
            (ur2kid::geometry::GeometryModel::Homography, None) => {
                return Err(Error::InvalidArgument("--warp: no homography was verified for this pair".into()));
            }
            _ => return Err(Error::InvalidArgument("--warp needs a homography: match with --model homography".into())),
        };
        let warped = ur2kid::image::warp::warp_homography(ib, &h, [ia.width(), ia.height()])?;
        write_image(&ur2kid::viz::draw_warp(ia, &warped), path)?;
    }
    Ok(0)
}

fn print_match(vm: &ViewMatch, [fa, fb]: [&Features; 2]) {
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
}

fn draw_match(vm: &ViewMatch, (ia, ib): (&image::RgbImage, &image::RgbImage), path: &Path) -> Result<()> {
    let r = &vm.result;
    let lines: Vec<_> = r
        .matches
        .iter()
        .zip(&r.points1)
        .zip(&r.inliers)
        .map(|((&[i, _], &q), &inl)| (vm.a.keypoints[i as usize], q, inl))
        .collect();
    let canvas = ur2kid::viz::draw_matches(ia, ib, &lines, ia.height().max(ib.height()).min(800), false);
    write_image(&canvas, path)
}

/// Writes a drawing as the format its name says (.png, .jpg).
fn write_image(canvas: &image::RgbImage, path: &Path) -> Result<()> {
    let format = image::ImageFormat::from_path(path)
        .map_err(|_| Error::InvalidArgument(format!("{}: name a .png or .jpg file", path.display())))?;
    let mut encoded = std::io::Cursor::new(Vec::new());
    canvas.write_to(&mut encoded, format).map_err(|e| Error::InvalidArgument(format!("{}: {e}", path.display())))?;
    write_file(path, encoded.get_ref())
}

/// `search INDEX QUERY [--top N] [--rerank N] [--json OUT]`.
pub fn search(
    cli: &Cli,
    pairs: &Pairs,
    (index, query): (&Path, &Path),
    (top, rerank): (usize, usize),
    json: Option<&Path>,
) -> Result<usize> {
    if let Some(out) = json {
        check_output(out, &[index, query])?;
    }
    let root = index_root(index)?;
    // Opened before the network loads, so that a bad index fails at once.
    enum Opened {
        Store(Store),
        File(Index),
    }
    let opened = match store::is_store(index) {
        true => Opened::Store(Store::open(index)?),
        false => Opened::File(Index::from_bytes(&read(index)?).map_err(|e| e.in_file(index))?),
    };
    let model = load(cli, pairs)?;
    let (q, _) = extract(&model, query)?;
    let hits = match &opened {
        Opened::Store(store) => {
            let (hits, skipped) = pollster::block_on(store.search_and_rerank(&model, &q.sparse, top, rerank))?;
            for e in skipped {
                eprintln!("ur2kid: not re-ranked: {e}");
            }
            hits
        }
        Opened::File(file) => pollster::block_on(file.search_and_rerank(&model, &q.sparse, top, rerank))?,
    };
    let mut results = Vec::new();
    for (rank, h) in hits.iter().enumerate() {
        let inliers = h.inliers.map_or("-".to_string(), |n| n.to_string());
        // Ids are relative to the index's folder: the path is where the photo is now.
        let path = root.join(&h.id).display().to_string();
        println!("{:>3}  {:.3}  {inliers:>5}  {path}", rank + 1, h.score);
        results.push(serde_json::json!({
            "id": h.id, "path": path, "score": h.score, "inliers": h.inliers, "reranked": h.inliers.is_some(),
        }));
    }
    if let Some(path) = json {
        write_json(path, &serde_json::json!({ "results": results }))?;
    }
    Ok(0)
}

/// `classify IMG`: the top five ImageNet classes.
pub fn classify(cli: &Cli, pairs: &Pairs, image: &Path) -> Result<usize> {
    let model = load(cli, pairs)?;
    let head_path = weights_path(cli, &weights::classifier_file(model.variant()))
        .with_file_name(weights::classifier_file(model.variant()));
    let head = weights::load_classifier(&read(&head_path)?, model.variant(), model.device())?;
    let img = ur2kid::image::open_with(image, model.config().max_pixels)?;
    let top = pollster::block_on(ur2kid::classify::top_k(&model, &head, &img, 5))?;
    for (class, p) in top {
        println!("{class}\t{p:.3}");
    }
    Ok(0)
}

/// `train`: the heads, trained on a photo collection.
pub fn train(cli: &Cli, pairs: &Pairs, config: &ur2kid::train::TrainConfig) -> Result<usize> {
    let mut extraction = ur2kid::Config::default();
    extraction.apply(pairs.iter().cloned())?;
    extraction.validate()?;
    let config = ur2kid::train::TrainConfig { b2_weight: extraction.b2_weight, ..config.clone() };
    let report =
        ur2kid::train::run(&config, &device(cli)?, weights_path(cli, &weights::backbone_file(Variant::Lite0)))?;
    println!("{report}");
    Ok(0)
}

/// `calibrate`: the same-place verdict of a heads file, calibrated again.
pub fn calibrate(
    cli: &Cli,
    (data, out, log_dir): (&Path, &Path, &Path),
    pairs: usize,
    whiten: Option<f64>,
) -> Result<usize> {
    let heads = match &cli.heads {
        Some(path) => read(path)?,
        None => ur2kid::heads::shipped(Variant::Lite0)
            .ok_or_else(|| Error::InvalidArgument("no heads shipped for lite0: name a file with --heads".into()))?
            .to_vec(),
    };
    let backbone = weights_path(cli, &weights::backbone_file(Variant::Lite0));
    let (bytes, report) =
        ur2kid::train::recalibrate(&heads, (data, log_dir), (pairs, whiten), &device(cli)?, &backbone)?;
    write_file(out, &bytes)?;
    println!("{report}\nwrote {} ({:.2} MB)", out.display(), bytes.len() as f64 / 1e6);
    Ok(0)
}

/// `convert CHECKPOINT`: PyTorch weights into this crate's files.
pub fn convert(checkpoint: &Path, variant: &str, out_dir: &Path) -> Result<usize> {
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
    Ok(0)
}
