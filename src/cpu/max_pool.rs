//! 2-D max pooling as a dedicated CPU op.
//!
//! The ResNet stem's 3x3 stride-2 max-pool runs once per image at a quarter of the input
//! resolution (`[B, 64, H/2, W/2]` in). burn-flex 0.22 pools in 2-D through its 3-D
//! kernel, which derives three clamped window ranges per output element and writes an
//! i64 index beside every value even when only the values are wanted: 4.2% of a
//! ResNet-50 inference at batch 1 (perf), about 3 ms for `[1, 64, 72, 128]`. Here each
//! plane's windows are scanned with their row and column ranges computed once per
//! output row / column, a branch-free select per element; inference writes values
//! only, and training keeps a u32 index per output (plane-relative, as burn's) for the
//! backward, which adds each gradient at its index in output order, as burn does.
//! Ties and NaNs follow burn (and PyTorch): the first maximum in row-major window order
//! wins, a NaN beats everything and the last NaN wins; the results equal burn's
//! `max_pool2d` exactly, forward and backward (tested). A burn backend extension for
//! `Flex` and `Autodiff<Flex>`; other backends, dtypes, dilations and ceil mode keep
//! burn's `MaxPool2d`.

use std::sync::Arc;

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Dispatch, Flex, backend_extension};
use burn::nn::pool::MaxPool2d;
use burn::tensor::Tensor;
use rayon::prelude::*;

use crate::cpu::{Real, by_dtype, new_tensor, runs_on_cpu_kernels, slice, wanted_chunks};

/// The pooling as a backend operation.
#[backend_extension(Flex, Autodiff)]
pub trait MaxPool2dBackend: burn::backend::Backend {
    /// The maximum of each `kernel` window of `x` `[B, C, H, W]`, windows `stride` apart,
    /// the input padded by `padding` (`[rows, columns]`, each at most half the kernel)
    /// with values that never win: `[B, C, (H + 2 pad - k) / stride + 1, ...]`.
    fn max_pool2d_dedicated(x: FloatTensor<Self>, kernel: [usize; 2], stride: [usize; 2], padding: [usize; 2]) -> FloatTensor<Self>;
}

/// `pool.forward(x)` through the dedicated kernel on the CPU backend (f32, f64;
/// symmetric explicit padding of at most half the kernel, no dilation, floor mode, the
/// generic kernels not forced by [`crate::cpu::force_generic`] and
/// `INDOOR_GEONET_BURN_POOL` unset); `None` elsewhere (the caller then runs
/// `pool.forward`: `model::layers::max_pool2d`).
pub fn try_max_pool2d(pool: &MaxPool2d, x: &Tensor<4>) -> Option<Tensor<4>> {
    let padding = super::symmetric_padding(&pool.padding)?;
    // An empty input side with padding of half the kernel has windows over padding
    // alone, which burn answers with -inf and no winner: left to burn.
    let [_, _, h, w] = x.dims();
    let fits = h > 0 && w > 0 && (0..2).all(|a| pool.kernel_size[a] > 0 && pool.stride[a] > 0 && 2 * padding[a] <= pool.kernel_size[a]);
    let dedicated = !crate::cpu::generic_forced() && !crate::switches::Switch::BurnPool.is_set() && runs_on_cpu_kernels(&[x]);
    (dedicated && fits && pool.dilation == [1, 1] && !pool.ceil_mode).then(|| {
        Tensor::from_dispatch(<Dispatch as MaxPool2dBackend>::max_pool2d_dedicated(
            x.clone().into_dispatch(),
            pool.kernel_size,
            pool.stride,
            padding,
        ))
    })
}

/// The sizes of one pooling: input `[planes, h, w]`, window, stride, padding, output.
#[derive(Clone, Copy, Debug)]
struct Pool {
    b: usize,
    c: usize,
    h: usize,
    w: usize,
    kernel: [usize; 2],
    stride: [usize; 2],
    pad: [usize; 2],
    ho: usize,
    wo: usize,
}

impl Pool {
    fn new(shape: [usize; 4], kernel: [usize; 2], stride: [usize; 2], pad: [usize; 2]) -> Self {
        let [b, c, h, w] = shape;
        assert!(
            (0..2).all(|a| kernel[a] > 0 && stride[a] > 0 && 2 * pad[a] <= kernel[a]),
            "max_pool2d: kernel {kernel:?}, stride {stride:?} and padding {pad:?} need a positive kernel and stride and padding of at most half the kernel"
        );
        let out = |n: usize, a: usize| if n + 2 * pad[a] < kernel[a] { 0 } else { (n + 2 * pad[a] - kernel[a]) / stride[a] + 1 };
        Self { b, c, h, w, kernel, stride, pad, ho: out(h, 0), wo: out(w, 1) }
    }

