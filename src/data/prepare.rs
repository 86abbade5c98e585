//! `prepare`: recordings to training snippets in the GeoNet / SfMLearner layout.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::PathBuf;
use std::sync::Mutex;

use nalgebra::Matrix4;
use rayon::prelude::*;

use super::reader::{Sequence, SequenceReader};
use super::resize::{resize_depth_valid_mean, resize_rgb_area};
use super::snippet::{
    INDOOR_MAX_DEPTH_M, KITTI_MAX_DEPTH_M, META_FILE, Snippet, SnippetMeta, depth_units_for_range, is_written, rigid_inverse, write_snippet,
};
use crate::error::{Error, Result};
use crate::geometry::Intrinsics;
use crate::io::write_atomic;

/// What `_pose.txt` files hold (recorded in `snippets.json`).
const POSE_CONVENTION: &str = "N camera-to-world poses (world_from_cam) as TUM lines: timestamp tx ty tz qx qy qz qw";

/// Options of [`prepare`].
#[derive(Debug, Clone, PartialEq)]
pub struct PrepareConfig {
    /// The output folder.
    pub out: PathBuf,
    /// Frames per snippet, N: 3 or 5 (paper: 5).
    pub snippet_len: usize,
    /// Source frames between consecutive frames of a snippet (1 = consecutive); with
    /// `min_baseline_m`, the fewest.
    pub stride: usize,
    /// Choose each snippet's neighbours by camera travel instead of a fixed stride
    /// (sequences with every pose known; others keep the stride, with a warning):
    /// neighbour k on each side of the reference is the first frame at least k
    /// `stride`s away whose camera centre lies at least k times this many metres from
    /// the reference's, searched up to k `max_gap` frames away; a reference without
    /// such neighbours on both sides makes no snippet. Gives every snippet about the
    /// same parallax where the camera's speed varies (stops, slow turns).
    pub min_baseline_m: Option<f64>,
    /// The search limit of `min_baseline_m`, frames per neighbour step.
    pub max_gap: usize,
    /// Source frames between the reference frames of consecutive snippets (1 = every
    /// frame is a reference once, as SfMLearner does).
    pub step: usize,
    /// Output frame height, pixels (paper: 144).
    pub height: usize,
    /// Output frame width, pixels (paper: 256).
    pub width: usize,
    /// Fraction of each sequence's snippets, taken from its end, that go to `val.txt`;
    /// training snippets sharing frames with them are dropped.
    pub val_fraction: f64,
    /// Sequences (by name) that go to `val.txt` entirely.
    pub val_sequences: Vec<String>,
    /// Drop static snippets (see `static_*`).
    pub drop_static: bool,
    /// Photometric test, used when some pose is unknown: a snippet is static when the
    /// mean absolute difference between the reference and its neighbours (RGB in [0, 1],
    /// after resizing) is below this.
    pub static_max_diff: f64,
    /// Pose test, used when all poses are known: a snippet is static when every
    /// neighbour is within this distance of the reference camera, metres...
    pub static_max_translation_m: f64,
    /// ... and within this rotation angle of it, degrees.
    pub static_max_rotation_deg: f64,
    /// The dataset's depth range, metres (indoor 10, KITTI 80): recorded in
    /// `snippets.json` for validation, and it sets the depth strips' units
    /// ([`depth_units_for_range`]).
    pub max_depth_m: f64,
    /// Show an indicatif progress bar (on a terminal).
    pub progress: bool,
}

impl PrepareConfig {
    /// The defaults: 5-frame snippets of consecutive frames at 144x256 (paper), every
    /// frame a reference, 10% validation, static snippets kept.
    pub fn new(out: impl Into<PathBuf>) -> Self {
        Self {
            out: out.into(),
            snippet_len: 5,
            stride: 1,
            min_baseline_m: None,
            max_gap: 60,
            step: 1,
            height: 144,
            width: 256,
            val_fraction: 0.1,
            val_sequences: Vec::new(),
            drop_static: false,
            static_max_diff: 0.01,
            static_max_translation_m: 0.01,
            static_max_rotation_deg: 0.5,
            max_depth_m: INDOOR_MAX_DEPTH_M,
            progress: false,
        }
    }

