//! A dedicated training-mode batch norm for the CPU (flex) backend, forward and backward.
//!
//! Written by hand because burn 0.22's default `batch_norm_train` (which flex keeps)
//! computes the batch statistics through two transposed copies of the activation
//! (`swap_dims(0, 1)` + reshape) and four more elementwise passes, and its backward
//! through two more transposed copies and seven passes; in a ResNet-50 training step the
//! transposes alone were ~6% of the time (perf). Here the per-channel statistics are
//! one pass reading the NCHW planes in place (f64 sums in interleaved lanes), and the
//! output and the input gradient are one pass each into buffers never zeroed.
//! Semantics are burn's: the batch mean and the biased batch variance normalise the
//! input and are what the running statistics are updated with.
//!
//! [`try_batch_norm_relu`] also takes the residual add and the ReLU that follow a batch norm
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

use crate::cpu::{Real, by_dtype, generic_forced, new_tensor, relu_of, runs_on_cpu_kernels, slice, through_relu};

#[cfg(target_arch = "x86_64")]
use crate::cpu::as_f32;

#[cfg(target_arch = "x86_64")]
mod avx2;

/// Training-mode batch norm as a backend operation.
#[backend_extension(Flex, Autodiff)]
pub trait BatchNormTrainBackend: burn::backend::Backend {
    /// Normalises `x` `[B, C, H, W]` per channel with its batch mean and biased variance,
    /// then scales by `gamma` and shifts by `beta` (`[C]`), then applies a ReLU where
    /// `relu`. Returns the output, the mean and the variance (`[C]`, not differentiated).
    fn batch_norm_train_planes(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        relu: bool,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);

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

/// `bn.forward(x)` through the dedicated kernel where it applies (training mode on an
/// autodiff flex device, f32 or f64, the generic kernels not forced,
/// `INDOOR_GEONET_BURN_BN` unset), with the running statistics updated as burn does
/// (`running = (1 - momentum) running + momentum batch`); `None` elsewhere (the caller
/// then runs `bn.forward`: `model::layers::batch_norm_forward`).
pub fn try_batch_norm(bn: &BatchNorm, x: &Tensor<4>) -> Option<Tensor<4>> {
    if !dedicated(bn, x, None) {
        return None;
    }
    let (gamma, beta) = (bn.gamma.val().into_dispatch(), bn.beta.val().into_dispatch());
    let (out, mean, var) =
        <Dispatch as BatchNormTrainBackend>::batch_norm_train_planes(x.clone().into_dispatch(), gamma, beta, false, bn.epsilon);
    update_running(bn, mean, var);
    Some(Tensor::from_dispatch(out))
}

/// `relu(bn.forward(x) + residual)` (no residual where `None`) in one pass through the
/// dedicated kernel where [`try_batch_norm`]'s applies (and the residual is on the same
/// device and dtype), `None` elsewhere and where `INDOOR_GEONET_UNFUSED_BN_RELU` asks
/// for the separate add and ReLU (for before/after timing).
pub fn try_batch_norm_relu(bn: &BatchNorm, x: &Tensor<4>, residual: Option<&Tensor<4>>) -> Option<Tensor<4>> {
    if !dedicated(bn, x, residual) || crate::switches::Switch::UnfusedBnRelu.is_set() {
        return None;
    }
    let (x, gamma, beta) = (x.clone().into_dispatch(), bn.gamma.val().into_dispatch(), bn.beta.val().into_dispatch());
    let (out, mean, var) = match residual {
        Some(r) => <Dispatch as BatchNormTrainBackend>::batch_norm_train_planes_residual(
            x,
            gamma,
            beta,
            r.clone().into_dispatch(),
            true,
            bn.epsilon,
        ),
        None => <Dispatch as BatchNormTrainBackend>::batch_norm_train_planes(x, gamma, beta, true, bn.epsilon),
    };
    update_running(bn, mean, var);
    Some(Tensor::from_dispatch(out))
}

/// Whether the dedicated kernel runs `bn` on `x` (and `residual`).
fn dedicated(bn: &BatchNorm, x: &Tensor<4>, residual: Option<&Tensor<4>>) -> bool {
    let training = x.device().is_autodiff() && bn.training.is_enabled();
    let residual_fits = residual.is_none_or(|r| r.dims() == x.dims() && r.dtype() == x.dtype() && runs_on_cpu_kernels(&[x, r]));
    training
        && !generic_forced()
        && !crate::switches::Switch::BurnBn.is_set()
        && runs_on_cpu_kernels(&[x])
        && bn.gamma.val().dtype() == x.dtype()
        && residual_fits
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
}

/// Independent f64 accumulators per sum: a sequential f64 sum runs at one add per
/// floating-point latency, eight interleaved ones vectorise (the order differs from a
/// sequential sum by rounding only).
const LANES: usize = 8;

/// `(Σ a, Σ b)` over one plane of the per-element terms `(a, b) = term([p0[j], p1[j],
/// ...])`, added onto `acc` lane by lane (the planes of `M` tensors, one length).
#[inline(always)]
fn plane_sums<T: Real, const M: usize>(planes: [&[T]; M], acc: &mut [[f64; LANES]; 2], term: impl Fn([T; M]) -> (f64, f64)) {
    let n = planes[0].len();
    let heads = planes.map(|p| p[..n].as_chunks::<LANES>().0);
    let full = heads[0].len();
    let heads = heads.map(|h| &h[..full]);
    let (mut sa, mut sb) = (acc[0], acc[1]);
    for j in 0..full {
        let blocks = heads.map(|h| h[j]);
        for l in 0..LANES {
            let (a, b) = term(blocks.map(|bl| bl[l]));
            sa[l] += a;
            sb[l] += b;
        }
    }
    for j in full * LANES..n {
        let (a, b) = term(planes.map(|p| p[j]));
        sa[0] += a;
        sb[0] += b;
    }
    *acc = [sa, sb];
}

/// `(Σ a, Σ b)` of `term` over channel `c` of the tensors `data` (see [`plane_sums`]).
#[inline(always)]
fn channel_sums<T: Real, const M: usize>(data: [&[T]; M], p: Planes, c: usize, term: impl Fn([T; M]) -> (f64, f64) + Copy) -> (f64, f64) {
    let mut acc = [[0.0; LANES]; 2];
    for b in 0..p.b {
        plane_sums(data.map(|d| &d[(b * p.c + c) * p.hw..][..p.hw]), &mut acc, term);
    }
    (acc[0].iter().sum(), acc[1].iter().sum())
}

/// The output gradient `g` through a ReLU whose output was `o`: `g` where `o > 0`, else
/// +0 (NaN outputs included).
fn relu_masked<T: Real>(g: T, o: T) -> T {
    if o > T::default() { g } else { T::default() }
}

/// One value's terms of the backward's per-channel sums: `(g, g (x - mean))` in f64, the
/// product rounded before it is summed.
fn backward_terms<T: Real>(g: T, x: T, mean: f64) -> (f64, f64) {
    (g.to_f64(), g.to_f64() * (x.to_f64() - mean))
}

/// The backward's `(Σ g, Σ g (x - mean))` of channel `c` (`g` the output gradient `dys`,
/// masked where `relu_out` is not positive) on AVX2: equal bit for bit to
/// [`channel_sums`] with the backward's terms. `None` where the values are not f32 or the
/// CPU has no AVX2.
#[cfg(target_arch = "x86_64")]
fn backward_channel_sums_avx2<T: Real>(xs: &[T], dys: &[T], relu_out: Option<&[T]>, p: Planes, c: usize, mean: f64) -> Option<(f64, f64)> {
    let (xs, dys) = (as_f32(xs)?, as_f32(dys)?);
    let relu_out = relu_out.map(|o| as_f32(o).expect("f32 output beside an f32 input"));
    if !avx2::available() {
        return None;
    }
    let mut acc = [[0.0; LANES]; 2];
    for b in 0..p.b {
        let at = (b * p.c + c) * p.hw;
        // SAFETY: AVX2 is available (checked above).
        unsafe { avx2::backward_plane_sums(&xs[at..][..p.hw], &dys[at..][..p.hw], relu_out.map(|o| &o[at..][..p.hw]), mean, &mut acc) };
    }
    Some((acc[0].iter().sum(), acc[1].iter().sum()))
}

/// Per-channel batch mean and biased variance, in one pass of f64 sums of the values
/// and their squares about a pivot (the channel's first value): close to the data, so
/// `E[d²] - E[d]²` loses only the digits of (mean - pivot)² / variance, none to the
/// mean's size.
fn statistics<T: Real>(x: &[T], p: Planes) -> (Vec<f64>, Vec<f64>) {
    (0..p.c)
        .into_par_iter()
        .map(|c| {
            let pivot = if p.b * p.hw == 0 { 0.0 } else { x[c * p.hw].to_f64() };
            let (s1, s2) = channel_sums([x], p, c, |[v]| {
                let d = v.to_f64() - pivot;
                (d, d * d)
            });
            let mean_d = s1 / p.count();
            (pivot + mean_d, (s2 / p.count() - mean_d * mean_d).max(0.0))
        })
        .unzip()
}

/// `out[b, c, j] = f(c)([in_0[b, c, j], in_1[b, c, j], ...])` plane by plane, in
/// parallel, into a buffer that is written once and never zeroed (`f(c)` is the
/// element map of channel `c`; every input has `out`'s length).
fn map_planes<T: Real, const M: usize, G: Fn([T; M]) -> T>(inputs: [&[T]; M], p: Planes, f: impl Fn(usize) -> G + Sync) -> Vec<T> {
    let len = inputs[0].len();
    let mut out: Vec<T> = Vec::with_capacity(len);
    // The capacity may exceed `len`: only the first `len` elements are written.
    out.spare_capacity_mut()[..len].par_chunks_mut(p.hw.max(1)).enumerate().for_each(|(i, dst)| {
        let n = dst.len();
        let planes = inputs.map(|x| &x[i * p.hw..][..n]);
        let g = f(i % p.c);
        // Blocks of whole lanes (bounds checked per block, the lanes unrolled), then the
        // tail.
        let (blocks, tail) = dst.as_chunks_mut::<LANES>();
        let heads = planes.map(|x| &x.as_chunks::<LANES>().0[..blocks.len()]);
        for (j, block) in blocks.iter_mut().enumerate() {
            let src = heads.map(|h| h[j]);
            for l in 0..LANES {
                block[l].write(g(src.map(|x| x[l])));
            }
        }
        let done = blocks.len() * LANES;
        for (j, d) in tail.iter_mut().enumerate() {
            d.write(g(planes.map(|x| x[done + j])));
        }
    });
    // SAFETY: the chunks cover the `len` elements of the spare capacity and the loop
    // above wrote every element of every chunk.
    unsafe { out.set_len(len) };
    out
}

fn forward_typed<T: Real>(
    x: &FlexTensor,
    gamma: &FlexTensor,
    beta: &FlexTensor,
    residual: Option<&FlexTensor>,
    relu: bool,
    epsilon: f64,
) -> (FlexTensor, Vec<f64>, Vec<f64>) {
    let p = Planes::of(x);
    let (xs, gs, bs) = (slice::<T>(x), slice::<T>(gamma), slice::<T>(beta));
    assert!(gs.len() == p.c && bs.len() == p.c, "batch_norm_train_planes: gamma and beta of {} channels", p.c);
    let rs = residual.map_or(&[][..], slice::<T>);
    assert!(
        residual.is_none() || rs.len() == xs.len(),
        "batch_norm_train_planes_residual: a residual of {} values for {}",
        rs.len(),
        xs.len()
    );
    let (mean, var) = statistics(xs, p);
    let scale: Vec<f64> = (0..p.c).map(|c| gs[c].to_f64() / (var[c] + epsilon).sqrt()).collect();
    let shift: Vec<f64> = (0..p.c).map(|c| bs[c].to_f64() - mean[c] * scale[c]).collect();
    // The affine map in f64 (as before), the residual added in T: the rounding of
    // burn's separate add.
    let affine = |c: usize| {
        let (s, t) = (scale[c], shift[c]);
        move |v: T| T::from_f64(v.to_f64() * s + t)
    };
    let finish = move |y: T| if relu { relu_of(y) } else { y };
    let out = match residual {
        None => map_planes([xs], p, |c| {
            let a = affine(c);
            move |[v]| finish(a(v))
        }),
        Some(_) => map_planes([xs, rs], p, |c| {
            let a = affine(c);
            move |[v, r]| finish(a(v) + r)
        }),
    };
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

fn forward(
    x: &FlexTensor,
    gamma: &FlexTensor,
    beta: FlexTensor,
    residual: Option<FlexTensor>,
    relu: bool,
    epsilon: f64,
) -> (FlexTensor, Vec<f64>, Vec<f64>) {
    let beta = beta.to_contiguous();
    let residual = residual.map(|r| r.to_contiguous());
    by_dtype!(forward_typed, x.dtype(), x, gamma, &beta, residual.as_ref(), relu, epsilon)
}

impl BatchNormTrainBackend for Flex {
    fn batch_norm_train_planes(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        relu: bool,
        epsilon: f64,
    ) -> (FlexTensor, FlexTensor, FlexTensor) {
        plain(x, gamma, beta, None, relu, epsilon)
    }

    fn batch_norm_train_planes_residual(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        residual: FlexTensor,
        relu: bool,
        epsilon: f64,
    ) -> (FlexTensor, FlexTensor, FlexTensor) {
        plain(x, gamma, beta, Some(residual), relu, epsilon)
    }
}

/// The op without autodiff: the output and the statistics as tensors.
fn plain(
    x: FlexTensor,
    gamma: FlexTensor,
    beta: FlexTensor,
    residual: Option<FlexTensor>,
    relu: bool,
    epsilon: f64,
) -> (FlexTensor, FlexTensor, FlexTensor) {
    let dtype = x.dtype();
    let (out, mean, var) = forward(&x.to_contiguous(), &gamma.to_contiguous(), beta, residual, relu, epsilon);
    let (mean, var) = stats_tensors(dtype, &mean, &var);
    (out, mean, var)
}

/// Gradients of the input, gamma and beta:
/// `dx = gamma / std (g - mean(g) - xhat mean(g xhat))`, `dgamma = sum(g xhat)`,
/// `dbeta = sum(g)`, with `xhat = (x - mean) / std` per channel and `g` the output
/// gradient `dy`, or `dy` through the ReLU whose output was `relu_out` (masked in each
/// pass instead of materialised).
fn backward_typed<T: Real>(
    x: &FlexTensor,
    gamma: &FlexTensor,
    dy: &FlexTensor,
    relu_out: Option<&FlexTensor>,
    stats: &Stats,
) -> [FlexTensor; 3] {
    let p = Planes::of(x);
    let (xs, gs, dys) = (slice::<T>(x), slice::<T>(gamma), slice::<T>(dy));
    let inv: Vec<f64> = stats.var.iter().map(|v| 1.0 / (v + stats.epsilon).sqrt()).collect();
    // Σ g and Σ g (x - mean) per channel; Σ g xhat = inv Σ g (x - mean).
    let sums: Vec<(f64, f64)> = (0..p.c)
        .into_par_iter()
        .map(|c| {
            let m = stats.mean[c];
            #[cfg(target_arch = "x86_64")]
            if let Some(sums) = backward_channel_sums_avx2(xs, dys, relu_out.map(slice::<T>), p, c, m) {
                return sums;
            }
            match relu_out {
                Some(o) => channel_sums([xs, dys, slice::<T>(o)], p, c, |[v, g, o]| backward_terms(relu_masked(g, o), v, m)),
                None => channel_sums([xs, dys], p, c, |[v, g]| backward_terms(g, v, m)),
            }
        })
        .collect();
    let sum_dy: Vec<f64> = sums.iter().map(|s| s.0).collect();
    let sum_dy_xhat: Vec<f64> = sums.iter().zip(&inv).map(|(s, i)| s.1 * i).collect();
    let dx_of = |c: usize| {
        let (m, s, n) = (stats.mean[c], inv[c], p.count());
        let k = gs[c].to_f64() * s;
        let (mean_dy, mean_dy_xhat) = (sum_dy[c] / n, sum_dy_xhat[c] / n);
        move |v: T, g: T| T::from_f64(k * (g.to_f64() - mean_dy - (v.to_f64() - m) * s * mean_dy_xhat))
    };
    let dx = match relu_out {
        Some(o) => map_planes([xs, dys, slice::<T>(o)], p, |c| {
            let d = dx_of(c);
            move |[v, g, o]| d(v, relu_masked(g, o))
        }),
        None => map_planes([xs, dys], p, |c| {
            let d = dx_of(c);
            move |[v, g]| d(v, g)
        }),
    };
    let (dtype, shape) = (x.dtype(), x.layout().shape());
    [
        new_tensor(dx, [shape[0], shape[1], shape[2], shape[3]], dtype),
        channel_tensor::<T>(&sum_dy_xhat, dtype),
        channel_tensor::<T>(&sum_dy, dtype),
    ]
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
        // With a shortcut the gradient through the ReLU is the shortcut's too: made once
        // and shared; without, each pass masks `dy` by the output as it reads it.
        let (dy, mask) = match (&out, N == 4) {
            (Some(out), true) => (by_dtype!(through_relu, x.dtype(), &dy, out), None),
            (out, _) => (dy, out.as_ref()),
        };
        let [dx, dgamma, dbeta] = by_dtype!(backward_typed, x.dtype(), &x, &gamma, &dy, mask, &stats);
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
    fn batch_norm_train_planes(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        relu: bool,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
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
            check_against_burn(&ad, dtype, tol, [3, 5, 7, 9], 0.7);
            // Planes a whole number of the sums' lanes long, and a mean far from zero
            // against a small spread (the one-pass variance's hard case).
            check_against_burn(&ad, dtype, tol, [2, 5, 8, 16], 0.7);
            check_against_burn(&ad, dtype, tol * 10.0, [2, 5, 4, 6], 300.0);
        }
    }

    /// The AVX2 backward sums equal the generic ones bit for bit (the same lanes, order
    /// and roundings), with and without the ReLU mask, on planes with and without a
    /// tail past the last block of eight, a mask with NaN, -0 and 0 outputs, and
    /// gradients with -0.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx2_backward_sums_equal_the_generic_ones_exactly() {
        if !avx2::available() {
            eprintln!("skipped: no AVX2 on this CPU");
            return;
        }
        let draw = |len: usize, seed: u64| -> Vec<f32> {
            let mut state = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
            (0..len)
                .map(|_| {
                    state ^= state << 13;
                    state ^= state >> 7;
                    state ^= state << 17;
                    (state >> 40) as f32 / (1u64 << 24) as f32 * 6.0 - 2.5
                })
                .collect()
        };
        for (case, (b, c, hw)) in [(2, 3, 16), (3, 2, 37), (1, 4, 7), (2, 1, 1024 + 5)].into_iter().enumerate() {
            let p = Planes { b, c, hw };
            let len = b * c * hw;
            let xs = draw(len, 3 * case as u64 + 1);
            let mut dys = draw(len, 3 * case as u64 + 2);
            let mut outs = draw(len, 3 * case as u64 + 3);
            for (i, o) in outs.iter_mut().enumerate() {
                match i % 11 {
                    0 => *o = f32::NAN,
                    1 => *o = -0.0,
                    2 => *o = 0.0,
                    _ => {}
                }
            }
            dys.iter_mut().step_by(13).for_each(|g| *g = -0.0);
            for ch in 0..c {
                let m = 0.37 + ch as f64;
                // The generic path's own terms and mask (as `backward_typed` sums them).
                let generic_masked = channel_sums([&xs[..], &dys, &outs], p, ch, |[v, g, o]| backward_terms(relu_masked(g, o), v, m));
                let generic_plain = channel_sums([&xs[..], &dys], p, ch, |[v, g]| backward_terms(g, v, m));
                let ours_masked = backward_channel_sums_avx2(&xs, &dys, Some(&outs), p, ch, m).expect("f32 on AVX2");
                let ours_plain = backward_channel_sums_avx2(&xs, &dys, None, p, ch, m).expect("f32 on AVX2");
                let bits = |s: (f64, f64)| (s.0.to_bits(), s.1.to_bits());
                assert_eq!(
                    bits(ours_masked),
                    bits(generic_masked),
                    "case {case}, channel {ch}, masked: {ours_masked:?} {generic_masked:?}"
                );
                assert_eq!(bits(ours_plain), bits(generic_plain), "case {case}, channel {ch}: {ours_plain:?} {generic_plain:?}");
            }
        }
        // f64 values stay on the generic path.
        let p = Planes { b: 1, c: 1, hw: 8 };
        assert!(backward_channel_sums_avx2(&[0f64; 8], &[0f64; 8], None, p, 0, 0.0).is_none());
    }

