//! A direct convolution on AVX-512, or AVX2 with FMA (no im2col, no GEMM packing) for the
//! layers with few channels, f32: the forward (and through it the stride-1 input
//! gradient, the forward convolution with the flipped kernel) and the weight gradient,
//! any stride.
//!
//! Written by hand because with 1-64 channels the im2col route spends more time copying
//! than multiplying: each im2col value feeds only C_out (1-64) products, and the `gemm`
//! crate packs the tile once more (perf, tiny network's training step: im2col 18% and
//! packing 8% of the CPU time against 20% in the products; its weight gradients ran at
//! 24-40 GFLOP/s, the 7x7 stride-2 stems at 45-50). Here each task (an image's band of
//! output rows) copies its input rows once into a zero-padded band, and every kernel tap
//! reads that band in place: 16 output pixels of one row are one vector, and a tap's
//! input is the same row shifted by the tap's offset, an unaligned load. For a column
//! stride s the band stores each row's s phases (every s-th column) one after another,
//! so that the 16 inputs of a tap are still consecutive.
//!
//! Forward: a block of `CB` output channels by 32 pixels of one row sits in `2 CB`
//! vector registers; for each tap (input channel, kernel row and column), two loads and
//! `2 CB` fused multiply-adds with the tap's `CB` weights broadcast (the weights are
//! repacked once per call as `[C_out block][C_in][kh][kw][CB]`). Channel blocks of 8,
//! then 4, 2, 1 for the remainder. Weight gradient: for each group of three taps, `3 CB`
//! accumulators sum `dY x X_shifted` over the band's pixels (`CB + 3` loads per `3 CB`
//! products; the band's `dY` rows stay in L1), then each is reduced and added in f64 to
//! the thread's buffer; the buffers are added in a fixed order (deterministic for a
//! given thread count).
//!
//! On a CPU with AVX2 and FMA but no AVX-512 (AMD Zen 2, many laptops) the same
//! kernels run on 8-lane vectors with 16 registers instead of 32: forward blocks of at
//! most 6 channels by 16 pixels (12 accumulators: the fused multiply-add's latency of 5
//! cycles at 2 per cycle needs 10 independent chains, which the 8 of 4 channels left
//! short; 2 and 1 channels by 32 pixels), weight-gradient blocks of 6 or 4 channels by
//! 2 taps, 2 by 4 or 1 by 6, and masked loads and stores (`vmaskmovps`) only in a row's
//! last partial block (the blocks before it keep no masks in registers). The
//! blocking changes no result: each output and each weight-gradient sum is accumulated
//! in the same order whatever the block.

use std::any::TypeId;
use std::arch::x86_64::*;
use std::sync::OnceLock;

use rayon::prelude::*;

use super::geom::Geom;
use super::tiles::{SharedMut, with_scratch};

mod avx2;
use crate::cpu::{Real, as_f32};

/// Most output channels the direct forward takes: above it the GEMM's reuse of each
/// loaded pixel across many channels wins (measured at batch 4: 128 channels at 18x32,
/// forward 119 against the GEMM's 127 GFLOP/s; 64 channels at 36x64, 201 against 133).
const MAX_CO: usize = 64;

/// Most output channels the direct weight gradient takes (at 64 channels it ran 10%
/// behind the GEMM's, at 32 and below 1.3-4x ahead).
const MAX_CO_WEIGHT_GRAD: usize = 32;

/// Most output channels for which a bf16 network's convolution runs here in f32 (its
/// weights widened once per call) rather than on AMX: AMX multiplies 16 output channels
/// per tile row block and bf16-rounds each im2col value for few products, so narrow
/// layers ran slower there (tiny network at batch 1: the 7x7 stem with 16 channels 0.82
/// against 0.30 ms, 16 -> 8 channels at full resolution 0.81 against 0.48, a disparity
/// head 0.48 against under 0.15); at 32 channels AMX was ahead (0.27 against 0.39 ms).
const MAX_CO_FOR_BF16: usize = 16;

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

