//! The direct kernels on AVX2 with FMA: 8-lane vectors and 16 registers, for CPUs
//! without AVX-512 (see the parent module). A row's last partial block (the forward's
//! 16 or 32 pixels, the weight gradient's 8) is masked (`vmaskmovps`, which neither
//! reads nor faults for masked lanes); the blocks before it use plain unaligned loads
//! and stores.

use std::arch::x86_64::*;

use super::{Band, Row};
use crate::cpu::conv::geom::Geom;

/// Lanes of one vector.
const LANES: usize = 8;

/// The lane mask of a vector of 8 pixels from `ox` in a row of `wo`: all ones for the
/// lanes inside the row.
///
/// # Safety
/// The CPU has AVX2.
#[target_feature(enable = "avx2")]
unsafe fn lanes(ox: usize, wo: usize) -> __m256i {
    let n = wo.saturating_sub(ox).min(LANES) as i32;
    _mm256_cmpgt_epi32(_mm256_set1_epi32(n), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7))
}

/// Eight floats from `p`, the lanes outside `mask` zero (and not read) unless `full`.
///
/// # Safety
/// The CPU has AVX2; the lanes read (all with `full`, else those in `mask`) are valid.
#[target_feature(enable = "avx2")]
unsafe fn load(p: *const f32, mask: __m256i, full: bool) -> __m256 {
    // SAFETY: the caller's promise.
    unsafe { if full { _mm256_loadu_ps(p) } else { _mm256_maskload_ps(p, mask) } }
}

/// The sum of a vector's lanes.
///
/// # Safety
/// The CPU has AVX2.
#[target_feature(enable = "avx2")]
unsafe fn sum_lanes(v: __m256) -> f32 {
    let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
    let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    _mm_cvtss_f32(_mm_add_ss(s, _mm_shuffle_ps::<1>(s, s)))
}

/// The AVX2 twin of the parent's `forward_row`: writes output row `row.oy`, channels
/// `row.c0..row.c0 + CB`, of `dst` (`[B, C_out, H_out, W_out]`) from the filled band
/// `xp`, `8 PV` pixels at a time: the blocks inside the row without masks, the row's
/// last partial block masked ([`forward_block`]). `CB PV` accumulators, `PV` loads and a
/// broadcast must fit 16 registers: 6 x 2 (12 accumulators) does, and hides the fused
/// multiply-add's latency (5 cycles at 2 per cycle on Zen 2 needs at least 10 chains),
/// which the 8 of 4 x 2 did not.
///
/// # Safety
/// The CPU has AVX2 and FMA; `dst` is valid for writes of that row of those channels
/// and no other thread touches them.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn forward_row<const CB: usize, const PV: usize>(g: &Geom, xp: &[f32], row: &Row, dst: *mut f32) {
    let row_start = row.checked_start(g, xp, CB);
    let base = xp.as_ptr().wrapping_add(row.band.row_offset(g, row.oy));
    let full_end = g.wo / (LANES * PV) * (LANES * PV);
    for ox in (0..full_end).step_by(LANES * PV) {
        // SAFETY: the caller's promise; the block lies inside the row.
        unsafe { forward_block::<CB, PV, true>(g, row, base, row_start, ox, dst) };
    }
    if full_end < g.wo {
        // SAFETY: the caller's promise; the masks keep reads and writes inside the row.
        unsafe { forward_block::<CB, PV, false>(g, row, base, row_start, full_end, dst) };
    }
}

/// One block of [`forward_row`]: output pixels `ox..ox + 8 PV` of the row (all inside
/// it where `FULL`, which then needs no lane masks and keeps none in registers; else
/// masked to the row), channels `row.c0..row.c0 + CB`; `base` is the band at the row's
/// first tap, `row_start` where channel `row.c0`'s output row starts.
///
/// # Safety
/// As [`forward_row`]'s; with `FULL`, `ox + 8 PV <= W_out`.
#[target_feature(enable = "avx2,fma")]
unsafe fn forward_block<const CB: usize, const PV: usize, const FULL: bool>(
    g: &Geom,
    row: &Row,
    base: *const f32,
    row_start: usize,
    ox: usize,
    dst: *mut f32,
) {
    // SAFETY: AVX2 (the caller's promise).
    let m: [__m256i; PV] = std::array::from_fn(|h| unsafe { if FULL { _mm256_set1_epi32(-1) } else { lanes(ox + LANES * h, g.wo) } });
    let mut acc = [[_mm256_setzero_ps(); PV]; CB];
    if let Some(bias) = row.bias {
        for j in 0..CB {
            acc[j] = [_mm256_set1_ps(bias[j]); PV];
        }
    }
    let x0 = base.wrapping_add(ox);
    for (t, &offset) in row.taps.iter().enumerate() {
        // SAFETY: as the AVX-512 kernel's reads: lane i reads padded input column sx
        // (ox + i) + kx of band row sy (oy - rows.start) + ky, inside the band for every
        // lane inside the output row (all of them with `FULL`, else the masked ones; a
        // fully masked vector reads nothing, its address formed with wrapping
        // arithmetic). Weights: CB of the CB * K (t < K).
        unsafe {
            let x = x0.wrapping_add(offset);
            let w = row.weights.as_ptr().add(t * CB);
            let v: [__m256; PV] = std::array::from_fn(|h| load(x.wrapping_add(LANES * h), m[h], FULL));
            for j in 0..CB {
                let wv = _mm256_broadcast_ss(&*w.add(j));
                for h in 0..PV {
                    acc[j][h] = _mm256_fmadd_ps(wv, v[h], acc[j][h]);
                }
            }
        }
    }
    for j in 0..CB {
        let at = row_start + j * g.ho * g.wo + ox;
        for h in 0..PV {
            if ox + LANES * h >= g.wo {
                continue;
            }
            let mut v = acc[j][h];
            if let Some(r) = row.res {
                // SAFETY: the lanes read stay within the output row, inside `r`
                // (asserted to span the output).
                v = _mm256_add_ps(v, unsafe { load(r.as_ptr().add(at + LANES * h), m[h], FULL) });
            }
            if row.relu {
                v = _mm256_max_ps(v, _mm256_setzero_ps());
            }
            // SAFETY: the caller's promise; the mask (or a full vector inside the row)
            // keeps the store within the row.
            unsafe {
                let p = dst.add(at + LANES * h);
                if FULL { _mm256_storeu_ps(p, v) } else { _mm256_maskstore_ps(p, m[h], v) }
            }
        }
    }
}

