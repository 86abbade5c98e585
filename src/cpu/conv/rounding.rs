//! bf16 products for mixed-precision training: the convolutions' operands rounded to
//! bf16 and kept as f32 values, so that every product the f32 kernels form is the exact
//! product of two bf16 numbers (8-bit significands: exact in f32) and only the
//! accumulation is f32, the arithmetic of AMX's `tdpbf16ps` and of PyTorch's CPU bf16
//! autocast (up to the order of the sums).

use std::cell::Cell;

use burn::backend::flex::{FlexTensor, Layout};
use burn::backend::{Bytes, DType};
use rayon::prelude::*;

use crate::cpu::slice;

thread_local! {
    static BF16_PRODUCTS: Cell<bool> = const { Cell::new(false) };
}

/// Runs `f` with this thread's f32 convolutions on the CPU kernels forming their
/// products in bf16 (`bf16`) or in f32 (`!bf16`), then restores the setting, also when
/// `f` panics. Under bf16 the forward rounds its input and weight, the backward its
/// output gradient, each to the nearest bf16 (ties to even); sums, biases, the batch
/// norms and everything outside the convolutions stay f32, and gradients pass the
/// rounding unchanged (a cast's gradient), reaching f32 weights. The choice is recorded
/// with each convolution of an autodiff graph, so a backward run outside `f` keeps it.
/// f64 tensors and other backends are not affected.
pub fn with_bf16_products<R>(bf16: bool, f: impl FnOnce() -> R) -> R {
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            BF16_PRODUCTS.with(|c| c.set(self.0));
        }
    }
    let _restore = Restore(BF16_PRODUCTS.with(|c| c.replace(bf16)));
    f()
}

/// Whether [`with_bf16_products`] asks for bf16 products on this thread.
pub(super) fn bf16_products() -> bool {
    BF16_PRODUCTS.with(Cell::get)
}

/// f32 `t` with every value rounded to the nearest bf16 (ties to even; NaN stays NaN,
/// infinities and values beyond bf16's range become infinite), still f32.
///
/// # Panics
/// Where `t` is not f32 (the callers ask for bf16 products on f32 convolutions only).
pub(super) fn rounded_to_bf16(t: FlexTensor) -> FlexTensor {
    assert_eq!(t.dtype(), DType::F32, "rounded_to_bf16: an f32 tensor expected");
    let t = t.to_contiguous();
    let values: Vec<f32> = slice::<f32>(&t).par_iter().with_min_len(1 << 14).map(|&v| round_bf16(v)).collect();
    FlexTensor::new(Bytes::from_elems(values), Layout::contiguous(t.layout().shape().clone()), DType::F32)
}

/// `v` rounded to the nearest bf16 (the `half` crate's conversion), as f32.
fn round_bf16(v: f32) -> f32 {
    burn::tensor::bf16::from_f32(v).to_f32()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounding_keeps_bf16_values_and_ties_to_even() {
        // 1 + 2^-8 lies halfway between bf16's 1 and 1 + 2^-7: ties to even (1).
        assert_eq!(round_bf16(1.0 + 2f32.powi(-8)), 1.0);
        // 1 + 3 * 2^-8 lies halfway between 1 + 2^-7 and 1 + 2^-6: ties to even (the latter).
        assert_eq!(round_bf16(1.0 + 3.0 * 2f32.powi(-8)), 1.0 + 2f32.powi(-6));
        assert_eq!(round_bf16(1.0 + 2f32.powi(-8) + 2f32.powi(-20)), 1.0 + 2f32.powi(-7));
        for v in [0.0, -0.0, 1.5, -3.0e-3, 1.0e30, f32::INFINITY] {
            let r = round_bf16(v);
            assert_eq!(r.to_bits() & 0xffff, 0, "{v} -> {r}");
            assert_eq!(round_bf16(r), r);
        }
        assert!(round_bf16(f32::NAN).is_nan());
        // The relative error is at most bf16's unit roundoff, 2^-8.
        for i in 1..1000 {
            let v = (i as f32 * 0.7351).sin() * 10f32.powi(i % 7 - 3);
            assert!((round_bf16(v) - v).abs() <= v.abs() * 2f32.powi(-8), "{v}");
        }
    }

    #[test]
    fn the_setting_is_scoped_and_restored_after_a_panic() {
        assert!(!bf16_products());
        with_bf16_products(true, || {
            assert!(bf16_products());
            with_bf16_products(false, || assert!(!bf16_products()));
            assert!(bf16_products());
        });
        assert!(!bf16_products());
        let caught = std::panic::catch_unwind(|| with_bf16_products(true, || panic!("inside")));
        assert!(caught.is_err());
        assert!(!bf16_products());
    }
}
