//! The bad-input corpus (`tests/corpus/cases.rs`) through the library and the CLI: every case
//! gives its documented outcome, with no panic, hang or unbounded memory; batches finish the
//! good inputs and report each bad one. Needs the weights.

#[path = "corpus/cases.rs"]
mod cases;
mod common;

use std::os::unix::fs::FileTypeExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::ur2kid;
use std::sync::OnceLock;

use cases::{Case, Expect};

fn corpus() -> &'static (PathBuf, Vec<Case>) {
    static CORPUS: OnceLock<(PathBuf, Vec<Case>)> = OnceLock::new();
    CORPUS.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("ur2kid-corpus-{}", std::process::id()));
        let cases = cases::write(&dir).expect("write the corpus");
        (dir, cases)
    })
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("ur2kid-corpus-out-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// Peak resident memory of the finished child processes so far, in bytes.
fn children_peak_bytes() -> u64 {
    let mut usage = std::mem::MaybeUninit::<libc::rusage>::zeroed();
    // SAFETY: getrusage fills the struct it is given.
    unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, usage.as_mut_ptr()) };
    // SAFETY: zeroed, then filled by getrusage: every field is initialised.
    unsafe { usage.assume_init() }.ru_maxrss as u64 * 1024
}

#[test]
fn the_library_gives_every_case_its_outcome() {
    let model = common::model();
    let mut wrong = Vec::new();
    for case in &corpus().1 {
        let result = ur2kid::image::decode(&case.bytes).and_then(|img| pollster::block_on(model.extract(&img)));
        match (&case.expect, result) {
            (Expect::Ok { width, height, min_keypoints, max_keypoints }, Ok(f)) => {
                let s = &f.sparse;
                if (s.width, s.height) != (*width, *height) || !(*min_keypoints..=*max_keypoints).contains(&s.len()) {
                    wrong.push(format!(
                        "{}: {}x{} with {} keypoints; expected {width}x{height} with {min_keypoints}..={max_keypoints}",
                        case.name,
                        s.width,
                        s.height,
                        s.len()
                    ));
                }
                if s.global.iter().any(|v| !v.is_finite()) {
                    wrong.push(format!("{}: a global descriptor that is not finite", case.name));
                }
            }
            (Expect::Ok { .. }, Err(e)) => wrong.push(format!("{}: expected features, got: {e}", case.name)),
            (Expect::Error { reason }, Err(e)) if e.to_string().contains(reason) && !e.to_string().is_empty() => {}
            (Expect::Error { reason }, other) => wrong.push(format!(
                "{}: expected an error saying {reason:?}, got {:?}",
                case.name,
                other.map(|f| f.sparse.len())
            )),
            (Expect::Either, Err(e)) if e.to_string().trim().is_empty() => {
                wrong.push(format!("{}: an error with no message", case.name))
            }
            (Expect::Either, _) => {}
        }
    }
    assert!(wrong.is_empty(), "{} of {} cases wrong:\n{}", wrong.len(), corpus().1.len(), wrong.join("\n"));
}

#[test]
fn extract_into_a_folder_finishes_the_good_photos_and_reports_each_bad_one() {
    let (dir, cases) = corpus();
    let out_dir = tmp("batch");
    let mut args: Vec<&std::ffi::OsStr> = vec!["extract".as_ref(), "--out-dir".as_ref(), out_dir.as_os_str()];
    let paths: Vec<PathBuf> = cases.iter().map(|c| dir.join(&c.name)).collect();
    args.extend(paths.iter().map(|p| p.as_os_str()));
    let run = ur2kid(&args);
    let err = stderr(&run);
    assert_eq!(run.status.code(), Some(3), "some inputs are bad: exit 3\n{err}");
    assert!(!err.contains("panicked") && !err.contains("internal error"), "{err}");
    for case in cases {
        let json = out_dir.join(format!("{}.json", Path::new(&case.name).file_stem().unwrap().to_string_lossy()));
        let reported =
            err.lines().filter(|l| l.starts_with(&format!("ur2kid: {}", dir.join(&case.name).display()))).count();
        match &case.expect {
            Expect::Ok { width, .. } => {
                assert_eq!(reported, 0, "{}: reported as bad\n{err}", case.name);
                let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).expect("written")).unwrap();
                assert_eq!(v["width"].as_u64(), Some(*width as u64), "{}", case.name);
            }
            Expect::Error { .. } => {
                assert_eq!(reported, 1, "{}: one line naming it expected\n{err}", case.name);
                assert!(!json.exists(), "{}: nothing is written for a bad photo", case.name);
            }
            Expect::Either => assert_eq!(reported == 0, json.exists(), "{}: written or reported, not both", case.name),
        }
    }
    let peak = children_peak_bytes();
    assert!(peak < 1 << 30, "the batch peaked at {} MB (budget 1 GB)", peak >> 20);
}

