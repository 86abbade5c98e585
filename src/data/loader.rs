//! Batches of snippets for training: shuffled by seed, decoded and augmented in
//! parallel (rayon) on a background thread that stays a bounded number of batches
//! ahead of the training step.

use std::sync::Arc;
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;

use burn::tensor::{Device, Tensor, TensorData};
use nalgebra::{Matrix3, Matrix4};
use rayon::prelude::*;

use super::rectify::{Rectification, rectify_snippet, snippet_rotations};
use super::resize::{crop_planar, resize_depth_valid_mean, resize_rgb_area};
use super::rng::SplitMix64;
use super::snippet::{Snippet, SnippetDataset};
use crate::error::{Error, Result};
use crate::geometry::{Intrinsics, euler_to_rotation};

/// GeoNet's data augmentation (SPEC "Training defaults"; off by default in the authors'
/// code). Drawn once per sample, the same for all its frames.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Augmentation {
    /// Largest random up-scaling before cropping back to the original size; x and y
    /// scales are drawn independently in [1, max_scale] (GeoNet: 1.15).
    pub max_scale: f64,
    /// Probability of the photometric changes below (GeoNet: 0.5).
    pub colour_prob: f64,
    /// Gamma range, `I^gamma` on [0, 1] images (GeoNet: 0.8-1.2).
    pub gamma: (f64, f64),
    /// Brightness factor range (GeoNet: 0.5-2.0).
    pub brightness: (f64, f64),
    /// Per-channel colour factor range (GeoNet: 0.8-1.2).
    pub colour: (f64, f64),
    /// Probability of mirroring the whole snippet left to right (Monodepth2: 0.5; GeoNet
    /// and the default: 0): every frame and depth map, the principal point
    /// (`cx -> W - 1 - cx`) and the poses (`world_from_cam -> S world_from_cam S`,
    /// `S = diag(-1, 1, 1, 1)`), so the mirrored snippet is a consistent scene.
    #[serde(default)]
    pub flip_prob: f64,
    /// Probability of playing the snippet backwards: frames, depth maps and poses in
    /// reverse order (the reference stays in the middle), so each neighbour's motion
    /// changes sign. Off (0) by default. A PoseNet trained on forward walks can score a
    /// good ATE from its biases alone (the mean forward step of each neighbour slot);
    /// reversed snippets take that shortcut away.
    #[serde(default)]
    pub reverse_prob: f64,
    /// Largest random extra turn of each neighbour, degrees (0, the default: none). Each
    /// neighbour frame is re-rendered as if its camera had turned about its centre by
    /// `Rx(a) Ry(b) Rz(c)`, each angle uniform in `[-rotate_deg, rotate_deg]` and drawn
    /// per neighbour, with its depth map and pose turned alike (the homography `K R K^-1`
    /// of weak rectification, edges repeated), so the snippet stays a consistent scene.
    /// A PoseNet that fits a few hundred snippets can learn their turns by heart; with
    /// every neighbour's turn drawn afresh it has to read them from the images.
    #[serde(default)]
    pub rotate_deg: f64,
}

impl Default for Augmentation {
    fn default() -> Self {
        Self {
            max_scale: 1.15,
            colour_prob: 0.5,
            gamma: (0.8, 1.2),
            brightness: (0.5, 2.0),
            colour: (0.8, 1.2),
            flip_prob: 0.0,
            reverse_prob: 0.0,
            rotate_deg: 0.0,
        }
    }
}

impl Augmentation {
    /// No change at all: no scaling, no colour changes, no mirror, no reversal (the base
    /// that the single-change constructors and `train`'s `flip` / `reverse` without
    /// `augment` build on).
    pub fn identity() -> Self {
        Self { max_scale: 1.0, colour_prob: 0.0, ..Self::default() }
    }

    /// Only the left-right mirror with probability `prob`.
    pub fn flip_only(prob: f64) -> Self {
        Self { flip_prob: prob, ..Self::identity() }
    }

    /// Only the time reversal with probability `prob`.
    pub fn reverse_only(prob: f64) -> Self {
        Self { reverse_prob: prob, ..Self::identity() }
    }

