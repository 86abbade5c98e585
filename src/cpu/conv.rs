//! A dedicated 2-D convolution for the CPU (flex) backend: NCHW im2col tiles and one
//! GEMM per tile, forward and backward, with an optional fused epilogue (residual add
//! and ReLU) for inference.
//!
//! Written by hand because burn-flex 0.22's convolution spent about half of a ResNet-50
//! forward outside its GEMM (perf): it copies every input to NHWC on one thread, builds
//! im2col tiles of 512 pixels, calls a GEMM per tile into a fresh buffer and scatters the
//! result back transposed; and its backward (burn's default) runs a transposed
//! convolution and a convolution over swapped axes. Here the weight `[C_out, C_in, kh,
//! kw]` is already the GEMM's left matrix; the output pixels are cut into tiles whose
//! im2col matrix `[C_in kh kw, len]` and output tile fit the L2 cache ([`Tiling`]); each
//! tile's im2col is written row by row (contiguous copies when the stride is 1) into a
//! per-thread scratch buffer, and the GEMM (the `gemm` crate, the one burn-flex uses,
//! AVX-512 where the CPU has it) accumulates onto the tile of the NCHW output prefilled
//! with the bias (and residual), the ReLU following while the tile is in cache. Tiles
//! run in parallel. A 1x1 stride-1 convolution skips im2col. Layers with at most 64
//! output channels (32 for the weight gradient) and rows of 32 or more outputs run a
//! direct kernel instead (`direct`), where the CPU has AVX-512F or AVX2 and FMA. Backward: the weight
//! gradient sums `dY_tile col_tile^T` in one buffer per thread; the input gradient of a
//! stride-1 convolution is the forward convolution of `dY` with the flipped, transposed
//! kernel, of a strided one `W^T dY` per image followed by col2im. Other backends (wgpu,
//! CUDA), dtypes other than f32 / f64, and grouped, dilated or asymmetrically padded
//! convolutions are `None` from [`try_conv2d`] and keep burn's `Conv2d::forward`; the
//! results equal it to rounding (tested). Inside [`with_bf16_products`] (`train
//! --precision bf16`) an f32 convolution rounds its input, weight and output gradient to
//! bf16 before the same kernels (`rounding`).

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, NodeGuard, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, DType, Dispatch, Flex, backend_extension};
use burn::nn::conv::Conv2d;
use burn::tensor::Tensor;

use crate::cpu::{by_dtype, generic_forced, is_plain_flex, runs_on_cpu_kernels, slice, through_relu};

#[cfg(target_arch = "x86_64")]
mod amx;
#[cfg(target_arch = "x86_64")]
mod bf16;
mod compute;
#[cfg(target_arch = "x86_64")]
mod direct;
mod geom;
mod rounding;
mod tiles;

use compute::{backward_typed, forward_typed};
use geom::Geom;
pub use rounding::with_bf16_products;
use rounding::{bf16_products, rounded_to_bf16};

/// The convolution as a backend operation.
#[backend_extension(Flex, Autodiff)]
pub trait Conv2dGemmBackend: burn::backend::Backend {
    /// Convolves `x` `[B, C_in, H, W]` with `weight` `[C_out, C_in, kh, kw]`, adds `bias`
    /// `[C_out]`, then applies a ReLU where `relu`. `stride` and symmetric zero
    /// `padding` are `[rows, columns]`. Output `[B, C_out, (H + 2 pad - kh) / stride + 1,
    /// (W + 2 pad - kw) / stride + 1]`. With `bf16` (f32 tensors) the products are
    /// formed from bf16-rounded operands, forward and backward ([`with_bf16_products`]).
    fn conv2d_gemm(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        relu: bool,
        stride: [usize; 2],
        padding: [usize; 2],
        bf16: bool,
    ) -> FloatTensor<Self>;

    /// [`Self::conv2d_gemm`] with `residual` (the output's shape) added before the ReLU.
    fn conv2d_gemm_residual(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        residual: FloatTensor<Self>,
        relu: bool,
        stride: [usize; 2],
        padding: [usize; 2],
        bf16: bool,
    ) -> FloatTensor<Self>;
}

