//! A direct stride-1 convolution on AVX-512 (no im2col, no GEMM packing) for the
//! layers with few channels, f32: the forward (and through it the input gradient, the
//! forward convolution with the flipped kernel) and the weight gradient.
//!
//! Written by hand because with 1-33 channels the im2col route spends more time copying
//! than multiplying: each im2col value feeds only C_out (1-16) products, and the `gemm`
//! crate packs the tile once more (perf, tiny network's training step: im2col 18% and
//! packing 8% of the CPU time against 20% in the products; its weight gradients ran at
//! 24-40 GFLOP/s). Here each task (an image's band of output rows) copies its input rows
//! once into a zero-padded band, and every kernel tap reads that band in place: 16
//! output pixels of one row are one vector, and a tap's input is the same row shifted by
//! the tap's offset, an unaligned load.
//!
//! Forward: a block of `CB` output channels by 32 pixels of one row sits in `2 CB`
//! vector registers; for each input channel and tap, two loads and `2 CB` fused
//! multiply-adds with the tap's `CB` weights broadcast (the weights are repacked once
//! per call as `[C_out block][C_in][kh][kw][CB]`). Channel blocks of 8, then 4, 2, 1 for
//! the remainder. Weight gradient: for each input channel, kernel row and group of (up
//! to) three kernel columns, `3 CB` accumulators sum `dY x X_shifted` over the band's
//! pixels (`CB + 3` loads per `3 CB` products; the band's `dY` rows stay in L1), then
//! each is reduced and added in f64 to the thread's buffer; the buffers are added in a
//! fixed order (deterministic for a given thread count).

use std::any::TypeId;
use std::arch::x86_64::*;
use std::sync::OnceLock;

use rayon::prelude::*;

use super::geom::Geom;
use super::tiles::{SharedMut, with_scratch};
use crate::kernel::{Real, env_flag};

/// Most output channels the direct forward takes: above it the GEMM's reuse of each
/// loaded pixel across many channels wins (measured at batch 4: 128 channels at 18x32,
/// forward 119 against the GEMM's 127 GFLOP/s; 64 channels at 36x64, 201 against 133).
const MAX_CO: usize = 64;

/// Most output channels the direct weight gradient takes (at 64 channels it ran 10%
/// behind the GEMM's, at 32 and below 1.3-4x ahead).
const MAX_CO_WEIGHT_GRAD: usize = 32;

/// Fewest output pixels per row the direct kernels take: a forward block is 32 pixels
/// of one row, and narrower rows leave lanes idle (at 9x16 the forward ran at half the
/// GEMM's rate), and the weight gradient's band of narrow rows is too short to repay
/// the reduction of its sums.
const MIN_WO: usize = 32;

/// Floats of a task's zero-padded input band (L2-sized).
const BAND_FLOATS: usize = 1 << 16;

/// Output pixels of a weight-gradient band: its `dY` rows for 8 channels (32 KiB) stay
/// in the L1 cache while every input channel and tap reads them.
const DW_BAND_PIXELS: usize = 1024;

/// Whether this CPU runs the direct kernels (AVX-512F) and `INDOOR_GEONET_NO_DIRECT`
/// (not `0`) does not turn them off, for before/after timing.
pub(super) fn available() -> bool {
    static AVAILABLE: OnceLock<bool> = OnceLock::new();
    static DISABLED: OnceLock<bool> = OnceLock::new();
    !env_flag(&DISABLED, "INDOOR_GEONET_NO_DIRECT") && *AVAILABLE.get_or_init(|| std::is_x86_feature_detected!("avx512f"))
}

/// Whether the direct kernels suit `g`: stride 1, not pointwise (the GEMM reads that
/// image in place), 1 to `max_co` output channels, rows of at least [`MIN_WO`] pixels,
/// and [`available`].
fn suits(g: &Geom, max_co: usize) -> bool {
    g.stride == [1, 1] && !g.pointwise() && (1..=max_co).contains(&g.co) && g.wo >= MIN_WO && g.b > 0 && g.ci > 0 && available()
}

/// `s` as f32 where `T` is f32.
fn as_f32<T: Real>(s: &[T]) -> Option<&[f32]> {
    (TypeId::of::<T>() == TypeId::of::<f32>()).then(|| bytemuck::cast_slice(s))
}