    /// [`Self::new`] with KITTI's size and range where `kitti` (128x416, as GeoNet
    /// prepares it, and [`KITTI_MAX_DEPTH_M`]).
    pub fn for_dataset(out: impl Into<PathBuf>, kitti: bool) -> Self {
        let config = Self::new(out);
        if kitti { Self { height: 128, width: 416, max_depth_m: KITTI_MAX_DEPTH_M, ..config } } else { config }
    }

    fn validate(&self) -> Result<()> {
        if self.snippet_len != 3 && self.snippet_len != 5 {
            return Err(Error::invalid("--snippet-len", format!("must be 3 or 5, found {}", self.snippet_len)));
        }
        if self.stride == 0 || self.step == 0 {
            return Err(Error::invalid("--stride/--step", "must be at least 1"));
        }
        if let Some(b) = self.min_baseline_m {
            if !(b.is_finite() && b > 0.0) {
                return Err(Error::invalid("--min-baseline", format!("must be a positive number of metres, found {b}")));
            }
            if self.max_gap < self.stride {
                return Err(Error::invalid("--max-gap", format!("must be at least the stride ({}), found {}", self.stride, self.max_gap)));
            }
        }
        if !(2..=MAX_SIDE).contains(&self.height) || !(2..=MAX_SIDE).contains(&self.width) {
            return Err(Error::invalid(
                "--height/--width",
                format!("must each be 2 to {MAX_SIDE} pixels, found {}x{}", self.width, self.height),
            ));
        }
        if !(self.max_depth_m.is_finite() && self.max_depth_m > 0.0) {
            return Err(Error::invalid("--max-depth", format!("must be a positive number of metres, found {}", self.max_depth_m)));
        }
        if !(0.0..1.0).contains(&self.val_fraction) {
            return Err(Error::invalid("--val-fraction", format!("must be in [0, 1), found {}", self.val_fraction)));
        }
        Ok(())
    }
}

/// "N snippets written, ...": every count of a [`PrepareSummary`] but the sequences.
impl std::fmt::Display for PrepareSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} snippets written, {} already complete, {} dropped as static, {} dropped for bad frames ({} bad frames skipped), \
             {} dropped at the train/val boundary; train {}, val {}; {} with depth, {} with poses",
            self.written,
            self.existing,
            self.dropped_static,
            self.dropped_bad_frames,
            self.bad_frames,
            self.dropped_split_gap,
            self.train,
            self.val,
            self.with_depth,
            self.with_poses
        )
    }
}

/// Counts of what [`prepare`] did.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct PrepareSummary {
    /// Sequences processed.
    pub sequences: usize,
    /// Snippets written by this run.
    pub written: usize,
    /// Snippets found complete from an earlier run (resumed, not rewritten).
    pub existing: usize,
    /// Snippets dropped as static.
    pub dropped_static: usize,
    /// Snippets dropped because one of their frames was bad.
    pub dropped_bad_frames: usize,
    /// Training snippets dropped because they share frames with validation snippets.
    pub dropped_split_gap: usize,
    /// Frames skipped: missing, truncated or unreadable files, or a size other than the
    /// sequence's first frame.
    pub bad_frames: usize,
    /// Snippets listed in `train.txt`.
    pub train: usize,
    /// Snippets listed in `val.txt`.
    pub val: usize,
    /// Snippets with ground-truth depth.
    pub with_depth: usize,
    /// Snippets with ground-truth poses.
    pub with_poses: usize,
    /// Frames whose depth map has no valid pixel (all 0 or non-finite), used without
    /// depth.
    pub frames_without_valid_depth: usize,
    /// Depth pixels written as "no depth" because 16 bits in the strips' units cannot
    /// hold them (beyond 65.5 m at millimetres: prepare with a larger `max_depth_m`).
    pub depth_out_of_range: usize,
    /// One message per skipped frame.
    pub warnings: Vec<String>,
}

/// A frame decoded and resized to the output size.
struct PreparedFrame {
    rgb: Vec<f32>,
    depth_m: Option<Vec<f32>>,
    /// The frame had a depth map without one valid pixel (all 0 or non-finite): it is
    /// used without depth.
    empty_depth: bool,
    timestamp_s: f64,
    world_from_cam: Option<Matrix4<f64>>,
}

/// Frames without a valid depth pixel warned about one by one; the rest are counted.
const MAX_EMPTY_DEPTH_WARNINGS: usize = 10;

