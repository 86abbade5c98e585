//! `indoor-geonet synth`: render a synthetic indoor sequence with exact ground truth.

use std::path::PathBuf;

use crate::data::synth::{SceneKind, SynthConfig, SynthSequence};
use crate::error::Result;

/// Arguments of `indoor-geonet synth`.
#[derive(Debug, clap::Args)]
pub struct SynthArgs {
    /// Output folder; receives the TUM RGB-D layout (rgb/, depth/, rgb.txt, depth.txt,
    /// groundtruth.txt, calibration.txt).
    #[arg(long)]
    pub out: PathBuf,
    /// Number of frames.
    #[arg(long, default_value_t = 300)]
    pub frames: usize,
    /// Seed of the scene layout, textures and trajectory (same seed, same sequence).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Image width, pixels.
    #[arg(long, default_value_t = 256)]
    pub width: usize,
    /// Image height, pixels.
    #[arg(long, default_value_t = 144)]
    pub height: usize,
    /// Scene kind: `corridor` (a ring corridor with turns) or `room` (a furnished room).
    #[arg(long, default_value = "corridor")]
    pub scene: SceneKind,
    /// Frame rate, Hz: timestamps are index / fps seconds.
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    /// Horizontal field of view, degrees (square pixels, principal point at the centre).
    #[arg(long, default_value_t = 65.0)]
    pub hfov_deg: f64,
    /// Anti-aliasing: samples x samples colour rays per pixel.
    #[arg(long, default_value_t = 2)]
    pub samples: usize,
}

/// Runs `indoor-geonet synth`.
pub fn run(args: &SynthArgs) -> Result<()> {
    let start = std::time::Instant::now();
    // Rendering over a recording would mix its frames with the new ones.
    let existing = args.out.join("rgb.txt");
    if existing.exists() {
        return Err(crate::Error::io(
            &existing,
            std::io::Error::new(std::io::ErrorKind::AlreadyExists, "already holds a recording: remove the folder or choose another --out"),
        ));
    }
    let config = SynthConfig {
        frames: args.frames,
        width: args.width,
        height: args.height,
        seed: args.seed,
        scene: args.scene,
        fps: args.fps,
        hfov_deg: args.hfov_deg,
        samples: args.samples,
    };
    let seq = SynthSequence::new(config)?;
    seq.write_tum(&args.out, true)?;
    let k = seq.intrinsics();
    eprintln!(
        "wrote {} frames of {}x{} ({} scene, seed {}, fx {:.2}) to {} in {:.1} s",
        args.frames,
        args.width,
        args.height,
        args.scene,
        args.seed,
        k.fx,
        args.out.display(),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}
