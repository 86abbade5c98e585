//! `indoor-geonet prepare`: recordings to GeoNet / SfMLearner training snippets.

use std::path::PathBuf;

use super::shared::SnippetArgs;
use crate::data::{
    FrameLists, FrameRange, InputFormat, InputOptions, PrepareConfig, StrideSetting, prepare_inputs, read_frame_list, write_kitti_test_set,
};
use crate::error::{Error, Result};
use crate::geometry::Intrinsics;

/// Arguments of `indoor-geonet prepare`.
#[derive(Debug, clap::Args)]
pub struct PrepareArgs {
    /// A recording folder, or a folder of recording folders; repeat for more.
    #[arg(long, required_unless_present = "verify")]
    pub input: Vec<PathBuf>,
    /// Instead of preparing, check the prepared dataset at --out: every snippet file
    /// against the SHA-256 its `manifest.sha256` records (a file changed, cut or lost
    /// since `prepare` wrote it is named).
    #[arg(long)]
    pub verify: bool,
    /// The dataset format of the inputs.
    #[arg(long, value_enum, default_value_t = InputFormat::Auto)]
    pub format: InputFormat,
    /// Output folder for the snippets, train.txt, val.txt and snippets.json. Re-running
    /// with the same settings resumes: complete snippets are not rewritten.
    #[arg(long)]
    pub out: PathBuf,
    /// How the recordings are cut into snippets.
    #[command(flatten)]
    pub snippet: SnippetArgs,
    /// With --min-baseline: search at most this many frames per neighbour step.
    #[arg(long, default_value_t = 60)]
    pub max_gap: usize,
    /// Source frames between the reference frames of consecutive snippets.
    #[arg(long, default_value_t = 1)]
    pub step: usize,
    /// Output frame height, pixels (default 144; 128 when every input is KITTI, as
    /// GeoNet prepares it).
    #[arg(long)]
    pub height: Option<usize>,
    /// Output frame width, pixels (default 256; 416 when every input is KITTI).
    #[arg(long)]
    pub width: Option<usize>,
    /// Fraction of each sequence's snippets, from its end, listed in val.txt.
    #[arg(long, default_value_t = 0.1)]
    pub val_fraction: f64,
    /// Put these sequences (by output name) entirely in val.txt; repeat or comma-separate.
    #[arg(long, value_delimiter = ',')]
    pub val_sequence: Vec<String>,
    /// Drop static snippets (by pose when all poses are known, else photometrically).
    #[arg(long)]
    pub drop_static: bool,
    /// Photometric static test: mean |reference - neighbour| in [0, 1] units below this.
    #[arg(long, default_value_t = 0.01)]
    pub static_max_diff: f64,
    /// Pose static test: every neighbour closer than this to the reference, metres ...
    #[arg(long, default_value_t = 0.01)]
    pub static_max_translation_m: f64,
    /// ... and rotated by less than this, degrees.
    #[arg(long, default_value_t = 0.5)]
    pub static_max_rotation_deg: f64,
    /// The dataset's depth range, metres (default: 80 for KITTI, 10 otherwise).
    /// Recorded in snippets.json: validation during training scores depth up to it,
    /// and beyond 65 m the depth strips switch from millimetres to KITTI's 1/256 m.
    #[arg(long)]
    pub max_depth: Option<f64>,
    /// Intrinsics "fx fy cx cy" of the input images, pixels; overrides calibration files
    /// and dataset defaults.
    #[arg(long)]
    pub intrinsics: Option<String>,
    /// MobileRGBD: the calibration TOML (intrinsics of both cameras, depth-to-colour
    /// extrinsics, mounting on the robot; see docs/data.md).
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Folder format: folder of depth maps matched to the images by file stem (16-bit PNG
    /// or float32 .npy in metres).
    #[arg(long)]
    pub depth_dir: Option<PathBuf>,
    /// Folder format: units per metre of 16-bit depth PNGs (1000 = millimetres).
    #[arg(long, default_value_t = 1000.0)]
    pub depth_scale: f64,
    /// Folder format: camera-to-world poses, one line per image (TUM line, 3x4 or 4x4
    /// row-major).
    #[arg(long)]
    pub poses: Option<PathBuf>,
    /// Folder and video formats: frame rate for the timestamps, Hz (of the video, before
    /// --frame-step).
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    /// KITTI raw: instead of training snippets, write the evaluation set of these frames
    /// (e.g. the Eigen test split's `test_files_eigen.txt`): `<out>/images/`, velodyne
    /// ground truth in `<out>/gt/` (16-bit PNG, 256 units per metre) and
    /// `<out>/test_files.txt`. `--input` is the KITTI raw root (the date folders).
    #[arg(long)]
    pub test_files: Option<PathBuf>,
    /// Leave out every recording (drive) that has a frame in this list: the test drives
    /// of the Eigen split are not trained on (SfMLearner's and GeoNet's protocol).
    #[arg(long)]
    pub exclude_drives_of: Option<PathBuf>,
    /// Remove these frames before cutting snippets (SfMLearner's `static_frames.txt`).
    #[arg(long)]
    pub static_frames: Option<PathBuf>,
    /// Keep only the frames at these positions of each recording, `START:END` (0-based,
    /// END excluded, either side may be empty), e.g. `0:200` to train on a recording's
    /// first 200 frames and `200:` to test on the rest.
    #[arg(long, value_name = "START:END")]
    pub frames: Option<FrameRange>,
    /// Video format: keep every this many-th frame (the authors keep every 5th of RSM
    /// Hallway).
    #[arg(long, default_value_t = 5)]
    pub frame_step: usize,
}

impl PrepareArgs {
    /// The inputs as the library's options (videos decoded into `<out>/frames`).
    pub fn input_options(&self) -> Result<InputOptions> {
        crate::io::check_units_per_m("--depth-scale", self.depth_scale)?;
        Ok(InputOptions {
            paths: self.input.clone(),
            format: self.format,
            intrinsics: self.intrinsics.as_deref().map(|t| Intrinsics::parse(t, "--intrinsics")).transpose()?,
            calibration: self.calibration.clone(),
            depth_dir: self.depth_dir.clone(),
            depth_units_per_m: self.depth_scale,
            poses: self.poses.clone(),
            fps: self.fps,
            frame_step: self.frame_step,
            frames_dir: self.out.join("frames"),
        })
    }

