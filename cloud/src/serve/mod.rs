//! Serving plans: one decision per request, memory carried in the request's snapshot.
//!
//! [`service::PlanService`] turns a request into a reply and a console event (decode, memory
//! restore, router, decision, memory write, snapshot); [`seal`] authenticates the snapshots it
//! hands out and takes back; [`zenoh_server`] puts it on a Zenoh
//! queryable; [`metrics`] counts and times every answer for Prometheus;
//! [`batcher`] lets requests of several UAVs share a forward. [`baseline::SamplingBaseline`]
//! gives the paper's stochastic baselines behind the same [`service::DecisionPolicy`] seam the
//! trained policy uses.

pub mod baseline;
pub mod batcher;
pub mod metrics;
pub mod seal;
pub mod service;
pub mod zenoh_server;
