//! Forward and backward of the convolution on raw NCHW slices.

use burn::backend::flex::FlexTensor;
use rayon::prelude::*;

use super::geom::{Geom, col2im_row_add};
use super::tiles::{SharedMut, Tiling, View, inner_threads, matmul_raw, tile_view, with_scratch};
use crate::cpu::{Real, new_tensor, relu_of, slice};

pub(super) fn forward_typed<T: Real>(
    x: &FlexTensor,
    weight: &FlexTensor,
    bias: &FlexTensor,
    residual: Option<&FlexTensor>,
    relu: bool,
    g: &Geom,
) -> FlexTensor {
    let (xs, ws, bs) = (slice::<T>(x), slice::<T>(weight), slice::<T>(bias));
    assert_eq!(bs.len(), g.co, "conv2d_gemm: bias of {} values for {} output channels", bs.len(), g.co);
    let out = convolve(xs, ws, Some(bs), residual.map(slice::<T>), relu, g);
    new_tensor(out, [g.b, g.co, g.ho, g.wo], x.dtype())
}

/// The convolution of `g` on raw NCHW slices: `relu?(x * w + bias + residual)` (bias 0
/// where `None`), `[B, C_out, H_out, W_out]` row-major; the direct kernel where it
/// suits `g`, the im2col + GEMM route otherwise.
pub(super) fn convolve<T: Real>(xs: &[T], ws: &[T], bs: Option<&[T]>, res: Option<&[T]>, relu: bool, g: &Geom) -> Vec<T> {
    #[cfg(target_arch = "x86_64")]
    if let Some(out) = super::direct::convolve(xs, ws, bs, res, relu, g) {
        return out;
    }
    convolve_gemm(xs, ws, bs, res, relu, g)
}

/// [`convolve`] through im2col tiles and the GEMM, whatever the geometry.
pub(super) fn convolve_gemm<T: Real>(xs: &[T], ws: &[T], bs: Option<&[T]>, res: Option<&[T]>, relu: bool, g: &Geom) -> Vec<T> {
    let (n, k) = (g.n(), g.k());
    assert!(
        res.is_none_or(|r| r.len() == g.b * g.co * n),
        "conv2d_gemm: residual of {:?} values for an output [{}, {}, {}, {}]",
        res.map(<[T]>::len),
        g.b,
        g.co,
        g.ho,
        g.wo
    );
    // Left uninitialised: the tasks below write every element (their pixel ranges cover
    // every image's 0..N) before anything reads it.
    let total = g.b * g.co * n;
    let mut out: Vec<T> = Vec::with_capacity(total);
    let tiling = Tiling::new(g);
    let threads = inner_threads(tiling.tasks, g.co * n * k);
    let dst = SharedMut(out.as_mut_ptr());
    let prefill = res.is_some() || bs.is_some_and(|b| b.iter().any(|&v| v != T::default()));
    // One task: image b's output pixels `pixels`, its im2col tile in `col`.
    let tile = |b: usize, pixels: std::ops::Range<usize>, col: &mut [T]| {
        let (p0, len) = (pixels.start, pixels.len());
        let rhs = tile_view(&xs[b * g.image_len()..][..g.image_len()], g, pixels, col);
        let dst = dst;
        // SAFETY: this task alone touches rows 0..C_out, columns p0..p0 + len of image b's
        // output (within `out`'s capacity), and `out` outlives the loop.
        let row = |c: usize| unsafe { dst.0.add((b * g.co + c) * n + p0) };
        // The GEMM accumulates onto bias (+ residual), and the ReLU follows while the
        // output tile is still in cache. The first writes go through raw pointers: the
        // memory is not initialised before them. Without either (the convolutions that
        // a batch norm follows, the input gradient), the GEMM writes the tile without
        // reading it and nothing is prefilled.
        let prefilled = if prefill { 0..g.co } else { 0..0 };
        for c in prefilled {
            let (dst_row, bias) = (row(c), bs.map_or(T::default(), |b| b[c]));
            // SAFETY: `dst_row` starts this task's row c and i < len stays in it; `write`
            // because the memory is not initialised yet.
            match res {
                Some(r) => {
                    r[(b * g.co + c) * n + p0..][..len].iter().enumerate().for_each(|(i, &v)| unsafe { dst_row.add(i).write(v + bias) })
                }
                None => (0..len).for_each(|i| unsafe { dst_row.add(i).write(bias) }),
            }
        }
        // SAFETY: row c's `len` elements belong to this task alone and are initialised by
        // the GEMM below before `rows` is called (after it).
        let rows = |c: usize| unsafe { std::slice::from_raw_parts_mut(row(c), len) };
        // SAFETY: the C_out x len destination (stride n) is this task's tile of `out`.
        unsafe { matmul_raw(g.co, len, k, row(0), n, prefill, View::rows(ws, k), rhs, threads) };
        if relu {
            for c in 0..g.co {
                rows(c).iter_mut().for_each(|v| *v = relu_of(*v));
            }
        }
    };
    (0..tiling.tasks).into_par_iter().for_each(|t| {
        let (b, pixels) = tiling.task(t, n);
        let scratch = if g.pointwise() { 0 } else { k * pixels.len() };
        with_scratch(scratch, |col| tile(b, pixels, col));
    });
    // SAFETY: every element was written above.
    unsafe { out.set_len(total) };
    out
}

