//! The cloud, seen from the edge: a `Planner` that asks over Zenoh.
//!
//! One decision is one `get` with the request's deadline as the query timeout, sent to the cloud
//! instance that [`CloudInstances`] ranks first for the UAV
//! (`dreamfly/<fleet>/<uav>/plan/<instance>`). An instance whose query ends at once with no
//! reply (it is gone) or that sheds the request is skipped for the next one within the same
//! deadline; one that lets the deadline pass is ranked last, so the next decision asks another.
//! With no instance known yet, the fleet's shared key (`dreamfly/<fleet>/<uav>/plan`), which
//! reaches one instance per router on the way. A query that ends early with no reply is
//! [`PlanError::NoPlanner`], not a timeout. A query whose deadline passes stays open a grace
//! longer, watched by [`LateReplies`], which tells a late plan from a lost one.

use crate::cloud_instances::CloudInstances;
use crate::late_replies::{LATE_GRACE, LateReplies, Pending, is_zenoh_timeout};
use dreamfly_proto::keys::{Topic, UavKey};
use dreamfly_proto::{ErrorCode, ErrorReply, PlanError, PlanReply, PlanRequest, Planner, decode, encode};
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::Session;
use zenoh::query::QueryTarget;

/// The edge's [`Planner`] over Zenoh, for one fleet. Cloning is shallow (a Zenoh session handle
/// and the shared instance list).
#[derive(Clone)]
pub struct ZenohPlanner {
    session: Session,
    fleet: String,
    instances: Arc<CloudInstances>,
    late: Arc<LateReplies>,
}

/// Less time left than this, and another instance is not asked.
const LAST_TRY: Duration = Duration::from_millis(2);

impl ZenohPlanner {
    /// Starts watching `fleet`'s cloud instances on `session`.
    pub async fn new(session: Session, fleet: impl Into<String>) -> Result<Self, PlanError> {
        let fleet = fleet.into();
        let instances = CloudInstances::watch(&session, &fleet).await.map_err(PlanError::Transport)?;
        Ok(ZenohPlanner { session, fleet, instances: Arc::new(instances), late: Arc::default() })
    }

    /// The fleet's cloud instances as this planner sees them.
    pub fn instances(&self) -> &CloudInstances {
        &self.instances
    }

    /// The plans that missed their deadline: late, or lost.
    pub fn late_replies(&self) -> &LateReplies {
        &self.late
    }

    /// One query on `key`, for the decision that first asked at `decision` with `deadline_ms`.
    async fn ask(
        &self,
        key: String,
        bytes: &[u8],
        decision: Instant,
        deadline_ms: u32,
    ) -> Result<PlanReply, PlanError> {
        let timeout = Duration::from_millis(deadline_ms as u64).saturating_sub(decision.elapsed());
        let asked = Instant::now();
        let replies = self
            .session
            .get(&key)
            .payload(bytes.to_vec())
            .target(QueryTarget::BestMatching)
            .timeout(timeout + LATE_GRACE)
            .await
            .map_err(|e| PlanError::Transport(e.to_string()))?;
        let timed_out = PlanError::Timeout { after_ms: deadline_ms };
        // Dropped unsettled (the deadline passed here, or the flight loop gave up first), the
        // query is watched for a late answer.
        let mut pending = Pending { replies: Some(replies), decision, key, deadline_ms, watcher: self.late.clone() };
        let Some(answer) = pending.first_within(timeout).await else { return Err(timed_out) };
        let Some(reply) = answer else {
            // The query ends early when no queryable matches (no cloud, or it just died): say
            // so, rather than blame a deadline that has not passed.
            let after = asked.elapsed();
            return Err(if after + Duration::from_millis(1) < timeout {
                PlanError::NoPlanner { key: std::mem::take(&mut pending.key), after_ms: after.as_secs_f32() * 1e3 }
            } else {
                timed_out
            });
        };
        if is_zenoh_timeout(&reply) {
            return Err(timed_out);
        }
        match reply.into_result() {
            Ok(sample) => Ok(decode::<PlanReply>(&sample.payload().to_bytes())?),
            Err(err) => {
                let raw = err.payload().to_bytes();
                match decode::<ErrorReply>(&raw) {
                    Ok(e) => Err(PlanError::Rejected { code: e.code, message: e.message }),
                    Err(_) => Err(PlanError::Transport(format!("error reply: {}", String::from_utf8_lossy(&raw)))),
                }
            }
        }
    }
}

/// Ranks `instance` last if dropped before its query settled.
struct Asking<'a> {
    instances: &'a CloudInstances,
    instance: &'a str,
    settled: bool,
}

impl Drop for Asking<'_> {
    fn drop(&mut self) {
        if !self.settled {
            self.instances.failed(self.instance);
        }
    }
}

impl Planner for ZenohPlanner {
    async fn plan(&self, req: PlanRequest) -> Result<PlanReply, PlanError> {
        let uav = UavKey::new(&self.fleet, &req.uav).map_err(|e| PlanError::Transport(e.to_string()))?;
        let bytes = encode(&req).map_err(|e| PlanError::Transport(e.to_string()))?;
        let deadline = Duration::from_millis(req.deadline_ms as u64);
        let asked = Instant::now();
        let left = || deadline.saturating_sub(asked.elapsed());
        let mut last = None;
        for instance in self.instances.ranked(&req.uav) {
            if left() < LAST_TRY {
                break;
            }
            let key = uav.instance_plan(&instance).map_err(|e| PlanError::Transport(e.to_string()))?;
            // The edge loop may give up on this decision first (its own deadline), dropping this
            // future mid-query: the guard then ranks the instance last all the same.
            let mut asking = Asking { instances: &self.instances, instance: &instance, settled: false };
            let answer = self.ask(key, &bytes, asked, req.deadline_ms).await;
            asking.settled = true;
            match answer {
                Err(e @ PlanError::NoPlanner { .. }) => {
                    // Gone (its token may outlive it by a lease): the next instance, now.
                    self.instances.failed(&instance);
                    last = Some(e);
                }
                Err(e @ PlanError::Rejected { code: ErrorCode::Overloaded, .. }) => last = Some(e),
                Err(e @ PlanError::Timeout { .. }) => {
                    // Hung or swamped: this decision is lost, the next one asks another.
                    self.instances.failed(&instance);
                    return Err(e);
                }
                answered => {
                    self.instances.answered(&instance);
                    return answered;
                }
            }
        }
        match last {
            Some(shed @ PlanError::Rejected { .. }) => return Err(shed),
            last if left() < LAST_TRY => return Err(last.unwrap_or(PlanError::Timeout { after_ms: req.deadline_ms })),
            _ => {}
        }
        // No instance seen yet (or none left): the fleet's key reaches whichever serves it.
        self.ask(uav.key(Topic::Plan), &bytes, asked, req.deadline_ms).await
    }
}
