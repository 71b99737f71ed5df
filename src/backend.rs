//! Which device runs the pipeline, chosen at run time. The pipeline itself never asks.

use crate::error::{Error, Result};
use burn::tensor::{Device, Tensor, TensorData};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BackendChoice {
    /// wgpu on a hardware adapter, else the CPU (a software adapter such as SwiftShader or
    /// lavapipe ran 3-4x slower than the CPU backend here).
    Auto,
    /// burn-flex natively, burn-ndarray in wasm.
    Cpu,
    /// burn-ndarray (the wasm CPU backend), also natively for comparison.
    Ndarray,
    /// burn's wgpu backend: WebGPU in the browser, Vulkan/Metal/DX12 natively.
    Wgpu,
}

impl std::str::FromStr for BackendChoice {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "auto" => Ok(Self::Auto),
            "cpu" | "flex" => Ok(Self::Cpu),
            "ndarray" => Ok(Self::Ndarray),
            "wgpu" | "webgpu" | "gpu" => Ok(Self::Wgpu),
            other => {
                Err(Error::InvalidArgument(format!("unknown backend {other:?}; expected auto, cpu, ndarray or webgpu")))
            }
        }
    }
}

/// A ready device and what it is.
#[derive(Clone, Debug)]
pub struct Backend {
    pub device: Device,
    /// "cpu" or "webgpu" (in the browser) / "wgpu" (natively).
    pub kind: &'static str,
    /// The library and adapter, for people to read.
    pub adapter: String,
    /// A CPU pretending to be a GPU (SwiftShader, lavapipe).
    pub software: bool,
}

impl Backend {
    pub async fn new(choice: BackendChoice) -> Result<Self> {
        match choice {
            BackendChoice::Cpu => Ok(cpu()),
            BackendChoice::Ndarray => Ok(ndarray()),
            BackendChoice::Wgpu => wgpu().await,
            BackendChoice::Auto => Ok(wgpu().await.ok().filter(|b| !b.software).unwrap_or_else(cpu)),
        }
    }

    /// The backend named by `$UR2KID_BACKEND`, else the CPU.
    pub async fn from_env() -> Result<Self> {
        match std::env::var("UR2KID_BACKEND") {
            Ok(name) => Self::new(name.parse()?).await,
            Err(_) => Ok(cpu()),
        }
    }
}

/// A map's floats, borrowed where its bytes are f32 already (the CPU backends hand a tensor
/// that nothing else holds over as its own buffer).
pub fn float_slice(data: &TensorData) -> std::borrow::Cow<'_, [f32]> {
    match data.as_slice::<f32>() {
        Ok(v) => std::borrow::Cow::Borrowed(v),
        Err(_) => std::borrow::Cow::Owned(data.try_to_vec::<f32>().expect("a float map")),
    }
}

/// A tensor's floats on a CPU backend. burn-ndarray reads a tensor that something else holds
/// (every parameter, every stage a later head reads) through its n-dimensional iterator, a value
/// at a time (about 15 ns a value in wasm, 3 million weights a photo); a product by one first
/// gives the copy a buffer of its own in one vectorised pass.
#[allow(deprecated)] // Device::ndarray names the wasm CPU backend
pub fn floats_on_cpu<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    let t = if t.device() == Device::ndarray() { t * 1.0 } else { t };
    t.into_data().try_into_vec::<f32>().expect("a float tensor")
}

/// Whether `device` computes on the CPU (flex, ndarray), where reading a tensor back is a copy.
#[allow(deprecated)] // Device::ndarray names the wasm CPU backend
pub fn on_cpu(device: &Device) -> bool {
    let device = device.clone().without_autodiff();
    #[cfg(feature = "native")]
    if device == Device::flex() {
        return true;
    }
    device == Device::ndarray()
}

/// The row blocks [`split_matmul`] should cut a matmul into on `device`: burn-ndarray runs a
/// matmul's batches in parallel but each on one thread, so in the threaded wasm build one block
/// per thread of the pool; 1 elsewhere (flex and wgpu parallelise a matmul themselves, and
/// native ndarray is only there to compare with wasm).
#[allow(deprecated)] // Device::ndarray names the wasm CPU backend
pub fn matmul_parts(device: &Device) -> usize {
    match cfg!(target_arch = "wasm32") && device.clone().without_autodiff() == Device::ndarray() {
        true => rayon::current_num_threads(),
        false => 1,
    }
}

/// `lhs.matmul(rhs)` with `lhs`'s rows in `parts` batches (zero rows added up to a multiple of
/// `parts`, and dropped after). Each output row is computed as without the split.
pub fn split_matmul(lhs: Tensor<2>, rhs: Tensor<2>, parts: usize) -> Tensor<2> {
    let [rows, inner] = lhs.dims();
    let cols = rhs.dims()[1];
    if parts <= 1 || rows < 2 * parts {
        return lhs.matmul(rhs);
    }
    let block = rows.div_ceil(parts);
    let lhs = match block * parts - rows {
        0 => lhs,
        extra => Tensor::cat(vec![lhs.clone(), Tensor::zeros([extra, inner], &lhs.device())], 0),
    };
    let out = lhs.reshape([parts, block, inner]).matmul(rhs.reshape([1, inner, cols])).reshape([parts * block, cols]);
    if parts * block == rows { out } else { out.slice([0..rows, 0..cols]) }
}

