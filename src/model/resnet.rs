//! ResNet encoders in torchvision's layout (so that ImageNet weights load).
//!
//! Parameter paths match torchvision's state dicts (`conv1.weight`, `bn1.running_mean`,
//! `layer2.0.conv1.weight`, ...), except the shortcut, which burn names
//! `downsample.conv` / `downsample.bn` for torchvision's `downsample.0` / `downsample.1`
//! (the importer maps them).

use burn::module::Module;
use burn::nn::BatchNorm;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::tensor::{Device, Tensor};

use super::layers::{apply_bn, batch_norm, conv, conv_bn_relu, conv2d, fold_conv_bn, max_pool2d};

/// A torchvision-style ResNet architecture.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ResNetSpec {
    /// Bottleneck blocks (expansion 4) instead of basic blocks (expansion 1).
    pub bottleneck: bool,
    /// Blocks per stage.
    pub blocks: [usize; 4],
    /// Channels of the 7x7 stem.
    pub stem: usize,
    /// Width of each stage (output channels are `width * expansion`).
    pub widths: [usize; 4],
}

impl ResNetSpec {
    /// 4 for bottleneck blocks, 1 for basic blocks.
    pub fn expansion(&self) -> usize {
        if self.bottleneck { 4 } else { 1 }
    }

    /// Channels of the features x0..x4.
    pub fn feature_channels(&self) -> [usize; 5] {
        let e = self.expansion();
        [self.stem, self.widths[0] * e, self.widths[1] * e, self.widths[2] * e, self.widths[3] * e]
    }

    /// Builds the encoder with random (Kaiming-uniform) weights.
    pub fn init(&self, device: &Device) -> ResNetEncoder {
        let mut channels = self.stem;
        let mut stages: Vec<Vec<Block>> = Vec::new();
        for s in 0..4 {
            let stride = if s == 0 { 1 } else { 2 };
            let width = self.widths[s];
            let mut stage = Vec::new();
            for b in 0..self.blocks[s] {
                let stride = if b == 0 { stride } else { 1 };
                let block = if self.bottleneck {
                    Block::Bottleneck(Bottleneck::new(channels, width, stride, device))
                } else {
                    Block::Basic(BasicBlock::new(channels, width, stride, device))
                };
                channels = width * self.expansion();
                stage.push(block);
            }
            stages.push(stage);
        }
        let mut it = stages.into_iter();
        ResNetEncoder {
            conv1: conv(3, self.stem, 7, 2, false, device),
            bn1: Some(batch_norm(self.stem, device)),
            maxpool: MaxPool2dConfig::new([3, 3]).with_strides([2, 2]).with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1)).init(),
            layer1: it.next().unwrap_or_default(),
            layer2: it.next().unwrap_or_default(),
            layer3: it.next().unwrap_or_default(),
            layer4: it.next().unwrap_or_default(),
        }
    }
}

/// The projection shortcut (1x1 conv with stride + batch norm), torchvision's `downsample`.
#[derive(Module, Debug)]
pub struct Downsample {
    /// torchvision `downsample.0`.
    pub conv: Conv2d,
    /// torchvision `downsample.1`; `None` once folded.
    pub bn: Option<BatchNorm>,
}

impl Downsample {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        apply_bn(conv2d(&self.conv, x), self.bn.as_ref())
    }
    fn fold(&self) -> Self {
        let (conv, bn) = fold_conv_bn(&self.conv, &self.bn);
        Self { conv, bn }
    }
}

/// torchvision's BasicBlock: 3x3 (stride s) + BN + ReLU, 3x3 + BN, shortcut, ReLU.
#[derive(Module, Debug)]
pub struct BasicBlock {
    /// First 3x3 conv (carries the stride).
    pub conv1: Conv2d,
    /// Its batch norm.
    pub bn1: Option<BatchNorm>,
    /// Second 3x3 conv.
    pub conv2: Conv2d,
    /// Its batch norm.
    pub bn2: Option<BatchNorm>,
    /// Projection shortcut where the shape changes.
    pub downsample: Option<Downsample>,
}

