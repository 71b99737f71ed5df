//! Weight files: conversion of the PyTorch EfficientNet-Lite checkpoint (BatchNorm folded,
//! fp16) and loading from bytes, natively and in wasm.

use burn::module::Module;
use burn::tensor::DType;
use burn::tensor::Device;
use burn_store::{BurnpackStore, FloatCastAdapter, ModuleSnapshot};

use crate::error::{Error, Result};
use crate::model::{Backbone, Classifier, Variant};

/// File names inside the weights folder.
pub fn backbone_file(variant: Variant) -> String {
    format!("ur2kid-{}.bpk", variant.name())
}

pub fn classifier_file(variant: Variant) -> String {
    format!("ur2kid-{}-classifier.bpk", variant.name())
}

/// Every weights and heads file this crate writes ends with this tag and a hash of the bytes
/// before it: a damaged file is refused, where it would otherwise load and give NaN or
/// garbage features.
const SEAL: &[u8; 8] = b"UR2KSEAL";

/// 64-bit FNV-1a: catches flipped and missing bytes; not meant to resist forgery.
fn fnv1a(bytes: &[u8]) -> u64 {
    fnv1a_extend(FNV1A_START, bytes)
}

/// FNV-1a's starting state, and its step over more bytes: a hash that stays the same across
/// builds (the seals here, the training cache's keys).
pub const FNV1A_START: u64 = 0xcbf2_9ce4_8422_2325;

