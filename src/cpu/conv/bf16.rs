//! The bf16 inference convolution on AMX: f32 input, bf16 weight, f32 accumulation and
//! output, the same fused epilogue (bias, residual, ReLU) as the f32 kernel.
//!
//! Per task (an image's block of output pixels and a range of output channels): the
//! im2col tile is built row by row as in the f32 kernel, rounded to bf16 (nearest even,
//! AVX512-BF16) and interleaved in pairs of inner rows, the layout AMX's `tdpbf16ps`
//! reads; the weight `[C_out, C_in kh kw]` is read in place when its sizes are multiples
//! of the tiles (16 rows, 32 columns), else copied once per call into a zero-padded
//! matrix. Blocks of 32 x 32 outputs accumulate in tile registers over the whole inner
//! dimension, then pass through the epilogue into the NCHW output.

use std::borrow::Cow;

use rayon::prelude::*;

use super::amx;
use super::geom::{Geom, im2col_row};
use super::tiles::{SharedMut, with_scratch};

/// Bytes of a task's pair-interleaved im2col tile, sized for the L2 cache beside the
/// weight rows it meets.
const TILE_BYTES: usize = 1 << 20;

/// Pixels per panel of the pair tile: a panel holds all `K / 2` pair rows of 32 pixels
/// contiguously, so that a tile load reads 16 consecutive 128-byte rows (a stride of
/// the whole tile's width would put every row of a load in the same L1 sets).
const PANEL: usize = 32;

/// The convolution of `g` with bf16 weights `ws` (bits, `[C_out, C_in kh kw]`):
/// `relu?(x * w + bias + residual)`, `[B, C_out, H_out, W_out]` row-major f32.
///
/// # Panics
/// Where [`amx::available`] is false (callers check it).
pub(super) fn convolve_bf16(xs: &[f32], ws: &[u16], bs: &[f32], res: Option<&[f32]>, relu: bool, g: &Geom) -> Vec<f32> {
    assert!(amx::available(), "conv2d_bf16: this CPU or OS has no AMX bf16 support");
    let (n, k) = (g.n(), g.k());
    assert_eq!(ws.len(), g.co * k, "conv2d_bf16: weight of {} values for [{}, {k}]", ws.len(), g.co);
    assert!(bs.len() == g.co && res.is_none_or(|r| r.len() == g.b * g.co * n), "conv2d_bf16: bias or residual of the wrong size");
    let (k_pad, m_pad) = (k.next_multiple_of(32), g.co.next_multiple_of(16));
    let a: Cow<[u16]> = if (k_pad, m_pad) == (k, g.co) {
        Cow::Borrowed(ws)
    } else {
        let mut a = vec![0u16; m_pad * k_pad];
        a.chunks_mut(k_pad).zip(ws.chunks(k)).for_each(|(dst, src)| dst[..k].copy_from_slice(src));
        Cow::Owned(a)
    };
    let plan = Plan::new(g, k_pad, m_pad);
    let total = g.b * g.co * n;
    let mut out: Vec<f32> = Vec::with_capacity(total);
    let dst = SharedMut(out.as_mut_ptr());
    (0..plan.tasks()).into_par_iter().for_each(|t| {
        let (b, pixels, rows) = plan.task(t, n);
        let (len_pad, panel) = (pixels.len().next_multiple_of(16), k_pad / 2 * PANEL);
        let pair_len = len_pad.div_ceil(PANEL) * panel;
        // The pair tile (panels of k_pad / 2 rows of PANEL u32) and two f32 im2col rows.
        with_scratch::<f32, _>(pair_len + 2 * len_pad, |scratch| {
            let (pairs, rows_f32) = scratch.split_at_mut(pair_len);
            let pairs: &mut [u32] = bytemuck::cast_slice_mut(pairs);
            pack_tile(&xs[b * g.image_len()..][..g.image_len()], g, pixels.clone(), pairs, [len_pad, panel], rows_f32);
            let dst = dst;
            // SAFETY: AMX is available (asserted above); the tile pointers stay inside
            // `a` (rows < m_pad, k_pad columns) and `pairs` (k_pad / 2 rows of one panel,
            // up to PANEL columns); this task alone writes channels `rows` (clipped to C_out) of
            // pixels `pixels` of image b, within `out`'s capacity.
            unsafe {
                amx::configure();
                let mut c = Block([0f32; 32 * amx::BLOCK]);
                for m0 in rows.clone().step_by(32) {
                    let mb = (rows.end - m0).min(32);
                    for j0 in (0..len_pad).step_by(32) {
                        let nb = (len_pad - j0).min(32);
                        let (ap, bp, cp) = (a.as_ptr().add(m0 * k_pad), pairs.as_ptr().add(j0 / PANEL * panel), c.0.as_mut_ptr());
                        let (sa, sb, steps) = (k_pad * 2, PANEL * 4, k_pad / 32);
                        match (mb > 16, nb > 16) {
                            (true, true) => amx::block::<2, 2>(ap, sa, bp, sb, steps, cp),
                            (true, false) => amx::block::<2, 1>(ap, sa, bp, sb, steps, cp),
                            (false, true) => amx::block::<1, 2>(ap, sa, bp, sb, steps, cp),
                            (false, false) => amx::block::<1, 1>(ap, sa, bp, sb, steps, cp),
                        }
                        let cols = nb.min(pixels.len().saturating_sub(j0));
                        for i in 0..mb.min(g.co.saturating_sub(m0)) {
                            let ch = m0 + i;
                            let at = (b * g.co + ch) * n + pixels.start + j0;
                            let acc = &c.0[i * amx::BLOCK..][..cols];
                            let out_row = std::slice::from_raw_parts_mut(dst.0.add(at), cols);
                            epilogue(acc, bs[ch], res.map(|r| &r[at..at + cols]), relu, out_row);
                        }
                    }
                }
                amx::release();
            }
        });
    });
    // SAFETY: the tasks cover every (image, channel, pixel) once.
    unsafe { out.set_len(total) };
    out
}

