//! Benchmark routes: a start in free air, a goal beside a chosen landmark, the expert's
//! decisions between them and the poses they pass through.
//!
//! Classes follow OpenFly's {low, medium, high} × {short, average, long}; 'high' routes are
//! flown with the −45° camera. The episode's goal is the expert's final position (OpenFly's
//! `pos[-1]`); the landmark-side point the expert aimed for is kept as `target`.

use crate::city::{City, Landmark};
use crate::dynamics::{self, Limits};
use crate::expert::{self, ExpertConfig};
use crate::render::HIGH_PITCH_DEG;
use dreamfly_proto::{Action, Pose};
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::f64::consts::{PI, TAU};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DistanceClass {
    Short,
    Average,
    Long,
}

impl DistanceClass {
    pub const ALL: [DistanceClass; 3] = [DistanceClass::Short, DistanceClass::Average, DistanceClass::Long];

    /// Horizontal start→target distance in metres.
    pub fn range(self) -> (f64, f64) {
        match self {
            DistanceClass::Short => (40.0, 100.0),
            DistanceClass::Average => (100.0, 170.0),
            DistanceClass::Long => (170.0, 260.0),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            DistanceClass::Short => "short",
            DistanceClass::Average => "average",
            DistanceClass::Long => "long",
        }
    }

    pub fn from_name(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|c| c.name() == s)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AltitudeClass {
    Low,
    Medium,
    High,
}

impl AltitudeClass {
    pub const ALL: [AltitudeClass; 3] = [AltitudeClass::Low, AltitudeClass::Medium, AltitudeClass::High];

    /// Start altitude range in metres.
    pub fn range(self) -> (f64, f64) {
        match self {
            AltitudeClass::Low => (9.0, 21.0),
            AltitudeClass::Medium => (24.0, 45.0),
            AltitudeClass::High => (51.0, 81.0),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            AltitudeClass::Low => "low",
            AltitudeClass::Medium => "medium",
            AltitudeClass::High => "high",
        }
    }

    pub fn from_name(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|c| c.name() == s)
    }

    /// OpenFly's camera: −45° on 'high' routes, level otherwise.
    pub fn camera_pitch_deg(self) -> f64 {
        if self == AltitudeClass::High { HIGH_PITCH_DEG } else { 0.0 }
    }
}

/// One expert-flown route.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Route {
    /// Instance id of the landmark the route ends at.
    pub landmark: u32,
    pub distance: DistanceClass,
    pub altitude: AltitudeClass,
    pub pitch_deg: f64,
    /// The point beside the landmark the expert aimed for.
    pub target: [f64; 3],
    /// Decisions, ending with Stop.
    pub actions: Vec<Action>,
    /// `poses[i]` is where `actions[i]` is decided; the last is the goal.
    pub poses: Vec<Pose>,
}

impl Route {
    pub fn start(&self) -> Pose {
        self.poses[0]
    }