pub fn fnv1a_extend(hash: u64, bytes: &[u8]) -> u64 {
    bytes.iter().fold(hash, |h, &b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

/// Appends the seal to a file's bytes.
pub fn seal(mut bytes: Vec<u8>) -> Vec<u8> {
    let hash = fnv1a(&bytes);
    bytes.extend_from_slice(SEAL);
    bytes.extend_from_slice(&hash.to_le_bytes());
    bytes
}

pub fn is_sealed(bytes: &[u8]) -> bool {
    bytes.len() >= 16 && &bytes[bytes.len() - 16..bytes.len() - 8] == SEAL
}

/// The hash a sealed file carries: what names one weights or heads file among others.
pub fn seal_hash(bytes: &[u8]) -> Option<u64> {
    is_sealed(bytes).then(|| u64::from_le_bytes(bytes[bytes.len() - 8..].try_into().expect("8 bytes")))
}

/// The bytes of a sealed file without its seal, once the hash is checked.
pub fn unseal(bytes: &[u8]) -> Result<&[u8]> {
    let n = bytes.len();
    if !is_sealed(bytes) {
        return Err(Error::Weights(
            "not a ur2kid weights file, or one cut short (convert it again: scripts/fetch-weights)".into(),
        ));
    }
    let stored = u64::from_le_bytes(bytes[n - 8..].try_into().expect("8 bytes"));
    if fnv1a(&bytes[..n - 16]) != stored {
        return Err(Error::Weights("the file is damaged: its checksum does not match (fetch it again)".into()));
    }
    Ok(&bytes[..n - 16])
}

fn load_into<M: Module>(mut module: M, bytes: &[u8]) -> Result<M> {
    let bytes = unseal(bytes)?;
    let mut store = BurnpackStore::from_bytes(Some(burn::tensor::Bytes::from_bytes_vec(bytes.to_vec())))
        .with_from_adapter(FloatCastAdapter::to(DType::F32));
    let result = module.load_from(&mut store).map_err(|e| Error::Weights(format!("{e}")))?;
    if !result.missing.is_empty() || !result.unused.is_empty() || !result.errors.is_empty() {
        return Err(Error::Weights(format!(
            "file does not fit this network ({} missing, {} unused, {} errors)",
            result.missing.len(),
            result.unused.len(),
            result.errors.len()
        )));
    }
    Ok(module)
}

/// Loads a backbone file, recognising which variant it holds.
pub fn load_backbone(bytes: &[u8], device: &Device) -> Result<(Backbone, Variant)> {
    let mut last = Error::Weights("empty file".into());
    for variant in [Variant::Lite0, Variant::Lite1, Variant::Lite2] {
        match load_into(Backbone::zeros(variant, device), bytes) {
            Ok(m) => return Ok((m, variant)),
            Err(e) => last = e,
        }
    }
    Err(last)
}

pub fn load_classifier(bytes: &[u8], variant: Variant, device: &Device) -> Result<Classifier> {
    load_into(Classifier::zeros(variant, device), bytes)
}

/// Serialises a module as sealed burnpack bytes with fp16 weights.
pub fn to_bytes<M: Module>(module: &M) -> Result<Vec<u8>> {
    let mut store = BurnpackStore::from_bytes(None).with_to_adapter(FloatCastAdapter::to(DType::F16));
    module.save_into(&mut store).map_err(|e| Error::Weights(format!("{e}")))?;
    let bytes = store.get_bytes().map_err(|e| Error::Weights(format!("{e}")))?;
    Ok(seal(bytes.to_vec()))
}

#[cfg(feature = "native")]
pub use convert::convert_pytorch;

#[cfg(feature = "native")]
mod convert {
    use std::collections::HashMap;
    use std::path::Path;

    use burn::tensor::Device;
    use burn_store::pytorch_reader::{DType, PytorchReader};

    use crate::error::{Error, Result};
    use crate::model::{Backbone, Classifier, ConvBn, MbConv, Variant};

    /// TensorFlow's BatchNorm epsilon, which the checkpoint was trained with.
    const BN_EPS: f32 = 1e-3;

    struct Checkpoint(HashMap<String, (Vec<usize>, Vec<f32>)>);

    impl Checkpoint {
        fn read(path: &Path) -> Result<Self> {
            let reader = PytorchReader::new(path).map_err(|e| Error::Weights(format!("{}: {e}", path.display())))?;
            let mut map = HashMap::new();
            for (key, t) in reader.into_tensors() {
                if key.ends_with("num_batches_tracked") {
                    continue;
                }
                if t.dtype() != DType::F32 {
                    return Err(Error::Weights(format!("{key}: expected f32, found {:?}", t.dtype())));
                }
                let raw = t.read().map_err(|e| Error::Weights(format!("{key}: {e}")))?;
                let data = raw.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
                map.insert(key, (t.shape().to_vec(), data));
            }
            Ok(Self(map))
        }

        fn take(&mut self, key: &str) -> Result<(Vec<usize>, Vec<f32>)> {
            self.0.remove(key).ok_or_else(|| Error::Weights(format!("checkpoint lacks {key}")))
        }

        /// A conv followed by BatchNorm, folded into one conv with bias.
        fn conv_bn(&mut self, conv: &str, bn: &str, groups: usize, device: &Device) -> Result<ConvBn> {
            let (shape, mut w) = self.take(&format!("{conv}.weight"))?;
            let (_, gamma) = self.take(&format!("{bn}.weight"))?;
            let (_, beta) = self.take(&format!("{bn}.bias"))?;
            let (_, mean) = self.take(&format!("{bn}.running_mean"))?;
            let (_, var) = self.take(&format!("{bn}.running_var"))?;
            let cout = shape[0];
            let per_out = w.len() / cout;
            let mut bias = vec![0f32; cout];
            for o in 0..cout {
                let s = gamma[o] / (var[o] + BN_EPS).sqrt();
                w[o * per_out..(o + 1) * per_out].iter_mut().for_each(|v| *v *= s);
                bias[o] = beta[o] - mean[o] * s;
            }
            let shape = [shape[0], shape[1], shape[2], shape[3]];
            Ok(ConvBn::from_folded(w, shape, bias, groups, device))
        }

        fn block(&mut self, i: usize, template: MbConv, device: &Device) -> Result<MbConv> {
            let p = format!("_blocks.{i}");
            let mid = template.depthwise.groups;
            let expand = match template.expand {
                Some(_) => Some(self.conv_bn(&format!("{p}._expand_conv"), &format!("{p}._bn0"), 1, device)?),
                None => None,
            };
            Ok(MbConv {
                expand,
                depthwise: self.conv_bn(&format!("{p}._depthwise_conv"), &format!("{p}._bn1"), mid, device)?,
                project: self.conv_bn(&format!("{p}._project_conv"), &format!("{p}._bn2"), 1, device)?,
                ..template
            })
        }
    }

    /// Reads the legacy-format PyTorch checkpoint of `efficientnet-liteN` and returns the
    /// backbone and the classifier head with BatchNorm folded in.
    pub fn convert_pytorch(path: &Path, variant: Variant, device: &Device) -> Result<(Backbone, Classifier)> {
        let mut ckpt = Checkpoint::read(path)?;
        let template = Backbone::zeros(variant, device);
        let stem = ckpt.conv_bn("_conv_stem", "_bn0", 1, device)?;
        let n = template.blocks.len();
        let blocks = template
            .blocks
            .into_iter()
            .enumerate()
            .map(|(i, b)| ckpt.block(i, b, device))
            .collect::<Result<Vec<_>>>()?;
        let backbone = Backbone { stem, blocks, stage_ends: template.stage_ends };
        let head_template = Classifier::zeros(variant, device);
        let last_block = ckpt.block(n, head_template.last_block, device)?;
        let head = ckpt.conv_bn("_conv_head", "_bn1", 1, device)?;
        let (fs, fw) = ckpt.take("_fc.weight")?;
        let (_, fb) = ckpt.take("_fc.bias")?;
        let fc = |data: Vec<f32>, shape: Vec<usize>| burn::tensor::TensorData::new(data, shape);
        let classifier = Classifier {
            last_block,
            head,
            fc_weight: burn::module::Param::from_tensor(burn::tensor::Tensor::from_data(fc(fw, fs), device)),
            fc_bias: burn::module::Param::from_tensor(burn::tensor::Tensor::from_data(
                fc(fb, vec![Classifier::CLASSES]),
                device,
            )),
        };
        if let Some(left) = ckpt.0.keys().next() {
            return Err(Error::Weights(format!(
                "checkpoint has tensors this {} network lacks, e.g. {left}",
                variant.name()
            )));
        }
        Ok((backbone, classifier))
    }
}
