//! One training step's forward pass: both networks on a batch of snippets, the image
//! and ground-truth pyramids, and the total loss.

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::module::adaptive_avg_pool2d;
use burn::tensor::{DType, Tensor, TensorData};

use crate::geometry::{Intrinsics, pose_vec_to_transform};
use crate::loss::{LossConfig, LossTerms, ScaleBatch, downsample_depth, total_loss};
use crate::model::{GeoNetModel, NUM_SCALES};

/// A batch of snippets on a device, ready for the networks.
#[derive(Debug, Clone)]
pub struct TrainBatch {
    /// The N frames in snippet order (reference = index N/2), each `[batch, 3, H, W]`
    /// in [-1, 1].
    pub frames: Vec<Tensor<4>>,
    /// Full-resolution intrinsics of each sample, `[batch, 3, 3]`.
    pub intrinsics: Tensor<3>,
    /// Ground-truth depth of each frame, each `[batch, 1, H, W]` in metres (0 = none),
    /// or `None` when no sample of the batch has any.
    pub depth_gt: Option<Vec<Tensor<4>>>,
}

impl TrainBatch {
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
        assert_eq!(
            frames.len(),
            b * n * c * h * w,
            "frames do not match shape {shape:?}"
        );
        assert_eq!(intrinsics.len(), b, "one intrinsics per sample");
        let all = Tensor::<5>::from_data(TensorData::new(frames.to_vec(), shape), device);
        let frames = (0..n)
            .map(|i| {
                all.clone()
                    .slice([0..b, i..i + 1, 0..c, 0..h, 0..w])
                    .reshape([b, c, h, w])
            })
            .collect();
        let k: Vec<f64> = intrinsics.iter().flat_map(|k| k.to_row_major()).collect();
        let intrinsics =
            Tensor::<3>::from_data(TensorData::new(k, [b, 3, 3]), (device, DType::F32));
        let depth_gt = depth_m.map(|d| {
            assert_eq!(
                d.len(),
                b * n * h * w,
                "depth does not match shape {shape:?}"
            );
            let all = Tensor::<4>::from_data(TensorData::new(d.to_vec(), [b, n, h, w]), device);
            (0..n)
                .map(|i| all.clone().slice([0..b, i..i + 1, 0..h, 0..w]))
                .collect()
        });
        Self {
            frames,
            intrinsics,
            depth_gt,
        }
    }
}

impl TrainBatch {
    /// A loader batch on `device`; its ground-truth depth only `with_depth` (weakly
    /// supervised training and evaluation, not unsupervised training).
    pub fn from_batch(
        batch: &crate::data::Batch,
        with_depth: bool,
        device: &burn::tensor::Device,
    ) -> Self {
        let depth = if with_depth {
            batch.depth_m.as_deref()
        } else {
            None
        };
        Self::from_host(
            &batch.frames,
            [
                batch.batch_size,
                batch.snippet_len,
                3,
                batch.height,
                batch.width,
            ],
            &batch.intrinsics,
            depth,
            device,
        )
    }
}

/// Scales batched intrinsics to pyramid scale `k` (fx, fy, cx, cy divided by 2^k).
///
/// # Shapes
/// - `k_full`: `[batch, 3, 3]`; output `[batch, 3, 3]`
pub fn intrinsics_at_scale(k_full: Tensor<3>, scale: usize) -> Tensor<3> {
    if scale == 0 {
        return k_full;
    }
    let s = 1.0 / (1u64 << scale) as f64;
    let diag = Tensor::<3>::from_data(
        TensorData::new(vec![s, 0.0, 0.0, 0.0, s, 0.0, 0.0, 0.0, 1.0], [1, 3, 3]),
        (&k_full.device(), k_full.dtype()),
    );
    let [b, _, _] = k_full.dims();
    diag.expand([b, 3, 3]).matmul(k_full)
}

/// Predicted poses (T_{r->s}) of each neighbour, `[batch, 4, 4]` each, and the
/// disparities of every frame per scale.
pub struct Prediction {
    /// Per scale (finest first), per frame, `[batch, 1, H_k, W_k]`.
    pub disps: Vec<Vec<Tensor<4>>>,
    /// Per neighbour (snippet order without the reference), `[batch, 4, 4]`.
    pub src_from_ref: Vec<Tensor<3>>,
    /// PoseNet's raw output, `[batch, N-1, 6]`.
    pub pose_vecs: Tensor<3>,
}

/// Runs DepthNet on every frame (stacked on the batch axis) and PoseNet on the snippet.
pub fn predict(model: &GeoNetModel, frames: &[Tensor<4>]) -> Prediction {
    let n = frames.len();
    let disps_stacked = model.depth.forward(Tensor::cat(frames.to_vec(), 0));
    let disps = disps_stacked.into_iter().map(|d| d.chunk(n, 0)).collect();
    let (src_from_ref, pose_vecs) = predict_poses(model, frames);
    Prediction {
        disps,
        src_from_ref,
        pose_vecs,
    }
}

