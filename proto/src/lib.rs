//! The DreamFly wire protocol: everything the edge, the cloud and the console agree on.
//!
//! The three processes never depend on each other, only on this crate and on Zenoh. It owns
//! the OpenFly action space ([`action`]), poses and frames ([`pose`]), the message types
//! ([`messages`]) and their one codec ([`codec`]), image payloads ([`image`]), the key
//! expressions ([`keys`]) and the [`Planner`] trait that lets one edge loop run against an
//! in-process planner or a remote one.

#![warn(missing_docs)]

pub mod action;
pub mod codec;
#[cfg(feature = "fuzz")]
pub mod fuzz;
pub mod image;
pub mod keys;
pub mod messages;
pub mod planner;
pub mod pose;
#[cfg(feature = "recording")]
pub mod recording;
#[cfg(feature = "zenoh")]
pub mod transport;

pub use action::{Action, ActionError};
pub use codec::{DecodeError, PROTOCOL_VERSION, Validate, decode, encode};
pub use image::{ImageEncoding, ImageError, ImagePayload};
pub use messages::*;
pub use planner::{PlanError, Planner};
pub use pose::Pose;