/// Largest snippet frame side, pixels: far above any network input here, and low
/// enough that a typo (an extra zero or two) is refused instead of aborting on memory.
pub const MAX_SIDE: usize = 8192;

/// Snippets per decoding chunk (bounds memory: each chunk's frames are held at once).
const CHUNK: usize = 64;

/// Cuts every sequence into snippets and writes them under `config.out` (layout in
/// [`super::snippet`]), with `train.txt`, `val.txt` and `snippets.json`.
///
/// Resumable: snippets already complete are listed without being rewritten. Every file
/// is written atomically. A bad frame (missing, truncated or unreadable image or depth,
/// a size mismatch) is skipped with a warning, the snippets that need it are dropped,
/// and both are counted in the summary. Errors: invalid options, an output folder
/// prepared with other settings, a sequence with no readable frame, I/O errors on the
/// output.
pub fn prepare(readers: &[Box<dyn SequenceReader>], config: &PrepareConfig) -> Result<PrepareSummary> {
    config.validate()?;
    let names = output_names(readers);
    let known = |s: &String| names.contains(s) || readers.iter().any(|r| r.sequence().name == *s);
    if let Some(unknown) = config.val_sequences.iter().find(|s| !known(s)) {
        return Err(Error::invalid(
            "--val-sequence",
            format!("no input sequence is named {unknown:?}; the sequences are: {}", names.join(", ")),
        ));
    }
    let out = &config.out;
    // Sequence `name`'s snippets go to `out/name`: not among its own frames.
    for (reader, name) in readers.iter().zip(&names) {
        if let Some(first) = reader.sequence().frames.first()
            && crate::io::is_inside(&first.rgb_path, &out.join(name))
        {
            return Err(Error::invalid(
                "--out",
                format!(
                    "{} is the recording's own folder (it holds {}): the snippets of sequence {name} would be written among its frames; choose another --out",
                    out.join(name).display(),
                    first.rgb_path.display()
                ),
            ));
        }
    }
    // Nothing to cut: said before anything is written, so that other settings can be
    // tried in the same folder.
    let total: usize = readers.iter().map(|r| candidates(r.sequence(), config).len()).sum();
    if total == 0 {
        let how = match config.min_baseline_m {
            Some(b) => format!("with {b} m between snippet frames (at most {} frames apart)", config.max_gap),
            None => format!("at stride {}", config.stride),
        };
        let lengths: Vec<String> = readers.iter().zip(&names).map(|(r, n)| format!("{n} {}", r.sequence().frames.len())).collect();
        return Err(Error::invalid(
            if config.min_baseline_m.is_some() { "--min-baseline" } else { "--stride" },
            format!(
                "no sequence is long enough for one {}-frame snippet {how} (frames per sequence: {})",
                config.snippet_len,
                lengths.join(", ")
            ),
        ));
    }
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    crate::io::remove_stale_temporaries(out);
    let meta = SnippetMeta {
        snippet_len: config.snippet_len,
        height: config.height,
        width: config.width,
        stride: config.stride,
        min_baseline_m: config.min_baseline_m,
        depth_units_per_m: depth_units_for_range(config.max_depth_m),
        max_depth_m: config.max_depth_m,
        pose_convention: POSE_CONVENTION.into(),
    };
    let meta_path = out.join(META_FILE);
    let fresh = !meta_path.exists();
    if !fresh {
        let text = std::fs::read_to_string(&meta_path).map_err(|e| Error::io(&meta_path, e))?;
        let old: SnippetMeta = serde_json::from_str(&text).map_err(|e| Error::format_at(&meta_path, e.line(), e.to_string()))?;
        if old != meta {
            let (was, now) = (serde_json::to_value(&old).expect("json"), serde_json::to_value(&meta).expect("json"));
            let keys: std::collections::BTreeSet<&String> =
                was.as_object().into_iter().chain(now.as_object()).flat_map(|o| o.keys()).collect();
            let show = |v: Option<&serde_json::Value>| v.map_or("none".to_string(), |v| v.to_string());
            let differ: Vec<String> = keys
                .into_iter()
                .filter(|k| was.get(k.as_str()) != now.get(k.as_str()))
                .map(|k| format!("{k} {} there, {} now", show(was.get(k.as_str())), show(now.get(k.as_str()))))
                .collect();
            return Err(Error::format(
                &meta_path,
                format!("this folder was prepared with other settings ({}); use a new --out or the same settings", differ.join(", ")),
            ));
        }
    } else {
        let text = serde_json::to_string_pretty(&meta).expect("metadata serialises");
        write_atomic(&meta_path, |f| f.write_all(text.as_bytes()))?;
    }

    let bar = if config.progress { indicatif::ProgressBar::new(total as u64) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} snippets ({eta})")
            .expect("progress template")
            .progress_chars("=> "),
    );
    let mut summary = PrepareSummary::default();
    let mut lists: BTreeMap<&'static str, Vec<(String, String)>> = BTreeMap::new();
    for (reader, name) in readers.iter().zip(&names) {
        // What an interrupted run was writing when it stopped.
        crate::io::remove_stale_temporaries(&out.join(name));
        bar.set_message(name.clone());
        prepare_sequence(reader.as_ref(), name, config, &meta, &bar, &mut summary, &mut lists)?;
        summary.sequences += 1;
    }
    bar.finish_and_clear();
    if summary.frames_without_valid_depth > MAX_EMPTY_DEPTH_WARNINGS {
        let msg = format!(
            "{} frames in all had a depth map without a valid pixel and were used without depth",
            summary.frames_without_valid_depth
        );
        warn(&bar, &mut summary, msg);
    }
    if summary.depth_out_of_range > 0 {
        let msg = format!(
            "{} depth pixels lie beyond the {:.1} m that the strips' {} units per metre hold and were written as no depth; \
             prepare with a larger --max-depth to keep them",
            summary.depth_out_of_range,
            crate::io::DEPTH_PNG_MAX_UNITS / meta.depth_units_per_m,
            meta.depth_units_per_m
        );
        warn(&bar, &mut summary, msg);
    }
    let mut listed = Vec::new();
    for split in ["train", "val"] {
        let mut entries = lists.remove(split).unwrap_or_default();
        entries.sort();
        let text: String = entries.iter().map(|(s, i)| format!("{s} {i}\n")).collect();
        write_atomic(&out.join(format!("{split}.txt")), |f| f.write_all(text.as_bytes()))?;
        if split == "train" {
            summary.train = entries.len()
        } else {
            summary.val = entries.len()
        }
        listed.extend(entries);
    }
    // Digests of every listed snippet's files, which the loader checks them against.
    super::write_manifest(out, &listed)?;
    if summary.train + summary.val == 0 {
        // A folder this run made holds nothing worth keeping: its metadata would only
        // refuse a retry with other settings.
        if fresh {
            for f in crate::data::DATASET_FILES {
                let _ = std::fs::remove_file(out.join(f));
            }
        }
        return Err(Error::format(
            out,
            format!("prepared no snippet: of {total} candidate snippets none was kept ({summary}; see the warnings above)"),
        ));
    }
    let every_sequence_held_out = names.iter().all(|n| config.val_sequences.contains(n));
    if summary.train == 0 && !every_sequence_held_out {
        let msg = format!(
            "no training snippet: all {} went to val.txt (too few frames for --val-fraction {}, or every sequence named by --val-sequence)",
            summary.val, config.val_fraction
        );
        warn(&bar, &mut summary, msg);
    }
    Ok(summary)
}

