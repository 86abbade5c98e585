//! Depthwise 2-D convolution (one k x k filter per channel, groups = channels) as a
//! dedicated CPU op, forward and backward: EfficientNet-Lite0's MBConv blocks.
//!
//! Written by hand because burn-flex 0.22 runs a grouped convolution through its
//! generic 3-D convolution and its backward through a transposed 3-D convolution:
//! measured (perf) on `train_step_lite0_n3_b4` at 144x256, those two took 8.7% of the
//! step for layers that are 3% of its arithmetic. Here each `(image, channel)` plane is
//! one task: per output row, every filter tap adds `w * x_row` over the columns where
//! the tap lands inside the image (a contiguous slice for stride 1, which the compiler
//! vectorises). The backward runs per channel over the batch: the input gradient
//! scatters the same taps back, the weight gradient and bias gradient sum them.
//! Padding is explicit `(top, left)` with the output size given, so TensorFlow's
//! asymmetric "same" padding runs here too. Other backends and dtypes keep burn's
//! grouped convolution, which it equals to rounding (tested).

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Dispatch, Flex, backend_extension};
use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;
use burn::tensor::Tensor;
use rayon::prelude::*;

use crate::cpu::{Real, new_tensor, runs_on_cpu_kernels, slice};

/// The geometry of one depthwise convolution: kernel `k x k`, stride, the padding
/// before the first row and column, and the output size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthwiseGeom {
    /// Kernel side.
    pub kernel: usize,
    /// Stride (rows and columns).
    pub stride: usize,
    /// Zero rows above and columns left of the input.
    pub pad: [usize; 2],
    /// Output `[height, width]`.
    pub out: [usize; 2],
}

/// The depthwise convolution as a backend operation.
#[backend_extension(Flex, Autodiff)]
pub trait DepthwiseBackend: burn::backend::Backend {
    /// `y[b, c] = bias[c] + sum_{i, j} w[c, 0, i, j] x[b, c, s oy + i - top, s ox + j - left]`
    /// (zero outside the input): `x` `[B, C, H, W]`, `weight` `[C, 1, k, k]`, `bias` `[C]`,
    /// output `[B, C, out_h, out_w]`. `geom` is `[k, stride, top, left, out_h, out_w]`.
    fn depthwise_conv2d(x: FloatTensor<Self>, weight: FloatTensor<Self>, bias: FloatTensor<Self>, geom: [usize; 6]) -> FloatTensor<Self>;
}

impl DepthwiseGeom {
    fn from_array(g: [usize; 6]) -> Self {
        Self { kernel: g[0], stride: g[1], pad: [g[2], g[3]], out: [g[4], g[5]] }
    }
    fn to_array(self) -> [usize; 6] {
        [self.kernel, self.stride, self.pad[0], self.pad[1], self.out[0], self.out[1]]
    }

    /// The output columns `ox` where tap `j` reads inside a row of `w` columns.
    fn columns(&self, j: usize, w: usize) -> std::ops::Range<usize> {
        let (s, left) = (self.stride, self.pad[1]);
        let lo = left.saturating_sub(j).div_ceil(s);
        // ix = s ox + j - left < w  <=>  ox < (w + left - j) / s (ceil)
        let hi = if w + left > j { (w + left - j).div_ceil(s) } else { 0 };
        lo.min(self.out[1])..hi.min(self.out[1]).max(lo.min(self.out[1]))
    }

    /// The input row of output row `oy` and tap row `i`, if inside `h` rows.
    fn row(&self, oy: usize, i: usize, h: usize) -> Option<usize> {
        (oy * self.stride + i).checked_sub(self.pad[0]).filter(|&r| r < h)
    }
}

