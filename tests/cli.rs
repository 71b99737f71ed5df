//! The `ur2kid` binary: JSON output and clean failures (exit 2, one line, no panic trace).

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::ur2kid;

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("ur2kid-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn assert_clean_failure(out: &Output, what: &str) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{what}: {stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "{what}: one line expected: {stderr}");
    assert!(stderr.starts_with("ur2kid: ") && !stderr.contains("panicked"), "{what}: {stderr}");
}

#[test]
fn extract_writes_the_documented_json() {
    let img = common::data("homography/oxford-affine/ubc/img1.png");
    let out = tmp("ubc1.json");
    let run = ur2kid(&[
        "extract",
        img.to_str().unwrap(),
        out.to_str().unwrap(),
        "--max-keypoints",
        "300",
        "--max-size",
        "512",
    ]);
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!((v["width"].as_u64(), v["height"].as_u64()), (Some(800), Some(640)));
    let kps = v["keypoints"].as_array().unwrap();
    assert!(kps.len() > 100 && kps.len() <= 300, "{}", kps.len());
    assert_eq!(v["scores"].as_array().unwrap().len(), kps.len());
    let desc = v["descriptors"].as_array().unwrap();
    assert_eq!(desc.len(), kps.len());
    let d0: Vec<f64> = desc[0].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    assert!((d0.iter().map(|x| x * x).sum::<f64>() - 1.0).abs() < 1e-3, "unit descriptors");
    assert!(!v["global"].as_array().unwrap().is_empty());
    // Keypoints are in original pixels although the network saw 512x416.
    assert!(kps.iter().any(|k| k[0].as_f64().unwrap() > 600.0));
}

#[test]
fn extract_many_into_a_folder_and_match_with_json_and_viz() {
    let a = common::data("homography/oxford-affine/graf/img1.png");
    let b = common::data("homography/oxford-affine/graf/img2.png");
    let dir = tmp("many");
    let run = ur2kid(&[
        "extract",
        "--out-dir",
        dir.to_str().unwrap(),
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        "--max-size",
        "512",
    ]);
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    assert!(dir.join("img1.json").exists() && dir.join("img2.json").exists());

    let (json, viz) = (tmp("match.json"), tmp("match.png"));
    let run = ur2kid(&[
        "match",
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        "--model",
        "homography",
        "--json",
        json.to_str().unwrap(),
        "--viz",
        viz.to_str().unwrap(),
    ]);
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let matches = v["matches"].as_array().unwrap();
    assert_eq!(v["inliers"].as_array().unwrap().len(), matches.len());
    assert!(v["num_inliers"].as_u64().unwrap() > 100);
    assert!(v["mutual_inliers"].as_u64().unwrap() <= v["num_inliers"].as_u64().unwrap());
    assert_eq!(v["model"].as_array().unwrap().len(), 9);
    assert!(v["retrieval_score"].as_f64().unwrap() > 0.0);
    assert_eq!(v["same_place"].as_bool(), Some(true), "graf 1 and 2 are one wall");
    assert!(v["keypoints0"].as_array().unwrap().len() > 100);
    let drawn = image::open(&viz).unwrap();
    assert!(drawn.width() > drawn.height(), "side by side");
}