/// A 64-byte aligned output block (tile stores are faster aligned).
#[repr(C, align(64))]
struct Block([f32; 32 * amx::BLOCK]);

/// `out = relu?(acc + bias + residual)`. The ReLU is a select, not a branch.
fn epilogue(acc: &[f32], bias: f32, res: Option<&[f32]>, relu: bool, out: &mut [f32]) {
    let act = |v: f32| if relu && v < 0.0 { 0.0 } else { v };
    match res {
        Some(r) => out.iter_mut().zip(acc.iter().zip(r)).for_each(|(o, (&a, &r))| *o = act(a + bias + r)),
        None => out.iter_mut().zip(acc).for_each(|(o, &a)| *o = act(a + bias)),
    }
}

/// How the output is cut into tasks: blocks of `tile` pixels of one image (the pair tile
/// within [`TILE_BYTES`]), and, when that leaves fewer than two tasks per thread (deep
/// layers at batch 1), ranges of output channels too.
struct Plan {
    tile: usize,
    per_image: usize,
    images: usize,
    row_chunks: usize,
    m_pad: usize,
}

impl Plan {
    fn new(g: &Geom, k_pad: usize, m_pad: usize) -> Self {
        let n = g.n().max(1);
        let largest = (TILE_BYTES / (2 * k_pad)).max(32) / 32 * 32;
        let wanted = 2 * rayon::current_num_threads();
        let for_threads = wanted.div_ceil(g.b.max(1)).min(n / 64).max(1);
        let per_image = n.div_ceil(largest).max(for_threads);
        let tile = n.div_ceil(per_image).next_multiple_of(32).min(n.next_multiple_of(16));
        let per_image = n.div_ceil(tile);
        let row_chunks = wanted.div_ceil(g.b * per_image).min(m_pad / 32).max(1);
        Self { tile, per_image, images: g.b, row_chunks, m_pad }
    }

    fn tasks(&self) -> usize {
        self.images * self.per_image * self.row_chunks
    }

