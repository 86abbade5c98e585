//! DepthNet: ResNet or EfficientNet-Lite0 encoder + GeoNet's multi-scale disparity decoder.

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Tensor};

use super::efficientnet::LitePadding;
use super::encoder::{Encoder, EncoderKind};
use super::layers::{ConvBnRelu, conv, conv2d, resize_nearest, upsample2x};

/// Number of disparity scales DepthNet predicts (full, 1/2, 1/4, 1/8).
pub const NUM_SCALES: usize = 4;

/// Configuration of [`DepthNet`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DepthNetConfig {
    /// The encoder (paper: ResNet-50).
    pub encoder: EncoderKind,
    /// Width of each decoder iconv at H/16, H/8, H/4, H/2 and H (GeoNet:
    /// 256/128/64/32/16; the tiny encoder uses 64/32/16/16/8).
    pub decoder_widths: [usize; 5],
    /// `a` in `disp = a * sigmoid(x) + 0.01` (GeoNet's ResNet-50 value: 5).
    pub disp_scale: f64,
    /// `b` in `disp = a * sigmoid(x) + b`, the smallest disparity (GeoNet: 0.01, i.e. at
    /// most 100 m).
    pub min_disp: f64,
    /// Feed the encoder ImageNet-normalised images (`((x + 1) / 2 - mean) / std`) instead
    /// of [-1, 1] ones: set when torchvision ImageNet weights are imported (SPEC
    /// "Networks"). PoseNet and the losses always see [-1, 1].
    #[serde(default)]
    pub imagenet_input: bool,
    /// Padding of EfficientNet-Lite0's stride-2 convolutions (TensorFlow's "same", what
    /// its ImageNet weights expect); unused by the ResNets.
    #[serde(default, skip_serializing_if = "is_default_padding")]
    pub lite_padding: LitePadding,
}

fn is_default_padding(p: &LitePadding) -> bool {
    *p == LitePadding::default()
}

impl DepthNetConfig {
    /// The paper's decoder for `encoder` (smaller decoder widths for the tiny encoder).
    pub fn new(encoder: EncoderKind) -> Self {
        let decoder_widths = match encoder {
            EncoderKind::Tiny => [64, 32, 16, 16, 8],
            _ => [256, 128, 64, 32, 16],
        };
        Self { encoder, decoder_widths, disp_scale: 5.0, min_disp: 0.01, imagenet_input: false, lite_padding: LitePadding::default() }
    }

    /// Whether ImageNet weights for this encoder expect torchvision's mean/std
    /// normalisation (the ResNets) rather than [-1, 1] (EfficientNet-Lite0, trained on
    /// `(x - 127) / 128`): what [`DepthNetConfig::imagenet_input`] is set to on import.
    pub fn imagenet_weights_normalise(&self) -> bool {
        self.encoder != EncoderKind::EfficientnetLite0
    }

    /// Builds DepthNet with random weights.
    pub fn init(&self, device: &Device) -> DepthNet {
        let f = self.encoder.feature_channels();
        let w = self.decoder_widths;
        let head = |c: usize| conv(c, 1, 3, 1, true, device);
        DepthNet {
            encoder: self.encoder.init(self.lite_padding, device),
            upconv5: ConvBnRelu::new(f[4], w[0], 3, 1, device),
            iconv5: ConvBnRelu::new(w[0] + f[3], w[0], 3, 1, device),
            upconv4: ConvBnRelu::new(w[0], w[1], 3, 1, device),
            iconv4: ConvBnRelu::new(w[1] + f[2], w[1], 3, 1, device),
            disp4: head(w[1]),
            upconv3: ConvBnRelu::new(w[1], w[2], 3, 1, device),
            iconv3: ConvBnRelu::new(w[2] + f[1] + 1, w[2], 3, 1, device),
            disp3: head(w[2]),
            upconv2: ConvBnRelu::new(w[2], w[3], 3, 1, device),
            iconv2: ConvBnRelu::new(w[3] + f[0] + 1, w[3], 3, 1, device),
            disp2: head(w[3]),
            upconv1: ConvBnRelu::new(w[3], w[4], 3, 1, device),
            iconv1: ConvBnRelu::new(w[4] + 1, w[4], 3, 1, device),
            disp1: head(w[4]),
            disp_scale: self.disp_scale,
            min_disp: self.min_disp,
            imagenet_input: self.imagenet_input,
        }
    }
}

