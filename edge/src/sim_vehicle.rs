//! The simulator backend: the built-in city, renderer and dynamics as a vehicle.

use crate::envelope::sensed_in_city;
use crate::vehicle::{Area, Executed, Vehicle, VehicleError};
use dreamfly_proto::{Action, ImageEncoding, ImagePayload, Pose};
use dreamfly_sim::city::City;
use dreamfly_sim::dynamics::{self, Blocked, Limits};
use dreamfly_sim::render::{Camera, render};
use std::collections::HashMap;
use std::sync::Arc;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};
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
    /// Frames already rendered, shared with other vehicles in the same city.
    frames: Option<Arc<FrameCache>>,
}

/// Encoded frames by the camera they were rendered from, shared by simulated vehicles of
/// one city: the fleet benchmark's UAVs fly the same routes from the same starts on a 3 m, 30°
/// lattice, so they see the same views again and again, and rendering them all anew would make
/// the benchmark measure its own ray caster rather than the cloud. Cameras are matched to the
/// millimetre and the microradian: the same lattice point reached by other turns and moves
/// differs only in float rounding (wrapping the yaw, summing the steps), and a hit is the frame
/// rendered from there. The cache stops filling at its capacity.
pub struct FrameCache {
    frames: Mutex<HashMap<FrameKey, ImagePayload>>,
    capacity: usize,
    hits: AtomicU64,
    misses: AtomicU64,
}

/// The camera: position in millimetres, yaw and pitch in microradians, resolution, encoding.
type FrameKey = ([i64; 5], u32, ImageEncoding);

fn frame_key(p: Pose, pitch_deg: f64, resolution: u32, encoding: ImageEncoding) -> FrameKey {
    let (mm, urad) = (|m: f64| (m * 1e3).round() as i64, |r: f64| (r * 1e6).round() as i64);
    ([mm(p.x), mm(p.y), mm(p.z), urad(p.yaw), urad(pitch_deg.to_radians())], resolution, encoding)
}

impl FrameCache {
    /// A cache of at most `capacity` frames.
    pub fn new(capacity: usize) -> Self {
        FrameCache { frames: Mutex::default(), capacity, hits: AtomicU64::new(0), misses: AtomicU64::new(0) }
    }

    /// Frames served from the cache and frames rendered, so far.
    pub fn hits_and_misses(&self) -> (u64, u64) {
        (self.hits.load(Ordering::Relaxed), self.misses.load(Ordering::Relaxed))
    }

    fn get(&self, key: &FrameKey) -> Option<ImagePayload> {
        let found = self.frames.lock().unwrap_or_else(|p| p.into_inner()).get(key).cloned();
        let counter = if found.is_some() { &self.hits } else { &self.misses };
        counter.fetch_add(1, Ordering::Relaxed);
        found
    }

    fn put(&self, key: FrameKey, frame: &ImagePayload) {
        let mut frames = self.frames.lock().unwrap_or_else(|p| p.into_inner());
        if frames.len() < self.capacity {
            frames.insert(key, frame.clone());
        }
    }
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
            frames: None,
        }
    }

    /// Frames from `cache` where a vehicle there rendered the same camera before.
    pub fn with_frame_cache(mut self, cache: Arc<FrameCache>) -> Self {
        self.frames = Some(cache);
        self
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
        let p = self.pose;
        let key = frame_key(p, self.pitch_deg, self.resolution, self.encoding);
        if let Some(frame) = self.frames.as_ref().and_then(|c| c.get(&key)) {
            return Ok(frame);
        }
        let f = render(&self.city, &Camera::new(p, self.pitch_deg, self.resolution, self.resolution));
        let frame = ImagePayload::encode(self.encoding, f.width, f.height, &f.rgb)
            .map_err(|e| VehicleError::Camera(e.to_string()))?;
        if let Some(cache) = &self.frames {
            cache.put(key, &frame);
        }
        Ok(frame)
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

#[cfg(test)]
mod tests {
    use super::*;
    use dreamfly_sim::city::{CitySpec, Style};

    async fn frames_along(mut v: SimVehicle, actions: &[Action]) -> Vec<ImagePayload> {
        let mut frames = Vec::new();
        for &a in actions {
            frames.push(v.observe().await.expect("a frame"));
            v.execute(a).await.expect("a step");
        }
        frames
    }

    #[tokio::test]
    async fn cached_frames_are_the_frames_a_render_gives() {
        let city = Arc::new(City::generate(CitySpec::new(0, Style::SmallCity)));
        let start = Pose { x: 0.0, y: 0.0, z: 30.0, yaw: 0.0 };
        let route = [Action::TurnLeft, Action::Forward3, Action::TurnRight, Action::TurnLeft, Action::Up];
        let cache = Arc::new(FrameCache::new(16));
        let vehicle = || SimVehicle::new(city.clone(), start, -45.0, 32);
        let rendered = frames_along(vehicle(), &route).await;
        let first = frames_along(vehicle().with_frame_cache(cache.clone()), &route).await;
        let (hits, misses) = cache.hits_and_misses();
        assert_eq!(hits + misses, 5);
        assert_eq!((hits, misses), (1, 4), "TurnRight, TurnLeft came back to a camera seen before");
        let second = frames_along(vehicle().with_frame_cache(cache.clone()), &route).await;
        assert_eq!(first, rendered);
        assert_eq!(second, rendered);
        // Everything the second vehicle saw, the first had rendered.
        assert_eq!(cache.hits_and_misses(), (hits + 5, misses));
    }

    #[tokio::test]
    async fn a_full_cache_renders_without_keeping() {
        let city = Arc::new(City::generate(CitySpec::new(0, Style::SmallCity)));
        let start = Pose { x: 0.0, y: 0.0, z: 30.0, yaw: 0.0 };
        let cache = Arc::new(FrameCache::new(1));
        let route = [Action::Forward3, Action::Forward3];
        frames_along(SimVehicle::new(city.clone(), start, 0.0, 32).with_frame_cache(cache.clone()), &route).await;
        frames_along(SimVehicle::new(city, start, 0.0, 32).with_frame_cache(cache.clone()), &route).await;
        assert_eq!(cache.hits_and_misses(), (1, 3));
    }
}