/// Each sequence's folder name in the output: its own, with `_2`, `_3`, ... added to
/// repeats.
fn output_names(readers: &[Box<dyn SequenceReader>]) -> Vec<String> {
    let mut used = HashSet::new();
    readers
        .iter()
        .map(|reader| {
            let mut name = reader.sequence().name.clone();
            let mut k = 2;
            while !used.insert(name.clone()) {
                name = format!("{}_{k}", reader.sequence().name);
                k += 1;
            }
            name
        })
        .collect()
}

/// The frame indices of every candidate snippet of `seq` (time order, the reference in
/// the middle): a fixed stride, or chosen by baseline (`min_baseline_m`) where every
/// pose is known.
fn candidates(seq: &Sequence, config: &PrepareConfig) -> Vec<Vec<usize>> {
    let len = seq.frames.len();
    let m = config.snippet_len / 2;
    let centres = || -> Option<Vec<nalgebra::Vector3<f64>>> {
        seq.frames.iter().map(|f| f.world_from_cam.map(|p| p.fixed_view::<3, 1>(0, 3).into_owned())).collect()
    };
    let Some((baseline, centres)) = config.min_baseline_m.and_then(|b| Some((b, centres()?))) else {
        let half = m * config.stride;
        if len < 2 * half + 1 {
            return Vec::new();
        }
        return (half..len - half)
            .step_by(config.step)
            .map(|r| (0..config.snippet_len).map(|k| r - half + k * config.stride).collect())
            .collect();
    };
    let mut out = Vec::new();
    'refs: for r in (0..len).step_by(config.step) {
        let mut frames = vec![r];
        for dir in [-1i64, 1] {
            let mut last = 0i64;
            for k in 1..=m as i64 {
                let found = (last + 1..=k * config.max_gap as i64).filter(|d| *d >= k * config.stride as i64).find(|d| {
                    let j = r as i64 + dir * d;
                    (0..len as i64).contains(&j) && (centres[j as usize] - centres[r]).norm() >= k as f64 * baseline
                });
                let Some(d) = found else { continue 'refs };
                frames.push((r as i64 + dir * d) as usize);
                last = d;
            }
        }
        frames.sort_unstable();
        out.push(frames);
    }
    out
}

