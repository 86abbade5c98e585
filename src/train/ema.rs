//! An exponential moving average of the weights (Polyak averaging), the model a run
//! validates and writes when `optim.ema_decay > 0`.
//!
//! On the short CPU runs of the demo and `experiment`, one validation's depth and pose
//! scores differ from the next by 30-60% (docs/diagnostics.md): the weights a
//! run stops at are a draw from that spread. The average over the last few hundred steps
//! is not. Training itself (gradients, Adam) runs on the raw weights, as in TensorFlow's
//! `ExponentialMovingAverage` and timm's `ModelEmaV2`; batch-norm running statistics are
//! averaged like the weights.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Tensor, TensorData};

use crate::model::GeoNetModel;

/// The running average of a model's float tensors (weights and batch-norm statistics).
///
/// The average lives on the host as one `Vec<f32>` per tensor, blended in place as each
/// parameter is read: a tensor expression per parameter cost the tiny demo model a
/// quarter of its step time in backend dispatch. [`Self::model`] builds the network
/// from it when a run validates or writes a checkpoint.
#[derive(Debug, Clone)]
pub struct WeightAverage {
    decay: f64,
    updates: u64,
    values: Vec<Vec<f32>>,
    template: GeoNetModel,
}

impl WeightAverage {
    /// Starts the average at `model` (an inference-side model, e.g. `model.valid()`),
    /// as if it had been updated `updates` times (0 for a new run, the step for a
    /// resumed one).
    pub fn new(decay: f64, model: GeoNetModel, updates: u64) -> Self {
        let values = host_values(&model);
        Self { decay, updates, values, template: model }
    }

    /// The decay of the next update: `min(decay, (1 + n) / (10 + n))` after `n`
    /// updates, TensorFlow's `num_updates` warm-up, so that the first steps' weights do
    /// not dominate a short run's average.
    pub fn next_decay(&self) -> f64 {
        let n = self.updates as f64;
        self.decay.min((1.0 + n) / (10.0 + n))
    }

    /// `average <- d * average + (1 - d) * current` for every float tensor, `d` =
    /// [`Self::next_decay`]. `current` must have the average's architecture (pass the
    /// inference copy, `model.valid()`).
    pub fn update(&mut self, current: &GeoNetModel) {
        let keep = self.next_decay() as f32;
        let mut blend = Blend { values: self.values.iter_mut(), keep };
        current.visit(&mut blend);
        assert!(blend.values.next().is_none(), "the model has fewer tensors than the average");
        self.updates += 1;
    }

    /// The averaged model (on the device the average was started from).
    pub fn model(&self) -> GeoNetModel {
        let mut load = Load { values: self.values.iter() };
        self.template.clone().map(&mut load)
    }
}

/// Every float tensor of `model` in visiting order, on the host as f32.
fn host_values(model: &GeoNetModel) -> Vec<Vec<f32>> {
    let mut c = Collect(Vec::new());
    model.visit(&mut c);
    c.0
}

struct Collect(Vec<Vec<f32>>);

/// Blends each float tensor of the visited model into the next stored average, in place.
struct Blend<'a> {
    values: std::slice::IterMut<'a, Vec<f32>>,
    keep: f32,
}

impl ModuleVisitor for Blend<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let avg = self.values.next().expect("the model has as many tensors as the average");
        let data = param.val().into_data();
        let widened;
        let current: &[f32] = match data.as_slice::<f32>() {
            Ok(values) => values,
            Err(_) => {
                widened = data.clone().try_into_vec_as::<f32>().expect("float data");
                &widened
            }
        };
        assert_eq!(avg.len(), current.len(), "the average and the model differ in a tensor's size");
        let keep = self.keep;
        for (a, c) in avg.iter_mut().zip(current) {
            *a = keep * *a + (1.0 - keep) * c;
        }
    }
}

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push(param.val().into_data().try_into_vec_as::<f32>().expect("float data"));
    }
}

/// Replaces each float tensor by the next stored one, in the same visiting order, with
/// the template's shape, dtype and device.
struct Load<'a> {
    values: std::slice::Iter<'a, Vec<f32>>,
}

impl ModuleMapper for Load<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let values = self.values.next().expect("the model has as many tensors as the average").clone();
        param.map(|t| {
            let (shape, dtype, device) = (t.shape(), t.dtype(), t.device());
            Tensor::from_data(TensorData::new(values, shape).convert_dtype(dtype), &device)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::cpu;

    fn floats(m: &GeoNetModel) -> Vec<f32> {
        host_values(m).concat()
    }

    /// Two updates towards fixed models give the closed-form blend, tensor by tensor
    /// (batch-norm statistics included), with the warm-up decays 1/10 and 2/11.
    #[test]
    fn the_average_is_the_closed_form_blend() {
        let dev = cpu();
        let config = crate::model::tiny_test_model(32, 32);
        dev.seed(1);
        let a = config.init(&dev);
        dev.seed(2);
        let b = config.init(&dev);
        dev.seed(3);
        let c = config.init(&dev);
        let (fa, fb, fc) = (floats(&a), floats(&b), floats(&c));
        let mut avg = WeightAverage::new(0.99, a, 0);
        assert!((avg.next_decay() - 0.1).abs() < 1e-12);
        avg.update(&b);
        assert!((avg.next_decay() - 2.0 / 11.0).abs() < 1e-12);
        avg.update(&c);
        let got = floats(&avg.model());
        assert_eq!(got.len(), fa.len());
        let (d1, d2) = (0.1f32, 2.0f32 / 11.0);
        let mut worst = 0.0f32;
        for i in 0..got.len() {
            let want = (fa[i] * d1 + fb[i] * (1.0 - d1)) * d2 + fc[i] * (1.0 - d2);
            worst = worst.max((got[i] - want).abs() / want.abs().max(1e-3));
        }
        assert!(worst < 1e-5, "largest relative error {worst}");
        // Far into a run the configured decay applies.
        let late = WeightAverage::new(0.99, c, 10_000);
        assert!((late.next_decay() - 0.99).abs() < 1e-12);
    }
}
