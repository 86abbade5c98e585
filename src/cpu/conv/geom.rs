//! The sizes of a convolution and its im2col rows (and their adjoint).

use burn::backend::flex::FlexTensor;

use crate::cpu::Real;

/// The sizes of one convolution.
#[derive(Clone, Copy, Debug)]
pub(super) struct Geom {
    pub(super) b: usize,
    pub(super) ci: usize,
    pub(super) h: usize,
    pub(super) w: usize,
    pub(super) co: usize,
    pub(super) kh: usize,
    pub(super) kw: usize,
    pub(super) stride: [usize; 2],
    pub(super) pad: [usize; 2],
    pub(super) ho: usize,
    pub(super) wo: usize,
}

impl Geom {
    pub(super) fn new(x: &FlexTensor, weight: &FlexTensor, stride: [usize; 2], pad: [usize; 2]) -> Self {
        let (s, k) = (x.layout().shape(), weight.layout().shape());
        assert!(
            s.num_dims() == 4 && k.num_dims() == 4 && s[1] == k[1],
            "conv2d_gemm: x [B, C, H, W] and weight [C_out, C, kh, kw], got {s:?} and {k:?}"
        );
        Self::from_sizes([s[0], s[1], s[2], s[3]], [k[0], k[2], k[3]], stride, pad)
    }

    /// The convolution of an input `[B, C_in, H, W]` with a kernel of `[C_out, kh, kw]`
    /// (over all input channels), its output size derived.
    pub(super) fn from_sizes(input: [usize; 4], kernel: [usize; 3], stride: [usize; 2], pad: [usize; 2]) -> Self {
        let ([b, ci, h, w], [co, kh, kw]) = (input, kernel);
        assert!(
            stride[0] > 0 && stride[1] > 0 && h + 2 * pad[0] >= kh && w + 2 * pad[1] >= kw,
            "conv2d_gemm: kernel {kh}x{kw} larger than the padded input {h}x{w} (padding {pad:?})"
        );
        let out = |n: usize, k: usize, p: usize, s: usize| (n + 2 * p - k) / s + 1;
        Self { b, ci, h, w, co, kh, kw, stride, pad, ho: out(h, kh, pad[0], stride[0]), wo: out(w, kw, pad[1], stride[1]) }
    }

    /// Rows of the im2col matrix (the GEMM's inner dimension): `C_in kh kw`.
    pub(super) fn k(&self) -> usize {
        self.ci * self.kh * self.kw
    }

    /// Output pixels per image.
    pub(super) fn n(&self) -> usize {
        self.ho * self.wo
    }

    /// Input elements per image.
    pub(super) fn image_len(&self) -> usize {
        self.ci * self.h * self.w
    }

    /// A 1x1, stride-1, unpadded convolution: the image itself is the im2col matrix.
    pub(super) fn pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.stride == [1, 1] && self.pad == [0, 0]
    }

    /// For kernel offset `k` along an axis of input size `n` and output size `n_out`:
    /// the output range whose input index `o * stride + k - pad` lies inside `0..n`.
    pub(super) fn valid(n: usize, n_out: usize, k: usize, stride: usize, pad: usize) -> std::ops::Range<usize> {
        let lo = if pad > k { (pad - k).div_ceil(stride) } else { 0 };
        let hi = if n + pad > k { ((n + pad - k - 1) / stride + 1).min(n_out) } else { 0 };
        lo..hi.max(lo)
    }

    /// The kernel offsets `(c, ky, kx)` of im2col row `r`.
    pub(super) fn row(&self, r: usize) -> (usize, usize, usize) {
        (r / (self.kh * self.kw), r / self.kw % self.kh, r % self.kw)
    }
}

/// One output row's stretch of an im2col row over a tile: `tile`, the positions in the
/// tile row; `inside`, those of them that read the image (the rest read the zero
/// padding), and `start`, the index in the channel plane of the first value they read
/// (the next ones follow at the column stride).
struct Run {
    tile: std::ops::Range<usize>,
    inside: std::ops::Range<usize>,
    start: usize,
}