impl BasicBlock {
    fn new(channels_in: usize, width: usize, stride: usize, device: &Device) -> Self {
        Self {
            conv1: conv(channels_in, width, 3, stride, false, device),
            bn1: Some(batch_norm(width, device)),
            conv2: conv(width, width, 3, 1, false, device),
            bn2: Some(batch_norm(width, device)),
            downsample: (stride != 1 || channels_in != width)
                .then(|| Downsample { conv: conv(channels_in, width, 1, stride, false, device), bn: Some(batch_norm(width, device)) }),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = conv_bn_relu(&self.conv1, self.bn1.as_ref(), x.clone(), None);
        let shortcut = match &self.downsample {
            Some(d) => d.forward(x),
            None => x,
        };
        conv_bn_relu(&self.conv2, self.bn2.as_ref(), y, Some(shortcut))
    }

    fn fold(&self) -> Self {
        let (conv1, bn1) = fold_conv_bn(&self.conv1, &self.bn1);
        let (conv2, bn2) = fold_conv_bn(&self.conv2, &self.bn2);
        Self { conv1, bn1, conv2, bn2, downsample: self.downsample.as_ref().map(Downsample::fold) }
    }
}

/// torchvision's Bottleneck (v1.5, stride on the 3x3): 1x1, 3x3 (stride s), 1x1 to
/// 4x width, each with BN (ReLU after the first two), shortcut, ReLU.
#[derive(Module, Debug)]
pub struct Bottleneck {
    /// 1x1 reduction.
    pub conv1: Conv2d,
    /// Its batch norm.
    pub bn1: Option<BatchNorm>,
    /// 3x3 conv (carries the stride).
    pub conv2: Conv2d,
    /// Its batch norm.
    pub bn2: Option<BatchNorm>,
    /// 1x1 expansion to 4x width.
    pub conv3: Conv2d,
    /// Its batch norm.
    pub bn3: Option<BatchNorm>,
    /// Projection shortcut where the shape changes.
    pub downsample: Option<Downsample>,
}

impl Bottleneck {
    fn new(channels_in: usize, width: usize, stride: usize, device: &Device) -> Self {
        let out = width * 4;
        Self {
            conv1: conv(channels_in, width, 1, 1, false, device),
            bn1: Some(batch_norm(width, device)),
            conv2: conv(width, width, 3, stride, false, device),
            bn2: Some(batch_norm(width, device)),
            conv3: conv(width, out, 1, 1, false, device),
            bn3: Some(batch_norm(out, device)),
            downsample: (stride != 1 || channels_in != out)
                .then(|| Downsample { conv: conv(channels_in, out, 1, stride, false, device), bn: Some(batch_norm(out, device)) }),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = conv_bn_relu(&self.conv1, self.bn1.as_ref(), x.clone(), None);
        let y = conv_bn_relu(&self.conv2, self.bn2.as_ref(), y, None);
        let shortcut = match &self.downsample {
            Some(d) => d.forward(x),
            None => x,
        };
        conv_bn_relu(&self.conv3, self.bn3.as_ref(), y, Some(shortcut))
    }

    fn fold(&self) -> Self {
        let (conv1, bn1) = fold_conv_bn(&self.conv1, &self.bn1);
        let (conv2, bn2) = fold_conv_bn(&self.conv2, &self.bn2);
        let (conv3, bn3) = fold_conv_bn(&self.conv3, &self.bn3);
        Self { conv1, bn1, conv2, bn2, conv3, bn3, downsample: self.downsample.as_ref().map(Downsample::fold) }
    }
}

/// A residual block of either kind.
#[derive(Module, Debug)]
pub enum Block {
    /// Two 3x3 convs.
    Basic(BasicBlock),
    /// 1x1-3x3-1x1 bottleneck.
    Bottleneck(Bottleneck),
}

impl Block {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        match self {
            Block::Basic(b) => b.forward(x),
            Block::Bottleneck(b) => b.forward(x),
        }
    }
    fn fold(&self) -> Self {
        match self {
            Block::Basic(b) => Block::Basic(b.fold()),
            Block::Bottleneck(b) => Block::Bottleneck(b.fold()),
        }
    }
}

/// The ResNet encoder: stem (7x7/2 conv + BN + ReLU, 3x3/2 max-pool) and four stages,
/// without the classifier.
#[derive(Module, Debug)]
pub struct ResNetEncoder {
    /// 7x7 stride-2 stem conv.
    pub conv1: Conv2d,
    /// Stem batch norm.
    pub bn1: Option<BatchNorm>,
    /// 3x3 stride-2 max-pool.
    pub maxpool: MaxPool2d,
    /// Stage 1 (stride 1).
    pub layer1: Vec<Block>,
    /// Stage 2 (stride 2).
    pub layer2: Vec<Block>,
    /// Stage 3 (stride 2).
    pub layer3: Vec<Block>,
    /// Stage 4 (stride 2).
    pub layer4: Vec<Block>,
}

impl ResNetEncoder {
    /// The five feature maps x0 (conv1, H/2), x1 (H/4), x2 (H/8), x3 (H/16), x4 (H/32)
    /// (sizes rounded up at each stride-2 step).
    ///
    /// # Shapes
    /// - `x`: `[batch, 3, H, W]` in [-1, 1] (or ImageNet-normalised)
    pub fn forward(&self, x: Tensor<4>) -> [Tensor<4>; 5] {
        let x0 = conv_bn_relu(&self.conv1, self.bn1.as_ref(), x, None);
        let run = |stage: &[Block], x: Tensor<4>| stage.iter().fold(x, |x, b| b.forward(x));
        let x1 = run(&self.layer1, max_pool2d(&self.maxpool, x0.clone()));
        let x2 = run(&self.layer2, x1.clone());
        let x3 = run(&self.layer3, x2.clone());
        let x4 = run(&self.layer4, x3.clone());
        [x0, x1, x2, x3, x4]
    }

