//! The `indoor-geonet` command line: argument parsing and the subcommands.
//!
//! Each subcommand lives in its own file with its arguments (documented once, where
//! they are defined) and a `run` function; the binary only parses and reports errors.

mod bench;
mod demo;
mod diagnose;
mod eval;
mod experiment;
mod model;
mod odometry;
mod predict;
mod prepare;
mod report;
mod synth;
mod train;
mod warp;

use clap::{Parser, Subcommand};

pub use crate::data::InputFormat;
pub use model::{ArchArgs, ModelAction, ModelArgs};
pub use prepare::PrepareArgs;
pub use synth::SynthArgs;
pub use warp::WarpArgs;

/// Depth and camera motion from indoor video (Indoor GeoNet).
#[derive(Debug, Parser)]
#[command(name = "indoor-geonet", version, about, long_about = None)]
pub struct Cli {
    /// The command to run.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Synthesise a reference view from a neighbour image, the reference depth and the
    /// relative pose (rigid view synthesis, the geometry that training uses).
    Warp(WarpArgs),
    /// Inspect networks and checkpoints, or write a freshly initialised checkpoint.
    Model(ModelArgs),
    /// Render a synthetic indoor sequence (corridor or room) with exact depth, poses and
    /// intrinsics, in the TUM RGB-D layout.
    Synth(SynthArgs),
    /// Cut recordings (TUM RGB-D, 7-Scenes, image folders) into training snippets in the
    /// GeoNet / SfMLearner layout.
    Prepare(PrepareArgs),
    /// Train DepthNet and PoseNet (unsupervised or weakly supervised) on prepared snippets.
    Train(train::TrainArgs),
    /// The main job on built-in data: synthesise indoor sequences, train an unsupervised
    /// and a weakly supervised model, evaluate both, write a report.
    Demo(demo::DemoArgs),
    /// Why self-supervision does or does not teach depth: the loss landscape at the
    /// recorded depth and poses, and short fits with one half of the problem given.
    Diagnose(diagnose::DiagnoseArgs),
    /// Score depth maps (Eigen metrics) or snippet trajectories (ATE) stored in files.
    Eval(eval::EvalArgs),
    /// The recommended CPU recipe on your recordings: prepare training and test
    /// recordings, score the constant-depth baseline, train UnSup, WSup (from UnSup) and a
    /// supervised-only model, write the report and metrics.json.
    Experiment(experiment::ExperimentArgs),
    /// Depth maps (.npy, 16-bit PNG, colour-mapped PNG) and point clouds (PLY) from images.
    Predict(predict::PredictArgs),
    /// A camera trajectory from a frame sequence by chaining PoseNet's relative poses
    /// (TUM and KITTI formats, a top-down plot, ATE/RPE against ground truth).
    Odometry(odometry::OdometryArgs),
    /// Several checkpoints on several datasets: Markdown and HTML laid out like the paper
    /// (Tables 1 and 2, Figures 1 and 2).
    Report(report::ReportArgs),
    /// Time the benchmark cases (inference, loss layer, training step) with peak memory.
    Bench(bench::BenchArgs),
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> crate::Result<()> {
    match cli.command {
        Command::Warp(args) => warp::run(&args),
        Command::Synth(args) => synth::run(&args),
        Command::Prepare(args) => prepare::run(&args),
        Command::Model(args) => model::run(&args),
        Command::Train(args) => train::run(&args),
        Command::Demo(args) => demo::run(&args),
        Command::Diagnose(args) => diagnose::run(&args),
        Command::Eval(args) => eval::run(&args),
        Command::Experiment(args) => experiment::run(&args),
        Command::Predict(args) => predict::run(&args),
        Command::Odometry(args) => odometry::run(&args),
        Command::Report(args) => report::run(&args),
        Command::Bench(args) => bench::run(&args),
    }
}

/// The checkpoint at `path` as an inference network at `precision` (batch norms folded,
/// bf16 weights for `bf16`), with a note when `bf16` cannot run on the bf16 units here.
pub(crate) fn load_inference_model(
    path: &std::path::Path,
    device: &burn::tensor::Device,
    precision: crate::model::Precision,
) -> crate::Result<(crate::model::GeoNetModel, crate::model::CheckpointMeta)> {
    use burn::module::Module;
    let (model, meta) = crate::model::load_checkpoint(path, device, None)?;
    if precision == crate::model::Precision::Bf16 && !crate::model::bf16_available() {
        eprintln!(
            "note: --precision bf16: this CPU (or OS, or INDOOR_GEONET_NO_AMX) gives no AMX bf16 units; the convolutions run in f32 on bf16-rounded weights, slower than --precision f32"
        );
    }
    Ok((model.valid().for_inference(precision), meta))
}
