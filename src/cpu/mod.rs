//! The project's hand-written CPU kernels, behind one boundary: the only module with
//! `unsafe` code. Each kernel is a burn backend extension for `Flex` and
//! `Autodiff<Flex>`; every other backend (wgpu, CUDA) keeps burn's generic operations.
//!
//! - [`conv`]: every convolution of both networks (im2col + GEMM in cache tiles, a direct
//!   AVX-512 kernel for layers with few channels, AMX bf16 for inference), fused with the
//!   bias, a residual and a ReLU;
//! - [`depthwise`]: depthwise convolutions (EfficientNet-Lite0's), forward and backward;
//! - [`batch_norm`]: training-mode batch norm (with the residual add and ReLU);
//! - [`max_pool`], [`upsample`]: the encoder's max-pool and the decoder's 2x nearest
//!   upsampling;
//! - [`sampler`]: the bilinear sampler of inverse warping;
//! - [`photometric`], [`mean_filter`]: the fused photometric error (SSIM and L1) and
//!   SSIM's 3x3 mean filter;
//! - [`allocator`]: glibc's allocation policy for the binary;
//! - [`switches`]: the registry of every `INDOOR_GEONET_*` environment switch.
//!
//! This file holds their plumbing: which tensors they run ([`runs_on_cpu_kernels`]), the
//! one switch back to burn's generic operations ([`force_generic`],
//! `INDOOR_GEONET_GENERIC_KERNELS`), raw f32 / f64 views of flex tensors, new tensors
//! from vectors, and the gradient through a ReLU.
//!
//! One way in: each kernel's entry point is a `try_*` that returns the kernel's result
//! where it applies and `None` where it does not, and the caller keeps burn's path for
//! `None` (the networks' layers in `model::layers`, SSIM's filter in `loss::ssim`, the
//! photometric error in `loss::photometric`, sampling in `geometry::warp`). Where it
//! applies is the kernel's decision, by one rule: flex tensors of f32 or f64
//! ([`runs_on_cpu_kernels`]), the generic kernels not forced, and the kernel's own
//! switch ([`switches`]) unset.
#![allow(unsafe_code)]

pub mod allocator;
pub mod batch_norm;
pub mod conv;
pub mod depthwise;
pub mod max_pool;
pub mod mean_filter;
pub mod photometric;
pub mod sampler;
pub mod upsample;

use burn::backend::flex::{FlexTensor, Layout};
use burn::backend::{Bytes, DType, DispatchDevice, Shape};
use burn::tensor::Tensor;

/// Whether every tensor is on the flex backend (with or without autodiff) and all share
/// one dtype, f32 or f64: the tensors the hand-written kernels run.
pub fn runs_on_cpu_kernels<const D: usize>(tensors: &[&Tensor<D>]) -> bool {
    let Some(first) = tensors.first() else { return false };
    let dtype = first.dtype();
    matches!(dtype, DType::F32 | DType::F64) && tensors.iter().all(|t| t.dtype() == dtype && is_flex(&t.device()))
}

/// Whether `device` is the flex CPU backend, with or without autodiff.
pub fn is_flex(device: &burn::tensor::Device) -> bool {
    match device.as_dispatch() {
        DispatchDevice::Flex(_) => true,
        DispatchDevice::Autodiff(a) => matches!(**a, DispatchDevice::Flex(_)),
        #[allow(unreachable_patterns)]
        _ => false,
    }
}

/// Whether `device` is the flex CPU backend without autodiff (inference).
pub fn is_plain_flex(device: &burn::tensor::Device) -> bool {
    matches!(device.as_dispatch(), DispatchDevice::Flex(_))
}

thread_local! {
    static FORCE_GENERIC: std::cell::Cell<Option<bool>> = const { std::cell::Cell::new(None) };
}

/// Makes the operations with a dedicated CPU kernel (bilinear sampling, SSIM's mean
/// filter, convolution, training-mode batch norm) take burn's generic path on this thread (`true`), the dedicated kernel where
/// supported (`false`), or follow the environment variable
/// `INDOOR_GEONET_GENERIC_KERNELS=1` (`None`, the default). For comparisons and tests.
pub fn force_generic(generic: Option<bool>) {
    FORCE_GENERIC.with(|f| f.set(generic));
}

