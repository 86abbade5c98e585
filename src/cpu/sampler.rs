//! A dedicated differentiable bilinear sampler for the CPU (flex) backend.
//!
//! Written by hand because burn 0.22's `grid_sample_2d` on an autodiff device goes
//! through a generic gather-based path whose forward is ~40x slower than PyTorch's
//! `grid_sample` (BURN-NOTES), and view synthesis samples every neighbour at every scale
//! twice per step. This op reads pixel coordinates directly (no normalisation, concat
//! and permute), runs one pass over the raw slices with rayon, and has a hand-written
//! backward for both the image and the coordinates. It is a burn backend extension for
//! `Flex` and `Autodiff<Flex>`; other backends (wgpu, CUDA) and dtypes other than f32 /
//! f64 keep the generic path, which it matches to rounding (tested).
//!
//! Semantics: those of `grid_sample_2d` with bilinear interpolation, zero padding and
//! `align_corners = true`, in pixel units: the value at (x, y) blends the four pixels
//! around it, a pixel outside the image reading 0; a non-finite coordinate reads 0 and
//! passes no gradient.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Dispatch, Flex, backend_extension};
use burn::tensor::Tensor;
use rayon::prelude::*;

use crate::cpu::{Real, by_dtype, new_tensor, runs_on_cpu_kernels, slice, wanted_chunks};

/// The sampler as a backend operation.
#[backend_extension(Flex, Autodiff)]
pub trait BilinearSampleBackend: burn::backend::Backend {
    /// Samples `image` `[B, C, H_in, W_in]` at pixel coordinates `pix` `[B, 2, H_out,
    /// W_out]` (channel 0 = x = column, 1 = y = row); output `[B, C, H_out, W_out]`.
    fn bilinear_sample_pixels(image: FloatTensor<Self>, pix: FloatTensor<Self>) -> FloatTensor<Self>;
}

/// Whether [`sample`] can run `image` and `pix`: both on the flex backend (with or
/// without autodiff), f32 or f64.
pub fn supported(image: &Tensor<4>, pix: &Tensor<4>) -> bool {
    runs_on_cpu_kernels(&[image, pix])
}

/// The dedicated sampler's result where it runs these tensors ([`supported`], and the
/// generic kernels not forced), `None` where the caller keeps burn's operations.
pub fn try_sample(image: &Tensor<4>, pix: &Tensor<4>) -> Option<Tensor<4>> {
    (!super::generic_forced() && supported(image, pix)).then(|| sample(image.clone(), pix.clone()))
}

/// Runs the dedicated sampler; call only where [`supported`] holds.
pub fn sample(image: Tensor<4>, pix: Tensor<4>) -> Tensor<4> {
    Tensor::from_dispatch(<Dispatch as BilinearSampleBackend>::bilinear_sample_pixels(image.into_dispatch(), pix.into_dispatch()))
}

/// The four taps of one sample, ordered (x0, y0), (x1, y0), (x0, y1), (x1, y1): flat
/// indices into an `h x w` plane, clamped into it, and `inside` (1 where the tap lies
/// in the image, else 0, so that a clamped tap reads and receives nothing); the
/// bilinear weights (already times `inside`); and the fractional parts.
///
/// Branch-free on purpose: samples fall in and out of the image and the mask in no
/// predictable order, and the branchy version spent most of its time mispredicting.
#[derive(Clone, Copy)]
struct Taps {
    idx: [usize; 4],
    inside: [f64; 4],
    w: [f64; 4],
    fx: f64,
    fy: f64,
}

/// `floor(v)` for a finite `v` well inside the isize range (here: within two pixels of
/// the image): truncation and a correction, because the baseline x86-64 target has no
/// rounding instruction and `f64::floor` is a libm call there (3% of the loss layer).
#[inline(always)]
fn floor_in_range(v: f64) -> isize {
    let t = v as isize;
    t - ((t as f64) > v) as isize
}

