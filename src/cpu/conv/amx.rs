//! Intel AMX (Advanced Matrix Extensions) for the bf16 convolution: whether this CPU and
//! OS can run it, the tile configuration, and the microkernel, a block of up to 32 x 32
//! f32 outputs accumulated from bf16 tiles.
//!
//! Written by hand: neither burn-flex's GEMM nor the `gemm` crate has an AMX path, and
//! Rust's AMX intrinsics are not stable, so the tile instructions go through inline
//! assembly (`tileloadd`, `tdpbf16ps`, `tilestored`). Tile registers are invisible to
//! the compiler; only this module touches them, and each kernel call loads its own
//! configuration first (the configuration is per thread).

use std::arch::asm;
use std::sync::OnceLock;

/// Whether the AMX bf16 path can run: the CPU has AMX-TILE, AMX-BF16 and AVX512-BF16
/// (the f32 -> bf16 packing), Linux grants this process the tile data state, and
/// `INDOOR_GEONET_NO_AMX` is unset (or `0`). Checked once per process.
pub(crate) fn available() -> bool {
    static AVAILABLE: OnceLock<bool> = OnceLock::new();
    !crate::switches::Switch::NoAmx.is_set()
        && *AVAILABLE.get_or_init(|| {
            cpu_has_amx()
                && std::is_x86_feature_detected!("avx512f")
                && std::is_x86_feature_detected!("avx512bf16")
                && request_tile_permission()
        })
}

/// CPUID leaf 7: EDX bit 22 (AMX-BF16) and bit 24 (AMX-TILE).
fn cpu_has_amx() -> bool {
    let max_leaf = std::arch::x86_64::__cpuid(0).eax;
    if max_leaf < 7 {
        return false;
    }
    let edx = std::arch::x86_64::__cpuid_count(7, 0).edx;
    edx & (1 << 22) != 0 && edx & (1 << 24) != 0
}

/// Linux hands out the AMX tile data state only on request (`arch_prctl(ARCH_REQ_XCOMP_PERM,
/// XFEATURE_XTILEDATA)`, kernel 5.16 and later); the permission covers every thread of
/// the process. Without it the first tile instruction faults.
#[cfg(target_os = "linux")]
fn request_tile_permission() -> bool {
    const SYS_ARCH_PRCTL: i64 = 158;
    const ARCH_REQ_XCOMP_PERM: i64 = 0x1023;
    const XFEATURE_XTILEDATA: i64 = 18;
    let ret: i64;
    // SAFETY: a plain system call that changes only this process's permitted state
    // components; it clobbers rcx and r11 as every syscall does.
    unsafe {
        asm!("syscall", inlateout("rax") SYS_ARCH_PRCTL => ret, in("rdi") ARCH_REQ_XCOMP_PERM, in("rsi") XFEATURE_XTILEDATA, lateout("rcx") _, lateout("r11") _, options(nostack));
    }
    ret == 0
}

#[cfg(not(target_os = "linux"))]
fn request_tile_permission() -> bool {
    false
}

/// The 64-byte tile configuration of palette 1: eight tiles of 16 rows x 64 bytes
/// (tmm0-3 the f32 accumulators, tmm4-5 rows of the weight, tmm6-7 pixels of the
/// pair-interleaved im2col tile).
#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

const CONFIG: TileConfig = {
    let mut c = TileConfig { palette: 1, start_row: 0, reserved: [0; 14], colsb: [0; 16], rows: [0; 16] };
    let mut t = 0;
    while t < 8 {
        c.colsb[t] = 64;
        c.rows[t] = 16;
        t += 1;
    }
    c
};

/// Row stride of the f32 output block [`block`] writes: 32 floats.
pub(super) const BLOCK: usize = 32;

/// Loads the tile configuration on this thread. Must precede [`block`] on the thread
/// that runs it (each rayon task calls it once); [`release`] ends the tile use.
///
/// # Safety
/// [`available`] must have returned `true`.
pub(super) unsafe fn configure() {
    unsafe { asm!("ldtilecfg [{}]", in(reg) &CONFIG as *const TileConfig, options(nostack, readonly)) };
}