    /// Task `t`: its image, output pixels and output channels (a multiple of 32 wide
    /// but for the last, within `0..m_pad`).
    fn task(&self, t: usize, n: usize) -> (usize, std::ops::Range<usize>, std::ops::Range<usize>) {
        let (chunk, t) = (t % self.row_chunks, t / self.row_chunks);
        let p0 = t % self.per_image * self.tile;
        let blocks = self.m_pad.div_ceil(32);
        let rows = (chunk * blocks / self.row_chunks * 32).min(self.m_pad)..((chunk + 1) * blocks / self.row_chunks * 32).min(self.m_pad);
        (t / self.per_image, p0..(p0 + self.tile).min(n), rows)
    }
}

/// Writes image `x`'s im2col tile over `pixels` as bf16 pairs in panels of [`PANEL`]
/// pixels: pixel `j` of pair row `q` (inner rows `2q` in the low half, `2q + 1` in the
/// high half) at `pairs[j / PANEL * (K_pad / 2) * PANEL + q * PANEL + j % PANEL]`, zero
/// beyond the K rows and the tile's pixels (up to `len_pad`); `panel` = `(K_pad / 2)
/// PANEL`. `rows` is scratch for two f32 im2col rows.
fn pack_tile(x: &[f32], g: &Geom, pixels: std::ops::Range<usize>, pairs: &mut [u32], [len_pad, panel]: [usize; 2], rows: &mut [f32]) {
    let (k, len, n) = (g.k(), pixels.len(), g.n());
    let (r0, r1) = rows.split_at_mut(len_pad);
    for q in 0..panel / PANEL {
        let (lo, hi) = if g.pointwise() {
            // The image's channel rows are the im2col rows: packed from where they are.
            let row = |r: usize| (r < k).then(|| &x[r * n + pixels.start..][..len]);
            (row(2 * q), row(2 * q + 1))
        } else {
            let row = |r: usize, buf: &'_ mut [f32]| (r < k).then(|| im2col_row(x, g, r, pixels.clone(), &mut buf[..len]));
            let (has0, has1) = (row(2 * q, r0).is_some(), row(2 * q + 1, r1).is_some());
            (has0.then_some(&r0[..len]), has1.then_some(&r1[..len]))
        };
        // SAFETY: `available()` (checked by the caller) includes AVX-512F and AVX512-BF16.
        unsafe { pack_pairs(lo, hi, &mut pairs[q * PANEL..], panel, len_pad) };
    }
}

/// `dst[j / PANEL * panel + j % PANEL] = bf16(lo[j]) | bf16(hi[j]) << 16` for `j <
/// len_pad` (round to nearest even; a missing row reads as zeros, so do pixels from
/// `lo.len()` on).
///
/// # Safety
/// The CPU has AVX-512F and AVX512-BF16.
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn pack_pairs(lo: Option<&[f32]>, hi: Option<&[f32]>, dst: &mut [u32], panel: usize, len_pad: usize) {
    use std::arch::x86_64::*;
    let len = lo.or(hi).map_or(0, <[f32]>::len);
    let half = |src: Option<&[f32]>, j: usize, mask: __mmask16| -> __m512i {
        match src {
            // SAFETY: the mask keeps the load within `src` (lanes from `len` on off).
            Some(s) => unsafe {
                _mm512_cvtepu16_epi32(std::mem::transmute::<__m256bh, __m256i>(_mm512_cvtneps_pbh(_mm512_maskz_loadu_ps(
                    mask,
                    s.as_ptr().wrapping_add(j),
                ))))
            },
            None => _mm512_setzero_si512(),
        }
    };
    for j in (0..len_pad).step_by(16) {
        let lanes = len.saturating_sub(j).min(16);
        let mask: __mmask16 = if lanes == 16 { 0xffff } else { (1u16 << lanes) - 1 };
        let v = _mm512_or_si512(half(lo, j, mask), _mm512_slli_epi32(half(hi, j, mask), 16));
        let at = j / PANEL * panel + j % PANEL;
        assert!(at + 16 <= dst.len(), "pack_pairs: panel write past the tile");
        // SAFETY: 16 u32 from `at` lie within `dst` (asserted).
        unsafe { _mm512_storeu_si512(dst.as_mut_ptr().add(at).cast(), v) };
    }
}
