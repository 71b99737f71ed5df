//! Extraction speed of one photo: per-stage milliseconds, median of several runs.
//!
//! cargo bench --bench extract -- [IMAGE] [OPTIONS] [--runs N] [--versus "OPTIONS"] [--layers]
//! OPTIONS: any option of `ur2kid::Config` as `--name value` (e.g. `--local-stride 8`).
//! `--layers` times every convolution of the backbone (at the undilated stride) as the network
//! runs it, on a copy of its input made before the clock starts, with what the backend fuses
//! into it (on flex: the expanding layer's bias and ReLU6 and the depthwise layer's ReLU6, all
//! in the depthwise row; the residual in the projecting row), and prints its MACs and GMAC/s
//! beside this machine's GEMM peak and memory bandwidth (a roofline).
//! `--versus` times a second configuration too, the two runs interleaved so that both see the
//! same machine, and prints the ratio (e.g. `--versus "--global gem"`: what the trained global
//! head costs). Default IMAGE: graf img1, 800x640, from the shared data.

use std::path::PathBuf;

use burn::tensor::Tensor;
use ur2kid::image::NetInput;
use ur2kid::model::Ops;
use ur2kid::pipeline::ExtractTimings;

#[path = "common.rs"]
mod common;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn report(model: &ur2kid::Ur2kid, timings: &[ExtractTimings]) -> f64 {
    let col = |f: fn(&ExtractTimings) -> f64| median(timings.iter().map(f).collect());
    println!(
        "{}: total {:.0} ms = preprocess {:.0} + network and global head {:.0} + detect {:.0} + describe {:.0}",
        model.config().summary(),
        col(|t| t.total_ms),
        col(|t| t.preprocess_ms),
        col(|t| t.network_ms),
        col(|t| t.detect_ms),
        col(|t| t.describe_ms)
    );
    col(|t| t.total_ms)
}

