//! The photometric error (SSIM and L1, averaged over colour channels) as one dedicated
//! CPU op with a hand-written backward.
//!
//! Composed from tensor ops, one comparison is five 3x3 mean filters and about thirty
//! element-wise ops, each a pass over memory, an allocation and an autodiff node, both
//! ways; the loss layer makes eight comparisons per step (forward and backward warps at
//! four scales) on 16-image batches. Here each image plane is read once forward and once
//! backward, with f64 working rows. A burn backend extension for `Flex` and
//! `Autodiff<Flex>`, f32 / f64; other backends keep the composed path, which it matches
//! to rounding (tested, including the gradient).
//!
//! # The backward, derived
//! Per pixel q and channel, with the five window means `mx, my, exx = m(x^2), eyy =
//! m(y^2), exy = m(xy)`: `S = A1 A2 / (B1 B2)`, `A1 = 2 mx my + C1`, `A2 = 2 (exy - mx
//! my) + C2`, `B1 = mx^2 + my^2 + C1`, `B2 = exx - mx^2 + eyy - my^2 + C2`. With `D = B1
//! B2` and `gS` the gradient reaching S:
//! - `g_mx = gS (2 my (A2 - A1) / D + 2 mx S (1/B2 - 1/B1))`, `g_my` the same with x, y
//!   swapped;
//! - `g_exy = gS 2 A1 / D`; `g_exx = g_eyy = -gS S / B2`.
//!
//! A window mean's adjoint is the box sum of `g / count` (the window is symmetric), so
//! with `G_* = boxsum(g_* / count)`: `dx = G_mx + 2 x G_exx + y G_exy`, `dy = G_my + 2
//! y G_eyy + x G_exy`, plus the L1 term's `+-(1 - ssim_weight) g / C sign(x - y)`. The
//! clamp of `(1 - S) / 2` to [0, 1] passes the gradient where the value lies inside,
//! bounds included (burn's `clamp`), `|.|` passes `sign` (0 at 0), as burn's ops do.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Dispatch, Flex, backend_extension};
use burn::tensor::Tensor;
use rayon::prelude::*;

use super::mean_filter::{box_sum, inside};

/// SSIM constant C1 = 0.01^2 (for images in a range of about 1; GeoNet's value, which it
/// applies to [-1, 1] images), used by [`crate::loss::ssim`] and this kernel alike.
pub const SSIM_C1: f64 = 0.01 * 0.01;
/// SSIM constant C2 = 0.03^2 (GeoNet).
pub const SSIM_C2: f64 = 0.03 * 0.03;
use crate::cpu::{Real, by_dtype, new_tensor, runs_on_cpu_kernels, slice, wanted_chunks};

/// The photometric error as a backend operation.
#[backend_extension(Flex, Autodiff)]
pub trait PhotometricErrorBackend: burn::backend::Backend {
    /// `ssim_weight * clamp((1 - SSIM) / 2, 0, 1) + (1 - ssim_weight) * |target -
    /// synthesised|`, averaged over channels, of `[B, C, H, W]` images; output `[B, 1, H,
    /// W]`.
    fn photometric_error_planes(target: FloatTensor<Self>, synthesised: FloatTensor<Self>, ssim_weight: f64) -> FloatTensor<Self>;
}

/// Whether [`photometric_error_fused`] can run these images: both on the flex backend
/// (with or without autodiff), f32 or f64.
pub fn supported(target: &Tensor<4>, synthesised: &Tensor<4>) -> bool {
    runs_on_cpu_kernels(&[target, synthesised])
}

/// The fused op's result where it runs these images ([`supported`], the generic kernels
/// not forced, `INDOOR_GEONET_UNFUSED_PHOTOMETRIC` unset), `None` where the caller
/// composes it from tensor operations.
pub fn try_photometric_error(target: &Tensor<4>, synthesised: &Tensor<4>, ssim_weight: f64) -> Option<Tensor<4>> {
    let runs = !super::generic_forced() && !crate::switches::Switch::UnfusedPhotometric.is_set() && supported(target, synthesised);
    runs.then(|| photometric_error_fused(target.clone(), synthesised.clone(), ssim_weight))
}

