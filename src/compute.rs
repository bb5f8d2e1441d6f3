//! How many threads candle's CPU kernels use in a process that plans on several workers.
//!
//! Candle splits each matrix product and each large element-wise op over `RAYON_NUM_THREADS`
//! threads (read on every call; all cores when unset), and its element-wise pool serves one
//! caller at a time. A decision's products are small (≈ 165 × 128 by 128 × 128), so splitting
//! them gains little, and two planning workers that each split theirs over both cores spend the
//! time waiting on each other: 64 simulated UAVs got 85 decisions/s that way and 114 with one
//! kernel thread per worker (docs/benchmarks.md).

/// With more than one planning worker, makes candle's kernels single-threaded, unless the user
/// set `RAYON_NUM_THREADS` (then theirs stands). Call it before the process starts any thread.
pub fn one_kernel_thread_per_worker(workers: usize) {
    if workers > 1 && std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: the callers run this before they start a runtime, a pool or a model, so no
        // other thread exists that could read the environment meanwhile.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    }
}