#[allow(deprecated)] // burn-ndarray is the CPU backend that builds for wasm32
fn ndarray() -> Backend {
    Backend { device: Device::ndarray(), kind: "cpu", adapter: format!("ndarray ({})", threads()), software: false }
}

#[cfg(feature = "native")]
fn cpu() -> Backend {
    Backend { device: Device::flex(), kind: "cpu", adapter: format!("flex ({})", threads()), software: false }
}

#[cfg(not(feature = "native"))]
fn cpu() -> Backend {
    ndarray()
}

fn threads() -> String {
    if cfg!(target_arch = "wasm32") {
        // 1 unless this is the threaded build and its pool was started.
        match rayon::current_num_threads() {
            1 => "wasm, 1 thread".into(),
            n => format!("wasm, {n} threads"),
        }
    } else {
        let n = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
        format!("{n} threads")
    }
}

#[cfg(feature = "wgpu")]
async fn wgpu() -> Result<Backend> {
    use std::sync::OnceLock;
    // A wgpu runtime registers once per process; later callers share it.
    static READY: OnceLock<std::result::Result<Backend, String>> = OnceLock::new();
    if READY.get().is_none() {
        let made = init_wgpu().await;
        let _ = READY.set(made);
    }
    READY.get().expect("set above").clone().map_err(Error::Backend)
}

#[cfg(feature = "wgpu")]
async fn init_wgpu() -> std::result::Result<Backend, String> {
    #[cfg(target_arch = "wasm32")]
    if !navigator_has_gpu() {
        return Err("WebGPU is not available in this browser (navigator.gpu is missing)".into());
    }
    let (device, setup) =
        Device::wgpu_options().init_with_setup_async().await.map_err(|e| format!("WebGPU/wgpu did not start: {e}"))?;
    let info = setup.adapter.get_info();
    let kind = if cfg!(target_arch = "wasm32") { "webgpu" } else { "wgpu" };
    let software = matches!(info.device_type, burn::tensor::wgpu::wgpu::DeviceType::Cpu);
    let adapter = format!(
        "{}{} ({:?})",
        if info.name.is_empty() { "unnamed adapter" } else { &info.name },
        if software { ", software" } else { "" },
        info.backend
    );
    Ok(Backend { device, kind, adapter, software })
}

#[cfg(all(feature = "wgpu", target_arch = "wasm32"))]
fn navigator_has_gpu() -> bool {
    let global = js_sys::global();
    js_sys::Reflect::get(&global, &"navigator".into())
        .ok()
        .filter(|n| !n.is_undefined())
        .and_then(|n| js_sys::Reflect::get(&n, &"gpu".into()).ok())
        .is_some_and(|g| !g.is_undefined() && !g.is_null())
}

#[cfg(not(feature = "wgpu"))]
async fn wgpu() -> Result<Backend> {
    Err(Error::Backend("this build has no wgpu backend (enable the `wgpu` feature)".into()))
}

/// Keeps freed memory in the process instead of handing it back to the kernel (glibc only;
/// elsewhere a no-op). The CPU backend frees and allocates buffers of tens of MB per layer;
/// returning each one costs page faults and, with two threads, TLB shootdowns: the dilated
/// extraction of an 800x640 photo took 0.42-0.47 s without this, 0.34-0.38 s with it. The
/// price is that the process keeps its peak memory until it exits, so this is for programs
/// that extract repeatedly (the CLI and the benchmarks call it).
pub fn retain_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator thresholds; it is safe to call at any time.
    unsafe {
        // 32 MB is glibc's largest mmap threshold; bigger blocks are still mapped per call.
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TOP_PAD, 256 << 20);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;

    #[test]
    #[allow(deprecated)] // Device::ndarray: the backend the split is for
    fn a_split_matmul_gives_the_rows_of_the_whole_one() {
        let device = Device::ndarray();
        let (rows, inner, cols) = (11, 5, 3);
        let values =
            |n: usize, seed: f32| (0..n).map(|i| ((i as f32 * 0.37 + seed).sin() * 4.0).round()).collect::<Vec<f32>>();
        let lhs = Tensor::<2>::from_data(TensorData::new(values(rows * inner, 0.1), [rows, inner]), &device);
        let rhs = Tensor::<2>::from_data(TensorData::new(values(inner * cols, 0.7), [inner, cols]), &device);
        let whole = lhs.clone().matmul(rhs.clone()).into_data();
        for parts in [1, 2, 3, 4, 5, 8] {
            let split = split_matmul(lhs.clone(), rhs.clone(), parts);
            assert_eq!(split.dims(), [rows, cols], "{parts} parts");
            assert_eq!(split.into_data(), whole, "{parts} parts");
        }
        // A transposed right-hand side, as matching passes it.
        let rhs_t = Tensor::<2>::from_data(TensorData::new(values(cols * inner, 0.7), [cols, inner]), &device);
        let whole = lhs.clone().matmul(rhs_t.clone().transpose()).into_data();
        assert_eq!(split_matmul(lhs, rhs_t.transpose(), 4).into_data(), whole);
    }
}
