//! The registry of every `INDOOR_GEONET_*` environment switch: its name, what it does
//! when set, what runs when it is not, and one reading rule for all of them. Each
//! switch selects a replaced or generic path back (for before/after timing and tests)
//! or keeps a default; unset, the fast path runs. `indoor-geonet bench
//! --list-switches` prints this table.

use std::sync::OnceLock;

/// One environment switch of the project.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Switch {
    /// burn's convolution instead of [`crate::cpu::conv`].
    BurnConv,
    /// burn's batch norm instead of [`crate::cpu::batch_norm`] in training mode.
    BurnBn,
    /// burn's add and ReLU after the dedicated batch norm.
    UnfusedBnRelu,
    /// burn's max-pool instead of [`crate::cpu::max_pool`].
    BurnPool,
    /// The im2col + GEMM route for every convolution (no direct AVX-512 kernel).
    NoDirect,
    /// No AMX bf16 convolutions.
    NoAmx,
    /// The photometric error composed from tensor ops instead of [`crate::cpu::photometric`].
    UnfusedPhotometric,
    /// Every dedicated kernel off: burn's generic operations.
    GenericKernels,
    /// glibc's allocator defaults instead of [`crate::cpu::allocator::retain_freed_memory`].
    DefaultMalloc,
    /// `bench` only: burn's Adam instead of the fused one.
    BurnAdam,
    /// `bench` only: the depth-inference cases time the unfolded f32 network.
    BenchNoFold,
}

impl Switch {
    /// Every switch, in declaration order (its discriminant indexes [`Self::is_set`]'s
    /// cache) and the documentation's table's.
    pub const ALL: [Switch; 11] = [
        Switch::BurnConv,
        Switch::BurnBn,
        Switch::UnfusedBnRelu,
        Switch::BurnPool,
        Switch::NoDirect,
        Switch::NoAmx,
        Switch::UnfusedPhotometric,
        Switch::GenericKernels,
        Switch::DefaultMalloc,
        Switch::BurnAdam,
        Switch::BenchNoFold,
    ];

    /// The environment variable's name.
    pub const fn name(self) -> &'static str {
        match self {
            Switch::BurnConv => "INDOOR_GEONET_BURN_CONV",
            Switch::BurnBn => "INDOOR_GEONET_BURN_BN",
            Switch::UnfusedBnRelu => "INDOOR_GEONET_UNFUSED_BN_RELU",
            Switch::BurnPool => "INDOOR_GEONET_BURN_POOL",
            Switch::NoDirect => "INDOOR_GEONET_NO_DIRECT",
            Switch::NoAmx => "INDOOR_GEONET_NO_AMX",
            Switch::UnfusedPhotometric => "INDOOR_GEONET_UNFUSED_PHOTOMETRIC",
            Switch::GenericKernels => "INDOOR_GEONET_GENERIC_KERNELS",
            Switch::DefaultMalloc => "INDOOR_GEONET_DEFAULT_MALLOC",
            Switch::BurnAdam => "INDOOR_GEONET_BURN_ADAM",
            Switch::BenchNoFold => "INDOOR_GEONET_BENCH_NO_FOLD",
        }
    }

    /// What runs when the switch is set.
    pub const fn when_set(self) -> &'static str {
        match self {
            Switch::BurnConv => "burn's convolution instead of the dedicated ones (cpu::conv, cpu::depthwise)",
            Switch::BurnBn => "burn's batch norm instead of the dedicated training-mode one (cpu::batch_norm)",
            Switch::UnfusedBnRelu => "burn's add and ReLU after the dedicated batch norm",
            Switch::BurnPool => "burn's max-pool instead of the dedicated one (cpu::max_pool)",
            Switch::NoDirect => "the im2col + GEMM route for every convolution",
            Switch::NoAmx => "no AMX: --precision bf16 runs in f32 on the bf16-rounded weights (slower than f32), and says so",
            Switch::UnfusedPhotometric => "the photometric error composed from tensor ops",
            Switch::GenericKernels => {
                "every dedicated kernel off: burn's generic sampling, mean filter, photometric error, convolution, batch norm, max-pool and upsampling"
            }
            Switch::DefaultMalloc => "glibc's allocator defaults",
            Switch::BurnAdam => "bench only: burn's Adam",
            Switch::BenchNoFold => "bench only: the depth_infer_* cases time the unfolded f32 network",
        }
    }

    /// What runs when it is not (the default).
    pub const fn unset(self) -> &'static str {
        match self {
            Switch::BurnConv => {
                "the dedicated convolution where it applies (flex device, f32 or f64, one group, no dilation, symmetric padding), \
                 and the depthwise one for depthwise convolutions (any padding)"
            }
            Switch::BurnBn => "the dedicated batch norm in training mode on the CPU",
            Switch::UnfusedBnRelu => "batch norm, residual add and ReLU in one pass",
            Switch::BurnPool => "the dedicated max-pool",
            Switch::NoDirect => "the direct convolution for layers with few channels, on CPUs with AVX-512F or AVX2 and FMA",
            Switch::NoAmx => "AMX bf16 convolutions where the CPU has AMX-TILE, AMX-BF16 and AVX512-BF16 and Linux grants the tile state",
            Switch::UnfusedPhotometric => "the fused photometric error (cpu::photometric)",
            Switch::GenericKernels => "the dedicated kernels where supported",
            Switch::DefaultMalloc => {
                "the binary keeps freed memory (mmap off, no trimming, the heap grown in 64 MiB steps), unless glibc's own MALLOC_* variables are set"
            }
            Switch::BurnAdam => "the fused Adam (train::FusedAdam)",
            Switch::BenchNoFold => "batch norm folded (and bf16 weights for the _bf16 cases), as predict runs it",
        }
    }

    /// Whether the switch is set: the variable exists and is not `0` (the one rule for
    /// every switch). Read once per process.
    pub fn is_set(self) -> bool {
        static READ: [OnceLock<bool>; Switch::ALL.len()] = [const { OnceLock::new() }; Switch::ALL.len()];
        *READ[self as usize].get_or_init(|| value_sets(std::env::var_os(self.name()).as_deref()))
    }
}

/// The reading rule: set when present with any value but `0`.
pub fn value_sets(value: Option<&std::ffi::OsStr>) -> bool {
    value.is_some_and(|v| v != "0")
}

/// The registry as a plain-text table, one switch a line.
pub fn switch_table() -> String {
    let mut t = String::from("Set means present with any value but 0. Unset, the default runs.\n\n");
    for s in Switch::ALL {
        t.push_str(&format!("{}\n  set:   {}\n  unset: {}\n", s.name(), s.when_set(), s.unset()));
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_rule_and_unique_names() {
        assert!(!value_sets(None));
        assert!(!value_sets(Some("0".as_ref())));
        assert!(value_sets(Some("1".as_ref())) && value_sets(Some("yes".as_ref())) && value_sets(Some("".as_ref())));
        assert!(Switch::ALL.iter().enumerate().all(|(k, s)| *s as usize == k), "ALL lists the switches in declaration order");
        let mut names: Vec<&str> = Switch::ALL.iter().map(|s| s.name()).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), Switch::ALL.len());
        assert!(Switch::ALL.iter().all(|s| s.name().starts_with("INDOOR_GEONET_") && !s.when_set().is_empty() && !s.unset().is_empty()));
        let table = switch_table();
        assert!(Switch::ALL.iter().all(|s| table.contains(s.name())));
    }
}
