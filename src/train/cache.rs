//! The frozen backbone's output for each training photo, computed once and kept on disk: the
//! teacher's keypoints, descriptors and soft detection scores (the student's input), the
//! untrained GeM descriptor (for verification and the first mining), and the four stages at
//! the pyramid's resolution (the FPN's input).

use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use burn::tensor::{Device, Tensor, TensorData};

use crate::config::Config;
use crate::error::{Error, Result};
use crate::heads::{GlobalHead, LocalHead};
use crate::pipeline::Ur2kid;
use crate::types::SparseFeatures;
use crate::weights::{FNV1A_START, fnv1a_extend};

const MAGIC: &[u8; 8] = b"UR2KTC02";

/// One photo's cached features.
#[derive(Clone, Debug, Default)]
pub struct Cached {
    /// Teacher keypoints and descriptors (rows unit length), with the untrained GeM global.
    pub teacher: SparseFeatures,
    /// D2-Net's soft detection score of each keypoint, the largest 1.
    pub soft: Vec<f32>,
    /// Backbone stages at strides 4, 8, 16, 32: shape and data.
    pub levels: Vec<([usize; 4], Vec<f32>)>,
}

impl Cached {
    pub fn levels_on(&self, device: &Device) -> Vec<Tensor<4>> {
        self.levels
            .iter()
            .map(|(shape, data)| Tensor::from_data(TensorData::new(data.clone(), *shape), device))
            .collect()
    }

    pub fn teacher_on(&self, device: &Device) -> Tensor<2> {
        let t = &self.teacher;
        Tensor::from_data(TensorData::new(t.descriptors.clone(), [t.len(), t.descriptor_dim]), device)
    }

    fn write(&self, w: &mut impl Write) -> std::io::Result<()> {
        w.write_all(MAGIC)?;
        let t = &self.teacher;
        put_u64s(w, &[t.width as u64, t.height as u64, t.descriptor_dim as u64])?;
        put_f32s(w, t.keypoints.as_flattened())?;
        put_f32s(w, &t.scores)?;
        put_f32s(w, &t.descriptors)?;
        put_f32s(w, &t.global)?;
        put_f32s(w, &self.soft)?;
        put_u64s(w, &[self.levels.len() as u64])?;
        for (shape, data) in &self.levels {
            put_u64s(w, &shape.map(|v| v as u64))?;
            put_f32s(w, data)?;
        }
        Ok(())
    }

    fn read(r: &mut impl Read) -> std::io::Result<Self> {
        let mut magic = [0u8; 8];
        r.read_exact(&mut magic)?;
        if &magic != MAGIC {
            return Err(std::io::Error::other("not a cache file of this version"));
        }
        let head = get_u64s(r, 3)?;
        let keypoints = get_f32s(r)?.chunks_exact(2).map(|p| [p[0], p[1]]).collect();
        let teacher = SparseFeatures {
            width: head[0] as u32,
            height: head[1] as u32,
            keypoints,
            scores: get_f32s(r)?,
            descriptors: get_f32s(r)?,
            descriptor_dim: head[2] as usize,
            global: get_f32s(r)?,
        };
        let soft = get_f32s(r)?;
        let n = get_u64s(r, 1)?[0] as usize;
        let mut levels = Vec::with_capacity(n.min(8));
        for _ in 0..n {
            let s = get_u64s(r, 4)?;
            levels.push(([s[0], s[1], s[2], s[3]].map(|v| v as usize), get_f32s(r)?));
        }
        Ok(Self { teacher, soft, levels })
    }
}

fn put_u64s(w: &mut impl Write, v: &[u64]) -> std::io::Result<()> {
    v.iter().try_for_each(|x| w.write_all(&x.to_le_bytes()))
}

fn put_f32s(w: &mut impl Write, v: &[f32]) -> std::io::Result<()> {
    put_u64s(w, &[v.len() as u64])?;
    let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
    w.write_all(&bytes)
}

