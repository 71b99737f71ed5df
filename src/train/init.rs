//! The heads' starting point: the principal directions of the teacher's features (student)
//! and of the GeM levels (FPN), before the first step.

use super::*;

/// The student projecting each teacher block onto its top eigenvectors of the teacher
/// descriptors' second moment (uncentred: at `whiten` 0, the projection that best keeps inner
/// products), direction k scaled by `(λ_k / λ_1)^(-whiten/2)`.
pub(super) fn principal_student(
    student: &Student,
    cache: &[Cached],
    photos: &[usize],
    whiten: f64,
    device: &Device,
) -> Student {
    let mut start = 0;
    let projections = student
        .block_sizes()
        .into_iter()
        .map(|(cin, cout)| {
            let mut moment = vec![0f64; cin * cin];
            for &i in photos.iter().take(300) {
                let t = &cache[i].teacher;
                for row in t.descriptors.chunks_exact(t.descriptor_dim) {
                    let x = &row[start..start + cin];
                    for a in 0..cin {
                        for b in 0..cin {
                            moment[a * cin + b] += (x[a] * x[b]) as f64;
                        }
                    }
                }
            }
            start += cin;
            let eig = nalgebra::SymmetricEigen::new(nalgebra::DMatrix::from_row_slice(cin, cin, &moment));
            let mut order: Vec<usize> = (0..cin).collect();
            order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
            let top = eig.eigenvalues[order[0]].max(f64::MIN_POSITIVE);
            let scale: Vec<f64> =
                order.iter().map(|&k| (eig.eigenvalues[k].max(top * 1e-6) / top).powf(-whiten / 2.0)).collect();
            // [in, out]: column k is the k-th direction.
            let w: Vec<f32> = (0..cin)
                .flat_map(|ch| (0..cout).map(move |k| (ch, k)))
                .map(|(ch, k)| if k < cin { (eig.eigenvectors[(ch, order[k])] * scale[k]) as f32 } else { 0.0 })
                .collect();
            Param::from_tensor(Tensor::from_data(TensorData::new(w, [cin, cout]), device))
        })
        .collect();
    Student { projections }
}

/// The pyramid with each level's centre tap set to its stage's principal components, both
/// signs (`relu(p·(x - mean))` and `relu(-p·(x - mean))` keep what the projection says), the
/// other taps and any channels left over as in `fpn`. The untrained pyramid then starts as a
/// GeM of the stages' main directions rather than of random ones.
pub(super) fn principal_fpn(fpn: &Fpn, cache: &[Cached], photos: &[usize], device: &Device) -> Fpn {
    let dim = fpn.dim();
    let mut weights = Vec::new();
    let mut biases = Vec::new();
    for (level, w) in fpn.weights.iter().enumerate() {
        let [_, c, k, _] = w.dims();
        let (mut sum, mut outer, mut n) = (vec![0f64; c], vec![0f64; c * c], 0usize);
        for &i in photos.iter().take(300) {
            let ([_, _, h, wd], data) = &cache[i].levels[level];
            for cell in 0..h * wd {
                let x: Vec<f64> = (0..c).map(|ch| data[ch * h * wd + cell] as f64).collect();
                for a in 0..c {
                    sum[a] += x[a];
                    for b in 0..c {
                        outer[a * c + b] += x[a] * x[b];
                    }
                }
                n += 1;
            }
        }
        let n = n.max(1) as f64;
        let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
        let cov = nalgebra::DMatrix::from_fn(c, c, |a, b| outer[a * c + b] / n - mean[a] * mean[b]);
        let eig = nalgebra::SymmetricEigen::new(cov);
        let mut order: Vec<usize> = (0..c).collect();
        order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
        let mut wdata: Vec<f32> = w.val().into_data().iter::<f32>().collect();
        let mut bdata = vec![0f32; dim];
        let centre = k / 2;
        for out in 0..dim.min(2 * c) {
            let v = eig.eigenvectors.column(order[out / 2]);
            let sign = if out % 2 == 0 { 1.0 } else { -1.0 };
            for ch in 0..c {
                for ky in 0..k {
                    for kx in 0..k {
                        let tap = if (ky, kx) == (centre, centre) { sign * v[ch] } else { 0.0 };
                        wdata[((out * c + ch) * k + ky) * k + kx] = tap as f32;
                    }
                }
            }
            bdata[out] = -(sign * (0..c).map(|ch| v[ch] * mean[ch]).sum::<f64>()) as f32;
        }
        weights.push(Param::from_tensor(Tensor::from_data(TensorData::new(wdata, [dim, c, k, k]), device)));
        biases.push(Param::from_tensor(Tensor::from_data(TensorData::new(bdata, [dim]), device)));
    }
    Fpn { weights, biases, pool: fpn.pool }
}

/// Heads metadata before the verdict is calibrated.
pub(super) fn provisional_info(config: &HeadsConfig) -> HeadsInfo {
    HeadsInfo {
        config: config.clone(),
        same_place_fpn: None,
        same_place_gem: None,
        validation: Default::default(),
        training: String::new(),
    }
}
