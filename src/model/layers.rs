//! Small building blocks shared by the networks: conv + batch norm (+ ReLU) units,
//! batch-norm folding and size-matching resizes.

use crate::cpu::batch_norm::{try_batch_norm, try_batch_norm_relu};
use crate::cpu::conv::try_conv2d;
use crate::cpu::depthwise::try_depthwise_conv2d;
use crate::cpu::max_pool::try_max_pool2d;
use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::MaxPool2d;
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{Device, Tensor};

/// A `k x k` convolution with "same"-style padding `k / 2` and the given stride.
pub fn conv(channels_in: usize, channels_out: usize, kernel: usize, stride: usize, bias: bool, device: &Device) -> Conv2d {
    let p = kernel / 2;
    Conv2dConfig::new([channels_in, channels_out], [kernel, kernel])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
        .with_bias(bias)
        .init(device)
}

/// Batch norm with PyTorch's epsilon (1e-5) and momentum (0.1). One difference from
/// PyTorch remains, burn's: the running variance is updated with the biased batch
/// variance (PyTorch uses the unbiased one); it only affects evaluation-mode outputs.
pub fn batch_norm(channels: usize, device: &Device) -> BatchNorm {
    BatchNormConfig::new(channels).init(device)
}

/// Conv (no bias) + batch norm + ReLU, the unit of GeoNet's decoder and PoseNet.
///
/// After [`ConvBnRelu::fold`] the batch norm is merged into the convolution
/// (`bn = None`, conv with bias), which computes the same function in inference.
#[derive(Module, Debug)]
pub struct ConvBnRelu {
    /// The convolution.
    pub conv: Conv2d,
    /// Its batch norm; `None` once folded.
    pub bn: Option<BatchNorm>,
}

impl ConvBnRelu {
    /// A `kernel x kernel` unit with stride `stride`.
    pub fn new(channels_in: usize, channels_out: usize, kernel: usize, stride: usize, device: &Device) -> Self {
        Self { conv: conv(channels_in, channels_out, kernel, stride, false, device), bn: Some(batch_norm(channels_out, device)) }
    }

    /// # Shapes
    /// - `x`: `[batch, C_in, H, W]`; output `[batch, C_out, H / stride, W / stride]` (ceil)
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        conv_bn_relu(&self.conv, self.bn.as_ref(), x, None)
    }

    /// A unit without batch norm: conv with bias + ReLU (SfMLearner's PoseNet). It is
    /// what [`ConvBnRelu::fold`] makes of a unit with one, so checkpoints, folding and
    /// ONNX export treat both alike.
    pub fn without_batch_norm(channels_in: usize, channels_out: usize, kernel: usize, stride: usize, device: &Device) -> Self {
        Self { conv: conv(channels_in, channels_out, kernel, stride, true, device), bn: None }
    }

    /// The same unit with its batch norm (running statistics) folded into the conv.
    pub fn fold(&self) -> Self {
        let (conv, bn) = fold_conv_bn(&self.conv, &self.bn);
        Self { conv, bn }
    }
}

/// `relu(bn(conv(x)) + residual)` (no batch norm where `None`, no residual where `None`):
/// one fused pass over the output once the batch norm is folded away (inference).
pub fn conv_bn_relu(conv: &Conv2d, bn: Option<&BatchNorm>, x: Tensor<4>, residual: Option<Tensor<4>>) -> Tensor<4> {
    match bn {
        None => conv2d_relu(conv, x, residual),
        Some(bn) => batch_norm_relu(bn, conv2d(conv, x), residual),
    }
}

/// Applies an optional batch norm.
pub fn apply_bn(x: Tensor<4>, bn: Option<&BatchNorm>) -> Tensor<4> {
    match bn {
        Some(bn) => batch_norm_forward(bn, x),
        None => x,
    }
}

// The networks' layers below run the dedicated CPU kernels of `crate::cpu` where they
// apply (each `try_*` says where) and burn's modules otherwise: the one place where
// that fallback is written.

/// `conv.forward(x)`. A weight of another dtype than `x` (a bf16 inference network
/// without AMX) is widened to `x`'s for the call.
///
/// # Shapes
/// - `x`: `[batch, C_in, H, W]`; output `[batch, C_out, H_out, W_out]`
pub fn conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    if conv.groups > 1
        && let Some(y) = try_depthwise_conv2d(conv, &x)
    {
        return y;
    }
    try_conv2d(conv, &x, None, false).unwrap_or_else(|| burn_conv2d(conv, x))
}

/// `relu(conv.forward(x) + residual)` (no residual where `None`): one pass over the
/// output on the dedicated kernel.
pub fn conv2d_relu(conv: &Conv2d, x: Tensor<4>, residual: Option<Tensor<4>>) -> Tensor<4> {
    if let Some(y) = try_conv2d(conv, &x, residual.as_ref(), true) {
        return y;
    }
    relu(plus(burn_conv2d(conv, x), residual))
}

/// burn's convolution, the weight widened to `x`'s dtype where they differ.
fn burn_conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    if conv.weight.val().dtype() == x.dtype() {
        return conv.forward(x);
    }
    let mut widened = conv.clone();
    widened.weight = widened.weight.map(|w| w.cast(x.dtype()));
    widened.forward(x)
}

