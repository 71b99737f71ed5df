#!/usr/bin/env python3
"""OpenCV SIFT / ORB baselines for the homography-estimation benchmark.

Data: $UR2KID_DATA (default ../shared/data relative to the repo root)
  homography/oxford-affine/<seq>/img1..6.png + H1to{N}p   (8 seqs -> 40 pairs)
  homography/hpatches/v_dogman/1..6.png      + H_1_{N}    (5 pairs)
GT H maps img1 pixel coords (x right, y down, origin at the centre of the
top-left pixel) to imgN: p2 ~ H p1. Pairs are (1, N) for N = 2..6.

Protocol (shared with the Rust benchmark):
  * Images are read as grayscale at full resolution; at most 2048 keypoints
    per image (cv2.SIFT_create / cv2.ORB_create with nfeatures=2048).
  * Matching: mutual nearest neighbours only, no ratio test
    (cv2.BFMatcher(NORM_L2 for SIFT / NORM_HAMMING for ORB, crossCheck=True)).
  * MMA@t, t = 1..10: per pair, the share of matches whose img1 keypoint,
    projected by the GT H, lies within t px of its matched img2 keypoint
    (0 for a pair without matches); averaged over pairs.
  * HA@t, t = 1, 3, 5: H_est = cv2.findHomography(pts1, pts2, RANSAC, 3.0)
    (fewer than 4 matches or failure -> error = inf). Corner error = mean over
    the img1 corners (0,0), (w-1,0), (0,h-1), (w-1,h-1) of
    ||H_est c - H_gt c||; HA@t = share of pairs with error <= t.
  * Also: mean keypoints per image, mean matches per pair, and mean seconds
    per image for detectAndCompute (time.perf_counter, single process, OpenCV's
    default thread count; one untimed warm-up call per method). Each image is
    detected once and reused across its pairs.

With --curves DIR: the synthetic curves instead (turns, zoom, tilts of Oxford
photos, written by `cargo bench --bench views -- --curves --save DIR`): per
transform and size, the share of pairs whose homography's corners are within
3 px of the truth (HA@3 of that group), the same success as the Rust bench's.

Usage: python3 bench/opencv_baseline.py [--json OUT] [--curves DIR]
"""
import argparse
import json
import os
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DATA = Path(os.environ.get("UR2KID_DATA", ROOT / ".." / "shared" / "data"))
OXFORD_SEQS = ["bark", "bikes", "boat", "graf", "leuven", "trees", "ubc", "wall"]


def datasets():
    """{name: [(img1_path, imgN_path, H_gt), ...]}"""
    ox = DATA / "homography" / "oxford-affine"
    dog = DATA / "homography" / "hpatches" / "v_dogman"
    return {
        "oxford": [(ox / s / "img1.png", ox / s / f"img{n}.png", np.loadtxt(ox / s / f"H1to{n}p"))
                   for s in OXFORD_SEQS for n in range(2, 7)],
        "v_dogman": [(dog / "1.png", dog / f"{n}.png", np.loadtxt(dog / f"H_1_{n}"))
                     for n in range(2, 7)],
    }


def project(H, pts):
    p = np.c_[pts, np.ones(len(pts))] @ H.T
    return p[:, :2] / p[:, 2:]