// Always inlined: returned through memory, its struct cost a store-forwarding stall per sample.
#[inline(always)]
fn taps(x: f64, y: f64, h: usize, w: usize) -> Taps {
    // Outside (-1, W) x (-1, H) no tap is inside; this also catches NaN and infinities,
    // which move to (-2, -2): a finite place whose four taps all lie outside.
    let any_inside = x > -1.0 && x < w as f64 && y > -1.0 && y < h as f64;
    let (x, y) = if any_inside { (x, y) } else { (-2.0, -2.0) };
    let (x0, y0) = (floor_in_range(x), floor_in_range(y));
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let (w_i, h_i) = (w as isize, h as isize);
    let within = |v: isize, n: isize| (v >= 0 && v < n) as u8 as f64;
    let (mx0, mx1, my0, my1) = (within(x0, w_i), within(x0 + 1, w_i), within(y0, h_i), within(y0 + 1, h_i));
    let clamp = |v: isize, n: isize| v.clamp(0, n - 1) as usize;
    let (cx0, cx1, cy0, cy1) = (clamp(x0, w_i), clamp(x0 + 1, w_i), clamp(y0, h_i), clamp(y0 + 1, h_i));
    let inside = [mx0 * my0, mx1 * my0, mx0 * my1, mx1 * my1];
    let w_full = [(1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy];
    Taps {
        idx: [cy0 * w + cx0, cy0 * w + cx1, cy1 * w + cx0, cy1 * w + cx1],
        inside,
        w: [w_full[0] * inside[0], w_full[1] * inside[1], w_full[2] * inside[2], w_full[3] * inside[3]],
        fx,
        fy,
    }
}

struct Dims {
    b: usize,
    c: usize,
    h_in: usize,
    w_in: usize,
    h_out: usize,
    w_out: usize,
}

fn dims(image: &FlexTensor, pix: &FlexTensor) -> Dims {
    let s = image.layout().shape();
    let p = pix.layout().shape();
    assert!(
        s.num_dims() == 4 && p.num_dims() == 4 && p[0] == s[0] && p[1] == 2,
        "bilinear_sample_pixels: image [B, C, H, W] and pix [B, 2, H, W], got {s:?} and {p:?}"
    );
    Dims { b: s[0], c: s[1], h_in: s[2], w_in: s[3], h_out: p[2], w_out: p[3] }
}

/// The channel planes of batch item `b`: `c` planes of `plane` values each, contiguous.
fn item<T>(s: &[T], b: usize, per_item: usize) -> &[T] {
    &s[b * per_item..(b + 1) * per_item]
}

/// The forward pass, one batch item at a time: each sample's taps are found once and
/// read from every channel plane.
fn forward_typed<T: Real>(image: &FlexTensor, pix: &FlexTensor) -> FlexTensor {
    let d = dims(image, pix);
    let (img, pix_s) = (slice::<T>(image), slice::<T>(pix));
    let (plane_in, plane_out) = (d.h_in * d.w_in, d.h_out * d.w_out);
    let mut out = vec![T::default(); d.b * d.c * plane_out];
    out.par_chunks_mut(d.c * plane_out).enumerate().for_each(|(b, dst)| {
        let (src, pix) = (item(img, b, d.c * plane_in), item(pix_s, b, 2 * plane_out));
        // As in the backward: the usual channel counts as constants, their loop unrolled.
        match d.c {
            3 => forward_item(src, pix, dst, 3, &d),
            1 => forward_item(src, pix, dst, 1, &d),
            c => forward_item(src, pix, dst, c, &d),
        }
    });
    new_tensor(out, [d.b, d.c, d.h_out, d.w_out], image.dtype())
}

/// Both gradients in one pass over the samples, one batch item at a time (an item's
/// image gradient is written only by its own samples: no races), each sample's taps
/// found once:
/// - d(out)/d(image) (`grad_image`, when asked): each output gradient spread onto the
///   four taps;
/// - d(out)/d(pix) (`grad_pix`, when asked): the interpolant's slope along x and y at
///   each sample, summed over channels against the output gradient.
fn backward_typed<T: Real>(
    image: &FlexTensor,
    pix: &FlexTensor,
    grad: &FlexTensor,
    want_image: bool,
    want_pix: bool,
) -> (Option<FlexTensor>, Option<FlexTensor>) {
    let d = dims(image, pix);
    let (img, pix_s, g) = (slice::<T>(image), slice::<T>(pix), slice::<T>(grad));
    let (plane_in, plane_out) = (d.h_in * d.w_in, d.h_out * d.w_out);
    let (mut gi, mut gp) = (Vec::<T>::new(), Vec::<T>::new());
    let gi_chunks = wanted_chunks(&mut gi, want_image, d.b, d.c * plane_in);
    let gp_chunks = wanted_chunks(&mut gp, want_pix, d.b, 2 * plane_out);
    gi_chunks.into_par_iter().zip(gp_chunks).enumerate().for_each(|(b, (dst_img, dst_pix))| {
        let item = Item {
            src: item(img, b, d.c * plane_in),
            grad: item(g, b, d.c * plane_out),
            pix: item(pix_s, b, 2 * plane_out),
            dst_img,
            dst_pix,
        };
        // The image's 3 channels and a depth map's 1 as constants: their channel loop
        // unrolled keeps a sample's sums in registers (the loop over a run-time count
        // spilled them, a store and reload per channel).
        match d.c {
            3 => backward_item(item, 3, &d),
            1 => backward_item(item, 1, &d),
            c => backward_item(item, c, &d),
        }
    });
    let gi = want_image.then(|| new_tensor(gi, [d.b, d.c, d.h_in, d.w_in], image.dtype()));
    let gp = want_pix.then(|| new_tensor(gp, [d.b, 2, d.h_out, d.w_out], pix.dtype()));
    (gi, gp)
}

/// One batch item of [`forward_typed`]: its `channels` (= `d.c`) image planes `src`
/// sampled at its coordinates `pix` into `dst`, sample by sample. Always inlined so that
/// a constant `channels` unrolls the channel loop (the same operations in the same order
/// for any count).
#[inline(always)]
fn forward_item<T: Real>(src: &[T], pix: &[T], dst: &mut [T], channels: usize, d: &Dims) {
    let (plane_in, plane_out) = (d.h_in * d.w_in, d.h_out * d.w_out);
    let (xs, ys) = pix.split_at(plane_out);
    for p in 0..plane_out {
        let t = taps(xs[p].to_f64(), ys[p].to_f64(), d.h_in, d.w_in);
        for c in 0..channels {
            let plane = &src[c * plane_in..(c + 1) * plane_in];
            let acc: f64 = (0..4).map(|k| t.w[k] * plane[t.idx[k]].to_f64()).sum();
            dst[c * plane_out + p] = T::from_f64(acc);
        }
    }
}

/// One batch item's share of [`backward_typed`]: its image planes, output gradient and
/// sample coordinates, and the gradients it writes.
struct Item<'a, T> {
    src: &'a [T],
    grad: &'a [T],
    pix: &'a [T],
    dst_img: Option<&'a mut [T]>,
    /// Where the coordinate gradient goes; `None` where it is not asked for.
    dst_pix: Option<&'a mut [T]>,
}