/// The vector instructions a direct kernel runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Isa {
    /// AVX-512F: 16 lanes, 32 registers.
    Avx512,
    /// AVX2 with FMA: 8 lanes, 16 registers.
    Avx2,
}

impl Isa {
    /// Every kernel set this CPU runs, widest first.
    pub(super) fn detected() -> Vec<Isa> {
        let mut isas = Vec::new();
        if std::is_x86_feature_detected!("avx512f") {
            isas.push(Isa::Avx512);
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            isas.push(Isa::Avx2);
        }
        isas
    }

    /// The channel counts of the forward and weight-gradient kernels' blocks, largest
    /// first (a block's accumulators must fit the registers: 8 channels x 2 vectors or x
    /// 3 taps of 32 registers on AVX-512, 6 x 2 of 16 on AVX2).
    fn block_sizes(self) -> &'static [usize] {
        match self {
            Isa::Avx512 => &[8, 4, 2, 1],
            Isa::Avx2 => &[6, 4, 2, 1],
        }
    }
}

/// The widest kernel set this CPU runs, unless `INDOOR_GEONET_NO_DIRECT` (not `0`) turns
/// the direct kernels off, for before/after timing.
fn isa() -> Option<Isa> {
    static ISA: OnceLock<Option<Isa>> = OnceLock::new();
    if crate::switches::Switch::NoDirect.is_set() {
        return None;
    }
    *ISA.get_or_init(|| Isa::detected().first().copied())
}

/// Whether this CPU runs the direct kernels (AVX-512F, or AVX2 and FMA) and
/// `INDOOR_GEONET_NO_DIRECT` does not turn them off.
pub(super) fn available() -> bool {
    isa().is_some()
}

/// Whether the direct kernels' geometry suits `g`: not pointwise (the GEMM reads that
/// image in place), 1 to `max_co` output channels, rows of at least [`MIN_WO`] pixels.
/// Any stride.
fn fits(g: &Geom, max_co: usize) -> bool {
    !g.pointwise() && (1..=max_co).contains(&g.co) && g.wo >= MIN_WO && g.b > 0 && g.ci > 0 && g.kh > 0 && g.kw > 0
}

/// [`fits`], on a CPU that runs the kernels ([`available`]).
fn suits(g: &Geom, max_co: usize) -> bool {
    fits(g, max_co) && available()
}

