//! Batches plan requests from many UAVs into one policy call.
//!
//! Callers (the Zenoh queryable, or the evaluation harness in-process) hand a request to the
//! batcher and await its answer. One worker thread takes the first waiting request, then
//! everything already queued, waiting at most `max_wait` for more, up to `max_batch`, and
//! answers them with one [`PlanService::handle_batch`]. Requests that arrive while a batch
//! runs form the next one, so under load batches fill without any wait (`max_wait_ms = 0`,
//! the default, adds no latency to a lone UAV). `max_batch = 1` turns batching off.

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
    fn default() -> Self {
        BatchConfig { max_batch: 16, max_wait_ms: 0.0 }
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
}

impl Batcher {
    pub fn spawn(service: Arc<PlanService>, cfg: BatchConfig) -> Batcher {
        let (tx, rx) = channel();
        std::thread::Builder::new()
            .name("plan-batcher".into())
            .spawn(move || work(&service, cfg, &rx))
            .map(|_| ())
            .unwrap_or_else(|e| tracing::error!("cannot start the batcher thread: {e}"));
        Batcher { tx }
    }

    /// Answers one request (waiting for its batch).
    pub async fn submit(&self, req: PlanRequest) -> Answer {
        let (answer, rx) = oneshot::channel();
        let gone =
            || ErrorReply { version: PROTOCOL_VERSION, code: ErrorCode::Internal, message: "batcher stopped".into() };
        if self.tx.send(Job { req, arrived: Instant::now(), answer }).is_err() {
            return Err(gone());
        }
        rx.await.unwrap_or_else(|_| Err(gone()))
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
