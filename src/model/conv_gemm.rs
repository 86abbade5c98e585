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
use burn::backend::autodiff::ops::{Backward, NodeGuard, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Dispatch, Flex, backend_extension};
use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;
use burn::tensor::Tensor;
use rayon::prelude::*;

use crate::kernel::{Real, by_dtype, env_flag, generic_forced, new_tensor, runs_on_cpu_kernels, slice};

/// The convolution as a backend operation.
#[backend_extension(Flex, Autodiff)]
pub trait Conv2dGemmBackend: burn::backend::Backend {
    /// Convolves `x` `[B, C_in, H, W]` with `weight` `[C_out, C_in, kh, kw]`, adds `bias`
    /// `[C_out]`, then applies a ReLU where `relu`. `stride` and symmetric zero
    /// `padding` are `[rows, columns]`. Output `[B, C_out, (H + 2 pad - kh) / stride + 1,
    /// (W + 2 pad - kw) / stride + 1]`.
    fn conv2d_gemm(x: FloatTensor<Self>, weight: FloatTensor<Self>, bias: FloatTensor<Self>, relu: bool, stride: [usize; 2], padding: [usize; 2]) -> FloatTensor<Self>;

    /// [`Self::conv2d_gemm`] with `residual` (the output's shape) added before the ReLU.
    fn conv2d_gemm_residual(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        residual: FloatTensor<Self>,
        relu: bool,
        stride: [usize; 2],
        padding: [usize; 2],
    ) -> FloatTensor<Self>;
}

/// `conv.forward(x)`, through the dedicated kernel where it applies (flex device, f32 or
/// f64, one group, no dilation, symmetric padding; and the generic kernels not forced
/// by [`crate::kernel::force_generic`]), burn's convolution otherwise.
/// `INDOOR_GEONET_BURN_CONV=1` selects burn's convolution alone, for before/after timing.
pub fn conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    fused(conv, x, None, false).unwrap_or_else(|x| conv.forward(x))
}

/// `relu(conv.forward(x) + residual)` (no residual where `None`) in one pass over the
/// output where the dedicated kernel applies (see [`conv2d`]): the activation and the
/// shortcut of an inference-mode (batch-norm folded) network.
pub fn conv2d_relu(conv: &Conv2d, x: Tensor<4>, residual: Option<Tensor<4>>) -> Tensor<4> {
    let residual = residual.filter(|r| runs_on_cpu_kernels(&[r, &x]));
    fused(conv, x, residual.clone(), true).unwrap_or_else(|x| {
        let y = conv.forward(x);
        burn::tensor::activation::relu(match residual {
            Some(r) => y + r,
            None => y,
        })
    })
}

/// The dedicated kernel's result, or `x` back where it does not apply.
fn fused(conv: &Conv2d, x: Tensor<4>, residual: Option<Tensor<4>>, relu: bool) -> Result<Tensor<4>, Tensor<4>> {
    let weight = conv.weight.val();
    let padding = match conv.padding {
        PaddingConfig2d::Valid => Some([0, 0]),
        PaddingConfig2d::Explicit(top, left, bottom, right) if top == bottom && left == right => Some([top, left]),
        _ => None,
    };
    let plain = conv.groups == 1 && conv.dilation == [1, 1];
    let Some(padding) = padding.filter(|_| plain && !generic_forced() && !burn_conv_selected() && runs_on_cpu_kernels(&[&x, &weight])) else {
        return Err(x);
    };
    let bias = match &conv.bias {
        Some(b) => b.val(),
        None => Tensor::zeros([conv.weight.dims()[0]], (&x.device(), x.dtype())),
    };
    let (x, weight, bias) = (x.into_dispatch(), weight.into_dispatch(), bias.into_dispatch());
    Ok(Tensor::from_dispatch(match residual {
        Some(r) => <Dispatch as Conv2dGemmBackend>::conv2d_gemm_residual(x, weight, bias, r.into_dispatch(), relu, conv.stride, padding),
        None => <Dispatch as Conv2dGemmBackend>::conv2d_gemm(x, weight, bias, relu, conv.stride, padding),
    }))
}

