//! The simulator backend: the built-in city, renderer and dynamics as a vehicle.

use crate::envelope::sensed_in_city;
use crate::vehicle::{Area, Executed, Vehicle, VehicleError};
use dreamfly_proto::{Action, ImageEncoding, ImagePayload, Pose};
use dreamfly_sim::city::City;
use dreamfly_sim::dynamics::{self, Blocked, Limits};
use dreamfly_sim::render::{Camera, render};
use std::sync::Arc;
use std::time::Duration;

/// A simulated UAV in a city. Hovering is instantaneous; landing puts it on the ground below.
pub struct SimVehicle {
    city: Arc<City>,
    limits: Limits,
    pose: Pose,
    start: Pose,
    pitch_deg: f64,
    resolution: u32,
    encoding: ImageEncoding,
    /// How long each executed action takes (zero: instantly, as evaluation wants).
    pace: Duration,
    /// The camera's frame period: an observation waits until this long after the previous one
    /// (zero: none), so a loop that decides per frame decides at most 1 / period times a second.
    frame_period: Duration,
    last_frame: Option<tokio::time::Instant>,
    /// Counts hover commands (tests check that fallbacks really commanded one).
    pub hovers: u32,
    /// Charge used so far, percent ([`DRAIN_PER_METRE`], [`DRAIN_PER_ACTION`]).
    drained: f64,
}

/// The modelled battery: percent used per metre flown...
pub const DRAIN_PER_METRE: f64 = 0.05;
/// ...and per action executed (hovering and turning cost too): a 60-action, 500 m route
/// uses 26 % of a charge.
pub const DRAIN_PER_ACTION: f64 = 0.02;

impl SimVehicle {
    /// A vehicle at `start` in `city`, its camera pitched `pitch_deg` and rendering
    /// `resolution`² JPEG frames; it acts instantly, as evaluation wants.
    pub fn new(city: Arc<City>, start: Pose, pitch_deg: f64, resolution: u32) -> Self {
        SimVehicle {
            city,
            limits: Limits::default(),
            pose: start,
            start,
            pitch_deg,
            resolution,
            encoding: ImageEncoding::Jpeg,
            pace: Duration::ZERO,
            frame_period: Duration::ZERO,
            last_frame: None,
            hovers: 0,
            drained: 0.0,
        }
    }

    /// Frames in this encoding instead of JPEG (raw RGB for bit-exact checks).
    pub fn with_encoding(mut self, encoding: ImageEncoding) -> Self {
        self.encoding = encoding;
        self
    }

    /// Each action takes `pace` of wall time, so people can watch the flight (the demo).
    pub fn with_pace(mut self, pace: Duration) -> Self {
        self.pace = pace;
        self
    }

    /// A camera that gives a frame at most every `period` (the fleet benchmark's decision rate).
    pub fn with_frame_period(mut self, period: Duration) -> Self {
        self.frame_period = period;
        self
    }
}

impl Vehicle for SimVehicle {
    fn free_along(&self, from: Pose, to: Pose) -> Option<f64> {
        sensed_in_city(&self.city, from, to)
    }

    fn area(&self) -> Option<Area> {
        Some(Area::of_city(&self.city))
    }

    fn battery(&self) -> Option<dreamfly_proto::Battery> {
        let percent = (100.0 - self.drained).max(0.0) as f32;
        Some(dreamfly_proto::Battery { percent: Some(percent), voltage_v: None, modelled: true })
    }

    fn world(&self) -> Option<String> {
        Some(dreamfly_sim::splits::env_name(&self.city.spec))
    }

    fn mode(&self) -> String {
        "sim".into()
    }

    fn pose(&self) -> Pose {
        self.pose
    }

    async fn observe(&mut self) -> Result<ImagePayload, VehicleError> {
        if !self.frame_period.is_zero() {
            if let Some(last) = self.last_frame {
                tokio::time::sleep_until(last + self.frame_period).await;
            }
            self.last_frame = Some(tokio::time::Instant::now());
        }
        let f = render(&self.city, &Camera::new(self.pose, self.pitch_deg, self.resolution, self.resolution));
        ImagePayload::encode(self.encoding, f.width, f.height, &f.rgb).map_err(|e| VehicleError::Camera(e.to_string()))
    }

    async fn execute(&mut self, action: Action) -> Result<Executed, VehicleError> {
        if !self.pace.is_zero() {
            tokio::time::sleep(self.pace).await;
        }
        let out = dynamics::step(&self.city, &self.limits, &self.pose, action);
        self.pose = out.pose;
        self.drained += DRAIN_PER_ACTION + DRAIN_PER_METRE * out.travelled;
        Ok(Executed { pose: out.pose, collided: out.blocked == Some(Blocked::Collision), travelled: out.travelled })
    }

    async fn hover(&mut self) -> Result<(), VehicleError> {
        self.hovers += 1;
        Ok(())
    }

    async fn land(&mut self) -> Result<(), VehicleError> {
        self.pose.z = 0.0;
        Ok(())
    }

    async fn return_to_start(&mut self) -> Result<(), VehicleError> {
        // Simulated return-to-launch: the sim teleports, as OpenFly's evaluation does.
        self.pose = self.start;
        Ok(())
    }

    /// Airborne from the start; landed (an operator's land between missions), it climbs back
    /// to the start's altitude where it is.
    async fn take_off(&mut self) -> Result<(), VehicleError> {
        if self.pose.z <= 0.0 {
            self.pose.z = self.start.z;
        }
        Ok(())
    }
}
