//! How many threads candle's CPU kernels use, fixed once per process.
//!
//! Candle splits each matrix product and each large element-wise op over `RAYON_NUM_THREADS`
//! threads, and reads that variable on every call; when it is unset it counts the physical
//! cores instead, by parsing `/proc/cpuinfo` — on every matrix product (≈ 5 % of a batch-1
//! decision in `perf`). So the count is written into the variable once, at start-up (rayon's
//! global pool reads the same variable, so it too gets one thread per physical core).
//!
//! With several planning workers the kernels run on one thread each. A decision's products are
//! small (≈ 165 × 128 by 128 × 128), so splitting them gains little, and two workers that each
//! split theirs over both cores spend the time waiting on each other: 64 simulated UAVs got 85
//! decisions/s that way and 114 with one kernel thread per worker (docs/benchmarks.md).

/// Sets `RAYON_NUM_THREADS` for `workers` planning workers: 1 when there are several, candle's
/// own default (the physical cores) otherwise — unless the user set it (then theirs stands).
/// Call it before the process starts any thread.
pub fn set_kernel_threads(workers: usize) {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let threads = if workers > 1 { 1 } else { candle_core::utils::get_num_threads() };
        // SAFETY: the callers run this before they start a runtime, a pool or a model, so no
        // other thread exists that could read the environment meanwhile.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", threads.to_string()) };
    }
}
