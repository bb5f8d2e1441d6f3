//! DreamFly cloud: causal memory, the diffusion policy, the origin sampler, LiteStop, serving.
//!
//! Empty until the memory and policy issues land; it exists now so the workspace has its
//! final shape and the layering (cloud → proto, sim; never cloud ↔ edge) is fixed.
