//! The snippet layout of GeoNet and SfMLearner, read and written.
//!
//! A prepared dataset is a folder with:
//! - `train.txt`, `val.txt`: one snippet per line, `<seq> <id>` (SfMLearner's lists);
//! - `<seq>/<id>.png`: the N frames of the snippet side by side in time order (8-bit
//!   RGB, width N*W, height H); the reference frame is the middle one;
//! - `<seq>/<id>_cam.txt`: the 9 entries of K of one frame (H x W), row-major,
//!   comma-separated on one line (`fx,0.,cx,0.,fy,cy,0.,0.,1.`);
//! - `<seq>/<id>_depth.png` (optional, this project): the ground-truth depth of the N
//!   frames side by side, 16-bit, 0 = no depth, in `snippets.json`'s
//!   `depth_units_per_m` (millimetres for indoor data, KITTI's 1/256 m where the range
//!   passes 65 m);
//! - `<seq>/<id>_pose.txt` (optional, this project): the N camera-to-world poses in
//!   frame order as TUM lines `timestamp tx ty tz qx qy qz qw` (seconds, metres);
//!   `src_from_ref = inverse(world_from_src) * world_from_ref` (see [`src_from_ref`]);
//! - `snippets.json` (this project): [`SnippetMeta`], so that the snippet length need
//!   not be repeated. Folders written by GeoNet's own scripts lack it: pass the length.

use std::path::{Path, PathBuf};

use nalgebra::Matrix4;

use super::pose_text::{format_pose_line, parse_pose_line};
use super::reader::{calibration_of_lines, read_text_lines, text_lines};
use crate::error::{Error, Result};
use crate::geometry::Intrinsics;
use crate::io::{DepthMap, read_depth_png_bytes, read_rgb_bytes, write_atomic, write_depth_png, write_rgb};

/// Units per metre of the snippet depth strips of indoor data (millimetres: up to 65.535
/// m), and of folders without `snippets.json`.
pub const SNIPPET_DEPTH_UNITS_PER_M: f64 = 1000.0;

/// Units per metre of the strips of datasets whose depth range passes 65 m (KITTI's
/// 256: up to 255.99 m, a resolution of 4 mm).
pub const SNIPPET_DEPTH_UNITS_PER_M_FAR: f64 = 256.0;

/// The depth range of indoor datasets (the default of `prepare`), metres.
pub const INDOOR_MAX_DEPTH_M: f64 = 10.0;

/// The depth range of KITTI (the Eigen split's evaluation cap), metres.
pub const KITTI_MAX_DEPTH_M: f64 = 80.0;

/// Units per metre for strips that must hold depths up to `max_depth_m`: millimetres
/// where they fit 16 bits, else 1/256 m.
pub fn depth_units_for_range(max_depth_m: f64) -> f64 {
    if max_depth_m * SNIPPET_DEPTH_UNITS_PER_M <= crate::io::DEPTH_PNG_MAX_UNITS {
        SNIPPET_DEPTH_UNITS_PER_M
    } else {
        SNIPPET_DEPTH_UNITS_PER_M_FAR
    }
}

fn indoor_max_depth() -> f64 {
    INDOOR_MAX_DEPTH_M
}

/// The name of the metadata file at the root of a prepared dataset.
pub const META_FILE: &str = "snippets.json";

/// The files a prepared dataset holds directly in its folder (its snippets lie in one
/// subfolder per sequence).
pub const DATASET_FILES: [&str; 4] = [META_FILE, "train.txt", "val.txt", super::MANIFEST_FILE];

/// What a prepared dataset holds, written by `prepare` as `snippets.json`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SnippetMeta {
    /// Frames per snippet, N (3 or 5).
    pub snippet_len: usize,
    /// Height of one frame, pixels.
    pub height: usize,
    /// Width of one frame, pixels (the strip is N times wider).
    pub width: usize,
    /// Source frames between consecutive snippet frames (1 = consecutive frames); with
    /// `min_baseline_m`, the fewest.
    pub stride: usize,
    /// Neighbours chosen by camera travel, metres per snippet step (`prepare
    /// --min-baseline`); absent for a fixed stride.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_baseline_m: Option<f64>,
    /// Units per metre of the `_depth.png` strips.
    pub depth_units_per_m: f64,
    /// The dataset's depth range, metres: validation during training scores depth up
    /// to it (folders written before it was recorded: the indoor 10 m).
    #[serde(default = "indoor_max_depth")]
    pub max_depth_m: f64,
    /// What `_pose.txt` holds.
    pub pose_convention: String,
}

