//! World ENU (x east, y north, z up, yaw counter-clockwise from east — every message and the
//! simulator) ↔ MAVLink local NED (x north, y east, z down, yaw clockwise from north). Nothing
//! else converts frames.

use ::mavlink::dialects::ardupilotmega::MavFrame;
use dreamfly_proto::Pose;
use dreamfly_proto::pose::wrap_yaw;
use std::f64::consts::FRAC_PI_2;

/// ArduPilot's frame 9 for body-relative moves (the project's vehicle takes it, as ArduCopter
/// does). MAVLink deprecated the name in favour of BODY_FRD, but ArduCopter's GUIDED mode
/// documents and accepts 9.
#[allow(deprecated)]
pub const BODY_OFFSET_NED: MavFrame = MavFrame::MAV_FRAME_BODY_OFFSET_NED;

/// The "position only" type mask (ignore velocity, acceleration, yaw and yaw rate): ArduCopter
/// then turns toward its direction of travel, so the edge never sends it.
pub const POSITION_ONLY: u16 = 3576;

/// The position + yaw mask (ignore velocity, acceleration and yaw rate): how the edge steers
/// both firmwares.
pub const POSITION_AND_YAW: u16 = 2552;

/// A MAVLink LOCAL_NED position and heading (radians, clockwise from north).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Ned {
    /// North of the origin, metres.
    pub n: f64,
    /// East of the origin, metres.
    pub e: f64,
    /// Below the origin, metres (negative in the air).
    pub d: f64,
    /// Heading, radians clockwise from north.
    pub yaw: f64,
}

/// A world pose in the autopilot's LOCAL_NED; `origin` is the world position of the
/// autopilot's local origin (its home).
pub fn to_ned(p: &Pose, origin: [f64; 3]) -> Ned {
    Ned { n: p.y - origin[1], e: p.x - origin[0], d: -(p.z - origin[2]), yaw: wrap_yaw(FRAC_PI_2 - p.yaw) }
}

/// The inverse of [`to_ned`]: a LOCAL_NED position and heading as a world pose.
pub fn from_ned(n: &Ned, origin: [f64; 3]) -> Pose {
    Pose::new(n.e + origin[0], n.n + origin[1], -n.d + origin[2], FRAC_PI_2 - n.yaw)
}

/// A body offset (forward, right, down) turned into a NED displacement at heading `yaw`.
pub fn body_to_ned(offset: [f64; 3], yaw: f64) -> [f64; 3] {
    let (s, c) = yaw.sin_cos();
    [offset[0] * c - offset[1] * s, offset[0] * s + offset[1] * c, offset[2]]
}

#[cfg(test)]
mod tests {
    use super::*;
    use dreamfly_proto::Action;

    fn close(a: &Pose, b: &Pose) -> bool {
        (a.x - b.x).abs() < 1e-9
            && (a.y - b.y).abs() < 1e-9
            && (a.z - b.z).abs() < 1e-9
            && wrap_yaw(a.yaw - b.yaw).abs() < 1e-9
    }

    #[test]
    fn enu_ned_round_trip_and_axes() {
        let origin = [10.0, -5.0, 2.0];
        let p = Pose::new(13.0, -1.0, 32.0, 0.3);
        assert!(close(&from_ned(&to_ned(&p, origin), origin), &p));
        // Facing east in ENU (yaw 0) is heading 90° in NED; north (yaw π/2) is heading 0.
        let east = to_ned(&Pose::new(10.0, -5.0, 12.0, 0.0), origin);
        assert_eq!((east.n, east.e, east.d), (0.0, 0.0, -10.0));
        assert!((east.yaw - FRAC_PI_2).abs() < 1e-12);
        assert!(to_ned(&Pose::new(0.0, 0.0, 0.0, FRAC_PI_2), [0.0; 3]).yaw.abs() < 1e-12);
    }

    #[test]
    fn body_offsets_turn_with_the_heading() {
        // Heading 90° (east): forward is +e, right is −n.
        let [n, e, d] = body_to_ned([2.0, 1.0, -3.0], FRAC_PI_2);
        assert!((n + 1.0).abs() < 1e-12 && (e - 2.0).abs() < 1e-12 && d == -3.0);
    }

    #[test]
    fn actions_in_ned_agree_with_the_world_action_model() {
        // An action applied in the world and carried into NED lands where its NED body offset
        // says: the frames agree at every heading, so targets computed either way are the same.
        let origin = [3.0, 4.0, 0.0];
        for yaw in [0.0, 0.7, 2.5, -1.9] {
            let p = Pose::new(20.0, 30.0, 40.0, yaw);
            let ned = to_ned(&p, origin);
            for (a, body) in [
                (Action::Forward6, [6.0, 0.0, 0.0]),
                (Action::Left, [0.0, -3.0, 0.0]),
                (Action::Right, [0.0, 3.0, 0.0]),
                (Action::Up, [0.0, 0.0, -3.0]),
                (Action::Down, [0.0, 0.0, 3.0]),
            ] {
                let d = body_to_ned(body, ned.yaw);
                let got = from_ned(&Ned { n: ned.n + d[0], e: ned.e + d[1], d: ned.d + d[2], yaw: ned.yaw }, origin);
                assert!(close(&got, &a.apply(&p)), "{a:?} at yaw {yaw}: {got:?} vs {:?}", a.apply(&p));
            }
            // A left turn is counter-clockwise in ENU: the NED heading goes down by 30°.
            let turned = to_ned(&Action::TurnLeft.apply(&p), origin);
            assert!((wrap_yaw(turned.yaw - ned.yaw) + 30f64.to_radians()).abs() < 1e-9);
        }
    }
}
