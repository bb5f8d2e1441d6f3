//! Batches plan requests from many UAVs into policy calls, on one or more planning workers.
//!
//! Callers (the Zenoh queryable, or the evaluation harness in-process) hand a request to the
//! batcher and await its answer. A dispatcher thread waits for an idle worker, then takes the
//! first waiting request and everything already queued, waiting at most `max_wait` for more,
//! up to `max_batch`, and gives the batch to that worker, which answers it with one
//! [`PlanService::handle_batch`]. Requests that arrive while the workers are busy form the
//! next batches, so under load batches fill without any wait (`max_wait_ms = 0`, the default,
//! adds no latency to a lone UAV). `max_batch = 1` turns batching off; `workers` > 1 plans
//! that many batches at once (one per core: a decision's small matrix products do not spread
//! well over cores, separate decisions do).
//!
//! Waiting requests are taken oldest first, or newest first when the backlog cannot all be
//! answered in time (adaptive LIFO), and one that cannot be answered within its
//! deadline — its edge went away, or the time it has waited plus the time planning it would
//! take (a running average of the cost per request) passes the deadline — is shed before
//! planning with an `overloaded` reply: the edge hovers and retries with a fresh observation,
//! and planning the doomed one would only make everyone else late too. Under overload the
//! cloud thus keeps answering fresh requests quickly at its capacity, instead of answering
//! every request just before (or after) its edge gives up.

use super::metrics::ServeMetrics;
use super::service::{Answer, PlanService};
use dreamfly_proto::{ErrorCode, ErrorReply, PROTOCOL_VERSION, PlanError, PlanReply, PlanRequest, Planner};
use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, channel};
use std::time::{Duration, Instant};
use tokio::sync::oneshot;

/// How requests are batched and how many batches are planned at once.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatchConfig {
    /// Requests per policy call at most; 1 turns batching off.
    pub max_batch: usize,
    /// How long, in ms, a batch waits at most for more requests after its first; 0 takes only
    /// those already queued.
    pub max_wait_ms: f64,
    /// Batches planned at once (threads calling the policy).
    #[serde(default = "one")]
    pub workers: usize,
}

fn one() -> usize {
    1
}

impl Default for BatchConfig {
    /// Batching off, one worker.
    fn default() -> Self {
        BatchConfig { max_batch: 1, max_wait_ms: 0.0, workers: 1 }
    }
}

struct Job {
    req: PlanRequest,
    arrived: Instant,
    answer: oneshot::Sender<Answer>,
}

/// A handle to the dispatcher; cloning shares it. The dispatcher and its workers end when the
/// last handle is dropped.
#[derive(Clone)]
pub struct Batcher {
    tx: Sender<Job>,
    metrics: Arc<ServeMetrics>,
}

impl Batcher {
    /// Starts the dispatcher thread, and through it the workers, over `service`.
    pub fn spawn(service: Arc<PlanService>, cfg: BatchConfig) -> Batcher {
        let (tx, rx) = channel();
        std::thread::Builder::new()
            .name("plan-batcher".into())
            .spawn(move || dispatch(service, cfg, &rx))
            .map(|_| ())
            .unwrap_or_else(|e| tracing::error!("cannot start the batcher thread: {e}"));
        Batcher { tx, metrics: Arc::new(ServeMetrics::default()) }
    }

    /// The answers' counters and latency histograms (every answer passes through `submit`).
    pub fn metrics(&self) -> Arc<ServeMetrics> {
        self.metrics.clone()
    }

    /// Answers one request (waiting for its batch).
    pub async fn submit(&self, req: PlanRequest) -> Answer {
        let (answer, rx) = oneshot::channel();
        let gone =
            || ErrorReply { version: PROTOCOL_VERSION, code: ErrorCode::Internal, message: "batcher stopped".into() };
        let answer = match self.tx.send(Job { req, arrived: Instant::now(), answer }) {
            Ok(()) => rx.await.unwrap_or_else(|_| Err(gone())),
            Err(_) => Err(gone()),
        };
        self.metrics.record(&answer);
        answer
    }
}

/// Running average of a batch's wall time per request, shared by the workers that measure it
/// and the dispatcher that sheds by it; 0 until the first batch.
#[derive(Default)]
struct Cost(AtomicU64);

impl Cost {
    fn per_request_ms(&self) -> f64 {
        f64::from_bits(self.0.load(Ordering::Relaxed))
    }

    fn record(&self, ms: f64) {
        let old = self.per_request_ms();
        let new = if old == 0.0 { ms } else { 0.8 * old + 0.2 * ms };
        self.0.store(new.to_bits(), Ordering::Relaxed);
    }
}