/// The geometry where the dedicated kernel runs `conv` on `x`: a depthwise convolution
/// (groups = input channels = output channels, weight `[C, 1, k, k]`, square kernel and
/// stride, no dilation) on the CPU backend in f32 or f64, the generic kernels not forced
/// and `INDOOR_GEONET_BURN_CONV` unset; `None` otherwise.
fn dedicated(conv: &Conv2d, x: &Tensor<4>) -> Option<DepthwiseGeom> {
    let [c_out, c_in_per_group, kh, kw] = conv.weight.dims();
    let [_, c, h, w] = x.dims();
    let depthwise = conv.groups == c && c_out == c && c_in_per_group == 1 && kh == kw && conv.stride[0] == conv.stride[1];
    let plain = conv.dilation == [1, 1] && !crate::cpu::generic_forced() && !crate::switches::Switch::BurnConv.is_set();
    if !(depthwise && plain && runs_on_cpu_kernels(&[x, &conv.weight.val()])) {
        return None;
    }
    let (k, s) = (kh, conv.stride[0]);
    let [(top, bottom), (left, right)] = match conv.padding {
        PaddingConfig2d::Valid => [(0, 0), (0, 0)],
        PaddingConfig2d::Explicit(top, left, bottom, right) => [(top, bottom), (left, right)],
        PaddingConfig2d::Same => [h, w].map(|n| {
            let total = ((n.div_ceil(s) - 1) * s + k).saturating_sub(n);
            (total / 2, total - total / 2)
        }),
    };
    if h + top + bottom < k || w + left + right < k {
        return None;
    }
    let out = [(h + top + bottom - k) / s + 1, (w + left + right - k) / s + 1];
    Some(DepthwiseGeom { kernel: k, stride: s, pad: [top, left], out })
}

/// `conv.forward(x)` through the dedicated depthwise kernel where it applies (see
/// [`dedicated`]), `None` where it does not (the caller keeps burn's convolution).
pub fn try_depthwise_conv2d(conv: &Conv2d, x: &Tensor<4>) -> Option<Tensor<4>> {
    let geom = dedicated(conv, x)?;
    let bias = match &conv.bias {
        Some(b) => b.val(),
        None => Tensor::zeros([conv.weight.dims()[0]], (&x.device(), x.dtype())),
    };
    let (x, weight, bias) = (x.clone().into_dispatch(), conv.weight.val().into_dispatch(), bias.into_dispatch());
    Some(Tensor::from_dispatch(<Dispatch as DepthwiseBackend>::depthwise_conv2d(x, weight, bias, geom.to_array())))
}

/// The element operations the kernel needs beyond [`Real`].
trait Arith: Real + std::ops::Mul<Output = Self> + std::ops::AddAssign {}
impl Arith for f32 {}
impl Arith for f64 {}

/// `sum a[i] * b[i]` (or `sum a[i]` without `b`) in eight interleaved partial sums:
/// a single running sum is one dependent add per element (the float add's latency,
/// about 4 cycles, per element), and the compiler may not reorder float sums itself.
/// The weight gradient's row sums ran that way and took 17% of `train_step_lite0_n3_b4`
/// (perf).
fn dot_lanes<T: Arith>(a: &[T], b: Option<&[T]>) -> T {
    const LANES: usize = 8;
    let mut acc = [T::default(); LANES];
    let mut total = T::default();
    match b {
        Some(b) => {
            let b = &b[..a.len()];
            let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
            let (ra, rb) = (ca.remainder(), cb.remainder());
            for (x, y) in ca.zip(cb) {
                for l in 0..LANES {
                    acc[l] += x[l] * y[l];
                }
            }
            for (&x, &y) in ra.iter().zip(rb) {
                total += x * y;
            }
        }
        None => {
            let ca = a.chunks_exact(LANES);
            for &x in ca.remainder() {
                total += x;
            }
            for x in ca {
                for l in 0..LANES {
                    acc[l] += x[l];
                }
            }
        }
    }
    for v in acc {
        total += v;
    }
    total
}

fn dims4(t: &FlexTensor) -> [usize; 4] {
    let s = t.layout().shape();
    assert!(s.num_dims() == 4, "depthwise convolution needs [B, C, H, W], got {s:?}");
    [s[0], s[1], s[2], s[3]]
}