/// Runs the dedicated op; call only where [`supported`] holds. Same contract as
/// [`crate::loss::photometric_error`].
pub fn photometric_error_fused(target: Tensor<4>, synthesised: Tensor<4>, ssim_weight: f64) -> Tensor<4> {
    Tensor::from_dispatch(<Dispatch as PhotometricErrorBackend>::photometric_error_planes(
        target.into_dispatch(),
        synthesised.into_dispatch(),
        ssim_weight,
    ))
}

/// Image sizes: batch, channels, rows, columns.
#[derive(Clone, Copy)]
struct Dims {
    b: usize,
    c: usize,
    h: usize,
    w: usize,
}

impl Dims {
    fn of(target: &FlexTensor, synthesised: &FlexTensor) -> Self {
        let (s, t) = (target.layout().shape(), synthesised.layout().shape());
        assert!(s.num_dims() == 4 && s == t, "photometric_error_planes: two [B, C, H, W] images of one shape, got {s:?} and {t:?}");
        Self { b: s[0], c: s[1], h: s[2], w: s[3] }
    }

    fn plane(&self) -> usize {
        self.h * self.w
    }
}

/// One thread's working planes (f64, one image plane each), reused across channels.
struct Scratch {
    /// The five quantities per pixel before filtering (forward: x, y, x^2, y^2, xy;
    /// backward: the gradients g_mx, g_my, g_exx, g_exy over the count).
    maps: [Vec<f64>; 5],
    /// Their box sums (forward: divided by the count, i.e. the window means).
    sums: [Vec<f64>; 5],
    tmp: Vec<f64>,
}

impl Scratch {
    fn new(plane: usize) -> Self {
        let v = || vec![0.0; plane];
        Self { maps: std::array::from_fn(|_| v()), sums: std::array::from_fn(|_| v()), tmp: v() }
    }

    /// The five window means of one channel plane of `x` and `y` into `self.sums`.
    fn window_means<T: Real>(&mut self, x: &[T], y: &[T], d: Dims) {
        for (p, (a, b)) in x.iter().zip(y).enumerate() {
            let (a, b) = (a.to_f64(), b.to_f64());
            self.maps[0][p] = a;
            self.maps[1][p] = b;
            self.maps[2][p] = a * a;
            self.maps[3][p] = b * b;
            self.maps[4][p] = a * b;
        }
        for k in 0..5 {
            box_sum(&self.maps[k], d.h, d.w, &mut self.tmp, &mut self.sums[k]);
        }
        for i in 0..d.h {
            let ri = inside(i, d.h);
            for j in 0..d.w {
                let inv = 1.0 / (ri * inside(j, d.w));
                for k in 0..5 {
                    self.sums[k][i * d.w + j] *= inv;
                }
            }
        }
    }

    /// SSIM's parts at pixel `p` from the window means in `self.sums`.
    fn ssim_at(&self, p: usize) -> SsimParts {
        let [mx, my, exx, eyy, exy] = std::array::from_fn(|k| self.sums[k][p]);
        let a1 = 2.0 * mx * my + SSIM_C1;
        let a2 = 2.0 * (exy - mx * my) + SSIM_C2;
        let b1 = mx * mx + my * my + SSIM_C1;
        let b2 = (exx - mx * mx) + (eyy - my * my) + SSIM_C2;
        SsimParts { mx, my, a1, a2, b1, b2, s: (a1 * a2) / (b1 * b2) }
    }
}

/// SSIM at one pixel and the factors it is made of (see the module doc).
struct SsimParts {
    mx: f64,
    my: f64,
    a1: f64,
    a2: f64,
    b1: f64,
    b2: f64,
    s: f64,
}

/// `clamp((1 - S) / 2, 0, 1)` and whether the clamp passes the gradient.
#[inline]
fn dssim(s: f64) -> (f64, bool) {
    let v = (1.0 - s) * 0.5;
    (v.clamp(0.0, 1.0), (0.0..=1.0).contains(&v))
}

