//! The seam between the edge loop and whatever plans for it.
//!
//! The evaluation harness passes an in-process planner, a flying edge passes the Zenoh one;
//! the loop cannot tell them apart, so what is evaluated is what flies.

use crate::codec::DecodeError;
use crate::messages::{ErrorCode, PlanReply, PlanRequest};
use std::future::Future;

/// Why a plan did not arrive. Every variant makes the edge hover; none is fatal.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    /// Nothing usable arrived before the request's deadline.
    #[error("no plan within {after_ms} ms")]
    Timeout {
        /// The deadline that passed, in milliseconds.
        after_ms: u32,
    },
    /// The request could not be sent or the reply not received (Zenoh's or the channel's error).
    #[error("transport: {0}")]
    Transport(String),
    /// The query ended before the deadline without a single reply: no plan service is there.
    #[error("no cloud answered {key} (the query ended after {after_ms:.1} ms with no reply)")]
    NoPlanner {
        /// The key asked.
        key: String,
        /// How long the query lived, in milliseconds.
        after_ms: f32,
    },
    /// The planner answered with an [`crate::messages::ErrorReply`].
    #[error("planner refused the request ({code:?}): {message}")]
    Rejected {
        /// The planner's reason, as a code.
        code: ErrorCode,
        /// The planner's words.
        message: String,
    },
    /// The reply's bytes are not a valid [`PlanReply`].
    #[error("reply did not decode: {0}")]
    Decode(#[from] DecodeError),
    /// A valid reply for another UAV, episode or step (see [`check_reply`]).
    #[error("reply does not answer the request: {0}")]
    Mismatch(String),
}

/// Plans one decision: observation in, K-step chunk out.
pub trait Planner: Send + Sync {
    /// Plans the decision `request` describes. The edge loop bounds the wait by
    /// `request.deadline_ms` itself, so an implementation need not; one that knows sooner that
    /// the deadline is lost (a Zenoh query timeout) may answer [`PlanError::Timeout`].
    fn plan(&self, request: PlanRequest) -> impl Future<Output = Result<PlanReply, PlanError>> + Send;
}

/// Checks that a reply belongs to the request it answers (same UAV, episode and step), so
/// that a late reply to an earlier step is never executed.
pub fn check_reply(request: &PlanRequest, reply: &PlanReply) -> Result<(), PlanError> {
    if reply.uav != request.uav || reply.episode != request.episode || reply.step != request.step {
        return Err(PlanError::Mismatch(format!(
            "asked {}/{}/{}, got {}/{}/{}",
            request.uav, request.episode, request.step, reply.uav, reply.episode, reply.step
        )));
    }
    Ok(())
}
