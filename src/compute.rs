//! How many threads candle's CPU kernels use, fixed once per process.
//!
//! Candle splits each matrix product and each large element-wise op over `RAYON_NUM_THREADS`
//! threads, and reads that variable on every call; when it is unset it counts the physical
//! cores instead, by parsing `/proc/cpuinfo` — on every matrix product (≈ 5 % of a batch-1
//! decision in `perf`). So the count is written into the variable once, at start-up (rayon's
//! global pool reads the same variable).
//!
//! **A process that plans runs the kernels on its planning threads alone**: one kernel thread
//! per planning worker, and more workers for more cores. Splitting a pass over a second thread
//! made every pass slower on the 2-core VM, at every batch size: 4 interleaved rounds of
//! `bench-policy` gave a batch-1 decision of 6.9 ms on one kernel thread against 9.1 ms on
//! two, and a batch-64 full forward 175 against 222 ms (docs/benchmarks.md). The hand-off,
//! the idle workers' spinning and `sched_yield`, and candle's spinning element-wise pool cost
//! more than the second core gives; and two workers that each split theirs over both cores
//! wait on each other (64 simulated UAVs got 85 decisions/s that way, 114 with one kernel
//! thread per worker). Training and data generation keep one thread per core: their work is
//! larger and their parallel loops are their own.

/// For a process that plans: one kernel thread (the planning worker's own), unless the user
/// set `RAYON_NUM_THREADS` (then theirs stands). Call it before the process starts any thread.
pub fn plan_on_one_kernel_thread() {
    set_unless_user_did(1);
}

/// For training and data generation: candle's own default, one kernel thread per physical
/// core, unless the user set `RAYON_NUM_THREADS`. Call it before the process starts any thread.
pub fn kernel_thread_per_core() {
    set_unless_user_did(candle_core::utils::get_num_threads());
}

fn set_unless_user_did(threads: usize) {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: `main` calls this before it starts any runtime, pool or model, so no other
        // thread exists that could read the environment meanwhile.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", threads.to_string()) };
    }
}