/// `sign(v)`, 0 at 0 (burn's `sign`, the gradient of `abs`).
#[inline]
fn sign(v: f64) -> f64 {
    if v > 0.0 {
        1.0
    } else if v < 0.0 {
        -1.0
    } else {
        0.0
    }
}

fn forward_typed<T: Real>(target: &FlexTensor, synthesised: &FlexTensor, ssim_weight: f64) -> FlexTensor {
    let d = Dims::of(target, synthesised);
    let plane = d.plane();
    let (xs, ys) = (slice::<T>(target), slice::<T>(synthesised));
    let mut out = vec![T::default(); d.b * plane];
    let per_channel = 1.0 / d.c as f64;
    if plane > 0 {
        out.par_chunks_mut(plane).enumerate().for_each(|(b, dst)| {
            let mut acc = vec![0.0; plane];
            let mut scratch = Scratch::new(plane);
            for c in 0..d.c {
                let range = (b * d.c + c) * plane..(b * d.c + c + 1) * plane;
                let (x, y) = (&xs[range.clone()], &ys[range]);
                scratch.window_means(x, y, d);
                for p in 0..plane {
                    let (v, _) = dssim(scratch.ssim_at(p).s);
                    acc[p] += ssim_weight * v + (1.0 - ssim_weight) * (x[p].to_f64() - y[p].to_f64()).abs();
                }
            }
            dst.iter_mut().zip(&acc).for_each(|(o, a)| *o = T::from_f64(a * per_channel));
        });
    }
    new_tensor(out, [d.b, 1, d.h, d.w], target.dtype())
}

/// The gradients for `target` and `synthesised` (each when asked) from the output
/// gradient `grad` `[B, 1, H, W]`.
fn backward_typed<T: Real>(
    target: &FlexTensor,
    synthesised: &FlexTensor,
    grad: &FlexTensor,
    ssim_weight: f64,
    want: [bool; 2],
) -> [Option<FlexTensor>; 2] {
    let d = Dims::of(target, synthesised);
    let plane = d.plane();
    let (xs, ys, gs) = (slice::<T>(target), slice::<T>(synthesised), slice::<T>(grad));
    let item = d.c * plane;
    let (mut dxs, mut dys) = (Vec::<T>::new(), Vec::<T>::new());
    let (dx_chunks, dy_chunks) = (wanted_chunks(&mut dxs, want[0], d.b, item), wanted_chunks(&mut dys, want[1], d.b, item));
    let per_channel = 1.0 / d.c as f64;
    if plane > 0 {
        dx_chunks.into_par_iter().zip(dy_chunks).enumerate().for_each(|(b, (mut dx_item, mut dy_item))| {
            let mut s = Scratch::new(plane);
            let g = &gs[b * plane..(b + 1) * plane];
            for c in 0..d.c {
                let range = (b * d.c + c) * plane..(b * d.c + c + 1) * plane;
                let (x, y) = (&xs[range.clone()], &ys[range]);
                s.window_means(x, y, d);
                // Gradients reaching the five means, over the window counts (g_eyy =
                // g_exx, so four maps).
                for i in 0..d.h {
                    let ri = inside(i, d.h);
                    for j in 0..d.w {
                        let p = i * d.w + j;
                        let q = s.ssim_at(p);
                        let (_, passes) = dssim(q.s);
                        let g_s = if passes { -0.5 * ssim_weight * per_channel * g[p].to_f64() } else { 0.0 };
                        let g_s = g_s / (ri * inside(j, d.w));
                        let den = q.b1 * q.b2;
                        let (cross, spread) = (2.0 * (q.a2 - q.a1) / den, 2.0 * q.s * (1.0 / q.b2 - 1.0 / q.b1));
                        s.maps[0][p] = g_s * (q.my * cross + q.mx * spread);
                        s.maps[1][p] = g_s * (q.mx * cross + q.my * spread);
                        s.maps[2][p] = -g_s * q.s / q.b2;
                        s.maps[3][p] = g_s * 2.0 * q.a1 / den;
                    }
                }
                for k in 0..4 {
                    box_sum(&s.maps[k], d.h, d.w, &mut s.tmp, &mut s.sums[k]);
                }
                let mut dx = dx_item.as_deref_mut().map(|v| &mut v[c * plane..(c + 1) * plane]);
                let mut dy = dy_item.as_deref_mut().map(|v| &mut v[c * plane..(c + 1) * plane]);
                for p in 0..plane {
                    let (a, bv) = (x[p].to_f64(), y[p].to_f64());
                    let l1 = (1.0 - ssim_weight) * per_channel * g[p].to_f64() * sign(a - bv);
                    let (g_mx, g_my, g_sq, g_xy) = (s.sums[0][p], s.sums[1][p], s.sums[2][p], s.sums[3][p]);
                    if let Some(dx) = dx.as_deref_mut() {
                        dx[p] = T::from_f64(g_mx + 2.0 * a * g_sq + bv * g_xy + l1);
                    }
                    if let Some(dy) = dy.as_deref_mut() {
                        dy[p] = T::from_f64(g_my + 2.0 * bv * g_sq + a * g_xy - l1);
                    }
                }
            }
        });
    }
    let shape = [d.b, d.c, d.h, d.w];
    let [want_x, want_y] = want;
    [want_x.then(|| new_tensor(dxs, shape, target.dtype())), want_y.then(|| new_tensor(dys, shape, synthesised.dtype()))]
}

