//! A dedicated training-mode batch norm for the CPU (flex) backend, forward and backward.
//!
//! Written by hand because burn 0.22's default `batch_norm_train` (which flex keeps)
//! computes the batch statistics through two transposed copies of the activation
//! (`swap_dims(0, 1)` + reshape) and four more elementwise passes, and its backward
//! through two more transposed copies and seven passes; in a ResNet-50 training step the
//! transposes alone were ~6% of the time (perf). Here the per-channel sums read the NCHW
//! planes in place (f64 accumulation), and the output and the input gradient are one
//! pass each. Semantics are burn's: the batch mean and the biased batch variance
//! normalise the input and are what the running statistics are updated with.
//!
//! [`batch_norm_relu`] also takes the residual add and the ReLU that follow a batch norm
//! in every ResNet and decoder unit into the same output pass, and their backward into
//! the batch norm's: burn's add and ReLU ran on the calling thread, one pass and one
//! allocation each way (perf: a fifth of a ResNet-50 training step's serial time).

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, NodeGuard, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, AutodiffBackend, Dispatch, Flex, backend_extension};
use burn::nn::BatchNorm;
use burn::tensor::Tensor;
use rayon::prelude::*;

use crate::kernel::{Real, by_dtype, env_flag, generic_forced, new_tensor, runs_on_cpu_kernels, slice, through_relu};

/// Training-mode batch norm as a backend operation.
#[backend_extension(Flex, Autodiff)]
pub trait BatchNormTrainBackend: burn::backend::Backend {
    /// Normalises `x` `[B, C, H, W]` per channel with its batch mean and biased variance,
    /// then scales by `gamma` and shifts by `beta` (`[C]`), then applies a ReLU where
    /// `relu`. Returns the output, the mean and the variance (`[C]`, not differentiated).
    fn batch_norm_train_planes(x: FloatTensor<Self>, gamma: FloatTensor<Self>, beta: FloatTensor<Self>, relu: bool, epsilon: f64) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);

    /// [`Self::batch_norm_train_planes`] with `residual` (`x`'s shape) added before the
    /// ReLU.
    fn batch_norm_train_planes_residual(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        residual: FloatTensor<Self>,
        relu: bool,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
}

/// `bn.forward(x)`, through the dedicated kernel where it applies (training mode on an
/// autodiff flex device, f32 or f64, the generic kernels not forced), with the running
/// statistics updated as burn does (`running = (1 - momentum) running + momentum batch`).
/// `INDOOR_GEONET_BURN_BN=1` selects burn's batch norm alone, for before/after timing.
pub fn batch_norm(bn: &BatchNorm, x: Tensor<4>) -> Tensor<4> {
    if !dedicated(bn, &x, None) {
        return bn.forward(x);
    }
    let (gamma, beta) = (bn.gamma.val().into_dispatch(), bn.beta.val().into_dispatch());
    let (out, mean, var) = <Dispatch as BatchNormTrainBackend>::batch_norm_train_planes(x.into_dispatch(), gamma, beta, false, bn.epsilon);
    update_running(bn, mean, var);
    Tensor::from_dispatch(out)
}

/// `relu(bn(x) + residual)` (no residual where `None`): in one pass through the
/// dedicated kernel where [`batch_norm`]'s applies (and the residual is on the same
/// device and dtype), else through [`batch_norm`], an add and burn's ReLU.
/// `INDOOR_GEONET_UNFUSED_BN_RELU=1` keeps the separate add and ReLU, for before/after
/// timing.
pub fn batch_norm_relu(bn: &BatchNorm, x: Tensor<4>, residual: Option<Tensor<4>>) -> Tensor<4> {
    static UNFUSED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    if !dedicated(bn, &x, residual.as_ref()) || env_flag(&UNFUSED, "INDOOR_GEONET_UNFUSED_BN_RELU") {
        let y = batch_norm(bn, x);
        return burn::tensor::activation::relu(match residual {
            Some(r) => y + r,
            None => y,
        });
    }
    let (x, gamma, beta) = (x.into_dispatch(), bn.gamma.val().into_dispatch(), bn.beta.val().into_dispatch());
    let (out, mean, var) = match residual {
        Some(r) => <Dispatch as BatchNormTrainBackend>::batch_norm_train_planes_residual(x, gamma, beta, r.into_dispatch(), true, bn.epsilon),
        None => <Dispatch as BatchNormTrainBackend>::batch_norm_train_planes(x, gamma, beta, true, bn.epsilon),
    };
    update_running(bn, mean, var);
    Tensor::from_dispatch(out)
}

