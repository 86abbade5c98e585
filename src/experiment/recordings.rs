//! `experiment`'s inputs: the training and test recordings opened, the stride chosen on
//! them, both prepared into snippets with the recipe, and the checks made before any
//! training (the test frames have depth and poses, the output folder holds no other
//! recipe, train and test frames do not overlap).

use std::path::{Path, PathBuf};

use super::{ExperimentOutcome, ExperimentRecipe, run_experiment};
use crate::data::{
    FrameLists, FrameRange, InputOptions, PrepareConfig, PrepareSummary, SequenceReader, StrideSetting, UnmeasuredStride,
    apply_frame_lists, open_inputs, prepare, resolve_stride,
};
use crate::error::{Error, Result};

/// The recordings an experiment trains and tests on, and how it cuts them.
#[derive(Debug, Clone)]
pub struct ExperimentInputs {
    /// The training recordings (any folder `prepare` reads).
    pub train: Vec<PathBuf>,
    /// The test recordings; may be training folders with other frames.
    pub test: Vec<PathBuf>,
    /// Frame positions of the training recordings to use (all where `None`).
    pub train_frames: Option<FrameRange>,
    /// Frame positions of the test recordings to use.
    pub test_frames: Option<FrameRange>,
    /// The stride, or `auto`: chosen on the training recordings for
    /// `target_parallax_px` (the fallback stride where nothing can be measured).
    pub stride: StrideSetting,
    /// Target median translation parallax of `auto`, pixels at the recipe's width.
    pub target_parallax_px: f64,
    /// Output folder: prepared snippets, runs, recipe, report and metrics.
    pub out: PathBuf,
    /// Progress bars and per-step lines.
    pub progress: bool,
}

/// Recordings opened once for `experiment`: their readers, thinned to the frames asked
/// for, and whether every one is KITTI (which sets `prepare`'s default depth range).
pub struct OpenRecordings {
    /// One reader per recording.
    pub readers: Vec<Box<dyn SequenceReader>>,
    /// Every input is KITTI.
    pub kitti: bool,
}

/// Opens the recordings `inputs` (any `prepare` reads, formats detected), their frames at
/// `frames` only where given; videos are decoded into `<out>/frames`.
pub fn open_recordings(inputs: &[PathBuf], frames: Option<FrameRange>, out: &Path) -> Result<OpenRecordings> {
    let inputs = InputOptions::new(inputs.to_vec(), out.join("frames"));
    let readers = apply_frame_lists(open_inputs(&inputs)?, &FrameLists { frames, ..Default::default() })?;
    Ok(OpenRecordings { readers, kitti: inputs.all_kitti() })
}

/// Prepares `recordings` into snippets at `out` with the recipe's snippet length, stride
/// and size: what `indoor-geonet prepare` with those options writes. `val_fraction` of
/// each recording's snippets go to `val.txt` (0: all in `train.txt`).
pub fn prepare_recordings(recordings: &OpenRecordings, out: &Path, recipe: &ExperimentRecipe, val_fraction: f64) -> Result<PrepareSummary> {
    let config = PrepareConfig {
        snippet_len: recipe.snippet_len,
        stride: recipe.stride,
        min_baseline_m: recipe.min_baseline_m,
        height: recipe.height,
        width: recipe.width,
        val_fraction,
        progress: true,
        ..PrepareConfig::for_dataset(out, recordings.kitti)
    };
    prepare(&recordings.readers, &config)
}

/// The stride where it cannot be measured (recordings without poses or depth): 10
/// frames, what a hand-held camera at 30 Hz needs (5-10 mm a frame).
pub const FALLBACK_STRIDE: usize = 10;