/// Median milliseconds of `f` over `runs` runs after one warm-up, the device synced after each.
fn time<T>(model: &ur2kid::Ur2kid, runs: usize, f: impl Fn() -> T) -> (T, f64) {
    let mut out = f();
    model.device().sync().expect("sync");
    let mut ms = Vec::with_capacity(runs);
    for _ in 0..runs {
        let t = std::time::Instant::now();
        out = f();
        model.device().sync().expect("sync");
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    (out, median(ms))
}

/// As [`time`] for a layer on `x`: each run gets its own copy of `x`, made before the clock
/// starts, so that a kernel that takes over its input's buffer pays no copy for it.
fn time_layer(
    model: &ur2kid::Ur2kid,
    runs: usize,
    x: &Tensor<4>,
    f: impl Fn(Tensor<4>) -> Tensor<4>,
) -> (Tensor<4>, f64) {
    let own = || Tensor::<4>::from_data(x.to_data(), model.device());
    let mut out = f(own());
    let mut ms = Vec::with_capacity(runs);
    for _ in 0..runs {
        let input = own();
        model.device().sync().expect("sync");
        let t = std::time::Instant::now();
        out = f(input);
        model.device().sync().expect("sync");
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    (out, median(ms))
}

/// One row of the roofline: a layer, its multiply-accumulates and the bytes it must move.
struct Layer {
    name: String,
    macs: f64,
    bytes: f64,
    ms: f64,
}

fn layers(model: &ur2kid::Ur2kid, img: &image::RgbImage, runs: usize) {
    let device = model.device();
    let ops = Ops::for_device(device);
    // The machine: the faster of a 1024³ matmul and the same MACs as a 1x1 convolution (flex
    // runs the latter faster), and the memory bandwidth of a 128 MB copy.
    let n = 1024;
    let (a, b) = (Tensor::<2>::ones([n, n], device), Tensor::<2>::ones([n, n], device));
    let (_, matmul_ms) = time(model, runs, || a.clone().matmul(b.clone()));
    let pointwise = ur2kid::model::ConvBn::zeros(n, n, 1, 1, device);
    let x = Tensor::<4>::ones([1, n, 32, 32], device);
    let (_, conv_ms) = time(model, runs, || pointwise.forward(x.clone(), 1, 1, ops));
    let peak = (n * n * n) as f64 / matmul_ms.min(conv_ms) / 1e6;
    let (from, mut to) = (vec![1f32; 1 << 25], vec![0f32; 1 << 25]);
    let copy_ms = median(
        (0..runs)
            .map(|_| {
                let t = std::time::Instant::now();
                to.copy_from_slice(&from);
                std::hint::black_box(&to);
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect(),
    );
    let bandwidth = 2.0 * 4.0 * (1u64 << 25) as f64 / copy_ms / 1e6;

    let input = NetInput::new(img, model.config().max_size);
    let net = model.backbone();
    let mut rows = Vec::new();
    let elems = |t: &Tensor<4>| t.dims().iter().product::<usize>() as f64;
    // `run` is the layer as the network runs it (with the ReLU6 that it fuses, if any).
    let mut conv = |name: String, layer: &ur2kid::model::ConvBn, x: Tensor<4>, run: &dyn Fn(Tensor<4>) -> Tensor<4>| {
        let w = layer.weight.dims();
        let (y, ms) = time_layer(model, runs, &x, run);
        let [_, _, h, wd] = y.dims();
        let macs = (w[0] * w[1] * w[2] * w[3] * h * wd) as f64;
        let bytes = 4.0 * (elems(&x) + elems(&y) + (w[0] * w[1] * w[2] * w[3]) as f64);
        rows.push(Layer { name, macs, bytes, ms });
        y
    };
    let stem = |x| net.stem_stage(x, ops);
    let mut h = conv("stem 3x3/2".into(), &net.stem, model.input_tensor(&input), &stem);
    for (i, block) in net.blocks.iter().enumerate() {
        let x = h.clone();
        if let Some(expand) = &block.expand {
            h = conv(format!("block {i} expand 1x1"), expand, h, &|x| block.expand_stage(x, ops));
        }
        let k = block.depthwise.weight.dims()[2];
        let name = format!("block {i} depthwise {k}x{k}/{}", block.stride);
        h = conv(name, &block.depthwise, h, &|x| block.depthwise_stage(x, block.stride, 1, ops));
        // The residual, where there is one, is added by the projecting layer (on flex in its GEMM).
        let skip = block.residual.then_some(x);
        let own = |t: &Tensor<4>| Tensor::<4>::from_data(t.to_data(), device);
        let name = format!("block {i} project 1x1{}", if block.residual { " + residual" } else { "" });
        h = conv(name, &block.project, h, &|h| block.project_stage(h, skip.as_ref().map(own), ops));
    }
    let [_, _, hh, ww] = model.input_tensor(&input).dims();
    println!(
        "\nthis machine: GEMM peak {peak:.1} GMAC/s (1024³: matmul {:.1}, as a 1x1 convolution {:.1}); copy {bandwidth:.1} GB/s; input {ww}x{hh}",
        (n * n * n) as f64 / matmul_ms / 1e6,
        (n * n * n) as f64 / conv_ms / 1e6
    );
    println!("| layer | MMAC | ms | GMAC/s | % of GEMM peak | MAC/byte | roofline GMAC/s |");
    println!("|---|---:|---:|---:|---:|---:|---:|");
    let total: f64 = rows.iter().map(|r| r.ms).sum();
    for r in &rows {
        let rate = r.macs / r.ms / 1e6;
        let intensity = r.macs / r.bytes;
        let roof = peak.min(bandwidth * intensity);
        println!(
            "| {} | {:.1} | {:.2} | {rate:.1} | {:.0}% | {intensity:.1} | {roof:.1} |",
            r.name,
            r.macs / 1e6,
            r.ms,
            100.0 * rate / peak
        );
    }
    let sum = |kind: &str| rows.iter().filter(|r| r.name.contains(kind)).map(|r| r.ms).sum::<f64>();
    println!(
        "convolutions {total:.0} ms (with their ReLU6): 1x1 {:.0} ms, depthwise {:.0} ms, stem {:.0} ms",
        sum("1x1"),
        sum("depthwise"),
        sum("stem")
    );
}

fn main() {
    let (config, rest) = common::config(&common::args());
    let runs: usize = common::value(&rest, "--runs").unwrap_or(5);
    let versus: Option<String> = common::value(&rest, "--versus");
    let image = rest
        .first()
        .filter(|a| !a.starts_with("--"))
        .map(PathBuf::from)
        .unwrap_or_else(|| common::data_dir().join("homography/oxford-affine/graf/img1.png"));
    let (mut model, adapter) = common::model(config.clone());
    let other = versus.map(|v| {
        let args: Vec<String> = v.split_whitespace().map(String::from).collect();
        let mut other = config.clone();
        other.apply_args(&args).unwrap_or_else(|e| panic!("--versus: {e}"));
        other
    });
    let img = ur2kid::image::open(&image).expect("image");
    println!(
        "{} ({}x{}), {adapter}, {} threads, median of {runs} runs{}:",
        image.display(),
        img.width(),
        img.height(),
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        if other.is_some() { ", the two configurations interleaved" } else { "" }
    );
    let configs: Vec<ur2kid::Config> = std::iter::once(config).chain(other).collect();
    let mut timings = vec![Vec::new(); configs.len()];
    for run in 0..=runs {
        for (k, c) in configs.iter().enumerate() {
            model.set_config(c.clone()).unwrap_or_else(|e| panic!("{e}"));
            let t = pollster::block_on(model.extract(&img)).expect("extract").timings;
            // The first round warms up.
            if run > 0 {
                timings[k].push(t);
            }
        }
    }
    let mut totals = Vec::new();
    for (c, t) in configs.iter().zip(&timings) {
        model.set_config(c.clone()).unwrap_or_else(|e| panic!("{e}"));
        totals.push(report(&model, t));
    }
    if let [a, b] = totals[..] {
        println!("ratio {:.2} (first / second)", a / b);
    }
    if rest.iter().any(|a| a == "--layers") {
        layers(&model, &img, runs);
    }
}
