//! The networks of Indoor GeoNet (GeoNet layout, SPEC "Networks"): DepthNet (ResNet
//! encoder + multi-scale disparity decoder) and PoseNet, their checkpoints and the
//! import of torchvision ResNet weights.

mod checkpoint;
mod depth_net;
mod efficientnet;
mod encoder;
mod import;
mod layers;
mod pose_net;
mod rescale;
mod resnet;
mod summary;

pub use crate::cpu::conv::{bf16_available, bf16_products_supported, with_bf16_products};
pub use checkpoint::{
    CHECKPOINT_FORMAT, CheckpointCheck, CheckpointMeta, DIGEST_KEY, load_checkpoint, load_checkpoint_any_size, read_checkpoint_meta,
    save_checkpoint, verify_checkpoint,
};
pub use depth_net::{DepthNet, DepthNetConfig, IMAGENET_MEAN, IMAGENET_STD, NUM_SCALES};
pub use efficientnet::{LITE0_TAPS, LiteEncoder, LitePadding, MbConv};
pub use encoder::{Encoder, EncoderKind};
pub use import::{ImportReport, import_imagenet, import_imagenet_encoder, import_lite0, import_torchvision_encoder};
pub use layers::{ConvBnRelu, fold_batch_norm};
pub use pose_net::{LITE_POSE_WIDTH, LitePose, POSE_CHANNELS, POSE_KERNELS, POSE_OUTPUT_SCALE, PoseEncoderKind, PoseNet, PoseNetConfig};
pub use rescale::rescale_depth;
pub use resnet::{BasicBlock, Block, Bottleneck, Downsample, ResNetEncoder, ResNetSpec};
pub use summary::{LayerSummary, summarize};

use burn::module::Module;
use burn::tensor::{Device, Tensor};

/// Everything needed to rebuild the two networks: saved in every checkpoint, so that
/// no one re-types the encoder, input size or snippet length.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// DepthNet's configuration.
    pub depth: DepthNetConfig,
    /// Frames per snippet N (3 or 5). Read as `seq_len` too: checkpoints written before
    /// the name was unified.
    #[serde(alias = "seq_len")]
    pub snippet_len: usize,
    /// Input height the model is trained for, pixels (paper: 144).
    pub height: usize,
    /// Input width the model is trained for, pixels (paper: 256).
    pub width: usize,
    /// PoseNet's batch norms ([`PoseNetConfig::batch_norm`]; GeoNet's, on by default).
    /// Checkpoints written before the field existed had them.
    #[serde(default = "pose_batch_norm_default")]
    pub pose_batch_norm: bool,
    /// Iterations per pyramid level of the direct photometric search that refines
    /// PoseNet's poses through DepthNet's depth (0 = PoseNet's poses as they are, the
    /// paper's; see [`PoseNet::refine_iterations`]). Checkpoints written before the field
    /// existed read as 0.
    #[serde(default)]
    pub pose_refine_iterations: usize,
    /// PoseNet's encoder ([`PoseEncoderKind`]; GeoNet's by default). Checkpoints written
    /// before the field existed read as GeoNet's.
    #[serde(default, skip_serializing_if = "is_geonet_pose")]
    pub pose_encoder: PoseEncoderKind,
    /// The factor on PoseNet's raw output ([`PoseNet::output_scale`]; GeoNet's 0.01 by
    /// default). Checkpoints written before the field existed read as 0.01.
    #[serde(default = "pose_output_scale_default", skip_serializing_if = "is_default_pose_output_scale")]
    pub pose_output_scale: f64,
}

fn pose_output_scale_default() -> f64 {
    POSE_OUTPUT_SCALE
}

fn is_default_pose_output_scale(scale: &f64) -> bool {
    *scale == POSE_OUTPUT_SCALE
}

fn is_geonet_pose(kind: &PoseEncoderKind) -> bool {
    *kind == PoseEncoderKind::Geonet
}

pub(crate) fn pose_batch_norm_default() -> bool {
    true
}

impl ModelConfig {
    /// The paper's model for `encoder`: 5-frame snippets at 144x256.
    pub fn new(encoder: EncoderKind) -> Self {
        Self {
            depth: DepthNetConfig::new(encoder),
            snippet_len: 5,
            height: 144,
            width: 256,
            pose_batch_norm: true,
            pose_refine_iterations: 0,
            pose_encoder: PoseEncoderKind::Geonet,
            pose_output_scale: POSE_OUTPUT_SCALE,
        }
    }

