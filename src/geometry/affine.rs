use super::Point;

/// Inliers a local affine map is fitted to: the guided pass's patches and guided matching's
/// predictions along an epipolar line.
pub const LOCAL_AFFINE_NEIGHBOURS: usize = 10;

/// Row-major 2x2 linear part of a local affine map, in pixels of A to pixels of B.
pub type Linear2 = [f64; 4];

/// The local affine map around `query`: a least-squares affine fit to the `k` correspondences
/// nearest to it in A. `None` where they are too few or nearly collinear.
pub fn local_affine(src: &[Point], dst: &[Point], query: Point, k: usize) -> Option<Linear2> {
    local_affine_at(src, dst, query, k).map(|(linear, _)| linear)
}

/// [`local_affine`] and where its map takes `query` in B.
pub fn local_affine_at(src: &[Point], dst: &[Point], query: Point, k: usize) -> Option<(Linear2, Point)> {
    if src.len() < 3 || src.len() != dst.len() {
        return None;
    }
    let dist = |p: &Point| (p[0] - query[0]).powi(2) + (p[1] - query[1]).powi(2);
    let mut order: Vec<usize> = (0..src.len()).collect();
    let k = k.clamp(3, src.len());
    order.select_nth_unstable_by(k - 1, |&i, &j| dist(&src[i]).total_cmp(&dist(&src[j])));
    let near = &order[..k];
    // Centre both sides, then solve the 2x2 normal equations for each output row.
    let mean = |pts: &[Point]| {
        let (x, y) = near.iter().fold((0.0, 0.0), |(x, y), &i| (x + pts[i][0], y + pts[i][1]));
        [x / k as f64, y / k as f64]
    };
    let (ms, md) = (mean(src), mean(dst));
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    let (mut ux, mut uy, mut vx, mut vy) = (0.0, 0.0, 0.0, 0.0);
    for &i in near {
        let (x, y) = (src[i][0] - ms[0], src[i][1] - ms[1]);
        let (u, v) = (dst[i][0] - md[0], dst[i][1] - md[1]);
        sxx += x * x;
        sxy += x * y;
        syy += y * y;
        ux += u * x;
        uy += u * y;
        vx += v * x;
        vy += v * y;
    }
    let det = sxx * syy - sxy * sxy;
    // Collinear or coincident neighbours leave a direction undetermined.
    if det <= 1e-6 * (sxx + syy).powi(2) || det <= 0.0 {
        return None;
    }
    let solve = |bx: f64, by: f64| [(bx * syy - by * sxy) / det, (by * sxx - bx * sxy) / det];
    let [a, b] = solve(ux, uy);
    let [c, d] = solve(vx, vy);
    let at = [
        md[0] + a * (query[0] - ms[0]) + b * (query[1] - ms[1]),
        md[1] + c * (query[0] - ms[0]) + d * (query[1] - ms[1]),
    ];
    [a, b, c, d, at[0], at[1]].iter().all(|v| v.is_finite()).then_some(([a, b, c, d], at))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_a_rotation_and_scale_from_neighbours() {
        let (s, t) = (0.8f64, 30f64.to_radians());
        let lin = [s * t.cos(), -s * t.sin(), s * t.sin(), s * t.cos()];
        let src: Vec<Point> = (0..50).map(|i| [(i * 37 % 101) as f64 * 5.0, (i * 53 % 97) as f64 * 4.0]).collect();
        let dst: Vec<Point> =
            src.iter().map(|p| [lin[0] * p[0] + lin[1] * p[1] + 12.0, lin[2] * p[0] + lin[3] * p[1] - 7.0]).collect();
        let got = local_affine(&src, &dst, [200.0, 150.0], 10).unwrap();
        for (g, w) in got.iter().zip(lin) {
            assert!((g - w).abs() < 1e-9, "{got:?} vs {lin:?}");
        }
        // Collinear neighbours determine no affine map.
        let line: Vec<Point> = (0..10).map(|i| [i as f64, 2.0 * i as f64]).collect();
        assert!(local_affine(&line, &line, [0.0, 0.0], 5).is_none());
    }
}