/// A 600 MB file that takes no disk: larger than any photo is read.
fn sparse_file() -> PathBuf {
    let path = tmp("sparse.jpg");
    std::fs::File::create(&path).unwrap().set_len(600 << 20).unwrap();
    path
}

#[test]
fn a_bad_input_fails_in_one_line_and_leaves_the_output_alone() {
    let (dir, _) = corpus();
    let fifo = tmp("a-pipe.jpg");
    if !fifo.exists() {
        assert!(Command::new("mkfifo").arg(&fifo).status().unwrap().success());
    }
    let bad: Vec<PathBuf> = [
        "bomb-65535-png.png",
        "bomb-16000-gif.gif",
        "truncated-50pct-jpg.jpg",
        "empty.jpg",
        "text.jpg",
        "tiny-1x5000.png",
        "scan.tiff",
    ]
    .iter()
    .map(|n| dir.join(n))
    .chain([fifo, PathBuf::from("/dev/zero"), dir.clone(), sparse_file()])
    .collect();
    let out = tmp("kept.json");
    for input in &bad {
        std::fs::write(&out, "good").unwrap();
        let run = ur2kid(&["extract".as_ref(), input.as_os_str(), out.as_os_str()]);
        let err = stderr(&run);
        assert_eq!(run.status.code(), Some(2), "{}: {err}", input.display());
        assert_eq!(err.trim().lines().count(), 1, "{}: one line: {err}", input.display());
        assert!(
            err.starts_with(&format!("ur2kid: cannot read {}", input.display()))
                || err.starts_with(&format!("ur2kid: {}:", input.display())),
            "{}: names the file: {err}",
            input.display()
        );
        assert_eq!(
            std::fs::read_to_string(&out).unwrap(),
            "good",
            "{}: the existing output is intact",
            input.display()
        );
    }
    // `match` with a bad second photo: the same line, and no JSON written.
    let good = dir.join("photo-jpg.jpg");
    for input in bad.iter().take(4) {
        std::fs::write(&out, "good").unwrap();
        let run = ur2kid(&["match".as_ref(), good.as_os_str(), input.as_os_str(), "--json".as_ref(), out.as_os_str()]);
        let err = stderr(&run);
        assert_eq!((run.status.code(), err.trim().lines().count()), (Some(2), 1), "match {}: {err}", input.display());
        assert!(err.contains(&input.display().to_string()), "match {}: names the file: {err}", input.display());
        assert_eq!(std::fs::read_to_string(&out).unwrap(), "good");
    }
    // A photo never becomes its own output, and a write into a missing folder fails cleanly.
    let photo = tmp("photo.jpg");
    std::fs::copy(dir.join("photo-jpg.jpg"), &photo).unwrap();
    let run = ur2kid(&["extract".as_ref(), photo.as_os_str(), photo.as_os_str()]);
    assert_eq!(run.status.code(), Some(2), "{}", stderr(&run));
    assert_eq!(std::fs::read(&photo).unwrap(), std::fs::read(dir.join("photo-jpg.jpg")).unwrap());
    let missing = tmp("no-such-folder").join("out.json");
    let run = ur2kid(&["extract".as_ref(), photo.as_os_str(), missing.as_os_str()]);
    assert!(stderr(&run).starts_with("ur2kid: cannot write"), "{}", stderr(&run));
    assert_eq!(run.status.code(), Some(2));
    // A full disk (/dev/full) is an error that says so; a device such as /dev/stdout is
    // written as it is, not replaced.
    let run = ur2kid(&["extract".as_ref(), photo.as_os_str(), "/dev/full".as_ref()]);
    assert_eq!(run.status.code(), Some(2), "{}", stderr(&run));
    assert!(stderr(&run).starts_with("ur2kid: cannot write /dev/full: No space left"), "{}", stderr(&run));
    let run = ur2kid(&["extract".as_ref(), photo.as_os_str(), "/dev/stdout".as_ref()]);
    assert!(run.status.success(), "{}", stderr(&run));
    let v: serde_json::Value = serde_json::from_slice(&run.stdout).expect("the features JSON on stdout");
    assert_eq!(v["width"].as_u64(), Some(640));
    assert!(std::fs::symlink_metadata("/dev/full").unwrap().file_type().is_char_device());
    // A link to a file: the file gets the JSON, the link stays.
    let (file, link) = (tmp("linked.json"), tmp("link.json"));
    let _ = std::fs::remove_file(&link);
    std::fs::write(&file, "old").unwrap();
    std::os::unix::fs::symlink(&file, &link).unwrap();
    assert!(ur2kid(&["extract".as_ref(), photo.as_os_str(), link.as_os_str()]).status.success());
    assert!(std::fs::symlink_metadata(&link).unwrap().file_type().is_symlink());
    assert!(std::fs::read_to_string(&file).unwrap().starts_with("{\"width\":640"));
    // Two photos that would write the same file: an error before any work.
    let alike = tmp("photo-jpg.png");
    std::fs::copy(dir.join("photo-jpg.jpg"), &alike).unwrap();
    let run = ur2kid(&[
        "extract".as_ref(),
        "--out-dir".as_ref(),
        tmp("alike").as_os_str(),
        dir.join("photo-jpg.jpg").as_os_str(),
        alike.as_os_str(),
    ]);
    assert!(stderr(&run).contains("would both write"), "{}", stderr(&run));
    assert!(!tmp("alike").join("photo-jpg.json").exists());
    // A drawing of a 16384x32 strip stays small.
    let viz = tmp("strip.png");
    let strip = dir.join("strip-16384x32.png");
    let run = ur2kid(&["match".as_ref(), strip.as_os_str(), good.as_os_str(), "--viz".as_ref(), viz.as_os_str()]);
    assert!(run.status.success(), "{}", stderr(&run));
    let (w, h) = image::image_dimensions(&viz).unwrap();
    assert!(w <= ur2kid::viz::MAX_WIDTH && h >= 1, "{w}x{h}");
    // Option values and unknown flags: one line each.
    for args in [["--threshold", "NaN"], ["--ratio", "2"], ["--max-pixels", "0"], ["--bogus", "1"]] {
        let mut all: Vec<&std::ffi::OsStr> = vec!["extract".as_ref(), photo.as_os_str(), out.as_os_str()];
        all.extend(args.iter().map(std::ffi::OsStr::new));
        let run = ur2kid(&all);
        assert_eq!(run.status.code(), Some(2), "{args:?}");
        assert_eq!(stderr(&run).trim().lines().count(), 1, "{args:?}: {}", stderr(&run));
    }
}

