//! Small building blocks shared by the networks: conv + batch norm (+ ReLU) units,
//! batch-norm folding and size-matching resizes.

use crate::cpu::batch_norm::{batch_norm as batch_norm_train_aware, batch_norm_relu};
use crate::cpu::conv::{conv2d, conv2d_relu};
use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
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
        Some(bn) => batch_norm_train_aware(bn, x),
        None => x,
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
    use crate::test_util::{assert_close_slices, cpu, to_vec};
    use burn::tensor::Distribution;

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
