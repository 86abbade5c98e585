//! Snippet batches as tensors: what DepthNet and PoseNet take, for training, validation,
//! evaluation and inference alike.

use burn::tensor::{DType, Tensor, TensorData};

use crate::geometry::Intrinsics;

/// A batch of snippets on a device, ready for the networks.
#[derive(Debug, Clone)]
pub struct SnippetBatch {
    /// The N frames in snippet order (reference = index N/2), each `[batch, 3, H, W]`
    /// in [-1, 1].
    pub frames: Vec<Tensor<4>>,
    /// Full-resolution intrinsics of each sample, `[batch, 3, 3]`.
    pub intrinsics: Tensor<3>,
    /// Ground-truth depth of each frame, each `[batch, 1, H, W]` in metres (0 = none),
    /// or `None` when no sample of the batch has any.
    pub depth_gt: Option<Vec<Tensor<4>>>,
    /// The intrinsics of `intrinsics`, as given (f64; the tensor holds them in f32), for
    /// the host-side pose refinement ([`super::refine_batch_poses`]).
    pub intrinsics_host: Vec<Intrinsics>,
}

impl SnippetBatch {
    /// Builds a batch on `device` from host data.
    ///
    /// # Shapes
    /// - `frames`: `[batch, N, 3, H, W]` row-major in [-1, 1]
    /// - `intrinsics`: one per sample
    /// - `depth_m`: `[batch, N, H, W]`, 0 where there is no ground truth
    pub fn from_host(
        frames: &[f32],
        shape: [usize; 5],
        intrinsics: &[Intrinsics],
        depth_m: Option<&[f32]>,
        device: &burn::tensor::Device,
    ) -> Self {
        let [b, n, c, h, w] = shape;
        assert_eq!(frames.len(), b * n * c * h * w, "frames do not match shape {shape:?}");
        assert_eq!(intrinsics.len(), b, "one intrinsics per sample");
        let all = Tensor::<5>::from_data(TensorData::new(frames.to_vec(), shape), device);
        let frames = (0..n).map(|i| all.clone().slice([0..b, i..i + 1, 0..c, 0..h, 0..w]).reshape([b, c, h, w])).collect();
        let intrinsics_host = intrinsics.to_vec();
        let k: Vec<f64> = intrinsics.iter().flat_map(|k| k.to_row_major()).collect();
        let intrinsics = Tensor::<3>::from_data(TensorData::new(k, [b, 3, 3]), (device, DType::F32));
        let depth_gt = depth_m.map(|d| {
            assert_eq!(d.len(), b * n * h * w, "depth does not match shape {shape:?}");
            let all = Tensor::<4>::from_data(TensorData::new(d.to_vec(), [b, n, h, w]), device);
            (0..n).map(|i| all.clone().slice([0..b, i..i + 1, 0..h, 0..w])).collect()
        });
        Self { frames, intrinsics, depth_gt, intrinsics_host }
    }
}

impl SnippetBatch {
    /// The samples `samples` of this batch, moved to `device` (one device's part of a
    /// batch split for data-parallel training).
    pub fn part(&self, samples: std::ops::Range<usize>, device: &burn::tensor::Device) -> Self {
        let (start, len) = (samples.start, samples.len());
        let cut4 = |t: &Tensor<4>| t.clone().narrow(0, start, len).to_device(device);
        Self {
            frames: self.frames.iter().map(cut4).collect(),
            intrinsics: self.intrinsics.clone().narrow(0, start, len).to_device(device),
            depth_gt: self.depth_gt.as_ref().map(|d| d.iter().map(cut4).collect()),
            intrinsics_host: self.intrinsics_host[samples].to_vec(),
        }
    }

    /// A loader batch on `device`; its ground-truth depth only `with_depth` (weakly
    /// supervised training and evaluation, not unsupervised training).
    pub fn from_batch(batch: &crate::data::Batch, with_depth: bool, device: &burn::tensor::Device) -> Self {
        let depth = if with_depth { batch.depth_m.as_deref() } else { None };
        Self::from_host(
            &batch.frames,
            [batch.batch_size, batch.snippet_len, 3, batch.height, batch.width],
            &batch.intrinsics,
            depth,
            device,
        )
    }
}
