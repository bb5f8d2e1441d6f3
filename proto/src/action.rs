//! The OpenFly action space: ids, names, pose effects and the 8-D label vectors.
//!
//! Ids and effects follow OpenFly-Platform's `train/eval.py` (`getPoseAfterMakeAction`, step
//! 3 m, 30° turns). The 8-D vectors `[stop, fwd, L, R, up, down, left, right]` carry
//! AerialVLN's values (forward = metres, turns = 15, vertical = 2, lateral = 5), not the physical
//! move, which is why they are a separate table and not derived from the effect.

use crate::pose::{Pose, wrap_yaw};
use serde::{Deserialize, Serialize};
use std::f64::consts::FRAC_PI_2;
use std::f64::consts::FRAC_PI_6;
use std::fmt;

/// One discrete UAV action, numbered as OpenFly numbers it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(try_from = "u8", into = "u8")]
#[repr(u8)]
pub enum Action {
    /// End the episode where the UAV is; no motion.
    Stop = 0,
    /// 3 m along the heading.
    Forward3 = 1,
    /// Yaw +30° (counter-clockwise), in place.
    TurnLeft = 2,
    /// Yaw −30° (clockwise), in place.
    TurnRight = 3,
    /// 3 m up (+z).
    Up = 4,
    /// 3 m down (−z).
    Down = 5,
    /// 3 m sideways to the left of the heading, yaw unchanged.
    Left = 6,
    /// 3 m sideways to the right of the heading, yaw unchanged.
    Right = 7,
    /// 6 m along the heading (two steps in one decision).
    Forward6 = 8,
    /// 9 m along the heading (three steps in one decision).
    Forward9 = 9,
}

/// Why a value is not an action.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ActionError {
    /// An id outside 0..=9 (signed, so a negative id from a dataset is reported as read).
    #[error("action id {0} is outside OpenFly's 0..=9")]
    UnknownId(i64),
    /// A label vector with no positive component, more than one, or a negative or non-finite one.
    #[error("label vector {0:?} has no single canonical action")]
    BadLabelVector([f32; 8]),
}

/// Metres per translation step (OpenFly's `step`).
pub const STEP_M: f64 = 3.0;
/// Radians per turn (30°).
pub const TURN_RAD: f64 = FRAC_PI_6;

impl Action {
    /// All actions in id order.
    pub const ALL: [Action; 10] = [
        Action::Stop,
        Action::Forward3,
        Action::TurnLeft,
        Action::TurnRight,
        Action::Up,
        Action::Down,
        Action::Left,
        Action::Right,
        Action::Forward6,
        Action::Forward9,
    ];

    /// Number of actions, |A|.
    pub const COUNT: usize = 10;

    /// OpenFly's id, 0..=9: what the wire and the datasets carry.
    pub fn id(self) -> u8 {
        self as u8
    }

    /// The action with OpenFly id `id`; [`ActionError::UnknownId`] outside 0..=9. Takes `i64`
    /// so that ids read from JSON or Python data need no lossy cast first.
    pub fn from_id(id: i64) -> Result<Action, ActionError> {
        usize::try_from(id).ok().and_then(|i| Action::ALL.get(i).copied()).ok_or(ActionError::UnknownId(id))
    }