/// The gradients asked for, each `None` where not wanted.
pub(super) struct Grads {
    pub(super) x: Option<FlexTensor>,
    pub(super) weight: Option<FlexTensor>,
    pub(super) bias: Option<FlexTensor>,
}

pub(super) fn backward_typed<T: Real>(x: &FlexTensor, weight: &FlexTensor, dy: &[T], g: &Geom, want: [bool; 3]) -> Grads {
    let (xs, ws) = (slice::<T>(x), slice::<T>(weight));
    let (n, k, dtype) = (g.n(), g.k(), x.dtype());
    let grad_out = |b: usize| &dy[b * g.co * n..][..g.co * n];
    let tiling = Tiling::new(g);

    let dw = want[1].then(|| new_tensor(weight_grad(xs, dy, g), [g.co, g.ci, g.kh, g.kw], dtype));

    // Stride 1 (every pointwise convolution among them): dX is the "full" correlation of
    // dY with the flipped, transposed kernel, a forward convolution (parallel tiles, no
    // scatter). Strided: dX_b = col2im(W^T [K, C_out] x dY_b [C_out, N]), images in
    // parallel, the tiles of one image in turn (neighbouring tiles add onto shared input
    // rows).
    let dx = want[0].then(|| {
        if let Some((flipped, gt)) = transposed_conv(ws, g) {
            return new_tensor(convolve(dy, &flipped, None, None, false, &gt), [g.b, g.ci, g.h, g.w], dtype);
        }
        let mut dx = vec![T::default(); g.b * g.image_len()];
        let threads = inner_threads(g.b, g.co * n * k);
        let lhs = View::transposed(ws, k);
        dx.par_chunks_mut(g.image_len()).enumerate().for_each(|(b, dx_b)| {
            for t in 0..tiling.per_image {
                let (_, pixels) = tiling.task(t, n);
                let len = pixels.len();
                with_scratch(k * len, |dcol: &mut [T]| {
                    // SAFETY: `dcol` is this task's own K x len buffer.
                    unsafe {
                        matmul_raw(k, len, g.co, dcol.as_mut_ptr(), len, false, lhs, View::rows(&grad_out(b)[pixels.start..], n), threads)
                    };
                    for (r, row) in dcol.chunks(len).enumerate() {
                        col2im_row_add(row, g, r, pixels.clone(), dx_b);
                    }
                });
            }
        });
        new_tensor(dx, [g.b, g.ci, g.h, g.w], dtype)
    });

    // db [C_out] = sum over images and pixels of dY.
    let db = want[2].then(|| {
        let db: Vec<T> = (0..g.co)
            .into_par_iter()
            .map(|c| T::from_f64((0..g.b).map(|b| grad_out(b)[c * n..][..n].iter().map(|v| v.to_f64()).sum::<f64>()).sum()))
            .collect();
        new_tensor(db, [g.co], dtype)
    });
    Grads { x: dx, weight: dw, bias: db }
}

