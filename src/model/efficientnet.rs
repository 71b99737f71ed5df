//! EfficientNet-Lite (Tan & Le; the "lite" variant: ReLU6, no squeeze-excitation, fixed stem
//! and head), BatchNorm folded into the convolutions, TensorFlow "same" padding.
//!
//! The backbone can run its stride-8 and stride-16 stages at a finer stride (the dilation
//! trick); the stride-32 stage then runs on the cells of that output that make exactly the
//! stride-16 map the trained network computes, so the deeper stages stay as trained.

use burn::module::{Module, Param};
use burn::tensor::module::conv2d;
use burn::tensor::ops::{ConvOptions, PadMode};
use burn::tensor::{Device, Tensor, TensorData, s};
use serde::{Deserialize, Serialize};

use super::depthwise::Window;
use super::pointwise;
use crate::backend::{float_slice, floats_on_cpu};

/// Which pretrained EfficientNet-Lite.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Variant {
    Lite0,
    Lite1,
    Lite2,
}

/// One MBConv block's shape, as in the TensorFlow reference.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BlockSpec {
    pub in_channels: usize,
    pub out_channels: usize,
    pub expand_ratio: usize,
    pub kernel: usize,
    pub stride: usize,
}

impl Variant {
    pub fn name(self) -> &'static str {
        match self {
            Self::Lite0 => "lite0",
            Self::Lite1 => "lite1",
            Self::Lite2 => "lite2",
        }
    }

    pub fn parse(name: &str) -> Option<Self> {
        [Self::Lite0, Self::Lite1, Self::Lite2].into_iter().find(|v| v.name() == name)
    }

    fn multipliers(self) -> (f64, f64) {
        match self {
            Self::Lite0 => (1.0, 1.0),
            Self::Lite1 => (1.0, 1.1),
            Self::Lite2 => (1.1, 1.2),
        }
    }

    /// Blocks grouped by stage; stage 0's stem conv is separate.
    pub fn stages(self) -> Vec<Vec<BlockSpec>> {
        // (repeats, kernel, stride, expand, in, out) of EfficientNet-B0.
        const BASE: [(usize, usize, usize, usize, usize, usize); 7] = [
            (1, 3, 1, 1, 32, 16),
            (2, 3, 2, 6, 16, 24),
            (2, 5, 2, 6, 24, 40),
            (3, 3, 2, 6, 40, 80),
            (3, 5, 1, 6, 80, 112),
            (4, 5, 2, 6, 112, 192),
            (1, 3, 1, 6, 192, 320),
        ];
        let (width, depth) = self.multipliers();
        let filters = |c: usize| -> usize {
            let x = c as f64 * width;
            let mut new = (((x + 4.0) as usize) / 8 * 8).max(8);
            if (new as f64) < 0.9 * x {
                new += 8;
            }
            new
        };
        let last = BASE.len() - 1;
        BASE.iter()
            .enumerate()
            .map(|(i, &(repeats, kernel, stride, expand, cin, cout))| {
                // Lite keeps the first and last stage at one block and the stem at 32 channels.
                let repeats = if i == 0 || i == last { repeats } else { (repeats as f64 * depth).ceil() as usize };
                let cin = if i == 0 { cin } else { filters(cin) };
                let cout = filters(cout);
                (0..repeats)
                    .map(|r| BlockSpec {
                        in_channels: if r == 0 { cin } else { cout },
                        out_channels: cout,
                        expand_ratio: expand,
                        kernel,
                        stride: if r == 0 { stride } else { 1 },
                    })
                    .collect()
            })
            .collect()
    }

    /// Output channels of the stages the heads read: strides 4, 8, 16 and 32 (stages 2, 3, 5
    /// and 6 without its last block).
    pub fn stage_channels(self) -> [usize; 4] {
        let stages = self.stages();
        [1, 2, 4, 5].map(|i| stages[i].last().expect("a stage has blocks").out_channels)
    }

    pub fn blocks(self) -> Vec<BlockSpec> {
        self.stages().into_iter().flatten().collect()
    }
}