#[test]
fn bad_input_exits_2_with_one_line() {
    let good = common::data("homography/oxford-affine/graf/img1.png");
    let good = good.to_str().unwrap();
    let corrupt = tmp("corrupt.jpg");
    std::fs::write(&corrupt, b"\xff\xd8\xff\xe0 garbage that is no jpeg").unwrap();
    let truncated = tmp("truncated.png");
    let png = std::fs::read(good).unwrap();
    std::fs::write(&truncated, &png[..png.len() / 3]).unwrap();
    let text = tmp("notes.txt");
    std::fs::write(&text, "just some text").unwrap();
    let tiny = tmp("tiny.png");
    image::RgbImage::new(4, 4).save(&tiny).unwrap();
    let empty = tmp("empty.png");
    std::fs::write(&empty, b"").unwrap();
    let huge = tmp("huge.png");
    let mut header = png.clone();
    header[16..24].copy_from_slice(&[0, 1, 0x86, 0xa0, 0, 1, 0x86, 0xa0]);
    std::fs::write(&huge, &header).unwrap();
    let out = tmp("out.json");
    let out = out.to_str().unwrap();
    for (what, path) in [
        ("missing", Path::new("/nonexistent/photo.jpg")),
        ("corrupt", corrupt.as_path()),
        ("truncated", truncated.as_path()),
        ("text", text.as_path()),
        ("tiny", tiny.as_path()),
        ("empty", empty.as_path()),
        ("huge", huge.as_path()),
    ] {
        assert_clean_failure(&ur2kid(&["extract", path.to_str().unwrap(), out]), what);
        assert_clean_failure(&ur2kid(&["match", good, path.to_str().unwrap()]), what);
    }
    for (flag, value) in [
        ("--local-stride", "5"),
        ("--model", "affine"),
        ("--max-keypoints", "0"),
        ("--max-size", "20000"),
        ("--threshold", "NaN"),
        ("--threshold", "-1"),
        ("--ratio", "2"),
        ("--ratio", "NaN"),
        ("--descriptor", "sift"),
        ("--groups", "0"),
    ] {
        let run = ur2kid(&["match", good, good, flag, value]);
        assert_clean_failure(&run, &format!("{flag} {value}"));
        assert!(String::from_utf8_lossy(&run.stderr).contains(&flag[2..]), "{flag}: the message names the option");
    }
    let missing_weights = Command::new(env!("CARGO_BIN_EXE_ur2kid"))
        .args(["extract", good, out, "--weights", "/nonexistent/weights.bpk"])
        .output()
        .unwrap();
    assert_clean_failure(&missing_weights, "missing weights");
    assert!(String::from_utf8_lossy(&missing_weights.stderr).contains("fetch-weights"));
    let garbage = tmp("garbage.bpk");
    std::fs::write(&garbage, b"garbage").unwrap();
    let bad_weights = Command::new(env!("CARGO_BIN_EXE_ur2kid"))
        .args(["extract", good, out, "--weights", garbage.to_str().unwrap()])
        .output()
        .unwrap();
    assert_clean_failure(&bad_weights, "corrupt weights");
}

#[test]
fn index_skips_what_is_not_a_photo_resumes_and_search_writes_json() {
    let dir = tmp("collection");
    let nested = dir.join("more");
    std::fs::create_dir_all(&nested).unwrap();
    for (name, to) in [("sacre_coeur2.jpg", &dir), ("dsc_0410.jpg", &nested), ("dsc_0411.jpg", &nested)] {
        std::fs::copy(common::data(&format!("pairs/{name}")), to.join(name)).unwrap();
    }
    std::fs::write(dir.join("notes.txt"), "not a photo").unwrap();
    let index = tmp("photos.idx");
    let _ = std::fs::remove_file(&index);
    let args = ["index", dir.to_str().unwrap(), "--out", index.to_str().unwrap(), "--max-size", "640"];
    let first = ur2kid(&args);
    let stderr = String::from_utf8_lossy(&first.stderr);
    assert!(first.status.success(), "{stderr}");
    assert!(stderr.contains("skipped, not a photo: ") && stderr.contains("notes.txt"), "{stderr}");
    assert!(stderr.contains("\n4 files in ") && stderr.contains(" left)") && stderr.contains(" photos/s)"), "{stderr}");
    assert!(String::from_utf8_lossy(&first.stdout).contains("3 photos (3 added, 0 bad, 1 not photos)"));
    assert!(ur2kid::retrieval::store::is_store(&index), "the index is a store");
    // Nothing changed: only the file that is not a photo is tried again.
    let again = ur2kid(&args);
    assert!(String::from_utf8_lossy(&again.stdout).contains("3 photos (0 added, 0 bad, 1 not photos)"), "{again:?}");
    // The same folder named another way: the same ids, nothing indexed again.
    let other_name = dir.join("more/..");
    let renamed = [&["index", other_name.to_str().unwrap()][..], &args[2..]].concat();
    let again = ur2kid(&renamed);
    assert!(String::from_utf8_lossy(&again.stdout).contains("3 photos (0 added, 0 bad, 1 not photos)"), "{again:?}");

    let json = tmp("search.json");
    let query = common::data("pairs/sacre_coeur1.jpg");
    let search = ur2kid(&[
        "search",
        index.to_str().unwrap(),
        query.to_str().unwrap(),
        "--top",
        "2",
        "--rerank",
        "3",
        "--json",
        json.to_str().unwrap(),
        "--max-size",
        "640",
    ]);
    assert!(search.status.success(), "{}", String::from_utf8_lossy(&search.stderr));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let results = v["results"].as_array().unwrap();
    assert_eq!(results.len(), 2);
    assert!(results[0]["path"].as_str().unwrap().ends_with("sacre_coeur2.jpg"), "{v}");
    // Ids are relative to the index's folder, so the two can move together.
    assert_eq!(results[0]["id"], "collection/sacre_coeur2.jpg", "{v}");
    assert!(results.iter().all(|r| r["reranked"] == true && r["inliers"].is_u64()), "{v}");

    // Another block weight makes other features: the index is built again, and a search with
    // the settings it was built with before is refused.
    let reweighed = ur2kid(&[&args[..], &["--b2-weight", "0.5"]].concat());
    let stderr = String::from_utf8_lossy(&reweighed.stderr);
    assert!(reweighed.status.success(), "{stderr}");
    assert!(stderr.contains("another extraction") && stderr.contains("indexing every photo again"), "{stderr}");
    assert!(String::from_utf8_lossy(&reweighed.stdout).contains("3 photos (3 added, 0 bad, 1 not photos)"));
    let stale = ur2kid(&["search", index.to_str().unwrap(), query.to_str().unwrap(), "--max-size", "640"]);
    assert_clean_failure(&stale, "search with other features");
    assert!(String::from_utf8_lossy(&stale.stderr).contains("another extraction"));

    // A damaged index is one clear line, not a panic.
    let bytes = std::fs::read(&index).unwrap();
    std::fs::write(&index, &bytes[..bytes.len() / 3]).unwrap();
    let broken = ur2kid(&["search", index.to_str().unwrap(), query.to_str().unwrap()]);
    assert_clean_failure(&broken, "truncated index");
    assert!(String::from_utf8_lossy(&broken.stderr).contains("truncated"));
}