/// PoseNet alone on the snippet: T_{r->s} of each neighbour (`[batch, 4, 4]`, snippet
/// order without the reference) and the raw output `[batch, N-1, 6]`.
pub fn predict_poses(model: &GeoNetModel, frames: &[Tensor<4>]) -> (Vec<Tensor<3>>, Tensor<3>) {
    let n = frames.len();
    let [b, _, _, _] = frames[0].dims();
    let reference = n / 2;
    let neighbours: Vec<Tensor<4>> = frames
        .iter()
        .enumerate()
        .filter(|(i, _)| *i != reference)
        .map(|(_, f)| f.clone())
        .collect();
    let pose_vecs = model.pose.forward(frames[reference].clone(), &neighbours);
    let src_from_ref = (0..n - 1)
        .map(|i| {
            pose_vec_to_transform(
                pose_vecs
                    .clone()
                    .slice([0..b, i..i + 1, 0..6])
                    .reshape([b, 6]),
            )
        })
        .collect();
    (src_from_ref, pose_vecs)
}

/// The losses of a batch: predictions, the area-resized image pyramid (SPEC
/// "Geometry"), intrinsics and hole-aware ground truth per scale, then
/// [`total_loss`].
pub fn batch_losses(model: &GeoNetModel, batch: &TrainBatch, config: &LossConfig) -> LossTerms {
    let prediction = predict(model, &batch.frames);
    losses_of_prediction(&prediction, batch, config)
}

/// [`batch_losses`] for an existing prediction.
pub fn losses_of_prediction(
    prediction: &Prediction,
    batch: &TrainBatch,
    config: &LossConfig,
) -> LossTerms {
    let [_, _, h, w] = batch.frames[0].dims();
    let scales: Vec<ScaleBatch> = (0..config.num_scales.clamp(1, NUM_SCALES))
        .map(|k| {
            let size = [h >> k, w >> k];
            let resize = |t: &Tensor<4>| {
                if k == 0 {
                    t.clone()
                } else {
                    adaptive_avg_pool2d(t.clone(), size)
                }
            };
            ScaleBatch {
                frames: batch.frames.iter().map(resize).collect(),
                disps: prediction.disps[k].clone(),
                intrinsics: intrinsics_at_scale(batch.intrinsics.clone(), k),
                depth_gt: batch.depth_gt.as_ref().map(|gt| {
                    gt.iter()
                        .map(|d| {
                            if k == 0 {
                                d.clone()
                            } else {
                                downsample_depth(d.clone(), size)
                            }
                        })
                        .collect()
                }),
            }
        })
        .collect();
    total_loss(&scales, &prediction.src_from_ref, config)
}

/// Sum of squares of every parameter gradient of `module` (non-finite when any
/// gradient is); parameters without a gradient count 0.
pub fn gradient_sq_norm<M: Module>(module: &M, grads: &GradientsParams) -> f64 {
    struct Norm<'a> {
        grads: &'a GradientsParams,
        total: f64,
    }
    impl ModuleVisitor for Norm<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.get::<D>(param.id) {
                self.total += (g.clone() * g).sum().into_scalar::<f64>();
            }
        }
    }
    let mut v = Norm { grads, total: 0.0 };
    module.visit(&mut v);
    v.total
}

/// Gradient L2 norms of the three blocks, `[DepthNet encoder, DepthNet decoder and
/// disparity heads, PoseNet]`: where learning stalls, these show which half gets no
/// signal.
pub fn block_gradient_norms(model: &GeoNetModel, grads: &GradientsParams) -> [f64; 3] {
    // One pass over the model; the module path (GeoNetModel's `depth` / `pose` fields,
    // DepthNet's `encoder`) says which block a parameter belongs to.
    struct Blocks<'a> {
        grads: &'a GradientsParams,
        path: Vec<String>,
        sums: [f64; 3],
    }
    impl ModuleVisitor for Blocks<'_> {
        fn enter_module(&mut self, name: &str, _container_type: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.get::<D>(param.id) {
                let block = match (self.path.first().map(String::as_str), self.path.get(1).map(String::as_str)) {
                    (Some("pose"), _) => 2,
                    (_, Some("encoder")) => 0,
                    _ => 1,
                };
                self.sums[block] += (g.clone() * g).sum().into_scalar::<f64>();
            }
        }
    }
    let mut v = Blocks { grads, path: Vec::new(), sums: [0.0; 3] };
    model.visit(&mut v);
    v.sums.map(f64::sqrt)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{DepthNetConfig, EncoderKind, ModelConfig};

    #[test]
    fn block_gradient_norms_split_the_whole_norm_by_network() {
        let device = burn::tensor::Device::default().autodiff();
        device.seed(3);
        let config = ModelConfig { depth: DepthNetConfig::new(EncoderKind::Tiny), seq_len: 3, height: 32, width: 32 };
        let model = config.init(&device);
        let frames: Vec<f32> = (0..3 * 3 * 32 * 32).map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0).collect();
        let k = [Intrinsics::new(30.0, 30.0, 15.5, 15.5)];
        let batch = TrainBatch::from_host(&frames, [1, 3, 3, 32, 32], &k, None, &device);
        let terms = batch_losses(&model, &batch, &LossConfig::default());
        let grads = GradientsParams::from_grads(terms.total.backward(), &model);
        let [encoder, decoder, pose] = block_gradient_norms(&model, &grads);
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * b.max(1e-12);
        assert!(encoder > 0.0 && decoder > 0.0 && pose > 0.0, "{encoder} {decoder} {pose}");
        assert!(close(encoder * encoder, gradient_sq_norm(&model.depth.encoder, &grads)));
        assert!(close(pose * pose, gradient_sq_norm(&model.pose, &grads)));
        assert!(close(encoder * encoder + decoder * decoder, gradient_sq_norm(&model.depth, &grads)));
        assert!(close(encoder * encoder + decoder * decoder + pose * pose, gradient_sq_norm(&model, &grads)));
    }
}
