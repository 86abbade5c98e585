//! A dedicated 2-D convolution for the CPU (flex) backend: im2col in NCHW and one GEMM
//! per image, forward and backward.
//!
//! Written by hand because burn-flex 0.22's convolution spends about half of a ResNet-50
//! forward outside its GEMM (perf): it copies every input to NHWC on one thread, builds
//! im2col tiles of 512 pixels, calls a GEMM per tile into a fresh buffer and scatters the
//! result back transposed; and its backward (burn's default) runs a transposed
//! convolution and a convolution over swapped axes. Here the weight `[C_out, C_in, kh,
//! kw]` is already the GEMM's left matrix, the im2col matrix `[C_in kh kw, H_out W_out]`
//! is written row by row in parallel (contiguous copies when the stride is 1), and the
//! GEMM (the `gemm` crate, the one burn-flex uses, AVX-512 where the CPU has it) writes
//! the NCHW output in place over the broadcast bias. A 1x1 stride-1 convolution skips
//! im2col. The backward is two more GEMMs per image (weight: `dY col^T`; input:
//! `W^T dY`, then col2im). Other backends (wgpu, CUDA), dtypes other than f32 / f64, and
//! grouped, dilated or asymmetrically padded convolutions keep burn's `Conv2d::forward`;
//! the results equal it to rounding (tested).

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

use crate::kernel::{Real, by_dtype, generic_forced, new_tensor, runs_on_cpu_kernels, slice};

/// The convolution as a backend operation.
#[backend_extension(Flex, Autodiff)]
pub trait Conv2dGemmBackend: burn::backend::Backend {
    /// Convolves `x` `[B, C_in, H, W]` with `weight` `[C_out, C_in, kh, kw]` and adds
    /// `bias` `[C_out]`; `stride` and symmetric zero `padding` are `[rows, columns]`.
    /// Output `[B, C_out, (H + 2 pad - kh) / stride + 1, (W + 2 pad - kw) / stride + 1]`.
    fn conv2d_gemm(x: FloatTensor<Self>, weight: FloatTensor<Self>, bias: FloatTensor<Self>, stride: [usize; 2], padding: [usize; 2]) -> FloatTensor<Self>;
}

/// `conv.forward(x)`, through the dedicated kernel where it applies (flex device, f32 or
/// f64, one group, no dilation, symmetric padding; and the generic kernels not forced
/// by [`crate::kernel::force_generic`]), burn's convolution otherwise.
/// `INDOOR_GEONET_BURN_CONV=1` selects burn's convolution alone, for before/after timing.
pub fn conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let weight = conv.weight.val();
    let padding = match conv.padding {
        PaddingConfig2d::Valid => Some([0, 0]),
        PaddingConfig2d::Explicit(top, left, bottom, right) if top == bottom && left == right => Some([top, left]),
        _ => None,
    };
    let plain = conv.groups == 1 && conv.dilation == [1, 1];
    match padding {
        Some(padding) if plain && !generic_forced() && !burn_conv_selected() && runs_on_cpu_kernels(&[&x, &weight]) => {
            let bias = match &conv.bias {
                Some(b) => b.val(),
                None => Tensor::zeros([conv.weight.dims()[0]], (&x.device(), x.dtype())),
            };
            Tensor::from_dispatch(<Dispatch as Conv2dGemmBackend>::conv2d_gemm(
                x.into_dispatch(),
                weight.into_dispatch(),
                bias.into_dispatch(),
                conv.stride,
                padding,
            ))
        }
        _ => conv.forward(x),
    }
}

/// Whether `INDOOR_GEONET_BURN_CONV` (not `0`) asks for burn's convolution.
fn burn_conv_selected() -> bool {
    static ENV: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ENV.get_or_init(|| std::env::var_os("INDOOR_GEONET_BURN_CONV").is_some_and(|v| v != "0"))
}

/// The sizes of one convolution.
#[derive(Clone, Copy, Debug)]
struct Geom {
    b: usize,
    ci: usize,
    h: usize,
    w: usize,
    co: usize,
    kh: usize,
    kw: usize,
    stride: [usize; 2],
    pad: [usize; 2],
    ho: usize,
    wo: usize,
}

