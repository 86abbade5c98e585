//! The GEMM call on strided views, the cutting of outputs into cache-sized tiles and
//! the per-thread scratch the im2col tiles are written into.

use super::geom::{Geom, im2col_row};
use crate::cpu::Real;

/// A strided matrix view: element `(i, j)` at `data[i * rs + j * cs]`.
#[derive(Clone, Copy)]
pub(super) struct View<'a, T> {
    pub(super) data: &'a [T],
    pub(super) rs: usize,
    pub(super) cs: usize,
}

impl<'a, T> View<'a, T> {
    pub(super) fn rows(data: &'a [T], row_len: usize) -> Self {
        Self { data, rs: row_len, cs: 1 }
    }
    pub(super) fn transposed(data: &'a [T], row_len: usize) -> Self {
        Self { data, rs: 1, cs: row_len }
    }
    pub(super) fn fits(&self, rows: usize, cols: usize) -> bool {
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
pub(super) unsafe fn matmul_raw<T: Real>(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut T,
    dst_rs: usize,
    accumulate: bool,
    lhs: View<T>,
    rhs: View<T>,
    threads: usize,
) {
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
pub(super) struct SharedMut<T>(pub(super) *mut T);
// SAFETY: only used to hand disjoint parts of one buffer to rayon tasks (see its uses).
unsafe impl<T> Send for SharedMut<T> {}
unsafe impl<T> Sync for SharedMut<T> {}

/// Elements of an im2col tile, sized to stay in the core's L2 cache (2 MiB here) with
/// the GEMM's packed panels.
pub(super) const TILE_ELEMENTS: usize = 1 << 18;

/// How a convolution's output pixels are cut into tasks: (image, block of `tile`
/// pixels) pairs whose im2col tile and output tile fit the L2 cache.
#[derive(Clone, Copy)]
pub(super) struct Tiling {
    pub(super) tile: usize,
    pub(super) per_image: usize,
    pub(super) tasks: usize,
}

impl Tiling {
    /// Fewest output pixels per tile: below this the GEMM's 64-pixel microkernel panels
    /// run part empty, and splitting the GEMM itself across threads serves better.
    const MIN_TILE: usize = 128;

    pub(super) fn new(g: &Geom) -> Self {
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
    pub(super) fn task(&self, t: usize, n: usize) -> (usize, std::ops::Range<usize>) {
        let p0 = t % self.per_image * self.tile;
        (t / self.per_image, p0..(p0 + self.tile).min(n))
    }
}

/// GEMM threads for a product of `flops` run by `tasks` parallel tasks: all of rayon's
/// (0) when there are too few tasks to occupy them and the product is worth splitting.
pub(super) fn inner_threads(tasks: usize, flops: usize) -> usize {
    if tasks < rayon::current_num_threads() && flops >= 1 << 21 { 0 } else { 1 }
}

/// One image's im2col tile over `pixels` in `col` (`K x len`), as a view; the image
/// itself for a pointwise convolution.
pub(super) fn tile_view<'a, T: Real>(image: &'a [T], g: &Geom, pixels: std::ops::Range<usize>, col: &'a mut [T]) -> View<'a, T> {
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
pub(super) fn with_scratch<T: Real, R>(len: usize, f: impl FnOnce(&mut [T]) -> R) -> R {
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