/// `ur2kid index` killed (SIGKILL) at several points of a run: the store opens each time, keeps
/// every photo committed before, and the next run indexes only the rest.
#[cfg(unix)]
#[test]
fn a_killed_index_run_resumes_and_an_index_file_is_converted_and_exported() {
    use std::io::Read;
    let dir = tmp("killed");
    std::fs::create_dir_all(&dir).unwrap();
    let mut photos: Vec<PathBuf> = std::fs::read_dir(common::data("train/places/british-museum"))
        .unwrap()
        .chain(std::fs::read_dir(common::data("train/places/cyprus-ruins")).unwrap())
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "jpg"))
        .collect();
    photos.sort();
    photos.truncate(20);
    assert_eq!(photos.len(), 20, "20 training photos");
    for (k, p) in photos.iter().enumerate() {
        std::fs::copy(p, dir.join(format!("{k:02}.jpg"))).unwrap();
    }
    let store = tmp("killed.idx");
    let _ = std::fs::remove_file(&store);
    let weights = common::weights_dir().join("ur2kid-lite0.bpk");
    let args =
        ["index", dir.to_str().unwrap(), "--out", store.to_str().unwrap(), "--weights", weights.to_str().unwrap()];
    let mut done = 0;
    for kill_after in [1, 4, 9] {
        let mut child = Command::new(env!("CARGO_BIN_EXE_ur2kid"))
            .args(args)
            .stderr(std::process::Stdio::piped())
            .stdout(std::process::Stdio::null())
            .spawn()
            .unwrap();
        // Killed as soon as the run says it has done `kill_after` photos in all.
        let (mut stderr, mut seen) = (child.stderr.take().unwrap(), String::new());
        let mut buf = [0u8; 256];
        let mark = format!("indexing {}/", kill_after - done);
        while !seen.contains(&mark) {
            let n = stderr.read(&mut buf).unwrap();
            assert!(n > 0, "the run ended before {mark:?}: {seen}");
            seen.push_str(&String::from_utf8_lossy(&buf[..n]));
        }
        child.kill().unwrap(); // SIGKILL on Unix
        child.wait().unwrap();
        let opened = ur2kid::retrieval::store::Store::open(&store).expect("the killed run's store opens");
        let n = opened.index().len();
        assert!(n >= kill_after && n <= 20, "killed after {kill_after}: {n} photos kept");
        for id in opened.index().ids().collect::<Vec<_>>() {
            opened.record(id).expect("every kept photo has its whole record");
        }
        done = n;
    }
    let last = ur2kid(&args[..4]);
    let stderr = String::from_utf8_lossy(&last.stderr);
    assert!(stderr.contains(&format!("{done} photos in the index, {} new or changed files", 20 - done)), "{stderr}");
    assert!(String::from_utf8_lossy(&last.stdout).contains(&format!("20 photos ({} added", 20 - done)), "{stderr}");

    // Exported as the file a page opens; that file given to `index` becomes a store again,
    // kept beside; both search alike.
    let file = tmp("killed.ur2kid");
    let export = ur2kid(&["export", store.to_str().unwrap(), "--out", file.to_str().unwrap()]);
    assert!(export.status.success(), "{}", String::from_utf8_lossy(&export.stderr));
    let bytes = std::fs::read(&file).unwrap();
    assert_eq!(ur2kid::retrieval::Index::from_bytes(&bytes).unwrap().len(), 20);
    let query = dir.join("03.jpg");
    let search = |index: &Path| {
        let out = ur2kid(&["search", index.to_str().unwrap(), query.to_str().unwrap(), "--top", "3"]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8(out.stdout).unwrap()
    };
    let from_store = search(&store);
    assert!(from_store.lines().next().unwrap().ends_with("03.jpg"), "{from_store}");
    assert_eq!(search(&file), from_store);
    let converted = ur2kid(&["index", dir.to_str().unwrap(), "--out", file.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&converted.stderr);
    assert!(stderr.contains("format version 3, converted to a store of 20 photos"), "{stderr}");
    assert!(String::from_utf8_lossy(&converted.stdout).contains("20 photos (0 added"), "{stderr}");
    assert_eq!(std::fs::read(tmp("killed.ur2kid.v3")).unwrap(), bytes, "the old file kept");
    assert!(ur2kid::retrieval::store::is_store(&file));
    assert_eq!(search(&file), from_store);
}

#[test]
fn match_with_views_says_which_view_runs() {
    let a = common::data("homography/oxford-affine/graf/img1.png");
    let b = common::data("homography/oxford-affine/graf/img2.png");
    let schedule = r#"[{"kind":"rotate","degrees":90},{"kind":"zoom","factor":0.5}]"#;
    let (a, b) = (a.to_str().unwrap(), b.to_str().unwrap());
    let args = ["match", a, b, "--max-size", "320", "--views", "thorough", "--views-budget", "0"];
    let run = ur2kid(&[&args[..], &["--views-schedule", schedule]].concat());
    let (stdout, stderr) = (String::from_utf8_lossy(&run.stdout), String::from_utf8_lossy(&run.stderr));
    assert!(run.status.success(), "{stderr}");
    let lines: Vec<&str> = stderr.lines().filter(|l| l.starts_with("view ")).collect();
    assert_eq!(lines.len(), 2, "{stderr}");
    assert!(
        lines[0].starts_with("view 1/2: rotate 90° (") && lines[1].starts_with("view 2/2: zoom 0.5x ("),
        "{stderr}"
    );
    assert!(stdout.contains("views: 2 tried"), "{stdout}");
}

/// `match --warp`: photo A, photo B warped onto it by the verified homography, and the blend;
/// the warped B looks like A where it covers it (much more than B itself does), and a pair
/// verified with a fundamental matrix is refused with a message.
#[test]
fn match_draws_b_warped_onto_a() {
    let (a, b) = (
        common::data("homography/oxford-affine/graf/img1.png"),
        common::data("homography/oxford-affine/graf/img3.png"),
    );
    let out = tmp("warp.png");
    let run = ur2kid(&[
        "match".as_ref(),
        a.as_os_str(),
        b.as_os_str(),
        "--model".as_ref(),
        "homography".as_ref(),
        "--warp".as_ref(),
        out.as_os_str(),
    ]);
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let drawn = image::open(&out).unwrap().to_rgb8();
    let (ia, ib) = (image::open(&a).unwrap().to_rgb8(), image::open(&b).unwrap().to_rgb8());
    let w = ia.width();
    assert_eq!((drawn.width(), drawn.height()), (3 * w, ia.height()));
    // Mean absolute difference from A over the pixels the warped B covers, and of B as it is.
    let (mut warped_diff, mut raw_diff, mut covered) = (0f64, 0f64, 0usize);
    for (x, y, p) in ia.enumerate_pixels() {
        let q = drawn.get_pixel(w + x, y);
        if q.0 != [0, 0, 0] && x < ib.width() && y < ib.height() {
            let d = |u: &image::Rgb<u8>| (0..3).map(|c| (p[c] as f64 - u[c] as f64).abs()).sum::<f64>() / 3.0;
            warped_diff += d(q);
            raw_diff += d(ib.get_pixel(x, y));
            covered += 1;
        }
    }
    let n = covered as f64;
    assert!(n > 0.6 * (w * ia.height()) as f64, "the warped B covers {covered} pixels");
    assert!(warped_diff / n < 0.5 * raw_diff / n, "warped {:.1} against as it is {:.1}", warped_diff / n, raw_diff / n);
    let refused = ur2kid(&["match".as_ref(), a.as_os_str(), b.as_os_str(), "--warp".as_ref(), out.as_os_str()]);
    assert_clean_failure(&refused, "warp with a fundamental matrix");
    assert!(String::from_utf8_lossy(&refused.stderr).contains("--model homography"));
}
