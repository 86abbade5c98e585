//! EfficientNet-Lite0 (Tan & Le 2019, the "Lite" variants of TensorFlow's EfficientNet:
//! ReLU6, no squeeze-excitation, fixed stem and head) as an encoder for DepthNet and a
//! stacked-frame pose encoder (Monodepth2's scheme).
//!
//! Parameter paths follow the EfficientNet-PyTorch state dicts the ImageNet weights come
//! in, without the leading underscores (`_blocks.3._expand_conv.weight` is
//! `blocks.3.expand_conv.weight` here; the importer maps them), and the classifier
//! (`_conv_head`, `_bn1`, `_fc`) lives under `head.`, present only in a classifier.

use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, Linear, LinearConfig, PaddingConfig2d};
use burn::tensor::{Device, Tensor};

use super::layers::{apply_bn, conv_bn_relu, conv2d, fold_conv_bn};

/// Lite0's MBConv stages: (repeats, kernel, stride of the first block, expansion, output
/// channels). 16 blocks in all.
pub const LITE0_STAGES: [(usize, usize, usize, usize, usize); 7] =
    [(1, 3, 1, 1, 16), (2, 3, 2, 6, 24), (2, 5, 2, 6, 40), (3, 3, 2, 6, 80), (3, 5, 1, 6, 112), (4, 5, 2, 6, 192), (1, 3, 1, 6, 320)];
/// Channels of the 3x3 stride-2 stem.
pub const LITE0_STEM: usize = 32;
/// Channels of the classifier's 1x1 head convolution.
pub const LITE0_HEAD: usize = 1280;
/// ImageNet classes of the classifier.
pub const LITE0_CLASSES: usize = 1000;
/// Blocks after which the encoder's five features are taken: strides 2, 4, 8, 16, 32.
pub const LITE0_TAPS: [usize; 5] = [0, 2, 4, 10, 15];
/// Channels of those five features.
pub const LITE0_FEATURES: [usize; 5] = [16, 24, 40, 112, 320];
/// Batch-norm epsilon of the TensorFlow original (and of the ImageNet weights).
pub const LITE_BN_EPSILON: f64 = 1e-3;
/// Batch-norm momentum in PyTorch's sense (TensorFlow's decay 0.99).
pub const LITE_BN_MOMENTUM: f64 = 0.01;

/// How the stride-2 convolutions pad: TensorFlow's static "same" (the total padding
/// `max((ceil(n / 2) - 1) * 2 + k - n, 0)` split with the smaller half before, e.g.
/// 0 before and 1 after for a 3x3 on an even side, 1 and 2 for a 5x5 on 18: what the
/// ImageNet weights were trained with, see `docs/training.md`) or symmetric `k / 2` on
/// both sides. Stride-1 convolutions pad
/// `k / 2` either way (the two agree there).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LitePadding {
    /// TensorFlow's "same" padding.
    #[default]
    TfSame,
    /// `k / 2` on every side.
    Symmetric,
}

fn lite_bn(channels: usize, device: &Device) -> BatchNorm {
    BatchNormConfig::new(channels).with_epsilon(LITE_BN_EPSILON).with_momentum(LITE_BN_MOMENTUM).init(device)
}

fn lite_conv(c_in: usize, c_out: usize, kernel: usize, stride: usize, groups: usize, padding: LitePadding, device: &Device) -> Conv2d {
    let p = kernel / 2;
    let pad = if stride > 1 && padding == LitePadding::TfSame { PaddingConfig2d::Same } else { PaddingConfig2d::Explicit(p, p, p, p) };
    Conv2dConfig::new([c_in, c_out], [kernel, kernel])
        .with_stride([stride, stride])
        .with_groups(groups)
        .with_padding(pad)
        .with_bias(false)
        .init(device)
}

/// `relu6(bn(conv(x)))`, as `min(relu(bn(conv(x))), 6)`: the ReLU runs fused into the
/// batch norm (or, folded, the convolution), leaving one clamp instead of two.
fn conv_bn_relu6(conv: &Conv2d, bn: Option<&BatchNorm>, x: Tensor<4>) -> Tensor<4> {
    conv_bn_relu(conv, bn, x, None).clamp_max(6.0)
}

/// One MBConv block without squeeze-excitation: 1x1 expansion (absent at expansion 1),
/// depthwise k x k (carries the stride), 1x1 projection without activation, and the
/// identity shortcut where stride 1 keeps the width.
#[derive(Module, Debug)]
pub struct MbConv {
    /// 1x1 expansion to `expand x` the input channels; `None` at expansion 1.
    pub expand_conv: Option<Conv2d>,
    /// Its batch norm (`None` without expansion or once folded).
    pub bn0: Option<BatchNorm>,
    /// Depthwise k x k convolution (groups = channels).
    pub depthwise_conv: Conv2d,
    /// Its batch norm (`None` once folded).
    pub bn1: Option<BatchNorm>,
    /// 1x1 projection.
    pub project_conv: Conv2d,
    /// Its batch norm (`None` once folded).
    pub bn2: Option<BatchNorm>,
    /// Whether the block adds its input (stride 1, same width).
    pub skip: bool,
}

