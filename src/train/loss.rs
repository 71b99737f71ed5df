//! The paper's losses, on tensors so that autodiff trains through them.

use burn::tensor::{Tensor, activation::relu};

/// Image-level similarity from an affinity matrix `[N, M]` of two photos' local descriptors:
/// the mean of each row's best similarity and of each column's, averaged. `[1]`.
pub fn matching_similarity(affinity: Tensor<2>) -> Tensor<1> {
    let rows = affinity.clone().max_dim(1).mean();
    let cols = affinity.max_dim(0).mean();
    (rows + cols) / 2.0
}

/// The matching loss of one tuple: the positive's similarity should beat each negative's by
/// `margin`, `sum_n max(0, margin - s(q, p) + s(q, n))`. `[1]`.
pub fn matching_loss(positive: Tensor<1>, negatives: &[Tensor<1>], margin: f32) -> Tensor<1> {
    let negatives = Tensor::cat(negatives.to_vec(), 0);
    let n = negatives.dims()[0];
    relu(negatives - positive.expand([n]) + margin).sum()
}

/// Cross-dimension distillation: the student's affinity should be the teacher's weighted by
/// both points' soft detection scores, `mean((A_teacher * (s_a s_bᵀ) - A_student)^2)`. `[1]`.
pub fn distillation_loss(
    teacher: Tensor<2>,
    scores_a: Tensor<1>,
    scores_b: Tensor<1>,
    student: Tensor<2>,
) -> Tensor<1> {
    let [n, m] = teacher.dims();
    let weights = scores_a.reshape([n, 1]).matmul(scores_b.reshape([1, m]));
    (teacher * weights - student).powf_scalar(2.0).mean()
}

/// Contrastive loss of two global descriptors `[1, D]`: `d^2 / 2` for a matching pair,
/// `max(0, margin - d)^2 / 2` otherwise, d the Euclidean distance. `[1]`.
pub fn contrastive_loss(a: Tensor<2>, b: Tensor<2>, positive: bool, margin: f32) -> Tensor<1> {
    let d2 = (a - b).powf_scalar(2.0).sum();
    if positive {
        d2 / 2.0
    } else {
        let d = d2.clamp_min(1e-12).sqrt();
        relu(d.neg() + margin).powf_scalar(2.0) / 2.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};

    fn device() -> Device {
        Device::flex().autodiff()
    }

    fn t2(v: Vec<f32>, shape: [usize; 2]) -> Tensor<2> {
        Tensor::from_data(TensorData::new(v, shape), &device())
    }

    fn t1(v: Vec<f32>) -> Tensor<1> {
        let n = v.len();
        Tensor::from_data(TensorData::new(v, [n]), &device())
    }

    fn scalar(t: Tensor<1>) -> f32 {
        t.into_data().iter::<f32>().next().unwrap()
    }

    #[test]
    fn matching_similarity_by_hand() {
        // Row maxima 0.9, 0.4, 0.7 (mean 2/3); column maxima 0.9, 0.7 (mean 0.8).
        let a = t2(vec![0.9, 0.1, 0.4, 0.2, 0.3, 0.7], [3, 2]);
        let s = scalar(matching_similarity(a));
        assert!((s - (2.0 / 3.0 + 0.8) / 2.0).abs() < 1e-6, "{s}");
    }

    #[test]
    fn matching_loss_by_hand_and_its_gradients() {
        let p = t1(vec![0.8]).require_grad();
        let n = [t1(vec![0.75]).require_grad(), t1(vec![0.5]).require_grad()];
        // Margin 0.1: the first negative is within it (0.1 - 0.8 + 0.75 = 0.05), the second not.
        let loss = matching_loss(p.clone(), &n, 0.1);
        let grads = loss.clone().backward();
        assert!((scalar(loss) - 0.05).abs() < 1e-6);
        let g = |t: &Tensor<1>| t.grad(&grads).map(scalar).unwrap_or(0.0);
        // Descent raises the positive's similarity and lowers the offending negative's only.
        assert!(g(&p) < 0.0, "positive gradient {}", g(&p));
        assert!(g(&n[0]) > 0.0, "negative gradient {}", g(&n[0]));
        assert_eq!(g(&n[1]), 0.0);
    }

    #[test]
    fn distillation_by_hand() {
        let teacher = t2(vec![1.0, 0.5, 0.0, 0.2], [2, 2]);
        let student = t2(vec![0.5, 0.5, 0.1, 0.0], [2, 2]);
        let (sa, sb) = (t1(vec![1.0, 0.5]), t1(vec![1.0, 0.0]));
        // Targets: [1, 0; 0, 0]; squared errors 0.25, 0.25, 0.01, 0 -> mean 0.1275.
        let l = scalar(distillation_loss(teacher, sa, sb, student));
        assert!((l - 0.1275).abs() < 1e-6, "{l}");
    }

    #[test]
    fn contrastive_by_hand_and_its_gradients() {
        let a = t2(vec![1.0, 0.0], [1, 2]);
        let b = t2(vec![0.6, 0.8], [1, 2]).require_grad();
        // d^2 = 0.16 + 0.64 = 0.8.
        let pos = contrastive_loss(a.clone(), b.clone(), true, 0.85);
        assert!((scalar(pos.clone()) - 0.4).abs() < 1e-6);
        let far = contrastive_loss(a.clone(), b.clone(), false, 0.85);
        assert!(scalar(far) < 1e-7, "d = 0.894 > margin: no loss");
        let c = t2(vec![0.8, 0.6], [1, 2]).require_grad();
        // d = sqrt(0.04 + 0.36) = 0.632 < 0.85: (0.85 - 0.632)^2 / 2.
        let near = contrastive_loss(a.clone(), c.clone(), false, 0.85);
        let d = 0.4f32.sqrt();
        assert!((scalar(near.clone()) - (0.85 - d).powi(2) / 2.0).abs() < 1e-6);
        // A positive's gradient pulls it towards the query, a near negative's pushes it away:
        // descent along -grad changes the distance accordingly.
        let gp: Vec<f32> = pos.backward().pipe_grad(&b);
        let gn: Vec<f32> = near.backward().pipe_grad(&c);
        let toward = |x: [f32; 2], g: &[f32]| (x[0] - g[0] - 1.0).hypot(x[1] - g[1]) < (x[0] - 1.0).hypot(x[1]);
        assert!(toward([0.6, 0.8], &gp.iter().map(|v| v * 0.1).collect::<Vec<_>>()));
        assert!(!toward([0.8, 0.6], &gn.iter().map(|v| v * 0.1).collect::<Vec<_>>()));
    }

    trait PipeGrad {
        fn pipe_grad(self, t: &Tensor<2>) -> Vec<f32>;
    }

    impl PipeGrad for burn::tensor::Gradients {
        fn pipe_grad(self, t: &Tensor<2>) -> Vec<f32> {
            t.grad(&self).expect("a gradient").into_data().iter::<f32>().collect()
        }
    }
}
