//! World ENU (x east, y north, z up, yaw counter-clockwise from east — every message and the
//! simulator) ↔ MAVLink local NED (x north, y east, z down, yaw clockwise from north), and the
//! OpenFly actions as ArduPilot body-frame offsets. Nothing else converts frames.

use ::mavlink::dialects::ardupilotmega::MavFrame;
use dreamfly_proto::pose::wrap_yaw;
use dreamfly_proto::{Action, Pose};
use std::f64::consts::FRAC_PI_2;

/// ArduPilot's frame 9 for body-relative moves. MAVLink deprecated the name in favour of
/// BODY_FRD, but ArduCopter's GUIDED mode documents and accepts 9.
#[allow(deprecated)]
pub const BODY_OFFSET_NED: MavFrame = MavFrame::MAV_FRAME_BODY_OFFSET_NED;

/// ArduPilot's "position only" type mask (ignore velocity, acceleration, yaw and yaw rate).
pub const POSITION_ONLY: u16 = 3576;

/// PX4's offboard position + yaw mask (ignore velocity, acceleration and yaw rate).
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

/// The move of a translating action in the body frame (forward, right, down), metres — what
/// SET_POSITION_TARGET_LOCAL_NED wants in MAV_FRAME_BODY_OFFSET_NED. `None` for turns and Stop.
pub fn body_offset(a: Action) -> Option<[f64; 3]> {
    if !a.translates() {
        return None;
    }
    // At yaw 0 the world delta is in body axes: forward = +x, left = +y, up = +z.
    let (d, _) = a.delta(0.0);
    Some([d[0], -d[1], -d[2]])
}

/// A turn as MAV_CMD_CONDITION_YAW's (angle in degrees, direction: −1 counter-clockwise, 1
/// clockwise). `None` for actions that do not turn.
pub fn yaw_command(a: Action) -> Option<(f64, f32)> {
    let (_, dyaw) = a.delta(0.0);
    if dyaw == 0.0 {
        return None;
    }
    Some((dyaw.abs().to_degrees(), if dyaw > 0.0 { -1.0 } else { 1.0 }))
}

/// A body offset (forward, right, down) turned into a NED displacement at heading `yaw`.
pub fn body_to_ned(offset: [f64; 3], yaw: f64) -> [f64; 3] {
    let (s, c) = yaw.sin_cos();
    [offset[0] * c - offset[1] * s, offset[0] * s + offset[1] * c, offset[2]]
}

#[cfg(test)]
mod tests {
    use super::*;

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
    fn actions_become_body_offsets_and_yaw_commands() {
        assert_eq!(body_offset(Action::Forward9), Some([9.0, 0.0, 0.0]));
        assert!(body_offset(Action::TurnLeft).is_none() && body_offset(Action::Stop).is_none());
        let [_, right, _] = body_offset(Action::Right).unwrap();
        let [_, left, _] = body_offset(Action::Left).unwrap();
        assert!(right > 0.0 && left < 0.0);
        assert!(body_offset(Action::Up).unwrap()[2] < 0.0, "up is negative down");
        let (deg, dir) = yaw_command(Action::TurnLeft).unwrap();
        assert!((deg - 30.0).abs() < 1e-9 && dir == -1.0, "left is counter-clockwise");
        assert_eq!(yaw_command(Action::TurnRight).map(|(_, d)| d), Some(1.0));
        assert!(yaw_command(Action::Up).is_none());
    }

    #[test]
    fn body_moves_agree_with_the_world_action_model() {
        // The same action from the same pose lands in the same place whichever frame computes it.
        let origin = [3.0, 4.0, 0.0];
        for yaw in [0.0, 0.7, 2.5, -1.9] {
            let p = Pose::new(20.0, 30.0, 40.0, yaw);
            for a in [Action::Forward6, Action::Left, Action::Right, Action::Up, Action::Down] {
                let want = a.apply(&p);
                let ned = to_ned(&p, origin);
                let d = body_to_ned(body_offset(a).unwrap(), ned.yaw);
                let got = from_ned(&Ned { n: ned.n + d[0], e: ned.e + d[1], d: ned.d + d[2], yaw: ned.yaw }, origin);
                assert!(close(&got, &want), "{a:?} at yaw {yaw}: {got:?} vs {want:?}");
            }
        }
    }
}