/// A decoded snippet of N frames.
#[derive(Debug, Clone, PartialEq)]
pub struct Snippet {
    /// Sequence (folder) name.
    pub seq: String,
    /// Snippet id within its sequence (file stem).
    pub id: String,
    /// Height of one frame, pixels.
    pub height: usize,
    /// Width of one frame, pixels.
    pub width: usize,
    /// The frames in time order, each planar RGB in [0, 1]: `[N, 3, H, W]` flattened.
    pub frames: Vec<f32>,
    /// Intrinsics of one frame (H x W), pixels.
    pub intrinsics: Intrinsics,
    /// Ground-truth depth, `[N, H, W]` metres, 0 = none.
    pub depth_m: Option<Vec<f32>>,
    /// Timestamps (seconds) and camera-to-world poses of the N frames, when known.
    pub poses: Option<Vec<(f64, Matrix4<f64>)>>,
}

impl Snippet {
    /// Frames per snippet, N.
    pub fn len(&self) -> usize {
        self.frames.len() / (3 * self.height * self.width)
    }

    /// Always false: a snippet has at least one frame.
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }
}

/// The files of snippet `id` of sequence `seq` under `root`.
#[derive(Debug, Clone, PartialEq)]
pub struct SnippetPaths {
    /// `<seq>/<id>.png`.
    pub image: PathBuf,
    /// `<seq>/<id>_cam.txt`.
    pub cam: PathBuf,
    /// `<seq>/<id>_depth.png`.
    pub depth: PathBuf,
    /// `<seq>/<id>_pose.txt`.
    pub pose: PathBuf,
}

impl SnippetPaths {
    /// The paths of snippet `<seq> <id>` under `root`.
    pub fn new(root: &Path, seq: &str, id: &str) -> Self {
        let dir = root.join(seq);
        Self {
            image: dir.join(format!("{id}.png")),
            cam: dir.join(format!("{id}_cam.txt")),
            depth: dir.join(format!("{id}_depth.png")),
            pose: dir.join(format!("{id}_pose.txt")),
        }
    }
}

/// The relative poses of the neighbours: for each non-middle frame `s` in order,
/// `src_from_ref = inverse(world_from_src) * world_from_ref` (the SPEC's T_{r->s},
/// what PoseNet predicts), from the N camera-to-world poses of a snippet.
pub fn src_from_ref(world_from_cam: &[Matrix4<f64>]) -> Vec<Matrix4<f64>> {
    let r = world_from_cam.len() / 2;
    let world_from_ref = world_from_cam[r];
    world_from_cam
        .iter()
        .enumerate()
        .filter(|(i, _)| *i != r)
        .map(|(_, world_from_src)| rigid_inverse(world_from_src) * world_from_ref)
        .collect()
}

/// Inverse of a rigid transform `[[R, t], [0, 1]]`.
pub fn rigid_inverse(m: &Matrix4<f64>) -> Matrix4<f64> {
    let r_t = m.fixed_view::<3, 3>(0, 0).transpose();
    let t = m.fixed_view::<3, 1>(0, 3).into_owned();
    let mut inv = Matrix4::identity();
    inv.fixed_view_mut::<3, 3>(0, 0).copy_from(&r_t);
    inv.fixed_view_mut::<3, 1>(0, 3).copy_from(&(-(r_t * t)));
    inv
}