fn forward_typed<T: Arith>(x: &FlexTensor, weight: &FlexTensor, bias: &FlexTensor, g: DepthwiseGeom) -> FlexTensor {
    let [b, c, h, w] = dims4(x);
    let (xs, ws, bs) = (slice::<T>(x), slice::<T>(weight), slice::<T>(bias));
    let (k, [oh, ow]) = (g.kernel, g.out);
    let mut out = vec![T::default(); b * c * oh * ow];
    if oh * ow > 0 && h * w > 0 {
        let columns: Vec<std::ops::Range<usize>> = (0..k).map(|j| g.columns(j, w)).collect();
        out.par_chunks_mut(oh * ow).zip(xs.par_chunks(h * w)).enumerate().for_each(|(plane, (y, x))| {
            let ch = plane % c;
            let taps = &ws[ch * k * k..][..k * k];
            y.fill(bs[ch]);
            for (oy, y_row) in y.chunks_exact_mut(ow).enumerate() {
                for i in 0..k {
                    let Some(r) = g.row(oy, i, h) else { continue };
                    let x_row = &x[r * w..][..w];
                    for (j, cols) in columns.iter().enumerate() {
                        if cols.is_empty() {
                            continue;
                        }
                        let t = taps[i * k + j];
                        let first = cols.start * g.stride + j - g.pad[1];
                        let outs = &mut y_row[cols.clone()];
                        if g.stride == 1 {
                            for (o, &v) in outs.iter_mut().zip(&x_row[first..first + cols.len()]) {
                                *o += t * v;
                            }
                        } else {
                            for (o, &v) in outs.iter_mut().zip(x_row[first..].iter().step_by(g.stride)) {
                                *o += t * v;
                            }
                        }
                    }
                }
            }
        });
    }
    new_tensor(out, [b, c, oh, ow], x.dtype())
}

/// The input, weight and bias gradients of [`forward_typed`] for the output gradient
/// `dy`, each where `want` asks for it.
fn backward_typed<T: Arith>(
    x: &FlexTensor,
    weight: &FlexTensor,
    dy: &FlexTensor,
    g: DepthwiseGeom,
    want: [bool; 3],
) -> [Option<FlexTensor>; 3] {
    let [b, c, h, w] = dims4(x);
    let (xs, ws, dys) = (slice::<T>(x), slice::<T>(weight), slice::<T>(dy));
    let (k, [oh, ow]) = (g.kernel, g.out);
    // One task per channel: its weight and bias gradients, and its input-gradient plane
    // of every image (the planes of one channel are strided by C planes).
    let columns: Vec<std::ops::Range<usize>> = (0..k).map(|j| g.columns(j, w)).collect();
    let per_channel: Vec<(Vec<T>, T, Vec<T>)> = (0..c)
        .into_par_iter()
        .map(|ch| {
            let taps = &ws[ch * k * k..][..k * k];
            let mut dw = vec![T::default(); k * k];
            let mut db = T::default();
            let mut dx = vec![T::default(); if want[0] { b * h * w } else { 0 }];
            // The input row under a tap, gathered at the stride (stride 2 only).
            let mut strided = vec![T::default(); ow];
            for img in 0..b {
                let plane = img * c + ch;
                let (x, dy) = (&xs[plane * h * w..][..h * w], &dys[plane * oh * ow..][..oh * ow]);
                if want[2] {
                    db += dot_lanes(dy, None);
                }
                for (oy, dy_row) in dy.chunks_exact(ow).enumerate() {
                    for i in 0..k {
                        let Some(r) = g.row(oy, i, h) else { continue };
                        for (j, cols) in columns.iter().enumerate() {
                            if cols.is_empty() {
                                continue;
                            }
                            let first = r * w + cols.start * g.stride + j - g.pad[1];
                            let grads = &dy_row[cols.clone()];
                            if want[1] {
                                let under = if g.stride == 1 {
                                    &x[first..first + grads.len()]
                                } else {
                                    let under = &mut strided[..grads.len()];
                                    for (u, &v) in under.iter_mut().zip(x[first..].iter().step_by(g.stride)) {
                                        *u = v;
                                    }
                                    &*under
                                };
                                dw[i * k + j] += dot_lanes(grads, Some(under));
                            }
                            if want[0] {
                                let t = taps[i * k + j];
                                let dx_plane = &mut dx[img * h * w..][..h * w];
                                if g.stride == 1 {
                                    for (o, &d) in dx_plane[first..first + grads.len()].iter_mut().zip(grads) {
                                        *o += t * d;
                                    }
                                } else {
                                    for (o, &d) in dx_plane[first..].iter_mut().step_by(g.stride).zip(grads) {
                                        *o += t * d;
                                    }
                                }
                            }
                        }
                    }
                }
            }
            (dw, db, dx)
        })
        .collect();
    let dtype = x.dtype();
    let dx = want[0].then(|| {
        let mut out = vec![T::default(); b * c * h * w];
        for (ch, (_, _, dx)) in per_channel.iter().enumerate() {
            for img in 0..b {
                out[(img * c + ch) * h * w..][..h * w].copy_from_slice(&dx[img * h * w..][..h * w]);
            }
        }
        new_tensor(out, [b, c, h, w], dtype)
    });
    let dw = want[1].then(|| new_tensor(per_channel.iter().flat_map(|(dw, _, _)| dw.iter().copied()).collect(), [c, 1, k, k], dtype));
    let db = want[2].then(|| new_tensor(per_channel.iter().map(|(_, db, _)| *db).collect(), [c], dtype));
    [dx, dw, db]
}