/// An f32 vector as a `Vec<T>` for `T` = f32 (checked), without a copy.
fn into_typed<T: Real>(v: Vec<f32>) -> Vec<T> {
    assert_eq!(TypeId::of::<T>(), TypeId::of::<f32>(), "direct convolution: f32 only");
    let mut v = std::mem::ManuallyDrop::new(v);
    // SAFETY: T is f32 (asserted): same size, alignment and validity; the allocation is
    // handed over whole.
    unsafe { Vec::from_raw_parts(v.as_mut_ptr().cast::<T>(), v.len(), v.capacity()) }
}

/// A task's input: output rows `rows` of image `b`, whose input rows (with the zero
/// padding) are copied into a band of `C_in` planes of `rows.len() + kh - 1` rows of
/// `W + 2 pw` floats (plus a few floats of slack after the last).
struct Band {
    b: usize,
    rows: std::ops::Range<usize>,
    /// Floats per band row: `W + 2 pw`.
    width: usize,
    /// Rows per band plane: `rows.len() + kh - 1`.
    height: usize,
}

/// Floats read past a band's last row by a group of three kernel columns where the
/// kernel is narrower (their products are discarded).
const SLACK: usize = 2;

impl Band {
    fn new(g: &Geom, b: usize, rows: std::ops::Range<usize>) -> Self {
        let height = rows.len() + g.kh - 1;
        Self { b, rows, width: g.w + 2 * g.pad[1], height }
    }

    /// Each tap's `(c, ky, kx)` (im2col row order) offset in the band: `c plane + ky
    /// width + kx`.
    fn taps(&self, g: &Geom) -> Vec<usize> {
        let plane = self.height * self.width;
        (0..g.k()).map(|r| {
            let (c, ky, kx) = g.row(r);
            c * plane + ky * self.width + kx
        }).collect()
    }

    fn floats(&self, g: &Geom) -> usize {
        g.ci * self.height * self.width + SLACK
    }

    /// Copies image `b`'s rows into `band` (`self.floats(g)` long), zeros around them.
    fn fill(&self, g: &Geom, xs: &[f32], band: &mut [f32]) {
        let image = &xs[self.b * g.image_len()..][..g.image_len()];
        let (pw, w) = (g.pad[1], g.w);
        for (c, plane) in band[..g.ci * self.height * self.width].chunks_exact_mut(self.height * self.width).enumerate() {
            for (r, row) in plane.chunks_exact_mut(self.width).enumerate() {
                // Band row r holds input row rows.start + r - ph.
                match (self.rows.start + r).checked_sub(g.pad[0]).filter(|&y| y < g.h) {
                    Some(y) => {
                        row[..pw].fill(0.0);
                        row[pw..pw + w].copy_from_slice(&image[(c * g.h + y) * w..][..w]);
                        row[pw + w..].fill(0.0);
                    }
                    None => row.fill(0.0),
                }
            }
        }
        band[g.ci * self.height * self.width..].fill(0.0);
    }
}

/// Cuts `B x H_out` output rows into bands of at most `max_rows` rows (at least one),
/// fewer where that gives each thread about `per_thread` tasks; no band crosses an
/// image.
fn bands(g: &Geom, max_rows: usize, per_thread: usize) -> Vec<Band> {
    let threads = rayon::current_num_threads();
    let for_threads = (g.b * g.ho).div_ceil(per_thread * threads).max(1);
    let rows = max_rows.min(for_threads).max(1);
    (0..g.b).flat_map(|b| (0..g.ho).step_by(rows).map(move |y| Band::new(g, b, y..(y + rows).min(g.ho)))).collect()
}

/// The output channel blocks: as many 8s as fit, then 4, 2, 1.
fn channel_blocks(co: usize) -> Vec<(usize, usize)> {
    let mut blocks = Vec::new();
    let mut c0 = 0;
    while c0 < co {
        let cb = [8, 4, 2, 1].into_iter().find(|&cb| cb <= co - c0).unwrap_or(1);
        blocks.push((c0, cb));
        c0 += cb;
    }
    blocks
}