/// Both gradients of one batch item of `channels` (= `d.c`) planes, sample by sample in
/// order. Always inlined so that a constant `channels` unrolls the channel loop (the
/// operations and their order are the same for any count).
#[inline(always)]
fn backward_item<T: Real>(item: Item<'_, T>, channels: usize, d: &Dims) {
    let Item { src, grad, pix, mut dst_img, mut dst_pix } = item;
    let want_pix = dst_pix.is_some();
    let (plane_in, plane_out) = (d.h_in * d.w_in, d.h_out * d.w_out);
    let (xs, ys) = pix.split_at(plane_out);
    for p in 0..plane_out {
        let t = taps(xs[p].to_f64(), ys[p].to_f64(), d.h_in, d.w_in);
        let (mut sx, mut sy) = (0.0, 0.0);
        for c in 0..channels {
            let gv = grad[c * plane_out + p].to_f64();
            if gv == 0.0 {
                continue;
            }
            if let Some(dst_img) = dst_img.as_deref_mut() {
                let plane = &mut dst_img[c * plane_in..(c + 1) * plane_in];
                for k in 0..4 {
                    let i = t.idx[k];
                    plane[i] = T::from_f64(plane[i].to_f64() + gv * t.w[k]);
                }
            }
            if want_pix {
                let plane = &src[c * plane_in..(c + 1) * plane_in];
                let v: [f64; 4] = std::array::from_fn(|k| plane[t.idx[k]].to_f64() * t.inside[k]);
                sx += gv * ((1.0 - t.fy) * (v[1] - v[0]) + t.fy * (v[3] - v[2]));
                sy += gv * ((1.0 - t.fx) * (v[2] - v[0]) + t.fx * (v[3] - v[1]));
            }
        }
        if let Some(dst_pix) = dst_pix.as_deref_mut() {
            dst_pix[p] = T::from_f64(sx);
            dst_pix[plane_out + p] = T::from_f64(sy);
        }
    }
}

