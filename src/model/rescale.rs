//! Rescaling a trained model's depth unit: a self-supervised model's depth is known up
//! to one scale, and a weakly supervised run that starts from it (the paper's recipe)
//! would otherwise spend its first hundreds of steps moving that scale to metres while
//! PoseNet's translations, which must move with it, lag behind (on the demo the
//! validation ATE grew from 0.013 to 0.020 over 300 such steps). [`rescale_depth`]
//! moves both at once, before training, so the photometric objective stays where
//! self-supervision left it.

use burn::module::Param;
use burn::nn::conv::Conv2d;
use burn::tensor::{Tensor, TensorData};

use super::{ConvBnRelu, GeoNetModel, ModelConfig};

/// `model` (of configuration `config`) with its depth multiplied by `s` (every
/// disparity divided by it) and its poses' translations multiplied by `s` (rotations
/// unchanged), and the configuration that rebuilds it: depth and motion stay
/// consistent, so every view synthesis is unchanged. Exact: the disparity heads'
/// `a sigmoid(z) + b` become `(a / s) sigmoid(z) + b / s` (so their depth range, in the
/// new unit, is the old one times `s`), the decoder stages that read a coarser
/// disparity (their last input channel) have those input weights multiplied by `s`,
/// and PoseNet's prediction conv its translation rows. `s` must be positive and finite.
pub fn rescale_depth(model: &GeoNetModel, config: &ModelConfig, s: f64) -> (GeoNetModel, ModelConfig) {
    assert!(s.is_finite() && s > 0.0, "depth scale must be positive, got {s}");
    let mut out = model.clone();
    out.depth.disp_scale /= s;
    out.depth.min_disp /= s;
    for stage in [&mut out.depth.iconv3, &mut out.depth.iconv2, &mut out.depth.iconv1] {
        *stage = scale_last_input(stage, s);
    }
    out.pose.pred = scale_translation_rows(&out.pose.pred, s);
    let mut config = config.clone();
    config.depth.disp_scale /= s;
    config.depth.min_disp /= s;
    (out, config)
}

/// `unit` with the weights of its last input channel multiplied by `s`.
fn scale_last_input(unit: &ConvBnRelu, s: f64) -> ConvBnRelu {
    let weight = unit.conv.weight.val().detach();
    let [_, c_in, _, _] = weight.dims();
    let mut factor = vec![1.0f32; c_in];
    factor[c_in - 1] = s as f32;
    let factor = Tensor::<4>::from_data(TensorData::new(factor, [1, c_in, 1, 1]), (&weight.device(), weight.dtype()));
    let mut out = unit.clone();
    out.conv.weight = Param::from_tensor(weight * factor);
    out
}

/// PoseNet's prediction conv with its translation rows (`tx, ty, tz` of every
/// neighbour: channels `6 j .. 6 j + 3`) multiplied by `s`.
fn scale_translation_rows(pred: &Conv2d, s: f64) -> Conv2d {
    let weight = pred.weight.val().detach();
    let [c_out, _, _, _] = weight.dims();
    let factor: Vec<f32> = (0..c_out).map(|c| if c % 6 < 3 { s as f32 } else { 1.0 }).collect();
    let device = weight.device();
    let dtype = weight.dtype();
    let as_tensor = |shape: [usize; 4]| Tensor::<4>::from_data(TensorData::new(factor.clone(), shape), (&device, dtype));
    let mut out = pred.clone();
    out.weight = Param::from_tensor(weight * as_tensor([c_out, 1, 1, 1]));
    out.bias = pred.bias.as_ref().map(|bias| Param::from_tensor(bias.val().detach() * as_tensor([c_out, 1, 1, 1]).reshape([c_out])));
    out
}

#[cfg(test)]
mod tests {
    use burn::module::Module;
    use burn::tensor::{Device, Distribution};

    use super::*;
    use crate::model::EncoderKind;

    fn setup() -> (GeoNetModel, ModelConfig, Tensor<4>, Tensor<4>) {
        let device = Device::flex();
        device.seed(3);
        let mut config = ModelConfig::new(EncoderKind::Tiny);
        (config.snippet_len, config.height, config.width) = (3, 32, 48);
        let model = config.init(&device).valid();
        let images = Tensor::<4>::random([2, 3, 32, 48], Distribution::Uniform(-1.0, 1.0), &device);
        let snippet = Tensor::<4>::random([2, 9, 32, 48], Distribution::Uniform(-1.0, 1.0), &device);
        (model, config, images, snippet)
    }

    fn values<const D: usize>(t: Tensor<D>) -> Vec<f64> {
        t.to_data().convert::<f64>().try_to_vec::<f64>().unwrap()
    }

    fn close(x: f64, want: f64) -> bool {
        (x - want).abs() <= 1e-4 * want.abs().max(1e-3)
    }

    #[test]
    fn depth_and_translation_scale_together() {
        let (model, config, images, snippet) = setup();
        for s in [3.0, 0.4] {
            let (scaled, scaled_config) = rescale_depth(&model, &config, s);
            // Every scale's disparity divided by s.
            for (k, (d0, d1)) in model.depth.forward(images.clone()).into_iter().zip(scaled.depth.forward(images.clone())).enumerate() {
                for (x, y) in values(d0).into_iter().zip(values(d1)) {
                    assert!(close(y, x / s), "s = {s}, scale {k}: {y} vs {}", x / s);
                }
            }
            // Translations s times, rotations unchanged.
            let p0 = values(model.pose.forward_stacked(snippet.clone()));
            let p1 = values(scaled.pose.forward_stacked(snippet.clone()));
            for (i, (x, y)) in p0.iter().zip(&p1).enumerate() {
                let want = if i % 6 < 3 { x * s } else { *x };
                assert!(close(*y, want), "pose component {i}: {y} vs {want}");
            }
            // The configuration rebuilds the rescaled heads.
            let rebuilt = scaled_config.init(&Device::flex());
            assert_eq!((rebuilt.depth.disp_scale, rebuilt.depth.min_disp), (scaled.depth.disp_scale, scaled.depth.min_disp));
            assert!((scaled_config.depth.disp_scale * s - config.depth.disp_scale).abs() < 1e-12);
        }
    }

    #[test]
    fn scale_one_changes_nothing() {
        let (model, config, images, _) = setup();
        let (same, same_config) = rescale_depth(&model, &config, 1.0);
        assert_eq!(same_config, config);
        let d0 = values(model.depth.forward(images.clone()).remove(0));
        let d1 = values(same.depth.forward(images).remove(0));
        assert_eq!(d0, d1);
    }
}
