//! The process's memory-allocator policy for training and inference: keep freed memory
//! for reuse instead of handing it back to the operating system.
//!
//! A training step allocates and frees the same few gigabytes of activations and
//! gradients every step (ResNet-50, batch 4, five frames: about 2.9 GiB at its peak).
//! glibc's malloc serves blocks above its mmap threshold (at most 32 MiB) with fresh
//! `mmap` pages and returns them on `free`, so every step page-faults every large
//! tensor in again and the kernel zeroes each page (perf: 15% of the ResNet-50 step's
//! CPU time in `clear_page_erms`, 1.6 million page faults in four steps). With mmap
//! disabled for blocks and trimming off, the heap grows once to the peak and later steps
//! reuse it: the step took 4-21% less time in A/B runs at the same peak memory (the
//! less once the training batch norm stopped zero-filling its buffers).
//!
//! Written against glibc's `mallopt` (through `libc`) because no allocator crate is
//! available offline here and the policy is three settings of the system allocator.

/// Environment variable that keeps glibc's default policy (set to anything but `0`),
/// for before/after timing: [`crate::switches::Switch::DefaultMalloc`].
pub const KEEP_DEFAULTS_ENV: &str = crate::switches::Switch::DefaultMalloc.name();

/// glibc's own environment variables for the settings changed here: when the user set
/// any of them, theirs stand and nothing is changed.
const GLIBC_SETTINGS_ENV: [&str; 4] = ["MALLOC_MMAP_MAX_", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_"];

/// Heap growth beyond each request, in bytes: fewer `brk` calls while the heap grows
/// to its peak (address space only; pages are committed when touched).
const TOP_PAD_BYTES: i32 = 64 << 20;

/// Makes the process keep freed memory for reuse (see the module doc): blocks are no
/// longer served by `mmap`, the heap is never trimmed, and it grows in 64 MiB steps.
/// Call once at start-up, before the work starts; the `indoor-geonet` binary does.
/// Returns whether the policy was applied: `false` off glibc Linux, where
/// [`KEEP_DEFAULTS_ENV`] is set, or where the user set glibc's own `MALLOC_*` variables.
/// Memory the process freed stays counted in its resident size until it exits.
pub fn retain_freed_memory() -> bool {
    if crate::switches::Switch::DefaultMalloc.is_set() || GLIBC_SETTINGS_ENV.iter().any(|name| std::env::var_os(name).is_some()) {
        return false;
    }
    apply()
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn apply() -> bool {
    // SAFETY: mallopt only changes the allocator's parameters; it is thread-safe in
    // glibc and takes effect for later allocations.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0) == 1
            && libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX) == 1
            && libc::mallopt(libc::M_TOP_PAD, TOP_PAD_BYTES) == 1
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn apply() -> bool {
    false
}
