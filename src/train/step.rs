//! One training step's losses: the image and ground-truth pyramids of a batch and the
//! total loss of the networks' prediction ([`crate::infer::predict`]).

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::module::adaptive_avg_pool2d;
use burn::tensor::{Tensor, TensorData};

use crate::infer::{Prediction, SnippetBatch, predict_batch};
use crate::loss::{LossConfig, LossTerms, ScaleBatch, downsample_depth, total_loss};
use crate::model::{GeoNetModel, NUM_SCALES};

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

/// The losses of a batch: predictions, the area-resized image pyramid (SPEC
/// "Geometry"), intrinsics and hole-aware ground truth per scale, then
/// [`total_loss`].
///
/// Where the model refines its poses ([`crate::infer::predict_batch`]) the views are
/// synthesised with the refined poses (PoseNet's translation length, the search's
/// rotation and direction), and PoseNet learns the rest from a teacher term added to the
/// total: the mean absolute difference between its rotation angles and the refined ones
/// (radians) plus that between the unit vectors of its translation and the refined one,
/// weighted by [`POSE_TEACHER_WEIGHT`].
pub fn batch_losses(model: &GeoNetModel, batch: &SnippetBatch, config: &LossConfig) -> LossTerms {
    let prediction = predict_batch(model, batch);
    losses_of_prediction(&prediction, batch, config)
}

/// Weight of the teacher term of [`batch_losses`], against the photometric gradient
/// that PoseNet's translation gets (its rotation gets none from the warp: the refined
/// rotation is a constant there).
pub const POSE_TEACHER_WEIGHT: f64 = 1.0;

/// [`batch_losses`] for an existing prediction.
pub fn losses_of_prediction(prediction: &Prediction, batch: &SnippetBatch, config: &LossConfig) -> LossTerms {
    let mut terms = losses_of_warps(prediction, batch, config);
    if let Some(own) = &prediction.posenet_vecs {
        let [b, n_src, _] = own.dims();
        let part = |v: &Tensor<3>, r: std::ops::Range<usize>| v.clone().slice([0..b, 0..n_src, r]);
        let unit = |t: Tensor<3>| t.clone() / (t.clone() * t).sum_dim(2).sqrt().clamp_min(1e-6);
        let refined = prediction.pose_vecs.clone().detach();
        let rotation = (part(own, 3..6) - part(&refined, 3..6)).abs().mean();
        let direction = (unit(part(own, 0..3)) - unit(part(&refined, 0..3))).abs().mean();
        let teacher = (rotation + direction).mul_scalar(POSE_TEACHER_WEIGHT);
        terms.total = terms.total + teacher;
    }
    terms
}

