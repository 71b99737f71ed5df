//! The backbone's layer table (a roofline): every convolution timed as the network runs it,
//! with its multiply-accumulates, against this machine's GEMM peak and memory bandwidth. The
//! same code runs natively (`cargo bench --bench extract -- --layers`) and in wasm
//! (`Matcher.profileLayers`, `node bench/profile-wasm.mjs --layers`).

use std::fmt::Write;

use ::image::RgbImage;
use burn::tensor::{Device, Tensor};

use crate::error::{Error, Result};
use crate::image::NetInput;
use crate::model::{ConvBn, Ops};
use crate::pipeline::Ur2kid;
use crate::timing::{median, now_ms};

/// One convolution: its name, multiply-accumulates, the bytes it must move (input, output and
/// weights once each) and its median milliseconds.
#[derive(Clone, Debug)]
pub struct LayerRow {
    pub name: String,
    pub macs: f64,
    pub bytes: f64,
    pub ms: f64,
}

#[derive(Clone, Debug)]
pub struct LayerTable {
    /// GMAC/s of a 1024³ matmul and of the same MACs as a 1x1 convolution; the peak is the faster.
    pub matmul_gmacs: f64,
    pub conv_gmacs: f64,
    /// GB/s read and written by a 64 MB copy.
    pub copy_gbs: f64,
    /// The network's input, width and height.
    pub input: [usize; 2],
    pub rows: Vec<LayerRow>,
}

/// Times each convolution of `model`'s backbone (undilated) on `img` at the model's max size,
/// the median of `runs` runs after a warm-up, each on a copy of its input (and of the residual)
/// made before the clock starts (a kernel that takes over its input's buffer pays no copy for
/// it), with what the backend fuses into it: on the CPU the expanding layer's bias and ReLU6
/// and the depthwise layer's ReLU6 are all in the depthwise row, and the residual in the
/// projecting row.
pub fn layer_table(model: &Ur2kid, img: &RgbImage, runs: usize) -> Result<LayerTable> {
    let runs = runs.max(1);
    let device = model.device();
    let ops = Ops::for_device(device);
    let time = |x: &Tensor<4>, skip: Option<&Tensor<4>>, run: Run| timed(device, runs, x, skip, run);
    let (matmul_gmacs, conv_gmacs, copy_gbs) = peaks(device, ops, runs)?;
    let input = NetInput::new(img, model.config().max_size);
    let net = model.backbone();
    let mut rows = Vec::new();
    let elems = |t: &Tensor<4>| t.dims().iter().product::<usize>() as f64;
    let mut conv =
        |name: String, layer: &ConvBn, x: Tensor<4>, skip: Option<&Tensor<4>>, run: Run| -> Result<Tensor<4>> {
            let w = layer.weight.dims();
            let (y, ms) = time(&x, skip, run)?;
            let [_, _, h, wd] = y.dims();
            let weights = (w[0] * w[1] * w[2] * w[3]) as f64;
            rows.push(LayerRow {
                name,
                macs: weights * (h * wd) as f64,
                bytes: 4.0 * (elems(&x) + elems(&y) + weights),
                ms,
            });
            Ok(y)
        };
    let x = model.input_tensor(&input);
    let [_, _, height, width] = x.dims();
    let mut h = conv("stem 3x3/2".into(), &net.stem, x, None, &|x, _| net.stem_stage(x, ops))?;
    for (i, block) in net.blocks.iter().enumerate() {
        let x = h.clone();
        if let Some(expand) = &block.expand {
            h = conv(format!("block {i} expand 1x1"), expand, h, None, &|x, _| block.expand_stage(x, ops))?;
        }
        let k = block.depthwise.weight.dims()[2];
        let name = format!("block {i} depthwise {k}x{k}/{}", block.stride);
        h = conv(name, &block.depthwise, h, None, &|x, _| block.depthwise_stage(x, block.stride, 1, ops))?;
        // The residual, where there is one, is added by the projecting layer (on flex in its GEMM).
        let skip = block.residual.then_some(x);
        let name = format!("block {i} project 1x1{}", if block.residual { " + residual" } else { "" });
        h = conv(name, &block.project, h, skip.as_ref(), &|h, skip| block.project_stage(h, skip, ops))?;
    }
    Ok(LayerTable { matmul_gmacs, conv_gmacs, copy_gbs, input: [width, height], rows })
}

/// A layer run on its input and the residual it adds, if any.
type Run<'a> = &'a dyn Fn(Tensor<4>, Option<Tensor<4>>) -> Tensor<4>;

