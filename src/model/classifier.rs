//! The ImageNet head of EfficientNet-Lite, kept only to prove the converted weights right.

use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor};

use super::efficientnet::{ConvBn, MbConv, Variant};

#[derive(Module, Debug)]
pub struct Classifier {
    pub last_block: MbConv,
    pub head: ConvBn,
    pub fc_weight: Param<Tensor<2>>,
    pub fc_bias: Param<Tensor<1>>,
}

impl Classifier {
    pub const CLASSES: usize = 1000;
    const HEAD_CHANNELS: usize = 1280;

    pub fn zeros(variant: Variant, device: &Device) -> Self {
        let spec = *variant.blocks().last().expect("variants have blocks");
        Self {
            last_block: MbConv::zeros(spec, device),
            head: ConvBn::zeros(spec.out_channels, Self::HEAD_CHANNELS, 1, 1, device),
            fc_weight: Param::from_tensor(Tensor::zeros([Self::CLASSES, Self::HEAD_CHANNELS], device)),
            fc_bias: Param::from_tensor(Tensor::zeros([Self::CLASSES], device)),
        }
    }

    /// ImageNet logits [N, 1000] from the backbone's undilated stride-32 output.
    pub fn forward(&self, c4: Tensor<4>) -> Tensor<2> {
        let ops = super::efficientnet::Ops::for_device(&c4.device());
        let h = self.last_block.forward(c4, 1, false, ops);
        let h = ops.relu6(self.head.forward(h, 1, 1, ops));
        let pooled: Tensor<2> = h.mean_dims(&[2, 3]).flatten(1, 3);
        pooled.matmul(self.fc_weight.val().transpose()) + self.fc_bias.val().unsqueeze()
    }
}