#[test]
fn index_and_search_go_past_bad_photos() {
    let (dir, cases) = corpus();
    let idx = tmp("corpus.idx");
    let _ = std::fs::remove_file(&idx);
    let run = ur2kid(&[
        "index".as_ref(),
        dir.as_os_str(),
        "--out".as_ref(),
        idx.as_os_str(),
        "--max-size".as_ref(),
        "320".as_ref(),
    ]);
    let err = stderr(&run);
    assert_eq!(run.status.code(), Some(3), "{err}");
    // An SVG is not named as a photo: it is passed over, not reported as bad.
    let errors = cases.iter().filter(|c| matches!(c.expect, Expect::Error { .. }) && !c.name.ends_with(".svg")).count();
    assert!(err.matches("ur2kid: ").count() >= errors, "every bad photo reported\n{err}");
    assert!(err.contains("skipped, not a photo") && err.contains("cases.json"), "{err}");
    let store = ur2kid::retrieval::store::Store::open(&idx).unwrap();
    let good = cases.iter().filter(|c| matches!(c.expect, Expect::Ok { .. })).count();
    assert!(store.index().len() >= good, "{} of {good} good photos indexed", store.index().len());
    drop(store);

    for name in ["truncated-50pct-png.png", "bomb-65535-jpg.jpg", "empty.jpg", "tiny-31x33.png", "phone.heic"] {
        let run = ur2kid(&["search".as_ref(), idx.as_os_str(), dir.join(name).as_os_str()]);
        let err = stderr(&run);
        assert_eq!((run.status.code(), err.trim().lines().count()), (Some(2), 1), "search {name}: {err}");
        assert!(err.contains(name), "search {name}: names the file: {err}");
    }
    let damaged = tmp("damaged.idx");
    let bytes = std::fs::read(&idx).unwrap();
    std::fs::write(&damaged, &bytes[..bytes.len() / 3]).unwrap();
    let run = ur2kid(&["search".as_ref(), damaged.as_os_str(), dir.join("photo-jpg.jpg").as_os_str()]);
    assert_eq!(run.status.code(), Some(2));
    assert!(stderr(&run).contains("truncated"), "{}", stderr(&run));
}