fn get_u64s(r: &mut impl Read, n: usize) -> std::io::Result<Vec<u64>> {
    let mut buf = vec![0u8; 8 * n];
    r.read_exact(&mut buf)?;
    Ok(buf.chunks_exact(8).map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes"))).collect())
}

fn get_f32s(r: &mut impl Read) -> std::io::Result<Vec<f32>> {
    let n = get_u64s(r, 1)?[0] as usize;
    if n > 1 << 28 {
        return Err(std::io::Error::other("implausible array length"));
    }
    let mut buf = vec![0u8; 4 * n];
    r.read_exact(&mut buf)?;
    Ok(buf.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes"))).collect())
}

/// FNV-1a of the parts, each closed by a 0xff byte (so that `["a", "bc"]` and `["ab", "c"]`
/// differ), for cache keys.
pub fn fnv1a(parts: &[&[u8]]) -> u64 {
    parts.iter().fold(FNV1A_START, |h, part| fnv1a_extend(fnv1a_extend(h, part), &[0xff]))
}

/// What the cached features depend on.
pub struct CacheSettings {
    pub local_size: u32,
    pub keypoints: usize,
    pub global_size: u32,
    pub b2_weight: f32,
    /// A hash of the backbone weights.
    pub weights: u64,
}

impl CacheSettings {
    /// The teacher's extraction settings.
    pub fn teacher_config(&self) -> Config {
        Config {
            max_size: self.local_size,
            max_keypoints: self.keypoints,
            descriptor: LocalHead::Teacher,
            detect_on: LocalHead::Teacher,
            global: GlobalHead::Gem,
            b2_weight: self.b2_weight,
            ..Config::default()
        }
    }

    /// The cache file of `photo` as changed by `variant` (e.g. a warp's seed).
    fn file_for(&self, dir: &Path, photo: &Path, variant: &[u8]) -> Result<PathBuf> {
        let meta = std::fs::metadata(photo).map_err(|e| Error::io(photo, e))?;
        let modified = meta.modified().ok().and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok());
        let key = fnv1a(&[
            photo.to_string_lossy().as_bytes(),
            &meta.len().to_le_bytes(),
            &modified.map_or(0, |d| d.as_secs()).to_le_bytes(),
            &self.local_size.to_le_bytes(),
            &self.keypoints.to_le_bytes(),
            &self.global_size.to_le_bytes(),
            &self.b2_weight.to_le_bytes(),
            &self.weights.to_le_bytes(),
            variant,
        ]);
        Ok(dir.join(format!("{key:016x}.bin")))
    }
}

/// The cached features of `photo`, computed and stored in `dir` if missing.
pub fn load_or_compute(model: &Ur2kid, dir: &Path, photo: &Path, settings: &CacheSettings) -> Result<(Cached, bool)> {
    load_or_compute_with(model, dir, photo, settings, &[], |img| img)
}

/// [`load_or_compute`] of `photo` changed by `change` before extraction, cached under `variant`.
pub fn load_or_compute_with(
    model: &Ur2kid,
    dir: &Path,
    photo: &Path,
    settings: &CacheSettings,
    variant: &[u8],
    change: impl FnOnce(image::RgbImage) -> image::RgbImage,
) -> Result<(Cached, bool)> {
    let file = settings.file_for(dir, photo, variant)?;
    if let Ok(f) = std::fs::File::open(&file)
        && let Ok(cached) = Cached::read(&mut std::io::BufReader::new(f))
    {
        return Ok((cached, false));
    }
    let img = change(crate::image::open(photo)?);
    let sample = pollster::block_on(model.extract_teacher(&img, &settings.teacher_config()))?;
    let levels = model
        .pyramid_levels(&img, settings.global_size)
        .into_iter()
        .map(|t| {
            let shape = t.dims();
            let data = pollster::block_on(crate::readback::floats(t))?;
            Ok((shape, data))
        })
        .collect::<Result<Vec<_>>>()?;
    let cached = Cached { teacher: sample.features.sparse, soft: sample.soft_scores, levels };
    let tmp = file.with_extension("tmp");
    let mut out = std::io::BufWriter::new(std::fs::File::create(&tmp).map_err(|e| Error::io(&tmp, e))?);
    cached.write(&mut out).and_then(|_| out.flush()).map_err(|e| Error::io(&tmp, e))?;
    drop(out);
    std::fs::rename(&tmp, &file).map_err(|e| Error::io(&file, e))?;
    Ok((cached, true))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cache_files_round_trip() {
        let c = Cached {
            teacher: SparseFeatures {
                width: 10,
                height: 20,
                keypoints: vec![[1.0, 2.0], [3.5, 4.0]],
                scores: vec![1.0, 0.5],
                descriptors: vec![0.6, 0.8, 1.0, 0.0],
                descriptor_dim: 2,
                global: vec![1.0],
            },
            soft: vec![1.0, 0.25],
            levels: vec![([1, 2, 1, 1], vec![3.0, 4.0])],
        };
        let mut bytes = Vec::new();
        c.write(&mut bytes).unwrap();
        let back = Cached::read(&mut bytes.as_slice()).unwrap();
        assert_eq!(back.teacher, c.teacher);
        assert_eq!((back.soft, back.levels), (c.soft, c.levels));
        assert!(Cached::read(&mut &bytes[..bytes.len() - 3]).is_err(), "a cut file is refused");
        assert_ne!(fnv1a(&[b"a", b"bc"]), fnv1a(&[b"ab", b"c"]));
    }
}
