//! One training step's losses: the image and ground-truth pyramids of a batch and the
//! total loss of the networks' prediction ([`crate::infer::predict`]).

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::module::adaptive_avg_pool2d;
use burn::tensor::{Tensor, TensorData};

use crate::infer::{Prediction, SnippetBatch, predict};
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
pub fn batch_losses(model: &GeoNetModel, batch: &SnippetBatch, config: &LossConfig) -> LossTerms {
    let prediction = predict(model, &batch.frames);
    losses_of_prediction(&prediction, batch, config)
}

/// [`batch_losses`] for an existing prediction.
pub fn losses_of_prediction(prediction: &Prediction, batch: &SnippetBatch, config: &LossConfig) -> LossTerms {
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
}
