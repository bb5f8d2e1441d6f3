//! The DreamFly policy (paper §3.4–§3.5): model, objective, sampler, LiteStop.
//!
//! `tokens` owns the vocabulary and sequence layout; `model` the network (its fused kernels
//! are in [`crate::kernels`]); `features` turns one decision's inputs into rows and batches
//! into tensors; `sampler` the origin sampler; `litestop` the termination head;
//! `checkpoint` their files; `planner` the decision the cloud serves. Training is in the
//! `dreamfly-lab` crate.

pub mod checkpoint;
pub mod features;
pub mod litestop;
pub mod model;
pub mod planner;
pub mod sampler;
#[cfg(test)]
pub(crate) mod test_model;
pub mod tokens;

pub use model::{Config, DreamFlyPolicy};
pub use planner::DreamFlyPlanner;
pub use sampler::SamplerConfig;
