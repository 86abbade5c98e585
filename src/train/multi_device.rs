//! Data-parallel training over several devices in one process, through burn's own
//! multi-device gradients (`burn::optim::MultiGradientsParams`, what burn's
//! `step_multi` and its multi-device trainer use): one model replica per device, each
//! batch split across them, forward and backward on each device in its own thread, the
//! gradients gathered onto the main device and one optimiser update there.
//!
//! # What the update is
//! Each part's loss is weighted by its share of the batch (`b_i / B`), so the summed
//! gradient is the batch-size-weighted mean of the parts' gradients: with the parts'
//! losses being means over their samples, that is the gradient of one device's loss
//! over the whole batch, exactly for the per-sample terms, and up to two differences
//! that every data-parallel trainer without synchronised batch norm has: batch norm
//! normalises each part with its own statistics (its running statistics are burn's
//! `RunningState`s, averaged over the replicas' threads), and a loss averaged over the
//! valid pixels of the whole batch (the masked photometric and supervision terms)
//! becomes a share-weighted mean of per-part averages. `tests` check both: two devices
//! equal gradient accumulation over the same parts on one device, to float tolerance.
//!
//! # Why gathered before the update
//! `MultiGradientsParams::remove` sums a parameter's gradients from every device on one
//! of them (`to_device`, then `+`); `ModuleOptimizer::step_multi` calls it per parameter
//! inside the update. Here it is called for every parameter before the update, into one
//! `GradientsParams` on the main device, so that the non-finite check, the gradient
//! norms in the log and the update itself see the same summed gradient as one device's
//! step does (`step_multi` would consume the gradients inside the update, leaving the
//! norms unknowable, and leave each parameter on whichever device summed it).

use std::ops::Range;

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{GradientsParams, MultiGradientsParams};
use burn::tensor::{Device, Tensor};

use super::{LearningRates, StepValues, apply_gradients, batch_losses, check_terms, term_values};
use crate::error::{Error, Result};
use crate::infer::SnippetBatch;
use crate::loss::LossConfig;
use crate::model::GeoNetModel;

/// The sample ranges of a batch of `batch` samples split over `devices` devices, as even
/// as the batch allows (the first `batch % devices` parts one sample larger).
///
/// Errors: no device, or fewer samples than devices (a device would get nothing).
pub fn split_batch(batch: usize, devices: usize) -> Result<Vec<Range<usize>>> {
    if devices == 0 || batch < devices {
        return Err(Error::invalid(
            "devices",
            format!("a batch of {batch} samples cannot be split over {devices} devices: every device needs one"),
        ));
    }
    let (base, extra) = (batch / devices, batch % devices);
    let mut start = 0;
    Ok((0..devices)
        .map(|i| {
            let len = base + usize::from(i < extra);
            let r = start..start + len;
            start += len;
            r
        })
        .collect())
}

/// One part's gradients and its loss terms.
struct PartResult {
    depth: GradientsParams,
    pose: GradientsParams,
    terms: [f64; 5],
}

/// Forward and backward of `replica` on its part, the loss weighted by `share`.
fn part_gradients(replica: &GeoNetModel, part: &SnippetBatch, loss: &LossConfig, share: f64) -> PartResult {
    let terms = batch_losses(replica, part, loss);
    let values = term_values(&terms);
    let mut raw = terms.total.mul_scalar(share).backward();
    let pose = GradientsParams::from_module(&mut raw, &replica.pose);
    let depth = GradientsParams::from_module(&mut raw, &replica.depth);
    PartResult { depth, pose, terms: values }
}

/// Gathers every trainable parameter's gradients of `module` from all devices (summed
/// by burn's `MultiGradientsParams::remove`) into one set on `main`.
fn gather(module: &impl Module, mut multi: MultiGradientsParams, main: &Device) -> GradientsParams {
    struct Gather<'a> {
        multi: MultiGradientsParams,
        out: GradientsParams,
        main: &'a Device,
    }
    impl ModuleVisitor for Gather<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some((grad, _)) = self.multi.remove::<D>(param.id) {
                self.out.register::<D>(param.id, grad.to_device(self.main));
            }
        }
    }
    let mut g = Gather { multi: std::mem::take(&mut multi), out: GradientsParams::new(), main };
    module.visit(&mut g);
    g.out
}