/// Convolution with BatchNorm folded in (weight and bias).
#[derive(Module, Debug)]
pub struct ConvBn {
    pub weight: Param<Tensor<4>>,
    pub bias: Param<Tensor<1>>,
    pub groups: usize,
}

impl ConvBn {
    pub fn zeros(cin: usize, cout: usize, kernel: usize, groups: usize, device: &Device) -> Self {
        let weight = Tensor::zeros([cout, cin / groups, kernel, kernel], device);
        let bias = Tensor::zeros([cout], device);
        Self { weight: Param::from_tensor(weight), bias: Param::from_tensor(bias), groups }
    }

    pub fn from_folded(w: Vec<f32>, shape: [usize; 4], b: Vec<f32>, groups: usize, device: &Device) -> Self {
        let weight = Tensor::from_data(TensorData::new(w, shape), device);
        let bias = Tensor::from_data(TensorData::new(b, [shape[0]]), device);
        Self { weight: Param::from_tensor(weight), bias: Param::from_tensor(bias), groups }
    }

    fn kernel(&self) -> usize {
        self.weight.dims()[2]
    }

    /// Stride 1 pads symmetrically; stride 2 pads as TensorFlow's "same" (extra on the right).
    fn same_padding(&self, [h, w]: [usize; 2], stride: usize, dilation: usize) -> [(usize, usize); 2] {
        let span = (self.kernel() - 1) * dilation + 1;
        let pad = |n: usize| -> (usize, usize) {
            let total = ((n.div_ceil(stride) - 1) * stride + span).saturating_sub(n);
            (total / 2, total - total / 2)
        };
        [pad(h), pad(w)]
    }

    /// The "same" window of this layer on an `h` x `w` map.
    fn window(&self, [h, w]: [usize; 2], stride: usize, dilation: usize) -> Window {
        let [ph, pw] = self.same_padding([h, w], stride, dilation);
        let span = (self.kernel() - 1) * dilation + 1;
        let out = |n: usize, (a, b): (usize, usize)| (n + a + b - span) / stride + 1;
        Window { kernel: self.kernel(), stride, dilation, pad: [ph.0, pw.0], out: [out(h, ph), out(w, pw)] }
    }

    /// This 1x1 layer on the CPU without its bias: `onto + weight · x` for `x` of `[n, cin, h, w]`,
    /// in `onto`'s buffer (empty: zeros; an expanding layer's bias goes into the depthwise pass).
    pub(crate) fn product_on(
        &self,
        x: &TensorData,
        [n, cin, h, w]: [usize; 4],
        onto: Vec<f32>,
        device: &Device,
    ) -> Tensor<4> {
        let cout = self.weight.dims()[0];
        let values =
            pointwise::product(&float_slice(x), &floats_on_cpu(self.weight.val()), [n, cin, cout, h * w], onto);
        Tensor::from_data(TensorData::new(values, [n, cout, h, w]), device)
    }

    /// `relu6` of this depthwise layer on `relu6(x + expand_bias)` (or on `x`), in one pass
    /// ([`Window::depthwise_relu6`]).
    fn depthwise_relu6(
        &self,
        x: Tensor<4>,
        stride: usize,
        dilation: usize,
        expand_bias: Option<Tensor<1>>,
    ) -> Tensor<4> {
        let [_, _, h, w] = x.dims();
        self.window([h, w], stride, dilation).depthwise_relu6(x, self.weight.val(), self.bias.val(), expand_bias)
    }

    /// `relu6` of this dense layer ([`Window::dense_relu6`]), for few input channels (the stem).
    fn dense_relu6(&self, x: Tensor<4>, stride: usize) -> Tensor<4> {
        let [_, _, h, w] = x.dims();
        self.window([h, w], stride, 1).dense_relu6(x, self.weight.val(), self.bias.val())
    }