    pub fn goal(&self) -> [f64; 3] {
        self.poses[self.poses.len() - 1].position()
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RouteError {
    #[error("no free goal beside landmark {0}")]
    NoGoal(u32),
    #[error("no free start at the requested distance")]
    NoStart,
    #[error("expert: {0}")]
    Expert(#[from] expert::ExpertError),
    #[error("expert route has {0} decisions, over the limit")]
    TooLong(usize),
    #[error("merged expert action {index} ({action}) is blocked ({blocked:?}) on replay")]
    Blocked { index: usize, action: Action, blocked: dynamics::Blocked },
}

/// Decision limit of an episode (OpenFly's MAX_STEP); expert routes must fit in it.
pub const MAX_STEPS: usize = 100;

/// Tries once to build a route of the given classes ending at `landmark`.
pub fn sample<R: Rng>(
    city: &City,
    limits: &Limits,
    landmark: &Landmark,
    distance: DistanceClass,
    altitude: AltitudeClass,
    rng: &mut R,
    cfg: &ExpertConfig,
) -> Result<Route, RouteError> {
    let (a0, a1) = altitude.range();
    let start_z = 3.0 * (rng.random_range(a0..a1) / 3.0).round();
    let target = goal_beside(city, landmark, start_z, rng).ok_or(RouteError::NoGoal(landmark.instance))?;
    let (d0, d1) = distance.range();
    let margin = 10.0;
    let start = (0..40)
        .map(|_| {
            let d = rng.random_range(d0..d1);
            let ang = rng.random_range(0.0..TAU);
            let yaw = rng.random_range(-PI..PI);
            Pose::new(target[0] + d * ang.cos(), target[1] + d * ang.sin(), start_z, yaw)
        })
        .find(|p| {
            p.x.abs() < city.half_extent - margin
                && p.y.abs() < city.half_extent - margin
                && !city.occupied(p.position(), dynamics::EXPERT_CLEARANCE + 1.0)
        })
        .ok_or(RouteError::NoStart)?;
    let actions = expert::plan(city, limits, start, target, cfg)?;
    if actions.len() > MAX_STEPS {
        return Err(RouteError::TooLong(actions.len()));
    }
    let mut poses = Vec::with_capacity(actions.len());
    let mut pose = start;
    for (index, &action) in actions.iter().enumerate() {
        poses.push(pose);
        let out = dynamics::step(city, limits, &pose, action);
        if let Some(blocked) = out.blocked {
            return Err(RouteError::Blocked { index, action, blocked });
        }
        pose = out.pose;
    }
    Ok(Route {
        landmark: landmark.instance,
        distance,
        altitude,
        pitch_deg: altitude.camera_pitch_deg(),
        target,
        actions,
        poses,
    })
}

/// A free point to stop at: above flat landmarks, beside tall ones, on the altitude lattice
/// of the start (so the expert can reach it exactly).
fn goal_beside<R: Rng>(city: &City, l: &Landmark, start_z: f64, rng: &mut R) -> Option<[f64; 3]> {
    let snap = |z: f64| start_z + 3.0 * ((z - start_z) / 3.0).round();
    (0..30).find_map(|_| {
        let p = if l.kind.is_flat() {
            let r = rng.random_range(0.0..l.radius * 0.5);
            let a = rng.random_range(0.0..TAU);
            [l.center[0] + r * a.cos(), l.center[1] + r * a.sin(), snap(rng.random_range(12.0..24.0))]
        } else {
            let r = l.radius + rng.random_range(6.0..14.0);
            let a = rng.random_range(0.0..TAU);
            let z = snap((l.height * rng.random_range(0.4..0.9)).clamp(9.0, 90.0));
            [l.center[0] + r * a.cos(), l.center[1] + r * a.sin(), z]
        };
        let free = p[2] >= 6.0 && !city.occupied(p, dynamics::UAV_RADIUS + 1.0) && city.in_bounds(p[0], p[1]);
        free.then_some(p)
    })
}

/// Flies a fixed action sequence open-loop through the dynamics and records the trajectory
/// (the expert check; the closed-loop agent goes through the edge loop instead).
pub fn fly(
    city: &City,
    limits: &Limits,
    start: Pose,
    actions: &[Action],
    goal: [f64; 3],
) -> crate::metrics::Trajectory {
    use crate::metrics::{EndReason, Trajectory};
    let mut pose = start;
    let mut traj = Trajectory {
        start: start.position(),
        goal,
        positions: Vec::new(),
        path_length: 0.0,
        collisions: 0,
        end: EndReason::StepLimit,
    };
    for &a in actions.iter().take(MAX_STEPS) {
        if a == Action::Stop {
            traj.end = EndReason::ActionStop;
            break;
        }
        let out = dynamics::step(city, limits, &pose, a);
        traj.collisions += (out.blocked == Some(dynamics::Blocked::Collision)) as u32;
        traj.path_length += out.travelled;
        pose = out.pose;
        traj.positions.push(pose.position());
    }
    traj
}

/// The unit tests' route `i` in `city`: the landmarks in turn, the distance and altitude
/// classes cycled (`None` when the expert finds no path).
#[cfg(test)]
pub(crate) fn cycled<R: Rng>(city: &City, i: usize, rng: &mut R) -> Option<Route> {
    let l = &city.landmarks[i % city.landmarks.len()];
    let (distance, altitude) = (DistanceClass::ALL[i % 3], AltitudeClass::ALL[i / 3 % 3]);
    sample(city, &Limits::default(), l, distance, altitude, rng, &ExpertConfig::default()).ok()
}
