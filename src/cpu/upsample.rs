//! Nearest-neighbour 2x upsampling as a dedicated CPU op.
//!
//! DepthNet's decoder doubles every feature map before its up-convolution and every
//! coarser disparity before the next scale. burn-flex 0.22's `interpolate` (nearest)
//! computes a source index per output element: 3.3% of a ResNet-50 training step's
//! samples (perf), about 0.6 GB/s of output at `[20, 32, 144, 256]`. Here each input row
//! becomes one output row of duplicated pairs, copied once more for the row below, and
//! the backward sums each 2x2 block; both run per plane in parallel, as a burn backend
//! extension for `Flex` and `Autodiff<Flex>`. Other backends and dtypes keep
//! `interpolate`, which it equals exactly (tested).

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

/// The upsampling as a backend operation.
#[backend_extension(Flex, Autodiff)]
pub trait Upsample2xBackend: burn::backend::Backend {
    /// `out[b, c, y, x] = x[b, c, y / 2, x / 2]`: `[B, C, H, W]` to `[B, C, 2 H, 2 W]`.
    fn upsample2x(x: FloatTensor<Self>) -> FloatTensor<Self>;
}

/// Nearest-neighbour 2x upsampling of `x` `[B, C, H, W]` to `[B, C, 2 H, 2 W]` (each
/// value copied into its 2x2 block): the dedicated kernel on the CPU backend (f32,
/// f64), `None` elsewhere (the caller then uses burn's `interpolate`).
pub fn try_upsample2x(x: &Tensor<4>) -> Option<Tensor<4>> {
    (runs_on_cpu_kernels(&[x]) && !crate::cpu::generic_forced())
        .then(|| Tensor::from_dispatch(<Dispatch as Upsample2xBackend>::upsample2x(x.clone().into_dispatch())))
}

fn forward_typed<T: Real>(x: &FlexTensor) -> FlexTensor {
    let s = x.layout().shape();
    assert!(s.num_dims() == 4, "upsample2x needs [B, C, H, W], got {s:?}");
    let (h, w) = (s[2], s[3]);
    let src = slice::<T>(x);
    let mut out: Vec<T> = Vec::with_capacity(4 * src.len());
    if h * w > 0 {
        let planes = out.spare_capacity_mut()[..4 * src.len()].par_chunks_mut(4 * h * w);
        planes.zip(src.par_chunks(h * w)).for_each(|(o, p)| {
            for (rows, src_row) in o.chunks_exact_mut(4 * w).zip(p.chunks_exact(w)) {
                let (top, bottom) = rows.split_at_mut(2 * w);
                for (pair, &v) in top.chunks_exact_mut(2).zip(src_row) {
                    pair[0].write(v);
                    pair[1].write(v);
                }
                bottom.copy_from_slice(top);
            }
        });
    }
    // SAFETY: the planes cover the 4 len elements and every output row pair was written.
    unsafe { out.set_len(4 * src.len()) };
    new_tensor(out, [s[0], s[1], 2 * h, 2 * w], x.dtype())
}

/// The backward: `dx[b, c, y, x]` = the sum of `dy`'s 2x2 block at `(2 y, 2 x)`.
fn backward_typed<T: Real>(dy: &FlexTensor) -> FlexTensor {
    let s = dy.layout().shape();
    assert!(s.num_dims() == 4 && s[2].is_multiple_of(2) && s[3].is_multiple_of(2), "upsample2x backward needs [B, C, 2 H, 2 W], got {s:?}");
    let (h, w) = (s[2] / 2, s[3] / 2);
    let src = slice::<T>(dy);
    let mut dx: Vec<T> = Vec::with_capacity(src.len() / 4);
    if h * w > 0 {
        let planes = dx.spare_capacity_mut()[..src.len() / 4].par_chunks_mut(h * w);
        planes.zip(src.par_chunks(4 * h * w)).for_each(|(d, g)| {
            for (d_row, rows) in d.chunks_exact_mut(w).zip(g.chunks_exact(4 * w)) {
                let (top, bottom) = rows.split_at(2 * w);
                for ((v, t), b) in d_row.iter_mut().zip(top.chunks_exact(2)).zip(bottom.chunks_exact(2)) {
                    v.write((t[0] + t[1]) + (b[0] + b[1]));
                }
            }
        });
    }
    // SAFETY: every plane's rows were written above.
    unsafe { dx.set_len(src.len() / 4) };
    new_tensor(dx, [s[0], s[1], h, w], dy.dtype())
}