fn prepare_sequence(
    reader: &dyn SequenceReader,
    name: &str,
    config: &PrepareConfig,
    meta: &SnippetMeta,
    bar: &indicatif::ProgressBar,
    summary: &mut PrepareSummary,
    lists: &mut BTreeMap<&'static str, Vec<(String, String)>>,
) -> Result<()> {
    let seq = reader.sequence();
    if config.min_baseline_m.is_some() && seq.frames.iter().any(|f| f.world_from_cam.is_none()) {
        let msg = format!(
            "sequence {name}: --min-baseline needs every frame's pose and some are unknown; its snippets use --stride {}",
            config.stride
        );
        warn(bar, summary, msg);
    }
    let snippets = candidates(seq, config);
    if snippets.is_empty() {
        let how = match config.min_baseline_m {
            Some(b) => format!("with {b} m between snippet frames (at most {} frames apart)", config.max_gap),
            None => format!("at stride {}", config.stride),
        };
        let msg =
            format!("sequence {name}: {} frames are too few for one snippet of {} frames {how}", seq.frames.len(), config.snippet_len);
        warn(bar, summary, msg);
        return Ok(());
    }
    let refs: Vec<usize> = snippets.iter().map(|f| f[f.len() / 2]).collect();
    let frames_of: HashMap<usize, &Vec<usize>> = refs.iter().copied().zip(&snippets).collect();
    let split = assign_splits(&snippets, name, &seq.name, config, summary);
    // The size every frame must have: that of the first frame whose header reads.
    let size = (0..seq.frames.len()).find_map(|i| reader.image_size(i).ok());
    let Some((w0, h0)) = size else {
        return Err(Error::format(&seq.frames[0].rgb_path, format!("sequence {name}: no frame of this sequence can be read")));
    };
    let k_out = seq.intrinsics.resized(config.width as f64 / w0 as f64, config.height as f64 / h0 as f64);

    let mut cache: HashMap<usize, Option<PreparedFrame>> = HashMap::new();
    let id_of = |r: usize| format!("{r:06}");
    let work: Vec<(usize, &'static str)> = refs.iter().zip(&split).filter_map(|(r, s)| s.map(|s| (*r, s))).collect();
    for chunk in work.chunks(CHUNK) {
        if crate::stop::stop_requested() {
            // Every snippet written so far is complete (atomic writes): a second run
            // with the same settings lists them and goes on.
            return Err(Error::Interrupted {
                message: format!(
                    "prepare stopped in sequence {name} of {}: run it again with the same settings to go on",
                    config.out.display()
                ),
            });
        }
        let mut todo = Vec::new();
        for &(r, s) in chunk {
            if is_written(&config.out, name, &id_of(r)) {
                summary.existing += 1;
                let paths = super::snippet::SnippetPaths::new(&config.out, name, &id_of(r));
                summary.with_depth += paths.depth.is_file() as usize;
                summary.with_poses += paths.pose.is_file() as usize;
                lists.entry(s).or_default().push((name.to_string(), id_of(r)));
                bar.inc(1);
            } else {
                todo.push((r, s));
            }
        }
        if todo.is_empty() {
            continue;
        }
        // Decode the frames this chunk needs that are not cached yet.
        let lowest = frames_of[&todo[0].0][0];
        cache.retain(|&i, _| i >= lowest);
        let needed: Vec<usize> = {
            let mut set: Vec<usize> = todo.iter().flat_map(|&(r, _)| frames_of[&r].iter().copied()).collect();
            set.sort_unstable();
            set.dedup();
            set.retain(|i| !cache.contains_key(i));
            set
        };
        let decoded = decode_frames(reader, &needed, (w0, h0), config, name, bar, summary);
        cache.extend(decoded);
        // Assemble, test and write the snippets in parallel.
        let results: Vec<Result<Outcome>> =
            todo.par_iter().map(|&(r, _)| assemble_and_write(frames_of[&r], &cache, &id_of(r), name, k_out, config, meta)).collect();
        for (&(r, s), res) in todo.iter().zip(results) {
            match res? {
                Outcome::BadFrame => summary.dropped_bad_frames += 1,
                Outcome::Static => summary.dropped_static += 1,
                Outcome::Written { depth, poses, out_of_range } => {
                    summary.written += 1;
                    summary.depth_out_of_range += out_of_range;
                    summary.with_depth += depth as usize;
                    summary.with_poses += poses as usize;
                    lists.entry(s).or_default().push((name.to_string(), id_of(r)));
                }
            }
            bar.inc(1);
        }
    }
    Ok(())
}

/// Each snippet's split (`train`, `val`, or `None` where a training snippet would reach
/// into the validation frames, counted in `dropped_split_gap`): every snippet of a
/// `val_sequences` recording in val, else the last `val_fraction` of the snippets, the
/// training snippets ending before the first validation frame.
fn assign_splits(
    snippets: &[Vec<usize>],
    name: &str,
    seq_name: &str,
    config: &PrepareConfig,
    summary: &mut PrepareSummary,
) -> Vec<Option<&'static str>> {
    let mut split: Vec<Option<&'static str>> = vec![Some("train"); snippets.len()];
    if config.val_sequences.iter().any(|s| s == name || s == seq_name) {
        split.iter_mut().for_each(|s| *s = Some("val"));
    } else if config.val_fraction > 0.0 {
        let n_val = ((snippets.len() as f64 * config.val_fraction).ceil() as usize).min(snippets.len());
        let first_val = snippets.len() - n_val;
        let cut = snippets[first_val][0];
        for (k, frames) in snippets.iter().enumerate() {
            if k >= first_val {
                split[k] = Some("val");
            } else if frames[frames.len() - 1] >= cut {
                split[k] = None;
                summary.dropped_split_gap += 1;
            }
        }
    }
    split
}

