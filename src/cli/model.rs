//! `indoor-geonet model`: inspect, initialise and export checkpoints.

use std::path::PathBuf;

use burn::tensor::Device;

use crate::error::Result;
use crate::export::{DEPTH_FILE, POSE_FILE, ReferenceImages, export_onnx};
use crate::model::{
    CheckpointMeta, EncoderKind, ModelConfig, PoseEncoderKind, count_parameters, import_imagenet, load_checkpoint, save_checkpoint,
    summarize,
};

/// Arguments of `indoor-geonet model`.
#[derive(Debug, clap::Args)]
pub struct ModelArgs {
    /// What to do.
    #[command(subcommand)]
    pub action: ModelAction,
}

/// The architecture options shared by `model summary` and `model init`.
#[derive(Debug, Clone, clap::Args)]
pub struct ArchArgs {
    /// DepthNet's encoder: resnet50 (the paper's), resnet34, resnet18, tiny or
    /// efficientnet-lite0.
    #[arg(long, default_value = "resnet50")]
    pub encoder: EncoderKind,
    /// PoseNet's encoder: geonet (the paper's) or efficientnet-lite0 (the snippet stacked
    /// on channels, Monodepth2's pose decoder).
    #[arg(long, default_value = "geonet")]
    pub pose_encoder: PoseEncoderKind,
    /// Frames per snippet (3 or 5).
    #[arg(long, alias = "seq-len", default_value_t = 5)]
    pub snippet_len: usize,
    /// Input height, pixels (a multiple of 8, >= 32).
    #[arg(long, default_value_t = 144)]
    pub height: usize,
    /// Input width, pixels (a multiple of 8, >= 32).
    #[arg(long, default_value_t = 256)]
    pub width: usize,
}

impl ArchArgs {
    /// The model configuration these options describe.
    pub fn config(&self) -> Result<ModelConfig> {
        let mut c = ModelConfig::new(self.encoder);
        c.snippet_len = self.snippet_len;
        c.height = self.height;
        c.width = self.width;
        c.pose_encoder = self.pose_encoder;
        c.validate()?;
        Ok(c)
    }
}

/// `model` subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum ModelAction {
    /// Print each network's layers, output shapes and parameter counts, for a checkpoint
    /// or for a configuration.
    Summary {
        /// A checkpoint to describe (its own configuration is used).
        #[arg(long)]
        checkpoint: Option<PathBuf>,
        /// The architecture, when no checkpoint is given.
        #[command(flatten)]
        arch: ArchArgs,
    },
    /// Write a freshly initialised checkpoint, optionally with torchvision (e.g.
    /// ImageNet) weights imported into the encoder.
    Init {
        /// The architecture.
        #[command(flatten)]
        arch: ArchArgs,
        /// A torchvision ResNet state dict (.pth or .safetensors) matching --encoder.
        #[arg(long)]
        imagenet: Option<PathBuf>,
        /// Where to write the checkpoint (.safetensors).
        #[arg(long)]
        out: PathBuf,
    },
    /// Write DepthNet and PoseNet as ONNX files (opset 17, batch norms folded, dynamic
    /// batch, the trained input size) with a reference set of inputs and this program's
    /// outputs for them (docs/export.md).
    Export {
        /// The checkpoint to export.
        #[arg(long)]
        checkpoint: PathBuf,
        /// The file format (ONNX is the one there is).
        #[arg(long, value_enum, default_value = "onnx")]
        format: ExportFormat,
        /// Output folder: depth_net.onnx, pose_net.onnx and reference/.
        #[arg(long)]
        out: PathBuf,
        /// Images for the reference set (a folder, sorted by name; read as `predict` reads
        /// them); default: frames of the built-in synthetic corridor.
        #[arg(long)]
        reference_images: Option<PathBuf>,
        /// Snippets in the reference set.
        #[arg(long, default_value_t = 2)]
        reference_snippets: usize,
    },
    /// Check checkpoints: the header, the tensor data against the SHA-256 recorded at
    /// save (a byte changed on disk or in transfer fails), and that the networks load.
    Verify {
        /// The checkpoints (.safetensors) to check.
        #[arg(required = true)]
        files: Vec<PathBuf>,
    },
}