    /// The frame lists and range.
    pub fn frame_lists(&self) -> FrameLists {
        FrameLists {
            exclude_drives_of: self.exclude_drives_of.clone(),
            static_frames: self.static_frames.clone(),
            frames: self.frames.clone(),
        }
    }

    /// The snippet options, with KITTI's defaults (128x416, 80 m) where `kitti`.
    pub fn prepare_config(&self, kitti: bool) -> PrepareConfig {
        let defaults = PrepareConfig::for_dataset(&self.out, kitti);
        PrepareConfig {
            snippet_len: self.snippet.snippet_len,
            stride: match self.snippet.stride {
                StrideSetting::Frames(n) => n,
                StrideSetting::Auto => 1,
            },
            min_baseline_m: self.snippet.min_baseline,
            max_gap: self.max_gap,
            step: self.step,
            height: self.height.unwrap_or(defaults.height),
            width: self.width.unwrap_or(defaults.width),
            val_fraction: self.val_fraction,
            val_sequences: self.val_sequence.clone(),
            drop_static: self.drop_static,
            static_max_diff: self.static_max_diff,
            static_max_translation_m: self.static_max_translation_m,
            static_max_rotation_deg: self.static_max_rotation_deg,
            max_depth_m: self.max_depth.unwrap_or(defaults.max_depth_m),
            progress: true,
            ..defaults
        }
    }
}

/// Runs `indoor-geonet prepare`.
pub fn run(args: &PrepareArgs) -> Result<()> {
    prepare(args).map(|_| ())
}

/// `indoor-geonet prepare` as a job: what [`run`] does, returning the summary of the
/// snippets cut (`None` for `--verify` and `--test-files`, which cut none).
pub fn prepare(args: &PrepareArgs) -> Result<Option<crate::data::PrepareSummary>> {
    let start = std::time::Instant::now();
    if args.verify {
        let Some(manifest) = crate::data::Manifest::read(&args.out)? else {
            return Err(Error::format(
                &args.out,
                format!(
                    "no {} here: not a prepared dataset, or one prepared before manifests (re-run prepare into it to write one)",
                    crate::data::MANIFEST_FILE
                ),
            ));
        };
        let n = manifest.verify(&args.out)?;
        println!("{}: ok: {n} snippet files match {}", args.out.display(), crate::data::MANIFEST_FILE);
        return Ok(None);
    }
    let inputs: Vec<(&str, &std::path::Path)> = args.input.iter().map(|p| ("--input", p.as_path())).collect();
    crate::io::refuse_aliased_outputs(&inputs, &[("--out", &args.out)])?;
    if let Some(list) = &args.test_files {
        let [root] = args.input.as_slice() else {
            return Err(Error::invalid("--input", "with --test-files, give one --input: the KITTI raw root holding the date folders"));
        };
        let frames = read_frame_list(list)?;
        let n = write_kitti_test_set(root, &frames, &args.out, true)?;
        eprintln!(
            "wrote {n} test frames with velodyne ground truth into {} in {:.1} s; next:\n  \
             indoor-geonet predict --checkpoint CKPT --input {0}/images --out PRED --outputs npy\n  \
             indoor-geonet eval depth --pred PRED --gt {0}/gt --png-scale 256 --crop garg --scaling median --max-depth 80",
            args.out.display(),
            start.elapsed().as_secs_f64()
        );
        return Ok(None);
    }
    let inputs = args.input_options()?;
    let config = args.prepare_config(inputs.all_kitti());
    let (s, _) = prepare_inputs(&inputs, &args.frame_lists(), &config, args.snippet.stride, args.snippet.target_parallax)?;
    eprintln!(
        "prepared {} sequence(s) into {} in {:.1} s: {s}; depth range {} m",
        s.sequences,
        args.out.display(),
        start.elapsed().as_secs_f64(),
        config.max_depth_m
    );
    Ok(Some(s))
}