impl MbConv {
    fn new(c_in: usize, c_out: usize, kernel: usize, stride: usize, expand: usize, padding: LitePadding, device: &Device) -> Self {
        let mid = c_in * expand;
        let expanded = expand != 1;
        Self {
            expand_conv: expanded.then(|| lite_conv(c_in, mid, 1, 1, 1, padding, device)),
            bn0: expanded.then(|| lite_bn(mid, device)),
            depthwise_conv: lite_conv(mid, mid, kernel, stride, mid, padding, device),
            bn1: Some(lite_bn(mid, device)),
            project_conv: lite_conv(mid, c_out, 1, 1, 1, padding, device),
            bn2: Some(lite_bn(c_out, device)),
            skip: stride == 1 && c_in == c_out,
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = match &self.expand_conv {
            Some(conv) => conv_bn_relu6(conv, self.bn0.as_ref(), x.clone()),
            None => x.clone(),
        };
        let y = conv_bn_relu6(&self.depthwise_conv, self.bn1.as_ref(), y);
        let y = apply_bn(conv2d(&self.project_conv, y), self.bn2.as_ref());
        if self.skip { y + x } else { y }
    }

    fn fold(&self) -> Self {
        let (expand_conv, bn0) = match &self.expand_conv {
            Some(conv) => {
                let (c, b) = fold_conv_bn(conv, &self.bn0);
                (Some(c), b)
            }
            None => (None, None),
        };
        let (depthwise_conv, bn1) = fold_conv_bn(&self.depthwise_conv, &self.bn1);
        let (project_conv, bn2) = fold_conv_bn(&self.project_conv, &self.bn2);
        Self { expand_conv, bn0, depthwise_conv, bn1, project_conv, bn2, skip: self.skip }
    }
}

/// The ImageNet classifier on top of the blocks: 1x1 conv to 1280 + BN + ReLU6, global
/// mean, fully connected to 1000 logits.
#[derive(Module, Debug)]
pub struct LiteHead {
    /// 1x1 convolution 320 -> 1280.
    pub conv_head: Conv2d,
    /// Its batch norm.
    pub bn1: Option<BatchNorm>,
    /// 1280 -> 1000 logits.
    pub fc: Linear,
}

/// EfficientNet-Lite0 without (or, for the ImageNet check, with) its classifier.
#[derive(Module, Debug)]
pub struct LiteEncoder {
    /// 3x3 stride-2 stem convolution (3 input channels, or 3N for a pose encoder).
    pub conv_stem: Conv2d,
    /// Its batch norm (`None` once folded).
    pub bn0: Option<BatchNorm>,
    /// The 16 MBConv blocks.
    pub blocks: Vec<MbConv>,
    /// The classifier; `None` in DepthNet and the pose encoder.
    pub head: Option<LiteHead>,
}

impl LiteEncoder {
    /// Lite0 with random weights for `channels_in` input channels (3 for images, 3N for a
    /// stacked snippet), with the ImageNet classifier when `classifier` is set.
    pub fn new(channels_in: usize, padding: LitePadding, classifier: bool, device: &Device) -> Self {
        let mut blocks = Vec::new();
        let mut c = LITE0_STEM;
        for (repeats, kernel, stride, expand, out) in LITE0_STAGES {
            for j in 0..repeats {
                blocks.push(MbConv::new(c, out, kernel, if j == 0 { stride } else { 1 }, expand, padding, device));
                c = out;
            }
        }
        let head = classifier.then(|| LiteHead {
            conv_head: lite_conv(c, LITE0_HEAD, 1, 1, 1, padding, device),
            bn1: Some(lite_bn(LITE0_HEAD, device)),
            fc: LinearConfig::new(LITE0_HEAD, LITE0_CLASSES).init(device),
        });
        Self {
            conv_stem: lite_conv(channels_in, LITE0_STEM, 3, 2, 1, padding, device),
            bn0: Some(lite_bn(LITE0_STEM, device)),
            blocks,
            head,
        }
    }

    /// The five features after blocks [`LITE0_TAPS`]: strides 2, 4, 8, 16, 32 (sizes
    /// rounded up at each stride-2 step), channels [`LITE0_FEATURES`].
    ///
    /// # Shapes
    /// - `x`: `[batch, C_in, H, W]`, images scaled to [-1, 1] (the weights' `(x - 127) / 128`)
    pub fn forward(&self, x: Tensor<4>) -> [Tensor<4>; 5] {
        let mut x = conv_bn_relu6(&self.conv_stem, self.bn0.as_ref(), x);
        let mut taps = Vec::with_capacity(5);
        for (i, block) in self.blocks.iter().enumerate() {
            x = block.forward(x);
            if LITE0_TAPS.contains(&i) {
                taps.push(x.clone());
            }
        }
        taps.try_into().expect("five taps")
    }