/// The lane mask of a vector of 16 pixels from `ox` in a row of `wo`.
fn lanes(ox: usize, wo: usize) -> __mmask16 {
    let n = wo.saturating_sub(ox).min(16);
    if n == 16 { 0xffff } else { ((1u32 << n) - 1) as __mmask16 }
}

/// `relu?(x * w + bias + residual)` as [`super::compute::convolve`], where the direct
/// kernel suits `g` (see [`suits`]) and the values are f32; `None` otherwise.
pub(super) fn convolve<T: Real>(xs: &[T], ws: &[T], bs: Option<&[T]>, res: Option<&[T]>, relu: bool, g: &Geom) -> Option<Vec<T>> {
    if !suits(g, MAX_CO) {
        return None;
    }
    let (xs, ws) = (as_f32(xs)?, as_f32(ws)?);
    let (bs, res) = (bs.map(|b| as_f32(b).expect("f32 bias")), res.map(|r| as_f32(r).expect("f32 residual")));
    Some(into_typed(forward_f32(xs, ws, bs, res, relu, g)))
}

fn forward_f32(xs: &[f32], ws: &[f32], bs: Option<&[f32]>, res: Option<&[f32]>, relu: bool, g: &Geom) -> Vec<f32> {
    let (n, k) = (g.n(), g.k());
    assert_eq!(ws.len(), g.co * k, "direct convolution: weight of {} values for [{}, {k}]", ws.len(), g.co);
    let blocks = channel_blocks(g.co);
    // [block][C_in][kh][kw][cb]: a tap's cb weights side by side.
    let mut packed = vec![0f32; g.co * k];
    for &(c0, cb) in &blocks {
        let dst = &mut packed[c0 * k..][..cb * k];
        for j in 0..cb {
            for (r, &w) in ws[(c0 + j) * k..][..k].iter().enumerate() {
                dst[r * cb + j] = w;
            }
        }
    }
    let max_rows = (BAND_FLOATS / (g.ci * (g.w + 2 * g.pad[1]))).saturating_sub(g.kh - 1).max(1);
    let tasks = bands(g, max_rows, 4);
    let total = g.b * g.co * n;
    let mut out: Vec<f32> = Vec::with_capacity(total);
    let dst = SharedMut(out.as_mut_ptr());
    tasks.par_iter().for_each(|band| {
        with_scratch::<f32, _>(band.floats(g), |scratch| {
            band.fill(g, xs, scratch);
            let taps = band.taps(g);
            let dst = dst;
            for oy in band.rows.clone() {
                for &(c0, cb) in &blocks {
                    let row = Row { band, taps: &taps, oy, c0, weights: &packed[c0 * k..][..cb * k], bias: bs.map(|b| &b[c0..c0 + cb]), res, relu };
                    // SAFETY: `available()` (checked by `suits`) says the CPU has
                    // AVX-512F; this task alone writes output row oy of image b for
                    // channels c0..c0 + cb, inside `out`'s capacity.
                    unsafe {
                        match cb {
                            8 => forward_row::<8, 2>(g, scratch, &row, dst.0),
                            4 => forward_row::<4, 2>(g, scratch, &row, dst.0),
                            2 => forward_row::<2, 2>(g, scratch, &row, dst.0),
                            _ => forward_row::<1, 2>(g, scratch, &row, dst.0),
                        }
                    }
                }
            }
        });
    });
    // SAFETY: the bands cover every output row of every image, each row's channel blocks
    // cover 0..C_out and each row call writes all W_out pixels.
    unsafe { out.set_len(total) };
    out
}

/// One call of the forward kernel: output row `oy` of the band's image, channels `c0..c0
/// + CB`, with those channels' packed weights, bias and the epilogue.
struct Row<'a> {
    band: &'a Band,
    /// Each tap's `(c, ky, kx)` offset in the band: `c plane + ky width + kx`.
    taps: &'a [usize],
    oy: usize,
    c0: usize,
    weights: &'a [f32],
    bias: Option<&'a [f32]>,
    res: Option<&'a [f32]>,
    relu: bool,
}