    pub fn forward(&self, x: Tensor<4>, stride: usize, dilation: usize, ops: Ops) -> Tensor<4> {
        let [_, _, h, w] = x.dims();
        let k = self.kernel();
        let [ph, pw] = self.same_padding([h, w], stride, dilation);
        let options = |padding| ConvOptions {
            stride: [stride, stride],
            padding,
            dilation: [dilation, dilation],
            groups: self.groups,
        };
        // "Same" padding at stride 2 on an even side is one short at the start, (k/2 - 1, k/2).
        // burn pads such a map explicitly, a copy that cost more than the convolution on flex;
        // the kernel with a row (column) of zeros in front, padded (k/2, k/2), computes the same.
        if ops.symmetric_stride2 && stride == 2 && dilation == 1 && k % 2 == 1 && (ph.0 != ph.1 || pw.0 != pw.1) {
            let half = k / 2;
            let grow = |p: (usize, usize)| usize::from(p.0 != p.1);
            let weight = self.weight.val().pad([(grow(ph), 0), (grow(pw), 0)], PadMode::Constant(0.0));
            return conv2d(x, weight, Some(self.bias.val()), options([(half, half), (half, half)]));
        }
        conv2d(x, self.weight.val(), Some(self.bias.val()), options([ph, pw]))
    }
}

/// The forms of a few ops that each backend runs fastest, decided once per forward pass (comparing
/// devices is not free). `relu6`: on the CPU backends (flex, ndarray) outside autodiff the
/// network runs as Rust kernels over the maps' own buffers ([`Ops::rust_kernels`]), and a ReLU6
/// left over is one pass in place; on an autodiff flex device two one-sided clamps (flex runs
/// the two-sided `clamp` as a scalar loop); wgpu has one `clamp` kernel but builds each one-sided
/// clamp from a mask and a fill. `symmetric_stride2`: flex runs a stride-2 "same" convolution
/// faster with a zero-extended kernel than with the asymmetric padding burn would materialise
/// (`ConvBn::forward`). An autodiff device decides as the backend under it.
#[derive(Clone, Copy, Debug)]
pub struct Ops {
    relu6: Relu6,
    symmetric_stride2: bool,
}

impl Ops {
    #[allow(deprecated)] // Device::ndarray names the wasm CPU backend
    pub fn for_device(device: &Device) -> Self {
        let autodiff = device.is_autodiff();
        let device = &device.clone().without_autodiff();
        #[cfg(feature = "native")]
        let on_flex = *device == Device::flex();
        #[cfg(not(feature = "native"))]
        let on_flex = false;
        let on_cpu = on_flex || *device == Device::ndarray();
        let relu6 = match (on_cpu, autodiff) {
            (true, false) => Relu6::InPlace,
            // The in-place pass would cut the graph.
            (true, true) => Relu6::OneSided,
            (false, _) => Relu6::Clamp,
        };
        Self { relu6, symmetric_stride2: on_flex }
    }

    /// Where ReLU6 runs in place (the CPU backends outside autodiff), the stem and the depthwise
    /// layers run in Rust with the bias and ReLU6 on either side fused in ([`Window`]), and the
    /// 1x1 layers as gemm calls on the maps' buffers (`pointwise`): natively on flex, and in
    /// wasm on burn-ndarray, whose own convolutions ran the network 1.3-1.5x slower.
    pub fn rust_kernels(self) -> bool {
        self.relu6 == Relu6::InPlace
    }

    pub fn relu6(self, x: Tensor<4>) -> Tensor<4> {
        match self.relu6 {
            Relu6::Clamp => x.clamp(0.0, 6.0),
            Relu6::OneSided => x.clamp_min(0.0).clamp_max(6.0),
            Relu6::InPlace => relu6_in_place(x),
        }
    }
}

/// How [`Ops::relu6`] runs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Relu6 {
    Clamp,
    OneSided,
    /// One vectorised pass over the map's own buffer: flex and ndarray hand a tensor that
    /// nothing else holds over as its bytes and take them back, without copies.
    InPlace,
}