/// The weight gradient `dW [C_out, C_in, kh, kw]` of the convolution `g` of `xs` whose
/// output gradient is `dy`: the direct kernel where it suits `g`, the GEMM otherwise.
pub(super) fn weight_grad<T: Real>(xs: &[T], dy: &[T], g: &Geom) -> Vec<T> {
    #[cfg(target_arch = "x86_64")]
    if let Some(dw) = super::direct::weight_grad(xs, dy, g) {
        return dw;
    }
    weight_grad_gemm(xs, dy, g)
}

/// dW [C_out, K] = sum over tiles of dY_tile [C_out, len] x col_tile^T [len, K]: the
/// tasks split into one contiguous group per thread, each summing into its own buffer,
/// then the buffers added (a fixed order for a given thread count).
pub(super) fn weight_grad_gemm<T: Real>(xs: &[T], dy: &[T], g: &Geom) -> Vec<T> {
    let (n, k) = (g.n(), g.k());
    let image = |b: usize| &xs[b * g.image_len()..][..g.image_len()];
    let grad_out = |b: usize| &dy[b * g.co * n..][..g.co * n];
    let tiling = Tiling::new(g);
    let groups = rayon::current_num_threads().min(tiling.tasks).max(1);
    let threads = inner_threads(groups, g.co * n * k);
    (0..groups)
        .into_par_iter()
        .map(|grp| {
            let mut acc = vec![T::default(); g.co * k];
            let tasks = grp * tiling.tasks / groups..(grp + 1) * tiling.tasks / groups;
            for (i, t) in tasks.enumerate() {
                let (b, pixels) = tiling.task(t, n);
                let (p0, len) = (pixels.start, pixels.len());
                with_scratch(if g.pointwise() { 0 } else { k * len }, |col| {
                    let cols = tile_view(image(b), g, pixels, col);
                    // col_tile^T: element (p, r) of the tile at row r, column p.
                    let rhs = View { data: cols.data, rs: cols.cs, cs: cols.rs };
                    // SAFETY: `acc` is this group's own C_out x K buffer.
                    unsafe { matmul_raw(g.co, k, len, acc.as_mut_ptr(), k, i > 0, View::rows(&grad_out(b)[p0..], n), rhs, threads) };
                });
            }
            acc
        })
        .reduce_with(|mut a, b| {
            a.iter_mut().zip(&b).for_each(|(x, &y)| *x = *x + y);
            a
        })
        .unwrap_or_else(|| vec![T::default(); g.co * k])
}

/// For a stride-1 convolution `g`: the kernel `W'[c_in, c_out, ky, kx] = W[c_out, c_in,
/// kh - 1 - ky, kw - 1 - kx]` and the geometry of the convolution of the output gradient
/// `[B, C_out, H_out, W_out]` with it (padding `k - 1 - pad`) whose result is the input
/// gradient `[B, C_in, H, W]`; `None` for strided (or over-padded) convolutions.
pub(super) fn transposed_conv<T: Real>(ws: &[T], g: &Geom) -> Option<(Vec<T>, Geom)> {
    if g.stride != [1, 1] || g.pad[0] >= g.kh || g.pad[1] >= g.kw {
        return None;
    }
    let taps = g.kh * g.kw;
    let mut flipped = vec![T::default(); ws.len()];
    // One input channel's [C_out, taps] block per task: this ran on the calling thread
    // with three integer divisions per element, 14% of the serial time of a ResNet-50
    // training step (perf, main thread).
    flipped.par_chunks_mut((g.co * taps).max(1)).enumerate().for_each(|(ci, block)| {
        for (co, dst) in block.chunks_exact_mut(taps).enumerate() {
            let src = &ws[(co * g.ci + ci) * taps..][..taps];
            dst.iter_mut().zip(src.iter().rev()).for_each(|(d, &v)| *d = v);
        }
    });
    let pad = [g.kh - 1 - g.pad[0], g.kw - 1 - g.pad[1]];
    let gt = Geom::from_sizes([g.b, g.co, g.ho, g.wo], [g.ci, g.kh, g.kw], [1, 1], pad);
    debug_assert_eq!([gt.ho, gt.wo], [g.h, g.w]);
    Some((flipped, gt))
}
