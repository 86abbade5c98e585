//! The 3x3 mean filter of SSIM as a dedicated CPU op.
//!
//! SSIM filters five images per comparison at every scale; through burn 0.22's
//! `avg_pool2d` the backward alone was over a quarter of the loss layer's time (perf
//! profile of `bench --cases loss_layer_fwd_bwd`). The filter is separable and its
//! backward is the same filter: with `count(q)` the number of pixels of window `q`
//! inside the image, `out = boxsum(x) / count` and `d out / d x = boxsum(g / count)`
//! (the 3x3 window is symmetric). Both run as one pass per plane over raw slices, as a
//! burn backend extension for `Flex` and `Autodiff<Flex>`; other backends and dtypes
//! are `None` from [`try_mean3x3`] and keep `avg_pool2d`, which it matches to rounding
//! (tested).

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Dispatch, Flex, backend_extension};
use burn::tensor::Tensor;
use rayon::prelude::*;

use crate::cpu::{Real, by_dtype, new_tensor, runs_on_cpu_kernels, slice};

/// The filter as a backend operation.
#[backend_extension(Flex, Autodiff)]
pub trait MeanFilterBackend: burn::backend::Backend {
    /// 3x3 mean, stride 1, same size, border windows averaging only inside pixels, of
    /// `x` `[B, C, H, W]`.
    fn mean3x3(x: FloatTensor<Self>) -> FloatTensor<Self>;
}

/// 3x3 mean filter, stride 1, same-size output; border windows average only the pixels
/// inside the image (TensorFlow SAME pooling, PyTorch `count_include_pad=False`),
/// through the dedicated kernel on the CPU backend (f32, f64, the generic kernels not
/// forced); `None` elsewhere (the caller then runs burn's `avg_pool2d`:
/// `loss::ssim::mean3x3`).
///
/// # Shapes
/// - `x`: `[batch, C, H, W]`; output the same
pub fn try_mean3x3(x: &Tensor<4>) -> Option<Tensor<4>> {
    (runs_on_cpu_kernels(&[x]) && !crate::cpu::generic_forced())
        .then(|| Tensor::from_dispatch(<Dispatch as MeanFilterBackend>::mean3x3(x.clone().into_dispatch())))
}

/// Pixels of the 3-wide window centred at `i` inside `0..n`.
#[inline]
pub(super) fn inside(i: usize, n: usize) -> f64 {
    1.0 + (i > 0) as u8 as f64 + (i + 1 < n) as u8 as f64
}

/// Unnormalised 3x3 box sums of an `h x w` plane, clipped at the border, into `out`;
/// `tmp` is scratch of the same size; `w >= 1`. Rows first, then columns (both vectorise).
pub(super) fn box_sum(src: &[f64], h: usize, w: usize, tmp: &mut [f64], out: &mut [f64]) {
    for (s, r) in src.chunks_exact(w).zip(tmp.chunks_exact_mut(w)) {
        if w == 1 {
            r[0] = s[0];
            continue;
        }
        r[0] = s[0] + s[1];
        for j in 1..w - 1 {
            r[j] = s[j - 1] + s[j] + s[j + 1];
        }
        r[w - 1] = s[w - 2] + s[w - 1];
    }
    for i in 0..h {
        let o = &mut out[i * w..(i + 1) * w];
        o.copy_from_slice(&tmp[i * w..(i + 1) * w]);
        if i > 0 {
            o.iter_mut().zip(&tmp[(i - 1) * w..i * w]).for_each(|(o, v)| *o += v);
        }
        if i + 1 < h {
            o.iter_mut().zip(&tmp[(i + 1) * w..(i + 2) * w]).for_each(|(o, v)| *o += v);
        }
    }
}

/// `out = boxsum(x * pre) * post` on one `h x w` plane, where `pre` and `post` are
/// either 1 or `1 / count` (forward: post; backward: pre).
fn box_plane<T: Real>(src: &[T], h: usize, w: usize, out: &mut [T], divide_before: bool) {
    let count = |p: usize| inside(p / w, h) * inside(p % w, w);
    let values: Vec<f64> = src.iter().enumerate().map(|(p, v)| if divide_before { v.to_f64() / count(p) } else { v.to_f64() }).collect();
    let (mut tmp, mut sums) = (vec![0.0; h * w], vec![0.0; h * w]);
    box_sum(&values, h, w, &mut tmp, &mut sums);
    for (p, (o, s)) in out.iter_mut().zip(&sums).enumerate() {
        *o = T::from_f64(if divide_before { *s } else { s / count(p) });
    }
}