impl Geom {
    fn new(x: &FlexTensor, weight: &FlexTensor, stride: [usize; 2], pad: [usize; 2]) -> Self {
        let (s, k) = (x.layout().shape(), weight.layout().shape());
        assert!(s.num_dims() == 4 && k.num_dims() == 4 && s[1] == k[1], "conv2d_gemm: x [B, C, H, W] and weight [C_out, C, kh, kw], got {s:?} and {k:?}");
        assert!(stride[0] > 0 && stride[1] > 0 && s[2] + 2 * pad[0] >= k[2] && s[3] + 2 * pad[1] >= k[3], "conv2d_gemm: kernel {k:?} larger than the padded input {s:?}");
        let out = |n: usize, k: usize, p: usize, s: usize| (n + 2 * p - k) / s + 1;
        Self {
            b: s[0],
            ci: s[1],
            h: s[2],
            w: s[3],
            co: k[0],
            kh: k[2],
            kw: k[3],
            stride,
            pad,
            ho: out(s[2], k[2], pad[0], stride[0]),
            wo: out(s[3], k[3], pad[1], stride[1]),
        }
    }

    /// Rows of the im2col matrix (the GEMM's inner dimension): `C_in kh kw`.
    fn k(&self) -> usize {
        self.ci * self.kh * self.kw
    }

    /// Output pixels per image.
    fn n(&self) -> usize {
        self.ho * self.wo
    }

    /// Input elements per image.
    fn image_len(&self) -> usize {
        self.ci * self.h * self.w
    }

    /// A 1x1, stride-1, unpadded convolution: the image itself is the im2col matrix.
    fn pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.stride == [1, 1] && self.pad == [0, 0]
    }

    /// For kernel offset `k` along an axis of input size `n` and output size `n_out`:
    /// the output range whose input index `o * stride + k - pad` lies inside `0..n`.
    fn valid(n: usize, n_out: usize, k: usize, stride: usize, pad: usize) -> std::ops::Range<usize> {
        let lo = if pad > k { (pad - k).div_ceil(stride) } else { 0 };
        let hi = if n + pad > k { ((n + pad - k - 1) / stride + 1).min(n_out) } else { 0 };
        lo..hi.max(lo)
    }

    /// The kernel offsets `(c, ky, kx)` of im2col row `r`.
    fn row(&self, r: usize) -> (usize, usize, usize) {
        (r / (self.kh * self.kw), r / self.kw % self.kh, r % self.kw)
    }
}

/// Writes row `r` = `(c, ky, kx)` of one image's im2col matrix for the output pixels
/// `pixels` (row-major over `H_out x W_out`) into `dst`: `x[c, oy sy + ky - py, ox sx +
/// kx - px]`, 0 outside the image.
fn im2col_row<T: Real>(x: &[T], g: &Geom, r: usize, pixels: std::ops::Range<usize>, dst: &mut [T]) {
    let (c, ky, kx) = g.row(r);
    let src = &x[c * g.h * g.w..][..g.h * g.w];
    let xs = Geom::valid(g.w, g.wo, kx, g.stride[1], g.pad[1]);
    let ys = Geom::valid(g.h, g.ho, ky, g.stride[0], g.pad[0]);
    let mut p = pixels.start;
    while p < pixels.end {
        let (oy, ox0) = (p / g.wo, p % g.wo);
        let ox1 = g.wo.min(ox0 + pixels.end - p);
        let seg = &mut dst[p - pixels.start..][..ox1 - ox0];
        p += ox1 - ox0;
        if !ys.contains(&oy) {
            seg.fill(T::default());
            continue;
        }
        let line = &src[(oy * g.stride[0] + ky - g.pad[0]) * g.w..][..g.w];
        let lo = xs.start.clamp(ox0, ox1);
        let hi = xs.end.clamp(lo, ox1);
        seg[..lo - ox0].fill(T::default());
        seg[hi - ox0..].fill(T::default());
        let inside = &mut seg[lo - ox0..hi - ox0];
        if inside.is_empty() {
            continue;
        }
        let first = lo * g.stride[1] + kx - g.pad[1];
        if g.stride[1] == 1 {
            inside.copy_from_slice(&line[first..first + inside.len()]);
        } else {
            for (d, s) in inside.iter_mut().zip(line[first..].iter().step_by(g.stride[1])) {
                *d = *s;
            }
        }
    }
}