/// Writes a snippet's files atomically, the strip image last (its presence marks a
/// complete snippet, see [`is_written`]), its depth strip in `depth_units_per_m`.
/// Returns the number of depth pixels beyond what 16 bits hold in those units, which
/// are written as "no depth" (0) rather than clamped to a wrong value.
pub fn write_snippet(root: &Path, snippet: &Snippet, depth_units_per_m: f64) -> Result<usize> {
    let paths = SnippetPaths::new(root, &snippet.seq, &snippet.id);
    let dir = paths.image.parent().expect("snippet folder");
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let (n, h, w) = (snippet.len(), snippet.height, snippet.width);
    let mut out_of_range = 0;
    if let Some(depth) = &snippet.depth_m {
        let strip = DepthMap { width: n * w, height: h, data_m: to_strip(depth, 1, n, h, w) };
        out_of_range = write_depth_png(&paths.depth, &strip, depth_units_per_m)?;
    }
    if let Some(poses) = &snippet.poses {
        let text: String = poses.iter().map(|(t, m)| format_pose_line(*t, m) + "\n").collect();
        write_atomic(&paths.pose, |f| f.write_all(text.as_bytes()))?;
    }
    let k = snippet.intrinsics.to_row_major();
    let cam = k.iter().map(|v| format!("{v}")).collect::<Vec<_>>().join(",") + "\n";
    write_atomic(&paths.cam, |f| f.write_all(cam.as_bytes()))?;
    write_rgb(&paths.image, &to_strip(&snippet.frames, 3, n, h, w), n * w, h)?;
    Ok(out_of_range)
}

/// Whether snippet `<seq> <id>` is complete under `root`: its image and intrinsics exist.
pub fn is_written(root: &Path, seq: &str, id: &str) -> bool {
    let p = SnippetPaths::new(root, seq, id);
    p.image.is_file() && p.cam.is_file()
}

/// `[N, C, H, W]` frames to one `[C, H, N*W]` strip.
fn to_strip(frames: &[f32], channels: usize, n: usize, h: usize, w: usize) -> Vec<f32> {
    let mut out = vec![0f32; frames.len()];
    for f in 0..n {
        for c in 0..channels {
            for i in 0..h {
                let src = ((f * channels + c) * h + i) * w;
                let dst = (c * h + i) * n * w + f * w;
                out[dst..dst + w].copy_from_slice(&frames[src..src + w]);
            }
        }
    }
    out
}

/// One `[C, H, N*W]` strip to `[N, C, H, W]` frames.
fn from_strip(strip: &[f32], channels: usize, n: usize, h: usize, w: usize) -> Vec<f32> {
    let mut out = vec![0f32; strip.len()];
    for f in 0..n {
        for c in 0..channels {
            for i in 0..h {
                let dst = ((f * channels + c) * h + i) * w;
                let src = (c * h + i) * n * w + f * w;
                out[dst..dst + w].copy_from_slice(&strip[src..src + w]);
            }
        }
    }
    out
}

/// Reads a `_cam.txt`: the 9 entries of K (comma- or space-separated, any lines; 4
/// numbers `fx fy cx cy` are accepted too).
pub fn read_cam(path: &Path) -> Result<Intrinsics> {
    super::reader::read_calibration(path)
}

/// A prepared snippet dataset (one split).
#[derive(Debug, Clone)]
pub struct SnippetDataset {
    root: PathBuf,
    entries: Vec<(String, String)>,
    snippet_len: usize,
    meta: Option<SnippetMeta>,
    /// The dataset's `manifest.sha256`, where it has one: each snippet's files are
    /// checked against it when loaded.
    manifest: Option<std::sync::Arc<super::Manifest>>,
}

impl SnippetDataset {
    /// The snippets at `indices` (in that order), as a dataset of their own.
    ///
    /// # Panics
    /// When an index is out of range.
    pub fn subset(&self, indices: &[usize]) -> Self {
        Self { entries: indices.iter().map(|&i| self.entries[i].clone()).collect(), ..self.clone() }
    }