fn relu6_in_place(x: Tensor<4>) -> Tensor<4> {
    let device = x.device();
    let mut data = x.into_data();
    match data.as_mut_slice::<f32>() {
        Ok(v) => super::depthwise::relu6(v),
        Err(_) => return Tensor::from_data(data, &device).clamp(0.0, 6.0),
    }
    Tensor::from_data(data, &device)
}

/// Inverted residual block: 1x1 expand, depthwise kxk, 1x1 project.
#[derive(Module, Debug)]
pub struct MbConv {
    pub expand: Option<ConvBn>,
    pub depthwise: ConvBn,
    pub project: ConvBn,
    pub stride: usize,
    pub residual: bool,
}

impl MbConv {
    pub fn zeros(spec: BlockSpec, device: &Device) -> Self {
        let mid = spec.in_channels * spec.expand_ratio;
        Self {
            expand: (spec.expand_ratio != 1).then(|| ConvBn::zeros(spec.in_channels, mid, 1, 1, device)),
            depthwise: ConvBn::zeros(mid, mid, spec.kernel, mid, device),
            project: ConvBn::zeros(mid, spec.out_channels, 1, 1, device),
            stride: spec.stride,
            residual: spec.stride == 1 && spec.in_channels == spec.out_channels,
        }
    }

    /// `dilated` runs a stride-2 block at stride 1; `dilation` applies to the depthwise conv.
    pub fn forward(&self, x: Tensor<4>, dilation: usize, dilated: bool, ops: Ops) -> Tensor<4> {
        let stride = if dilated { 1 } else { self.stride };
        if ops.rust_kernels() {
            return self.forward_on_buffers(x, stride, dilation).0;
        }
        let skip = self.residual.then(|| x.clone());
        let h = self.expand_stage(x, ops);
        self.project_stage(self.depthwise_stage(h, stride, dilation, ops), skip, ops)
    }

    /// [`Self::forward`], and its input back. A tensor that something else holds is copied to
    /// be read (burn-flex copies it twice, burn-ndarray a value at a time), so a stage's output
    /// goes into the next block alone and comes back from it.
    pub fn forward_keeping_input(
        &self,
        x: Tensor<4>,
        dilation: usize,
        dilated: bool,
        ops: Ops,
    ) -> (Tensor<4>, Tensor<4>) {
        if ops.rust_kernels() && self.expand.is_some() && !self.residual {
            let device = x.device();
            let stride = if dilated { 1 } else { self.stride };
            let (out, input) = self.forward_on_buffers(x, stride, dilation);
            return (out, Tensor::from_data(input.expect("an expanding block only reads its input"), &device));
        }
        (self.forward(x.clone(), dilation, dilated, ops), x)
    }

    /// The block as [`Self::expand_stage`], [`Self::depthwise_stage`] and
    /// [`Self::project_stage`] run it on the CPU, over the maps' own buffers: the input is read
    /// once for the expanding layer, and where there is a residual it becomes the output. The
    /// input comes back where it was only read.
    fn forward_on_buffers(&self, x: Tensor<4>, stride: usize, dilation: usize) -> (Tensor<4>, Option<TensorData>) {
        let (dims, device) = (x.dims(), x.device());
        let input = x.into_data();
        let (expanded, skip, unused) = match &self.expand {
            Some(expand) => {
                let expanded = expand.product_on(&input, dims, Vec::new(), &device);
                match self.residual {
                    true => (expanded, Some(input), None),
                    false => (expanded, None, Some(input)),
                }
            }
            None => {
                let skip = self.residual.then(|| input.clone());
                (Tensor::from_data(input, &device), skip, None)
            }
        };
        let h = self.depthwise.depthwise_relu6(expanded, stride, dilation, self.expand.as_ref().map(|e| e.bias.val()));
        (self.project_on(h, skip), unused)
    }