/// Whether the dedicated kernel runs `bn` on `x` (and `residual`).
fn dedicated(bn: &BatchNorm, x: &Tensor<4>, residual: Option<&Tensor<4>>) -> bool {
    static BURN_BN: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let training = x.device().is_autodiff() && bn.training.is_enabled();
    let residual_fits = residual.is_none_or(|r| r.dims() == x.dims() && r.dtype() == x.dtype() && runs_on_cpu_kernels(&[x, r]));
    training && !generic_forced() && !env_flag(&BURN_BN, "INDOOR_GEONET_BURN_BN") && runs_on_cpu_kernels(&[x]) && bn.gamma.val().dtype() == x.dtype() && residual_fits
}

/// Updates `bn`'s running statistics with a batch's mean and variance as burn does.
fn update_running(bn: &BatchNorm, mean: burn::backend::DispatchTensor, var: burn::backend::DispatchTensor) {
    let update = |running: &burn::module::RunningState<Tensor<1>>, batch: Tensor<1>| {
        let device = batch.device();
        let value = running.value_sync().to_device(&device);
        let batch = batch.cast(value.dtype());
        let value = value.mul_scalar(1.0 - bn.momentum).add(batch.mul_scalar(bn.momentum));
        running.update(value.detach());
    };
    update(&bn.running_mean, Tensor::<1>::from_dispatch(mean));
    update(&bn.running_var, Tensor::<1>::from_dispatch(var));
}

/// Sizes of the input: images, channels, pixels per plane.
#[derive(Clone, Copy, Debug)]
struct Planes {
    b: usize,
    c: usize,
    hw: usize,
}

impl Planes {
    fn of(x: &FlexTensor) -> Self {
        let s = x.layout().shape();
        assert!(s.num_dims() == 4, "batch_norm_train_planes: x [B, C, H, W], got {s:?}");
        Self { b: s[0], c: s[1], hw: s[2] * s[3] }
    }

    /// Values per channel.
    fn count(&self) -> f64 {
        (self.b * self.hw) as f64
    }

    /// Channel `c`'s planes of `data`, one per image.
    fn channel<'a, T>(&self, data: &'a [T], c: usize) -> impl Iterator<Item = &'a [T]> {
        (0..self.b).map(move |b| &data[(b * self.c + c) * self.hw..][..self.hw])
    }
}

/// Per-channel batch mean and biased variance (two passes, f64).
fn statistics<T: Real>(x: &[T], p: Planes) -> (Vec<f64>, Vec<f64>) {
    (0..p.c)
        .into_par_iter()
        .map(|c| {
            let mean = p.channel(x, c).flatten().map(|v| v.to_f64()).sum::<f64>() / p.count();
            let var = p.channel(x, c).flatten().map(|v| (v.to_f64() - mean).powi(2)).sum::<f64>() / p.count();
            (mean, var)
        })
        .unzip()
}

/// `out[b, c] = f(c, x[b, c], extra[b, c])` plane by plane, in parallel.
fn map_planes<T: Real>(x: &[T], extra: &[T], p: Planes, f: impl Fn(usize, &[T], &[T], &mut [T]) + Sync) -> Vec<T> {
    let mut out = vec![T::default(); x.len()];
    out.par_chunks_mut(p.hw.max(1)).enumerate().for_each(|(i, dst)| {
        let src = &x[i * p.hw..][..p.hw];
        let more = if extra.is_empty() { extra } else { &extra[i * p.hw..][..p.hw] };
        f(i % p.c, src, more, dst);
    });
    out
}