fn forward(target: FlexTensor, synthesised: FlexTensor, ssim_weight: f64) -> FlexTensor {
    let (target, synthesised) = (target.to_contiguous(), synthesised.to_contiguous());
    by_dtype!(forward_typed, target.dtype(), &target, &synthesised, ssim_weight)
}

impl PhotometricErrorBackend for Flex {
    fn photometric_error_planes(target: FlexTensor, synthesised: FlexTensor, ssim_weight: f64) -> FlexTensor {
        forward(target, synthesised, ssim_weight)
    }
}

#[derive(Debug)]
struct PhotometricErrorBackward;

impl Backward<Flex, 2> for PhotometricErrorBackward {
    /// The forward's inputs (contiguous, Arc clones of their storage) and `ssim_weight`.
    type State = (FlexTensor, FlexTensor, f64);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [node_target, node_synth] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node).to_contiguous();
        let (target, synthesised, ssim_weight) = ops.state;
        let want = [node_target.is_some(), node_synth.is_some()];
        let [gt, gs] = by_dtype!(backward_typed, target.dtype(), &target, &synthesised, &grad, ssim_weight, want);
        for (node, g) in [(node_target, gt), (node_synth, gs)] {
            if let (Some(node), Some(g)) = (node, g) {
                grads.register::<Flex>(node.id, g);
            }
        }
    }
}

