//! DreamFly cloud: what serves plans, and nothing that trains.
//!
//! [`kernels`] holds the CPU kernels the networks share, [`memory`] is the causally aligned
//! memory, [`policy`] the diffusion policy with its sampler, LiteStop and checkpoints,
//! [`serve`] answers plan requests (plan service, batcher, metrics, Zenoh queryable), [`text`]
//! is the shared tokenizer and [`rng`] the per-decision seeding. Training and evaluation live
//! in the `dreamfly-lab` crate, which depends on this one and never the other way round.

#![warn(missing_docs)]

pub mod kernels;
pub mod memory;
pub mod policy;
pub mod rng;
pub mod serve;
pub mod text;