fn forward(x: &FlexTensor, weight: &FlexTensor, bias: &FlexTensor, g: DepthwiseGeom) -> FlexTensor {
    match x.dtype() {
        burn::backend::DType::F32 => forward_typed::<f32>(x, weight, bias, g),
        burn::backend::DType::F64 => forward_typed::<f64>(x, weight, bias, g),
        other => panic!("the CPU kernels support f32 and f64, got {other:?}"),
    }
}

impl DepthwiseBackend for Flex {
    fn depthwise_conv2d(x: FlexTensor, weight: FlexTensor, bias: FlexTensor, geom: [usize; 6]) -> FlexTensor {
        forward(&x.to_contiguous(), &weight.to_contiguous(), &bias.to_contiguous(), DepthwiseGeom::from_array(geom))
    }
}

#[derive(Debug)]
struct DepthwiseBackward;

impl Backward<Flex, 3> for DepthwiseBackward {
    type State = (FlexTensor, FlexTensor, [usize; 6]);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let dy = grads.consume::<Flex>(&ops.node).to_contiguous();
        let (x, weight, geom) = ops.state;
        let parents = ops.parents;
        let want = [parents[0].is_some(), parents[1].is_some(), parents[2].is_some()];
        let g = DepthwiseGeom::from_array(geom);
        let result = match x.dtype() {
            burn::backend::DType::F32 => backward_typed::<f32>(&x, &weight, &dy, g, want),
            burn::backend::DType::F64 => backward_typed::<f64>(&x, &weight, &dy, g, want),
            other => panic!("the CPU kernels support f32 and f64, got {other:?}"),
        };
        for (node, grad) in parents.into_iter().zip(result) {
            if let (Some(node), Some(grad)) = (node, grad) {
                grads.register::<Flex>(node.id, grad);
            }
        }
    }
}