fn forward_typed<T: Real>(x: &FlexTensor, gamma: &FlexTensor, beta: &FlexTensor, residual: Option<&FlexTensor>, relu: bool, epsilon: f64) -> (FlexTensor, Vec<f64>, Vec<f64>) {
    let p = Planes::of(x);
    let (xs, gs, bs) = (slice::<T>(x), slice::<T>(gamma), slice::<T>(beta));
    assert!(gs.len() == p.c && bs.len() == p.c, "batch_norm_train_planes: gamma and beta of {} channels", p.c);
    let rs = residual.map_or(&[][..], slice::<T>);
    assert!(residual.is_none() || rs.len() == xs.len(), "batch_norm_train_planes_residual: a residual of {} values for {}", rs.len(), xs.len());
    let (mean, var) = statistics(xs, p);
    let scale: Vec<f64> = (0..p.c).map(|c| gs[c].to_f64() / (var[c] + epsilon).sqrt()).collect();
    let shift: Vec<f64> = (0..p.c).map(|c| bs[c].to_f64() - mean[c] * scale[c]).collect();
    let out = map_planes(xs, rs, p, |c, src, res, dst| {
        let (s, t) = (scale[c], shift[c]);
        // The affine map in f64 (as before), the residual added in T: the rounding of
        // burn's separate add.
        dst.iter_mut().zip(src).for_each(|(d, v)| *d = T::from_f64(v.to_f64() * s + t));
        if !res.is_empty() {
            dst.iter_mut().zip(res).for_each(|(d, &r)| *d = *d + r);
        }
        if relu {
            // A select, not a branch: the signs are data (and it vectorises).
            dst.iter_mut().for_each(|v| *v = if *v < T::default() { T::default() } else { *v });
        }
    });
    let shape = x.layout().shape();
    (new_tensor(out, [shape[0], shape[1], shape[2], shape[3]], x.dtype()), mean, var)
}

/// A `[C]` tensor of element type `T` holding per-channel values computed in f64.
fn channel_tensor<T: Real>(v: &[f64], dtype: burn::backend::DType) -> FlexTensor {
    new_tensor(v.iter().map(|&v| T::from_f64(v)).collect(), [v.len()], dtype)
}

fn stats_tensors(dtype: burn::backend::DType, mean: &[f64], var: &[f64]) -> (FlexTensor, FlexTensor) {
    (by_dtype!(channel_tensor, dtype, mean, dtype), by_dtype!(channel_tensor, dtype, var, dtype))
}

fn forward(x: &FlexTensor, gamma: &FlexTensor, beta: FlexTensor, residual: Option<FlexTensor>, relu: bool, epsilon: f64) -> (FlexTensor, Vec<f64>, Vec<f64>) {
    let beta = beta.to_contiguous();
    let residual = residual.map(|r| r.to_contiguous());
    by_dtype!(forward_typed, x.dtype(), x, gamma, &beta, residual.as_ref(), relu, epsilon)
}

impl BatchNormTrainBackend for Flex {
    fn batch_norm_train_planes(x: FlexTensor, gamma: FlexTensor, beta: FlexTensor, relu: bool, epsilon: f64) -> (FlexTensor, FlexTensor, FlexTensor) {
        plain(x, gamma, beta, None, relu, epsilon)
    }

    fn batch_norm_train_planes_residual(x: FlexTensor, gamma: FlexTensor, beta: FlexTensor, residual: FlexTensor, relu: bool, epsilon: f64) -> (FlexTensor, FlexTensor, FlexTensor) {
        plain(x, gamma, beta, Some(residual), relu, epsilon)
    }
}

/// The op without autodiff: the output and the statistics as tensors.
fn plain(x: FlexTensor, gamma: FlexTensor, beta: FlexTensor, residual: Option<FlexTensor>, relu: bool, epsilon: f64) -> (FlexTensor, FlexTensor, FlexTensor) {
    let dtype = x.dtype();
    let (out, mean, var) = forward(&x.to_contiguous(), &gamma.to_contiguous(), beta, residual, relu, epsilon);
    let (mean, var) = stats_tensors(dtype, &mean, &var);
    (out, mean, var)
}