/// Decodes frames `needed` of `reader` in parallel, resized to the snippets' size
/// (`size`: the sequence's frame size); a frame that cannot be read is `None`, counted
/// in `bad_frames` and warned of, as is (up to a limit) a frame without a valid depth
/// pixel, which is kept without depth.
fn decode_frames(
    reader: &dyn SequenceReader,
    needed: &[usize],
    size: (usize, usize),
    config: &PrepareConfig,
    name: &str,
    bar: &indicatif::ProgressBar,
    summary: &mut PrepareSummary,
) -> Vec<(usize, Option<PreparedFrame>)> {
    let seq = reader.sequence();
    let warnings = Mutex::new(Vec::new());
    let decoded: Vec<(usize, Option<PreparedFrame>)> = needed
        .par_iter()
        .map(|&i| match load_resized(reader, i, size, config) {
            Ok(f) => (i, Some(f)),
            Err(e) => {
                warnings.lock().expect("warnings lock").push((i, format!("skipped frame {i} of {name}: {e}")));
                (i, None)
            }
        })
        .collect();
    let mut warnings = warnings.into_inner().expect("warnings lock");
    warnings.sort();
    for (_, w) in warnings {
        summary.bad_frames += 1;
        warn(bar, summary, w);
    }
    for (i, f) in &decoded {
        if f.as_ref().is_some_and(|f| f.empty_depth) {
            summary.frames_without_valid_depth += 1;
            if summary.frames_without_valid_depth <= MAX_EMPTY_DEPTH_WARNINGS {
                let entry = &seq.frames[*i];
                let file = entry.depth_path.as_ref().unwrap_or(&entry.rgb_path);
                warn(
                    bar,
                    summary,
                    format!(
                        "{}: no valid depth pixel (every value 0 or non-finite); frame {i} of {name} is used without depth",
                        file.display()
                    ),
                );
            }
        }
    }
    decoded
}