    /// Planes (images x channels).
    fn planes(&self) -> usize {
        self.b * self.c
    }

    /// The input indices along axis `a` (of size `n`) that window `o` covers.
    fn window(&self, o: usize, a: usize, n: usize) -> std::ops::Range<usize> {
        let start = o * self.stride[a];
        start.saturating_sub(self.pad[a])..(start + self.kernel[a]).saturating_sub(self.pad[a]).min(n)
    }
}

/// burn's rule for a candidate `v` against the best so far: a larger value, or any NaN
/// (so a NaN stays once found and the last NaN wins). A select, not a branch.
#[inline(always)]
fn beats<T: Real>(v: T, best: T) -> bool {
    #[allow(clippy::eq_op)]
    let nan = v != v;
    v > best || nan
}

/// Pools one plane into `out` (and, where `at`, the winners' plane-relative indices).
/// Per output row: each window row's maximum over the columns (first column wins ties)
/// for all outputs at once, then the rows combined in order (first row wins), which
/// is the row-major scan's winner; the interior columns' loops have no clamping and
/// vectorise.
fn pool_plane<T: Real>(x: &[T], p: &Pool, out: &mut [T], mut at: Option<&mut [u32]>) {
    let (k, s, pad) = (p.kernel[1], p.stride[1], p.pad[1]);
    // Outputs whose window lies inside the row: ow * s >= pad and ow * s - pad + k <= w.
    let lo = pad.div_ceil(s).min(p.wo);
    let hi = if p.w + pad >= k { ((p.w + pad - k) / s + 1).min(p.wo).max(lo) } else { lo };
    let (mut row_v, mut row_i) = (vec![T::default(); p.wo], vec![0u32; if at.is_some() { p.wo } else { 0 }]);
    for oh in 0..p.ho {
        let rows = p.window(oh, 0, p.h);
        let (out_v, mut out_i) = (&mut out[oh * p.wo..][..p.wo], at.as_deref_mut().map(|a| &mut a[oh * p.wo..][..p.wo]));
        for (n, r) in rows.enumerate() {
            let line = &x[r * p.w..][..p.w];
            let base = (r * p.w) as u32;
            let (v, mut i) =
                if n == 0 { (&mut *out_v, out_i.as_deref_mut()) } else { (&mut row_v[..], out_i.is_some().then_some(&mut row_i[..])) };
            // The row's maximum per output: clamped windows at the edges, then the
            // interior one kernel column at a time.
            for ow in (0..lo).chain(hi..p.wo) {
                let cols = p.window(ow, 1, p.w);
                let (mut best, mut best_at) = (line[cols.start], cols.start);
                for c in cols {
                    let take = beats(line[c], best);
                    best = if take { line[c] } else { best };
                    best_at = if take { c } else { best_at };
                }
                v[ow] = best;
                if let Some(i) = i.as_deref_mut() {
                    i[ow] = base + best_at as u32;
                }
            }
            // (No interior where the row is narrower than the padded window: `lo * s +
            // kc - pad` may then lie before the row.)
            for kc in (0..k).filter(|_| lo < hi) {
                let (v, first) = (&mut v[lo..hi], lo * s + kc - pad);
                match i.as_deref_mut() {
                    Some(i) => {
                        for (o, (v, i)) in v.iter_mut().zip(&mut i[lo..hi]).enumerate() {
                            let c = first + o * s;
                            let take = kc == 0 || beats(line[c], *v);
                            *v = if take { line[c] } else { *v };
                            *i = if take { base + c as u32 } else { *i };
                        }
                    }
                    None => {
                        for (o, v) in v.iter_mut().enumerate() {
                            let c = line[first + o * s];
                            *v = if kc == 0 || beats(c, *v) { c } else { *v };
                        }
                    }
                }
            }
            if n > 0 {
                // This row against the rows above it: only a strictly larger value (or a
                // NaN) moves the winner down.
                match out_i.as_deref_mut() {
                    Some(oi) => {
                        for (((bv, bi), &v), &i) in out_v.iter_mut().zip(oi.iter_mut()).zip(&row_v).zip(&row_i) {
                            let take = beats(v, *bv);
                            *bv = if take { v } else { *bv };
                            *bi = if take { i } else { *bi };
                        }
                    }
                    None => out_v.iter_mut().zip(&row_v).for_each(|(bv, &v)| *bv = if beats(v, *bv) { v } else { *bv }),
                }
            }
        }
    }
}