/// Gradients of the input, gamma and beta:
/// `dx = gamma / std (dy - mean(dy) - xhat mean(dy xhat))`, `dgamma = sum(dy xhat)`,
/// `dbeta = sum(dy)`, with `xhat = (x - mean) / std` per channel.
fn backward_typed<T: Real>(x: &FlexTensor, gamma: &FlexTensor, dy: &FlexTensor, stats: &Stats) -> [FlexTensor; 3] {
    let p = Planes::of(x);
    let (xs, gs, dys) = (slice::<T>(x), slice::<T>(gamma), slice::<T>(dy));
    let inv: Vec<f64> = stats.var.iter().map(|v| 1.0 / (v + stats.epsilon).sqrt()).collect();
    let (sum_dy, sum_dy_xhat): (Vec<f64>, Vec<f64>) = (0..p.c)
        .into_par_iter()
        .map(|c| {
            let (m, s) = (stats.mean[c], inv[c]);
            p.channel(xs, c).zip(p.channel(dys, c)).fold((0.0, 0.0), |(a, b), (xp, gp)| {
                xp.iter().zip(gp).fold((a, b), |(a, b), (v, g)| (a + g.to_f64(), b + g.to_f64() * (v.to_f64() - m) * s))
            })
        })
        .unzip();
    let dx = map_planes(xs, dys, p, |c, xp, gp, dst| {
        let (m, s, n) = (stats.mean[c], inv[c], p.count());
        let k = gs[c].to_f64() * s;
        let (mean_dy, mean_dy_xhat) = (sum_dy[c] / n, sum_dy_xhat[c] / n);
        for ((d, v), g) in dst.iter_mut().zip(xp).zip(gp) {
            let xhat = (v.to_f64() - m) * s;
            *d = T::from_f64(k * (g.to_f64() - mean_dy - xhat * mean_dy_xhat));
        }
    });
    let (dtype, shape) = (x.dtype(), x.layout().shape());
    [new_tensor(dx, [shape[0], shape[1], shape[2], shape[3]], dtype), channel_tensor::<T>(&sum_dy_xhat, dtype), channel_tensor::<T>(&sum_dy, dtype)]
}

/// The batch statistics the forward used, in f64.
#[derive(Clone, Debug)]
struct Stats {
    mean: Vec<f64>,
    var: Vec<f64>,
    epsilon: f64,
}

/// The backward with `N` parents: input, gamma, beta and (N = 4) the residual.
#[derive(Debug)]
struct BatchNormTrainBackward<const N: usize>;

impl<const N: usize> Backward<Flex, N> for BatchNormTrainBackward<N> {
    /// The forward's input and gamma (contiguous, Arc clones), its statistics, and its
    /// output where a ReLU followed (its mask).
    type State = (FlexTensor, FlexTensor, Stats, Option<FlexTensor>);

    fn backward(self, ops: Ops<Self::State, N>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let parents = ops.parents;
        let dy = grads.consume::<Flex>(&ops.node).to_contiguous();
        let (x, gamma, stats, out) = ops.state;
        let dy = match &out {
            Some(out) => by_dtype!(through_relu, x.dtype(), &dy, out),
            None => dy,
        };
        let [dx, dgamma, dbeta] = by_dtype!(backward_typed, x.dtype(), &x, &gamma, &dy, &stats);
        let mut pairs = vec![(parents[0].clone(), dx), (parents[1].clone(), dgamma), (parents[2].clone(), dbeta)];
        if N == 4 {
            pairs.push((parents[3].clone(), dy));
        }
        for (node, grad) in pairs {
            if let Some(node) = node {
                grads.register::<Flex>(node.id, grad);
            }
        }
    }
}

