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
    #[error("no plan within {after_ms} ms")]
    Timeout { after_ms: u32 },
    #[error("transport: {0}")]
    Transport(String),
    #[error("planner refused the request ({code:?}): {message}")]
    Rejected { code: ErrorCode, message: String },
    #[error("reply did not decode: {0}")]
    Decode(#[from] DecodeError),
    #[error("reply does not answer the request: {0}")]
    Mismatch(String),
}

/// Plans one decision: observation in, K-step chunk out.
pub trait Planner: Send + Sync {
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
