//! The allocator policy (`indoor_geonet::allocator`): after it is applied, memory a
//! large tensor freed is reused by the next one without the operating system faulting
//! fresh pages in. Alone in its test binary because page-fault counts are per process,
//! and without the test harness (`harness = false`) so that it runs on the main thread:
//! glibc serves a worker thread's blocks larger than its arena's 64 MiB heaps with
//! `mmap` whatever the policy (the training step allocates its tensors on the calling
//! thread).

/// This process's minor page faults so far (field 10 of `/proc/self/stat`).
fn minor_faults() -> u64 {
    let stat = std::fs::read_to_string("/proc/self/stat").expect("/proc/self/stat");
    // The command name (field 2) is parenthesised and may hold spaces: count from after it.
    let after_name = &stat[stat.rfind(')').expect("stat has a command name") + 2..];
    after_name.split_whitespace().nth(7).expect("stat has a minflt field").parse().expect("minflt is a number")
}

/// Faults taken while allocating and writing `bytes` bytes, then freeing them.
fn faults_for_buffer(bytes: usize) -> u64 {
    let before = minor_faults();
    let buffer = std::hint::black_box(vec![1u8; bytes]);
    assert_eq!(buffer[bytes - 1], 1);
    drop(buffer);
    minor_faults() - before
}

fn main() {
    freed_large_buffers_are_reused_without_page_faults();
    println!("test freed_large_buffers_are_reused_without_page_faults ... ok");
}

fn freed_large_buffers_are_reused_without_page_faults() {
    if !cfg!(all(target_os = "linux", target_env = "gnu")) {
        eprintln!("skipped: the allocator policy applies to glibc Linux only");
        return;
    }
    if !indoor_geonet::cpu::allocator::retain_freed_memory() {
        eprintln!("skipped: {} or glibc's own MALLOC_* variables are set", indoor_geonet::cpu::allocator::KEEP_DEFAULTS_ENV);
        return;
    }
    let bytes = 256 << 20; // well above glibc's largest mmap threshold (32 MiB)
    let first = faults_for_buffer(bytes);
    let pages = (bytes / 4096) as u64;
    assert!(first >= pages / 2, "the first buffer faults its pages in: {first} faults for {pages} pages");
    for round in 0..3 {
        let again = faults_for_buffer(bytes);
        assert!(again < pages / 20, "round {round}: the freed buffer was reused: {again} faults (first use: {first})");
    }
}