/// The planning threads: each takes a batch, answers it, and reports itself idle again.
///
/// Each worker plans inside a rayon pool of its own single thread, so the kernels'
/// data-parallel loops (the layer norm's, for one) run inline on that worker instead of all
/// workers queueing for the one process-wide pool (a process that plans runs candle's kernels
/// on one thread per worker: `src/compute.rs` says why).
fn start_workers(service: Arc<PlanService>, n: usize, cost: &Arc<Cost>) -> Receiver<Sender<Vec<Job>>> {
    let (idle_tx, idle_rx) = channel::<Sender<Vec<Job>>>();
    for i in 0..n {
        let (service, cost, idle) = (service.clone(), cost.clone(), idle_tx.clone());
        let pool = match rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .thread_name(move |_| format!("plan-kernels-{i}"))
            .build()
        {
            Ok(p) => Some(p),
            Err(e) => {
                tracing::warn!("planning worker {i} shares the global thread pool: {e}");
                None
            }
        };
        // A fresh channel per batch, so the worker holds no sender of its own and ends as soon
        // as the dispatcher drops the one it was handed.
        let spawned = std::thread::Builder::new().name(format!("plan-worker-{i}")).spawn(move || {
            loop {
                let (job_tx, job_rx) = channel::<Vec<Job>>();
                if idle.send(job_tx).is_err() {
                    return;
                }
                let Ok(jobs) = job_rx.recv() else { return };
                match &pool {
                    Some(p) => p.install(|| plan(&service, &cost, jobs)),
                    None => plan(&service, &cost, jobs),
                }
            }
        });
        if let Err(e) = spawned {
            tracing::error!("cannot start planning worker {i}: {e}");
        }
    }
    idle_rx
}

fn plan(service: &PlanService, cost: &Cost, jobs: Vec<Job>) {
    let queued: Vec<f32> = jobs.iter().map(|j| j.arrived.elapsed().as_secs_f32() * 1e3).collect();
    let (reqs, answers): (Vec<PlanRequest>, Vec<oneshot::Sender<Answer>>) =
        jobs.into_iter().map(|j| (j.req, j.answer)).unzip();
    let started = Instant::now();
    let answered = service.handle_batch(&reqs, &queued);
    cost.record(started.elapsed().as_secs_f64() * 1e3 / reqs.len() as f64);
    for (answer, out) in answered.into_iter().zip(answers) {
        // A caller that gave up (deadline passed) has dropped its receiver: nothing to do.
        let _ = out.send(answer);
    }
}

fn dispatch(service: Arc<PlanService>, cfg: BatchConfig, rx: &Receiver<Job>) {
    let max_batch = cfg.max_batch.max(1);
    let max_wait = Duration::from_secs_f64(cfg.max_wait_ms.max(0.0) / 1e3);
    let cost = Arc::new(Cost::default());
    let idle = start_workers(service, cfg.workers.max(1), &cost);
    let mut backlog: VecDeque<Job> = VecDeque::new();
    // Idle workers handed back while there was nothing to give them.
    let mut spare: Vec<Sender<Vec<Job>>> = Vec::new();
    loop {
        let Some(worker) = spare.pop().or_else(|| idle.recv().ok()) else {
            backlog.into_iter().for_each(|j| shed(j, "no planning worker is running".into()));
            return;
        };
        if backlog.is_empty() {
            let Ok(first) = rx.recv() else { return };
            backlog.push_back(first);
            let until = Instant::now() + max_wait;
            while backlog.len() < max_batch {
                if let Ok(j) = rx.try_recv() {
                    backlog.push_back(j);
                    continue;
                }
                match rx.recv_timeout(until.saturating_duration_since(Instant::now())) {
                    Ok(j) => backlog.push_back(j),
                    Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => break,
                }
            }
        }
        backlog.extend(rx.try_iter());
        let per_request_ms = cost.per_request_ms();
        // Oldest first while the whole backlog can be answered in time; newest first when it
        // cannot (overload): then the freshest requests still have their whole budget, while
        // the oldest could only be answered after their edges stopped waiting.
        let overloaded = backlog.front().is_some_and(|j| doomed(j, per_request_ms * backlog.len() as f64).is_some());
        let mut jobs = Vec::with_capacity(max_batch);
        while jobs.len() < max_batch
            && let Some(j) = if overloaded { backlog.pop_back() } else { backlog.pop_front() }
        {
            match doomed(&j, per_request_ms * (jobs.len() + 1) as f64) {
                None => jobs.push(j),
                Some(why) => shed(j, why),
            }
        }
        // What is left waits for the next batch; what cannot make it even then hears now.
        let (keep, late): (Vec<Job>, Vec<Job>) =
            backlog.drain(..).partition(|j| doomed(j, per_request_ms * (max_batch + 1) as f64).is_none());
        backlog = keep.into();
        for j in late {
            let why = doomed(&j, per_request_ms * (max_batch + 1) as f64).unwrap_or_default();
            shed(j, why);
        }
        if jobs.is_empty() {
            spare.push(worker);
            continue;
        }
        if let Err(returned) = worker.send(jobs) {
            returned.0.into_iter().for_each(|j| shed(j, "a planning worker stopped".into()));
        }
    }
}