/// Assembles the snippet of frames `snippet_frames` from the decoded `cache` and writes
/// it as `name`/`id` (unless a frame is bad, or the snippet static where static snippets
/// are dropped).
fn assemble_and_write(
    snippet_frames: &[usize],
    cache: &HashMap<usize, Option<PreparedFrame>>,
    id: &str,
    name: &str,
    intrinsics: Intrinsics,
    config: &PrepareConfig,
    meta: &SnippetMeta,
) -> Result<Outcome> {
    let frames: Option<Vec<&PreparedFrame>> = snippet_frames.iter().map(|i| cache.get(i).and_then(|f| f.as_ref())).collect();
    let Some(frames) = frames else { return Ok(Outcome::BadFrame) };
    if config.drop_static && is_static(&frames, config) {
        return Ok(Outcome::Static);
    }
    let n = frames.len();
    let any_depth = frames.iter().any(|f| f.depth_m.is_some());
    let plane = config.height * config.width;
    let depth_m =
        any_depth.then(|| frames.iter().flat_map(|f| f.depth_m.clone().unwrap_or_else(|| vec![0.0; plane])).collect::<Vec<f32>>());
    let poses: Option<Vec<(f64, Matrix4<f64>)>> = frames.iter().map(|f| f.world_from_cam.map(|m| (f.timestamp_s, m))).collect();
    let snippet = Snippet {
        seq: name.to_string(),
        id: id.to_string(),
        height: config.height,
        width: config.width,
        frames: frames.iter().flat_map(|f| f.rgb.iter().copied()).collect(),
        intrinsics,
        depth_m,
        poses,
    };
    debug_assert_eq!(snippet.len(), n);
    let out_of_range = write_snippet(&config.out, &snippet, meta.depth_units_per_m)?;
    Ok(Outcome::Written { depth: snippet.depth_m.is_some(), poses: snippet.poses.is_some(), out_of_range })
}

enum Outcome {
    BadFrame,
    Static,
    Written { depth: bool, poses: bool, out_of_range: usize },
}

fn warn(bar: &indicatif::ProgressBar, summary: &mut PrepareSummary, message: String) {
    if bar.is_hidden() {
        eprintln!("warning: {message}");
    } else {
        bar.println(format!("warning: {message}"));
    }
    summary.warnings.push(message);
}

/// Decodes frame `i` and resizes it to the output size; a size other than `expected`
/// is an error.
fn load_resized(reader: &dyn SequenceReader, i: usize, expected: (usize, usize), config: &PrepareConfig) -> Result<PreparedFrame> {
    let frame = reader.load_frame(i)?;
    let entry = &reader.sequence().frames[i];
    if (frame.rgb.width, frame.rgb.height) != expected {
        return Err(Error::format(
            &entry.rgb_path,
            format!("image is {}x{} but the sequence's first frame is {}x{}", frame.rgb.width, frame.rgb.height, expected.0, expected.1),
        ));
    }
    let (w0, h0) = expected;
    let rgb = resize_rgb_area(&frame.rgb.data, 3, w0, h0, config.width, config.height);
    let empty_depth = frame.depth.as_ref().is_some_and(|d| !d.has_valid_pixel());
    let depth_m =
        frame.depth.filter(|_| !empty_depth).map(|d| resize_depth_valid_mean(&d.data_m, d.width, d.height, config.width, config.height));
    Ok(PreparedFrame { rgb, depth_m, empty_depth, timestamp_s: frame.timestamp_s, world_from_cam: frame.world_from_cam })
}