/// Writes output row `row.oy`, channels `row.c0..row.c0 + CB`, of `dst` (`[B, C_out,
/// H_out, W_out]`) from the filled band `xp`.
///
/// # Safety
/// The CPU has AVX-512F; `dst` is valid for writes of that row of those channels and no
/// other thread touches them.
#[target_feature(enable = "avx512f")]
unsafe fn forward_row<const CB: usize, const PV: usize>(g: &Geom, xp: &[f32], row: &Row, dst: *mut f32) {
    let band = row.band;
    let r0 = row.oy - band.rows.start;
    assert!(row.weights.len() == CB * g.k() && row.taps.len() == g.k() && xp.len() >= band.floats(g), "direct convolution: packed weights, taps or band of the wrong size");
    // Channel row.c0's output row oy; channel c0 + j's follows j planes later.
    let row_start = ((band.b * g.co + row.c0) * g.ho + row.oy) * g.wo;
    assert!(row.res.is_none_or(|r| r.len() >= row_start + ((CB - 1) * g.ho + 1) * g.wo), "direct convolution: residual of the wrong size");
    for ox in (0..g.wo).step_by(16 * PV) {
        let m: [__mmask16; PV] = std::array::from_fn(|h| lanes(ox + 16 * h, g.wo));
        let mut acc = [[_mm512_setzero_ps(); PV]; CB];
        if let Some(bias) = row.bias {
            for j in 0..CB {
                acc[j] = [_mm512_set1_ps(bias[j]); PV];
            }
        }
        // One flat loop over the taps (input channel, kernel row and column): with the
        // three nested, the accumulators were stored to the stack after every product.
        let base = xp.as_ptr().wrapping_add(r0 * band.width + ox);
        for (t, &offset) in row.taps.iter().enumerate() {
            // SAFETY: lane i reads band row r0 + ky at column ox + kx + i with ox + i <
            // W_out (masked), i.e. column < W_out + kw - 1 = W + 2 pw: inside the row
            // (`offset` is tap t's (c, ky, kx) in the band). Weights: CB of the CB * K.
            unsafe {
                let x = base.add(offset);
                let w = row.weights.as_ptr().add(t * CB);
                let v: [__m512; PV] = std::array::from_fn(|h| _mm512_maskz_loadu_ps(m[h], x.add(16 * h)));
                for j in 0..CB {
                    let wv = _mm512_set1_ps(*w.add(j));
                    for h in 0..PV {
                        acc[j][h] = _mm512_fmadd_ps(wv, v[h], acc[j][h]);
                    }
                }
            }
        }
        // Constant-bound loops with constant indices throughout: a dynamically indexed
        // accumulator array would live on the stack, and every product store to it.
        for j in 0..CB {
            let at = row_start + j * g.ho * g.wo + ox;
            for h in 0..PV {
                if m[h] == 0 {
                    continue;
                }
                let mut v = acc[j][h];
                if let Some(r) = row.res {
                    // SAFETY: the masked lanes stay within the output row, inside `r`
                    // (asserted to span the output).
                    v = _mm512_add_ps(v, unsafe { _mm512_maskz_loadu_ps(m[h], r.as_ptr().add(at + 16 * h)) });
                }
                if row.relu {
                    v = _mm512_max_ps(v, _mm512_setzero_ps());
                }
                // SAFETY: the caller's promise; the mask keeps the store within the row.
                unsafe { _mm512_mask_storeu_ps(dst.add(at + 16 * h), m[h], v) };
            }
        }
    }
}

/// The weight gradient `dW [C_out, C_in, kh, kw] = sum over images and output pixels of
/// dY x X_shifted` where the direct kernel suits `g` (see [`suits`]) and the values are
/// f32; `None` otherwise.
pub(super) fn weight_grad<T: Real>(xs: &[T], dy: &[T], g: &Geom) -> Option<Vec<T>> {
    if !suits(g, MAX_CO_WEIGHT_GRAD) {
        return None;
    }
    let (xs, dy) = (as_f32(xs)?, as_f32(dy)?);
    Some(into_typed(weight_grad_f32(xs, dy, g)))
}

