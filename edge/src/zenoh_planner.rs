//! The cloud, seen from the edge: a `Planner` that asks over Zenoh.
//!
//! One `get` on `dreamfly/<fleet>/<uav>/plan` per decision, with the request's deadline as the
//! query timeout and the best-matching queryable as target (one cloud answers). A query that
//! ends early with no reply is [`PlanError::NoPlanner`], not a timeout.

use dreamfly_proto::keys::{Topic, UavKey};
use dreamfly_proto::{ErrorReply, PlanError, PlanReply, PlanRequest, Planner, decode, encode};
use std::time::Duration;
use zenoh::Session;
use zenoh::query::QueryTarget;

/// The edge's [`Planner`] over Zenoh: one query per decision to whichever cloud serves
/// `fleet`. Holds only a session handle (cloning a Zenoh session is shallow).
pub struct ZenohPlanner {
    /// The Zenoh session the queries go out on.
    pub session: Session,
    /// The fleet whose plan service answers (the `<fleet>` in the key).
    pub fleet: String,
}

impl Planner for ZenohPlanner {
    async fn plan(&self, req: PlanRequest) -> Result<PlanReply, PlanError> {
        let key = UavKey::new(&self.fleet, &req.uav).map_err(|e| PlanError::Transport(e.to_string()))?.key(Topic::Plan);
        let bytes = encode(&req).map_err(|e| PlanError::Transport(e.to_string()))?;
        let timeout = PlanError::Timeout { after_ms: req.deadline_ms };
        let asked = std::time::Instant::now();
        let replies = self
            .session
            .get(&key)
            .payload(bytes)
            .target(QueryTarget::BestMatching)
            .timeout(Duration::from_millis(req.deadline_ms as u64))
            .await
            .map_err(|e| PlanError::Transport(e.to_string()))?;
        let Ok(reply) = replies.recv_async().await else {
            // The query ends early when no queryable matches (no cloud, or it just died): say
            // so, rather than blame a deadline that has not passed.
            let after_ms = asked.elapsed().as_secs_f32() * 1e3;
            let early = after_ms + 1.0 < req.deadline_ms as f32;
            return Err(if early { PlanError::NoPlanner { key, after_ms } } else { timeout });
        };
        match reply.into_result() {
            Ok(sample) => Ok(decode::<PlanReply>(&sample.payload().to_bytes())?),
            Err(err) => {
                let raw = err.payload().to_bytes();
                match decode::<ErrorReply>(&raw) {
                    Ok(e) => Err(PlanError::Rejected { code: e.code, message: e.message }),
                    // Zenoh's own error replies ("Timeout") are not ours.
                    Err(_) if String::from_utf8_lossy(&raw).contains("Timeout") => Err(timeout),
                    Err(_) => Err(PlanError::Transport(format!("error reply: {}", String::from_utf8_lossy(&raw)))),
                }
            }
        }
    }
}
