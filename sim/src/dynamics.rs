//! OpenFly's pose update per action, plus what OpenFly lacks: a swept collision check and
//! altitude and city bounds. A blocked move leaves the UAV where it was and says why; the
//! metrics count collisions from that.

use crate::city::City;
use dreamfly_proto::{Action, Pose};
use serde::{Deserialize, Serialize};

/// Radius of the sphere the UAV is checked as, in metres.
pub const UAV_RADIUS: f64 = 1.5;
/// Spacing of the swept check's samples along a move.
pub const SWEEP_SPACING: f64 = 0.75;
/// Clearance the expert plans with: one sample spacing more than the UAV, so that any way of
/// cutting its path into moves (3 m steps while planning, 9 m merged moves when replayed)
/// passes the swept check at [`UAV_RADIUS`].
pub const EXPERT_CLEARANCE: f64 = UAV_RADIUS + SWEEP_SPACING;

/// Allowed altitudes (metres above ground).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Limits {
    pub min_altitude: f64,
    pub max_altitude: f64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits { min_altitude: 3.0, max_altitude: 200.0 }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Blocked {
    /// The swept UAV would touch a building, a landmark or the ground.
    Collision,
    /// The move would leave the altitude limits.
    Altitude,
    /// The move would leave the city's extent.
    OutOfBounds,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutcome {
    pub pose: Pose,
    pub blocked: Option<Blocked>,
    /// Distance actually travelled (0 when blocked or turning).
    pub travelled: f64,
}

/// Applies one action with the checks. Turns and Stop are never blocked.
pub fn step(city: &City, limits: &Limits, pose: &Pose, action: Action) -> StepOutcome {
    step_with_clearance(city, limits, pose, action, UAV_RADIUS)
}

/// [`step`] with the UAV checked as a sphere of `radius`.
pub fn step_with_clearance(city: &City, limits: &Limits, pose: &Pose, action: Action, radius: f64) -> StepOutcome {
    let next = action.apply(pose);
    if !action.translates() {
        return StepOutcome { pose: next, blocked: None, travelled: 0.0 };
    }
    let blocked = if next.z < limits.min_altitude || next.z > limits.max_altitude {
        Some(Blocked::Altitude)
    } else if !city.in_bounds(next.x, next.y) {
        Some(Blocked::OutOfBounds)
    } else if !segment_free(city, pose.position(), next.position(), radius) {
        Some(Blocked::Collision)
    } else {
        None
    };
    match blocked {
        Some(_) => StepOutcome { pose: *pose, blocked, travelled: 0.0 },
        None => StepOutcome { pose: next, blocked: None, travelled: pose.distance(&next) },
    }
}

/// True when a sphere of `radius` can move from `a` to `b` touching nothing.
pub fn segment_free(city: &City, a: [f64; 3], b: [f64; 3], radius: f64) -> bool {
    let len = dreamfly_proto::pose::distance(a, b);
    let n = (len / SWEEP_SPACING).ceil().max(1.0) as usize;
    (1..=n).all(|i| {
        let s = i as f64 / n as f64;
        let p = [a[0] + (b[0] - a[0]) * s, a[1] + (b[1] - a[1]) * s, a[2] + (b[2] - a[2]) * s];
        !city.occupied(p, radius)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::city::{CitySpec, Style};

    #[test]
    fn blocked_moves_stay_put_and_say_why() {
        let city = City::generate(CitySpec::new(4, Style::BigCity));
        let lim = Limits::default();
        let b = city.buildings.iter().find(|b| b.height > 20.0).unwrap();
        let [x0, y0, _, y1] = b.footprint;
        // 2.5 m in front of a wall, facing it: a 3 m step would enter the building.
        let p = Pose::new(x0 - 2.5 - UAV_RADIUS, (y0 + y1) / 2.0, 10.0, 0.0);
        assert!(!city.occupied(p.position(), UAV_RADIUS));
        let o = step(&city, &lim, &p, Action::Forward3);
        assert_eq!((o.blocked, o.pose, o.travelled), (Some(Blocked::Collision), p, 0.0));
        // Swept, not sampled at the end only: 9 m through a 1 m wall would otherwise pass.
        let thin = city.buildings.iter().find(|b| b.footprint[2] - b.footprint[0] > 12.0).unwrap();
        let q =
            Pose::new(thin.footprint[0] - 2.0 - UAV_RADIUS, (thin.footprint[1] + thin.footprint[3]) / 2.0, 5.0, 0.0);
        assert_eq!(step(&city, &lim, &q, Action::Forward9).blocked, Some(Blocked::Collision));
        let turned = step(&city, &lim, &p, Action::TurnLeft);
        assert_eq!(turned.blocked, None);
        let low = Pose::new(0.0, 0.0, 4.0, 0.0);
        assert_eq!(step(&city, &lim, &low, Action::Down).blocked, Some(Blocked::Altitude));
        let edge = Pose::new(city.half_extent - 1.0, 0.0, 250.0 - 60.0, 0.0);
        assert_eq!(step(&city, &lim, &edge, Action::Forward3).blocked, Some(Blocked::OutOfBounds));
    }
}