/// Writes the im2col matrix of one image `x` `[C_in, H, W]` into `col` `[C_in kh kw,
/// H_out W_out]` (see [`im2col_row`]), rows in parallel.
fn im2col<T: Real>(x: &[T], g: &Geom, col: &mut [T]) {
    let n = g.n();
    col.par_chunks_mut(n).enumerate().for_each(|(r, row)| im2col_row(x, g, r, 0..n, row));
}

/// The adjoint of [`im2col`]: sums the rows of `col` back onto the image `dx` `[C_in, H,
/// W]` (overwritten). Each channel plane is written by its own rows only: no races.
fn col2im<T: Real>(col: &[T], g: &Geom, dx: &mut [T]) {
    let (n, taps) = (g.n(), g.kh * g.kw);
    dx.par_chunks_mut(g.h * g.w).enumerate().for_each(|(c, plane)| {
        plane.fill(T::default());
        for t in 0..taps {
            let (_, ky, kx) = g.row(c * taps + t);
            let row = &col[(c * taps + t) * n..][..n];
            let xs = Geom::valid(g.w, g.wo, kx, g.stride[1], g.pad[1]);
            for oy in Geom::valid(g.h, g.ho, ky, g.stride[0], g.pad[0]) {
                let line = &mut plane[(oy * g.stride[0] + ky - g.pad[0]) * g.w..][..g.w];
                let src = &row[oy * g.wo..][..g.wo];
                for ox in xs.clone() {
                    let i = ox * g.stride[1] + kx - g.pad[1];
                    line[i] = T::from_f64(line[i].to_f64() + src[ox].to_f64());
                }
            }
        }
    });
}

/// A strided matrix view: element `(i, j)` at `data[i * rs + j * cs]`.
#[derive(Clone, Copy)]
struct View<'a, T> {
    data: &'a [T],
    rs: usize,
    cs: usize,
}

impl<'a, T> View<'a, T> {
    fn rows(data: &'a [T], row_len: usize) -> Self {
        Self { data, rs: row_len, cs: 1 }
    }
    fn transposed(data: &'a [T], row_len: usize) -> Self {
        Self { data, rs: 1, cs: row_len }
    }
    fn fits(&self, rows: usize, cols: usize) -> bool {
        rows == 0 || cols == 0 || (rows - 1) * self.rs + (cols - 1) * self.cs < self.data.len()
    }
}

/// `dst [m, n]` (row-major) `= (accumulate ? dst : 0) + lhs [m, k] x rhs [k, n]`, on the
/// `gemm` crate's kernels (threaded through rayon when the product is large).
fn matmul<T: Real>(m: usize, n: usize, k: usize, dst: &mut [T], accumulate: bool, lhs: View<T>, rhs: View<T>) {
    assert!(dst.len() >= m * n, "matmul: destination smaller than {m}x{n}");
    let threads = if m * n * k >= 1 << 21 { 0 } else { 1 };
    // SAFETY: `dst` holds the m x n row-major matrix and is borrowed mutably.
    unsafe { matmul_raw(m, n, k, dst.as_mut_ptr(), n, accumulate, lhs, rhs, threads) }
}

/// [`matmul`] into a raw destination whose row `i` starts at `dst + i * dst_rs`, on
/// `threads` threads (0: all of rayon's, 1: this one).
///
/// # Safety
/// `dst` must be valid for writes of every element `i * dst_rs + j` (`i < m`, `j < n`),
/// and no other thread may touch those elements during the call.
#[allow(clippy::too_many_arguments)]
unsafe fn matmul_raw<T: Real>(m: usize, n: usize, k: usize, dst: *mut T, dst_rs: usize, accumulate: bool, lhs: View<T>, rhs: View<T>, threads: usize) {
    assert!(lhs.fits(m, k) && rhs.fits(k, n), "matmul: operands smaller than {m}x{k} by {k}x{n}");
    if m == 0 || n == 0 {
        return;
    }
    let parallelism = if threads == 1 { gemm::Parallelism::None } else { gemm::Parallelism::Rayon(threads) };
    // SAFETY: the operand views were checked to cover every index the product reads; the
    // destination is the caller's promise.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            rhs.cs as isize,
            rhs.rs as isize,
            T::from_f64(1.0),
            T::from_f64(1.0),
            false,
            false,
            false,
            parallelism,
        );
    }
}

