//! Poses in the world frame: x, y horizontal, z up (metres), yaw counter-clockwise from +x.
//!
//! This is the frame of the simulator, the datasets and every message. MAVLink's NED frame is
//! converted at the edge, in one place; nothing here knows about it.

use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Position and heading of a UAV. Yaw is kept wrapped to [-π, π).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Pose {
    /// Metres east (the world frame is ENU; the edge alone maps it to MAVLink's NED).
    pub x: f64,
    /// Metres north.
    pub y: f64,
    /// Metres up.
    pub z: f64,
    /// Heading in radians, counter-clockwise (a left turn is positive).
    pub yaw: f64,
}

impl Pose {
    /// A pose at (x, y, z) metres with `yaw` radians, wrapped to [-π, π). Prefer it to a struct
    /// literal, which keeps yaw as given.
    pub fn new(x: f64, y: f64, z: f64, yaw: f64) -> Self {
        Pose { x, y, z, yaw: wrap_yaw(yaw) }
    }

    /// `[x, y, z]` in metres.
    pub fn position(&self) -> [f64; 3] {
        [self.x, self.y, self.z]
    }

    /// Straight-line 3-D distance between two poses' positions.
    pub fn distance(&self, other: &Pose) -> f64 {
        distance(self.position(), other.position())
    }

    /// True when every component is finite (a pose from outside the process may not be).
    pub fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.z.is_finite() && self.yaw.is_finite()
    }
}

/// 3-D Euclidean distance between two world-frame points, in metres.
pub fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
}

/// Wraps an angle to [-π, π), OpenFly's convention.
pub fn wrap_yaw(yaw: f64) -> f64 {
    let w = (yaw + PI).rem_euclid(2.0 * PI) - PI;
    // rem_euclid can return exactly 2π for tiny negative inputs through rounding.
    if w >= PI { w - 2.0 * PI } else { w }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_is_half_open() {
        assert_eq!(wrap_yaw(PI), -PI);
        assert_eq!(wrap_yaw(-PI), -PI);
        assert!((wrap_yaw(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-12);
        assert!((wrap_yaw(-7.0 * PI / 6.0) - 5.0 * PI / 6.0).abs() < 1e-12);
        for i in -100..100 {
            let w = wrap_yaw(i as f64 * 0.37);
            assert!((-PI..PI).contains(&w));
        }
    }

    #[test]
    fn distance_is_3d() {
        let a = Pose::new(0.0, 0.0, 0.0, 0.0);
        let b = Pose::new(3.0, 4.0, 12.0, 1.0);
        assert_eq!(a.distance(&b), 13.0);
    }
}
