//! Depth maps and point clouds for images, folders and videos: `indoor-geonet predict`'s
//! pipeline (load the model, decode the input, DepthNet on every image, the writers).

use std::path::{Path, PathBuf};

use nalgebra::Matrix4;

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
use crate::model::{CheckpointMeta, GeoNetModel, Precision};

/// A file [`predict_images`] writes for each image, named after the image's stem (video
/// frames `frame<N>`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DepthOutput {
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

/// What [`predict_images`] reads and writes.
#[derive(Debug, Clone)]
pub struct PredictOptions {
    /// The checkpoint.
    pub checkpoint: PathBuf,
    /// An image (PNG/JPEG), a folder of images, or a video (decoded by `ffmpeg`).
    pub input: PathBuf,
    /// Video input: keep every this many-th frame (at least 1).
    pub frame_step: usize,
    /// Output folder (created).
    pub out: PathBuf,
    /// The files written for each image.
    pub outputs: Vec<DepthOutput>,
    /// Colour map of [`DepthOutput::Color`].
    pub colormap: ColourMap,
    /// Intrinsics of the input images (pixels), for point clouds and the recording;
    /// `None`: a horizontal field of view of [`ASSUMED_HFOV_DEG`].
    pub intrinsics: Option<Intrinsics>,
    /// Largest depth shown by the colour map and kept in point clouds, metres.
    pub max_depth_m: f32,
    /// Number format of the convolutions.
    pub precision: Precision,
    /// The device.
    pub device: DeviceSpec,
    /// No progress bar.
    pub quiet: bool,
    /// Also write a Rerun recording (.rrd) here.
    pub rerun: Option<PathBuf>,
}

/// The checkpoint at `path` as an inference network at `precision` (batch norms folded,
/// bf16 weights for `bf16`), with a note when `bf16` cannot run on the bf16 units here.
pub fn load_inference_model(path: &Path, device: &burn::tensor::Device, precision: Precision) -> Result<(GeoNetModel, CheckpointMeta)> {
    use burn::module::Module;
    let (model, meta) = crate::model::load_checkpoint(path, device, None)?;
    if precision == Precision::Bf16 && !crate::model::bf16_available() {
        eprintln!(
            "note: --precision bf16: this CPU (or OS, or INDOOR_GEONET_NO_AMX) gives no AMX bf16 units; the convolutions run in f32 on bf16-rounded weights, slower than --precision f32"
        );
    }
    Ok((model.valid().for_inference(precision), meta))
}

/// The images of `input`: the file itself, or the folder's PNG and JPEG files in order.
fn list_images(input: &Path) -> Result<Vec<PathBuf>> {
    if input.is_file() {
        return Ok(vec![input.to_path_buf()]);
    }
    crate::io::list_files(input, &["png", "jpg", "jpeg"])
}

/// DepthNet's depth for every image of `options.input`, written as `options.outputs`
/// into `options.out` (and a Rerun recording where asked), with a progress bar and a
/// warning for a flat (empty or black) image or depth beyond the 16-bit PNG's range.
/// Returns the number of images.
pub fn predict_images(options: &PredictOptions) -> Result<usize> {
    // Outputs named `<stem>_depth.png` written into the input folder would overwrite
    // (and be read as) images there.
    crate::io::refuse_aliased_outputs(&[("--input", &options.input), ("--checkpoint", &options.checkpoint)], &[("--out", &options.out)])?;
    if options.frame_step == 0 {
        return Err(Error::invalid("--frame-step", "must be at least 1"));
    }
    if !(options.max_depth_m.is_finite() && options.max_depth_m > 0.0) {
        return Err(Error::invalid("--max-depth", format!("must be a positive number of metres, found {}", options.max_depth_m)));
    }
    let (device, device_name) = options.device.open()?;
    eprintln!("device: {device_name}");
    let (model, meta) = load_inference_model(&options.checkpoint, &device, options.precision)?;
    let (mh, mw) = (meta.model.height, meta.model.width);
    let frames_dir = tempfile::tempdir().map_err(|e| Error::io(std::env::temp_dir(), e))?;
    let video = is_video(&options.input);
    let images = if video {
        let frames = extract_video_frames(&options.input, options.frame_step, frames_dir.path())?;
        eprintln!("decoded {} frames of {}", frames.len(), options.input.display());
        frames
    } else {
        list_images(&options.input)?
    };
    std::fs::create_dir_all(&options.out).map_err(|e| Error::io(&options.out, e))?;
    let rec = options.rerun.as_deref().map(|p| Recording::create(p, "indoor-geonet predict", "image")).transpose()?;
    let bar = (!options.quiet).then(|| indicatif::ProgressBar::new(images.len() as u64));
    let warn = |msg: String| match &bar {
        Some(bar) => bar.println(format!("warning: {msg}")),
        None => eprintln!("warning: {msg}"),
    };
    for (step, path) in images.iter().enumerate() {
        let img = read_rgb(path)?;
        if img.data.first().is_none_or(|v0| img.data.iter().all(|v| v == v0)) {
            warn(format!(
                "{}: every pixel has the same value (an empty or black frame): its depth map says nothing of the scene",
                path.display()
            ));
        }
        let depth = depth_of_image(&model, &img, [mh, mw], &device);
        let stem = path.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_else(|| "image".into());
        let stem = if video { format!("frame{stem}") } else { stem };
        let k = options.intrinsics.unwrap_or_else(|| Intrinsics::from_hfov(img.width, img.height, ASSUMED_HFOV_DEG));
        for output in &options.outputs {
            write_output(*output, &stem, &depth, &img, &k, options, &warn)?;
        }
        if let Some(rec) = &rec {
            let view = View { image: &img, depth: &depth, ground_truth: None, intrinsics: &k, world_from_cam: Matrix4::identity() };
            record_view(rec, step, &view, options.max_depth_m)?;
        }
        if let Some(b) = &bar {
            b.inc(1);
        }
    }
    if let Some(b) = bar {
        b.finish();
    }
    eprintln!("wrote depth for {} image(s) to {}", images.len(), options.out.display());
    if let Some(rec) = rec {
        let path = rec.path().to_path_buf();
        rec.finish()?;
        eprintln!("wrote {}", path.display());
    }
    Ok(images.len())
}

/// Writes one of an image's outputs into `options.out`.
fn write_output(
    output: DepthOutput,
    stem: &str,
    depth: &crate::io::DepthMap,
    img: &crate::io::RgbImage,
    k: &Intrinsics,
    options: &PredictOptions,
    warn: &dyn Fn(String),
) -> Result<()> {
    let out = &options.out;
    match output {
        DepthOutput::Npy => write_depth_npy(&out.join(format!("{stem}.npy")), depth),
        DepthOutput::Png16 => {
            let file = out.join(format!("{stem}_depth.png"));
            let beyond = write_depth_png(&file, depth, 1000.0)?;
            if beyond > 0 {
                warn(format!("{}: {beyond} pixels predicted beyond 65.535 m, written as 0 (no depth); use --outputs npy", file.display()));
            }
            Ok(())
        }
        DepthOutput::Color => {
            let (lo, hi) = colour_range(&depth.data_m, options.max_depth_m);
            let rgb = colourize_depth(&depth.data_m, lo, hi, options.colormap);
            write_png_bytes(&out.join(format!("{stem}_color.png")), &rgb, img.width, img.height, 3)
        }
        DepthOutput::Ply => {
            let cloud = point_cloud(depth, img, k, options.max_depth_m);
            write_ply(&out.join(format!("{stem}.ply")), &cloud.points, &cloud.colours)
        }
    }
}
