//! The causally aligned historical memory (paper §3.3): router, candidates, tracks, slots.
//!
//! `router` finds instruction-relevant content in one observation; `candidates` turns its
//! output into consolidated candidates; `tracks` accumulates evidence over recent
//! observations; `slots` is the long-term memory the policy reads; `causal` ties them into
//! F_mem and enforces read-before-write; `prefix` builds training-time prefix memories with
//! the same operator. `dual_encoder` is the default router's model and
//! `router_train` trains it.

pub mod candidates;
pub mod causal;
pub mod dual_encoder;
pub mod prefix;
pub mod router;
pub mod router_train;
pub mod slots;
#[cfg(test)]
pub(crate) mod test_router;
pub mod tracks;

pub use causal::{CausalMemory, EXECUTED_KEPT, MemoryConfig, MemoryView, Observation, SlotTensor};
pub use router::{DualEncoderRouter, EncodedInstruction, Router, RouterError, RouterOutput};