def evaluate(method, pairs):
    det = cv2.SIFT_create(nfeatures=2048) if method == "SIFT" else cv2.ORB_create(nfeatures=2048)
    norm = cv2.NORM_L2 if method == "SIFT" else cv2.NORM_HAMMING
    matcher = cv2.BFMatcher(norm, crossCheck=True)
    cache, times = {}, []

    def features(path):
        if path not in cache:
            img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            assert img is not None, path
            if not cache and not times:
                det.detectAndCompute(img, None)  # warm-up, untimed
            t0 = time.perf_counter()
            kps, desc = det.detectAndCompute(img, None)
            times.append(time.perf_counter() - t0)
            cache[path] = (np.float64([k.pt for k in kps]).reshape(-1, 2), desc, img.shape)
        return cache[path]

    ts = np.arange(1, 11)
    mma, errs, n_matches = [], [], []
    for p1, p2, H in pairs:
        k1, d1, (h, w) = features(p1)
        k2, d2, _ = features(p2)
        m = matcher.match(d1, d2) if d1 is not None and d2 is not None else []
        n_matches.append(len(m))
        x1 = k1[[x.queryIdx for x in m]].reshape(-1, 2)
        x2 = k2[[x.trainIdx for x in m]].reshape(-1, 2)
        if len(m):
            d = np.linalg.norm(project(H, x1) - x2, axis=1)
            mma.append([(d <= t).mean() for t in ts])
        else:
            mma.append([0.0] * len(ts))
        H_est = cv2.findHomography(x1, x2, cv2.RANSAC, 3.0)[0] if len(m) >= 4 else None
        if H_est is None:
            errs.append(float("inf"))
        else:
            c = np.float64([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]])
            errs.append(float(np.linalg.norm(project(H_est, c) - project(H, c), axis=1).mean()))
    errs = np.array(errs)
    return {
        "pairs": len(pairs),
        "mma": dict(zip(map(int, ts), np.mean(mma, axis=0).tolist())),
        "ha": {t: float((errs <= t).mean()) for t in (1, 3, 5)},
        "corner_errors": [e if np.isfinite(e) else None for e in errs.tolist()],  # None = failure
        "keypoints": float(np.mean([len(v[0]) for v in cache.values()])),
        "matches": float(np.mean(n_matches)),
        "s_per_image": float(np.mean(times)),
    }


def curves(folder):
    """{(transform, size): [(img1_path, copy_path, H_true), ...]} in the file's order."""
    groups = {}
    lines = (folder / "curves.tsv").read_text().splitlines()
    for line in lines[1:]:
        _, kind, size, path, *h = line.split("\t")
        pair = (Path(_), folder / path, np.float64(h).reshape(3, 3))
        groups.setdefault((kind, size), []).append(pair)
    return groups


def print_curves(folder):
    groups = curves(folder)
    print(f"OpenCV {cv2.__version__}, {cv2.getNumThreads()} threads; success: corners within 3 px\n")
    print("| transform | size | SIFT | ORB |")
    print("|---|---:|---:|---:|")
    for (kind, size), pairs in groups.items():
        success = [evaluate(m, pairs)["ha"][3] for m in ("SIFT", "ORB")]
        print(f"| {kind} | {size} | " + " | ".join(f"{v:.2f}" for v in success) + " |")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", metavar="OUT", help="write all numbers (full MMA@1..10 curve) here")
    ap.add_argument("--curves", metavar="DIR", type=Path, help="the synthetic curves written by bench/views.rs")
    args = ap.parse_args()
    if args.curves:
        return print_curves(args.curves)
    data = datasets()
    results = {m: {name: evaluate(m, pairs) for name, pairs in data.items()} for m in ("SIFT", "ORB")}

    print(f"OpenCV {cv2.__version__}, {cv2.getNumThreads()} threads, {os.cpu_count()} CPUs\n")
    print("| method | dataset | MMA@1 | MMA@3 | MMA@5 | MMA@10 | HA@1 | HA@3 | HA@5 | keypoints | matches | s/image |")
    print("|---|---|" + "---:|" * 10)
    for m, per in results.items():
        for name, r in per.items():
            mm, ha = r["mma"], r["ha"]
            print(f"| {m} | {name} ({r['pairs']} pairs) | " + " | ".join(
                [f"{mm[t]:.3f}" for t in (1, 3, 5, 10)] + [f"{ha[t]:.3f}" for t in (1, 3, 5)]
                + [f"{r['keypoints']:.0f}", f"{r['matches']:.0f}", f"{r['s_per_image']:.3f}"]) + " |")
    if args.json:
        meta = {"opencv": cv2.__version__, "threads": cv2.getNumThreads(), "cpus": os.cpu_count()}
        Path(args.json).write_text(json.dumps({"meta": meta, "results": results}, indent=2))


if __name__ == "__main__":
    main()
