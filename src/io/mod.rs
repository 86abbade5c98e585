//! File codecs: images, depth maps, atomic writes. Units are converted here and nowhere
//! else: depth leaves this module in metres.

mod aliasing;
mod atomic;
mod colormap;
mod complete;
mod depth;
mod digest;
mod image;
mod listing;
mod plot;
mod ply;
#[cfg(feature = "rerun")]
pub mod recording;
#[cfg(not(feature = "rerun"))]
#[path = "recording_stub.rs"]
pub mod recording;
mod video;

pub use aliasing::{is_inside, refuse_aliased_outputs, refuse_overwriting_inside, same_path};
pub use atomic::{remove_stale_temporaries, write_atomic};
pub use colormap::{ColourMap, colour_range, colourize_depth};
pub use complete::check_complete_image;
pub use depth::{
    DEPTH_PNG_MAX_UNITS, DepthMap, check_units_per_m, is_valid_depth, read_depth, read_depth_npy, read_depth_png, read_depth_png_bytes,
    read_npy_f32, write_depth_npy, write_depth_png, write_npy_f32,
};
pub use digest::sha256_hex;
pub use image::{RgbImage, read_rgb, read_rgb_bytes, write_gray, write_png_bytes, write_rgb};
pub use listing::list_files;
pub use plot::{
    Chart, Series, Stroke, draw_column_titles, render_rgb, render_svg, smoothed, smoothing_window, svg_texts, write_chart, write_charts,
};
pub use ply::write_ply;
pub use video::{VIDEO_EXTENSIONS, extract_video_frames, is_video};