    /// The projecting layer on the CPU: `skip + bias + weight · h` (no `skip`: zeros), in `skip`'s
    /// own buffer.
    fn project_on(&self, h: Tensor<4>, skip: Option<TensorData>) -> Tensor<4> {
        let [n, _, oh, ow] = h.dims();
        let cout = self.project.weight.dims()[0];
        let out = skip.map(|s| s.try_into_vec::<f32>().expect("a float map")).unwrap_or_default();
        let out = pointwise::add_bias(out, &floats_on_cpu(self.project.bias.val()), [n, cout, oh * ow]);
        let (dims, device) = (h.dims(), h.device());
        self.project.product_on(&h.into_data(), dims, out, &device)
    }

    /// The expanding 1x1 layer and its ReLU6; the CPU kernels leave the bias and the ReLU6 to
    /// [`Self::depthwise_stage`].
    pub fn expand_stage(&self, x: Tensor<4>, ops: Ops) -> Tensor<4> {
        match &self.expand {
            Some(expand) if ops.rust_kernels() => {
                let (dims, device) = (x.dims(), x.device());
                expand.product_on(&x.into_data(), dims, Vec::new(), &device)
            }
            Some(expand) => ops.relu6(expand.forward(x, 1, 1, ops)),
            None => x,
        }
    }

    /// The projecting 1x1 layer and the residual; on the CPU one GEMM onto the bias and `skip`.
    pub fn project_stage(&self, h: Tensor<4>, skip: Option<Tensor<4>>, ops: Ops) -> Tensor<4> {
        if ops.rust_kernels() {
            return self.project_on(h, skip.map(Tensor::into_data));
        }
        let h = self.project.forward(h, 1, 1, ops);
        match skip {
            Some(x) => h + x,
            None => h,
        }
    }

    /// The depthwise layer and its ReLU6; on the CPU one pass that also applies the expanding
    /// layer's bias and ReLU6 ([`Window::depthwise_relu6`]).
    pub fn depthwise_stage(&self, h: Tensor<4>, stride: usize, dilation: usize, ops: Ops) -> Tensor<4> {
        match ops.rust_kernels() {
            true => self.depthwise.depthwise_relu6(h, stride, dilation, self.expand.as_ref().map(|e| e.bias.val())),
            false => ops.relu6(self.depthwise.forward(h, stride, dilation, ops)),
        }
    }
}

/// Stage outputs of the backbone.
pub struct Stages {
    /// Stride 2 (end of stage 1), for match-time refinement.
    pub c0: Tensor<4>,
    /// Stride 4 (end of stage 2).
    pub c1: Tensor<4>,
    /// End of stage 3: stride 8, or the local stride when finer.
    pub c2: Tensor<4>,
    /// End of stage 5: stride 16, or the local stride when finer.
    pub c3: Tensor<4>,
    /// Stride 32 (end of stage 6 without its 320-channel block).
    pub c4: Tensor<4>,
}

/// The feature extractor: stem and MBConv blocks up to the stride-32 stage.
#[derive(Module, Debug)]
pub struct Backbone {
    pub stem: ConvBn,
    pub blocks: Vec<MbConv>,
    /// Block indices where stages 2, 3, 5 and 6 end (inclusive).
    pub stage_ends: Vec<usize>,
}

impl Backbone {
    pub fn zeros(variant: Variant, device: &Device) -> Self {
        let stages = variant.stages();
        let mut ends = Vec::new();
        let mut count = 0;
        for (i, s) in stages.iter().enumerate() {
            count += s.len();
            if [1, 2, 4, 5].contains(&i) {
                ends.push(count - 1);
            }
        }
        // The final 320-channel stage feeds only the classifier.
        let blocks = stages[..6].iter().flatten().map(|&s| MbConv::zeros(s, device)).collect();
        Self { stem: ConvBn::zeros(3, 32, 3, 1, device), blocks, stage_ends: ends }
    }

    /// The stem and its ReLU6, fused on the CPU ([`Window::dense_relu6`]).
    pub fn stem_stage(&self, x: Tensor<4>, ops: Ops) -> Tensor<4> {
        match ops.rust_kernels() {
            true => self.stem.dense_relu6(x, 2),
            false => ops.relu6(self.stem.forward(x, 2, 1, ops)),
        }
    }