/// Whether a convolution of `g` with bf16 weights runs better through the direct f32
/// forward (weights widened) than on AMX: the direct kernels suit it with at most
/// [`MAX_CO_FOR_BF16`] output channels.
pub(super) fn takes_bf16(g: &Geom) -> bool {
    suits(g, MAX_CO_FOR_BF16)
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
/// padding) are copied into a band of `C_in` planes of `height` rows. For a column
/// stride `sx` each band row holds the padded input row's `sx` phases side by side
/// (columns `p, p + sx, p + 2 sx, ...` from `p phase_len`), so that a tap's 16 outputs
/// read 16 consecutive floats whatever the stride.
struct Band {
    b: usize,
    rows: std::ops::Range<usize>,
    /// Floats per phase: `ceil((W + 2 pw) / sx)`.
    phase_len: usize,
    /// Floats per band row: `sx phase_len`.
    width: usize,
    /// Rows per band plane: `sy (rows.len() - 1) + kh`.
    height: usize,
}

impl Band {
    fn new(g: &Geom, b: usize, rows: std::ops::Range<usize>) -> Self {
        let height = g.stride[0] * (rows.len() - 1) + g.kh;
        let phase_len = (g.w + 2 * g.pad[1]).div_ceil(g.stride[1]);
        Self { b, rows, phase_len, width: g.stride[1] * phase_len, height }
    }

    /// Each tap's `(c, ky, kx)` (im2col row order) offset in the band from output
    /// column 0 of the band's first row: `c plane + ky width + (kx % sx) phase_len + kx /
    /// sx`. Output row `oy` adds `sy (oy - rows.start) width`, column `ox` adds `ox`.
    fn taps(&self, g: &Geom) -> Vec<usize> {
        let (plane, sx) = (self.height * self.width, g.stride[1]);
        (0..g.k())
            .map(|r| {
                let (c, ky, kx) = g.row(r);
                c * plane + ky * self.width + kx % sx * self.phase_len + kx / sx
            })
            .collect()
    }

    /// Floats from output row `oy`'s first tap to the band's start: `sy (oy - rows.start)
    /// width`.
    fn row_offset(&self, g: &Geom, oy: usize) -> usize {
        g.stride[0] * (oy - self.rows.start) * self.width
    }

    fn floats(&self, g: &Geom) -> usize {
        g.ci * self.height * self.width
    }

    /// Checks the sizes a weight-gradient kernel of `cb` channels from `c0` relies on
    /// (band `xp`, taps, output gradient `dy`, sums `acc`) and returns where channel
    /// `c0`'s output gradient starts at the band's first row; channel `c0 + j`'s
    /// follows `j` planes later.
    fn checked_grad_start(&self, g: &Geom, xp: &[f32], taps: &[usize], dy: &[f32], c0: usize, cb: usize, acc: &[f64]) -> usize {
        let (n, k) = (g.n(), g.k());
        assert!(
            xp.len() >= self.floats(g) && taps.len() == k && dy.len() >= (self.b * g.co + c0 + cb) * n && acc.len() == g.co * k,
            "direct weight gradient: band, taps, gradient or sums of the wrong size"
        );
        (self.b * g.co + c0) * n + self.rows.start * g.wo
    }

    /// Runs `f` on this band filled from `xs` (in the thread's scratch) and its taps'
    /// offsets.
    fn filled<R>(&self, g: &Geom, xs: &[f32], f: impl FnOnce(&[f32], &[usize]) -> R) -> R {
        with_scratch::<f32, _>(self.floats(g), |scratch| {
            self.fill(g, xs, scratch);
            f(scratch, &self.taps(g))
        })
    }

    /// Copies image `b`'s rows into `band` (`self.floats(g)` long), zeros around them.
    fn fill(&self, g: &Geom, xs: &[f32], band: &mut [f32]) {
        let image = &xs[self.b * g.image_len()..][..g.image_len()];
        let (pw, w, sx) = (g.pad[1], g.w, g.stride[1]);
        for (c, plane) in band[..self.floats(g)].chunks_exact_mut(self.height * self.width).enumerate() {
            for (r, row) in plane.chunks_exact_mut(self.width).enumerate() {
                // Band row r holds input row sy rows.start + r - ph.
                let Some(y) = (g.stride[0] * self.rows.start + r).checked_sub(g.pad[0]).filter(|&y| y < g.h) else {
                    row.fill(0.0);
                    continue;
                };
                let src = &image[(c * g.h + y) * w..][..w];
                if sx == 1 {
                    row[..pw].fill(0.0);
                    row[pw..pw + w].copy_from_slice(src);
                    row[pw + w..].fill(0.0);
                    continue;
                }
                // Phase p, index i: padded column p + sx i, input column p + sx i - pw.
                for (p, phase) in row.chunks_exact_mut(self.phase_len).enumerate() {
                    for (i, v) in phase.iter_mut().enumerate() {
                        *v = (p + sx * i).checked_sub(pw).and_then(|x| src.get(x)).copied().unwrap_or(0.0);
                    }
                }
            }
        }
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

/// The output channel blocks `(first channel, channels)`: as many of the largest of
/// `sizes` (largest first, ending in 1) as fit, then of the next.
fn channel_blocks(co: usize, sizes: &[usize]) -> Vec<(usize, usize)> {
    let mut blocks = Vec::new();
    let mut c0 = 0;
    while c0 < co {
        let cb = sizes.iter().copied().find(|&cb| cb <= co - c0).unwrap_or(1);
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
    convolve_with(isa()?, xs, ws, bs, res, relu, g)
}

/// [`convolve`] on the kernels of `isa`.
///
/// # Panics
/// If this CPU does not run `isa` (one of [`Isa::detected`]).
pub(super) fn convolve_with<T: Real>(
    isa: Isa,
    xs: &[T],
    ws: &[T],
    bs: Option<&[T]>,
    res: Option<&[T]>,
    relu: bool,
    g: &Geom,
) -> Option<Vec<T>> {
    assert!(Isa::detected().contains(&isa), "direct convolution: this CPU does not run {isa:?}");
    if !fits(g, MAX_CO) {
        return None;
    }
    let (xs, ws) = (as_f32(xs)?, as_f32(ws)?);
    let (bs, res) = (bs.map(|b| as_f32(b).expect("f32 bias")), res.map(|r| as_f32(r).expect("f32 residual")));
    Some(into_typed(forward_f32(isa, xs, ws, bs, res, relu, g)))
}

fn forward_f32(isa: Isa, xs: &[f32], ws: &[f32], bs: Option<&[f32]>, res: Option<&[f32]>, relu: bool, g: &Geom) -> Vec<f32> {
    let (n, k) = (g.n(), g.k());
    assert_eq!(ws.len(), g.co * k, "direct convolution: weight of {} values for [{}, {k}]", ws.len(), g.co);
    assert!(
        res.is_none_or(|r| r.len() == g.b * g.co * n),
        "direct convolution: residual of {:?} values for an output [{}, {}, {}, {}]",
        res.map(<[f32]>::len),
        g.b,
        g.co,
        g.ho,
        g.wo
    );
    let blocks = channel_blocks(g.co, isa.block_sizes());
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
    let row_floats = g.ci * (g.w + 2 * g.pad[1]).next_multiple_of(g.stride[1]);
    let max_rows = (BAND_FLOATS / row_floats).saturating_sub(g.kh).div_ceil(g.stride[0]).max(1);
    let tasks = bands(g, max_rows, 4);
    let total = g.b * g.co * n;
    let mut out: Vec<f32> = Vec::with_capacity(total);
    let dst = SharedMut(out.as_mut_ptr());
    tasks.par_iter().for_each(|band| {
        band.filled(g, xs, |scratch, taps| {
            let dst = dst;
            for oy in band.rows.clone() {
                for &(c0, cb) in &blocks {
                    let row =
                        Row { band, taps, oy, c0, weights: &packed[c0 * k..][..cb * k], bias: bs.map(|b| &b[c0..c0 + cb]), res, relu };
                    // SAFETY: the CPU runs `isa` (asserted by `convolve_with`); this task
                    // alone writes output row oy of image b for channels c0..c0 + cb,
                    // inside `out`'s capacity.
                    unsafe {
                        match (isa, cb) {
                            (Isa::Avx512, 8) => forward_row::<8, 2>(g, scratch, &row, dst.0),
                            (Isa::Avx512, 4) => forward_row::<4, 2>(g, scratch, &row, dst.0),
                            (Isa::Avx512, 2) => forward_row::<2, 2>(g, scratch, &row, dst.0),
                            (Isa::Avx512, _) => forward_row::<1, 2>(g, scratch, &row, dst.0),
                            (Isa::Avx2, 6) => avx2::forward_row::<6, 2>(g, scratch, &row, dst.0),
                            (Isa::Avx2, 4) => avx2::forward_row::<4, 2>(g, scratch, &row, dst.0),
                            (Isa::Avx2, 2) => avx2::forward_row::<2, 4>(g, scratch, &row, dst.0),
                            (Isa::Avx2, _) => avx2::forward_row::<1, 4>(g, scratch, &row, dst.0),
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
    /// Each tap's offset in the band ([`Band::taps`]).
    taps: &'a [usize],
    oy: usize,
    c0: usize,
    weights: &'a [f32],
    bias: Option<&'a [f32]>,
    res: Option<&'a [f32]>,
    relu: bool,
}

impl Row<'_> {
    /// Checks the sizes a forward kernel of `cb` channels relies on (packed weights,
    /// taps, band `xp`, residual) and returns where channel `c0`'s output row `oy`
    /// starts in the output; channel `c0 + j`'s follows `j` planes later.
    fn checked_start(&self, g: &Geom, xp: &[f32], cb: usize) -> usize {
        assert!(
            self.weights.len() == cb * g.k() && self.taps.len() == g.k() && xp.len() >= self.band.floats(g),
            "direct convolution: packed weights, taps or band of the wrong size"
        );
        let start = ((self.band.b * g.co + self.c0) * g.ho + self.oy) * g.wo;
        assert!(self.res.is_none_or(|r| r.len() >= start + ((cb - 1) * g.ho + 1) * g.wo), "direct convolution: residual of the wrong size");
        start
    }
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
    let row_start = row.checked_start(g, xp, CB);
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
        let base = xp.as_ptr().wrapping_add(band.row_offset(g, row.oy) + ox);
        for (t, &offset) in row.taps.iter().enumerate() {
            // SAFETY: lane i reads padded input column sx (ox + i) + kx with ox + i <
            // W_out (masked), at most sx (W_out - 1) + kw - 1 < W + 2 pw, of row sy (oy -
            // rows.start) + ky < height of the band: inside the band (`offset` places
            // tap t's (c, ky, kx) and phase). A fully masked vector reads nothing, and its
            // address (which may lie past the band) is formed with wrapping arithmetic.
            // Weights: CB of the CB * K (t < K).
            unsafe {
                let x = base.wrapping_add(offset);
                let w = row.weights.as_ptr().add(t * CB);
                let v: [__m512; PV] = std::array::from_fn(|h| _mm512_maskz_loadu_ps(m[h], x.wrapping_add(16 * h)));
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
    weight_grad_with(isa()?, xs, dy, g)
}

/// [`weight_grad`] on the kernels of `isa`.
///
/// # Panics
/// If this CPU does not run `isa` (one of [`Isa::detected`]).
pub(super) fn weight_grad_with<T: Real>(isa: Isa, xs: &[T], dy: &[T], g: &Geom) -> Option<Vec<T>> {
    assert!(Isa::detected().contains(&isa), "direct weight gradient: this CPU does not run {isa:?}");
    if !fits(g, MAX_CO_WEIGHT_GRAD) {
        return None;
    }
    let (xs, dy) = (as_f32(xs)?, as_f32(dy)?);
    Some(into_typed(weight_grad_f32(isa, xs, dy, g)))
}

fn weight_grad_f32(isa: Isa, xs: &[f32], dy: &[f32], g: &Geom) -> Vec<f32> {
    let (n, k) = (g.n(), g.k());
    assert_eq!(
        dy.len(),
        g.b * g.co * n,
        "direct weight gradient: output gradient of {} values for [{}, {}, {}, {}]",
        dy.len(),
        g.b,
        g.co,
        g.ho,
        g.wo
    );
    let blocks = channel_blocks(g.co, isa.block_sizes());
    // One task per thread suffices (each sums its share of the bands); longer bands cost
    // fewer reductions.
    let tasks = bands(g, (DW_BAND_PIXELS / g.wo).max(1), 1);
    let groups = rayon::current_num_threads().min(tasks.len()).max(1);
    let sums: Vec<Vec<f64>> = (0..groups)
        .into_par_iter()
        .map(|grp| {
            let mut acc = vec![0f64; g.co * k];
            for band in &tasks[grp * tasks.len() / groups..(grp + 1) * tasks.len() / groups] {
                band.filled(g, xs, |scratch, taps| {
                    for &(c0, cb) in &blocks {
                        // SAFETY: the CPU runs `isa` (asserted by `weight_grad_with`).
                        unsafe {
                            match (isa, cb) {
                                (Isa::Avx512, 8) => weight_grad_band::<8>(g, scratch, band, taps, dy, c0, &mut acc),
                                (Isa::Avx512, 4) => weight_grad_band::<4>(g, scratch, band, taps, dy, c0, &mut acc),
                                (Isa::Avx512, 2) => weight_grad_band::<2>(g, scratch, band, taps, dy, c0, &mut acc),
                                (Isa::Avx512, _) => weight_grad_band::<1>(g, scratch, band, taps, dy, c0, &mut acc),
                                (Isa::Avx2, 6) => avx2::weight_grad_band::<6, 2>(g, scratch, band, taps, dy, c0, &mut acc),
                                (Isa::Avx2, 4) => avx2::weight_grad_band::<4, 2>(g, scratch, band, taps, dy, c0, &mut acc),
                                (Isa::Avx2, 2) => avx2::weight_grad_band::<2, 4>(g, scratch, band, taps, dy, c0, &mut acc),
                                (Isa::Avx2, _) => avx2::weight_grad_band::<1, 6>(g, scratch, band, taps, dy, c0, &mut acc),
                            }
                        }
                    }
                });
            }
            acc
        })
        .collect();
    // The groups' sums added in group order (deterministic for a given thread count).
    let total = sums.into_iter().reduce(|mut a, b| {
        a.iter_mut().zip(&b).for_each(|(x, &y)| *x += y);
        a
    });
    total.expect("at least one group").into_iter().map(|v| v as f32).collect()
}

/// Adds the band's share of `dW` for output channels `c0..c0 + CB` onto `acc` (`[C_out,
/// C_in kh kw]`, f64), from the filled band `xp` (its taps' offsets `taps`) and the
/// output gradient `dy`: three taps at a time, each `CB x 3` sums over the band's pixels
/// in registers, then reduced.
///
/// # Safety
/// The CPU has AVX-512F.
#[target_feature(enable = "avx512f")]
unsafe fn weight_grad_band<const CB: usize>(g: &Geom, xp: &[f32], band: &Band, taps: &[usize], dy: &[f32], c0: usize, acc: &mut [f64]) {
    let (n, k) = (g.n(), g.k());
    let dy0 = dy.as_ptr().wrapping_add(band.checked_grad_start(g, xp, taps, dy, c0, CB, acc));
    for t0 in (0..k).step_by(3) {
        // A last group of fewer than three taps repeats its last one (discarded below).
        let group: [usize; 3] = std::array::from_fn(|t| taps[(t0 + t).min(k - 1)]);
        let mut sum = [[_mm512_setzero_ps(); 3]; CB];
        for oy in band.rows.clone() {
            let x = xp.as_ptr().wrapping_add(band.row_offset(g, oy));
            let d = dy0.wrapping_add((oy - band.rows.start) * g.wo);
            for ox in (0..g.wo).step_by(16) {
                let m = lanes(ox, g.wo);
                // SAFETY: the band's reads are the forward's (see `forward_row`), masked
                // to the output row; dY: output row oy of channel c0 + j of image b, inside
                // `dy` (asserted).
                unsafe {
                    let xv: [__m512; 3] = std::array::from_fn(|t| _mm512_maskz_loadu_ps(m, x.wrapping_add(group[t] + ox)));
                    for j in 0..CB {
                        let dv = _mm512_maskz_loadu_ps(m, d.add(j * n + ox));
                        for t in 0..3 {
                            sum[j][t] = _mm512_fmadd_ps(dv, xv[t], sum[j][t]);
                        }
                    }
                }
            }
        }
        for j in 0..CB {
            for t in 0..3 {
                if t0 + t < k {
                    acc[(c0 + j) * k + t0 + t] += _mm512_reduce_add_ps(sum[j][t]) as f64;
                }
            }
        }
    }
}