/// The runs of im2col row `r` = `(c, ky, kx)` over the output pixels `pixels` (row-major
/// over `H_out x W_out`): the walk [`im2col_row`] and [`col2im_row_add`] share.
fn runs(g: &Geom, r: usize, pixels: std::ops::Range<usize>) -> impl Iterator<Item = Run> + '_ {
    let (_, ky, kx) = g.row(r);
    let xs = Geom::valid(g.w, g.wo, kx, g.stride[1], g.pad[1]);
    let ys = Geom::valid(g.h, g.ho, ky, g.stride[0], g.pad[0]);
    let mut p = pixels.start;
    std::iter::from_fn(move || {
        if p >= pixels.end {
            return None;
        }
        let (oy, ox0) = (p / g.wo, p % g.wo);
        let ox1 = g.wo.min(ox0 + pixels.end - p);
        let at = p - pixels.start;
        p += ox1 - ox0;
        let tile = at..at + ox1 - ox0;
        if !ys.contains(&oy) {
            return Some(Run { tile, inside: at..at, start: 0 });
        }
        let lo = xs.start.clamp(ox0, ox1);
        let hi = xs.end.clamp(lo, ox1);
        // Only read where `inside` is not empty (`lo * stride + kx - pad` may underflow
        // otherwise).
        let start = if lo < hi { (oy * g.stride[0] + ky - g.pad[0]) * g.w + lo * g.stride[1] + kx - g.pad[1] } else { 0 };
        Some(Run { tile, inside: at + lo - ox0..at + hi - ox0, start })
    })
}

/// Writes row `r` = `(c, ky, kx)` of one image's im2col matrix for the output pixels
/// `pixels` (row-major over `H_out x W_out`) into `dst`: `x[c, oy sy + ky - py, ox sx +
/// kx - px]`, 0 outside the image.
pub(super) fn im2col_row<T: Real>(x: &[T], g: &Geom, r: usize, pixels: std::ops::Range<usize>, dst: &mut [T]) {
    let plane = &x[g.row(r).0 * g.h * g.w..][..g.h * g.w];
    for run in runs(g, r, pixels) {
        dst[run.tile.start..run.inside.start].fill(T::default());
        dst[run.inside.end..run.tile.end].fill(T::default());
        let inside = &mut dst[run.inside];
        if inside.is_empty() {
            continue;
        }
        if g.stride[1] == 1 {
            inside.copy_from_slice(&plane[run.start..run.start + inside.len()]);
        } else {
            strided_copy(inside, &plane[run.start..], g.stride[1]);
        }
    }
}

/// `dst[i] = src[i * step]` (`step` > 1). Stride 2 (every strided ResNet layer) as pairs,
/// which vectorises: through `step_by` the copy ran one element at a time with its
/// iterator state on the stack (14% of a bf16 ResNet-50 inference at batch 1, perf).
fn strided_copy<T: Copy>(dst: &mut [T], src: &[T], step: usize) {
    let Some(last) = dst.len().checked_sub(1) else { return };
    assert!(src.len() > last * step, "strided_copy: {} values at a step of {step} from {}", dst.len(), src.len());
    if step == 2 {
        for (d, pair) in dst[..last].iter_mut().zip(src.chunks_exact(2)) {
            *d = pair[0];
        }
        dst[last] = src[2 * last];
    } else {
        for (i, d) in dst.iter_mut().enumerate() {
            *d = src[i * step];
        }
    }
}