fn filter_typed<T: Real>(x: &FlexTensor, divide_before: bool) -> FlexTensor {
    let s = x.layout().shape();
    assert!(s.num_dims() == 4, "mean3x3 needs [B, C, H, W], got {s:?}");
    let (h, w) = (s[2], s[3]);
    let plane = h * w;
    let src = slice::<T>(x);
    let mut out = vec![T::default(); src.len()];
    if plane > 0 {
        out.par_chunks_mut(plane).zip(src.par_chunks(plane)).for_each(|(o, p)| box_plane(p, h, w, o, divide_before));
    }
    new_tensor(out, [s[0], s[1], h, w], x.dtype())
}

fn filter(x: FlexTensor, divide_before: bool) -> FlexTensor {
    let x = x.to_contiguous();
    by_dtype!(filter_typed, x.dtype(), &x, divide_before)
}

impl MeanFilterBackend for Flex {
    fn mean3x3(x: FlexTensor) -> FlexTensor {
        filter(x, false)
    }
}

#[derive(Debug)]
struct MeanFilterBackward;

impl Backward<Flex, 1> for MeanFilterBackward {
    /// Nothing: the backward depends only on the shape of the gradient.
    type State = ();

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [node] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        if let Some(node) = node {
            grads.register::<Flex>(node.id, filter(grad, true));
        }
    }
}

impl<C: CheckpointStrategy> MeanFilterBackend for Autodiff<Flex, C> {
    fn mean3x3(x: FloatTensor<Self>) -> FloatTensor<Self> {
        match MeanFilterBackward.prepare::<C>([x.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let out = filter(x.primitive().clone(), false);
                prep.finish((), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(filter(x.into_primitive(), false)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{cpu, max_abs_diff, tensor, to_vec};
    use burn::tensor::module::avg_pool2d;
    use burn::tensor::ops::AvgPoolOptions;

    /// The dedicated filter, which must take `x`.
    fn mean3x3(x: Tensor<4>) -> Tensor<4> {
        try_mean3x3(&x).expect("the dedicated mean filter takes it")
    }

    /// burn's 3x3 mean with border windows over inside pixels only.
    fn avg_pool3x3(x: Tensor<4>) -> Tensor<4> {
        avg_pool2d(x, AvgPoolOptions::new([3, 3]).with_stride([1, 1]).with_padding([1, 1]).with_count_include_pad(false))
    }

    fn values(n: usize, seed: usize) -> Vec<f64> {
        (0..n).map(|i| ((i * 2654435761 + seed * 97) % 1000) as f64 / 500.0 - 1.0).collect()
    }

    #[test]
    fn forward_and_backward_match_avg_pool() {
        let dev = cpu().autodiff();
        // Odd and tiny sizes: 1-pixel and 2-pixel sides have every window clipped.
        for (h, w) in [(7, 9), (1, 5), (2, 2), (4, 1)] {
            let n = 2 * 3 * h * w;
            let weights = tensor(&values(n, 3), [2, 3, h, w], &dev);
            let run = |dedicated: bool| {
                let x = tensor(&values(n, 1), [2, 3, h, w], &dev).require_grad();
                let y = if dedicated { mean3x3(x.clone()) } else { avg_pool3x3(x.clone()) };
                let grads = (y.clone() * weights.clone()).sum().backward();
                (to_vec(y), to_vec(x.grad(&grads).unwrap()))
            };
            let (a, b) = (run(true), run(false));
            let max = max_abs_diff;
            assert!(max(&a.0, &b.0) < 1e-12 && max(&a.1, &b.1) < 1e-12, "{h}x{w}: {} {}", max(&a.0, &b.0), max(&a.1, &b.1));
        }
    }

    #[test]
    fn a_corner_window_averages_its_four_pixels() {
        let dev = cpu();
        let x = tensor(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0], [1, 1, 3, 3], &dev);
        let y = to_vec(mean3x3(x));
        assert_eq!(y[0], (1.0 + 2.0 + 4.0 + 5.0) / 4.0);
        assert_eq!(y[4], 5.0);
        assert_eq!(y[1], (1.0 + 2.0 + 3.0 + 4.0 + 5.0 + 6.0) / 6.0);
    }
}