impl ExperimentRecipe {
    /// Sets [`Self::stride`] from `setting` on the training recordings: the frames given,
    /// or for `auto` the fewest frames between snippet frames whose median translation
    /// parallax reaches `target_px` pixels at the recipe's width
    /// ([`crate::data::stride_for_parallax`], recorded in `target_parallax_px` and
    /// `stride_parallax`), or [`FALLBACK_STRIDE`] with a warning where no frame has both
    /// a pose and a depth map.
    pub fn choose_stride(&mut self, setting: StrideSetting, train: &OpenRecordings, target_px: f64) -> Result<()> {
        let fallback = UnmeasuredStride::Fallback(FALLBACK_STRIDE);
        let (stride, measured) = resolve_stride(setting, &train.readers, self.snippet_len, self.width, target_px, fallback)?;
        self.stride = stride;
        if measured.is_some() {
            self.target_parallax_px = Some(target_px);
            self.stride_parallax = measured;
        }
        Ok(())
    }
}

/// `indoor-geonet experiment`'s whole job: `recipe` (its recordings and frames filled in
/// from `inputs`) on the recordings of `inputs`: the stride chosen, both sides prepared
/// under `<out>/prepared/` (training with a tenth for validation, every test snippet
/// scored), the test snippets checked for recorded depth and poses, then
/// [`run_experiment`]. Resumes a run of the same recipe; refuses a folder of another.
pub fn run_on_recordings(inputs: &ExperimentInputs, recipe: &ExperimentRecipe) -> Result<ExperimentOutcome> {
    let mut recipe = ExperimentRecipe {
        train: absolute(&inputs.train),
        test: absolute(&inputs.test),
        train_frames: inputs.train_frames.as_ref().map(|f| f.to_string()),
        test_frames: inputs.test_frames.as_ref().map(|f| f.to_string()),
        ..recipe.clone()
    };
    warn_of_overlap(inputs);
    let out = &inputs.out;
    let (train_dir, test_dir) = (out.join("prepared/train"), out.join("prepared/test"));
    let train = open_recordings(&inputs.train, inputs.train_frames.clone(), &train_dir)?;
    if inputs.stride == StrideSetting::Auto {
        eprintln!("==> choosing the stride");
    }
    recipe.choose_stride(inputs.stride, &train, inputs.target_parallax_px)?;
    refuse_another_recipe(out, &recipe)?;
    eprintln!("==> preparing the training recording(s) into {}", train_dir.display());
    let s = prepare_recordings(&train, &train_dir, &recipe, 0.1)?;
    eprintln!("prepared {} sequence(s): {s}", s.sequences);
    eprintln!("==> preparing the test recording(s) into {}", test_dir.display());
    // Every test snippet lands in train.txt (no validation cut): that split is scored.
    let s = prepare_recordings(&open_recordings(&inputs.test, inputs.test_frames.clone(), &test_dir)?, &test_dir, &recipe, 0.0)?;
    eprintln!("prepared {} sequence(s): {s}", s.sequences);
    // Scored against recorded depth and poses: found out now, not after the training.
    if s.with_depth == 0 || s.with_poses == 0 {
        let lacks = if s.with_depth == 0 { "recorded depth" } else { "recorded poses" };
        let names: Vec<String> = inputs.test.iter().map(|p| p.display().to_string()).collect();
        return Err(Error::invalid(
            "--test",
            format!("no test snippet of {} has {lacks}: experiment scores depth and poses against them", names.join(", ")),
        ));
    }
    run_experiment(&train_dir, &test_dir, "train", out, &recipe, inputs.progress)
}

/// `paths` made absolute with links resolved (as given where that fails), for the recipe.
fn absolute(paths: &[PathBuf]) -> Vec<String> {
    paths.iter().map(|p| p.canonicalize().unwrap_or_else(|_| p.clone()).display().to_string()).collect()
}

