//! Networks: the pretrained backbone and its classifier head.

mod classifier;
mod depthwise;
mod efficientnet;
pub(crate) mod pointwise;
mod stem;

pub use classifier::Classifier;
pub use efficientnet::{Backbone, BlockSpec, ConvBn, MbConv, Ops, Stages, Variant};