/// The pooled values and, where `indices`, each output's winning index in its plane.
fn forward_typed<T: Real>(x: &FlexTensor, p: &Pool, indices: bool) -> (FlexTensor, Option<Vec<u32>>) {
    let src = slice::<T>(x);
    let (plane_in, plane_out) = (p.h * p.w, p.ho * p.wo);
    assert!(plane_in <= u32::MAX as usize, "max_pool2d: planes of {}x{} exceed u32 indices", p.h, p.w);
    let mut out = vec![T::default(); p.planes() * plane_out];
    let mut at: Vec<u32> = Vec::new();
    assert!(plane_in > 0 || plane_out == 0, "max_pool2d: windows over an empty {}x{} input", p.h, p.w);
    if plane_out > 0 {
        let ats = wanted_chunks(&mut at, indices, p.planes(), plane_out);
        out.par_chunks_mut(plane_out).zip(ats).zip(src.par_chunks(plane_in)).for_each(|((o, a), x)| pool_plane(x, p, o, a));
    }
    (new_tensor(out, [p.b, p.c, p.ho, p.wo], x.dtype()), indices.then_some(at))
}

/// The backward: each output's gradient added at its winner's index, in output order.
fn backward_typed<T: Real>(dy: &FlexTensor, at: &[u32], shape: [usize; 4]) -> FlexTensor {
    let plane_in = shape[2] * shape[3];
    let g = slice::<T>(dy);
    let plane_out = g.len() / (shape[0] * shape[1]).max(1);
    let mut dx = vec![T::default(); shape.iter().product()];
    if plane_in > 0 && plane_out > 0 {
        dx.par_chunks_mut(plane_in).zip(g.par_chunks(plane_out)).zip(at.par_chunks(plane_out)).for_each(|((d, g), at)| {
            for (&v, &i) in g.iter().zip(at) {
                d[i as usize] = d[i as usize] + v;
            }
        });
    }
    new_tensor(dx, shape, dy.dtype())
}

fn shape_of(x: &FlexTensor) -> [usize; 4] {
    let s = x.layout().shape();
    assert!(s.num_dims() == 4, "max_pool2d needs [B, C, H, W], got {s:?}");
    [s[0], s[1], s[2], s[3]]
}

fn forward(x: FlexTensor, kernel: [usize; 2], stride: [usize; 2], padding: [usize; 2], indices: bool) -> (FlexTensor, Option<Vec<u32>>) {
    let x = x.to_contiguous();
    let p = Pool::new(shape_of(&x), kernel, stride, padding);
    by_dtype!(forward_typed, x.dtype(), &x, &p, indices)
}

impl MaxPool2dBackend for Flex {
    fn max_pool2d_dedicated(x: FlexTensor, kernel: [usize; 2], stride: [usize; 2], padding: [usize; 2]) -> FlexTensor {
        forward(x, kernel, stride, padding, false).0
    }
}

#[derive(Debug)]
struct MaxPool2dBackward;

impl Backward<Flex, 1> for MaxPool2dBackward {
    /// The winners' plane-relative indices (output order) and the input's shape.
    type State = (Arc<Vec<u32>>, [usize; 4]);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [node] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node).to_contiguous();
        if let Some(node) = node {
            let (at, shape) = &ops.state;
            grads.register::<Flex>(node.id, by_dtype!(backward_typed, grad.dtype(), &grad, at, *shape));
        }
    }
}

