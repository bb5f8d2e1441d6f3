//! DreamFly cloud: the planner side of the system.
//!
//! Today it holds the causally aligned memory ([`memory`]) and the shared tokenizer
//! ([`text`]); the diffusion policy, LiteStop and serving land with their issues.

pub mod memory;
pub mod serve;
pub mod text;