    /// Only the random turns of the neighbours, up to `degrees` about each axis.
    pub fn rotate_only(degrees: f64) -> Self {
        Self { rotate_deg: degrees, ..Self::identity() }
    }
}

/// Options of [`Loader`].
#[derive(Debug, Clone, PartialEq)]
pub struct LoaderConfig {
    /// Samples per batch (paper: 4).
    pub batch_size: usize,
    /// Shuffle the samples every epoch.
    pub shuffle: bool,
    /// Seed of the shuffles and augmentations: a (seed, epoch) pair always gives the
    /// same batches.
    pub seed: u64,
    /// Augmentation, or `None` for none.
    pub augment: Option<Augmentation>,
    /// Drop the last incomplete batch of an epoch.
    pub drop_last: bool,
    /// Batches decoded ahead of the consumer.
    pub prefetch: usize,
    /// Resize every frame to `(height, width)` (intrinsics scaled), e.g. for data
    /// prepared at another size; `None` keeps the stored size.
    pub resize_to: Option<(usize, usize)>,
    /// Weak rectification of each snippet's neighbours, applied after `resize_to` and
    /// before augmentation (off by default).
    pub rectify: Rectification,
}

impl LoaderConfig {
    /// Shuffled batches of `batch_size` with seed 0, no augmentation, incomplete last
    /// batch dropped, 4 batches of prefetch.
    pub fn new(batch_size: usize) -> Self {
        Self {
            batch_size,
            shuffle: true,
            seed: 0,
            augment: None,
            drop_last: true,
            prefetch: 4,
            resize_to: None,
            rectify: Rectification::Off,
        }
    }

    /// For evaluation: every sample once, in dataset order, no augmentation, frames
    /// resized to `size` (height, width) when given.
    pub fn in_order(batch_size: usize, size: Option<(usize, usize)>) -> Self {
        Self { shuffle: false, drop_last: false, resize_to: size, ..Self::new(batch_size) }
    }
}

/// A batch of snippets on the host.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    /// Samples, B.
    pub batch_size: usize,
    /// Frames per sample, N.
    pub snippet_len: usize,
    /// Frame height, pixels.
    pub height: usize,
    /// Frame width, pixels.
    pub width: usize,
    /// Images `[B, N, 3, H, W]` in [-1, 1], frames in time order (reference in the middle).
    pub frames: Vec<f32>,
    /// Intrinsics of each sample's frames as they are in `frames` (after augmentation).
    pub intrinsics: Vec<Intrinsics>,
    /// Ground-truth depth `[B, N, H, W]`, metres, 0 = none; `None` when no sample has any.
    pub depth_m: Option<Vec<f32>>,
    /// Per sample, the N camera-to-world poses when known.
    pub world_from_cam: Vec<Option<Vec<Matrix4<f64>>>>,
    /// Per sample, `(seq, id)`.
    pub ids: Vec<(String, String)>,
}

/// A batch as burn tensors (f32).
#[derive(Debug, Clone)]
pub struct BatchTensors {
    /// `[B, N, 3, H, W]` in [-1, 1].
    pub frames: Tensor<5>,
    /// `[B, 3, 3]`, K of each sample.
    pub intrinsics: Tensor<3>,
    /// `[B, N, H, W]` metres, 0 = none.
    pub depth_m: Option<Tensor<4>>,
    /// `[B, N, H, W]`, 1 where `depth_m` is valid (> 0), else 0.
    pub depth_valid: Option<Tensor<4>>,
}

impl Batch {
    /// Frame `f` of sample `s` (planar, [-1, 1] in `frames`) as an image in [0, 1].
    pub fn frame_image(&self, s: usize, f: usize) -> crate::io::RgbImage {
        let (n, h, w) = (self.snippet_len, self.height, self.width);
        let start = (s * n + f) * 3 * h * w;
        let data = self.frames[start..start + 3 * h * w].iter().map(|v| (v + 1.0) * 0.5).collect();
        crate::io::RgbImage { width: w, height: h, data }
    }