    /// The same encoder with every batch norm folded into its convolution (inference).
    pub fn fold(&self) -> Self {
        let (conv1, bn1) = fold_conv_bn(&self.conv1, &self.bn1);
        let stage = |s: &[Block]| s.iter().map(Block::fold).collect();
        Self {
            conv1,
            bn1,
            maxpool: self.maxpool.clone(),
            layer1: stage(&self.layer1),
            layer2: stage(&self.layer2),
            layer3: stage(&self.layer3),
            layer4: stage(&self.layer4),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::EncoderKind;
    use crate::test_util::cpu;

    #[test]
    fn parameter_counts_match_torchvision() {
        // torchvision resnet50 / resnet34 / resnet18 without the fc layer (independently
        // known values: 25,557,032 - 2,049,000; 21,797,672 - 513,000; 11,689,512 - 513,000).
        let dev = cpu();
        assert_eq!(crate::model::count_parameters(&EncoderKind::Resnet50.resnet_spec().unwrap().init(&dev)), 23_508_032);
        assert_eq!(crate::model::count_parameters(&EncoderKind::Resnet34.resnet_spec().unwrap().init(&dev)), 21_284_672);
        assert_eq!(crate::model::count_parameters(&EncoderKind::Resnet18.resnet_spec().unwrap().init(&dev)), 11_176_512);
    }

    #[test]
    fn feature_sizes_at_144x256() {
        let dev = cpu();
        let enc = EncoderKind::Tiny.resnet_spec().unwrap().init(&dev);
        let f = enc.forward(Tensor::zeros([2, 3, 144, 256], &dev));
        let dims: Vec<[usize; 4]> = f.iter().map(|t| t.dims()).collect();
        assert_eq!(dims, vec![[2, 16, 72, 128], [2, 16, 36, 64], [2, 32, 18, 32], [2, 64, 9, 16], [2, 128, 5, 8]]);
    }
}