    /// Checks the sizes: N in {3, 5}, H and W multiples of 8 and at least 32 (PoseNet's
    /// seven stride-2 convs and DepthNet's H/32 features need 32; the loss pyramid's
    /// four scales are H/2^k x W/2^k with K divided by 2^k, as the SPEC pins it, which is
    /// exact only when 8 divides both: at W = 250 the coarsest scale would be 31 pixels
    /// wide with K scaled for 31.25, a 0.8% focal error, at H = 34 6%).
    pub fn validate(&self) -> crate::Result<()> {
        if !(self.pose_output_scale.is_finite() && self.pose_output_scale > 0.0) {
            return Err(crate::Error::invalid(
                "pose_output_scale",
                format!("must be a positive number (GeoNet's is 0.01), found {}", self.pose_output_scale),
            ));
        }
        if self.snippet_len != 3 && self.snippet_len != 5 {
            return Err(crate::Error::invalid("snippet_len", format!("must be 3 or 5, found {}", self.snippet_len)));
        }
        for (name, v) in [("height", self.height), ("width", self.width)] {
            if v > MAX_INPUT_SIDE {
                return Err(crate::Error::invalid(
                    name,
                    format!("must be at most {MAX_INPUT_SIDE} pixels (a network input side; the paper's is 144x256), found {v}"),
                ));
            }
            if v < 32 || v % 8 != 0 {
                let near = (v.max(32) / 8 * 8, v.max(32).div_ceil(8) * 8);
                return Err(crate::Error::invalid(
                    name,
                    format!(
                        "must be a multiple of 8 and at least 32 (the 4-scale loss pyramid halves it 3 times), found {v}; try {} or {}",
                        near.0, near.1
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Both networks with random weights drawn from `seed`, and the lock on burn's
    /// random generator that keeps those draws the seed's own.
    ///
    /// burn keeps one generator per process (burn-flex's, whichever device is
    /// seeded), and a parameter draws from it lazily, at its first use: in training,
    /// during the first step. Two models initialised at once (tests in one binary, the
    /// Python package's jobs) interleaved their draws, so each got weights that depended
    /// on timing. Keep the returned [`SeededDraws`] until the model's first forward pass
    /// has run (the draws then happen in the order they always did, so a seed gives the
    /// weights it gave before the lock), then [`SeededDraws::finish`] it. Every seeded
    /// initialisation takes the lock; taking it twice on one thread deadlocks.
    pub fn init_seeded(&self, device: &Device, seed: u64) -> (GeoNetModel, SeededDraws) {
        let guard = SEEDED_INIT.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        device.seed(seed);
        (self.init(device), SeededDraws { _guard: guard })
    }

    /// Builds both networks with random weights, drawn lazily from burn's process-wide
    /// generator at each parameter's first use, without the lock: for a model whose
    /// weights are loaded over them (loading draws nothing). A model whose random
    /// weights are used takes [`ModelConfig::init_seeded`], or it draws from under a
    /// seeded initialisation that another thread holds.
    pub fn init(&self, device: &Device) -> GeoNetModel {
        GeoNetModel {
            depth: self.depth.init(device),
            pose: PoseNetConfig { snippet_len: self.snippet_len, batch_norm: self.pose_batch_norm, encoder: self.pose_encoder }
                .init(device)
                .with_refinement(self.pose_refine_iterations)
                .with_output_scale(self.pose_output_scale),
        }
    }
}

/// Held from seeding burn's generator until a model's weights are drawn from it
/// ([`ModelConfig::init_seeded`]).
static SEEDED_INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// The lock of a seeded initialisation ([`ModelConfig::init_seeded`]): while it is held,
/// nothing else in the process draws from burn's generator through a seeded
/// initialisation.
#[must_use = "dropping it at once lets another initialisation draw the model's weights; finish it after the first forward pass"]
pub struct SeededDraws {
    _guard: std::sync::MutexGuard<'static, ()>,
}

impl SeededDraws {
    /// Draws every parameter of `model` not drawn yet (in visiting order), then
    /// releases the lock.
    pub fn finish(self, model: &GeoNetModel) {
        struct Draw;
        impl burn::module::ModuleVisitor for Draw {
            fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
                let _ = param.val();
            }
        }
        model.visit(&mut Draw);
    }
}

/// Largest network input side, pixels: sixteen times the paper's width, and small
/// enough that a mistyped size is refused instead of aborting on memory.
pub const MAX_INPUT_SIDE: usize = 4096;

/// The small model the unit tests train: the tiny encoder, 3-frame snippets at
/// `height x width`, GeoNet's PoseNet.
#[cfg(test)]
pub(crate) fn tiny_test_model(height: usize, width: usize) -> ModelConfig {
    ModelConfig { snippet_len: 3, height, width, ..ModelConfig::new(EncoderKind::Tiny) }
}

/// DepthNet and PoseNet together, as trained and checkpointed.
#[derive(Module, Debug)]
pub struct GeoNetModel {
    /// The depth network, run on every frame.
    pub depth: DepthNet,
    /// The pose network, run on the snippet.
    pub pose: PoseNet,
}

impl GeoNetModel {
    /// Both networks with batch norms folded into their convolutions (inference only).
    pub fn fold(&self) -> Self {
        Self { depth: self.depth.fold(), pose: self.pose.fold() }
    }

    /// The same inference network with every convolution weight stored in bf16 (biases,
    /// activations and accumulation stay f32): on a CPU with AMX ([`bf16_available`]) the
    /// convolutions run on its bf16 tile units, elsewhere each weight is widened back to
    /// f32 per call (the same results to f32 rounding, slower than f32). Call on a
    /// [`Self::fold`]ed network; for inference only (no gradients through bf16 weights).
    pub fn to_bf16(&self) -> Self {
        self.clone().map(&mut ConvWeightsToBf16)
    }

    /// The network for inference at `precision`: folded, and [`Self::to_bf16`] for bf16.
    pub fn for_inference(&self, precision: Precision) -> Self {
        let folded = self.fold();
        match precision {
            Precision::F32 => folded,
            Precision::Bf16 => folded.to_bf16(),
        }
    }

    /// Depth in metres (model units) at full resolution: `1 / disp` of scale 0.
    ///
    /// # Shapes
    /// - `images`: `[batch, 3, H, W]` in [-1, 1]; output `[batch, 1, H, W]`
    pub fn predict_depth(&self, images: Tensor<4>) -> Tensor<4> {
        let disp = self.depth.forward(images).swap_remove(0);
        crate::geometry::disp_to_depth(disp)
    }
}

/// The number format of the convolutions: of an inference network's weights
/// (`predict`, `odometry`), or of a training run's products (`train`, see
/// [`with_bf16_products`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// f32 weights and arithmetic (the trained network as is).
    #[default]
    F32,
    /// bf16 convolution products, f32 accumulation and activations. Inference: bf16
    /// weights ([`GeoNetModel::to_bf16`]), about 3 significant digits each. Training:
    /// f32 weights, rounded to bf16 with the inputs and output gradients where they
    /// enter a product.
    #[value(
        help = "bf16 convolution products, f32 accumulation and activations. Inference: bf16 weights, about 3 significant digits each. Training: f32 weights, rounded to bf16 with the inputs and output gradients where they enter a product"
    )]
    Bf16,
}

/// Casts every rank-4 float parameter (the convolution weights) to bf16.
struct ConvWeightsToBf16;

impl burn::module::ModuleMapper for ConvWeightsToBf16 {
    fn map_float<const D: usize>(&mut self, param: burn::module::Param<Tensor<D>>) -> burn::module::Param<Tensor<D>> {
        if D == 4 { param.map(|t| t.cast(burn::tensor::DType::BF16)) } else { param }
    }
}

/// Learnable parameters of a module: every float tensor except batch-norm running
/// statistics (which burn's `num_params` also counts, and torchvision does not).
pub fn count_parameters(module: &impl burn::store::ModuleSnapshot) -> usize {
    module
        .collect(None, None, true)
        .iter()
        .filter(|t| !(t.name.ends_with("running_mean") || t.name.ends_with("running_var")))
        .map(|t| t.shape.num_elements())
        .sum()
}

#[cfg(test)]
mod tests;