/// The AVX2 twin of the parent's `weight_grad_band`: adds the band's share of `dW` for
/// output channels `c0..c0 + CB` onto `acc` (`[C_out, C_in kh kw]`, f64), `TG` taps at a
/// time. `CB TG` accumulators, `TG` input loads and a gradient load must fit 16
/// registers: 6 x 2, 4 x 2, 2 x 4 and 1 x 6 do (4 x 3, the AVX-512 kernel's shape,
/// spilled three accumulators to the stack and ran no faster than the GEMM). The vectors
/// inside a row run without lane masks, the row's last partial vector masked.
///
/// # Safety
/// The CPU has AVX2 and FMA.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn weight_grad_band<const CB: usize, const TG: usize>(
    g: &Geom,
    xp: &[f32],
    band: &Band,
    taps: &[usize],
    dy: &[f32],
    c0: usize,
    acc: &mut [f64],
) {
    let (n, k) = (g.n(), g.k());
    let dy0 = dy.as_ptr().wrapping_add(band.checked_grad_start(g, xp, taps, dy, c0, CB, acc));
    let full_end = g.wo / LANES * LANES;
    for t0 in (0..k).step_by(TG) {
        // A last group of fewer than TG taps repeats its last one (discarded below).
        let group: [usize; TG] = std::array::from_fn(|t| taps[(t0 + t).min(k - 1)]);
        let mut sum = [[_mm256_setzero_ps(); TG]; CB];
        for oy in band.rows.clone() {
            let x = xp.as_ptr().wrapping_add(band.row_offset(g, oy));
            let d = dy0.wrapping_add((oy - band.rows.start) * g.wo);
            for ox in (0..full_end).step_by(LANES) {
                // SAFETY: the forward's reads (see `forward_row`), all lanes inside the
                // output row; dY: output row oy of channels c0..c0 + CB of image b,
                // inside `dy` (asserted).
                unsafe { grad_vector::<CB, TG, true>(x, d, &group, ox, n, g.wo, &mut sum) };
            }
            if full_end < g.wo {
                // SAFETY: as above, masked to the output row; masked-off lanes load
                // zero, so they add nothing.
                unsafe { grad_vector::<CB, TG, false>(x, d, &group, full_end, n, g.wo, &mut sum) };
            }
        }
        for j in 0..CB {
            for t in 0..TG {
                if t0 + t < k {
                    // SAFETY: AVX2 (the caller's promise).
                    acc[(c0 + j) * k + t0 + t] += f64::from(unsafe { sum_lanes(sum[j][t]) });
                }
            }
        }
    }
}

/// One vector of [`weight_grad_band`]'s sums: `sum[j][t] += dY[c0 + j][ox..ox + 8] x
/// X[group[t] + ox..][..8]`, from the band row `x` and the output-gradient row `d` (its
/// channels `n` apart); all 8 lanes inside the row where `FULL`, else masked to `wo`.
///
/// # Safety
/// The CPU has AVX2 and FMA; the lanes read are inside the band and `dy` (see
/// [`weight_grad_band`]).
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn grad_vector<const CB: usize, const TG: usize, const FULL: bool>(
    x: *const f32,
    d: *const f32,
    group: &[usize; TG],
    ox: usize,
    n: usize,
    wo: usize,
    sum: &mut [[__m256; TG]; CB],
) {
    // SAFETY: the caller's promise.
    unsafe {
        let m = if FULL { _mm256_set1_epi32(-1) } else { lanes(ox, wo) };
        let xv: [__m256; TG] = std::array::from_fn(|t| load(x.wrapping_add(group[t] + ox), m, FULL));
        for j in 0..CB {
            let dv = load(d.wrapping_add(j * n + ox), m, FULL);
            for t in 0..TG {
                sum[j][t] = _mm256_fmadd_ps(dv, xv[t], sum[j][t]);
            }
        }
    }
}
