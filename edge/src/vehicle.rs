//! What the edge loop needs from a vehicle, whatever flies it (simulator, MAVLink autopilot).

use dreamfly_proto::{Action, ImagePayload, Pose};
use std::future::Future;

/// Why a vehicle call failed. The loop tells them apart: a `Link` error is waited out (the
/// vehicle holds its last target by itself; LINK_LOST), anything else ends the flight.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum VehicleError {
    /// Nothing reaches the vehicle (no heartbeat, a send failed, no ack in time); nothing was sent blind.
    #[error("vehicle link: {0}")]
    Link(String),
    /// The vehicle answered and said no.
    #[error("vehicle refused {what}: {why}")]
    Refused {
        /// What was asked (a command, a mode, a setting).
        what: String,
        /// The vehicle's answer, or why it cannot do it.
        why: String,
    },
    /// The observation could not be taken or encoded.
    #[error("camera: {0}")]
    Camera(String),
}

/// The result of executing one action.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Executed {
    /// Where the vehicle is after the move.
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
    /// The vehicle's pose in the world (ENU, the city's frame), as last known.
    fn pose(&self) -> Pose;
    /// The egocentric observation at the current pose, encoded for the wire.
    fn observe(&mut self) -> impl Future<Output = Result<ImagePayload, VehicleError>> + Send;
    /// Flies one action and returns once it is done (or blocked).
    fn execute(&mut self, action: Action) -> impl Future<Output = Result<Executed, VehicleError>> + Send;
    /// Hold position now.
    fn hover(&mut self) -> impl Future<Output = Result<(), VehicleError>> + Send;
    /// Land where it is.
    fn land(&mut self) -> impl Future<Output = Result<(), VehicleError>> + Send;
    /// Go back to where the episode started.
    fn return_to_start(&mut self) -> impl Future<Output = Result<(), VehicleError>> + Send;
    /// What the vehicle's autopilot said since the last call (MAVLink STATUSTEXT), oldest
    /// first; each line is returned once. The default: nothing (the simulator says nothing).
    fn notices(&self) -> Vec<String> {
        Vec::new()
    }
    /// The pose the next action is flown from: where the vehicle is, or, for a backend that
    /// chains its targets (MAVLink), where the previous target put it.
    fn move_start(&self) -> Pose {
        self.pose()
    }
    /// How far the vehicle's body can move from `from` straight toward `to` before its own
    /// obstacle sensing sees it touch something, metres (beyond `to` if nothing is near).
    /// `None` where it has no sensing that way: the envelope then checks the geofence only.
    fn free_along(&self, from: Pose, to: Pose) -> Option<f64> {
        let _ = (from, to);
        None
    }
    /// Its battery as last reported; `None` when it reports none.
    fn battery(&self) -> Option<dreamfly_proto::Battery> {
        None
    }
    /// The map its poses are on, for the console ([`dreamfly_proto::Telemetry::world`]);
    /// `None` for a real vehicle.
    fn world(&self) -> Option<String> {
        None
    }
    /// The area it may fly in, in the city frame; `None`: unbounded.
    fn area(&self) -> Option<Area> {
        None
    }
    /// Get airborne and ready to be steered: from the ground, or, already flying, take it over
    /// where it is. The flight loop calls it once per flight (TAKING_OFF), so it must be cheap
    /// for a vehicle already in the air. The default does nothing: a vehicle that starts in
    /// the air.
    fn take_off(&mut self) -> impl Future<Output = Result<(), VehicleError>> + Send {
        async { Ok(()) }
    }
}

/// The flying area in the city frame: `x_min..=x_max` × `y_min..=y_max`, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Area {
    /// West edge.
    pub x_min: f64,
    /// East edge.
    pub x_max: f64,
    /// South edge.
    pub y_min: f64,
    /// North edge.
    pub y_max: f64,
}

impl Area {
    /// A generated city's extent (the simulator's, and the synthetic city a MAVLink vehicle's
    /// camera is rendered from).
    pub fn of_city(city: &dreamfly_sim::city::City) -> Area {
        let h = city.half_extent;
        Area { x_min: -h, x_max: h, y_min: -h, y_max: h }
    }

    /// Whether (x, y) is inside.
    pub fn contains(&self, x: f64, y: f64) -> bool {
        (self.x_min..=self.x_max).contains(&x) && (self.y_min..=self.y_max).contains(&y)
    }
}
