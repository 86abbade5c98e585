//! PoseNet: relative camera motion of a snippet (GeoNet layout).

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::{Device, Tensor};

use burn::tensor::activation::relu;

use super::efficientnet::{LITE0_FEATURES, LiteEncoder, LitePadding};
use super::layers::{ConvBnRelu, conv, conv2d};

/// Output channels of PoseNet's seven stride-2 convolutions (GeoNet).
pub const POSE_CHANNELS: [usize; 7] = [16, 32, 64, 128, 256, 256, 256];
/// Kernel sizes of PoseNet's seven convolutions (GeoNet).
pub const POSE_KERNELS: [usize; 7] = [7, 5, 3, 3, 3, 3, 3];
/// The scale applied to PoseNet's raw output by default (GeoNet: 0.01), keeping
/// initial poses small ([`PoseNet::output_scale`]).
pub const POSE_OUTPUT_SCALE: f64 = 0.01;

/// Which encoder PoseNet uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PoseEncoderKind {
    /// GeoNet's seven stride-2 convolutions (the paper's).
    #[default]
    Geonet,
    /// EfficientNet-Lite0 on the snippet stacked on channels, with Monodepth2's pose
    /// decoder (1x1 squeeze to 256, two 3x3 convs of 256, each + ReLU; then the 1x1
    /// prediction): Monodepth2's ImageNet-initialisable pose network.
    #[serde(rename = "efficientnet-lite0")]
    EfficientnetLite0,
}

impl PoseEncoderKind {
    /// The name used in configs and on the command line.
    pub fn name(&self) -> &'static str {
        match self {
            PoseEncoderKind::Geonet => "geonet",
            PoseEncoderKind::EfficientnetLite0 => "efficientnet-lite0",
        }
    }
}

impl std::str::FromStr for PoseEncoderKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        [PoseEncoderKind::Geonet, PoseEncoderKind::EfficientnetLite0]
            .into_iter()
            .find(|e| e.name() == s)
            .ok_or_else(|| format!("unknown pose encoder {s:?}; expected geonet or efficientnet-lite0"))
    }
}

impl std::fmt::Display for PoseEncoderKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Width of Monodepth2's pose decoder.
pub const LITE_POSE_WIDTH: usize = 256;

/// Configuration of [`PoseNet`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseNetConfig {
    /// Frames per snippet N (3 or 5; the paper: 5); read as `seq_len` too.
    #[serde(alias = "seq_len")]
    pub snippet_len: usize,
    /// Batch norm after each of the seven convolutions (GeoNet's PoseNet, the default);
    /// `false` gives SfMLearner's PoseNet, whose convolutions have biases instead. No
    /// effect with the EfficientNet-Lite0 encoder (its batch norms are the encoder's).
    #[serde(default = "super::pose_batch_norm_default")]
    pub batch_norm: bool,
    /// The encoder (GeoNet's by default).
    #[serde(default)]
    pub encoder: PoseEncoderKind,
}

impl PoseNetConfig {
    /// Builds PoseNet with random weights.
    ///
    /// # Panics
    /// If `snippet_len` is not 3 or 5.
    pub fn init(&self, device: &Device) -> PoseNet {
        assert!(self.snippet_len == 3 || self.snippet_len == 5, "PoseNet takes snippets of 3 or 5 frames, got {}", self.snippet_len);
        let outputs = 6 * (self.snippet_len - 1);
        if self.encoder == PoseEncoderKind::EfficientnetLite0 {
            let w = LITE_POSE_WIDTH;
            let lite = LitePose {
                encoder: LiteEncoder::new(3, LitePadding::default(), false, device).stacked(self.snippet_len),
                squeeze: conv(LITE0_FEATURES[4], w, 1, 1, true, device),
                pose0: conv(w, w, 3, 1, true, device),
                pose1: conv(w, w, 3, 1, true, device),
            };
            return PoseNet {
                convs: Vec::new(),
                lite: Some(lite),
                pred: conv(w, outputs, 1, 1, true, device),
                snippet_len: self.snippet_len,
                refine_iterations: 0,
                output_scale: POSE_OUTPUT_SCALE,
            };
        }
        let mut channels = 3 * self.snippet_len;
        let convs = POSE_CHANNELS
            .iter()
            .zip(POSE_KERNELS)
            .map(|(&c, k)| {
                let unit = if self.batch_norm {
                    ConvBnRelu::new(channels, c, k, 2, device)
                } else {
                    ConvBnRelu::without_batch_norm(channels, c, k, 2, device)
                };
                channels = c;
                unit
            })
            .collect();
        PoseNet {
            convs,
            lite: None,
            pred: conv(channels, outputs, 1, 1, true, device),
            snippet_len: self.snippet_len,
            refine_iterations: 0,
            output_scale: POSE_OUTPUT_SCALE,
        }
    }
}

/// The EfficientNet-Lite0 body of a [`PoseNet`]: the stacked-snippet encoder and
/// Monodepth2's pose decoder up to the prediction.
#[derive(Module, Debug)]
pub struct LitePose {
    /// Lite0 on `3N` channels (its stem's ImageNet weights repeated N times, divided by N).
    pub encoder: LiteEncoder,
    /// 1x1 squeeze of the H/32 feature to 256 channels.
    pub squeeze: Conv2d,
    /// First 3x3 conv of the decoder.
    pub pose0: Conv2d,
    /// Second 3x3 conv of the decoder.
    pub pose1: Conv2d,
}