    /// 1 where the ground-truth depth is valid (finite, > 0), `[B, N, H, W]`.
    pub fn depth_valid(&self) -> Option<Vec<f32>> {
        self.depth_m.as_ref().map(|d| d.iter().map(|&v| if v.is_finite() && v > 0.0 { 1.0 } else { 0.0 }).collect())
    }

    /// The ground-truth `src_from_ref` of each neighbour of sample `b`, in snippet order
    /// without the reference (see [`super::snippet::src_from_ref`]), when known.
    pub fn src_from_ref(&self, b: usize) -> Option<Vec<Matrix4<f64>>> {
        self.world_from_cam[b].as_deref().map(super::snippet::src_from_ref)
    }

    /// The recorded `src_from_ref` of each neighbour (snippet order without the
    /// reference) as `[batch, 4, 4]` f32 tensors on `device`, in PoseNet's place;
    /// `identity` gives the zero-motion transform instead. `None` when a sample has no
    /// recorded poses.
    pub fn src_from_ref_tensors(&self, identity: bool, device: &Device) -> Option<Vec<Tensor<3>>> {
        let per_sample = (0..self.batch_size).map(|s| self.src_from_ref(s)).collect::<Option<Vec<_>>>()?;
        Some(
            (0..self.snippet_len - 1)
                .map(|i| {
                    let data: Vec<f32> = per_sample
                        .iter()
                        .flat_map(|m| {
                            let m = if identity { Matrix4::identity() } else { m[i] };
                            (0..16).map(move |k| m[(k / 4, k % 4)] as f32)
                        })
                        .collect();
                    Tensor::<3>::from_data(TensorData::new(data, [self.batch_size, 4, 4]), device)
                })
                .collect(),
        )
    }

    /// The batch as tensors on `device`.
    pub fn to_tensors(&self, device: &Device) -> BatchTensors {
        let (b, n, h, w) = (self.batch_size, self.snippet_len, self.height, self.width);
        let frames = Tensor::<5>::from_data(TensorData::new(self.frames.clone(), [b, n, 3, h, w]), device);
        let k: Vec<f32> = self.intrinsics.iter().flat_map(|k| k.to_row_major().map(|v| v as f32)).collect();
        let intrinsics = Tensor::<3>::from_data(TensorData::new(k, [b, 3, 3]), device);
        let depth_m = self.depth_m.as_ref().map(|d| Tensor::<4>::from_data(TensorData::new(d.clone(), [b, n, h, w]), device));
        let depth_valid = self.depth_valid().map(|v| Tensor::<4>::from_data(TensorData::new(v, [b, n, h, w]), device));
        BatchTensors { frames, intrinsics, depth_m, depth_valid }
    }
}

/// Turns a [`SnippetDataset`] into batches.
#[derive(Debug, Clone)]
pub struct Loader {
    dataset: Arc<SnippetDataset>,
    config: LoaderConfig,
}

impl Loader {
    /// A loader over `dataset`. Errors: a batch size of 0, or larger than the dataset
    /// with `drop_last`.
    pub fn new(dataset: SnippetDataset, config: LoaderConfig) -> Result<Self> {
        if config.batch_size == 0 {
            return Err(Error::invalid("batch_size", "must be at least 1"));
        }
        if config.drop_last && config.batch_size > dataset.len() {
            return Err(Error::invalid(
                "batch_size",
                format!("{} is larger than the {} snippets of the dataset", config.batch_size, dataset.len()),
            ));
        }
        Ok(Self { dataset: Arc::new(dataset), config })
    }

    /// The dataset.
    pub fn dataset(&self) -> &SnippetDataset {
        &self.dataset
    }

    /// Batches in one epoch.
    pub fn batches_per_epoch(&self) -> usize {
        let (n, b) = (self.dataset.len(), self.config.batch_size);
        if self.config.drop_last { n / b } else { n.div_ceil(b) }
    }

    /// The dataset indices of epoch `epoch`, in batch order.
    pub fn epoch_order(&self, epoch: u64) -> Vec<usize> {
        let mut order: Vec<usize> = (0..self.dataset.len()).collect();
        if self.config.shuffle {
            SplitMix64::derive(self.config.seed, &[epoch]).shuffle(&mut order);
        }
        order
    }