fn losses_of_warps(prediction: &Prediction, batch: &SnippetBatch, config: &LossConfig) -> LossTerms {
    let [_, _, h, w] = batch.frames[0].dims();
    let scales: Vec<ScaleBatch> = (0..config.num_scales.clamp(1, NUM_SCALES))
        .map(|k| {
            let size = [h >> k, w >> k];
            let resize = |t: &Tensor<4>| {
                if k == 0 { t.clone() } else { adaptive_avg_pool2d(t.clone(), size) }
            };
            ScaleBatch {
                frames: batch.frames.iter().map(resize).collect(),
                disps: prediction.disps[k].clone(),
                intrinsics: intrinsics_at_scale(batch.intrinsics.clone(), k),
                depth_gt: batch
                    .depth_gt
                    .as_ref()
                    .map(|gt| gt.iter().map(|d| if k == 0 { d.clone() } else { downsample_depth(d.clone(), size) }).collect()),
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
    use crate::geometry::Intrinsics;

    #[test]
    fn block_gradient_norms_split_the_whole_norm_by_network() {
        let device = burn::tensor::Device::flex().autodiff();
        device.seed(3);
        let config = crate::model::tiny_test_model(32, 32);
        let model = config.init(&device);
        let frames: Vec<f32> = (0..3 * 3 * 32 * 32).map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0).collect();
        let k = [Intrinsics::new(30.0, 30.0, 15.5, 15.5)];
        let batch = SnippetBatch::from_host(&frames, [1, 3, 3, 32, 32], &k, None, &device);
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

    /// `sqrt(|a - b|^2 / |b|^2)` over every parameter gradient of `module` (`|b|^2` from
    /// [`gradient_sq_norm`]); a gradient in one set and not the other is an error.
    fn relative_distance<M: Module>(module: &M, a: &GradientsParams, b: &GradientsParams) -> f64 {
        struct Distance<'a> {
            grads: [&'a GradientsParams; 2],
            sum: f64,
        }
        impl ModuleVisitor for Distance<'_> {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                match (self.grads[0].get::<D>(param.id), self.grads[1].get::<D>(param.id)) {
                    (Some(a), Some(b)) => {
                        let d = a - b;
                        self.sum += (d.clone() * d).sum().into_scalar::<f64>();
                    }
                    (None, None) => {}
                    _ => panic!("a parameter {:?} has a gradient in one run only", param.id),
                }
            }
        }
        let mut v = Distance { grads: [a, b], sum: 0.0 };
        module.visit(&mut v);
        let norm_sq = gradient_sq_norm(module, b);
        assert!(norm_sq > 0.0, "no gradient");
        (v.sum / norm_sq).sqrt()
    }

    /// Three frames of a texture moving right by two pixels a frame, each snippet its own
    /// texture (batch norm in training mode needs images that differ), for `snippets`
    /// snippets, `[B, N, 3, 32, 48]` row-major.
    fn moving_texture(snippets: usize) -> Vec<f32> {
        (0..snippets * 3 * 3 * 32 * 48)
            .map(|i| {
                let (x, y, c, f, b) = (i % 48, i / 48 % 32, i / (48 * 32) % 3, i / (48 * 32 * 3) % 3, i / (48 * 32 * 9));
                let (fx, fy) = (0.2 + 0.37 * b as f32, 0.9 - 0.29 * b as f32);
                let (x, y) = ((x + 2 * f) as f32, y as f32);
                let u = x * fx + y * 0.17 * fy + b as f32;
                ((u.sin() * (y * fy + c as f32).cos()) + (x * y * 0.013 * fx).sin() * 0.5) * 0.6
            })
            .collect()
    }

    /// The tiny test model at 32x48 with weights that do not depend on the process-wide
    /// generator (which tests running in parallel draw from, so that a seeded `init` is
    /// not reproducible under `cargo test`): every convolution weight `U(-b, b)`, `b =
    /// sqrt(3 / fan_in)`, drawn by a SplitMix64 seeded with its parameter's position;
    /// convolution biases 0; batch-norm scales 1 and shifts 0, as `init` makes them.
    fn fixed_weights_model(device: &burn::tensor::Device) -> GeoNetModel {
        struct Fixed(u64);
        impl burn::module::ModuleMapper for Fixed {
            fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
                self.0 += 1;
                let k = self.0;
                param.map(|t| {
                    let (dims, device) = (t.dims(), t.device());
                    let len = dims.iter().product::<usize>();
                    let values: Vec<f32> = if D == 4 {
                        let bound = (3.0 / (dims[1] * dims[2] * dims[3]) as f64).sqrt();
                        let mut rng = crate::data::SplitMix64::new(k);
                        (0..len).map(|_| rng.uniform(-bound, bound) as f32).collect()
                    } else {
                        let ones = t.clone().into_data().iter::<f32>().all(|v| v == 1.0);
                        vec![if ones { 1.0 } else { 0.0 }; len]
                    };
                    Tensor::<D>::from_data(TensorData::new(values, dims), &device).require_grad()
                })
            }
        }
        let model = crate::model::tiny_test_model(32, 48).init(device);
        model.map(&mut Fixed(0))
    }

    /// `frames` with every value multiplied by `1 + e`, `e` drawn from `U(-2^-9, 2^-9)`
    /// (up to half of bf16's unit roundoff 2^-8: a perturbation below bf16's resolution).
    fn perturbed(frames: &[f32]) -> Vec<f32> {
        frames.iter().enumerate().map(|(i, v)| v * (1.0 + ((i * 7919 % 1000) as f32 / 500.0 - 1.0) * 2f32.powi(-9))).collect()
    }

    // The gradients of a freshly initialised network are ill-conditioned: batch norm in
    // training mode divides by the spread of a few images' features, the losses' L1
    // terms and the bilinear warp's derivative jump where a residual changes sign or a
    // sample crosses a pixel (at initialisation the disparities are nearly flat and the
    // warps nearly the identity). DepthNet's f32 gradients move by 11-15% when the frames
    // move by up to 2^-9, PoseNet's by 77% (the warp's kinks). So the tests below bound
    // bf16's change of DepthNet's gradients by that of such a perturbation in f32
    // (2.0-2.5x it, measured; bounded at 4x) and by half their size
    // (a sign flip, zeros or an unrelated gradient fail), and leave PoseNet's to the
    // loss; each kernel's rounding is tested exactly in `cpu::conv`.

    #[test]
    fn bf16_products_move_depthnets_gradients_as_bf16_noise_in_the_images_does() {
        // A smooth objective (a fixed weighting of every disparity map) through DepthNet
        // with its batch norms in training mode.
        let device = burn::tensor::Device::flex().autodiff();
        let model = fixed_weights_model(&device);
        // Six different images (the first frame of six snippets).
        let frames = moving_texture(6);
        let first: Vec<f32> = frames.chunks(9 * 32 * 48).flat_map(|s| s[..3 * 32 * 48].to_vec()).collect();
        let grads = |images: &[f32], bf16: bool| {
            let images = Tensor::<4>::from_data(TensorData::new(images.to_vec(), [6, 3, 32, 48]), &device);
            let disps = crate::model::with_bf16_products(bf16, || model.depth.forward(images));
            let objective = disps
                .into_iter()
                .map(|d| {
                    let weights = d.clone().detach().mul_scalar(0.0).add_scalar(1.0).cumsum(3).sin();
                    (d * weights).sum()
                })
                .reduce(|a, b| a + b)
                .expect("disparity maps");
            GradientsParams::from_grads(objective.backward(), &model)
        };
        let f32_grads = grads(&first, false);
        let bf16 = relative_distance(&model.depth, &grads(&first, true), &f32_grads);
        let noise = relative_distance(&model.depth, &grads(&perturbed(&first), false), &f32_grads);
        // Measured: 0.27 against 0.11.
        assert!(
            bf16 > 1e-4 && bf16 < 4.0 * noise && bf16 < 0.5,
            "DepthNet's gradients: bf16 moves them by {bf16}, bf16 noise in the images by {noise}"
        );
    }

    #[test]
    fn a_bf16_step_moves_depthnets_gradients_and_the_loss_as_bf16_noise_in_the_frames_does() {
        // Measured: DepthNet's gradients 0.31 against 0.15 relative, the loss 3.1%
        // against 1.7%.
        let device = burn::tensor::Device::flex().autodiff();
        let model = fixed_weights_model(&device);
        let k = [Intrinsics::new(40.0, 40.0, 23.5, 15.5); 2];
        let frames = moving_texture(2);
        let step = |frames: &[f32], bf16: bool| {
            let batch = SnippetBatch::from_host(frames, [2, 3, 3, 32, 48], &k, None, &device);
            let terms = crate::model::with_bf16_products(bf16, || batch_losses(&model, &batch, &LossConfig::default()));
            let total = terms.total.clone().into_scalar::<f64>();
            (total, GradientsParams::from_grads(terms.total.backward(), &model))
        };
        let ((loss32, g32), (loss16, g16), (loss_noisy, g_noisy)) =
            (step(&frames, false), step(&frames, true), step(&perturbed(&frames), false));
        let (bf16, noise) = (relative_distance(&model.depth, &g16, &g32), relative_distance(&model.depth, &g_noisy, &g32));
        assert!(
            bf16 > 1e-4 && bf16 < 4.0 * noise && bf16 < 0.5,
            "the step's DepthNet gradients: bf16 moves them by {bf16}, bf16 noise in the frames by {noise}"
        );
        let (loss_bf16, loss_noise) = ((loss16 - loss32).abs() / loss32, (loss_noisy - loss32).abs() / loss32);
        assert!(loss_bf16 < 4.0 * loss_noise + 1e-3, "the loss: bf16 moves it by {loss_bf16}, bf16 noise in the frames by {loss_noise}");
    }
}