/// A raw pointer shared by the tasks of one parallel loop, each writing its own elements.
#[derive(Clone, Copy)]
struct SharedMut<T>(*mut T);
// SAFETY: only used to hand disjoint parts of one buffer to rayon tasks (see its uses).
unsafe impl<T> Send for SharedMut<T> {}
unsafe impl<T> Sync for SharedMut<T> {}

/// Elements of an im2col tile, sized to stay in the core's L2 cache (2 MiB here) with
/// the GEMM's packed panels.
const TILE_ELEMENTS: usize = 1 << 17;

fn forward_typed<T: Real>(x: &FlexTensor, weight: &FlexTensor, bias: &FlexTensor, g: &Geom) -> FlexTensor {
    let (xs, ws, bs) = (slice::<T>(x), slice::<T>(weight), slice::<T>(bias));
    assert_eq!(bs.len(), g.co, "conv2d_gemm: bias of {} values for {} output channels", bs.len(), g.co);
    let (n, k) = (g.n(), g.k());
    let mut out = vec![T::default(); g.b * g.co * n];
    out.par_chunks_mut(n).enumerate().for_each(|(i, row)| row.fill(bs[i % g.co]));
    // Tasks = (image, block of output pixels) whose im2col tile fits the L2 cache; each
    // writes its own columns of its own image's output. With fewer tasks than threads
    // the GEMM itself is threaded.
    let tile = (TILE_ELEMENTS / k.max(1)).max(64).min(n.max(1));
    let per_image = n.div_ceil(tile);
    let tasks = g.b * per_image;
    let threads = if tasks < rayon::current_num_threads() && g.co * n * k >= 1 << 21 { 0 } else { 1 };
    let dst = SharedMut(out.as_mut_ptr());
    (0..tasks).into_par_iter().for_each_init(Vec::new, |col, t| {
        let (b, p0) = (t / per_image, t % per_image * tile);
        let pixels = p0..(p0 + tile).min(n);
        let len = pixels.len();
        let image = &xs[b * g.image_len()..][..g.image_len()];
        let rhs = if g.pointwise() {
            View::rows(&image[p0..], n)
        } else {
            col.resize(k * len, T::default());
            for (r, row) in col.chunks_mut(len).enumerate() {
                im2col_row(image, g, r, pixels.clone(), row);
            }
            View::rows(col, len)
        };
        let dst = dst;
        // SAFETY: task t writes rows 0..C_out, columns `pixels` of image b's output, which
        // no other task writes; `out` outlives the loop.
        unsafe { matmul_raw(g.co, len, k, dst.0.add(b * g.co * n + p0), n, true, View::rows(ws, k), rhs, threads) };
    });
    new_tensor(out, [g.b, g.co, g.ho, g.wo], x.dtype())
}

/// The gradients asked for, each `None` where not wanted.
struct Grads {
    x: Option<FlexTensor>,
    weight: Option<FlexTensor>,
    bias: Option<FlexTensor>,
}