impl<C: CheckpointStrategy> MaxPool2dBackend for Autodiff<Flex, C> {
    fn max_pool2d_dedicated(x: FloatTensor<Self>, kernel: [usize; 2], stride: [usize; 2], padding: [usize; 2]) -> FloatTensor<Self> {
        match MaxPool2dBackward.prepare::<C>([x.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let input = x.primitive().clone();
                let shape = shape_of(&input);
                let (out, at) = forward(input, kernel, stride, padding, true);
                prep.finish((Arc::new(at.expect("indices were asked for")), shape), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(forward(x.into_primitive(), kernel, stride, padding, false).0),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{cpu, tensor, to_vec};
    use burn::nn::PaddingConfig2d;
    use burn::nn::pool::MaxPool2dConfig;
    use burn::tensor::DType;

    /// Values with many ties (few distinct levels, a run of zeros as after a ReLU).
    fn values(n: usize, seed: usize) -> Vec<f64> {
        (0..n).map(|i| if i % 7 < 2 { 0.0 } else { ((i * 2654435761 + seed * 97) % 13) as f64 / 4.0 - 1.0 }).collect()
    }

    fn pool(kernel: usize, stride: usize, pad: usize) -> MaxPool2d {
        pool_of([kernel, kernel], [stride, stride], [pad, pad])
    }

    fn pool_of(kernel: [usize; 2], stride: [usize; 2], pad: [usize; 2]) -> MaxPool2d {
        MaxPool2dConfig::new(kernel).with_strides(stride).with_padding(PaddingConfig2d::Explicit(pad[0], pad[1], pad[0], pad[1])).init()
    }

    /// The dedicated pooling, which must take `x`.
    fn pooled(pool: &MaxPool2d, x: &Tensor<4>) -> Tensor<4> {
        try_max_pool2d(pool, x).expect("the dedicated max-pool takes it")
    }

    /// Equal values, NaN equal to NaN.
    fn same(a: &[f64], b: &[f64]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x == y || (x.is_nan() && y.is_nan()))
    }

    #[test]
    fn forward_and_backward_equal_burns_max_pool_exactly() {
        let dev = cpu().autodiff();
        // The stem's 3x3 s2 p1 (even and odd sizes, a single row), 2x2 s2, 3x3 s1 p1,
        // 5x5 s3 p2, a 3x1 column window with strides 2 and 1, rows narrower than the
        // padded window (5x5 s1 p2 on one column, 7x7 s2 p3 on two), and NaNs among
        // the values; f64 and f32; inference and training.
        let cases = [
            ([3, 3], [2, 2], [1, 1], (9, 16), false),
            ([3, 3], [2, 2], [1, 1], (8, 7), true),
            ([3, 3], [2, 2], [1, 1], (1, 6), false),
            ([2, 2], [2, 2], [0, 0], (6, 9), false),
            ([3, 3], [1, 1], [1, 1], (5, 5), true),
            ([5, 5], [3, 3], [2, 2], (11, 10), false),
            ([3, 1], [2, 1], [1, 0], (7, 5), false),
            ([5, 5], [1, 1], [2, 2], (4, 1), false),
            ([7, 7], [2, 2], [3, 3], (5, 2), true),
        ];
        for (i, (k, s, p, (h, w), nans)) in cases.into_iter().enumerate() {
            let dtype = if i % 2 == 0 { DType::F64 } else { DType::F32 };
            let pool = pool_of(k, s, p);
            let n = 2 * 3 * h * w;
            let mut v = values(n, k[0] + h);
            if nans {
                v.iter_mut().step_by(11).for_each(|x| *x = f64::NAN);
            }
            let run = |dedicated: bool| {
                let x = tensor(&v, [2, 3, h, w], &dev).cast(dtype).require_grad();
                let y = if dedicated { pooled(&pool, &x) } else { pool.forward(x.clone()) };
                let weights =
                    tensor(&values(y.shape().num_elements(), 5).iter().map(|v| v + 1.5).collect::<Vec<_>>(), y.dims(), &dev).cast(dtype);
                let grads = (y.clone() * weights).sum().backward();
                let inference = if dedicated { pooled(&pool, &x.clone().inner()) } else { pool.forward(x.clone().inner()) };
                [to_vec(y), to_vec(x.grad(&grads).unwrap()), to_vec(inference)]
            };
            crate::cpu::force_generic(Some(false));
            let (ours, theirs) = (run(true), run(false));
            for (what, (a, b)) in ["forward", "gradient", "inference"].iter().zip(ours.iter().zip(&theirs)) {
                assert!(same(a, b), "{dtype:?} {k:?} s{s:?} p{p:?} on {h}x{w}: {what} differs: {a:?} vs {b:?}");
            }
        }
    }

    #[test]
    fn an_empty_input_side_is_left_to_burn() {
        // 2x2 windows with padding 1 over a 0-row input: windows of padding alone.
        let x = Tensor::<4>::zeros([1, 2, 0, 4], &cpu());
        assert!(try_max_pool2d(&pool(2, 2, 1), &x).is_none());
    }

    #[test]
    fn first_maximum_wins_ties_and_nans_propagate() {
        let dev = cpu().autodiff();
        // One 3x3 window over a 2x2 input (padding 1): the ties at 2.0 go to the first.
        let x = tensor(&[1.0, 2.0, 2.0, 0.5], [1, 1, 2, 2], &dev).require_grad();
        let y = pooled(&pool(3, 2, 1), &x);
        assert_eq!(to_vec(y.clone()), vec![2.0]);
        let grads = (y * 3.0).sum().backward();
        assert_eq!(to_vec(x.grad(&grads).unwrap()), vec![0.0, 3.0, 0.0, 0.0]);
        let x = tensor(&[1.0, f64::NAN, 5.0, 0.5], [1, 1, 2, 2], &cpu());
        assert!(to_vec(pooled(&pool(3, 2, 1), &x))[0].is_nan());
    }
}
