//! The flight envelope: the edge's last check before a move is flown. The cloud plans from a
//! camera frame and may be wrong; the edge knows where the vehicle is and what its own sensors
//! see. A move that would leave the altitude band or the flying area, or run into something
//! the vehicle senses along its path, is not flown: the edge hovers, tells the console, and
//! asks the cloud again for the same step with the move named as vetoed (the plan's first
//! action is then none of the vetoed moves).
//!
//! Turns and Stop never move the vehicle and are never vetoed. A vehicle without obstacle
//! sensing in a direction ([`Vehicle::free_along`] is `None`) is checked against the geofence
//! only.

use crate::vehicle::Vehicle;
use dreamfly_proto::{Action, Pose};
use dreamfly_sim::city::City;
use dreamfly_sim::dynamics;
use dreamfly_sim::geometry::Ray;
use dreamfly_sim::render::trace;
use serde::{Deserialize, Serialize};

/// The `[envelope]` table of an edge's config.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvelopeConfig {
    /// Free space kept beyond the end of a move, metres (on top of the body, which
    /// [`Vehicle::free_along`] already accounts for).
    #[serde(default = "default_margin_m")]
    pub margin_m: f64,
    /// Lowest altitude a move may end at, metres above the take-off ground.
    #[serde(default = "default_min_altitude_m")]
    pub min_altitude_m: f64,
    /// Highest altitude a move may end at.
    #[serde(default = "default_max_altitude_m")]
    pub max_altitude_m: f64,
}

fn default_margin_m() -> f64 {
    0.5
}
// The benchmark's altitude band (the simulator's limits), so that every expert route fits.
fn default_min_altitude_m() -> f64 {
    dreamfly_sim::dynamics::Limits::default().min_altitude
}
fn default_max_altitude_m() -> f64 {
    dreamfly_sim::dynamics::Limits::default().max_altitude
}

impl Default for EnvelopeConfig {
    fn default() -> Self {
        EnvelopeConfig {
            margin_m: default_margin_m(),
            min_altitude_m: default_min_altitude_m(),
            max_altitude_m: default_max_altitude_m(),
        }
    }
}

impl EnvelopeConfig {
    /// Checks what serde cannot: finite, ordered, non-negative.
    pub fn validate(&self) -> Result<(), String> {
        let finite = [self.margin_m, self.min_altitude_m, self.max_altitude_m].iter().all(|v| v.is_finite());
        if !finite || self.margin_m < 0.0 || self.min_altitude_m >= self.max_altitude_m {
            return Err(format!(
                "envelope: margin_m {} must be ≥ 0 and min_altitude_m {} below max_altitude_m {}",
                self.margin_m, self.min_altitude_m, self.max_altitude_m
            ));
        }
        Ok(())
    }
}

/// Why a move was not flown.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Veto {
    /// It would end outside the altitude band.
    #[error("envelope: {action:?} would end at {z:.1} m, outside {min:.1}–{max:.1} m")]
    Altitude {
        /// The move.
        action: Action,
        /// Where it would end.
        z: f64,
        /// The band.
        min: f64,
        /// The band.
        max: f64,
    },
    /// It would leave the flying area.
    #[error("envelope: {action:?} would leave the flying area at ({x:.1}, {y:.1})")]
    Geofence {
        /// The move.
        action: Action,
        /// Where it would end.
        x: f64,
        /// Where it would end.
        y: f64,
    },
    /// The vehicle senses something closer than the move needs.
    #[error("envelope: {action:?} needs {needed:.1} m free, the vehicle senses {free:.1} m")]
    Obstacle {
        /// The move.
        action: Action,
        /// Free distance sensed along it.
        free: f64,
        /// Its length plus the margin.
        needed: f64,
    },
}

impl Veto {
    /// The vetoed move.
    pub fn action(&self) -> Action {
        match self {
            Veto::Altitude { action, .. } | Veto::Geofence { action, .. } | Veto::Obstacle { action, .. } => *action,
        }
    }
}

