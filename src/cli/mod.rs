//! The `indoor-geonet` command line: argument parsing and the subcommands.
//!
//! Each subcommand lives in its own file with its arguments (documented once, where
//! they are defined) and a `run` function; the binary only parses and reports errors.

mod bench;
mod demo;
mod diagnose;
mod eval;
pub mod experiment;
mod model;
mod odometry;
mod predict;
pub mod prepare;
mod report;
mod shared;
mod synth;
mod train;
mod warp;

use clap::{Parser, Subcommand};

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
    Warp(warp::WarpArgs),
    /// Inspect networks and checkpoints, or write a freshly initialised checkpoint.
    Model(model::ModelArgs),
    /// Render a synthetic indoor sequence (corridor or room) with exact depth, poses and
    /// intrinsics, in the TUM RGB-D layout.
    Synth(synth::SynthArgs),
    /// Cut recordings (TUM RGB-D, 7-Scenes, image folders) into training snippets in the
    /// GeoNet / SfMLearner layout.
    Prepare(prepare::PrepareArgs),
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

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    /// clap's own consistency checks over every subcommand: unique argument ids (a
    /// flattened group's field named like a command's own option fails here, not at a
    /// user's first run), defaults that parse, valid value names.
    #[test]
    fn the_command_line_definition_is_consistent() {
        super::Cli::command().debug_assert();
    }

    /// `demo` and `experiment` take `--devices` as an override of every run's
    /// configuration, before the user's own `--set`s.
    #[test]
    fn demo_and_experiment_train_over_the_devices_given() {
        use super::{Cli, Command};
        use clap::Parser;
        let parse = |args: &[&str]| Cli::try_parse_from(std::iter::once("indoor-geonet").chain(args.iter().copied())).unwrap();
        let Command::Demo(d) = parse(&["demo", "--devices", "cpu,wgpu:cpu"]).command else { panic!("demo") };
        assert_eq!(d.devices.as_override().as_deref(), Some(r#"devices=["cpu", "wgpu:cpu"]"#));
        let Command::Experiment(e) =
            parse(&["experiment", "--train", "a", "--test", "b", "--out", "c", "--devices", "wgpu:0,wgpu:1", "--set", "seed=3"]).command
        else {
            panic!("experiment")
        };
        assert_eq!(super::experiment::experiment_overrides(&e), vec![r#"devices=["wgpu:0", "wgpu:1"]"#.to_string(), "seed=3".into()]);
        let Command::Demo(d) = parse(&["demo"]).command else { panic!("demo") };
        assert!(d.devices.as_override().is_none());
    }

    /// `prepare` and `experiment` share their snippet options with their own defaults:
    /// the paper's 5 frames at stride 1, and the recipe's 3 frames at a measured stride.
    #[test]
    fn the_snippet_options_keep_each_command_s_defaults() {
        use super::{Cli, Command};
        use crate::data::StrideSetting;
        use clap::Parser;
        let parse = |args: &[&str]| Cli::try_parse_from(std::iter::once("indoor-geonet").chain(args.iter().copied())).unwrap();
        let Command::Prepare(p) = parse(&["prepare", "--input", "a", "--out", "b"]).command else { panic!("prepare") };
        assert_eq!((p.snippet.snippet_len, p.snippet.stride), (5, StrideSetting::Frames(1)));
        let Command::Experiment(e) = parse(&["experiment", "--train", "a", "--test", "b", "--out", "c"]).command else {
            panic!("experiment")
        };
        let recipe = crate::experiment::ExperimentRecipe::default();
        assert_eq!((e.snippet.snippet_len, e.snippet.stride), (recipe.snippet_len, StrideSetting::Auto));
        let Command::Experiment(e) =
            parse(&["experiment", "--train", "a", "--test", "b", "--out", "c", "--seq-len", "5", "--stride", "4"]).command
        else {
            panic!("experiment")
        };
        assert_eq!((e.snippet.snippet_len, e.snippet.stride), (5, StrideSetting::Frames(4)));
    }
}