    /// Decodes batch `index` of epoch `epoch` on the calling thread (samples in
    /// parallel with rayon).
    pub fn load_batch(&self, epoch: u64, index: usize) -> Result<Batch> {
        let order = self.epoch_order(epoch);
        let b = self.config.batch_size;
        let indices = &order[index * b..((index + 1) * b).min(order.len())];
        build_batch(&self.dataset, &self.config, epoch, indices)
    }

    /// The batches of epoch `epoch`, decoded on a background thread up to
    /// `config.prefetch` batches ahead. The iterator stops after the first error.
    pub fn epoch(&self, epoch: u64) -> BatchIter {
        let (tx, rx): (SyncSender<Result<Batch>>, Receiver<Result<Batch>>) = sync_channel(self.config.prefetch.max(1));
        let dataset = Arc::clone(&self.dataset);
        let config = self.config.clone();
        let order = self.epoch_order(epoch);
        let n_batches = self.batches_per_epoch();
        let handle = std::thread::Builder::new()
            .name("indoor-geonet-loader".into())
            .spawn(move || {
                let b = config.batch_size;
                for k in 0..n_batches {
                    let indices = &order[k * b..((k + 1) * b).min(order.len())];
                    let batch = build_batch(&dataset, &config, epoch, indices);
                    let failed = batch.is_err();
                    if tx.send(batch).is_err() || failed {
                        break;
                    }
                }
            })
            .expect("spawn the loader thread");
        BatchIter { rx: Some(rx), handle: Some(handle), done: false }
    }
}

/// The batches of one epoch (see [`Loader::epoch`]).
#[derive(Debug)]
pub struct BatchIter {
    rx: Option<Receiver<Result<Batch>>>,
    handle: Option<JoinHandle<()>>,
    done: bool,
}

impl Iterator for BatchIter {
    type Item = Result<Batch>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        match self.rx.as_ref().and_then(|rx| rx.recv().ok()) {
            Some(Ok(b)) => Some(Ok(b)),
            Some(Err(e)) => {
                self.done = true;
                Some(Err(e))
            }
            None => {
                self.done = true;
                None
            }
        }
    }
}