/// `bn.forward(x)`: in training mode the batch statistics normalise `x` and update the
/// running ones (`running = (1 - momentum) running + momentum batch`), in inference the
/// running statistics normalise it.
pub fn batch_norm_forward(bn: &BatchNorm, x: Tensor<4>) -> Tensor<4> {
    try_batch_norm(bn, &x).unwrap_or_else(|| bn.forward(x))
}

/// `relu(bn.forward(x) + residual)` (no residual where `None`): one pass on the
/// dedicated kernel, else [`batch_norm_forward`], an add and a ReLU.
pub fn batch_norm_relu(bn: &BatchNorm, x: Tensor<4>, residual: Option<Tensor<4>>) -> Tensor<4> {
    if let Some(y) = try_batch_norm_relu(bn, &x, residual.as_ref()) {
        return y;
    }
    relu(plus(batch_norm_forward(bn, x), residual))
}

/// `pool.forward(x)`.
///
/// # Shapes
/// - `x`: `[batch, C, H, W]`; output `[batch, C, H_out, W_out]`
pub fn max_pool2d(pool: &MaxPool2d, x: Tensor<4>) -> Tensor<4> {
    try_max_pool2d(pool, &x).unwrap_or_else(|| pool.forward(x))
}

/// `y + residual`, or `y` where there is none.
fn plus(y: Tensor<4>, residual: Option<Tensor<4>>) -> Tensor<4> {
    match residual {
        Some(r) => y + r,
        None => y,
    }
}

/// Folds an inference-mode batch norm into the preceding convolution:
/// `w' = w * gamma / sqrt(var + eps)` per output channel, `b' = (b - mean) * gamma /
/// sqrt(var + eps) + beta`. The result equals `bn(conv(x))` with running statistics.
pub fn fold_batch_norm(conv: &Conv2d, bn: &BatchNorm) -> Conv2d {
    let scale = bn.gamma.val() / bn.running_var.value().add_scalar(bn.epsilon).sqrt();
    let [c_out] = scale.dims();
    let weight = conv.weight.val() * scale.clone().reshape([c_out, 1, 1, 1]);
    let bias = match &conv.bias {
        Some(b) => b.val(),
        None => scale.zeros_like(),
    };
    let bias = (bias - bn.running_mean.value()) * scale + bn.beta.val();
    let mut folded = conv.clone();
    folded.weight = Param::from_tensor(weight);
    folded.bias = Some(Param::from_tensor(bias));
    folded
}

/// A conv and its optional batch norm, folded: the folded conv and no batch norm.
pub(crate) fn fold_conv_bn(conv: &Conv2d, bn: &Option<BatchNorm>) -> (Conv2d, Option<BatchNorm>) {
    match bn {
        Some(bn) => (fold_batch_norm(conv, bn), None),
        None => (conv.clone(), None),
    }
}

/// Nearest-neighbour resize of `x` to `[height, width]` (a no-op when already that size;
/// an exact doubling runs the dedicated [`crate::cpu::upsample`] kernel on the CPU backend).
///
/// # Shapes
/// - `x`: `[batch, C, H, W]`; output `[batch, C, height, width]`
pub fn resize_nearest(x: Tensor<4>, size: [usize; 2]) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    if [h, w] == size {
        return x;
    }
    if size == [2 * h, 2 * w]
        && let Some(y) = crate::cpu::upsample::try_upsample2x(&x)
    {
        return y;
    }
    interpolate(x, InterpolateOptions::new(InterpolateMode::Nearest).with_align_corners(false).with_output_size(size))
}

