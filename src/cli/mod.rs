//! The `indoor-geonet` command line: argument parsing and the subcommands.
//!
//! Each subcommand lives in its own file with its arguments (documented once, where
//! they are defined) and a `run` function; the binary only parses and reports errors.

mod model;
mod warp;

use clap::{Parser, Subcommand};

pub use model::{ArchArgs, ModelAction, ModelArgs};
pub use warp::{WarpArgs, synthesize_view};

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
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> crate::Result<()> {
    match cli.command {
        Command::Warp(args) => warp::run(&args),
        Command::Model(args) => model::run(&args),
    }
}