    /// Opens split `split` (`train` or `val`, i.e. the list `<root>/<split>.txt`).
    /// The snippet length comes from `snippets.json`, or from `snippet_len` for data
    /// without it. Errors: a missing list or metadata, a malformed list line (with its
    /// line number), an empty list, a `snippet_len` other than the metadata's.
    pub fn open(root: &Path, split: &str, snippet_len: Option<usize>) -> Result<Self> {
        if !root.is_dir() {
            let why = if root.exists() { "not a folder" } else { "no such folder" };
            return Err(Error::io(
                root,
                std::io::Error::new(std::io::ErrorKind::NotFound, format!("{why} (expected a dataset written by `indoor-geonet prepare`)")),
            ));
        }
        let list = root.join(format!("{split}.txt"));
        let meta_path = root.join(META_FILE);
        let meta: Option<SnippetMeta> = if meta_path.exists() {
            let text = std::fs::read_to_string(&meta_path).map_err(|e| Error::io(&meta_path, e))?;
            Some(serde_json::from_str(&text).map_err(|e| Error::format_at(&meta_path, e.line(), e.to_string()))?)
        } else {
            None
        };
        let snippet_len = match (snippet_len, &meta) {
            (Some(n), Some(m)) if n != m.snippet_len => {
                return Err(Error::format(
                    &meta_path,
                    format!(
                        "snippet_len is {m}: the data was prepared as {m}-frame snippets, but {n}-frame ones are asked for \
                         (the model's snippet_len); prepare it with --snippet-len {n}, or use a model with snippet_len = {m}",
                        m = m.snippet_len
                    ),
                ));
            }
            (Some(n), _) => n,
            (None, Some(m)) => m.snippet_len,
            (None, None) => {
                return Err(Error::format(
                    root,
                    format!("no {META_FILE}: not a dataset written by `indoor-geonet prepare` (its snippet length is read from there)"),
                ));
            }
        };
        if snippet_len < 2 {
            return Err(Error::invalid("snippet_len", format!("a snippet needs at least 2 frames, found {snippet_len}")));
        }
        let mut entries = Vec::new();
        for (n, text) in read_text_lines(&list)? {
            let parts: Vec<&str> = text.split_whitespace().collect();
            match parts.as_slice() {
                [seq, id] => entries.push((seq.to_string(), id.to_string())),
                _ => return Err(Error::format_at(&list, n, format!("expected \"<seq> <id>\", found {text:?}"))),
            }
        }
        if entries.is_empty() {
            return Err(Error::format(&list, "lists no snippets"));
        }
        let manifest = super::Manifest::read(root)?.map(std::sync::Arc::new);
        Ok(Self { root: root.to_path_buf(), entries, snippet_len, meta, manifest })
    }

    /// Number of snippets.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether the split lists no snippet (never true for an opened dataset).
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Frames per snippet, N.
    pub fn snippet_len(&self) -> usize {
        self.snippet_len
    }

    /// The `(seq, id)` of every snippet, in list order.
    pub fn entries(&self) -> &[(String, String)] {
        &self.entries
    }

    /// The metadata, when the dataset has `snippets.json`.
    pub fn meta(&self) -> Option<&SnippetMeta> {
        self.meta.as_ref()
    }