/// Whether `INDOOR_GEONET_BURN_CONV` (not `0`) asks for burn's convolution.
fn burn_conv_selected() -> bool {
    static ENV: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    env_flag(&ENV, "INDOOR_GEONET_BURN_CONV")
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

/// The adjoint of [`im2col_row`]: adds `src` (row `r` of an im2col tile over `pixels`)
/// onto the image `dx` `[C_in, H, W]` at the positions that row was read from.
fn col2im_row_add<T: Real>(src: &[T], g: &Geom, r: usize, pixels: std::ops::Range<usize>, dx: &mut [T]) {
    let (c, ky, kx) = g.row(r);
    let plane = &mut dx[c * g.h * g.w..][..g.h * g.w];
    let xs = Geom::valid(g.w, g.wo, kx, g.stride[1], g.pad[1]);
    let ys = Geom::valid(g.h, g.ho, ky, g.stride[0], g.pad[0]);
    let mut p = pixels.start;
    while p < pixels.end {
        let (oy, ox0) = (p / g.wo, p % g.wo);
        let ox1 = g.wo.min(ox0 + pixels.end - p);
        let seg = &src[p - pixels.start..][..ox1 - ox0];
        p += ox1 - ox0;
        let lo = xs.start.clamp(ox0, ox1);
        let hi = xs.end.clamp(lo, ox1);
        if !ys.contains(&oy) || lo == hi {
            continue;
        }
        let line = &mut plane[(oy * g.stride[0] + ky - g.pad[0]) * g.w..][..g.w];
        let first = lo * g.stride[1] + kx - g.pad[1];
        let seg = &seg[lo - ox0..hi - ox0];
        if g.stride[1] == 1 {
            for (d, &s) in line[first..first + seg.len()].iter_mut().zip(seg) {
                *d = *d + s;
            }
        } else {
            for (d, &s) in line[first..].iter_mut().step_by(g.stride[1]).zip(seg) {
                *d = *d + s;
            }
        }
    }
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

/// `dst [m, n] = (accumulate ? dst : 0) + lhs [m, k] x rhs [k, n]` on the `gemm` crate's
/// kernels, into a raw destination whose row `i` starts at `dst + i * dst_rs`, on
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
const TILE_ELEMENTS: usize = 1 << 18;

/// How a convolution's output pixels are cut into tasks: (image, block of `tile`
/// pixels) pairs whose im2col tile and output tile fit the L2 cache.
#[derive(Clone, Copy)]
struct Tiling {
    tile: usize,
    per_image: usize,
    tasks: usize,
}

impl Tiling {
    /// Fewest output pixels per tile: below this the GEMM's 64-pixel microkernel panels
    /// run part empty, and splitting the GEMM itself across threads serves better.
    const MIN_TILE: usize = 128;

    fn new(g: &Geom) -> Self {
        let n = g.n().max(1);
        let largest = (TILE_ELEMENTS / g.k().max(g.co).max(1)).max(Self::MIN_TILE);
        // Enough tiles to fit the cache, and (images permitting) two tasks per thread so
        // that uneven tiles still balance.
        let for_threads = (2 * rayon::current_num_threads()).div_ceil(g.b.max(1)).min(n / Self::MIN_TILE);
        let wanted = n.div_ceil(largest).max(for_threads).max(1);
        let tile = n.div_ceil(wanted).next_multiple_of(16).min(n);
        let per_image = n.div_ceil(tile);
        Self { tile, per_image, tasks: g.b * per_image }
    }

    /// Task `t`'s image and output pixels.
    fn task(&self, t: usize, n: usize) -> (usize, std::ops::Range<usize>) {
        let p0 = t % self.per_image * self.tile;
        (t / self.per_image, p0..(p0 + self.tile).min(n))
    }
}

/// GEMM threads for a product of `flops` run by `tasks` parallel tasks: all of rayon's
/// (0) when there are too few tasks to occupy them and the product is worth splitting.
fn inner_threads(tasks: usize, flops: usize) -> usize {
    if tasks < rayon::current_num_threads() && flops >= 1 << 21 { 0 } else { 1 }
}

/// One image's im2col tile over `pixels` in `col` (`K x len`), as a view; the image
/// itself for a pointwise convolution.
fn tile_view<'a, T: Real>(image: &'a [T], g: &Geom, pixels: std::ops::Range<usize>, col: &'a mut [T]) -> View<'a, T> {
    if g.pointwise() {
        return View::rows(&image[pixels.start..], g.n());
    }
    let len = pixels.len();
    for (r, row) in col[..g.k() * len].chunks_mut(len).enumerate() {
        im2col_row(image, g, r, pixels.clone(), row);
    }
    View::rows(col, len)
}

thread_local! {
    /// Each thread's im2col scratch, reused across tiles and calls (zeroed only when it
    /// grows), as f64 words so that one buffer serves f32 and f64.
    static SCRATCH: std::cell::RefCell<Vec<f64>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Runs `f` with a scratch slice of `len` elements (contents unspecified). The buffer is
/// taken out of the thread-local while in use, so a nested call (rayon may run another
/// tile on this thread while the GEMM waits) gets a fresh one instead of a borrow error.
fn with_scratch<T: Real, R>(len: usize, f: impl FnOnce(&mut [T]) -> R) -> R {
    let mut buf = SCRATCH.with(|s| std::mem::take(&mut *s.borrow_mut()));
    let words = (len * std::mem::size_of::<T>()).div_ceil(8);
    if buf.len() < words {
        buf.resize(words, 0.0);
    }
    let r = f(&mut bytemuck::cast_slice_mut::<f64, T>(&mut buf[..words])[..len]);
    SCRATCH.with(|s| {
        let mut s = s.borrow_mut();
        if s.capacity() < buf.capacity() {
            *s = buf;
        }
    });
    r
}

fn forward_typed<T: Real>(x: &FlexTensor, weight: &FlexTensor, bias: &FlexTensor, residual: Option<&FlexTensor>, relu: bool, g: &Geom) -> FlexTensor {
    let (xs, ws, bs) = (slice::<T>(x), slice::<T>(weight), slice::<T>(bias));
    assert_eq!(bs.len(), g.co, "conv2d_gemm: bias of {} values for {} output channels", bs.len(), g.co);
    let out = convolve(xs, ws, Some(bs), residual.map(slice::<T>), relu, g);
    new_tensor(out, [g.b, g.co, g.ho, g.wo], x.dtype())
}

/// The convolution of `g` on raw NCHW slices: `relu?(x * w + bias + residual)` (bias 0
/// where `None`), `[B, C_out, H_out, W_out]` row-major.
fn convolve<T: Real>(xs: &[T], ws: &[T], bs: Option<&[T]>, res: Option<&[T]>, relu: bool, g: &Geom) -> Vec<T> {
    let (n, k) = (g.n(), g.k());
    assert!(res.is_none_or(|r| r.len() == g.b * g.co * n), "conv2d_gemm: residual of {:?} values for an output [{}, {}, {}, {}]", res.map(<[T]>::len), g.b, g.co, g.ho, g.wo);
    // Left uninitialised: the tasks below write every element (their pixel ranges cover
    // every image's 0..N) before anything reads it.
    let total = g.b * g.co * n;
    let mut out: Vec<T> = Vec::with_capacity(total);
    let tiling = Tiling::new(g);
    let threads = inner_threads(tiling.tasks, g.co * n * k);
    let dst = SharedMut(out.as_mut_ptr());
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
        // memory is not initialised before them.
        for c in 0..g.co {
            let (dst_row, bias) = (row(c), bs.map_or(T::default(), |b| b[c]));
            match res {
                Some(r) => r[(b * g.co + c) * n + p0..][..len].iter().enumerate().for_each(|(i, &v)| unsafe { dst_row.add(i).write(v + bias) }),
                None => (0..len).for_each(|i| unsafe { dst_row.add(i).write(bias) }),
            }
        }
        let rows = |c: usize| unsafe { std::slice::from_raw_parts_mut(row(c), len) };
        unsafe { matmul_raw(g.co, len, k, row(0), n, true, View::rows(ws, k), rhs, threads) };
        if relu {
            for c in 0..g.co {
                // A select, not a branch: the signs are data (and it vectorises).
                rows(c).iter_mut().for_each(|v| *v = if *v < T::default() { T::default() } else { *v });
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
struct Grads {
    x: Option<FlexTensor>,
    weight: Option<FlexTensor>,
    bias: Option<FlexTensor>,
}

fn backward_typed<T: Real>(x: &FlexTensor, weight: &FlexTensor, dy: &[T], g: &Geom, want: [bool; 3]) -> Grads {
    let (xs, ws) = (slice::<T>(x), slice::<T>(weight));
    let (n, k, dtype) = (g.n(), g.k(), x.dtype());
    let image = |b: usize| &xs[b * g.image_len()..][..g.image_len()];
    let grad_out = |b: usize| &dy[b * g.co * n..][..g.co * n];
    let tiling = Tiling::new(g);

    // dW [C_out, K] = sum over tiles of dY_tile [C_out, len] x col_tile^T [len, K]: the
    // tasks split into one contiguous group per thread, each summing into its own
    // buffer, then the buffers added (a fixed order for a given thread count).
    let dw = want[1].then(|| {
        let groups = rayon::current_num_threads().min(tiling.tasks).max(1);
        let threads = inner_threads(groups, g.co * n * k);
        let dw = (0..groups)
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
            .unwrap_or_else(|| vec![T::default(); g.co * k]);
        new_tensor(dw, [g.co, g.ci, g.kh, g.kw], dtype)
    });

    // dX_b = col2im(W^T [K, C_out] x dY_b [C_out, N]), images in parallel, the tiles of
    // one image in turn (neighbouring tiles add onto shared input rows).
    let dx = want[0].then(|| {
        if let Some((flipped, gt)) = transposed_conv(ws, g) {
            // Stride 1: dX is the "full" correlation of dY with the flipped, transposed
            // kernel, a forward convolution (parallel tiles, no scatter).
            return new_tensor(convolve(dy, &flipped, None, None, false, &gt), [g.b, g.ci, g.h, g.w], dtype);
        }
        let mut dx = vec![T::default(); g.b * g.image_len()];
        let threads = inner_threads(g.b, g.co * n * k);
        let lhs = View::transposed(ws, k);
        dx.par_chunks_mut(g.image_len()).enumerate().for_each_init(Vec::new, |dcol, (b, dx_b)| {
            if g.pointwise() {
                // SAFETY: `dx_b` is this image's own C_in x N gradient.
                unsafe { matmul_raw(k, n, g.co, dx_b.as_mut_ptr(), n, false, lhs, View::rows(grad_out(b), n), threads) };
                return;
            }
            for t in 0..tiling.per_image {
                let (_, pixels) = tiling.task(t, n);
                let len = pixels.len();
                dcol.resize(k * len, T::default());
                // SAFETY: `dcol` is this task's own K x len buffer.
                unsafe { matmul_raw(k, len, g.co, dcol.as_mut_ptr(), len, false, lhs, View::rows(&grad_out(b)[pixels.start..], n), threads) };
                for (r, row) in dcol.chunks(len).enumerate() {
                    col2im_row_add(row, g, r, pixels.clone(), dx_b);
                }
            }
        });
        new_tensor(dx, [g.b, g.ci, g.h, g.w], dtype)
    });

    // db [C_out] = sum over images and pixels of dY.
    let db = want[2].then(|| {
        let db: Vec<T> = (0..g.co).into_par_iter().map(|c| T::from_f64((0..g.b).map(|b| grad_out(b)[c * n..][..n].iter().map(|v| v.to_f64()).sum::<f64>()).sum())).collect();
        new_tensor(db, [g.co], dtype)
    });
    Grads { x: dx, weight: dw, bias: db }
}

/// For a stride-1 convolution `g`: the kernel `W'[c_in, c_out, ky, kx] = W[c_out, c_in,
/// kh - 1 - ky, kw - 1 - kx]` and the geometry of the convolution of the output gradient
/// `[B, C_out, H_out, W_out]` with it (padding `k - 1 - pad`) whose result is the input
/// gradient `[B, C_in, H, W]`; `None` for strided (or over-padded) convolutions.
fn transposed_conv<T: Real>(ws: &[T], g: &Geom) -> Option<(Vec<T>, Geom)> {
    if g.stride != [1, 1] || g.pad[0] >= g.kh || g.pad[1] >= g.kw {
        return None;
    }
    let taps = g.kh * g.kw;
    let mut flipped = vec![T::default(); ws.len()];
    for (i, f) in flipped.iter_mut().enumerate() {
        let (ci, co, t) = (i / (g.co * taps), i / taps % g.co, i % taps);
        *f = ws[(co * g.ci + ci) * taps + (taps - 1 - t)];
    }
    let pad = [g.kh - 1 - g.pad[0], g.kw - 1 - g.pad[1]];
    let gt = Geom { b: g.b, ci: g.co, h: g.ho, w: g.wo, co: g.ci, kh: g.kh, kw: g.kw, stride: [1, 1], pad, ho: g.h, wo: g.w };
    debug_assert_eq!([gt.ho, gt.wo], [g.ho + 2 * pad[0] + 1 - g.kh, g.wo + 2 * pad[1] + 1 - g.kw]);
    Some((flipped, gt))
}

/// The output gradient through the ReLU (zero where the output is not positive).
fn through_relu<T: Real>(dy: &FlexTensor, out: &FlexTensor, g: &Geom) -> FlexTensor {
    let masked = slice::<T>(dy).par_iter().zip(slice::<T>(out)).map(|(&d, &o)| if o > T::default() { d } else { T::default() }).collect();
    new_tensor(masked, [g.b, g.co, g.ho, g.wo], dy.dtype())
}

fn forward(x: &FlexTensor, weight: &FlexTensor, bias: &FlexTensor, residual: Option<&FlexTensor>, relu: bool, stride: [usize; 2], padding: [usize; 2]) -> FlexTensor {
    let g = Geom::new(x, weight, stride, padding);
    let (x, weight, bias, residual) = (x.to_contiguous(), weight.to_contiguous(), bias.to_contiguous(), residual.map(|r| r.clone().to_contiguous()));
    by_dtype!(forward_typed, x.dtype(), &x, &weight, &bias, residual.as_ref(), relu, &g)
}

impl Conv2dGemmBackend for Flex {
    fn conv2d_gemm(x: FlexTensor, weight: FlexTensor, bias: FlexTensor, relu: bool, stride: [usize; 2], padding: [usize; 2]) -> FlexTensor {
        forward(&x, &weight, &bias, None, relu, stride, padding)
    }

    fn conv2d_gemm_residual(x: FlexTensor, weight: FlexTensor, bias: FlexTensor, residual: FlexTensor, relu: bool, stride: [usize; 2], padding: [usize; 2]) -> FlexTensor {
        forward(&x, &weight, &bias, Some(&residual), relu, stride, padding)
    }
}

/// The backward of [`Conv2dGemmBackend::conv2d_gemm`] with `N` parents: input, weight,
/// bias and (N = 4) the residual.
#[derive(Debug)]
struct Conv2dGemmBackward<const N: usize>;

/// What the backward keeps: the input and weight (contiguous, Arc clones of their
/// storage), the output where a ReLU followed (its mask), stride and padding.
type SavedConv = (FlexTensor, FlexTensor, Option<FlexTensor>, [usize; 2], [usize; 2]);

impl<const N: usize> Backward<Flex, N> for Conv2dGemmBackward<N> {
    type State = SavedConv;

    fn backward(self, ops: Ops<Self::State, N>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let dy = grads.consume::<Flex>(&ops.node).to_contiguous();
        let (x, weight, out, stride, padding) = ops.state;
        let g = Geom::new(&x, &weight, stride, padding);
        let dtype = x.dtype();
        let dy = match &out {
            Some(out) => by_dtype!(through_relu, dtype, &dy, out, &g),
            None => dy,
        };
        let parents = ops.parents;
        let want = [parents[0].is_some(), parents[1].is_some(), parents[2].is_some()];
        let result = match dtype {
            burn::backend::DType::F32 => backward_typed::<f32>(&x, &weight, slice(&dy), &g, want),
            burn::backend::DType::F64 => backward_typed::<f64>(&x, &weight, slice(&dy), &g, want),
            other => panic!("the CPU kernels support f32 and f64, got {other:?}"),
        };
        let mut pairs = vec![(parents[0].clone(), result.x), (parents[1].clone(), result.weight), (parents[2].clone(), result.bias)];
        if N == 4 {
            pairs.push((parents[3].clone(), Some(dy)));
        }
        for (node, grad) in pairs {
            if let (Some(node), Some(grad)) = (node, grad) {
                grads.register::<Flex>(node.id, grad);
            }
        }
    }
}

/// Runs the forward under autodiff with `N` parents: `nodes` are the parents' graph
/// nodes, the output kept for the backward where a ReLU follows.
fn tracked<C: CheckpointStrategy, const N: usize>(
    nodes: [NodeGuard; N],
    x: &FloatTensor<Autodiff<Flex, C>>,
    weight: &FloatTensor<Autodiff<Flex, C>>,
    inputs: (FlexTensor, Option<FlexTensor>),
    relu: bool,
    stride: [usize; 2],
    padding: [usize; 2],
) -> FloatTensor<Autodiff<Flex, C>> {
    let (bias, residual) = inputs;
    match Conv2dGemmBackward::<N>.prepare::<C>(nodes).compute_bound().stateful() {
        OpsKind::Tracked(prep) => {
            let x = x.primitive().to_contiguous();
            let weight = weight.primitive().to_contiguous();
            let out = forward(&x, &weight, &bias, residual.as_ref(), relu, stride, padding);
            prep.finish((x, weight, relu.then(|| out.clone()), stride, padding), out)
        }
        OpsKind::UnTracked(prep) => prep.finish(forward(x.primitive(), weight.primitive(), &bias, residual.as_ref(), relu, stride, padding)),
    }
}

impl<C: CheckpointStrategy> Conv2dGemmBackend for Autodiff<Flex, C> {
    fn conv2d_gemm(x: FloatTensor<Self>, weight: FloatTensor<Self>, bias: FloatTensor<Self>, relu: bool, stride: [usize; 2], padding: [usize; 2]) -> FloatTensor<Self> {
        let nodes = [x.node(), weight.node(), bias.node()];
        tracked::<C, 3>(nodes, &x, &weight, (bias.into_primitive(), None), relu, stride, padding)
    }

    fn conv2d_gemm_residual(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        residual: FloatTensor<Self>,
        relu: bool,
        stride: [usize; 2],
        padding: [usize; 2],
    ) -> FloatTensor<Self> {
        let nodes = [x.node(), weight.node(), bias.node(), residual.node()];
        tracked::<C, 4>(nodes, &x, &weight, (bias.into_primitive(), Some(residual.into_primitive())), relu, stride, padding)
    }
}

#[cfg(test)]
mod tests;