/// Returns the tile state to its initial (unconfigured) state, so that context switches
/// no longer save it.
///
/// # Safety
/// [`available`] must have returned `true`.
pub(super) unsafe fn release() {
    unsafe { asm!("tilerelease", options(nostack, nomem)) };
}

/// `c [16 MB, 16 NB] = a [16 MB, 32 steps] x b [32 steps, 16 NB]` (f32 accumulation of bf16
/// products), `MB, NB` in `1..=2`.
///
/// - `a`: the weight rows, bf16 bits, row `i` at `a + i * a_stride` bytes; `32 steps`
///   columns read per row.
/// - `b`: the im2col tile in pairs: element `(2 q + e, j)` (inner index `2q + e`, pixel
///   `j`) is the bf16 at half `e` of the `u32` at `b + q * b_stride` bytes, column `j`;
///   `16 NB` columns read, `16 steps` pair rows.
/// - `c`: `16 MB` rows of [`BLOCK`] f32, all overwritten (columns `16 NB..` untouched).
///
/// # Safety
/// [`configure`] ran on this thread; every address above is readable (`c` writable).
pub(super) unsafe fn block<const MB: usize, const NB: usize>(
    a: *const u16,
    a_stride: usize,
    b: *const u32,
    b_stride: usize,
    steps: usize,
    c: *mut f32,
) {
    let a1 = a.wrapping_byte_add(16 * a_stride);
    let b1 = b.wrapping_add(16);
    let c_stride = BLOCK * 4;
    // SAFETY: the caller's contract above (tiles configured on this thread, every
    // address readable, `c` writable for MB x NB blocks).
    unsafe {
        asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3", options(nostack, nomem));
        for s in 0..steps {
            // Step s: columns 32 s.. of the weight rows, pair rows 16 s.. of the tile.
            let (a0s, a1s) = (a.wrapping_add(32 * s), a1.wrapping_add(32 * s));
            let (b0s, b1s) = (b.wrapping_byte_add(16 * s * b_stride), b1.wrapping_byte_add(16 * s * b_stride));
            asm!("tileloadd tmm4, [{a} + {sa}*1]", "tileloadd tmm6, [{b} + {sb}*1]", "tdpbf16ps tmm0, tmm4, tmm6", a = in(reg) a0s, sa = in(reg) a_stride, b = in(reg) b0s, sb = in(reg) b_stride, options(nostack, readonly));
            if NB == 2 {
                asm!("tileloadd tmm7, [{b} + {sb}*1]", "tdpbf16ps tmm1, tmm4, tmm7", b = in(reg) b1s, sb = in(reg) b_stride, options(nostack, readonly));
            }
            if MB == 2 {
                asm!("tileloadd tmm5, [{a} + {sa}*1]", "tdpbf16ps tmm2, tmm5, tmm6", a = in(reg) a1s, sa = in(reg) a_stride, options(nostack, readonly));
                if NB == 2 {
                    asm!("tdpbf16ps tmm3, tmm5, tmm7", options(nostack, nomem));
                }
            }
        }
        asm!("tilestored [{c} + {s}*1], tmm0", c = in(reg) c, s = in(reg) c_stride, options(nostack));
        if NB == 2 {
            asm!("tilestored [{c} + {s}*1], tmm1", c = in(reg) c.add(16), s = in(reg) c_stride, options(nostack));
        }
        if MB == 2 {
            asm!("tilestored [{c} + {s}*1], tmm2", c = in(reg) c.add(16 * BLOCK), s = in(reg) c_stride, options(nostack));
            if NB == 2 {
                asm!("tilestored [{c} + {s}*1], tmm3", c = in(reg) c.add(16 * BLOCK + 16), s = in(reg) c_stride, options(nostack));
            }
        }
    }
}