    /// The snake_case name used in logs, the console and instructions' tests.
    pub fn name(self) -> &'static str {
        match self {
            Action::Stop => "stop",
            Action::Forward3 => "forward_3m",
            Action::TurnLeft => "turn_left",
            Action::TurnRight => "turn_right",
            Action::Up => "up",
            Action::Down => "down",
            Action::Left => "left",
            Action::Right => "right",
            Action::Forward6 => "forward_6m",
            Action::Forward9 => "forward_9m",
        }
    }

    /// The action whose [`Action::name`] is `name`, or `None`.
    pub fn from_name(name: &str) -> Option<Action> {
        Action::ALL.into_iter().find(|a| a.name() == name)
    }

    /// Forward distance in metres for the three forward actions, 0 otherwise.
    pub fn forward_m(self) -> f64 {
        match self {
            Action::Forward3 => STEP_M,
            Action::Forward6 => 2.0 * STEP_M,
            Action::Forward9 => 3.0 * STEP_M,
            _ => 0.0,
        }
    }

    /// The forward action covering `steps` 3 m steps (1..=3).
    pub fn forward_of_steps(steps: usize) -> Option<Action> {
        match steps {
            1 => Some(Action::Forward3),
            2 => Some(Action::Forward6),
            3 => Some(Action::Forward9),
            _ => None,
        }
    }

    /// Displacement in the world frame and yaw change when taken at heading `yaw`.
    pub fn delta(self, yaw: f64) -> ([f64; 3], f64) {
        let (s, c) = yaw.sin_cos();
        let lateral = |sign: f64| {
            let (ls, lc) = (yaw + sign * FRAC_PI_2).sin_cos();
            [STEP_M * lc, STEP_M * ls, 0.0]
        };
        match self {
            Action::Stop => ([0.0; 3], 0.0),
            Action::Forward3 | Action::Forward6 | Action::Forward9 => {
                let d = self.forward_m();
                ([d * c, d * s, 0.0], 0.0)
            }
            Action::TurnLeft => ([0.0; 3], TURN_RAD),
            Action::TurnRight => ([0.0; 3], -TURN_RAD),
            Action::Up => ([0.0, 0.0, STEP_M], 0.0),
            Action::Down => ([0.0, 0.0, -STEP_M], 0.0),
            Action::Left => (lateral(1.0), 0.0),
            Action::Right => (lateral(-1.0), 0.0),
        }
    }

    /// The pose after taking this action from `pose`, with no collision check (OpenFly's
    /// teleporting update; the simulator adds the check).
    pub fn apply(self, pose: &Pose) -> Pose {
        let (d, dyaw) = self.delta(pose.yaw);
        Pose { x: pose.x + d[0], y: pose.y + d[1], z: pose.z + d[2], yaw: wrap_yaw(pose.yaw + dyaw) }
    }

    /// True for the actions that translate the UAV (everything but Stop and the turns).
    pub fn translates(self) -> bool {
        !matches!(self, Action::Stop | Action::TurnLeft | Action::TurnRight)
    }

    /// AerialVLN-valued 8-D label `[stop, fwd, L, R, up, down, left, right]`.
    pub fn label_vector(self) -> [f32; 8] {
        let mut v = [0.0; 8];
        match self {
            Action::Stop => v[0] = 1.0,
            Action::Forward3 => v[1] = 3.0,
            Action::Forward6 => v[1] = 6.0,
            Action::Forward9 => v[1] = 9.0,
            Action::TurnLeft => v[2] = 15.0,
            Action::TurnRight => v[3] = 15.0,
            Action::Up => v[4] = 2.0,
            Action::Down => v[5] = 2.0,
            Action::Left => v[6] = 5.0,
            Action::Right => v[7] = 5.0,
        }
        v
    }

    /// Reads an 8-D label vector back. Exactly one component must be positive; the forward
    /// magnitude is snapped to the nearest of 3/6/9 m, which is the paper's "Forward 6m"
    /// fix: released records whose forward-6 vector is off its canonical value still map to
    /// [`Action::Forward6`], and [`Action::label_vector`] writes the canonical one.
    pub fn from_label_vector(v: &[f32; 8]) -> Result<Action, ActionError> {
        let bad = || ActionError::BadLabelVector(*v);
        if v.iter().any(|x| !x.is_finite() || *x < 0.0) {
            return Err(bad());
        }
        let mut nonzero = v.iter().enumerate().filter(|(_, x)| **x > 0.0);
        let (i, mag) = nonzero.next().ok_or_else(bad)?;
        if nonzero.next().is_some() {
            return Err(bad());
        }
        Ok(match i {
            0 => Action::Stop,
            1 if *mag <= 4.5 => Action::Forward3,
            1 if *mag <= 7.5 => Action::Forward6,
            1 => Action::Forward9,
            2 => Action::TurnLeft,
            3 => Action::TurnRight,
            4 => Action::Up,
            5 => Action::Down,
            6 => Action::Left,
            _ => Action::Right,
        })
    }
}