/// The forward under autodiff with `N` parents (`nodes`), the output kept for the
/// backward where a ReLU follows.
fn tracked<C: CheckpointStrategy, const N: usize>(
    nodes: [NodeGuard; N],
    x: &FloatTensor<Autodiff<Flex, C>>,
    gamma: &FloatTensor<Autodiff<Flex, C>>,
    inputs: (FlexTensor, Option<FlexTensor>),
    relu: bool,
    epsilon: f64,
) -> (FloatTensor<Autodiff<Flex, C>>, FloatTensor<Autodiff<Flex, C>>, FloatTensor<Autodiff<Flex, C>>) {
    let (beta, residual) = inputs;
    let dtype = x.primitive().dtype();
    let xp = x.primitive().to_contiguous();
    let gp = gamma.primitive().to_contiguous();
    let (out, mean, var) = forward(&xp, &gp, beta, residual, relu, epsilon);
    let (mean_t, var_t) = stats_tensors(dtype, &mean, &var);
    let out = match BatchNormTrainBackward::<N>.prepare::<C>(nodes).compute_bound().stateful() {
        OpsKind::Tracked(prep) => prep.finish((xp, gp, Stats { mean, var, epsilon }, relu.then(|| out.clone())), out),
        OpsKind::UnTracked(prep) => prep.finish(out),
    };
    (out, <Autodiff<Flex, C> as AutodiffBackend>::from_inner(mean_t), <Autodiff<Flex, C> as AutodiffBackend>::from_inner(var_t))
}