impl LitePose {
    fn forward(&self, snippet: Tensor<4>) -> Tensor<4> {
        let [.., x] = self.encoder.forward(snippet);
        let x = relu(conv2d(&self.squeeze, x));
        let x = relu(conv2d(&self.pose0, x));
        relu(conv2d(&self.pose1, x))
    }
}

/// PoseNet (SPEC "Networks"): seven stride-2 conv + BN + ReLU units (conv + bias + ReLU
/// without batch norm), a 1x1 conv to 6(N-1) channels, spatial mean, times 0.01. With
/// the EfficientNet-Lite0 encoder ([`PoseEncoderKind`]) the units are replaced by
/// [`LitePose`]; the prediction, mean and scale stay.
#[derive(Module, Debug)]
pub struct PoseNet {
    /// The seven stride-2 units (empty with the Lite0 encoder).
    pub convs: Vec<ConvBnRelu>,
    /// The Lite0 encoder and decoder, in place of `convs`.
    pub lite: Option<LitePose>,
    /// The 1x1 prediction conv.
    pub pred: Conv2d,
    /// Frames per snippet.
    pub snippet_len: usize,
    /// Iterations per pyramid level of the direct photometric search
    /// ([`crate::geometry::align_pose`]) that refines this network's poses through the
    /// reference depth wherever a snippet's frames and intrinsics are at hand
    /// ([`crate::infer::predict_batch`]); 0 = the network's poses as they are. Not a
    /// weight: it comes from [`super::ModelConfig::pose_refine_iterations`].
    pub refine_iterations: usize,
    /// The factor on the prediction's spatial mean (GeoNet: 0.01, [`POSE_OUTPUT_SCALE`]):
    /// pose vector components per unit of the last convolution's output. Not a weight:
    /// it comes from [`super::ModelConfig::pose_output_scale`].
    pub output_scale: f64,
}

impl PoseNet {
    /// Relative poses of the neighbours.
    ///
    /// # Shapes
    /// - `reference`: `[batch, 3, H, W]`; `neighbours`: N-1 tensors `[batch, 3, H, W]` in
    ///   snippet order (without the reference), images in [-1, 1]
    /// - output: `[batch, N-1, 6]`, `[tx, ty, tz, rx, ry, rz]` of each `src_from_ref`
    ///   (metres in the model's units, radians)
    pub fn forward(&self, reference: Tensor<4>, neighbours: &[Tensor<4>]) -> Tensor<3> {
        assert_eq!(neighbours.len() + 1, self.snippet_len, "PoseNet was built for {} frames", self.snippet_len);
        let mut stacked = vec![reference];
        stacked.extend(neighbours.iter().cloned());
        self.forward_stacked(Tensor::cat(stacked, 1))
    }

    /// [`PoseNet::forward`] on the snippet already stacked on channels (reference first).
    ///
    /// # Shapes
    /// - `snippet`: `[batch, 3N, H, W]`; output `[batch, N-1, 6]`
    pub fn forward_stacked(&self, snippet: Tensor<4>) -> Tensor<3> {
        let [batch, _, _, _] = snippet.dims();
        let x = match &self.lite {
            Some(lite) => lite.forward(snippet),
            None => self.convs.iter().fold(snippet, |x, unit| unit.forward(x)),
        };
        let x = conv2d(&self.pred, x);
        x.mean_dims(&[2, 3]).reshape([batch, self.snippet_len - 1, 6]).mul_scalar(self.output_scale)
    }

    /// Calls `trace(name, output)` after every layer, for `model summary`.
    pub fn trace(&self, snippet: Tensor<4>, trace: &mut dyn FnMut(&str, &Tensor<4>)) {
        let mut x = snippet;
        if let Some(lite) = &self.lite {
            x = lite.forward(x);
            trace("lite", &x);
        }
        for (i, unit) in self.convs.iter().enumerate() {
            x = unit.forward(x);
            trace(&format!("convs.{i}"), &x);
        }
        trace("pred", &conv2d(&self.pred, x));
    }

    /// The same network with batch norms folded into the convolutions.
    pub fn fold(&self) -> Self {
        Self {
            convs: self.convs.iter().map(ConvBnRelu::fold).collect(),
            lite: self.lite.as_ref().map(|l| LitePose {
                encoder: l.encoder.fold(),
                squeeze: l.squeeze.clone(),
                pose0: l.pose0.clone(),
                pose1: l.pose1.clone(),
            }),
            pred: self.pred.clone(),
            snippet_len: self.snippet_len,
            refine_iterations: self.refine_iterations,
            output_scale: self.output_scale,
        }
    }

    /// The same network with its poses refined by `iterations` per pyramid level of the
    /// direct search ([`PoseNet::refine_iterations`]; 0 = none).
    pub fn with_refinement(mut self, iterations: usize) -> Self {
        self.refine_iterations = iterations;
        self
    }

    /// The same network with its output multiplied by `scale` instead
    /// ([`PoseNet::output_scale`]).
    pub fn with_output_scale(mut self, scale: f64) -> Self {
        self.output_scale = scale;
        self
    }
}