/// The gathered gradients of one batch split over devices, on the main device.
struct Gathered {
    depth: GradientsParams,
    pose: GradientsParams,
    /// The share-weighted means of the parts' loss terms.
    terms: [f64; 5],
}

/// Forward and backward of every part on its device, each in its own thread, and the
/// gradients gathered onto `devices[0]`.
fn gathered_gradients(
    model: &GeoNetModel,
    parts: &[SnippetBatch],
    devices: &[Device],
    shares: &[f64],
    loss: &LossConfig,
) -> Result<Gathered> {
    assert!(parts.len() == devices.len() && parts.len() == shares.len() && !parts.is_empty(), "one part, device and share each");
    let main = &devices[0];
    // Replicas forked before any thread starts (forking moves the shared batch-norm
    // running statistics, which the threads then read); a fork is a new autodiff leaf
    // even on the same device, so every replica's graph is its own.
    let replicas: Vec<GeoNetModel> =
        devices.iter().enumerate().map(|(i, d)| if i == 0 { model.clone() } else { model.clone().fork(d) }).collect();
    let results: Vec<PartResult> = std::thread::scope(|scope| {
        let handles: Vec<_> = replicas
            .iter()
            .zip(parts)
            .zip(shares)
            .map(|((replica, part), &share)| scope.spawn(move || part_gradients(replica, part, loss, share)))
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().map_err(|_| Error::invalid("devices", "a device's forward or backward pass panicked")))
            .collect::<Result<Vec<_>>>()
    })?;
    let mut terms = [0.0; 5];
    for (r, &share) in results.iter().zip(shares) {
        for (t, v) in terms.iter_mut().zip(r.terms) {
            *t += share * v;
        }
    }
    let (mut depth_parts, mut pose_parts) = (Vec::new(), Vec::new());
    for (r, d) in results.into_iter().zip(devices) {
        depth_parts.push((r.depth, d.clone()));
        pose_parts.push((r.pose, d.clone()));
    }
    let depth = gather(&model.depth, MultiGradientsParams { grads: depth_parts }, main);
    let pose = gather(&model.pose, MultiGradientsParams { grads: pose_parts }, main);
    Ok(Gathered { depth, pose, terms })
}