/// Warns where a recording is both trained and tested on with overlapping frames: its
/// test scores are then partly scores on training frames.
fn warn_of_overlap(inputs: &ExperimentInputs) {
    let range = |f: &Option<FrameRange>| f.as_ref().map_or(0..usize::MAX, |f| f.0.clone());
    let (a, b) = (range(&inputs.train_frames), range(&inputs.test_frames));
    if a.start.max(b.start) >= a.end.min(b.end) {
        return;
    }
    for test in &inputs.test {
        if inputs.train.iter().any(|train| crate::io::same_path(train, test)) {
            let show = |f: &Option<FrameRange>| f.as_ref().map_or("all".to_string(), |f| f.to_string());
            eprintln!(
                "warning: {} is trained on (frames {}) and tested on (frames {}) with frames in common: its test scores are \
                 partly scores on training frames; give --train-frames and --test-frames that do not overlap",
                test.display(),
                show(&inputs.train_frames),
                show(&inputs.test_frames)
            );
        }
    }
}

/// Refuses an `out` that holds an experiment of another recipe: its prepared data and
/// models would be resumed as if they were this one's. The number of seeds may grow or
/// shrink (each seed trains into its own folder).
fn refuse_another_recipe(out: &Path, recipe: &ExperimentRecipe) -> Result<()> {
    let path = out.join("recipe.toml");
    let Ok(text) = std::fs::read_to_string(&path) else { return Ok(()) };
    let mut old: ExperimentRecipe = toml::from_str(&text).map_err(|e| Error::format(&path, e.message().to_string()))?;
    old.seeds = recipe.seeds;
    if &old != recipe {
        let (old_t, new_t) = (toml::to_string(&old).unwrap_or_default(), toml::to_string(recipe).unwrap_or_default());
        let only_in = |a: &str, b: &str| -> String {
            let lines: Vec<&str> = a.lines().filter(|l| !b.lines().any(|o| o == *l)).collect();
            if lines.is_empty() { "-".to_string() } else { lines.join("; ") }
        };
        return Err(Error::format(
            &path,
            format!(
                "this folder holds an experiment with another recipe (was: {}; now: {}); rerun with its settings to resume it, or use a new --out",
                only_in(&old_t, &new_t),
                only_in(&new_t, &old_t)
            ),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A recipe.toml written when the snippet length was `seq_len` reads the same, so
    /// that `experiment` resumes it rather than refusing it as another recipe.
    #[test]
    fn a_recipe_with_the_old_snippet_length_name_reads_the_same() {
        let recipe = ExperimentRecipe { snippet_len: 5, ..Default::default() };
        let text = toml::to_string(&recipe).unwrap();
        let old: ExperimentRecipe = toml::from_str(&text.replace("snippet_len", "seq_len")).unwrap();
        assert_eq!(old, recipe);
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("recipe.toml"), text.replace("snippet_len", "seq_len")).unwrap();
        refuse_another_recipe(dir.path(), &recipe).unwrap();
        let other = ExperimentRecipe { snippet_len: 3, ..recipe };
        assert!(refuse_another_recipe(dir.path(), &other).is_err(), "another snippet length is another recipe");
    }

    /// A recipe.toml written before UnSup's schedule was recorded reads as the constant
    /// rate it trained with: the cosine recipe is another recipe, the constant one the same.
    #[test]
    fn a_recipe_without_a_schedule_reads_as_constant() {
        let cosine = ExperimentRecipe::default();
        assert_eq!(cosine.unsup_schedule, crate::train::LrSchedule::Cosine);
        let text = toml::to_string(&cosine).unwrap();
        let old_text: String = text.lines().filter(|l| !l.starts_with("unsup_schedule")).map(|l| format!("{l}\n")).collect();
        assert_ne!(old_text, text);
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("recipe.toml"), old_text).unwrap();
        let err = refuse_another_recipe(dir.path(), &cosine).unwrap_err().to_string();
        assert!(err.contains("unsup_schedule = \"cosine\""), "{err}");
        let constant = ExperimentRecipe { unsup_schedule: crate::train::LrSchedule::Constant, ..cosine };
        refuse_another_recipe(dir.path(), &constant).unwrap();
    }
}