impl<C: CheckpointStrategy> PhotometricErrorBackend for Autodiff<Flex, C> {
    fn photometric_error_planes(target: FloatTensor<Self>, synthesised: FloatTensor<Self>, ssim_weight: f64) -> FloatTensor<Self> {
        match PhotometricErrorBackward.prepare::<C>([target.node(), synthesised.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (t, s) = (target.primitive().to_contiguous(), synthesised.primitive().to_contiguous());
                let out = forward(t.clone(), s.clone(), ssim_weight);
                prep.finish((t, s, ssim_weight), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(forward(target.into_primitive(), synthesised.into_primitive(), ssim_weight)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::loss::photometric_error_composed;
    use crate::test_util::{check_gradient, cpu, max_abs_diff as max_diff, tensor, to_vec};
    use burn::tensor::{DType, Distribution};

    /// Output and both input gradients against the composed path, f64, on sizes with
    /// clipped windows everywhere (1- and 2-pixel sides), with some pixels equal in the
    /// two images (|x - y| = 0, SSIM near 1) and a weighted output gradient.
    #[test]
    fn forward_and_gradients_equal_the_composed_path() {
        let dev = cpu().autodiff();
        let host = cpu();
        for [b, c, h, w] in [[2, 3, 7, 9], [1, 3, 1, 5], [2, 1, 2, 2], [1, 2, 4, 1], [3, 3, 12, 16]] {
            let x0 = Tensor::<4>::random([b, c, h, w], Distribution::Uniform(-1.0, 1.0), &host).cast(DType::F64);
            let noise = Tensor::<4>::random([b, c, h, w], Distribution::Uniform(-0.3, 0.3), &host).cast(DType::F64);
            // Every fifth value equal in both images.
            let keep = Tensor::<4>::from_data(
                burn::tensor::TensorData::new((0..b * c * h * w).map(|i| (i % 5 != 0) as u8 as f64).collect::<Vec<_>>(), [b, c, h, w]),
                (&host, DType::F64),
            );
            let y0 = x0.clone() + noise * keep;
            let weights = Tensor::<4>::random([b, 1, h, w], Distribution::Uniform(0.0, 2.0), &host).cast(DType::F64);
            let run = |fused: bool| {
                let x = Tensor::<4>::from_data(x0.to_data(), (&dev, DType::F64)).require_grad();
                let y = Tensor::<4>::from_data(y0.to_data(), (&dev, DType::F64)).require_grad();
                let wts = Tensor::<4>::from_data(weights.to_data(), (&dev, DType::F64));
                assert!(supported(&x, &y));
                let pe = if fused {
                    photometric_error_fused(x.clone(), y.clone(), 0.85)
                } else {
                    photometric_error_composed(x.clone(), y.clone(), 0.85)
                };
                assert_eq!(pe.dims(), [b, 1, h, w]);
                let grads = (pe.clone() * wts).sum().backward();
                (to_vec(pe), to_vec(x.grad(&grads).unwrap()), to_vec(y.grad(&grads).unwrap()))
            };
            let (f, r) = (run(true), run(false));
            let shape = format!("{b}x{c}x{h}x{w}");
            assert!(max_diff(&f.0, &r.0) < 1e-12, "{shape}: error differs by {}", max_diff(&f.0, &r.0));
            assert!(max_diff(&f.1, &r.1) < 1e-10, "{shape}: target gradient differs by {}", max_diff(&f.1, &r.1));
            assert!(max_diff(&f.2, &r.2) < 1e-10, "{shape}: synthesised gradient differs by {}", max_diff(&f.2, &r.2));
            assert!(f.2.iter().any(|v| v.abs() > 1e-3), "{shape}: the gradient is not trivially zero");
        }
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let dev = cpu();
        let t: Vec<f64> = (0..2 * 3 * 4 * 5).map(|i| ((i * 53) % 17) as f64 / 8.5 - 1.0).collect();
        let tt = tensor(&t, [2, 3, 4, 5], &dev);
        let x: Vec<f64> = (0..2 * 3 * 4 * 5).map(|i| ((i * 29 + 5) % 13) as f64 / 6.5 - 1.0).collect();
        check_gradient(
            &x,
            [2, 3, 4, 5],
            |x| {
                let target = tt.clone().to_device(&x.device());
                photometric_error_fused(target, x, 0.85).powi_scalar(2).sum().reshape([1])
            },
            1e-6,
            1e-5,
        );
    }

    #[test]
    fn identical_images_have_zero_error_and_f32_matches_the_composed_path() {
        let dev = cpu().autodiff();
        let x = Tensor::<4>::random([4, 3, 36, 64], Distribution::Uniform(-1.0, 1.0), &dev);
        assert!(to_vec(photometric_error_fused(x.clone(), x.clone(), 0.85)).iter().all(|v| v.abs() < 1e-6));
        let y0 = (x.clone() + Tensor::random([4, 3, 36, 64], Distribution::Uniform(-0.2, 0.2), &dev)).detach();
        let run = |fused: bool| {
            let y = y0.clone().require_grad();
            let pe = if fused {
                photometric_error_fused(x.clone(), y.clone(), 0.85)
            } else {
                photometric_error_composed(x.clone(), y.clone(), 0.85)
            };
            let grads = pe.clone().sum().backward();
            (to_vec(pe), to_vec(y.grad(&grads).unwrap()))
        };
        let (f, r) = (run(true), run(false));
        assert!(max_diff(&f.0, &r.0) < 1e-5 && max_diff(&f.1, &r.1) < 1e-5, "{} {}", max_diff(&f.0, &r.0), max_diff(&f.1, &r.1));
    }
}