/// `relu(conv.forward(x) + residual)` through the dedicated kernel where it applies,
/// `None` where it does not (the caller then runs burn's convolution; the networks' one
/// fallback is `model::layers::conv2d`). No residual where `None`, no ReLU where
/// `!relu`; with both the pass over the output also adds the residual and applies the
/// ReLU (the activation and shortcut of an inference-mode, batch-norm-folded network).
///
/// It applies on the flex device (with or without autodiff) to f32 or f64 tensors of
/// one dtype, one group, no dilation, symmetric padding, the residual (if any) of the
/// same device and dtype, with the generic kernels not forced
/// ([`crate::cpu::force_generic`]) and `INDOOR_GEONET_BURN_CONV` unset.
///
/// A bf16 weight (an inference network from `GeoNetModel::to_bf16`) with an f32 input
/// runs the AMX bf16 kernel where [`bf16_available`] (and the input is on the flex
/// device without autodiff), but for layers of at most 16 output channels that the
/// direct kernel takes (the disparity heads, the narrow full-resolution layers), which
/// run it in f32 with the weight widened (faster there, and their input is not rounded
/// to bf16); without AMX a bf16 weight is `None`.
///
/// Inside [`with_bf16_products`] an f32 convolution forms its products in bf16.
pub fn try_conv2d(conv: &Conv2d, x: &Tensor<4>, residual: Option<&Tensor<4>>, relu: bool) -> Option<Tensor<4>> {
    let weight = conv.weight.val();
    let padding = dedicated(conv, x, &weight, residual)?;
    let bias = match &conv.bias {
        Some(b) => b.val(),
        None => Tensor::zeros([conv.weight.dims()[0]], (&x.device(), x.dtype())),
    };
    let bf16 = bf16_products() && x.dtype() == DType::F32 && weight.dtype() == DType::F32;
    let (x, weight, bias) = (x.clone().into_dispatch(), weight.into_dispatch(), bias.into_dispatch());
    let stride = conv.stride;
    Some(Tensor::from_dispatch(match residual {
        Some(r) => {
            <Dispatch as Conv2dGemmBackend>::conv2d_gemm_residual(x, weight, bias, r.clone().into_dispatch(), relu, stride, padding, bf16)
        }
        None => <Dispatch as Conv2dGemmBackend>::conv2d_gemm(x, weight, bias, relu, stride, padding, bf16),
    }))
}

/// Whether this CPU and OS run the bf16 (AMX) convolution: AMX-BF16 and AVX512-BF16,
/// the tile state granted by Linux, and `INDOOR_GEONET_NO_AMX` unset.
pub fn bf16_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    return amx::available();
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Whether [`with_bf16_products`] reaches the convolutions: the dedicated kernel not
/// switched off (`INDOOR_GEONET_GENERIC_KERNELS`, `INDOOR_GEONET_BURN_CONV`), for burn's
/// convolution has no bf16 products.
pub fn bf16_products_supported() -> bool {
    !generic_forced() && !burn_conv_selected()
}

/// The padding `[rows, columns]` where the dedicated kernel runs this convolution (see
/// [`try_conv2d`]), `None` where burn's does.
fn dedicated(conv: &Conv2d, x: &Tensor<4>, weight: &Tensor<4>, residual: Option<&Tensor<4>>) -> Option<[usize; 2]> {
    let padding = super::symmetric_padding(&conv.padding);
    let plain = conv.groups == 1 && conv.dilation == [1, 1];
    let on_kernels = if weight.dtype() == DType::BF16 {
        // Inference only (no backward): the input and residual f32 on flex without autodiff.
        bf16_available()
            && x.dtype() == DType::F32
            && residual.is_none_or(|r| r.dtype() == DType::F32 && is_plain_flex(&r.device()))
            && is_plain_flex(&x.device())
            && is_plain_flex(&weight.device())
    } else {
        match residual {
            Some(r) => runs_on_cpu_kernels(&[x, weight, r]),
            None => runs_on_cpu_kernels(&[x, weight]),
        }
    };
    padding.filter(|_| plain && !generic_forced() && !burn_conv_selected() && on_kernels)
}