/// File formats of `model export`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ExportFormat {
    /// ONNX (opset 17, IR version 8).
    Onnx,
}

/// Runs `indoor-geonet model`.
pub fn run(args: &ModelArgs) -> Result<()> {
    let device = Device::flex();
    match &args.action {
        ModelAction::Summary { checkpoint, arch } => {
            let (model, config, header) = match checkpoint {
                Some(path) => {
                    let (model, meta) = load_checkpoint(path, &device, None)?;
                    let header = format!("checkpoint {} (mode {}, step {})", path.display(), meta.training_mode, meta.step);
                    (model, meta.model, header)
                }
                None => {
                    let config = arch.config()?;
                    (config.init(&device), config, "configuration".to_string())
                }
            };
            println!(
                "{header}: encoder {}, input {}x{} (HxW), {} frames per snippet",
                config.depth.encoder, config.height, config.width, config.snippet_len
            );
            println!("{:<22} {:>24} {:>12}", "layer", "output [B,C,H,W]", "parameters");
            for row in summarize(&model, &config, &device) {
                println!("{:<22} {:>24} {:>12}", row.name, format!("{:?}", row.output), row.params);
            }
            println!(
                "DepthNet: {} parameters (encoder {}), PoseNet: {} parameters",
                count_parameters(&model.depth),
                count_parameters(&model.depth.encoder),
                count_parameters(&model.pose)
            );
            Ok(())
        }
        ModelAction::Init { arch, imagenet, out } => {
            if out.exists() {
                return Err(crate::Error::io(
                    out,
                    std::io::Error::new(
                        std::io::ErrorKind::AlreadyExists,
                        "already exists (model init writes a new file only; remove it or choose another --out)",
                    ),
                ));
            }
            let mut config = arch.config()?;
            config.depth.imagenet_input = imagenet.is_some() && config.depth.imagenet_weights_normalise();
            let mut model = config.init(&device);
            let mut mode = "init";
            if let Some(path) = imagenet {
                for line in import_imagenet(&mut model, path)? {
                    eprintln!("imported {}: {line}", path.display());
                }
                mode = "init-imagenet";
            }
            save_checkpoint(out, &model, &CheckpointMeta::new(config, mode, 0))?;
            eprintln!("wrote {}", out.display());
            Ok(())
        }
        ModelAction::Export { checkpoint, format: ExportFormat::Onnx, out, reference_images, reference_snippets } => {
            let images = match reference_images {
                Some(dir) => ReferenceImages::Folder(dir.clone()),
                None => ReferenceImages::Synthetic,
            };
            let summary = export_onnx(checkpoint, out, &images, *reference_snippets)?;
            let mib = |b: usize| b as f64 / (1024.0 * 1024.0);
            eprintln!(
                "wrote {} ({:.1} MiB), {} ({:.1} MiB) and a reference set of {} snippets under {}",
                DEPTH_FILE,
                mib(summary.onnx_bytes[0]),
                POSE_FILE,
                mib(summary.onnx_bytes[1]),
                summary.snippets,
                out.display()
            );
            Ok(())
        }
        ModelAction::Verify { files } => {
            for file in files {
                let c = crate::model::verify_checkpoint(file)?;
                let digest = match &c.digest {
                    Some(d) => format!("SHA-256 {d} matches"),
                    None => "no digest recorded (written before digests): the data is unchecked".to_string(),
                };
                println!(
                    "{}: ok: {} tensors, {:.1} MiB; {}; {} model, {}x{}, {}-frame snippets, step {}",
                    file.display(),
                    c.tensors,
                    c.data_bytes as f64 / (1024.0 * 1024.0),
                    digest,
                    c.meta.training_mode,
                    c.meta.model.width,
                    c.meta.model.height,
                    c.meta.model.snippet_len,
                    c.meta.step
                );
            }
            Ok(())
        }
    }
}