fn forward(image: FlexTensor, pix: FlexTensor) -> FlexTensor {
    let (image, pix) = (image.to_contiguous(), pix.to_contiguous());
    by_dtype!(forward_typed, image.dtype(), &image, &pix)
}

impl BilinearSampleBackend for Flex {
    fn bilinear_sample_pixels(image: FlexTensor, pix: FlexTensor) -> FlexTensor {
        forward(image, pix)
    }
}

#[derive(Debug)]
struct BilinearSampleBackward;

impl Backward<Flex, 2> for BilinearSampleBackward {
    /// The forward's inputs, contiguous (Arc clones of their storage).
    type State = (FlexTensor, FlexTensor);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [node_image, node_pix] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node).to_contiguous();
        let (image, pix) = ops.state;
        let dtype = image.dtype();
        let (gi, gp) = by_dtype!(backward_typed, dtype, &image, &pix, &grad, node_image.is_some(), node_pix.is_some());
        if let (Some(node), Some(gi)) = (node_image, gi) {
            grads.register::<Flex>(node.id, gi);
        }
        if let (Some(node), Some(gp)) = (node_pix, gp) {
            grads.register::<Flex>(node.id, gp);
        }
    }
}

impl<C: CheckpointStrategy> BilinearSampleBackend for Autodiff<Flex, C> {
    fn bilinear_sample_pixels(image: FloatTensor<Self>, pix: FloatTensor<Self>) -> FloatTensor<Self> {
        match BilinearSampleBackward.prepare::<C>([image.node(), pix.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let image = image.primitive().to_contiguous();
                let pix = pix.primitive().to_contiguous();
                let out = forward(image.clone(), pix.clone());
                prep.finish((image, pix), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(forward(image.into_primitive(), pix.into_primitive())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{cpu, max_abs_diff, tensor, to_vec};
    use burn::tensor::DType::F64;
    use burn::tensor::Distribution;

    use crate::geometry::bilinear_sample_generic as reference;

    /// Coordinates inside, on the border, outside, far outside and non-finite.
    fn coordinates(b: usize, ho: usize, wo: usize, h: usize, w: usize, dev: &burn::tensor::Device) -> Tensor<4> {
        let n = ho * wo;
        let mut v = Vec::with_capacity(b * 2 * n);
        for bi in 0..b {
            for axis in 0..2 {
                let size = if axis == 0 { w } else { h } as f64;
                for p in 0..n {
                    let u = ((p * 7919 + bi * 104729 + axis * 31) % 1000) as f64 / 1000.0;
                    v.push(match p % 23 {
                        0 => -0.5,
                        1 => size - 1.0,
                        2 => size - 0.5,
                        3 => 1e9,
                        _ => u * (size + 2.0) - 1.5,
                    });
                }
            }
        }
        tensor(&v, [b, 2, ho, wo], dev)
    }

    #[test]
    fn floor_in_range_is_floor() {
        for v in [-0.999, -0.5, -0.0, 0.0, 0.25, 1.0, 1.5, 2.999999, 3.0, 255.75, -1e-300, 1e-300] {
            assert_eq!(floor_in_range(v), v.floor() as isize, "{v}");
        }
    }

    #[test]
    fn forward_matches_grid_sample() {
        let dev = cpu();
        // 3 channels (an image), 1 (a depth map), 4 (a count the loop does not unroll).
        for channels in [3, 1, 4] {
            let image = Tensor::<4>::random([2, channels, 9, 13], Distribution::Uniform(-1.0, 1.0), &dev).cast(burn::tensor::DType::F64);
            let pix = coordinates(2, 7, 11, 9, 13, &dev);
            assert!(supported(&image, &pix));
            let (ours, theirs) = (to_vec(sample(image.clone(), pix.clone())), to_vec(reference(image, pix)));
            let max = max_abs_diff(&ours, &theirs);
            assert!(max < 1e-12, "{channels} channels: max difference {max}");
        }
    }

    #[test]
    fn non_finite_coordinates_read_zero() {
        let dev = cpu();
        let image = tensor(&[1.0; 12], [1, 1, 3, 4], &dev);
        let pix = tensor(&[f64::NAN, f64::INFINITY, 1.5, -f64::INFINITY, 1.0, f64::NAN], [1, 2, 1, 3], &dev);
        assert_eq!(to_vec(sample(image, pix)), [0.0, 0.0, 0.0]);
    }

    /// Both gradients against grid_sample's, with 3 channels (an image), 1 (a depth map)
    /// and 4 (a count the backward does not unroll).
    #[test]
    fn gradients_match_grid_sample_on_autodiff() {
        for channels in [3, 1, 4] {
            gradients_match_grid_sample_with(channels);
        }
    }

    fn gradients_match_grid_sample_with(channels: usize) {
        let dev = cpu().autodiff();
        let host = cpu();
        let img0 = Tensor::<4>::random([2, channels, 9, 13], Distribution::Uniform(-1.0, 1.0), &host).cast(burn::tensor::DType::F64);
        let pix0 = coordinates(2, 7, 11, 9, 13, &host);
        let weights = Tensor::<4>::random([2, channels, 7, 11], Distribution::Uniform(-1.0, 1.0), &host).cast(burn::tensor::DType::F64);
        let run = |fast: bool| {
            let img = Tensor::<4>::from_data(img0.to_data(), (&dev, F64)).require_grad();
            let pix = Tensor::<4>::from_data(pix0.to_data(), (&dev, F64)).require_grad();
            let w = Tensor::<4>::from_data(weights.to_data(), (&dev, F64));
            let out = if fast { sample(img.clone(), pix.clone()) } else { reference(img.clone(), pix.clone()) };
            let grads = (out * w).sum().backward();
            (to_vec(img.grad(&grads).unwrap()), to_vec(pix.grad(&grads).unwrap()))
        };
        let (gi, gp) = run(true);
        let (ri, rp) = run(false);
        let diff = max_abs_diff;
        assert!(diff(&gi, &ri) < 1e-12, "{channels} channels: image gradient differs by {}", diff(&gi, &ri));
        // grid_sample's coordinate gradient is taken through the normalisation; at the
        // far-outside and exactly-on-the-last-pixel samples both give 0 or agree.
        assert!(diff(&gp, &rp) < 1e-9, "{channels} channels: coordinate gradient differs by {}", diff(&gp, &rp));
        assert!(gp.iter().any(|v| v.abs() > 1e-3));
    }

    #[test]
    fn one_gradient_alone_equals_it_computed_beside_the_other() {
        // The backward pass computes the image and coordinate gradients in one loop;
        // asking for only one of them must not change it.
        let dev = cpu().autodiff();
        let host = cpu();
        let img0 = Tensor::<4>::random([3, 2, 8, 10], Distribution::Uniform(-1.0, 1.0), &host).cast(burn::tensor::DType::F64);
        let pix0 = coordinates(3, 6, 9, 8, 10, &host);
        let run = |img_grad: bool, pix_grad: bool| {
            let mut img = Tensor::<4>::from_data(img0.to_data(), (&dev, F64));
            let mut pix = Tensor::<4>::from_data(pix0.to_data(), (&dev, F64));
            if img_grad {
                img = img.require_grad();
            }
            if pix_grad {
                pix = pix.require_grad();
            }
            let grads = sample(img.clone(), pix.clone()).powi_scalar(2).sum().backward();
            (img.grad(&grads).map(to_vec), pix.grad(&grads).map(to_vec))
        };
        let (both_img, both_pix) = run(true, true);
        let (only_img, none_pix) = run(true, false);
        let (none_img, only_pix) = run(false, true);
        assert!(none_pix.is_none() && none_img.is_none());
        assert_eq!(only_img, both_img);
        assert_eq!(only_pix, both_pix);
        assert!(both_pix.unwrap().iter().any(|v| v.abs() > 1e-3));
    }

    #[test]
    fn coordinate_gradient_matches_finite_differences() {
        let dev = cpu().autodiff();
        let host = cpu();
        let img = Tensor::<4>::random([1, 2, 5, 6], Distribution::Uniform(-1.0, 1.0), &host).cast(burn::tensor::DType::F64);
        let base = [1.3, 4.6, -0.4, 2.2, 0.7, 3.9, 3.5, -0.6];
        let f = |p: &[f64]| to_vec(sample(img.clone(), tensor(p, [1, 2, 2, 2], &host)).sum()).remove(0);
        let pix = tensor(&base, [1, 2, 2, 2], &dev).require_grad();
        let imgd = Tensor::<4>::from_data(img.to_data(), (&dev, F64));
        let g = to_vec(sample(imgd, pix.clone()).sum().backward().pipe(|grads| pix.grad(&grads).unwrap()));
        for k in 0..base.len() {
            let (mut hi, mut lo) = (base, base);
            hi[k] += 1e-6;
            lo[k] -= 1e-6;
            let fd = (f(&hi) - f(&lo)) / 2e-6;
            assert!((fd - g[k]).abs() < 1e-6, "coordinate {k}: analytic {} vs numeric {fd}", g[k]);
        }
    }

    trait Pipe: Sized {
        fn pipe<R>(self, f: impl FnOnce(Self) -> R) -> R {
            f(self)
        }
    }
    impl<T> Pipe for T {}

    #[test]
    fn f32_matches_the_generic_path_at_training_size() {
        let dev = cpu().autodiff();
        // Fixed values; the coordinates keep at least 0.01 px from integers, where the
        // bilinear weights' derivative jumps and the two f32 paths may floor differently.
        let img_values: Vec<f64> = (0..4 * 3 * 36 * 64).map(|i| ((i * 7919) % 2001) as f64 / 1000.0 - 1.0).collect();
        let img = tensor(&img_values, [4, 3, 36, 64], &dev).cast(burn::tensor::DType::F32).require_grad();
        let coords: Vec<f64> =
            (0..4 * 2 * 36 * 64).map(|i| ((i * 104_729) % 69) as f64 - 3.0 + 0.01 + 0.98 * ((i * 7907) % 1000) as f64 / 1000.0).collect();
        let base = tensor(&coords, [4, 2, 36, 64], &dev).cast(burn::tensor::DType::F32);
        let run = |fast: bool| {
            let pix = base.clone().detach().require_grad();
            let out = if fast { sample(img.clone(), pix.clone()) } else { reference(img.clone(), pix.clone()) };
            let grads = out.clone().powi_scalar(2).sum().backward();
            (to_vec(out), to_vec(img.grad(&grads).unwrap()), to_vec(pix.grad(&grads).unwrap()))
        };
        let (a, b) = (run(true), run(false));
        let diff = max_abs_diff;
        assert!(
            diff(&a.0, &b.0) < 1e-5 && diff(&a.1, &b.1) < 1e-4 && diff(&a.2, &b.2) < 1e-3,
            "{} {} {}",
            diff(&a.0, &b.0),
            diff(&a.1, &b.1),
            diff(&a.2, &b.2)
        );
    }
}
