//! The DreamFly policy (paper §3.4–§3.5): model, objective, sampler, LiteStop, training.
//!
//! `tokens` owns the vocabulary and sequence layout; `model` the network (its fused kernels
//! are in [`crate::kernels`]); `features` turns
//! one decision's inputs into rows and batches into tensors; `loss` is L_act; `sampler` the
//! origin sampler; `litestop` the termination head; `data` the cached prefix-memory training
//! set; `train` both training stages; `reader` the whole-route pretraining of the text path
//! that the reader's layout starts from; `fit` the teacher-forced fit on expert states;
//! `checkpoint` their files; `planner` the decision the cloud serves.

pub mod checkpoint;
pub mod data;
pub mod features;
pub mod fit;
pub mod litestop;
pub mod loss;
pub mod model;
pub mod planner;
pub mod reader;
pub mod sampler;
#[cfg(test)]
pub(crate) mod test_model;
pub mod tokens;
pub mod train;

pub use model::{Config, DreamFlyPolicy, LinearInit};
pub use planner::DreamFlyPlanner;
pub use sampler::SamplerConfig;