    /// ImageNet logits `[batch, 1000]` (a classifier built with `classifier = true`), or
    /// `None` without the head.
    pub fn logits(&self, x: Tensor<4>) -> Option<Tensor<2>> {
        let head = self.head.as_ref()?;
        let [.., last] = self.forward(x);
        let y = conv_bn_relu6(&head.conv_head, head.bn1.as_ref(), last);
        let [batch, channels, _, _] = y.dims();
        Some(head.fc.forward(y.mean_dims(&[2, 3]).reshape([batch, channels])))
    }

    /// The same encoder for `frames` images stacked on the channel axis (Monodepth2's pose
    /// encoder): the stem's weights repeated `frames` times along the input channels and
    /// divided by `frames`, so that identical frames give the single-image features.
    pub fn stacked(self, frames: usize) -> Self {
        let weight = self.conv_stem.weight.val();
        let mut conv_stem = self.conv_stem;
        conv_stem.weight = Param::from_tensor(Tensor::cat(vec![weight; frames], 1).div_scalar(frames as f64).detach());
        Self { conv_stem, ..self }
    }

    /// The same encoder with every batch norm folded into its convolution (inference).
    pub fn fold(&self) -> Self {
        let (conv_stem, bn0) = fold_conv_bn(&self.conv_stem, &self.bn0);
        let head = self.head.as_ref().map(|h| {
            let (conv_head, bn1) = fold_conv_bn(&h.conv_head, &h.bn1);
            LiteHead { conv_head, bn1, fc: h.fc.clone() }
        });
        Self { conv_stem, bn0, blocks: self.blocks.iter().map(MbConv::fold).collect(), head }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{cpu, max_abs_diff, to_vec};
    use burn::tensor::Distribution;

    #[test]
    fn parameter_count_and_feature_shapes() {
        let dev = cpu();
        // PyTorch's count over the file's weights (bench/reference/efficientnet_lite0.py):
        // 4,652,008 without the running statistics; the encoder alone lacks the head's
        // 1280*320 + 2*1280 + 1280*1000 + 1000.
        let classifier = LiteEncoder::new(3, LitePadding::TfSame, true, &dev);
        assert_eq!(crate::model::count_parameters(&classifier), 4_652_008);
        let encoder = LiteEncoder::new(3, LitePadding::TfSame, false, &dev);
        assert_eq!(crate::model::count_parameters(&encoder), 4_652_008 - 409_600 - 2_560 - 1_281_000);
        let f = encoder.forward(Tensor::zeros([1, 3, 96, 128], &dev));
        let dims: Vec<[usize; 4]> = f.iter().map(|t| t.dims()).collect();
        assert_eq!(dims, vec![[1, 16, 48, 64], [1, 24, 24, 32], [1, 40, 12, 16], [1, 112, 6, 8], [1, 320, 3, 4]]);
    }

    #[test]
    fn tf_same_padding_pads_after_on_even_sizes() {
        // A 3x3 stride-2 conv of ones on a 4x4 input of ones: "same" pads one row and
        // column after only, so the top-left output sums 9 ones, symmetric padding 4.
        let dev = cpu();
        for (padding, corner) in [(LitePadding::TfSame, 9.0), (LitePadding::Symmetric, 4.0)] {
            let mut conv = lite_conv(1, 1, 3, 2, 1, padding, &dev);
            conv.weight = Param::from_tensor(Tensor::ones([1, 1, 3, 3], &dev));
            let y = to_vec(conv2d(&conv, Tensor::ones([1, 1, 4, 4], &dev)));
            assert_eq!(y.len(), 4, "{padding:?}");
            assert_eq!(y[0], corner, "{padding:?}");
        }
    }

    #[test]
    fn stacked_stem_of_identical_frames_equals_the_single_image() {
        let dev = cpu();
        let single = LiteEncoder::new(3, LitePadding::TfSame, false, &dev);
        let stacked = single.clone().stacked(3);
        let x = Tensor::<4>::random([1, 3, 32, 32], Distribution::Uniform(-1.0, 1.0), &dev);
        let a = to_vec(single.valid().forward(x.clone())[4].clone());
        let b = to_vec(stacked.valid().forward(Tensor::cat(vec![x.clone(), x.clone(), x], 1))[4].clone());
        assert!(max_abs_diff(&a, &b) < 1e-4, "{}", max_abs_diff(&a, &b));
    }

    #[test]
    fn folded_encoder_equals_unfolded_in_inference() {
        let ad = cpu().autodiff();
        let enc = LiteEncoder::new(3, LitePadding::TfSame, false, &ad);
        for _ in 0..2 {
            let _ = enc.forward(Tensor::random([2, 3, 32, 48], Distribution::Normal(0.0, 1.0), &ad));
        }
        let eval = enc.valid();
        let x = Tensor::<4>::random([1, 3, 32, 48], Distribution::Normal(0.0, 1.0), &cpu());
        let (a, b) = (eval.forward(x.clone()), eval.fold().forward(x));
        for (a, b) in a.into_iter().zip(b) {
            let (a, b) = (to_vec(a), to_vec(b));
            let scale = a.iter().fold(1.0f64, |m, v| m.max(v.abs()));
            assert!(max_abs_diff(&a, &b) < 1e-4 * scale, "{} at scale {scale}", max_abs_diff(&a, &b));
        }
    }
}