impl From<Action> for u8 {
    fn from(a: Action) -> u8 {
        a.id()
    }
}

impl TryFrom<u8> for Action {
    type Error = ActionError;
    fn try_from(id: u8) -> Result<Self, Self::Error> {
        Action::from_id(id as i64)
    }
}

impl fmt::Display for Action {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn close(a: &Pose, b: &Pose) -> bool {
        a.distance(b) < 1e-9 && (wrap_yaw(a.yaw - b.yaw)).abs() < 1e-9
    }

    #[test]
    fn ids_round_trip() {
        for a in Action::ALL {
            assert_eq!(Action::from_id(a.id() as i64), Ok(a));
            assert_eq!(Action::from_name(a.name()), Some(a));
            assert_eq!(Action::from_label_vector(&a.label_vector()), Ok(a));
        }
        assert_eq!(Action::from_id(10), Err(ActionError::UnknownId(10)));
        assert_eq!(Action::from_id(-1), Err(ActionError::UnknownId(-1)));
    }

    #[test]
    fn pose_effects_match_openfly() {
        let p = Pose::new(10.0, 20.0, 30.0, PI / 2.0); // facing +y
        assert!(close(&Action::Forward3.apply(&p), &Pose::new(10.0, 23.0, 30.0, PI / 2.0)));
        assert!(close(&Action::Forward6.apply(&p), &Pose::new(10.0, 26.0, 30.0, PI / 2.0)));
        assert!(close(&Action::Forward9.apply(&p), &Pose::new(10.0, 29.0, 30.0, PI / 2.0)));
        // Left of +y is -x; right is +x.
        assert!(close(&Action::Left.apply(&p), &Pose::new(7.0, 20.0, 30.0, PI / 2.0)));
        assert!(close(&Action::Right.apply(&p), &Pose::new(13.0, 20.0, 30.0, PI / 2.0)));
        assert!(close(&Action::Up.apply(&p), &Pose::new(10.0, 20.0, 33.0, PI / 2.0)));
        assert!(close(&Action::Down.apply(&p), &Pose::new(10.0, 20.0, 27.0, PI / 2.0)));
        assert!(close(&Action::TurnLeft.apply(&p), &Pose::new(10.0, 20.0, 30.0, 2.0 * PI / 3.0)));
        assert!(close(&Action::TurnRight.apply(&p), &Pose::new(10.0, 20.0, 30.0, PI / 3.0)));
        assert!(close(&Action::Stop.apply(&p), &p));
    }

    #[test]
    fn twelve_turns_are_a_circle_and_wrap() {
        let mut p = Pose::new(0.0, 0.0, 0.0, 0.0);
        for _ in 0..6 {
            p = Action::TurnLeft.apply(&p);
        }
        assert!((p.yaw.abs() - PI).abs() < 1e-12, "half a circle is ±π");
        for _ in 0..6 {
            p = Action::TurnLeft.apply(&p);
        }
        assert!(p.yaw.abs() < 1e-12);
    }

    #[test]
    fn label_vectors_reject_ambiguity_and_snap_forward() {
        let mut v = [0.0f32; 8];
        assert!(Action::from_label_vector(&v).is_err());
        v[1] = 3.0;
        v[2] = 15.0;
        assert!(Action::from_label_vector(&v).is_err());
        let mut f6 = [0.0f32; 8];
        f6[1] = 5.0; // an off-canonical forward-6 record
        assert_eq!(Action::from_label_vector(&f6), Ok(Action::Forward6));
        assert_eq!(Action::Forward6.label_vector()[1], 6.0);
        let mut nan = [0.0f32; 8];
        nan[3] = f32::NAN;
        assert!(Action::from_label_vector(&nan).is_err());
    }

    #[test]
    fn serialises_as_its_id() {
        let bytes = rmp_serde::to_vec(&Action::Forward9).unwrap();
        assert_eq!(bytes, vec![9]);
        assert!(rmp_serde::from_slice::<Action>(&[42]).is_err());
    }
}
