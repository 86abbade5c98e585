//! `indoor-geonet warp`: novel-view synthesis from files.

use std::path::PathBuf;

use crate::error::{Error, Result};
use crate::geometry::Intrinsics;
use crate::infer::synthesize_view;
use crate::io::{read_depth, read_rgb, write_gray, write_rgb};

/// Arguments of `indoor-geonet warp`.
#[derive(Debug, clap::Args)]
pub struct WarpArgs {
    /// The neighbour (source) image S, PNG or JPEG.
    #[arg(long)]
    pub source: PathBuf,
    /// The reference view's depth D: float32 `.npy` [H, W] in metres, or a 16-bit PNG
    /// (see --depth-scale). 0 or non-finite = no depth (written black and invalid).
    #[arg(long)]
    pub depth: PathBuf,
    /// Units per metre of a 16-bit PNG depth map (1000 = millimetres, 5000 = TUM RGB-D).
    #[arg(long, default_value_t = 1000.0)]
    pub depth_scale: f64,
    /// The relative pose T_{r->s} (reference camera to source camera) as
    /// "tx ty tz rx ry rz": metres and radians, R = Rx Ry Rz.
    #[arg(long, allow_hyphen_values = true)]
    pub pose: String,
    /// The reference intrinsics "fx fy cx cy" in pixels of the depth map (the source
    /// image is assumed to come from the same camera).
    #[arg(long)]
    pub intrinsics: String,
    /// Where to write the synthesised reference view (8-bit RGB PNG, size of D; invalid
    /// pixels black).
    #[arg(long)]
    pub out: PathBuf,
    /// Also write the validity mask (8-bit PNG, 255 valid, 0 invalid).
    #[arg(long)]
    pub mask: Option<PathBuf>,
}

/// Parses a pose vector "tx ty tz rx ry rz".
pub fn parse_pose(text: &str, field: &str) -> Result<[f64; 6]> {
    let v = crate::geometry::intrinsics_parse_numbers(text, field)?;
    <[f64; 6]>::try_from(v.as_slice())
        .map_err(|_| Error::invalid(field, format!("expected 6 numbers \"tx ty tz rx ry rz\", found {}: {text:?}", v.len())))
}

/// Runs `indoor-geonet warp`.
pub fn run(args: &WarpArgs) -> Result<()> {
    let k = Intrinsics::parse(&args.intrinsics, "--intrinsics")?;
    let pose = parse_pose(&args.pose, "--pose")?;
    let mut outputs = vec![("--out", args.out.as_path())];
    outputs.extend(args.mask.as_deref().map(|m| ("--mask", m)));
    crate::io::refuse_aliased_outputs(&[("--source", &args.source), ("--depth", &args.depth)], &outputs)?;
    let source = read_rgb(&args.source)?;
    let depth = read_depth(&args.depth, args.depth_scale)?;
    if source.width < 2 || source.height < 2 {
        return Err(Error::format(
            &args.source,
            format!("the source image must be at least 2x2, found {}x{}", source.width, source.height),
        ));
    }
    if !depth.has_valid_pixel() {
        eprintln!("warning: {}: no valid depth pixel (every value 0 or non-finite): the synthesised view is empty", args.depth.display());
    }
    let (image, valid) = synthesize_view(&source, &depth, &pose, &k);
    write_rgb(&args.out, &image, depth.width, depth.height)?;
    if let Some(mask) = &args.mask {
        write_gray(mask, &valid, depth.width, depth.height)?;
    }
    let n_valid = valid.iter().filter(|&&v| v > 0.5).count();
    eprintln!(
        "wrote {} ({}x{}, {:.1}% of pixels valid)",
        args.out.display(),
        depth.width,
        depth.height,
        100.0 * n_valid as f64 / valid.len() as f64
    );
    Ok(())
}