/// Whether `INDOOR_GEONET_BURN_CONV` (not `0`) asks for burn's convolution.
fn burn_conv_selected() -> bool {
    crate::switches::Switch::BurnConv.is_set()
}

fn forward(
    x: &FlexTensor,
    weight: &FlexTensor,
    bias: &FlexTensor,
    residual: Option<&FlexTensor>,
    relu: bool,
    stride: [usize; 2],
    padding: [usize; 2],
) -> FlexTensor {
    let g = Geom::new(x, weight, stride, padding);
    let (x, weight, bias, residual) =
        (x.to_contiguous(), weight.to_contiguous(), bias.to_contiguous(), residual.map(|r| r.clone().to_contiguous()));
    #[cfg(target_arch = "x86_64")]
    if weight.dtype() == DType::BF16 {
        let ws: &[u16] = bytemuck::cast_slice(weight.as_slice::<burn::tensor::bf16>().expect("contiguous bf16 weight"));
        let (xs, bs, res) = (slice(&x), slice(&bias), residual.as_ref().map(slice::<f32>));
        let out = if direct::takes_bf16(&g) {
            // Few output channels: the direct f32 kernel, the weights widened exactly.
            let wide: Vec<f32> = ws.iter().map(|&h| f32::from_bits(u32::from(h) << 16)).collect();
            compute::convolve(xs, &wide, Some(bs), res, relu, &g)
        } else {
            bf16::convolve_bf16(xs, ws, bs, res, relu, &g)
        };
        return crate::cpu::new_tensor(out, [g.b, g.co, g.ho, g.wo], DType::F32);
    }
    by_dtype!(forward_typed, x.dtype(), &x, &weight, &bias, residual.as_ref(), relu, &g)
}

/// `x` and `weight` rounded to bf16 values where `bf16` (see [`with_bf16_products`]).
fn operands(x: FlexTensor, weight: FlexTensor, bf16: bool) -> (FlexTensor, FlexTensor) {
    if bf16 { (rounded_to_bf16(x), rounded_to_bf16(weight)) } else { (x, weight) }
}

impl Conv2dGemmBackend for Flex {
    fn conv2d_gemm(
        x: FlexTensor,
        weight: FlexTensor,
        bias: FlexTensor,
        relu: bool,
        stride: [usize; 2],
        padding: [usize; 2],
        bf16: bool,
    ) -> FlexTensor {
        let (x, weight) = operands(x, weight, bf16);
        forward(&x, &weight, &bias, None, relu, stride, padding)
    }

    fn conv2d_gemm_residual(
        x: FlexTensor,
        weight: FlexTensor,
        bias: FlexTensor,
        residual: FlexTensor,
        relu: bool,
        stride: [usize; 2],
        padding: [usize; 2],
        bf16: bool,
    ) -> FlexTensor {
        let (x, weight) = operands(x, weight, bf16);
        forward(&x, &weight, &bias, Some(&residual), relu, stride, padding)
    }
}

/// The backward of [`Conv2dGemmBackend::conv2d_gemm`] with `N` parents: input, weight,
/// bias and (N = 4) the residual.
#[derive(Debug)]
struct Conv2dGemmBackward<const N: usize>;

/// What the backward keeps: the input and weight (contiguous, Arc clones of their
/// storage; unrounded also under bf16), the output where a ReLU followed (its mask),
/// stride, padding and whether the products are bf16 ([`with_bf16_products`]).
type SavedConv = (FlexTensor, FlexTensor, Option<FlexTensor>, [usize; 2], [usize; 2], bool);

impl<const N: usize> Backward<Flex, N> for Conv2dGemmBackward<N> {
    type State = SavedConv;