/// Nearest-neighbour 2x upsampling.
pub fn upsample2x(x: Tensor<4>) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    resize_nearest(x, [2 * h, 2 * w])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{assert_close_slices, cpu, max_abs_diff, to_vec};
    use burn::nn::pool::MaxPool2dConfig;
    use burn::tensor::{DType, Distribution};

    /// Each layer's output and input gradient, on the dedicated kernels (`generic`
    /// false) or forced onto burn's path, beside burn's modules composed by hand.
    fn layers_and_burn(generic: bool) -> Vec<(&'static str, Vec<f64>, Vec<f64>)> {
        let ad = cpu().autodiff();
        let x0 = Tensor::<4>::random([2, 3, 9, 10], Distribution::Normal(0.2, 1.0), (&ad, DType::F64));
        let mut conv = Conv2dConfig::new([3, 4], [3, 3]).with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1)).init(&ad);
        conv.weight = conv.weight.map(|w| w.cast(DType::F64).detach());
        conv.bias = conv.bias.map(|b| b.map(|b| b.cast(DType::F64).detach()));
        let residual = Tensor::<4>::random([2, 4, 9, 10], Distribution::Normal(0.0, 1.0), (&ad, DType::F64));
        let pool = MaxPool2dConfig::new([3, 3]).with_strides([2, 2]).with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1)).init();
        // A fresh batch norm per run: its running statistics change with each.
        let bn = || {
            let mut bn = batch_norm(4, &ad);
            bn.gamma = bn.gamma.map(|g| g.cast(DType::F64).detach());
            bn.beta = bn.beta.map(|b| b.cast(DType::F64).detach());
            bn.running_mean = burn::module::RunningState::new(Tensor::zeros([4], (&ad, DType::F64)));
            bn.running_var = burn::module::RunningState::new(Tensor::ones([4], (&ad, DType::F64)));
            bn
        };
        let cases: [(&str, &dyn Fn(Tensor<4>) -> Tensor<4>, &dyn Fn(Tensor<4>) -> Tensor<4>); 5] = [
            ("conv2d", &|x| conv2d(&conv, x), &|x| conv.forward(x)),
            ("conv2d_relu", &|x| conv2d_relu(&conv, x, Some(residual.clone())), &|x| relu(conv.forward(x) + residual.clone())),
            ("batch_norm_forward", &|x| batch_norm_forward(&bn(), conv.forward(x)), &|x| bn().forward(conv.forward(x))),
            ("batch_norm_relu", &|x| batch_norm_relu(&bn(), conv.forward(x), Some(residual.clone())), &|x| {
                relu(bn().forward(conv.forward(x)) + residual.clone())
            }),
            ("max_pool2d", &|x| max_pool2d(&pool, x), &|x| pool.forward(x)),
        ];
        let run = |f: &dyn Fn(Tensor<4>) -> Tensor<4>| {
            let x = x0.clone().detach().require_grad();
            let y = f(x.clone());
            let grads = (y.clone() * y.clone()).sum().backward();
            (to_vec(y), to_vec(x.grad(&grads).unwrap()))
        };
        let mut out = Vec::new();
        crate::cpu::force_generic(Some(generic));
        for (name, ours, theirs) in cases {
            let (a, b) = (run(ours), run(theirs));
            out.push((name, a.0, b.0));
            out.push((name, a.1, b.1));
        }
        crate::cpu::force_generic(None);
        out
    }

    #[test]
    fn layers_equal_burns_modules_on_both_paths() {
        // burn's path exactly; the dedicated kernels to rounding.
        for (name, ours, theirs) in layers_and_burn(true) {
            assert_eq!(ours, theirs, "{name} on burn's path");
        }
        for (name, ours, theirs) in layers_and_burn(false) {
            assert!(max_abs_diff(&ours, &theirs) < 1e-10, "{name} on the kernels: differs by {}", max_abs_diff(&ours, &theirs));
        }
    }

    #[test]
    fn a_bf16_weight_off_the_amx_kernel_is_widened() {
        let dev = cpu();
        let mut half = Conv2dConfig::new([8, 24], [3, 3]).with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1)).init(&dev);
        half.weight = half.weight.map(|w| w.cast(DType::BF16));
        let mut exact = half.clone();
        exact.weight = exact.weight.map(|w| w.cast(DType::F64));
        exact.bias = exact.bias.map(|b| b.map(|b| b.cast(DType::F64)));
        let x = Tensor::<4>::random([1, 8, 6, 7], Distribution::Uniform(-1.0, 1.0), &dev);
        crate::cpu::force_generic(Some(true));
        let (plain, fused) = (to_vec(conv2d(&half, x.clone())), to_vec(conv2d_relu(&half, x.clone(), None)));
        crate::cpu::force_generic(None);
        let expect = exact.forward(x.cast(DType::F64));
        assert!(max_abs_diff(&plain, &to_vec(expect.clone())) < 1e-5, "plain: {}", max_abs_diff(&plain, &to_vec(expect.clone())));
        assert!(max_abs_diff(&fused, &to_vec(relu(expect))) < 1e-5);
    }

    #[test]
    fn folded_unit_equals_unfolded_in_inference() {
        let ad = cpu().autodiff();
        let unit = ConvBnRelu::new(3, 5, 3, 2, &ad);
        // Train the running statistics a little so that they are not the identity.
        for _ in 0..3 {
            let x = Tensor::<4>::random([4, 3, 9, 11], Distribution::Normal(0.5, 2.0), &ad);
            let _ = unit.forward(x);
        }
        let eval = unit.valid();
        let x = Tensor::<4>::random([2, 3, 9, 11], Distribution::Normal(0.0, 1.0), &cpu());
        let a = to_vec(eval.forward(x.clone()));
        let b = to_vec(eval.fold().forward(x));
        assert_close_slices(&b, &a, 1e-5);
        assert_eq!(eval.forward(Tensor::zeros([1, 3, 9, 11], &cpu())).dims(), [1, 5, 5, 6]);
    }

    #[test]
    fn nearest_resize_of_odd_sizes() {
        let x = Tensor::<4>::from_data(burn::tensor::TensorData::new(vec![1f32, 2., 3., 4., 5., 6.], [1, 1, 2, 3]), &cpu());
        assert_eq!(upsample2x(x.clone()).dims(), [1, 1, 4, 6]);
        let y = to_vec(resize_nearest(upsample2x(x), [3, 5]));
        assert_eq!(y.len(), 15);
        assert_eq!(y[0], 1.0);
        assert_eq!(y[14], 6.0);
    }
}
