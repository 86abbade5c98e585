//! indoor-geonet: depth and camera motion from indoor video.
//!
//! An implementation of *Indoor GeoNet: Weakly Supervised Hybrid Learning for Depth and
//! Pose Estimation* on [burn]: GeoNet's DepthNet and PoseNet trained through rigid view
//! synthesis, with weak supervision from RGB-D ground truth. The method is pinned down in
//! the project's SPEC; the conventions (axes, units, transform directions) are stated
//! once in [`geometry`].

#![deny(missing_docs)]
// Hand-written kernels live in `cpu`, the one module allowed `unsafe` (its own
// `#![allow(unsafe_code)]`); everything else is safe Rust (`[lints.rust]` in Cargo.toml
// denies it for every target).

pub mod bench;
pub mod cli;
pub mod cpu;
pub mod data;
pub mod demo;
pub mod device;
pub mod diagnose;
pub mod error;
pub mod eval;
pub mod experiment;
pub mod export;
pub mod geometry;
pub mod infer;
pub mod io;
pub mod loss;
pub mod model;
pub mod recipe;
pub mod report;
pub mod stop;
pub mod switches;
pub mod train;

#[cfg(test)]
pub(crate) mod test_util;

pub use error::{Error, Result};
