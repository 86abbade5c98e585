//! Video decoding through an `ffmpeg` executable.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// File extensions read as videos.
pub const VIDEO_EXTENSIONS: [&str; 5] = ["mp4", "avi", "mov", "mkv", "webm"];

/// Whether `path` names a video file (by extension).
pub fn is_video(path: &Path) -> bool {
    path.extension().and_then(|e| e.to_str()).is_some_and(|e| VIDEO_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
}

/// Decodes every `step`-th frame of a video into PNGs in `dir` with the `ffmpeg`
/// executable (no Rust crate decodes the common codecs without system libraries).
pub fn extract_video_frames(video: &Path, step: usize, dir: &Path) -> Result<Vec<PathBuf>> {
    if !video.is_file() {
        return Err(Error::io(video, std::io::Error::new(std::io::ErrorKind::NotFound, "no such video")));
    }
    let filter = format!("select=not(mod(n\\,{step}))");
    let output = std::process::Command::new("ffmpeg")
        .args(["-nostdin", "-loglevel", "error", "-i"])
        .arg(video)
        .args(["-vf", &filter, "-vsync", "vfr"])
        .arg(dir.join("%06d.png"))
        .output()
        .map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => Error::format(
                video,
                "decoding video needs an `ffmpeg` executable on the PATH (e.g. `apt-get install ffmpeg`); or pass a folder of frames",
            ),
            _ => Error::io(video, e),
        })?;
    if !output.status.success() {
        return Err(Error::format(video, format!("ffmpeg failed: {}", String::from_utf8_lossy(&output.stderr).trim())));
    }
    super::list_files(dir, &["png"]).map_err(|_| Error::format(video, "ffmpeg decoded no frames"))
}