/// Whether a snippet barely moves: by its poses when all are known, else photometrically.
fn is_static(frames: &[&PreparedFrame], config: &PrepareConfig) -> bool {
    let r = frames.len() / 2;
    let poses: Option<Vec<Matrix4<f64>>> = frames.iter().map(|f| f.world_from_cam).collect();
    if let Some(poses) = poses {
        let world_from_ref = poses[r];
        return poses.iter().all(|world_from_src| {
            let rel = rigid_inverse(world_from_src) * world_from_ref;
            let t = rel.fixed_view::<3, 1>(0, 3).norm();
            let trace = rel[(0, 0)] + rel[(1, 1)] + rel[(2, 2)];
            let angle_deg = ((trace - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees();
            t < config.static_max_translation_m && angle_deg < config.static_max_rotation_deg
        });
    }
    let reference = &frames[r].rgb;
    let diff: f64 = frames
        .iter()
        .enumerate()
        .filter(|(k, _)| *k != r)
        .map(|(_, f)| f.rgb.iter().zip(reference).map(|(a, b)| (a - b).abs() as f64).sum::<f64>() / reference.len() as f64)
        .sum::<f64>()
        / (frames.len() - 1) as f64;
    diff < config.static_max_diff
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::reader::{DepthFormat, FrameEntry};
    use crate::geometry::Intrinsics;

    fn sequence(len: usize, speed: impl Fn(usize) -> f64) -> Sequence {
        let mut x = 0.0;
        let frames = (0..len)
            .map(|i| {
                x += speed(i);
                let mut pose = Matrix4::identity();
                pose[(0, 3)] = x;
                FrameEntry {
                    timestamp_s: i as f64,
                    rgb_path: format!("{i}.png").into(),
                    depth_path: None,
                    world_from_cam: Some(pose),
                    pose_defect: None,
                }
            })
            .collect();
        Sequence { name: "s".into(), intrinsics: Intrinsics::new(1.0, 1.0, 0.5, 0.5), depth_format: DepthFormat::millimetres(), frames }
    }

    #[test]
    fn candidates_cover_the_sequence() {
        let refs =
            |len: usize, c: &PrepareConfig| candidates(&sequence(len, |_| 0.01), c).iter().map(|f| f[f.len() / 2]).collect::<Vec<_>>();
        let mut c = PrepareConfig::new("x");
        c.snippet_len = 3;
        assert_eq!(refs(5, &c), vec![1, 2, 3]);
        c.stride = 2;
        assert_eq!(refs(5, &c), vec![2]);
        assert_eq!(candidates(&sequence(5, |_| 0.01), &c), vec![vec![0, 2, 4]]);
        c.step = 2;
        c.snippet_len = 5;
        assert_eq!(refs(12, &c), vec![4, 6]);
        assert!(refs(3, &c).is_empty());
        // --max-gap only bounds --min-baseline: a fixed stride beyond it is valid.
        c.stride = 100;
        assert!(c.validate().is_ok());
        c.min_baseline_m = Some(0.1);
        assert!(c.validate().unwrap_err().to_string().contains("--max-gap"));
    }

    #[test]
    fn neighbours_by_baseline_follow_the_camera_speed() {
        // 1 cm a frame for 20 frames, then 5 cm a frame (camera centre at frame i is the
        // sum of the speeds up to i).
        let seq = sequence(40, |i| if i < 20 { 0.01 } else { 0.05 });
        let mut c = PrepareConfig::new("x");
        (c.snippet_len, c.min_baseline_m, c.max_gap) = (3, Some(0.095), 15);
        let snippets = candidates(&seq, &c);
        let of = |r: usize| snippets.iter().find(|f| f[1] == r).cloned();
        // Slow part: 10 frames each way for 10 cm.
        assert_eq!(of(10), Some(vec![0, 10, 20]));
        // Fast part: 2 frames for 10 cm.
        assert_eq!(of(30), Some(vec![28, 30, 32]));
        // Too close to the start for 10 cm behind it.
        assert_eq!(of(5), None);
        // Five frames: the second neighbour on each side needs 2 x the baseline.
        c.snippet_len = 5;
        let five = candidates(&seq, &c);
        assert_eq!(five.iter().find(|f| f[2] == 30).cloned(), Some(vec![26, 28, 30, 32, 34]));
        // The search stops at max_gap frames per neighbour step.
        c.max_gap = 5;
        assert!(candidates(&seq, &c).iter().all(|f| f[2] >= 20), "{:?}", candidates(&seq, &c));
        // At least `stride` frames apart, however fast the camera.
        (c.snippet_len, c.stride, c.max_gap) = (3, 4, 15);
        assert_eq!(candidates(&seq, &c).into_iter().find(|f| f[1] == 30), Some(vec![26, 30, 34]));
        // Without every pose: the fixed stride.
        let mut blind = seq.clone();
        blind.frames[7].world_from_cam = None;
        assert_eq!(candidates(&blind, &c).into_iter().find(|f| f[1] == 30), Some(vec![26, 30, 34]));
        assert_eq!(candidates(&blind, &c)[0], vec![0, 4, 8]);
    }
}
