//! `indoor-geonet predict`: depth maps and point clouds from images.

use std::path::{Path, PathBuf};

use nalgebra::Matrix4;

use super::load_inference_model;
use crate::device::DeviceSpec;
use crate::error::{Error, Result};
use crate::geometry::Intrinsics;
use crate::infer::recording::{View, record_view};
use crate::infer::{ASSUMED_HFOV_DEG, depth_of_image, point_cloud};
use crate::io::recording::Recording;
use crate::io::{
    ColourMap, colour_range, colourize_depth, extract_video_frames, is_video, read_rgb, write_depth_npy, write_depth_png, write_ply,
    write_png_bytes,
};
use crate::model::Precision;

/// What `predict` writes for each image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Output {
    /// `<name>.npy`: float32 [H, W], metres.
    Npy,
    /// `<name>_depth.png`: 16-bit, millimetres.
    Png16,
    /// `<name>_color.png`: colour-mapped depth.
    Color,
    /// `<name>.ply`: coloured point cloud in the camera frame (needs --intrinsics, else
    /// a 60-degree horizontal field of view is assumed).
    Ply,
}

/// Arguments of `indoor-geonet predict`.
#[derive(Debug, clap::Args)]
pub struct PredictArgs {
    /// The model.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// An image (PNG/JPEG), a folder of images, or a video (.mp4, .avi, .mov, .mkv,
    /// .webm; decoded by an `ffmpeg` executable on the PATH).
    #[arg(long)]
    pub input: PathBuf,
    /// Video input: keep every this many-th frame (the authors keep every 5th of RSM
    /// Hallway).
    #[arg(long, default_value_t = 1)]
    pub frame_step: usize,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Outputs to write (comma-separated).
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [Output::Npy, Output::Color])]
    pub outputs: Vec<Output>,
    /// Colour map of `color` outputs.
    #[arg(long, value_enum, default_value = "magma")]
    pub colormap: ColourMap,
    /// Intrinsics "fx fy cx cy" of the input images, for point clouds.
    #[arg(long)]
    pub intrinsics: Option<String>,
    /// Largest depth shown by the colour map and kept in point clouds, metres.
    #[arg(long, default_value_t = 10.0)]
    pub max_depth: f32,
    /// Number format of the convolutions: `bf16` runs them on the CPU's AMX bf16 units
    /// (about 1.8x faster on ResNet-50; results within about 0.1% of f32), where the CPU
    /// has them (else in f32 on bf16-rounded weights, slower).
    #[arg(long, value_enum, default_value = "f32")]
    pub precision: Precision,
    /// The device: cpu (default), wgpu, wgpu:N, wgpu:cpu, cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: DeviceSpec,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Also write a Rerun recording (.rrd): per image the input, the depth with the
    /// camera's pinhole model and the coloured point cloud (needs a build with
    /// `--features rerun`).
    #[arg(long, value_name = "FILE.rrd")]
    pub rerun: Option<PathBuf>,
}

fn list_images(input: &Path) -> Result<Vec<PathBuf>> {
    if input.is_file() {
        return Ok(vec![input.to_path_buf()]);
    }
    crate::io::list_files(input, &["png", "jpg", "jpeg"])
}

/// Runs `indoor-geonet predict`.
pub fn run(args: &PredictArgs) -> Result<()> {
    // Outputs named `<stem>_depth.png` written into the input folder would overwrite
    // (and be read as) images there.
    crate::io::refuse_aliased_outputs(&[("--input", &args.input), ("--checkpoint", &args.checkpoint)], &[("--out", &args.out)])?;
    let (device, device_name) = args.device.open()?;
    eprintln!("device: {device_name}");
    let (model, meta) = load_inference_model(&args.checkpoint, &device, args.precision)?;
    let (mh, mw) = (meta.model.height, meta.model.width);
    let k_given = args.intrinsics.as_deref().map(|s| Intrinsics::parse(s, "--intrinsics")).transpose()?;
    if args.frame_step == 0 {
        return Err(Error::invalid("--frame-step", "must be at least 1"));
    }
    if !(args.max_depth.is_finite() && args.max_depth > 0.0) {
        return Err(Error::invalid("--max-depth", format!("must be a positive number of metres, found {}", args.max_depth)));
    }
    let frames_dir = tempfile::tempdir().map_err(|e| Error::io(std::env::temp_dir(), e))?;
    let images = if is_video(&args.input) {
        let frames = extract_video_frames(&args.input, args.frame_step, frames_dir.path())?;
        eprintln!("decoded {} frames of {}", frames.len(), args.input.display());
        frames
    } else {
        list_images(&args.input)?
    };
    std::fs::create_dir_all(&args.out).map_err(|e| Error::io(&args.out, e))?;
    let rec = args.rerun.as_deref().map(|p| Recording::create(p, "indoor-geonet predict", "image")).transpose()?;
    let bar = (!args.quiet).then(|| indicatif::ProgressBar::new(images.len() as u64));
    for (step, path) in images.iter().enumerate() {
        let img = read_rgb(path)?;
        let (h, w) = (img.height, img.width);
        let warn = |msg: String| match &bar {
            Some(bar) => bar.println(format!("warning: {msg}")),
            None => eprintln!("warning: {msg}"),
        };
        if img.data.first().is_none_or(|v0| img.data.iter().all(|v| v == v0)) {
            warn(format!(
                "{}: every pixel has the same value (an empty or black frame): its depth map says nothing of the scene",
                path.display()
            ));
        }
        let depth = depth_of_image(&model, &img, [mh, mw], &device);
        let stem = path.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_else(|| "image".into());
        let stem = if is_video(&args.input) { format!("frame{stem}") } else { stem };
        for output in &args.outputs {
            match output {
                Output::Npy => write_depth_npy(&args.out.join(format!("{stem}.npy")), &depth)?,
                Output::Png16 => {
                    let file = args.out.join(format!("{stem}_depth.png"));
                    let beyond = write_depth_png(&file, &depth, 1000.0)?;
                    if beyond > 0 {
                        warn(format!(
                            "{}: {beyond} pixels predicted beyond 65.535 m, written as 0 (no depth); use --outputs npy",
                            file.display()
                        ));
                    }
                }
                Output::Color => {
                    let (lo, hi) = colour_range(&depth.data_m, args.max_depth);
                    let rgb = colourize_depth(&depth.data_m, lo, hi, args.colormap);
                    write_png_bytes(&args.out.join(format!("{stem}_color.png")), &rgb, w, h, 3)?;
                }
                Output::Ply => {
                    let k = k_given.unwrap_or_else(|| Intrinsics::from_hfov(w, h, ASSUMED_HFOV_DEG));
                    let cloud = point_cloud(&depth, &img, &k, args.max_depth);
                    write_ply(&args.out.join(format!("{stem}.ply")), &cloud.points, &cloud.colours)?;
                }
            }
        }
        if let Some(rec) = &rec {
            let k = k_given.unwrap_or_else(|| Intrinsics::from_hfov(w, h, ASSUMED_HFOV_DEG));
            let view = View { image: &img, depth: &depth, ground_truth: None, intrinsics: &k, world_from_cam: Matrix4::identity() };
            record_view(rec, step, &view, args.max_depth)?;
        }
        if let Some(b) = &bar {
            b.inc(1);
        }
    }
    if let Some(b) = bar {
        b.finish();
    }
    eprintln!("wrote depth for {} image(s) to {}", images.len(), args.out.display());
    if let Some(rec) = rec {
        let path = rec.path().to_path_buf();
        rec.finish()?;
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}
