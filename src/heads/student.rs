//! The student descriptor: per teacher block, a learned linear map (the paper's
//! `Conv(Dropout2d(F))` as a 1x1 convolution; dropout only while training) to fewer
//! dimensions, each block L2-normalised and weighed as the teacher's blocks are, joined.
//!
//! A 1x1 convolution commutes with bilinear sampling, so extraction samples the teacher map
//! at the keypoints and projects only those rows; the dense map is projected only when the
//! student also detects. Without a bias the map is linear, so the teacher's overall scale
//! drops out after normalisation and the student reads unit-length teacher descriptors.

use burn::module::{Module, Param};
use burn::tensor::{Device, Distribution, Tensor};

use crate::features::l2_normalize;

#[derive(Module, Debug)]
pub struct Student {
    /// One `[in, out]` matrix per teacher block, in the teacher's channel order.
    pub projections: Vec<Param<Tensor<2>>>,
}

impl Student {
    /// Random Gaussian projections, which keep inner products on average (Johnson-Lindenstrauss):
    /// training starts from a student that matches about as the teacher does.
    pub fn random(blocks: &[usize], dims: &[usize], device: &Device) -> Self {
        let projections = blocks
            .iter()
            .zip(dims)
            .map(|(&cin, &cout)| {
                let w = Tensor::random([cin, cout], Distribution::Normal(0.0, (1.0 / cout as f64).sqrt()), device);
                Param::from_tensor(w)
            })
            .collect();
        Self { projections }
    }

    pub fn block_sizes(&self) -> Vec<(usize, usize)> {
        self.projections.iter().map(|p| (p.dims()[0], p.dims()[1])).collect()
    }

    pub fn dim(&self) -> usize {
        self.block_sizes().iter().map(|b| b.1).sum()
    }

    /// The raw projections of teacher rows `[N, C_teacher]`, block by block.
    pub fn project(&self, teacher: Tensor<2>) -> Vec<Tensor<2>> {
        let mut start = 0;
        self.projections
            .iter()
            .map(|w| {
                let cin = w.dims()[0];
                let part = teacher.clone().narrow(1, start, cin);
                start += cin;
                part.matmul(w.val())
            })
            .collect()
    }

    /// Unit-length student descriptors `[N, D]` of teacher rows `[N, C_teacher]`, each block's
    /// squared length its weight (`Config::block_weights`), as in the teacher.
    pub fn describe(&self, teacher: Tensor<2>, block_weights: [f32; 2]) -> Tensor<2> {
        let blocks =
            self.project(teacher).into_iter().zip(block_weights).map(|(b, w)| l2_normalize(b) * w.sqrt()).collect();
        l2_normalize(Tensor::cat(blocks, 1))
    }

    /// The raw student map `[1, D, H, W]` of a teacher map `[1, C, H, W]`, for detection.
    pub fn dense(&self, teacher: Tensor<4>) -> Tensor<4> {
        let [_, c, h, w] = teacher.dims();
        let rows = teacher.reshape([c, h * w]).transpose();
        let out = Tensor::cat(self.project(rows), 1);
        let d = out.dims()[1];
        out.transpose().reshape([1, d, h, w])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_block_weighs_what_it_is_told() {
        let device = Device::flex();
        let student = Student::random(&[4, 6], &[3, 5], &device);
        let x = Tensor::<2>::random([7, 10], Distribution::Normal(0.0, 1.0), &device);
        for w in [0.1f32, 0.5, 0.9] {
            let d = student.describe(x.clone(), [w, 1.0 - w]);
            let b2: Vec<f32> =
                d.clone().narrow(1, 0, 3).powf_scalar(2.0).sum_dim(1).into_data().iter::<f32>().collect();
            let all: Vec<f32> = d.powf_scalar(2.0).sum_dim(1).into_data().iter::<f32>().collect();
            for (b2, all) in b2.iter().zip(&all) {
                assert!((all - 1.0).abs() < 1e-4, "unit length: {all}");
                assert!((b2 - w).abs() < 1e-4, "B2's squared length {b2} at weight {w}");
            }
        }
    }
}
