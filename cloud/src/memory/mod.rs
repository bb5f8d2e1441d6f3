//! The causally aligned historical memory (paper §3.3): router, candidates, tracks, slots.
//!
//! `router` finds instruction-relevant content in one observation; `candidates` turns its
//! output into consolidated candidates; `tracks` accumulates evidence over recent
//! observations; `slots` is the long-term memory the policy reads; `causal` ties them into
//! F_mem and enforces read-before-write. `dual_encoder` is the default router's model (the
//! lab trains it); `test_router` a pixel-reading router for tests here and in the lab.

pub mod candidates;
pub mod causal;
pub mod dual_encoder;
pub mod router;
pub mod slots;
pub mod test_router;
pub mod tracks;

pub use causal::{CausalMemory, EXECUTED_KEPT, MemoryConfig, MemoryView, Observation, SlotTensor};
pub use router::{DualEncoderRouter, EncodedInstruction, Router, RouterError, RouterOutput};