/// Why `j` cannot be answered in time if planning it takes `ahead_ms` more, if it cannot.
/// The deadline counts from arrival here: edge and cloud clocks are not comparable.
fn doomed(j: &Job, ahead_ms: f64) -> Option<String> {
    let waited = j.arrived.elapsed().as_secs_f64() * 1e3;
    if j.answer.is_closed() {
        return Some(format!("shed: step {}: the edge stopped waiting", j.req.step));
    }
    (waited + ahead_ms >= j.req.deadline_ms as f64).then(|| {
        format!(
            "shed: step {} would be answered after its {} ms deadline (waited {waited:.0} ms, ~{ahead_ms:.0} ms to go)",
            j.req.step, j.req.deadline_ms
        )
    })
}

fn shed(j: Job, message: String) {
    tracing::debug!(uav = %j.req.uav, "{message}");
    let _ = j.answer.send(Err(ErrorReply { version: PROTOCOL_VERSION, code: ErrorCode::Overloaded, message }));
}

impl Planner for Batcher {
    async fn plan(&self, req: PlanRequest) -> Result<PlanReply, PlanError> {
        self.submit(req)
            .await
            .map(|(reply, _)| reply)
            .map_err(|e| PlanError::Rejected { code: e.code, message: e.message })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::serve::baseline::SamplingBaseline;
    use crate::serve::service::tests::{request, service};
    use crate::serve::service::{Decision, DecisionPolicy, PolicyInput};

    /// The random baseline, taking `.0` per request.
    struct Slow(Duration);
    impl DecisionPolicy for Slow {
        fn model_id(&self) -> String {
            "slow".into()
        }
        fn decide_batch(&self, inputs: &[PolicyInput<'_>]) -> Result<Vec<Decision>, String> {
            std::thread::sleep(self.0 * inputs.len() as u32);
            SamplingBaseline::random(4, 1).decide_batch(inputs)
        }
    }

    async fn burst(batcher: &Batcher, n: usize, deadline_ms: u32) -> Vec<(Duration, Option<ErrorCode>)> {
        let mut asks = tokio::task::JoinSet::new();
        for _ in 0..n {
            let b = batcher.clone();
            asks.spawn(async move {
                let mut r = request(0, None);
                r.deadline_ms = deadline_ms;
                let t = Instant::now();
                let answer = b.submit(r).await;
                (t.elapsed(), answer.err().map(|e| e.code))
            });
        }
        let mut out = Vec::new();
        while let Some(r) = asks.join_next().await {
            out.push(r.expect("a request task panicked"));
        }
        out
    }

    /// The timing tests below assert wall-clock bounds: they run one at a time.
    static TIMED: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn two_workers_plan_two_batches_at_once() {
        let _one_at_a_time = TIMED.lock().await;
        let per = Duration::from_millis(50);
        let cfg = BatchConfig { workers: 2, ..BatchConfig::default() };
        let batcher = Batcher::spawn(Arc::new(service(Arc::new(Slow(per)))), cfg);
        let t = Instant::now();
        let answers = burst(&batcher, 8, 2000).await;
        let took = t.elapsed();
        assert!(answers.iter().all(|(_, e)| e.is_none()), "{answers:?}");
        // One by one on one worker: 8 × 50 = 400 ms; on two: 4 × 50 = 200 ms.
        assert!(took >= Duration::from_millis(200) && took < Duration::from_millis(330), "8 answers took {took:?}");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn overload_answers_in_time_what_it_can_and_sheds_the_rest_early() {
        let _one_at_a_time = TIMED.lock().await;
        let per = Duration::from_millis(40);
        let batcher = Batcher::spawn(Arc::new(service(Arc::new(Slow(per)))), BatchConfig::default());
        // Within capacity: everything answered, in time.
        let light = burst(&batcher, 5, 1000).await;
        assert!(light.iter().all(|(_, e)| e.is_none()), "{light:?}");
        // Forty at once with 400 ms each: about 10 fit; every answer given is in time (planning
        // what had waited 399 ms would answer at 439), and every refusal comes by the deadline.
        let heavy = burst(&batcher, 40, 400).await;
        let answered: Vec<_> = heavy.iter().filter(|(_, e)| e.is_none()).collect();
        assert!(answered.len() >= 6, "only {} answered: {heavy:?}", answered.len());
        assert!(answered.iter().all(|(t, _)| *t < Duration::from_millis(400 + 15)), "{answered:?}");
        let shed: Vec<_> = heavy.iter().filter(|(_, e)| e.is_some()).collect();
        assert!(!shed.is_empty() && shed.iter().all(|(_, e)| *e == Some(ErrorCode::Overloaded)));
        assert!(shed.iter().all(|(t, _)| *t < Duration::from_millis(400 + 15)), "{shed:?}");
    }
}
