//! ImageNet classification with the pretrained head, to prove converted weights right.

use ::image::RgbImage;
use burn::tensor::activation::softmax;

use crate::error::Result;
use crate::image::NetInput;
use crate::model::Classifier;
use crate::{Ur2kid, readback};

/// The ImageNet training resolution of EfficientNet-Lite0.
pub const INPUT_SIZE: u32 = 224;

/// The `k` most probable ImageNet classes (index, probability), undilated as trained.
pub async fn top_k(model: &Ur2kid, head: &Classifier, img: &RgbImage, k: usize) -> Result<Vec<(usize, f32)>> {
    let square = ::image::imageops::resize(img, INPUT_SIZE, INPUT_SIZE, ::image::imageops::FilterType::Triangle);
    let input = NetInput::new(&square, INPUT_SIZE);
    let stages = model.backbone().forward(model.input_tensor(&input), 16);
    let probs = readback::floats(softmax(head.forward(stages.c4), 1)).await?;
    let mut ranked: Vec<(usize, f32)> = probs.into_iter().enumerate().collect();
    ranked.sort_by(|a, b| b.1.total_cmp(&a.1));
    ranked.truncate(k);
    Ok(ranked)
}
