//! Batches plan requests from many UAVs into one policy call.
//!
//! Callers (the Zenoh queryable, or the evaluation harness in-process) hand a request to the
//! batcher and await its answer. One worker thread takes the first waiting request, then
//! everything already queued, waiting at most `max_wait` for more, up to `max_batch`, and
//! answers them with one [`PlanService::handle_batch`]. Requests that arrive while a batch
//! runs form the next one, so under load batches fill without any wait (`max_wait_ms = 0`,
//! the default, adds no latency to a lone UAV). `max_batch = 1` turns batching off.
//!
//! A request whose edge has stopped waiting (its deadline passed, or it went away) is shed
//! before planning: the edge is already hovering and will retry with a fresh observation,
//! so planning the stale one would only delay everyone else's.

use super::metrics::ServeMetrics;
use super::service::{Answer, PlanService};
use dreamfly_proto::{ErrorCode, ErrorReply, PROTOCOL_VERSION, PlanError, PlanReply, PlanRequest, Planner};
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
    let max_wait = Duration::from_secs_f64(cfg.max_wait_ms.max(0.0) / 1e3);
    while let Ok(first) = rx.recv() {
        let mut jobs = vec![first];
        let until = Instant::now() + max_wait;
        while jobs.len() < cfg.max_batch.max(1) {
            if let Ok(j) = rx.try_recv() {
                jobs.push(j);
                continue;
            }
            let left = until.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            match rx.recv_timeout(left) {
                Ok(j) => jobs.push(j),
                Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => break,
            }
        }
        // The deadline counts from arrival here: edge and cloud clocks are not comparable.
        let (jobs, shed): (Vec<Job>, Vec<Job>) = jobs.into_iter().partition(|j| {
            !j.answer.is_closed() && j.arrived.elapsed() < Duration::from_millis(j.req.deadline_ms as u64)
        });
        for j in shed {
            let message = format!("shed: step {} waited past its {} ms deadline", j.req.step, j.req.deadline_ms);
            tracing::debug!(uav = %j.req.uav, "{message}");
            let _ = j.answer.send(Err(ErrorReply { version: PROTOCOL_VERSION, code: ErrorCode::Overloaded, message }));
        }
        if jobs.is_empty() {
            continue;
        }
        let queued: Vec<f32> = jobs.iter().map(|j| j.arrived.elapsed().as_secs_f32() * 1e3).collect();
        let (reqs, answers): (Vec<PlanRequest>, Vec<oneshot::Sender<Answer>>) =
            jobs.into_iter().map(|j| (j.req, j.answer)).unzip();
        for (answer, out) in service.handle_batch(&reqs, &queued).into_iter().zip(answers) {
            // A caller that gave up (deadline passed) has dropped its receiver: nothing to do.
            let _ = out.send(answer);
        }
    }
}

impl Planner for Batcher {
    async fn plan(&self, req: PlanRequest) -> Result<PlanReply, PlanError> {
        self.submit(req)
            .await
            .map(|(reply, _)| reply)
            .map_err(|e| PlanError::Rejected { code: e.code, message: e.message })
    }
}
