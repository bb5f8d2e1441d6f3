//! DreamFly cloud: the planner side of the system.
//!
//! [`kernels`] holds the CPU kernels the networks share, [`init`] draws fresh weights from a
//! seed, [`memory`] is the causally aligned memory, [`policy`] the diffusion policy with its
//! sampler and LiteStop, [`seq2seq`] the recurrent baseline, [`serve`] answers plan requests,
//! [`text`] is the shared tokenizer and [`rng`] the per-decision seeding.

pub mod init;
pub mod kernels;
pub mod memory;
pub mod policy;
pub mod rng;
pub mod seq2seq;
pub mod serve;
pub mod text;