/// Whether the generic paths are selected for this thread (see [`force_generic`]).
pub fn generic_forced() -> bool {
    FORCE_GENERIC.with(|f| f.get()).unwrap_or_else(|| crate::switches::Switch::GenericKernels.is_set())
}

/// f32 and f64, the element types the kernels run on (their arithmetic is in f64).
pub(crate) trait Real:
    Copy + Send + Sync + Default + burn::backend::Element + bytemuck::Pod + std::ops::Add<Output = Self> + PartialOrd
{
    fn to_f64(self) -> f64;
    fn from_f64(v: f64) -> Self;
}

impl Real for f32 {
    fn to_f64(self) -> f64 {
        self as f64
    }
    fn from_f64(v: f64) -> Self {
        v as f32
    }
}

impl Real for f64 {
    fn to_f64(self) -> f64 {
        self
    }
    fn from_f64(v: f64) -> Self {
        v
    }
}

/// A contiguous flex tensor of `shape` holding `data`.
pub(crate) fn new_tensor<T: Real, const D: usize>(data: Vec<T>, shape: [usize; D], dtype: DType) -> FlexTensor {
    FlexTensor::new(Bytes::from_elems(data), Layout::contiguous(Shape::new(shape)), dtype)
}

/// `s` as f32 where `T` is f32, `None` otherwise (f64), without a copy.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(crate) fn as_f32<T: Real>(s: &[T]) -> Option<&[f32]> {
    (std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>()).then(|| bytemuck::cast_slice(s))
}

/// The elements of a contiguous flex tensor of element type `T`.
pub(crate) fn slice<T: Real>(t: &FlexTensor) -> &[T] {
    t.as_slice::<T>().expect("contiguous tensor of the kernel's dtype")
}

/// `[rows, columns]` of a symmetric padding (`Valid` as zeros), `None` for an asymmetric
/// or `Same` one: the padding the dedicated kernels (convolution, max-pool) take.
pub(crate) fn symmetric_padding(padding: &burn::nn::PaddingConfig2d) -> Option<[usize; 2]> {
    use burn::nn::PaddingConfig2d;
    match *padding {
        PaddingConfig2d::Valid => Some([0, 0]),
        PaddingConfig2d::Explicit(top, left, bottom, right) if top == bottom && left == right => Some([top, left]),
        _ => None,
    }
}

/// A ReLU as a select, not a branch: the signs are data (and it vectorises).
#[inline(always)]
pub(crate) fn relu_of<T: Real>(v: T) -> T {
    if v < T::default() { T::default() } else { v }
}

/// The output gradient `dy` through a ReLU whose (contiguous) output was `out`: zero
/// where `out` is not positive; `dy`'s shape.
pub(crate) fn through_relu<T: Real>(dy: &FlexTensor, out: &FlexTensor) -> FlexTensor {
    use rayon::prelude::*;
    let masked: Vec<T> =
        slice::<T>(dy).par_iter().zip(slice::<T>(out)).map(|(&d, &o)| if o > T::default() { d } else { T::default() }).collect();
    FlexTensor::new(Bytes::from_elems(masked), Layout::contiguous(dy.layout().shape().clone()), dy.dtype())
}

/// A gradient buffer of `items * per_item` zeros where `wanted`, else none, and its
/// per-item chunks for a parallel zip (`items` `None`s when not wanted): lets one pass
/// fill any subset of several gradients without allocating the unwanted ones.
pub(crate) fn wanted_chunks<T: Clone + Default>(buffer: &mut Vec<T>, wanted: bool, items: usize, per_item: usize) -> Vec<Option<&mut [T]>> {
    if wanted && per_item > 0 {
        *buffer = vec![T::default(); items * per_item];
        buffer.chunks_mut(per_item).map(Some).collect()
    } else {
        (0..items).map(|_| None).collect()
    }
}

/// Calls `$f::<f32>` or `$f::<f64>` by `$dtype` (callers check `runs_on_cpu_kernels`).
macro_rules! by_dtype {
    ($f:ident, $dtype:expr, $($arg:expr),*) => {
        match $dtype {
            burn::backend::DType::F32 => $f::<f32>($($arg),*),
            burn::backend::DType::F64 => $f::<f64>($($arg),*),
            other => panic!("the CPU kernels support f32 and f64, got {other:?}"),
        }
    };
}
pub(crate) use by_dtype;