    /// The dedicated batch norm against burn's on `x ~ N(mean, 2²)` of `shape` (5
    /// channels): output, all gradients, running statistics, to `tol` relative.
    fn check_against_burn(ad: &burn::tensor::Device, dtype: DType, tol: f64, shape: [usize; 4], mean: f64) {
        let gamma = Tensor::<1>::random([5], Distribution::Uniform(0.5, 1.5), (ad, dtype));
        let beta = Tensor::<1>::random([5], Distribution::Uniform(-1.0, 1.0), (ad, dtype));
        // A fresh layer per run: clones of a layer share its running statistics.
        let make = || {
            let mut bn = BatchNormConfig::new(5).init(ad);
            bn.gamma = Param::from_tensor(gamma.clone().detach().require_grad());
            bn.beta = Param::from_tensor(beta.clone().detach().require_grad());
            bn.running_mean = RunningState::new(Tensor::zeros([5], (ad, dtype)));
            bn.running_var = RunningState::new(Tensor::ones([5], (ad, dtype)));
            bn
        };
        let x0 = Tensor::<4>::random(shape, Distribution::Normal(mean, 2.0), (ad, dtype));
        let upstream = Tensor::<4>::random(shape, Distribution::Uniform(-1.0, 1.0), (ad, dtype));
        let run = |fast: bool| {
            let bn = make();
            let x = x0.clone().detach().require_grad();
            let y = if fast { try_batch_norm(&bn, &x).expect("the dedicated batch norm takes it") } else { bn.forward(x.clone()) };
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
        for (name, a, b) in ["output", "input gradient", "gamma gradient", "beta gradient", "running mean", "running variance"]
            .iter()
            .zip(&ours)
            .zip(&theirs)
            .map(|((n, a), b)| (n, a, b))
        {
            let scale = b.iter().fold(1.0f64, |m, v| m.max(v.abs()));
            assert!(max_diff(a, b) / scale < tol, "{dtype:?} {name}: differs by {}", max_diff(a, b));
        }
    }

    #[test]
    fn fused_residual_and_relu_match_burns_batch_norm_add_and_relu() {
        let ad = cpu().autodiff();
        for (dtype, tol) in [(DType::F64, 1e-11), (DType::F32, 2e-4)] {
            // Planes of 30 values (lanes and a tail) and of 32 (whole lanes).
            for (with_residual, shape) in [(false, [3, 4, 6, 5]), (true, [3, 4, 6, 5]), (false, [2, 4, 4, 8]), (true, [2, 4, 4, 8])] {
                let x0 = Tensor::<4>::random(shape, Distribution::Normal(0.3, 1.5), (&ad, dtype));
                let r0 = Tensor::<4>::random(shape, Distribution::Normal(0.0, 1.0), (&ad, dtype));
                let upstream = Tensor::<4>::random(shape, Distribution::Uniform(-1.0, 1.0), (&ad, dtype));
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
                        try_batch_norm_relu(&bn, &x, residual.as_ref()).expect("the fused batch norm takes it")
                    } else {
                        let y = bn.forward(x.clone());
                        burn::tensor::activation::relu(match residual {
                            Some(r) => y + r,
                            None => y,
                        })
                    };
                    let grads = (y.clone() * upstream.clone()).sum().backward();
                    let mut out = vec![
                        to_vec(y),
                        to_vec(x.grad(&grads).unwrap()),
                        to_vec(bn.gamma.grad(&grads).unwrap()),
                        to_vec(bn.beta.grad(&grads).unwrap()),
                        to_vec(bn.running_mean.value()),
                    ];
                    if with_residual {
                        out.push(to_vec(r.grad(&grads).unwrap()));
                    }
                    out
                };
                let (ours, theirs) = (run(true), run(false));
                assert!(ours[0].contains(&0.0) && ours[0].iter().any(|&v| v > 0.0), "the ReLU clips some outputs");
                for (i, (a, b)) in ours.iter().zip(&theirs).enumerate() {
                    let scale = b.iter().fold(1.0f64, |m, v| m.max(v.abs()));
                    assert!(max_diff(a, b) / scale < tol, "{dtype:?} residual {with_residual} item {i}: differs by {}", max_diff(a, b));
                }
            }
        }
    }

    #[test]
    fn plain_devices_are_left_to_burn() {
        let dev = cpu();
        let bn = BatchNormConfig::new(2).init(&dev);
        let x = Tensor::<4>::random([2, 2, 3, 3], Distribution::Normal(1.0, 1.0), &dev);
        assert!(try_batch_norm(&bn, &x).is_none() && try_batch_norm_relu(&bn, &x, None).is_none());
    }
}