impl Drop for BatchIter {
    fn drop(&mut self) {
        // Dropping the receiver makes the producer's next send fail, so it stops.
        self.rx = None;
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// One decoded, augmented sample.
struct Sample {
    frames: Vec<f32>,
    intrinsics: Intrinsics,
    depth_m: Option<Vec<f32>>,
    poses: Option<Vec<Matrix4<f64>>>,
    id: (String, String),
    size: (usize, usize),
}

fn build_batch(dataset: &SnippetDataset, config: &LoaderConfig, epoch: u64, indices: &[usize]) -> Result<Batch> {
    // The random scale and crop are drawn once per batch (GeoNet), the colour changes per
    // sample.
    let mut batch_rng = SplitMix64::derive(config.seed, &[epoch, indices.first().copied().unwrap_or(0) as u64, 2]);
    let scale_crop = config.augment.as_ref().map(|aug| {
        let m = aug.max_scale.max(1.0);
        [batch_rng.uniform(1.0, m), batch_rng.uniform(1.0, m), batch_rng.next_f64(), batch_rng.next_f64()]
    });
    let samples: Vec<Sample> = indices
        .par_iter()
        .map(|&i| {
            let snippet = dataset.load(i)?;
            let mut rng = SplitMix64::derive(config.seed, &[epoch, i as u64, 1]);
            prepare_sample(snippet, config, scale_crop, &mut rng)
        })
        .collect::<Result<Vec<_>>>()?;
    let n = dataset.snippet_len();
    let (h, w) = samples[0].size;
    for (s, &i) in samples.iter().zip(indices) {
        if s.size != (h, w) {
            let (seq, id) = &dataset.entries()[i];
            return Err(Error::invalid(
                "batch",
                format!(
                    "snippet {seq} {id} has frames of {}x{} but {} {} has {w}x{h}; set LoaderConfig::resize_to",
                    s.size.1, s.size.0, samples[0].id.0, samples[0].id.1
                ),
            ));
        }
    }
    let any_depth = samples.iter().any(|s| s.depth_m.is_some());
    let depth_m = any_depth.then(|| {
        let mut out = Vec::with_capacity(samples.len() * n * h * w);
        for s in &samples {
            match &s.depth_m {
                Some(d) => out.extend_from_slice(d),
                None => out.resize(out.len() + n * h * w, 0.0),
            }
        }
        out
    });
    let mut frames = Vec::with_capacity(samples.len() * n * 3 * h * w);
    for s in &samples {
        frames.extend_from_slice(&s.frames);
    }
    Ok(Batch {
        batch_size: samples.len(),
        snippet_len: n,
        height: h,
        width: w,
        frames,
        intrinsics: samples.iter().map(|s| s.intrinsics).collect(),
        depth_m,
        world_from_cam: samples.iter().map(|s| s.poses.clone()).collect(),
        ids: samples.into_iter().map(|s| s.id).collect(),
    })
}

/// Resizes (when asked), augments (when asked) and maps a snippet to [-1, 1].
/// `scale_crop`: the batch's `[sx, sy, crop u, crop v]` when augmenting.
fn prepare_sample(snippet: Snippet, config: &LoaderConfig, scale_crop: Option<[f64; 4]>, rng: &mut SplitMix64) -> Result<Sample> {
    let n = snippet.len();
    let (mut h, mut w) = (snippet.height, snippet.width);
    let mut k = snippet.intrinsics;
    let mut frames = snippet.frames;
    let mut depth = snippet.depth_m;
    let mut poses: Option<Vec<Matrix4<f64>>> = snippet.poses.map(|p| p.into_iter().map(|(_, m)| m).collect());
    let resize_all = |frames: &[f32], depth: Option<&Vec<f32>>, w0: usize, h0: usize, w1: usize, h1: usize| {
        let mut f = Vec::with_capacity(n * 3 * w1 * h1);
        for fr in frames.chunks(3 * w0 * h0) {
            f.extend_from_slice(&resize_rgb_area(fr, 3, w0, h0, w1, h1));
        }
        let d = depth.map(|d| {
            let mut out = Vec::with_capacity(n * w1 * h1);
            for dm in d.chunks(w0 * h0) {
                out.extend_from_slice(&resize_depth_valid_mean(dm, w0, h0, w1, h1));
            }
            out
        });
        (f, d)
    };
    let crop_all = |data: &[f32], channels: usize, w1: usize, h1: usize, x0: usize, y0: usize, w: usize, h: usize| {
        let mut out = Vec::with_capacity(n * channels * w * h);
        for fr in data.chunks(channels * w1 * h1) {
            out.extend_from_slice(&crop_planar(fr, channels, w1, h1, x0, y0, w, h));
        }
        out
    };
    if let Some((th, tw)) = config.resize_to
        && (th, tw) != (h, w)
    {
        k = k.resized(tw as f64 / w as f64, th as f64 / h as f64);
        (frames, depth) = resize_all(&frames, depth.as_ref(), w, h, tw, th);
        (h, w) = (th, tw);
    }
    if config.rectify != Rectification::Off {
        let what = format!("{} {}", snippet.seq, snippet.id);
        let rotations = snippet_rotations(config.rectify, &frames, n, (h, w), &k, poses.as_deref(), &what)?;
        rectify_snippet(&mut frames, depth.as_deref_mut(), poses.as_deref_mut(), (h, w), &k, &rotations);
    }
    if let Some(aug) = &config.augment {
        // Drawn only when asked for, so that runs without it keep their random stream.
        if aug.rotate_deg > 0.0 {
            let turns = random_turns(n, aug.rotate_deg, rng);
            rectify_snippet(&mut frames, depth.as_deref_mut(), poses.as_deref_mut(), (h, w), &k, &turns);
        }
        // Random scale then crop back (SfMLearner / GeoNet `random_scaling` + `random_cropping`).
        let [sx, sy, ux, uy] = scale_crop.expect("drawn when augmenting");
        let (w1, h1) = (((w as f64 * sx) as usize).max(w), ((h as f64 * sy) as usize).max(h));
        let x0 = ((ux * (w1 - w + 1) as f64) as usize).min(w1 - w);
        let y0 = ((uy * (h1 - h + 1) as f64) as usize).min(h1 - h);
        if (w1, h1) != (w, h) {
            let (f, d) = resize_all(&frames, depth.as_ref(), w, h, w1, h1);
            frames = crop_all(&f, 3, w1, h1, x0, y0, w, h);
            depth = d.map(|d| crop_all(&d, 1, w1, h1, x0, y0, w, h));
            k = k.resized(w1 as f64 / w as f64, h1 as f64 / h as f64).cropped(x0 as f64, y0 as f64);
        }
        // Photometric changes (GeoNet `augment_image_pair`): gamma, brightness, colour.
        if rng.next_f64() < aug.colour_prob {
            let gamma = rng.uniform(aug.gamma.0, aug.gamma.1) as f32;
            let brightness = rng.uniform(aug.brightness.0, aug.brightness.1) as f32;
            let colour: [f32; 3] = std::array::from_fn(|_| rng.uniform(aug.colour.0, aug.colour.1) as f32);
            // x^gamma through a table with linear interpolation (powf per pixel is slow).
            const LUT: usize = 1024;
            let table: Vec<f32> = (0..=LUT).map(|k| (k as f32 / LUT as f32).powf(gamma)).collect();
            let plane = h * w;
            for (p, chunk) in frames.chunks_mut(plane).enumerate() {
                let gain = brightness * colour[p % 3];
                for v in chunk {
                    let x = v.clamp(0.0, 1.0) * LUT as f32;
                    let k = (x as usize).min(LUT - 1);
                    let g = table[k] + (table[k + 1] - table[k]) * (x - k as f32);
                    *v = (g * gain).clamp(0.0, 1.0);
                }
            }
        }
        // Drawn only when asked for, so that runs without it keep their random stream.
        if aug.flip_prob > 0.0 && rng.next_f64() < aug.flip_prob {
            mirror_rows(&mut frames, w);
            if let Some(d) = depth.as_mut() {
                mirror_rows(d, w);
            }
            k = k.mirrored(w);
            let s = Matrix4::from_diagonal(&nalgebra::Vector4::new(-1.0, 1.0, 1.0, 1.0));
            if let Some(p) = poses.as_mut() {
                for m in p {
                    *m = s * *m * s;
                }
            }
        }
        if aug.reverse_prob > 0.0 && rng.next_f64() < aug.reverse_prob {
            reverse_frames(&mut frames, n);
            if let Some(d) = depth.as_mut() {
                reverse_frames(d, n);
            }
            if let Some(p) = poses.as_mut() {
                p.reverse();
            }
        }
    }
    for v in &mut frames {
        *v = *v * 2.0 - 1.0;
    }
    debug_assert_eq!(frames.len(), n * 3 * h * w);
    Ok(Sample { frames, intrinsics: k, depth_m: depth, poses, id: (snippet.seq, snippet.id), size: (h, w) })
}

/// A random turn `src_from_rect` for each of a snippet's `n` frames (the identity for
/// the reference, in the middle): `Rx Ry Rz` with each angle uniform in
/// `[-degrees, degrees]`.
fn random_turns(n: usize, degrees: f64, rng: &mut SplitMix64) -> Vec<Matrix3<f64>> {
    let max = degrees.to_radians();
    (0..n)
        .map(|i| {
            if i == n / 2 {
                return Matrix3::identity();
            }
            let [a, b, c] = std::array::from_fn(|_| rng.uniform(-max, max));
            euler_to_rotation(a, b, c)
        })
        .collect()
}

/// Reverses the order of the `n` equal frames of `data` in place.
fn reverse_frames(data: &mut [f32], n: usize) {
    let size = data.len() / n.max(1);
    let reversed: Vec<f32> = data.chunks(size).rev().flatten().copied().collect();
    data.copy_from_slice(&reversed);
}

/// Reverses every row of `width` values in place (planar images and depth maps).
fn mirror_rows(data: &mut [f32], width: usize) {
    for row in data.chunks_mut(width) {
        row.reverse();
    }
}