    fn backward(self, ops: Ops<Self::State, N>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let dy = grads.consume::<Flex>(&ops.node).to_contiguous();
        let (x, weight, out, stride, padding, bf16) = ops.state;
        let parents = ops.parents;
        let want = [parents[0].is_some(), parents[1].is_some(), parents[2].is_some()];
        // Under bf16 the products take the operands rounded as the forward did, each only
        // where a gradient reads it: the input for the weight's, the weight for the input's.
        let x = if bf16 && want[1] { rounded_to_bf16(x) } else { x };
        let weight = if bf16 && want[0] { rounded_to_bf16(weight) } else { weight };
        let g = Geom::new(&x, &weight, stride, padding);
        let dtype = x.dtype();
        let dy = match &out {
            Some(out) => by_dtype!(through_relu, dtype, &dy, out),
            None => dy,
        };
        // The residual's gradient is dY itself; the products (and the bias gradient, the
        // sum of dY, as a bf16 dY would give under PyTorch's autocast) take it rounded.
        let rounded = bf16.then(|| rounded_to_bf16(dy.clone()));
        let dy_products = rounded.as_ref().unwrap_or(&dy);
        let result = match dtype {
            burn::backend::DType::F32 => backward_typed::<f32>(&x, &weight, slice(dy_products), &g, want),
            burn::backend::DType::F64 => backward_typed::<f64>(&x, &weight, slice(dy_products), &g, want),
            other => panic!("the CPU kernels support f32 and f64, got {other:?}"),
        };
        let mut pairs = vec![(parents[0].clone(), result.x), (parents[1].clone(), result.weight), (parents[2].clone(), result.bias)];
        if N == 4 {
            pairs.push((parents[3].clone(), Some(dy)));
        }
        for (node, grad) in pairs {
            if let (Some(node), Some(grad)) = (node, grad) {
                grads.register::<Flex>(node.id, grad);
            }
        }
    }
}

/// Runs the forward under autodiff with `N` parents: `nodes` are the parents' graph
/// nodes, `[x, weight]` their values, the output kept for the backward where a ReLU
/// follows.
fn tracked<C: CheckpointStrategy, const N: usize>(
    nodes: [NodeGuard; N],
    [x, weight]: [FlexTensor; 2],
    inputs: (FlexTensor, Option<FlexTensor>),
    relu: bool,
    stride: [usize; 2],
    padding: [usize; 2],
    bf16: bool,
) -> FloatTensor<Autodiff<Flex, C>> {
    let (bias, residual) = inputs;
    match Conv2dGemmBackward::<N>.prepare::<C>(nodes).compute_bound().stateful() {
        OpsKind::Tracked(prep) => {
            let (x, weight) = (x.to_contiguous(), weight.to_contiguous());
            // The backward keeps the operands unrounded (storage the graph mostly holds
            // anyway) and rounds them again: keeping the bf16 copies instead had cost 820
            // MiB at the ResNet-50 step's peak.
            let (xr, wr) = operands(x.clone(), weight.clone(), bf16);
            let out = forward(&xr, &wr, &bias, residual.as_ref(), relu, stride, padding);
            prep.finish((x, weight, relu.then(|| out.clone()), stride, padding, bf16), out)
        }
        OpsKind::UnTracked(prep) => {
            let (x, weight) = operands(x, weight, bf16);
            prep.finish(forward(&x, &weight, &bias, residual.as_ref(), relu, stride, padding))
        }
    }
}

impl<C: CheckpointStrategy> Conv2dGemmBackend for Autodiff<Flex, C> {
    fn conv2d_gemm(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        relu: bool,
        stride: [usize; 2],
        padding: [usize; 2],
        bf16: bool,
    ) -> FloatTensor<Self> {
        let nodes = [x.node(), weight.node(), bias.node()];
        tracked::<C, 3>(
            nodes,
            [x.primitive().clone(), weight.primitive().clone()],
            (bias.into_primitive(), None),
            relu,
            stride,
            padding,
            bf16,
        )
    }

    fn conv2d_gemm_residual(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        residual: FloatTensor<Self>,
        relu: bool,
        stride: [usize; 2],
        padding: [usize; 2],
        bf16: bool,
    ) -> FloatTensor<Self> {
        let nodes = [x.node(), weight.node(), bias.node(), residual.node()];
        let inputs = (bias.into_primitive(), Some(residual.into_primitive()));
        tracked::<C, 4>(nodes, [x.primitive().clone(), weight.primitive().clone()], inputs, relu, stride, padding, bf16)
    }
}

#[cfg(test)]
mod tests;
