//! A planner that replays a recorded action sequence, indexed by the request's step.
//!
//! It stands in for the cloud where the loop itself is under test (and flies the expert in
//! the demo until the policy lands); `delay` makes it late on purpose, to exercise the hover
//! fallback.

use dreamfly_proto::{Action, PROTOCOL_VERSION, PlanError, PlanReply, PlanRequest, Planner, Termination, Timing};
use std::sync::Mutex;
use std::time::Duration;

/// The K-step chunk a replay plans at `step`: the recorded actions from there, padded with Stop.
pub fn replay_chunk(actions: &[Action], step: u32, k: usize) -> Vec<Action> {
    let i = step as usize;
    (i..i + k.max(1)).map(|j| actions.get(j).copied().unwrap_or(Action::Stop)).collect()
}

/// A [`Planner`] that answers step `i` with the recorded actions from `i` on (Stop past the
/// end), optionally late. Owns the recording; the delay list sits behind a mutex because
/// `plan` takes `&self`.
pub struct ReplayPlanner {
    actions: Vec<Action>,
    /// Per call: how long to wait before answering (the last value repeats).
    delays: Mutex<Vec<Duration>>,
    /// What its replies name as their model ("replay").
    pub model_id: String,
}

impl ReplayPlanner {
    /// Replays `actions`, answering at once.
    pub fn new(actions: Vec<Action>) -> Self {
        ReplayPlanner { actions, delays: Mutex::new(Vec::new()), model_id: "replay".into() }
    }

    /// Answers the n-th call after `delays[n]` (the last delay repeats).
    pub fn with_delays(self, delays: Vec<Duration>) -> Self {
        ReplayPlanner { delays: Mutex::new(delays), ..self }
    }

    fn next_delay(&self) -> Duration {
        let mut d = self.delays.lock().unwrap_or_else(|p| p.into_inner());
        match d.len() {
            0 => Duration::ZERO,
            1 => d[0],
            _ => d.remove(0),
        }
    }
}

impl Planner for ReplayPlanner {
    async fn plan(&self, req: PlanRequest) -> Result<PlanReply, PlanError> {
        let delay = self.next_delay();
        if !delay.is_zero() {
            tokio::time::sleep(delay).await;
        }
        let chunk = replay_chunk(&self.actions, req.step, 4);
        Ok(reply_with(req, chunk, &self.model_id))
    }
}

/// The reply of a planner without a stop head that plans `chunk` for `req`: it executes the
/// first action, or ends the episode when that is Stop (or the chunk is empty). The memory
/// snapshot goes back unchanged.
pub fn reply_with(req: PlanRequest, chunk: Vec<Action>, model_id: &str) -> PlanReply {
    let action = chunk.first().copied().unwrap_or(Action::Stop);
    PlanReply {
        version: PROTOCOL_VERSION,
        uav: req.uav,
        episode: req.episode,
        step: req.step,
        chunk,
        action,
        p_stop: 0.0,
        threshold: 1.0,
        termination: if action == Action::Stop { Termination::ActionStop } else { Termination::None },
        timing: Timing { batch_size: 1, ..Timing::default() },
        memory: Vec::new(),
        memory_snapshot: req.memory_snapshot,
        model_id: model_id.to_string(),
        replied_at_us: 0,
    }
}
