//! DreamFly edge: the per-drone side of the system.
//!
//! [`flight`] is the control loop (observe → plan with a deadline → execute, or hover),
//! written once against `dreamfly_proto::Planner` and [`vehicle::Vehicle`], so the same loop
//! flies in evaluation (in-process planner, simulator) and in deployment (Zenoh planner, a
//! real or SITL vehicle); its decisions are the pure state machine [`flight::state`], which
//! publishes every status the protocol names; [`envelope`] is the check every move passes
//! before it is flown. [`sim_vehicle`] is the simulator backend,
//! [`mavlink`] the MAVLink autopilot backend (and a MAVLink test vehicle); [`replay`] a
//! planner that replays recorded actions (the expert's), for checking the loop end to end.
//! [`recording`] writes each flight to an MCAP file.
//! [`zenoh_edge`] puts one UAV on Zenoh ([`zenoh_planner`] asks the cloud instance that
//! [`cloud_instances`] picks for it and [`late_replies`] tells its late plans from lost ones, [`outbox`] queues what goes out without ever blocking the
//! loop).

#![warn(missing_docs)]

pub mod cloud_instances;
pub mod envelope;
pub mod flight;
pub mod late_replies;
pub mod mavlink;
pub mod outbox;
pub mod recording;
pub mod replay;
pub mod sim_vehicle;
pub mod vehicle;
pub mod zenoh_edge;
pub mod zenoh_planner;