    /// Runs the network on normalised NCHW input. Stages 3-5 run no coarser than
    /// `local_stride` (4, 8 or 16): each stride-2 block past it runs at stride 1 and the
    /// layers after it dilated (à trous), so c2 and c3 come at `local_stride` on the grid of
    /// the stride-`local_stride` layer. Stage 6 then runs on the cells of the trained
    /// stride-16 lattice.
    pub fn forward(&self, x: Tensor<4>, local_stride: usize) -> Stages {
        let ops = Ops::for_device(&x.device());
        self.forward_with(x, local_stride, ops)
    }

    fn forward_with(&self, x: Tensor<4>, local_stride: usize, ops: Ops) -> Stages {
        let [e1, e2, e3, e4] = [self.stage_ends[0], self.stage_ends[1], self.stage_ends[2], self.stage_ends[3]];
        let mut h = self.stem_stage(x, ops);
        let (mut stride, mut dilation) = (2, 1);
        let mut outs = Vec::with_capacity(5);
        // A stage's output, kept once the next block has read it.
        let mut keep = false;
        for (i, block) in self.blocks.iter().enumerate() {
            if i == e3 + 1 && dilation > 1 {
                // Trained stride-16 cell j is centred on dense cell d*j + d - 1, as each
                // stride-2 "same" layer centres output j on input 2j + 1.
                let d = dilation;
                outs.extend(std::mem::take(&mut keep).then(|| h.clone()));
                h = h.slice(s![.., .., (d - 1)..;d, (d - 1)..;d]);
                dilation = 1;
            }
            let dilated = block.stride == 2 && i <= e3 && stride >= local_stride;
            h = match std::mem::take(&mut keep) {
                true => {
                    let (out, input) = block.forward_keeping_input(h, dilation, dilated, ops);
                    outs.push(input);
                    out
                }
                false => block.forward(h, dilation, dilated, ops),
            };
            match dilated {
                true => dilation *= 2,
                false => stride *= block.stride,
            }
            keep = i == 0 || [e1, e2, e3, e4].contains(&i);
        }
        outs.extend(keep.then_some(h));
        let mut it = outs.into_iter();
        Stages {
            c0: it.next().unwrap(),
            c1: it.next().unwrap(),
            c2: it.next().unwrap(),
            c3: it.next().unwrap(),
            c4: it.next().unwrap(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// burn's own forms of every op, the reference the others are checked against.
    const BURN_FORMS: Ops = Ops { relu6: Relu6::Clamp, symmetric_stride2: false };

    #[test]
    #[cfg(feature = "native")]
    fn the_fused_depthwise_layer_matches_burns_convolution_and_clamps() {
        let device = Device::flex();
        let mut rng = crate::rng::Rng(99);
        let mut next = move || rng.unit();
        let burn = BURN_FORMS;
        // Odd and even sides, both strides, dilation, the asymmetric "same" padding, and rows of
        // several register blocks.
        for (k, stride, dilation, h, w) in [
            (3, 1, 1, 7, 9),
            (3, 2, 1, 8, 10),
            (5, 2, 1, 9, 8),
            (5, 1, 2, 11, 6),
            (3, 2, 1, 7, 7),
            (5, 1, 1, 6, 70),
            (3, 2, 1, 5, 131),
            (5, 2, 1, 4, 64),
            (5, 2, 1, 6, 9),
        ] {
            let c = 3;
            let weight: Vec<f32> = (0..c * k * k).map(|_| next() - 0.5).collect();
            let bias: Vec<f32> = (0..c).map(|_| next() * 2.0 - 1.0).collect();
            let conv = ConvBn::from_folded(weight, [c, 1, k, k], bias, c, &device);
            let x: Vec<f32> = (0..c * h * w).map(|_| next() * 12.0 - 3.0).collect();
            let x = Tensor::<4>::from_data(TensorData::new(x, [1, c, h, w]), &device);
            let expand_bias: Vec<f32> = (0..c).map(|_| next() * 4.0 - 2.0).collect();
            let expand_bias = Tensor::<1>::from_data(TensorData::new(expand_bias, [c]), &device);
            for expanded in [false, true] {
                let shift = expand_bias.clone().reshape([1, c, 1, 1]);
                let input = if expanded { burn.relu6(x.clone() + shift) } else { x.clone() };
                let want = burn.relu6(conv.forward(input, stride, dilation, burn));
                let got = conv.depthwise_relu6(x.clone(), stride, dilation, expanded.then(|| expand_bias.clone()));
                let diff = max_diff(got, want);
                assert!(diff < 1e-5, "k {k} stride {stride} dilation {dilation} {h}x{w}: {diff}");
            }
        }
    }

    #[test]
    #[cfg(feature = "native")]
    fn the_fused_stem_matches_burns_convolution_and_clamps() {
        let device = Device::flex();
        let mut rng = crate::rng::Rng(7);
        let mut next = move || rng.unit();
        let burn = BURN_FORMS;
        // Odd and even sides (the "same" padding both ways), rows wider and narrower than a register block.
        for (k, stride, cin, cout, h, w) in
            [(3, 2, 3, 32, 9, 70), (3, 2, 3, 5, 8, 10), (5, 1, 2, 4, 7, 33), (3, 2, 1, 3, 5, 5)]
        {
            let weight: Vec<f32> = (0..cout * cin * k * k).map(|_| next() - 0.5).collect();
            let bias: Vec<f32> = (0..cout).map(|_| next() * 2.0 - 1.0).collect();
            let conv = ConvBn::from_folded(weight, [cout, cin, k, k], bias, 1, &device);
            let x: Vec<f32> = (0..2 * cin * h * w).map(|_| next() * 12.0 - 3.0).collect();
            let x = Tensor::<4>::from_data(TensorData::new(x, [2, cin, h, w]), &device);
            let want = burn.relu6(conv.forward(x.clone(), stride, 1, burn));
            let diff = max_diff(conv.dense_relu6(x, stride), want);
            assert!(diff < 1e-5, "k {k} stride {stride} {cin}->{cout} {h}x{w}: {diff}");
        }
    }

    #[test]
    #[cfg(feature = "native")]
    fn relu6_in_place_clamps_and_leaves_a_shared_map_alone() {
        let device = Device::flex();
        let values: Vec<f32> = (0..4 * 5 * 6).map(|i| (i as f32 - 60.0) * 0.17).collect();
        let x = Tensor::<4>::from_data(TensorData::new(values.clone(), [1, 4, 5, 6]), &device);
        let kept = x.clone();
        let in_place = Ops { relu6: Relu6::InPlace, ..Ops::for_device(&device) };
        let got = in_place.relu6(x).into_data().try_to_vec::<f32>().unwrap();
        let want: Vec<f32> = values.iter().map(|v| v.clamp(0.0, 6.0)).collect();
        assert_eq!(got, want);
        assert_eq!(kept.into_data().try_to_vec::<f32>().unwrap(), values, "a map someone else holds must not change");
        assert_eq!(Ops::for_device(&device).relu6, Relu6::InPlace);
        assert_eq!(Ops::for_device(&Device::autodiff(device)).relu6, Relu6::OneSided);
    }

    /// Lite0's shape with small pseudo-random weights.
    fn random_backbone(device: &Device) -> Backbone {
        let mut state = 12345u64;
        let mut conv = |cin: usize, cout: usize, k: usize, groups: usize| {
            let n = cout * cin / groups * k * k;
            let mut next = || {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.6
            };
            let w = (0..n).map(|_| next() / ((cin / groups * k * k) as f32).sqrt()).collect();
            let b = (0..cout).map(|_| next() * 0.1).collect();
            ConvBn::from_folded(w, [cout, cin / groups, k, k], b, groups, device)
        };
        let mut net = Backbone::zeros(Variant::Lite0, device);
        net.stem = conv(3, 32, 3, 1);
        for (block, spec) in net.blocks.iter_mut().zip(Variant::Lite0.blocks()) {
            let mid = spec.in_channels * spec.expand_ratio;
            if block.expand.is_some() {
                block.expand = Some(conv(spec.in_channels, mid, 1, 1));
            }
            block.depthwise = conv(mid, mid, spec.kernel, mid);
            block.project = conv(mid, spec.out_channels, 1, 1);
        }
        net
    }

    fn max_diff(a: Tensor<4>, b: Tensor<4>) -> f32 {
        assert_eq!(a.dims(), b.dims());
        (a - b).abs().max().into_scalar()
    }

    #[test]
    fn a_zero_extended_kernel_gives_same_padding_at_stride_2() {
        let device = Device::flex();
        let asymmetric = Ops { relu6: Relu6::OneSided, ..BURN_FORMS };
        let symmetric = Ops { symmetric_stride2: true, ..asymmetric };
        for (k, groups, cin, cout, h, w) in
            [(3, 8, 8, 8, 20, 26), (5, 6, 6, 6, 17, 22), (3, 1, 3, 5, 16, 15), (5, 4, 4, 4, 9, 9)]
        {
            let weight =
                Tensor::random([cout, cin / groups, k, k], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
            let bias = Tensor::random([cout], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
            let conv = ConvBn { weight: Param::from_tensor(weight), bias: Param::from_tensor(bias), groups };
            let x = Tensor::<4>::random([1, cin, h, w], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
            let (a, b) = (conv.forward(x.clone(), 2, 1, asymmetric), conv.forward(x, 2, 1, symmetric));
            assert_eq!(a.dims(), [1, cout, h.div_ceil(2), w.div_ceil(2)]);
            assert!(max_diff(a, b) < 1e-4, "k {k}, {h}x{w}");
        }
    }

    #[test]
    #[allow(deprecated)] // Device::ndarray: the wasm CPU backend
    fn the_network_on_cpu_kernels_matches_burns_forms() {
        for device in [Device::flex(), Device::ndarray()] {
            let net = random_backbone(&device);
            let x = Tensor::<4>::random([1, 3, 70, 90], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
            let cpu = Ops::for_device(&device);
            assert!(cpu.rust_kernels(), "{device:?}");
            for local_stride in [8, 16] {
                let (got, want) = (
                    net.forward_with(x.clone(), local_stride, cpu),
                    net.forward_with(x.clone(), local_stride, BURN_FORMS),
                );
                for (got, want) in
                    [(got.c0, want.c0), (got.c1, want.c1), (got.c2, want.c2), (got.c3, want.c3), (got.c4, want.c4)]
                {
                    let scale: f32 = want.clone().abs().max().into_scalar();
                    let diff = max_diff(got, want);
                    assert!(
                        diff <= 1e-4 * scale.max(1.0),
                        "{device:?}, local stride {local_stride}: {diff} of {scale}"
                    );
                }
            }
        }
    }

    #[test]
    fn dense_stages_contain_the_trained_lattice() {
        let device = Device::flex();
        let net = random_backbone(&device);
        let x = Tensor::<4>::random([1, 3, 64, 96], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
        let [s4, s8, s16] = [4, 8, 16].map(|s| net.forward(x.clone(), s));
        assert_eq!(s4.c2.dims(), [1, 40, 16, 24]);
        assert_eq!(s8.c3.dims(), [1, 112, 8, 12]);
        // Trained cell j of a stride-2s map is dense cell 2j + 1 of the stride-s map.
        let odd = |t: Tensor<4>| t.slice(s![.., .., 1..;2, 1..;2]);
        assert!(max_diff(odd(s4.c2.clone()), s8.c2.clone()) < 1e-4);
        assert!(max_diff(odd(s8.c3.clone()), s16.c3.clone()) < 1e-4);
        assert!(max_diff(odd(s4.c3), s8.c3) < 1e-4);
        assert!(max_diff(s4.c4.clone(), s16.c4.clone()) < 1e-4);
        assert!(max_diff(s8.c4, s16.c4) < 1e-4);
    }
}
