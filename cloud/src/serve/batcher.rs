//! Batches plan requests from many UAVs into one policy call.
//!
//! Callers (the Zenoh queryable, or the evaluation harness in-process) hand a request to the
//! batcher and await its answer. One worker thread takes the first waiting request, then
//! everything already queued, waiting at most `max_wait` for more, up to `max_batch`, and
//! answers them with one [`PlanService::handle_batch`]. Requests that arrive while a batch
//! runs form the next one, so under load batches fill without any wait (`max_wait_ms = 0`,
//! the default, adds no latency to a lone UAV). `max_batch = 1` turns batching off.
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
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, channel};
use std::time::{Duration, Instant};
use tokio::sync::oneshot;

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatchConfig {
    pub max_batch: usize,
    pub max_wait_ms: f64,
}

impl Default for BatchConfig {
    /// Batching off: today's batched forward costs about as much per row as batch 1
    /// (docs/benchmarks.md), so batching would mostly add queueing.
    fn default() -> Self {
        BatchConfig { max_batch: 1, max_wait_ms: 0.0 }
    }
}

struct Job {
    req: PlanRequest,
    arrived: Instant,
    answer: oneshot::Sender<Answer>,
}

/// A handle to the batching worker; cloning shares the worker. The worker ends when the
/// last handle is dropped.
#[derive(Clone)]
pub struct Batcher {
    tx: Sender<Job>,
    metrics: Arc<ServeMetrics>,
}

impl Batcher {
    pub fn spawn(service: Arc<PlanService>, cfg: BatchConfig) -> Batcher {
        let (tx, rx) = channel();
        std::thread::Builder::new()
            .name("plan-batcher".into())
            .spawn(move || work(&service, cfg, &rx))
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

fn work(service: &PlanService, cfg: BatchConfig, rx: &Receiver<Job>) {
    let max_batch = cfg.max_batch.max(1);
    let max_wait = Duration::from_secs_f64(cfg.max_wait_ms.max(0.0) / 1e3);
    // Running average of a batch's wall time per request; 0 until the first batch.
    let mut per_request_ms = 0.0f64;
    let mut backlog: VecDeque<Job> = VecDeque::new();
    loop {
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
            continue;
        }
        let queued: Vec<f32> = jobs.iter().map(|j| j.arrived.elapsed().as_secs_f32() * 1e3).collect();
        let (reqs, answers): (Vec<PlanRequest>, Vec<oneshot::Sender<Answer>>) =
            jobs.into_iter().map(|j| (j.req, j.answer)).unzip();
        let started = Instant::now();
        let answered = service.handle_batch(&reqs, &queued);
        let cost = started.elapsed().as_secs_f64() * 1e3 / reqs.len() as f64;
        per_request_ms = if per_request_ms == 0.0 { cost } else { 0.8 * per_request_ms + 0.2 * cost };
        for (answer, out) in answered.into_iter().zip(answers) {
            // A caller that gave up (deadline passed) has dropped its receiver: nothing to do.
            let _ = out.send(answer);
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

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn overload_answers_in_time_what_it_can_and_sheds_the_rest_early() {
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
