//! What the edge loop needs from a vehicle, whatever flies it (simulator, MAVLink autopilot).

use dreamfly_proto::{Action, ImagePayload, Pose};
use std::future::Future;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum VehicleError {
    #[error("vehicle link: {0}")]
    Link(String),
    #[error("vehicle refused {what}: {why}")]
    Refused { what: String, why: String },
    #[error("camera: {0}")]
    Camera(String),
}

/// The result of executing one action.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Executed {
    pub pose: Pose,
    /// The move was blocked (collision) and the vehicle stayed where it was.
    pub collided: bool,
    /// Distance actually moved, metres.
    pub travelled: f64,
}

/// A vehicle the edge loop can fly. Every call returns once the vehicle has done it (or
/// refused); `hover` must take effect immediately, whatever else is going on.
pub trait Vehicle: Send {
    /// The backend's mode name for telemetry ("sim", "GUIDED", ...).
    fn mode(&self) -> String;
    fn pose(&self) -> Pose;
    /// The egocentric observation at the current pose, encoded for the wire.
    fn observe(&mut self) -> impl Future<Output = Result<ImagePayload, VehicleError>> + Send;
    fn execute(&mut self, action: Action) -> impl Future<Output = Result<Executed, VehicleError>> + Send;
    /// Hold position now.
    fn hover(&mut self) -> impl Future<Output = Result<(), VehicleError>> + Send;
    fn land(&mut self) -> impl Future<Output = Result<(), VehicleError>> + Send;
    /// Go back to where the episode started.
    fn return_to_start(&mut self) -> impl Future<Output = Result<(), VehicleError>> + Send;
}