impl<C: CheckpointStrategy> DepthwiseBackend for Autodiff<Flex, C> {
    fn depthwise_conv2d(x: FloatTensor<Self>, weight: FloatTensor<Self>, bias: FloatTensor<Self>, geom: [usize; 6]) -> FloatTensor<Self> {
        let nodes = [x.node(), weight.node(), bias.node()];
        let g = DepthwiseGeom::from_array(geom);
        match DepthwiseBackward.prepare::<C>(nodes).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (x, weight) = (x.primitive().clone().to_contiguous(), weight.primitive().clone().to_contiguous());
                let out = forward(&x, &weight, &bias.into_primitive().to_contiguous(), g);
                prep.finish((x, weight, geom), out)
            }
            OpsKind::UnTracked(prep) => {
                let (x, weight) = (x.into_primitive().to_contiguous(), weight.into_primitive().to_contiguous());
                prep.finish(forward(&x, &weight, &bias.into_primitive().to_contiguous(), g))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{cpu, max_abs_diff, tensor, to_vec};
    use burn::nn::conv::Conv2dConfig;
    use burn::tensor::DType;

    fn values(n: usize, seed: usize) -> Vec<f64> {
        (0..n).map(|i| ((i * 2654435761 + seed * 97) % 1000) as f64 / 500.0 - 1.0).collect()
    }

    #[test]
    fn forward_and_backward_equal_burns_grouped_convolution() {
        let dev = cpu().autodiff();
        let cases = [
            (3, 1, PaddingConfig2d::Explicit(1, 1, 1, 1), [7, 9], DType::F64),
            (5, 1, PaddingConfig2d::Explicit(2, 2, 2, 2), [6, 5], DType::F64),
            (3, 2, PaddingConfig2d::Same, [8, 10], DType::F64),
            (5, 2, PaddingConfig2d::Same, [9, 7], DType::F64),
            (3, 2, PaddingConfig2d::Explicit(1, 1, 1, 1), [5, 6], DType::F64),
            (5, 2, PaddingConfig2d::Same, [12, 16], DType::F32),
            // Rows of several 8-wide partial-sum blocks and a remainder (`dot_lanes`).
            (3, 1, PaddingConfig2d::Explicit(1, 1, 1, 1), [4, 21], DType::F64),
            (5, 2, PaddingConfig2d::Same, [6, 43], DType::F64),
        ];
        for (k, s, padding, [h, w], dtype) in cases {
            let c = 4;
            let mut conv = Conv2dConfig::new([c, c], [k, k])
                .with_stride([s, s])
                .with_groups(c)
                .with_padding(padding.clone())
                .with_bias(true)
                .init(&dev);
            conv.weight = conv.weight.map(|t| tensor(&values(c * k * k, 5), [c, 1, k, k], &t.device()).cast(dtype).require_grad());
            conv.bias = conv.bias.map(|b| b.map(|t| tensor(&values(c, 9), [c], &t.device()).cast(dtype).require_grad()));
            let n = 2 * c * h * w;
            let run = |dedicated: bool| {
                let x = tensor(&values(n, 1), [2, c, h, w], &dev).cast(dtype).require_grad();
                let y = if dedicated { try_depthwise_conv2d(&conv, &x).expect("the kernel applies") } else { conv.forward(x.clone()) };
                let weights = tensor(&values(y.shape().num_elements(), 3), y.dims(), &dev).cast(dtype);
                let grads = (y.clone() * weights).sum().backward();
                let dw = conv.weight.val().grad(&grads).unwrap();
                let db = conv.bias.as_ref().unwrap().val().grad(&grads).unwrap();
                (y.dims(), [to_vec(y), to_vec(x.grad(&grads).unwrap()), to_vec(dw), to_vec(db)])
            };
            let ((dims, ours), (theirs_dims, theirs)) = (run(true), run(false));
            assert_eq!(dims, theirs_dims, "k {k} s {s} {padding:?} {h}x{w}: output size");
            let tol = if dtype == DType::F64 { 1e-12 } else { 1e-4 };
            for (what, (a, b)) in ["output", "input gradient", "weight gradient", "bias gradient"].iter().zip(ours.iter().zip(&theirs)) {
                let d = max_abs_diff(a, b);
                assert!(d < tol, "k {k} s {s} {padding:?} {h}x{w} {dtype:?}: {what} differs by {d}");
            }
        }
    }

    #[test]
    fn same_padding_of_an_even_size_pads_after() {
        // 4x4 of ones, a 3x3 stride-2 filter of ones: TensorFlow's "same" pads one row and
        // column after, so the outputs sum 9, 6, 6 and 4 ones.
        let dev = cpu();
        let mut conv = Conv2dConfig::new([1, 1], [3, 3]).with_stride([2, 2]).with_groups(1).with_padding(PaddingConfig2d::Same).init(&dev);
        conv.weight = conv.weight.map(|t| Tensor::ones([1, 1, 3, 3], &t.device()));
        conv.bias = None;
        let y = try_depthwise_conv2d(&conv, &Tensor::ones([1, 1, 4, 4], &dev)).unwrap();
        assert_eq!(to_vec(y), vec![9.0, 6.0, 6.0, 4.0]);
    }
}