    /// Decodes snippet `index`. Errors name the file: a missing or undecodable strip, a
    /// strip width not divisible by N, a depth strip of another size, a malformed
    /// `_cam.txt` or `_pose.txt` line, a file that differs from the dataset's manifest.
    pub fn load(&self, index: usize) -> Result<Snippet> {
        let (seq, id) = &self.entries[index];
        let paths = SnippetPaths::new(&self.root, seq, id);
        // Each file read once: checked against the manifest (where the dataset has one
        // and it lists the file), then decoded from the same bytes.
        let read = |path: &Path| -> Result<Vec<u8>> {
            match &self.manifest {
                Some(m) => m.read_checked(seq, path),
                None => std::fs::read(path).map_err(|e| Error::io(path, e)),
            }
        };
        let text = |path: &Path| -> Result<Vec<(usize, String)>> {
            let bytes = read(path)?;
            let text = String::from_utf8(bytes).map_err(|_| Error::format(path, "not UTF-8 text"))?;
            Ok(text_lines(&text))
        };
        // A file the manifest lists is expected even where it is missing (an error naming it).
        let present = |path: &Path| path.is_file() || self.manifest.as_ref().is_some_and(|m| m.lists(seq, path));
        let n = self.snippet_len;
        let strip = read_rgb_bytes(&paths.image, read(&paths.image)?)?;
        if strip.width % n != 0 || strip.width == 0 {
            return Err(Error::format(&paths.image, format!("strip width {} is not a multiple of the snippet length {n}", strip.width)));
        }
        let (h, w) = (strip.height, strip.width / n);
        let intrinsics = calibration_of_lines(&paths.cam, &text(&paths.cam)?)?;
        let depth_m = if present(&paths.depth) {
            let units = self.meta.as_ref().map_or(SNIPPET_DEPTH_UNITS_PER_M, |m| m.depth_units_per_m);
            let d = read_depth_png_bytes(&paths.depth, read(&paths.depth)?, units)?;
            if (d.width, d.height) != (strip.width, strip.height) {
                return Err(Error::format(
                    &paths.depth,
                    format!(
                        "depth strip is {}x{} but the image strip {} is {}x{}",
                        d.width,
                        d.height,
                        paths.image.display(),
                        strip.width,
                        strip.height
                    ),
                ));
            }
            Some(from_strip(&d.data_m, 1, n, h, w))
        } else {
            None
        };
        let poses = if present(&paths.pose) {
            let lines = text(&paths.pose)?;
            if lines.len() != n {
                return Err(Error::format(&paths.pose, format!("expected {n} poses (one per frame), found {}", lines.len())));
            }
            Some(lines.iter().map(|(k, text)| parse_pose_line(text, &paths.pose, *k)).collect::<Result<Vec<_>>>()?)
        } else {
            None
        };
        Ok(Snippet {
            seq: seq.clone(),
            id: id.clone(),
            height: h,
            width: w,
            frames: from_strip(&strip.data, 3, n, h, w),
            intrinsics,
            depth_m,
            poses,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strips_round_trip() {
        let (n, c, h, w) = (3, 2, 2, 4);
        let frames: Vec<f32> = (0..n * c * h * w).map(|v| v as f32).collect();
        let strip = to_strip(&frames, c, n, h, w);
        // Row 0 of channel 0 holds frame 0's row 0, then frame 1's row 0, ...
        assert_eq!(&strip[0..4], &frames[0..4]);
        assert_eq!(&strip[4..8], &frames[c * h * w..c * h * w + 4]);
        assert_eq!(from_strip(&strip, c, n, h, w), frames);
    }

    /// A length other than the metadata's is refused (cutting 5-frame strips into 3
    /// frames would train on garbage); the same length, or none, opens the split.
    #[test]
    fn a_snippet_length_other_than_the_metadatas_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let meta = SnippetMeta {
            snippet_len: 5,
            height: 8,
            width: 8,
            stride: 1,
            min_baseline_m: None,
            depth_units_per_m: 1000.0,
            max_depth_m: 10.0,
            pose_convention: "src_from_ref".into(),
        };
        std::fs::write(dir.path().join(META_FILE), serde_json::to_string(&meta).unwrap()).unwrap();
        std::fs::write(dir.path().join("train.txt"), "seq 000000\n").unwrap();
        let err = SnippetDataset::open(dir.path(), "train", Some(3)).unwrap_err().to_string();
        assert!(err.contains(META_FILE) && err.contains("snippet_len is 5") && err.contains("--snippet-len 3"), "{err}");
        assert_eq!(SnippetDataset::open(dir.path(), "train", Some(5)).unwrap().snippet_len(), 5);
        assert_eq!(SnippetDataset::open(dir.path(), "train", None).unwrap().snippet_len(), 5);
    }

    #[test]
    fn relative_poses_follow_the_convention() {
        let mut world_from_ref = Matrix4::identity();
        world_from_ref[(0, 3)] = 1.0;
        let mut world_from_src = Matrix4::identity();
        world_from_src[(0, 3)] = 1.5;
        let rel = src_from_ref(&[world_from_src, world_from_ref, world_from_ref]);
        assert_eq!(rel.len(), 2);
        // A point at the reference camera centre is 0.5 m to the left (-x) of the source.
        assert!((rel[0][(0, 3)] + 0.5).abs() < 1e-12);
        assert!((rel[1] - Matrix4::identity()).norm() < 1e-12);
        assert!((rigid_inverse(&world_from_src) * world_from_src - Matrix4::identity()).norm() < 1e-12);
    }
}