impl<C: CheckpointStrategy> BatchNormTrainBackend for Autodiff<Flex, C> {
    fn batch_norm_train_planes(x: FloatTensor<Self>, gamma: FloatTensor<Self>, beta: FloatTensor<Self>, relu: bool, epsilon: f64) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let nodes = [x.node(), gamma.node(), beta.node()];
        tracked::<C, 3>(nodes, &x, &gamma, (beta.into_primitive(), None), relu, epsilon)
    }

    fn batch_norm_train_planes_residual(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        residual: FloatTensor<Self>,
        relu: bool,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let nodes = [x.node(), gamma.node(), beta.node(), residual.node()];
        tracked::<C, 4>(nodes, &x, &gamma, (beta.into_primitive(), Some(residual.into_primitive())), relu, epsilon)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{cpu, max_abs_diff as max_diff, to_vec};
    use burn::module::{Param, RunningState};
    use burn::nn::BatchNormConfig;
    use burn::tensor::{DType, Distribution};

    #[test]
    fn output_gradients_and_running_statistics_match_burns_batch_norm() {
        let ad = cpu().autodiff();
        for (dtype, tol) in [(DType::F64, 1e-11), (DType::F32, 2e-4)] {
            let gamma = Tensor::<1>::random([5], Distribution::Uniform(0.5, 1.5), (&ad, dtype));
            let beta = Tensor::<1>::random([5], Distribution::Uniform(-1.0, 1.0), (&ad, dtype));
            // A fresh layer per run: clones of a layer share its running statistics.
            let make = || {
                let mut bn = BatchNormConfig::new(5).init(&ad);
                bn.gamma = Param::from_tensor(gamma.clone().detach().require_grad());
                bn.beta = Param::from_tensor(beta.clone().detach().require_grad());
                bn.running_mean = RunningState::new(Tensor::zeros([5], (&ad, dtype)));
                bn.running_var = RunningState::new(Tensor::ones([5], (&ad, dtype)));
                bn
            };
            let x0 = Tensor::<4>::random([3, 5, 7, 9], Distribution::Normal(0.7, 2.0), (&ad, dtype));
            let upstream = Tensor::<4>::random([3, 5, 7, 9], Distribution::Uniform(-1.0, 1.0), (&ad, dtype));
            let run = |fast: bool| {
                let bn = make();
                let x = x0.clone().detach().require_grad();
                let y = if fast { batch_norm(&bn, x.clone()) } else { bn.forward(x.clone()) };
                let grads = (y.clone() * upstream.clone()).sum().backward();
                let g = |t: Option<Tensor<1>>| to_vec(t.unwrap());
                [
                    to_vec(y),
                    to_vec(x.grad(&grads).unwrap()),
                    g(bn.gamma.grad(&grads)),
                    g(bn.beta.grad(&grads)),
                    to_vec(bn.running_mean.value()),
                    to_vec(bn.running_var.value()),
                ]
            };
            let (ours, theirs) = (run(true), run(false));
            for (name, a, b) in ["output", "input gradient", "gamma gradient", "beta gradient", "running mean", "running variance"].iter().zip(&ours).zip(&theirs).map(|((n, a), b)| (n, a, b)) {
                let scale = b.iter().fold(1.0f64, |m, v| m.max(v.abs()));
                assert!(max_diff(a, b) / scale < tol, "{dtype:?} {name}: differs by {}", max_diff(a, b));
            }
        }
    }

    #[test]
    fn fused_residual_and_relu_match_burns_batch_norm_add_and_relu() {
        let ad = cpu().autodiff();
        for (dtype, tol) in [(DType::F64, 1e-11), (DType::F32, 2e-4)] {
            for with_residual in [false, true] {
                let x0 = Tensor::<4>::random([3, 4, 6, 5], Distribution::Normal(0.3, 1.5), (&ad, dtype));
                let r0 = Tensor::<4>::random([3, 4, 6, 5], Distribution::Normal(0.0, 1.0), (&ad, dtype));
                let upstream = Tensor::<4>::random([3, 4, 6, 5], Distribution::Uniform(-1.0, 1.0), (&ad, dtype));
                let run = |fast: bool| {
                    let mut bn = BatchNormConfig::new(4).init(&ad);
                    bn.gamma = Param::from_tensor(Tensor::<1>::from_floats([0.5, 1.0, 1.5, -0.7], &ad).cast(dtype).require_grad());
                    bn.beta = Param::from_tensor(Tensor::<1>::from_floats([0.1, -0.4, 0.0, 0.3], &ad).cast(dtype).require_grad());
                    bn.running_mean = RunningState::new(Tensor::zeros([4], (&ad, dtype)));
                    bn.running_var = RunningState::new(Tensor::ones([4], (&ad, dtype)));
                    let x = x0.clone().detach().require_grad();
                    let r = r0.clone().detach().require_grad();
                    let residual = with_residual.then(|| r.clone());
                    let y = if fast {
                        batch_norm_relu(&bn, x.clone(), residual)
                    } else {
                        let y = bn.forward(x.clone());
                        burn::tensor::activation::relu(match residual {
                            Some(r) => y + r,
                            None => y,
                        })
                    };
                    let grads = (y.clone() * upstream.clone()).sum().backward();
                    let mut out = vec![to_vec(y), to_vec(x.grad(&grads).unwrap()), to_vec(bn.gamma.grad(&grads).unwrap()), to_vec(bn.beta.grad(&grads).unwrap()), to_vec(bn.running_mean.value())];
                    if with_residual {
                        out.push(to_vec(r.grad(&grads).unwrap()));
                    }
                    out
                };
                let (ours, theirs) = (run(true), run(false));
                assert!(ours[0].iter().any(|&v| v == 0.0) && ours[0].iter().any(|&v| v > 0.0), "the ReLU clips some outputs");
                for (i, (a, b)) in ours.iter().zip(&theirs).enumerate() {
                    let scale = b.iter().fold(1.0f64, |m, v| m.max(v.abs()));
                    assert!(max_diff(a, b) / scale < tol, "{dtype:?} residual {with_residual} item {i}: differs by {}", max_diff(a, b));
                }
            }
        }
    }

    #[test]
    fn inference_mode_and_plain_devices_keep_burns_path() {
        let dev = cpu();
        let bn = BatchNormConfig::new(2).init(&dev);
        let x = Tensor::<4>::random([2, 2, 3, 3], Distribution::Normal(1.0, 1.0), &dev);
        assert_eq!(to_vec(batch_norm(&bn, x.clone())), to_vec(bn.forward(x)));
    }
}