fn forward(x: FlexTensor) -> FlexTensor {
    let x = x.to_contiguous();
    by_dtype!(forward_typed, x.dtype(), &x)
}

impl Upsample2xBackend for Flex {
    fn upsample2x(x: FlexTensor) -> FlexTensor {
        forward(x)
    }
}

#[derive(Debug)]
struct Upsample2xBackward;

impl Backward<Flex, 1> for Upsample2xBackward {
    /// Nothing: the backward depends only on the gradient.
    type State = ();

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [node] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node).to_contiguous();
        if let Some(node) = node {
            grads.register::<Flex>(node.id, by_dtype!(backward_typed, grad.dtype(), &grad));
        }
    }
}

impl<C: CheckpointStrategy> Upsample2xBackend for Autodiff<Flex, C> {
    fn upsample2x(x: FloatTensor<Self>) -> FloatTensor<Self> {
        match Upsample2xBackward.prepare::<C>([x.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let out = forward(x.primitive().clone());
                prep.finish((), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(forward(x.into_primitive())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{cpu, tensor, to_vec};
    use burn::tensor::DType;
    use burn::tensor::module::interpolate;
    use burn::tensor::ops::{InterpolateMode, InterpolateOptions};

    fn values(n: usize, seed: usize) -> Vec<f64> {
        (0..n).map(|i| ((i * 2654435761 + seed * 97) % 1000) as f64 / 500.0 - 1.0).collect()
    }

    #[test]
    fn forward_and_backward_equal_burns_nearest_interpolate() {
        let dev = cpu().autodiff();
        // Odd sizes, a single row and a single column; f64 and f32.
        for (dtype, (h, w)) in [(DType::F64, (3, 5)), (DType::F64, (1, 4)), (DType::F64, (6, 1)), (DType::F32, (9, 16))] {
            let n = 2 * 3 * h * w;
            let weights = tensor(&values(4 * n, 3), [2, 3, 2 * h, 2 * w], &dev).cast(dtype);
            let run = |dedicated: bool| {
                let x = tensor(&values(n, 1), [2, 3, h, w], &dev).cast(dtype).require_grad();
                let y = if dedicated {
                    try_upsample2x(&x).expect("the CPU backend runs the dedicated kernel")
                } else {
                    interpolate(
                        x.clone(),
                        InterpolateOptions::new(InterpolateMode::Nearest).with_align_corners(false).with_output_size([2 * h, 2 * w]),
                    )
                };
                let grads = (y.clone() * weights.clone()).sum().backward();
                (to_vec(y), to_vec(x.grad(&grads).unwrap()))
            };
            let (ours, theirs) = (run(true), run(false));
            assert_eq!(ours.0, theirs.0, "{dtype:?} {h}x{w}: forward differs");
            let d = crate::test_util::max_abs_diff(&ours.1, &theirs.1);
            assert!(d < 1e-6, "{dtype:?} {h}x{w}: backward differs by {d}");
        }
    }

    #[test]
    fn each_value_fills_its_block_and_the_gradient_sums_it() {
        let dev = cpu().autodiff();
        let x = tensor(&[1.0, 2.0, 3.0, 4.0], [1, 1, 2, 2], &dev).require_grad();
        let y = try_upsample2x(&x).unwrap();
        assert_eq!(to_vec(y.clone()), vec![1.0, 1.0, 2.0, 2.0, 1.0, 1.0, 2.0, 2.0, 3.0, 3.0, 4.0, 4.0, 3.0, 3.0, 4.0, 4.0]);
        let g = tensor(&(0..16).map(f64::from).collect::<Vec<_>>(), [1, 1, 4, 4], &dev);
        let grads = (y * g).sum().backward();
        // Block (0, 0) holds 0, 1, 4, 5.
        assert_eq!(to_vec(x.grad(&grads).unwrap()), vec![10.0, 18.0, 42.0, 50.0]);
    }
}