/// Whether `action` may be flown from where `vehicle` is now.
pub fn check<V: Vehicle>(cfg: &EnvelopeConfig, vehicle: &V, action: Action) -> Result<(), Veto> {
    if !action.translates() {
        return Ok(());
    }
    let from = vehicle.move_start();
    let to = action.apply(&from);
    if to.z < cfg.min_altitude_m || to.z > cfg.max_altitude_m {
        return Err(Veto::Altitude { action, z: to.z, min: cfg.min_altitude_m, max: cfg.max_altitude_m });
    }
    if vehicle.area().is_some_and(|a| !a.contains(to.x, to.y)) {
        return Err(Veto::Geofence { action, x: to.x, y: to.y });
    }
    let needed = from.distance(&to) + cfg.margin_m;
    match vehicle.free_along(from, to) {
        Some(free) if free < needed => Err(Veto::Obstacle { action, free, needed }),
        _ => Ok(()),
    }
}

/// Rays per side of each face of the simulated range sensor's grid (0.5 m apart over the
/// 3 m body), so no solid thicker than that passes between them unseen.
const FACE_RAYS: usize = 7;

/// The range sensing of a vehicle whose camera is rendered from `city` (the simulator, and a
/// MAVLink vehicle flown over a synthetic city): rays cast through the city toward `to` from a
/// grid over the faces of the body's box (the collision radius each way, as the simulator's
/// contact test has it) that look along the move, the depth a range sensor or depth camera
/// pointed that way would read. A ray from body point `from + δ` that hits at t means the body
/// touches after moving t; the free distance is the least t. `None` for no motion.
pub fn sensed_in_city(city: &City, from: Pose, to: Pose) -> Option<f64> {
    let p = from.position();
    let d = [to.x - from.x, to.y - from.y, to.z - from.z];
    let len = from.distance(&to);
    if len < 1e-9 {
        return None;
    }
    let u = [d[0] / len, d[1] / len, d[2] / len];
    let r = dynamics::UAV_RADIUS;
    let step = 2.0 * r / (FACE_RAYS - 1) as f64;
    let dir = [u[0] as f32, u[1] as f32, u[2] as f32];
    let mut free = f64::INFINITY;
    // Each face of the box whose outward normal points along the move (x, y or z).
    for axis in 0..3 {
        if u[axis].abs() < 1e-9 {
            continue;
        }
        let (a, b) = ((axis + 1) % 3, (axis + 2) % 3);
        for i in 0..FACE_RAYS {
            for j in 0..FACE_RAYS {
                let mut o = p;
                o[axis] += r * u[axis].signum();
                o[a] += -r + i as f64 * step;
                o[b] += -r + j as f64 * step;
                let ray = Ray::new([o[0] as f32, o[1] as f32, o[2] as f32], dir);
                free = free.min(trace(city, &ray).map_or(f64::INFINITY, |h| h.t as f64));
            }
        }
    }
    Some(free.max(0.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vehicle::{Area, Executed, VehicleError};
    use dreamfly_proto::ImagePayload;

    /// A vehicle at `pose` that senses `free` metres in every direction (`None`: no sensor).
    struct Probe {
        pose: Pose,
        free: Option<f64>,
    }

    impl Vehicle for Probe {
        fn mode(&self) -> String {
            "probe".into()
        }
        fn pose(&self) -> Pose {
            self.pose
        }
        async fn observe(&mut self) -> Result<ImagePayload, VehicleError> {
            Err(VehicleError::Camera("none".into()))
        }
        async fn execute(&mut self, _: Action) -> Result<Executed, VehicleError> {
            Err(VehicleError::Link("none".into()))
        }
        async fn hover(&mut self) -> Result<(), VehicleError> {
            Ok(())
        }
        async fn land(&mut self) -> Result<(), VehicleError> {
            Ok(())
        }
        async fn return_to_start(&mut self) -> Result<(), VehicleError> {
            Ok(())
        }
        fn free_along(&self, _: Pose, _: Pose) -> Option<f64> {
            self.free
        }
        fn area(&self) -> Option<Area> {
            Some(Area { x_min: -50.0, x_max: 50.0, y_min: -50.0, y_max: 50.0 })
        }
    }

    #[test]
    fn moves_are_checked_turns_never() {
        let cfg = EnvelopeConfig::default();
        let at = |x, z, free| Probe { pose: Pose::new(x, 0.0, z, 0.0), free };
        assert_eq!(check(&cfg, &at(0.0, 30.0, Some(20.0)), Action::Forward9), Ok(()));
        assert!(matches!(check(&cfg, &at(0.0, 30.0, Some(9.2)), Action::Forward9), Err(Veto::Obstacle { .. })));
        assert_eq!(check(&cfg, &at(0.0, 30.0, Some(0.0)), Action::TurnLeft), Ok(()), "turns are never vetoed");
        assert_eq!(check(&cfg, &at(0.0, 30.0, None), Action::Forward9), Ok(()), "no sensor: geofence only");
        assert!(matches!(check(&cfg, &at(45.0, 30.0, None), Action::Forward9), Err(Veto::Geofence { .. })));
        assert!(matches!(check(&cfg, &at(0.0, 4.0, None), Action::Down), Err(Veto::Altitude { .. })));
        let veto = check(&cfg, &at(0.0, 30.0, Some(2.0)), Action::Forward3).unwrap_err();
        assert_eq!(veto.action(), Action::Forward3);
        assert!(veto.to_string().contains("needs 3.5 m free"), "{veto}");
    }

    #[test]
    fn a_bad_band_is_refused() {
        assert!(
            EnvelopeConfig { min_altitude_m: 50.0, max_altitude_m: 10.0, ..Default::default() }.validate().is_err()
        );
        assert!(EnvelopeConfig { margin_m: f64::NAN, ..Default::default() }.validate().is_err());
        EnvelopeConfig::default().validate().unwrap();
    }
}

#[cfg(test)]
mod sensing {
    use super::*;
    use dreamfly_sim::city::{CitySpec, Style};
    use dreamfly_sim::dynamics::{Blocked, Limits};
    use rand::{Rng, SeedableRng};

    /// Every move the simulator would call a collision, the range sensing sees too (all but
    /// one in a thousand, below): random collision-free poses in both city styles, every move.
    #[test]
    fn the_sensing_sees_every_collision_the_simulator_would_count() {
        let mut missed = Vec::new();
        let mut collisions = 0;
        for (seed, style) in [(0, Style::BigCity), (1, Style::SmallCity), (2, Style::BigCity)] {
            let city = City::generate(CitySpec::new(seed, style));
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let h = city.half_extent * 0.9;
            let mut tried = 0;
            while tried < 3000 {
                let p = Pose::new(
                    rng.random_range(-h..h),
                    rng.random_range(-h..h),
                    rng.random_range(4.0..60.0),
                    rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
                );
                if city.occupied(p.position(), dynamics::UAV_RADIUS) {
                    continue;
                }
                tried += 1;
                for a in Action::ALL.into_iter().filter(|a| a.translates()) {
                    let out = dynamics::step(&city, &Limits::default(), &p, a);
                    if out.blocked == Some(Blocked::Collision) {
                        collisions += 1;
                        let to = a.apply(&p);
                        let free = sensed_in_city(&city, p, to).unwrap();
                        let needed = p.distance(&to) + EnvelopeConfig::default().margin_m;
                        if free >= needed {
                            missed.push((seed, p, a, free));
                        }
                    }
                }
            }
        }
        assert!(collisions > 500, "{collisions} collisions tried");
        // The simulator's contact test counts a cone's bounding cylinder as solid; a ray sees
        // the cone, so a move past a cone's narrow top can be a "collision" no sensor sees
        // (2 of 3,122 here). Everything else is seen.
        assert!(
            missed.len() * 1000 <= collisions,
            "{} of {collisions} collisions not sensed, e.g. {:?}",
            missed.len(),
            &missed[..missed.len().min(5)]
        );
    }
}
