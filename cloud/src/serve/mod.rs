//! Serving plans: one decision per request, memory carried in the request's snapshot.
//!
//! [`service::PlanService`] turns a request into a reply and a console event (decode, memory
//! restore, router, decision, memory write, snapshot); [`zenoh_server`] puts it on a Zenoh
//! queryable. [`baseline::RandomBaseline`] is the paper's Random baseline behind the same
//! [`service::DecisionPolicy`] seam the trained policy will use.

pub mod baseline;
pub mod service;
pub mod zenoh_server;