/// `run`'s output and median time over `runs` runs after a warm-up, each on its own copies of
/// `x` and `skip`, made before the clock starts.
fn timed(device: &Device, runs: usize, x: &Tensor<4>, skip: Option<&Tensor<4>>, run: Run) -> Result<(Tensor<4>, f64)> {
    let sync = || device.sync().map_err(|e| Error::Backend(format!("{e:?}")));
    let own = |t: &Tensor<4>| Tensor::<4>::from_data(t.to_data(), device);
    let mut out = run(own(x), skip.map(own));
    let mut ms = Vec::with_capacity(runs);
    for _ in 0..runs {
        let (input, skip) = (own(x), skip.map(own));
        sync()?;
        let t = now_ms();
        out = run(input, skip);
        sync()?;
        ms.push(now_ms() - t);
    }
    Ok((out, median(ms)))
}

/// What the machine does at best: GMAC/s of a 1024² matrix product and of the same MACs as a
/// 1x1 layer in the form the network runs it, and GB/s of a memory copy.
fn peaks(device: &Device, ops: Ops, runs: usize) -> Result<(f64, f64, f64)> {
    let n = 1024;
    let (a, b) = (Tensor::<2>::ones([n, n], device), Tensor::<2>::ones([n, n], device));
    let product = |_, _| a.clone().matmul(b.clone()).reshape([1, 1, n, n]);
    let (_, matmul_ms) = timed(device, runs, &Tensor::zeros([1, 1, 1, 1], device), None, &product)?;
    let pointwise = ConvBn::zeros(n, n, 1, 1, device);
    let as_layer = |x: Tensor<4>, _| match ops.rust_kernels() {
        true => {
            let dims = x.dims();
            pointwise.product_on(&x.into_data(), dims, Vec::new(), device)
        }
        false => pointwise.forward(x, 1, 1, ops),
    };
    let (_, conv_ms) = timed(device, runs, &Tensor::ones([1, n, 32, 32], device), None, &as_layer)?;
    let giga = |ms: f64| (n * n * n) as f64 / ms / 1e6;
    let floats = 1 << 24;
    let (from, mut to) = (vec![1f32; floats], vec![0f32; floats]);
    let mut copies = Vec::with_capacity(runs);
    for _ in 0..runs {
        let t = now_ms();
        to.copy_from_slice(&from);
        std::hint::black_box(&to);
        copies.push(now_ms() - t);
    }
    Ok((giga(matmul_ms), giga(conv_ms), 2.0 * 4.0 * floats as f64 / median(copies) / 1e6))
}

impl LayerTable {
    pub fn peak_gmacs(&self) -> f64 {
        self.matmul_gmacs.max(self.conv_gmacs)
    }

    /// The table in Markdown, the roofline column `min(peak, bandwidth x MAC/byte)`, and the
    /// totals by kind.
    pub fn markdown(&self) -> String {
        let peak = self.peak_gmacs();
        let [w, h] = self.input;
        let mut s = format!(
            "this machine: GEMM peak {peak:.1} GMAC/s (1024³: matmul {:.1}, as a 1x1 convolution {:.1}); copy {:.1} GB/s; input {w}x{h}\n",
            self.matmul_gmacs, self.conv_gmacs, self.copy_gbs
        );
        s.push_str("| layer | MMAC | ms | GMAC/s | % of GEMM peak | MAC/byte | roofline GMAC/s |\n|---|---:|---:|---:|---:|---:|---:|\n");
        for r in &self.rows {
            let rate = r.macs / r.ms / 1e6;
            let intensity = r.macs / r.bytes;
            let roof = peak.min(self.copy_gbs * intensity);
            let _ = writeln!(
                s,
                "| {} | {:.1} | {:.2} | {rate:.1} | {:.0}% | {intensity:.1} | {roof:.1} |",
                r.name,
                r.macs / 1e6,
                r.ms,
                100.0 * rate / peak
            );
        }
        let sum = |kind: &str| self.rows.iter().filter(|r| r.name.contains(kind)).map(|r| r.ms).sum::<f64>();
        let total: f64 = self.rows.iter().map(|r| r.ms).sum();
        let _ = writeln!(
            s,
            "convolutions {total:.0} ms (with their ReLU6): 1x1 {:.0} ms, depthwise {:.0} ms, stem {:.0} ms",
            sum("1x1"),
            sum("depthwise"),
            sum("stem")
        );
        s
    }
}