/// The adjoint of [`im2col_row`]: adds `src` (row `r` of an im2col tile over `pixels`)
/// onto the image `dx` `[C_in, H, W]` at the positions that row was read from.
pub(super) fn col2im_row_add<T: Real>(src: &[T], g: &Geom, r: usize, pixels: std::ops::Range<usize>, dx: &mut [T]) {
    let plane = &mut dx[g.row(r).0 * g.h * g.w..][..g.h * g.w];
    for run in runs(g, r, pixels) {
        let seg = &src[run.inside];
        let Some(last) = seg.len().checked_sub(1) else { continue };
        if g.stride[1] == 1 {
            for (d, &s) in plane[run.start..run.start + seg.len()].iter_mut().zip(seg) {
                *d = *d + s;
            }
        } else if g.stride[1] == 2 {
            // As pairs (see `strided_copy`).
            let dst = &mut plane[run.start..run.start + 2 * last + 1];
            for (pair, &s) in dst.chunks_exact_mut(2).zip(&seg[..last]) {
                pair[0] = pair[0] + s;
            }
            dst[2 * last] = dst[2 * last] + seg[last];
        } else {
            for (d, &s) in plane[run.start..].iter_mut().step_by(g.stride[1]).zip(seg) {
                *d = *d + s;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `x[c, oy sy + ky - py, ox sx + kx - px]`, 0 outside: the definition of an im2col entry.
    fn naive(x: &[f64], g: &Geom, r: usize, p: usize) -> f64 {
        let (c, ky, kx) = g.row(r);
        let (oy, ox) = (p / g.wo, p % g.wo);
        let (iy, ix) = ((oy * g.stride[0] + ky) as isize - g.pad[0] as isize, (ox * g.stride[1] + kx) as isize - g.pad[1] as isize);
        if iy < 0 || ix < 0 || iy >= g.h as isize || ix >= g.w as isize {
            return 0.0;
        }
        x[(c * g.h + iy as usize) * g.w + ix as usize]
    }

    /// Every im2col row over tiles that start and end mid-row equals its definition, for
    /// output rows of 1 to 40 values, kernels of 1 to 7, strides 1 to 3 and paddings 0
    /// to 3; and col2im is its adjoint (`<im2col x, y> = <x, col2im y>`).
    #[test]
    fn im2col_rows_match_their_definition_and_col2im_is_their_adjoint() {
        let mut checked = 0;
        for (h, w, k, stride, pad) in [
            (5, 1, 1, 1, 0),
            (6, 7, 3, 1, 1),
            (9, 40, 3, 1, 1),
            (8, 37, 5, 2, 2),
            (7, 64, 7, 2, 3),
            (11, 23, 3, 3, 0),
            (4, 33, 3, 1, 2),
            (3, 18, 1, 2, 0),
        ] {
            let g = Geom::from_sizes([1, 2, h, w], [1, k, k], [stride, stride], [pad, pad]);
            let x: Vec<f64> = (0..g.image_len()).map(|i| (i as f64 * 0.37).sin() + 1.5).collect();
            let n = g.n();
            for pixels in [0..n, 0..n.min(16), n / 3..n, n / 5..(n / 5 + 21).min(n), 1.min(n)..n.saturating_sub(1).max(1.min(n))] {
                for r in 0..g.k() {
                    let mut row = vec![f64::NAN; pixels.len()];
                    im2col_row(&x, &g, r, pixels.clone(), &mut row);
                    for (i, &v) in row.iter().enumerate() {
                        assert_eq!(v, naive(&x, &g, r, pixels.start + i), "{g:?} row {r} pixel {}", pixels.start + i);
                    }
                    let y: Vec<f64> = (0..pixels.len()).map(|i| (i as f64 * 0.91).cos()).collect();
                    let mut dx = vec![0.0; g.image_len()];
                    col2im_row_add(&y, &g, r, pixels.clone(), &mut dx);
                    let lhs: f64 = row.iter().zip(&y).map(|(a, b)| a * b).sum();
                    let rhs: f64 = x.iter().zip(&dx).map(|(a, b)| a * b).sum();
                    assert!((lhs - rhs).abs() < 1e-9 * (1.0 + lhs.abs()), "{g:?} row {r}: {lhs} against {rhs}");
                    checked += 1;
                }
            }
        }
        assert!(checked > 500, "{checked}");
    }
}