fn weight_grad_f32(xs: &[f32], dy: &[f32], g: &Geom) -> Vec<f32> {
    let (n, k) = (g.n(), g.k());
    assert_eq!(dy.len(), g.b * g.co * n, "direct weight gradient: output gradient of {} values for [{}, {}, {}, {}]", dy.len(), g.b, g.co, g.ho, g.wo);
    let blocks = channel_blocks(g.co);
    // One task per thread suffices (each sums its share of the bands); longer bands cost
    // fewer reductions.
    let tasks = bands(g, (DW_BAND_PIXELS / g.wo).max(1), 1);
    let groups = rayon::current_num_threads().min(tasks.len()).max(1);
    let sums: Vec<Vec<f64>> = (0..groups)
        .into_par_iter()
        .map(|grp| {
            let mut acc = vec![0f64; g.co * k];
            for band in &tasks[grp * tasks.len() / groups..(grp + 1) * tasks.len() / groups] {
                with_scratch::<f32, _>(band.floats(g), |scratch| {
                    band.fill(g, xs, scratch);
                    for &(c0, cb) in &blocks {
                        // SAFETY: `available()` (checked by `suits`) says the CPU has AVX-512F.
                        unsafe {
                            match cb {
                                8 => weight_grad_band::<8>(g, scratch, band, dy, c0, &mut acc),
                                4 => weight_grad_band::<4>(g, scratch, band, dy, c0, &mut acc),
                                2 => weight_grad_band::<2>(g, scratch, band, dy, c0, &mut acc),
                                _ => weight_grad_band::<1>(g, scratch, band, dy, c0, &mut acc),
                            }
                        }
                    }
                });
            }
            acc
        })
        .collect();
    let mut total = sums[0].clone();
    for s in &sums[1..] {
        total.iter_mut().zip(s).for_each(|(a, &b)| *a += b);
    }
    total.into_iter().map(|v| v as f32).collect()
}

/// Adds the band's share of `dW` for output channels `c0..c0 + CB` onto `acc` (`[C_out,
/// C_in kh kw]`, f64), from the filled band `xp` and the output gradient `dy`.
///
/// # Safety
/// The CPU has AVX-512F.
#[target_feature(enable = "avx512f")]
unsafe fn weight_grad_band<const CB: usize>(g: &Geom, xp: &[f32], band: &Band, dy: &[f32], c0: usize, acc: &mut [f64]) {
    let (n, k, taps) = (g.n(), g.k(), g.kh * g.kw);
    let plane = band.height * band.width;
    assert!(xp.len() >= band.floats(g) && dy.len() >= (band.b * g.co + c0 + CB) * n && acc.len() == g.co * k, "direct weight gradient: band, gradient or sums of the wrong size");
    // Channel j's output gradient at the band's first row.
    let dy0 = dy.as_ptr().wrapping_add((band.b * g.co + c0) * n + band.rows.start * g.wo);
    for c in 0..g.ci {
        for ky in 0..g.kh {
            for kx0 in (0..g.kw).step_by(3) {
                let mut sum = [[_mm512_setzero_ps(); 3]; CB];
                for r in 0..band.rows.len() {
                    let x = xp.as_ptr().wrapping_add(c * plane + (r + ky) * band.width + kx0);
                    for ox in (0..g.wo).step_by(16) {
                        let m = lanes(ox, g.wo);
                        // SAFETY: lane i reads band row r + ky at column ox + i + kx0 + t
                        // (t < 3) with ox + i < W_out (masked) and kx0 < kw: column at most
                        // W_out + kw = W + 2 pw + 1, two floats past the row's end at most:
                        // the next row, or the band's slack after the last one. dY: rows of the band within channel
                        // c0 + j's plane of image b (the slice's size was asserted).
                        unsafe {
                            let xv = [_mm512_maskz_loadu_ps(m, x.add(ox)), _mm512_maskz_loadu_ps(m, x.add(ox + 1)), _mm512_maskz_loadu_ps(m, x.add(ox + 2))];
                            for (j, s) in sum.iter_mut().enumerate() {
                                let d = _mm512_maskz_loadu_ps(m, dy0.add(j * n + r * g.wo + ox));
                                for t in 0..3 {
                                    s[t] = _mm512_fmadd_ps(d, xv[t], s[t]);
                                }
                            }
                        }
                    }
                }
                for (j, s) in sum.iter().enumerate() {
                    let at = (c0 + j) * k + c * taps + ky * g.kw + kx0;
                    for (t, &v) in s.iter().enumerate().take(g.kw - kx0) {
                        acc[at + t] += _mm512_reduce_add_ps(v) as f64;
                    }
                }
            }
        }
    }
}