fn backward_typed<T: Real>(x: &FlexTensor, weight: &FlexTensor, dy: &FlexTensor, g: &Geom, want: [bool; 3]) -> Grads {
    let (xs, ws, dys) = (slice::<T>(x), slice::<T>(weight), slice::<T>(dy));
    let (n, k, dtype) = (g.n(), g.k(), x.dtype());
    let image = |b: usize| &xs[b * g.image_len()..][..g.image_len()];
    let grad_out = |b: usize| &dys[b * g.co * n..][..g.co * n];
    let mut col = if g.pointwise() || !(want[0] || want[1]) { Vec::new() } else { vec![T::default(); k * n] };

    // dW [C_out, K] = sum_b dY_b [C_out, N] x col_b^T [N, K].
    let dw = want[1].then(|| {
        let mut dw = vec![T::default(); g.co * k];
        for b in 0..g.b {
            let rhs = if g.pointwise() {
                image(b)
            } else {
                im2col(image(b), g, &mut col);
                &col
            };
            matmul(g.co, k, n, &mut dw, b > 0, View::rows(grad_out(b), n), View::transposed(rhs, n));
        }
        new_tensor(dw, [g.co, g.ci, g.kh, g.kw], dtype)
    });

    // dX_b = col2im(W^T [K, C_out] x dY_b [C_out, N]).
    let dx = want[0].then(|| {
        let mut dx = vec![T::default(); g.b * g.image_len()];
        for (b, dx_b) in dx.chunks_mut(g.image_len()).enumerate() {
            let lhs = View::transposed(ws, k);
            if g.pointwise() {
                matmul(k, n, g.co, dx_b, false, lhs, View::rows(grad_out(b), n));
            } else {
                matmul(k, n, g.co, &mut col, false, lhs, View::rows(grad_out(b), n));
                col2im(&col, g, dx_b);
            }
        }
        new_tensor(dx, [g.b, g.ci, g.h, g.w], dtype)
    });

    // db [C_out] = sum over images and pixels of dY.
    let db = want[2].then(|| {
        let db: Vec<T> = (0..g.co).into_par_iter().map(|c| T::from_f64((0..g.b).map(|b| grad_out(b)[c * n..][..n].iter().map(|v| v.to_f64()).sum::<f64>()).sum())).collect();
        new_tensor(db, [g.co], dtype)
    });
    Grads { x: dx, weight: dw, bias: db }
}

fn forward(x: FlexTensor, weight: FlexTensor, bias: FlexTensor, stride: [usize; 2], padding: [usize; 2]) -> FlexTensor {
    let (x, weight, bias) = (x.to_contiguous(), weight.to_contiguous(), bias.to_contiguous());
    let g = Geom::new(&x, &weight, stride, padding);
    by_dtype!(forward_typed, x.dtype(), &x, &weight, &bias, &g)
}

impl Conv2dGemmBackend for Flex {
    fn conv2d_gemm(x: FlexTensor, weight: FlexTensor, bias: FlexTensor, stride: [usize; 2], padding: [usize; 2]) -> FlexTensor {
        forward(x, weight, bias, stride, padding)
    }
}

#[derive(Debug)]
struct Conv2dGemmBackward;

impl Backward<Flex, 3> for Conv2dGemmBackward {
    /// The forward's input and weight (contiguous, Arc clones of their storage), stride
    /// and padding.
    type State = (FlexTensor, FlexTensor, [usize; 2], [usize; 2]);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [node_x, node_w, node_b] = ops.parents;
        let dy = grads.consume::<Flex>(&ops.node).to_contiguous();
        let (x, weight, stride, padding) = ops.state;
        let g = Geom::new(&x, &weight, stride, padding);
        let want = [node_x.is_some(), node_w.is_some(), node_b.is_some()];
        let out = by_dtype!(backward_typed, x.dtype(), &x, &weight, &dy, &g, want);
        for (node, grad) in [(node_x, out.x), (node_w, out.weight), (node_b, out.bias)] {
            if let (Some(node), Some(grad)) = (node, grad) {
                grads.register::<Flex>(node.id, grad);
            }
        }
    }
}

impl<C: CheckpointStrategy> Conv2dGemmBackend for Autodiff<Flex, C> {
    fn conv2d_gemm(x: FloatTensor<Self>, weight: FloatTensor<Self>, bias: FloatTensor<Self>, stride: [usize; 2], padding: [usize; 2]) -> FloatTensor<Self> {
        match Conv2dGemmBackward.prepare::<C>([x.node(), weight.node(), bias.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let x = x.primitive().to_contiguous();
                let weight = weight.primitive().to_contiguous();
                let out = forward(x.clone(), weight.clone(), bias.into_primitive(), stride, padding);
                prep.finish((x, weight, stride, padding), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(forward(x.into_primitive(), weight.into_primitive(), bias.into_primitive(), stride, padding)),
        }
    }
}

#[cfg(test)]
mod tests;