/// One optimisation step of `model` (on `devices[0]`, the main device) over `parts`
/// (part `i` on `devices[i]`, `shares[i]` its fraction of the batch): as
/// [`super::optimisation_step`] does on one device, with the forward and backward of
/// each part in its own thread on its own device and the gradients gathered (see the
/// module docs). The loss terms returned are the share-weighted means of the parts'.
#[allow(clippy::too_many_arguments)]
pub fn multi_device_step(
    model: GeoNetModel,
    optim: &mut burn::optim::ModuleOptimizer,
    parts: &[SnippetBatch],
    devices: &[Device],
    shares: &[f64],
    loss: &LossConfig,
    lr: LearningRates,
    step: u64,
    batch_ids: &str,
) -> Result<(GeoNetModel, StepValues)> {
    let Gathered { depth, pose, terms } = gathered_gradients(&model, parts, devices, shares, loss)?;
    check_terms(&terms, step, batch_ids)?;
    let (model, values) = apply_gradients(model, optim, (depth, pose), lr, terms, step, batch_ids)?;
    // Back onto the main device whatever the replicas moved (the running statistics).
    Ok((model.fork(&devices[0]), values))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Intrinsics;
    use crate::train::{FusedAdam, optimisation_step};

    /// Every trainable parameter's gradient in `grads`, by visiting order of `module`.
    fn gradients_of(module: &impl Module, grads: &GradientsParams) -> Vec<Vec<f32>> {
        struct Collect<'a>(&'a GradientsParams, Vec<Vec<f32>>);
        impl ModuleVisitor for Collect<'_> {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                if let Some(g) = self.0.get::<D>(param.id) {
                    self.1.push(g.into_data().try_into_vec_as::<f32>().expect("float data"));
                }
            }
        }
        let mut c = Collect(grads, Vec::new());
        module.visit(&mut c);
        c.1
    }

    fn weights(module: &impl Module) -> Vec<f32> {
        struct Collect(Vec<f32>);
        impl ModuleVisitor for Collect {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                if param.val().is_require_grad() {
                    self.0.extend(param.val().into_data().try_into_vec_as::<f32>().expect("float data"));
                }
            }
        }
        let mut c = Collect(Vec::new());
        module.visit(&mut c);
        c.0
    }

    /// A batch of 4 distinct 3-frame snippets at 32x32.
    fn batch(device: &Device) -> SnippetBatch {
        let frames: Vec<f32> = (0..4 * 3 * 3 * 32 * 32).map(|i| ((i * 7919) % 251) as f32 / 125.0 - 1.0).collect();
        let k = [Intrinsics::new(30.0, 30.0, 15.5, 15.5); 4];
        SnippetBatch::from_host(&frames, [4, 3, 3, 32, 32], &k, None, device)
    }

    /// One device with the whole batch is exactly the single-device step.
    #[test]
    fn one_device_is_the_single_device_step() {
        let device = Device::flex().autodiff();
        let model = crate::model::tiny_test_model(32, 32).init(&device);
        let b = batch(&device);
        let loss = LossConfig::default();
        let rates = LearningRates::uniform(1e-3);
        let mut a = FusedAdam::new(0.9, 0.999, 1e-8).init();
        let mut c = FusedAdam::new(0.9, 0.999, 1e-8).init();
        let (single, sv) = optimisation_step(model.clone(), &mut a, &b, &loss, rates, 1, "x").unwrap();
        let (multi, mv) = multi_device_step(model, &mut c, std::slice::from_ref(&b), &[device], &[1.0], &loss, rates, 1, "x").unwrap();
        assert_eq!(weights(&single), weights(&multi));
        assert_eq!(sv.terms, mv.terms);
        assert_eq!(sv.grad_norm, mv.grad_norm);
    }

    /// The reference of the tests below, gradient accumulation computed independently of
    /// the module: both halves through one graph on one device, each loss weighted 0.5;
    /// DepthNet's and PoseNet's gradients and the weighted total loss.
    fn accumulated_halves(model: &GeoNetModel, halves: &[SnippetBatch], loss: &LossConfig) -> (GradientsParams, GradientsParams, f64) {
        let terms: Vec<_> = halves.iter().map(|p| batch_losses(model, p, loss)).collect();
        let total = terms[0].total.clone().mul_scalar(0.5) + terms[1].total.clone().mul_scalar(0.5);
        let total_value = total.clone().into_scalar::<f64>();
        let mut raw = total.backward();
        let pose = GradientsParams::from_module(&mut raw, &model.pose);
        let depth = GradientsParams::from_module(&mut raw, &model.depth);
        (depth, pose, total_value)
    }

    /// Two replicas, each with half the batch, sum to the gradient of the share-weighted
    /// losses of the same halves in one graph on `devices[0]` (gradient accumulation): the
    /// split, the weighting, the threads and burn's gather, checked against an
    /// independent computation, to `tol` of the network's largest gradient.
    fn check_two_replicas(devices: [Device; 2], tol: f32) {
        let model = crate::model::tiny_test_model(32, 32).init(&devices[0]);
        let b = batch(&devices[0]);
        let loss = LossConfig::default();
        let ranges = split_batch(4, 2).unwrap();
        let parts: Vec<SnippetBatch> = ranges.iter().zip(&devices).map(|(r, d)| b.part(r.clone(), d)).collect();
        let got = gathered_gradients(&model, &parts, &devices, &[0.5, 0.5], &loss).unwrap();
        // The reference: both halves through one graph on the main device.
        let here: Vec<SnippetBatch> = ranges.iter().map(|r| b.part(r.clone(), &devices[0])).collect();
        let (depth, pose, expect_total) = accumulated_halves(&model, &here, &loss);
        let compared = [
            ("depth", gradients_of(&model.depth, &got.depth), gradients_of(&model.depth, &depth)),
            ("pose", gradients_of(&model.pose, &got.pose), gradients_of(&model.pose, &pose)),
        ];
        for (name, module_got, module_ref) in compared {
            assert_eq!(module_got.len(), module_ref.len(), "{name}: gradients for every parameter");
            assert!(!module_ref.is_empty());
            let scale = module_ref.iter().flatten().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-12);
            for (g, r) in module_got.iter().zip(&module_ref) {
                let diff = g.iter().zip(r).fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
                assert!(diff <= tol * scale, "{name}: gradients differ by {diff} (the network's largest {scale})");
            }
        }
        assert!((got.terms[0] - expect_total).abs() < 1e-4 * expect_total.abs(), "{} vs {expect_total}", got.terms[0]);
    }

    /// Ten steps over two replicas end at the weights of ten steps of gradient
    /// accumulation over the same halves on one device (the same kernels on the same
    /// device: equal to 1e-6, the measured difference being 0).
    #[test]
    fn ten_steps_over_two_replicas_match_ten_accumulated_steps() {
        let cpu = Device::flex().autodiff();
        let start = crate::model::tiny_test_model(32, 32).init(&cpu);
        let b = batch(&cpu);
        let loss = LossConfig::default();
        let rates = LearningRates::uniform(1e-3);
        let parts: Vec<SnippetBatch> = split_batch(4, 2).unwrap().into_iter().map(|r| b.part(r, &cpu)).collect();
        let (mut multi, mut single) = (start.clone(), start);
        let (mut optim_multi, mut optim_single) = (FusedAdam::new(0.9, 0.999, 1e-8).init(), FusedAdam::new(0.9, 0.999, 1e-8).init());
        for step in 1..=10 {
            multi = multi_device_step(multi, &mut optim_multi, &parts, &[cpu.clone(), cpu.clone()], &[0.5, 0.5], &loss, rates, step, "x")
                .unwrap()
                .0;
            let (depth, pose, _) = accumulated_halves(&single, &parts, &loss);
            single = optim_single.step(rates.depth, single, depth);
            single = optim_single.step(rates.pose, single, pose);
        }
        let (a, b) = (weights(&multi), weights(&single));
        assert_eq!(a.len(), b.len());
        let diff = a.iter().zip(&b).fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
        assert!(diff <= 1e-6, "weights differ by {diff} after ten steps");
    }

    /// Both replicas on the CPU device (forked, so each has its own graph): the same
    /// kernels, so to float rounding of the summation order.
    #[test]
    fn two_cpu_replicas_sum_to_the_accumulated_gradient() {
        let cpu = Device::flex().autodiff();
        check_two_replicas([cpu.clone(), cpu], 1e-5);
    }

    /// The CPU device and wgpu's (lavapipe in CI): two backends, two sets of kernels, so
    /// to the cross-device tolerance of `tests/wgpu.rs` (1e-3 of the largest gradient).
    #[cfg(feature = "wgpu")]
    #[test]
    fn the_cpu_and_wgpu_sum_to_the_accumulated_gradient() {
        let cpu = Device::flex().autodiff();
        let (gpu, _) = crate::device::DeviceSpec::WgpuCpu.open().expect("a wgpu adapter (CI installs mesa-vulkan-drivers)");
        check_two_replicas([cpu, gpu.autodiff()], 1e-3);
    }

    #[test]
    fn batches_split_as_evenly_as_they_can() {
        assert_eq!(split_batch(4, 2).unwrap(), vec![0..2, 2..4]);
        assert_eq!(split_batch(5, 2).unwrap(), vec![0..3, 3..5]);
        assert_eq!(split_batch(7, 3).unwrap(), vec![0..3, 3..5, 5..7]);
        assert_eq!(split_batch(4, 1).unwrap(), vec![0..4]);
        let e = split_batch(1, 2).unwrap_err().to_string();
        assert!(e.contains("a batch of 1 samples cannot be split over 2 devices"), "{e}");
        assert!(split_batch(4, 0).is_err());
    }
}
