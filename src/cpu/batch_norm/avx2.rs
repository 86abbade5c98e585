//! The batch-norm backward's per-channel sums on AVX2, f32: the same f64 lanes, in the
//! same order, with the same operations as the generic `plane_sums` (so the results are
//! equal bit for bit), eight values per step.
//!
//! Written by hand because the generic loop with the ReLU mask compiled to scalar code
//! (a conversion and a branch on the mask bit per value): it was 7% of the tiny
//! network's training step (perf), five times the forward statistics' pass.

use std::arch::x86_64::*;

use super::LANES;

/// Whether this CPU runs [`backward_plane_sums`].
pub(super) fn available() -> bool {
    std::is_x86_feature_detected!("avx2")
}

/// Adds one plane's `(Σ g, Σ g (x - mean))` onto `acc` lane by lane, where `g` is `dy`,
/// or `dy` where `relu_out > 0` and `0` elsewhere when `relu_out` is given: value `8 j +
/// l` into lane `l`, the values after the last full block of eight into lane 0, each
/// product `f64(g) (f64(x) - mean)` rounded before it is added (no fused multiply-add),
/// as the generic sums do.
///
/// # Safety
/// The CPU has AVX2 ([`available`]).
///
/// # Panics
/// If `dy` or `relu_out` is shorter than `x`.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn backward_plane_sums(x: &[f32], dy: &[f32], relu_out: Option<&[f32]>, mean: f64, acc: &mut [[f64; LANES]; 2]) {
    let n = x.len();
    let (dy, relu_out) = (&dy[..n], relu_out.map(|o| &o[..n]));
    let full = n / LANES * LANES;
    let m = _mm256_set1_pd(mean);
    // SAFETY: `acc` rows hold 8 f64 each: two 4-lane halves.
    let (mut sa_lo, mut sa_hi, mut sb_lo, mut sb_hi) = unsafe {
        (
            _mm256_loadu_pd(acc[0].as_ptr()),
            _mm256_loadu_pd(acc[0].as_ptr().add(4)),
            _mm256_loadu_pd(acc[1].as_ptr()),
            _mm256_loadu_pd(acc[1].as_ptr().add(4)),
        )
    };
    for j in (0..full).step_by(LANES) {
        // SAFETY: j + 8 <= full <= n, the length of all three slices.
        let (v, g) = unsafe {
            let v = _mm256_loadu_ps(x.as_ptr().add(j));
            let mut g = _mm256_loadu_ps(dy.as_ptr().add(j));
            if let Some(o) = relu_out {
                // `o > 0` (false for NaN), as the generic mask: +0 where it fails.
                let keep = _mm256_cmp_ps::<_CMP_GT_OQ>(_mm256_loadu_ps(o.as_ptr().add(j)), _mm256_setzero_ps());
                g = _mm256_and_ps(g, keep);
            }
            (v, g)
        };
        let (g_lo, g_hi) = (_mm256_cvtps_pd(_mm256_castps256_ps128(g)), _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(g)));
        let (v_lo, v_hi) = (_mm256_cvtps_pd(_mm256_castps256_ps128(v)), _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(v)));
        sa_lo = _mm256_add_pd(sa_lo, g_lo);
        sa_hi = _mm256_add_pd(sa_hi, g_hi);
        sb_lo = _mm256_add_pd(sb_lo, _mm256_mul_pd(g_lo, _mm256_sub_pd(v_lo, m)));
        sb_hi = _mm256_add_pd(sb_hi, _mm256_mul_pd(g_hi, _mm256_sub_pd(v_hi, m)));
    }
    // SAFETY: as the loads above.
    unsafe {
        _mm256_storeu_pd(acc[0].as_mut_ptr(), sa_lo);
        _mm256_storeu_pd(acc[0].as_mut_ptr().add(4), sa_hi);
        _mm256_storeu_pd(acc[1].as_mut_ptr(), sb_lo);
        _mm256_storeu_pd(acc[1].as_mut_ptr().add(4), sb_hi);
    }
    // The tail through the generic path's own mask and terms.
    for j in full..n {
        let g = relu_out.map_or(dy[j], |o| super::relu_masked(dy[j], o[j]));
        let (a, b) = super::backward_terms(g, x[j], mean);
        acc[0][0] += a;
        acc[1][0] += b;
    }
}