/// ImageNet channel means (torchvision's), RGB, on [0, 1] images: what an encoder with
/// ImageNet weights subtracts.
pub const IMAGENET_MEAN: [f64; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (torchvision's), RGB, on [0, 1] images.
pub const IMAGENET_STD: [f64; 3] = [0.229, 0.224, 0.225];

/// DepthNet (SPEC "Networks"): encoder features x0..x4, then at each resolution an
/// upconv (nearest 2x upsample + 3x3 conv), resized to the skip's size when sizes are
/// odd, concatenated with the skip (and the upsampled coarser disparity), and a 3x3
/// iconv; disparity heads after the last four iconvs.
#[derive(Module, Debug)]
pub struct DepthNet {
    /// The encoder.
    pub encoder: Encoder,
    /// Upconv to H/16.
    pub upconv5: ConvBnRelu,
    /// Iconv at H/16 (skip x3).
    pub iconv5: ConvBnRelu,
    /// Upconv to H/8.
    pub upconv4: ConvBnRelu,
    /// Iconv at H/8 (skip x2).
    pub iconv4: ConvBnRelu,
    /// Disparity head at H/8 (scale 3).
    pub disp4: Conv2d,
    /// Upconv to H/4.
    pub upconv3: ConvBnRelu,
    /// Iconv at H/4 (skip x1, disparity of scale 3).
    pub iconv3: ConvBnRelu,
    /// Disparity head at H/4 (scale 2).
    pub disp3: Conv2d,
    /// Upconv to H/2.
    pub upconv2: ConvBnRelu,
    /// Iconv at H/2 (skip x0, disparity of scale 2).
    pub iconv2: ConvBnRelu,
    /// Disparity head at H/2 (scale 1).
    pub disp2: Conv2d,
    /// Upconv to H.
    pub upconv1: ConvBnRelu,
    /// Iconv at H (disparity of scale 1).
    pub iconv1: ConvBnRelu,
    /// Disparity head at H (scale 0).
    pub disp1: Conv2d,
    /// `a` of the disparity heads.
    pub disp_scale: f64,
    /// `b` of the disparity heads.
    pub min_disp: f64,
    /// Whether the encoder takes ImageNet-normalised input.
    pub imagenet_input: bool,
}

impl DepthNet {
    /// Disparities at scales 0..3 (finest first), `disp = a * sigmoid(conv(x)) + b`, 1/m
    /// in the units the model was trained in (metres for weakly supervised models).
    ///
    /// # Shapes
    /// - `images`: `[batch, 3, H, W]` in [-1, 1], H and W even
    /// - output: `NUM_SCALES` tensors `[batch, 1, H / 2^k, W / 2^k]` (sizes floored)
    pub fn forward(&self, images: Tensor<4>) -> Vec<Tensor<4>> {
        self.forward_traced(images, &mut |_, _| {})
    }

    /// [`DepthNet::forward`], calling `trace(name, output)` after every decoder layer
    /// (used by `model summary`).
    pub fn forward_traced(&self, images: Tensor<4>, trace: &mut dyn FnMut(&str, &Tensor<4>)) -> Vec<Tensor<4>> {
        let [_, _, h, w] = images.dims();
        let images = if self.imagenet_input {
            let (device, dtype) = (images.device(), images.dtype());
            let stat = |v: [f64; 3]| Tensor::<4>::from_data(burn::tensor::TensorData::new(v.to_vec(), [1, 3, 1, 1]), (&device, dtype));
            (images.add_scalar(1.0).mul_scalar(0.5) - stat(IMAGENET_MEAN)) / stat(IMAGENET_STD)
        } else {
            images
        };
        let [x0, x1, x2, x3, x4] = self.encoder.forward(images);
        for (name, x) in [("encoder.x0", &x0), ("encoder.x1", &x1), ("encoder.x2", &x2), ("encoder.x3", &x3), ("encoder.x4", &x4)] {
            trace(name, x);
        }
        let size = |t: &Tensor<4>| {
            let [_, _, h, w] = t.dims();
            [h, w]
        };
        let up = |unit: &ConvBnRelu, x: Tensor<4>, to: [usize; 2]| resize_nearest(unit.forward(upsample2x(x)), to);
        let head = |conv: &Conv2d, x: Tensor<4>| sigmoid(conv2d(conv, x)).mul_scalar(self.disp_scale).add_scalar(self.min_disp);
        let mut t = |name: &str, x: Tensor<4>| {
            trace(name, &x);
            x
        };

        let u5 = t("upconv5", up(&self.upconv5, x4, size(&x3)));
        let i5 = t("iconv5", self.iconv5.forward(Tensor::cat(vec![u5, x3], 1)));
        let u4 = t("upconv4", up(&self.upconv4, i5, size(&x2)));
        let i4 = t("iconv4", self.iconv4.forward(Tensor::cat(vec![u4, x2], 1)));
        let d4 = t("disp4", head(&self.disp4, i4.clone()));
        let u3 = t("upconv3", up(&self.upconv3, i4, size(&x1)));
        let i3 = t("iconv3", self.iconv3.forward(Tensor::cat(vec![u3, x1.clone(), resize_nearest(d4.clone(), size(&x1))], 1)));
        let d3 = t("disp3", head(&self.disp3, i3.clone()));
        let u2 = t("upconv2", up(&self.upconv2, i3, size(&x0)));
        let i2 = t("iconv2", self.iconv2.forward(Tensor::cat(vec![u2, x0.clone(), resize_nearest(d3.clone(), size(&x0))], 1)));
        let d2 = t("disp2", head(&self.disp2, i2.clone()));
        let u1 = t("upconv1", up(&self.upconv1, i2, [h, w]));
        let i1 = t("iconv1", self.iconv1.forward(Tensor::cat(vec![u1, resize_nearest(d2.clone(), [h, w])], 1)));
        let d1 = t("disp1", head(&self.disp1, i1));
        [d1, d2, d3, d4].into_iter().enumerate().map(|(k, d)| resize_nearest(d, [h >> k, w >> k])).collect()
    }

    /// The same network with every batch norm folded into its convolution, for fast
    /// inference (equal outputs to the unfolded network in inference mode).
    pub fn fold(&self) -> Self {
        Self {
            encoder: self.encoder.fold(),
            upconv5: self.upconv5.fold(),
            iconv5: self.iconv5.fold(),
            upconv4: self.upconv4.fold(),
            iconv4: self.iconv4.fold(),
            disp4: self.disp4.clone(),
            upconv3: self.upconv3.fold(),
            iconv3: self.iconv3.fold(),
            disp3: self.disp3.clone(),
            upconv2: self.upconv2.fold(),
            iconv2: self.iconv2.fold(),
            disp2: self.disp2.clone(),
            upconv1: self.upconv1.fold(),
            iconv1: self.iconv1.fold(),
            disp1: self.disp1.clone(),
            disp_scale: self.disp_scale,
            min_disp: self.min_disp,
            imagenet_input: self.imagenet_input,
        }
    }
}
