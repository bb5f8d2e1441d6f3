//! Autopilot parameters as they travel in PARAM_VALUE / PARAM_SET: one `f32` field whatever
//! the parameter's type. PX4 packs an integer's bytes into it (MAVLink's bytewise encoding);
//! ArduPilot casts the integer to a float. The type comes from the autopilot's own PARAM_VALUE,
//! so the edge reads a parameter before it sets one ([`super::autopilot::MavlinkVehicle`]).

use super::Firmware;
use ::mavlink::dialects::ardupilotmega::MavParamType;

/// One PARAM_VALUE from the vehicle.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamValue {
    /// The parameter's id (at most 16 ASCII characters).
    pub name: String,
    /// The value field as sent (packed per firmware).
    pub raw: f32,
    /// Its type, as the autopilot declares it.
    pub kind: MavParamType,
}

impl ParamValue {
    /// The value, unpacked the way `firmware` packs it.
    pub fn value(&self, firmware: Firmware) -> f64 {
        decode(firmware, self.kind, self.raw)
    }
}

/// A name a PARAM_SET can carry: 1 to 16 characters, ASCII letters, digits and `_`.
pub fn check_name(name: &str) -> Result<(), String> {
    if name.is_empty() || name.len() > 16 {
        return Err(format!("{name:?}: a MAVLink parameter name has 1 to 16 characters"));
    }
    if !name.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_') {
        return Err(format!("{name:?}: a MAVLink parameter name is ASCII letters, digits and '_'"));
    }
    Ok(())
}

/// An integer type's size in bytes and range; `None` for the float types.
fn integer(kind: MavParamType) -> Option<(usize, i64, i64)> {
    use MavParamType::*;
    match kind {
        MAV_PARAM_TYPE_UINT8 => Some((1, 0, u8::MAX.into())),
        MAV_PARAM_TYPE_INT8 => Some((1, i8::MIN.into(), i8::MAX.into())),
        MAV_PARAM_TYPE_UINT16 => Some((2, 0, u16::MAX.into())),
        MAV_PARAM_TYPE_INT16 => Some((2, i16::MIN.into(), i16::MAX.into())),
        MAV_PARAM_TYPE_UINT32 => Some((4, 0, u32::MAX.into())),
        MAV_PARAM_TYPE_INT32 => Some((4, i32::MIN.into(), i32::MAX.into())),
        // 64-bit integers do not fit the 4-byte field; they are refused in `encode`.
        MAV_PARAM_TYPE_UINT64 | MAV_PARAM_TYPE_INT64 => Some((8, i64::MIN, i64::MAX)),
        MAV_PARAM_TYPE_REAL32 | MAV_PARAM_TYPE_REAL64 => None,
    }
}

/// Packs `value` for a parameter of type `kind` on `firmware`, or says why it cannot be.
pub fn encode(firmware: Firmware, kind: MavParamType, value: f64) -> Result<f32, String> {
    if !value.is_finite() {
        return Err(format!("{value} is not a number a parameter can hold"));
    }
    let Some((bytes, min, max)) = integer(kind) else {
        return match kind {
            MavParamType::MAV_PARAM_TYPE_REAL64 => Err("a 64-bit float parameter does not fit PARAM_SET".into()),
            _ if value.abs() > f64::from(f32::MAX) => Err(format!("{value} is out of a 32-bit float's range")),
            _ => Ok(value as f32),
        };
    };
    if bytes == 8 {
        return Err(format!("a {kind:?} parameter does not fit PARAM_SET"));
    }
    if value.fract() != 0.0 || value < min as f64 || value > max as f64 {
        return Err(format!("{value} is not a {kind:?} (an integer in {min}..={max})"));
    }
    let v = value as i64;
    Ok(match firmware {
        // A float holds integers exactly only up to 2^24.
        Firmware::ArduPilot if v.abs() > 1 << 24 => {
            return Err(format!("{value}: ArduPilot's float field holds integers exactly only up to 2^24"));
        }
        Firmware::ArduPilot => v as f32,
        Firmware::Px4 => {
            // The value's own little-endian bytes, the rest zero.
            let mut word = [0u8; 4];
            word[..bytes].copy_from_slice(&v.to_le_bytes()[..bytes]);
            f32::from_bits(u32::from_le_bytes(word))
        }
    })
}

/// Unpacks a PARAM_VALUE's field for a parameter of type `kind` from `firmware`.
pub fn decode(firmware: Firmware, kind: MavParamType, raw: f32) -> f64 {
    let Some((bytes, min, _)) = integer(kind).filter(|&(bytes, ..)| bytes < 8) else { return f64::from(raw) };
    match firmware {
        Firmware::ArduPilot => f64::from(raw),
        Firmware::Px4 => {
            let word = raw.to_bits().to_le_bytes();
            let mut wide = [0u8; 8];
            wide[..bytes].copy_from_slice(&word[..bytes]);
            // Signed types sign-extend from their top bit.
            if min < 0 && word[bytes - 1] & 0x80 != 0 {
                wide[bytes..].fill(0xff);
            }
            i64::from_le_bytes(wide) as f64
        }
    }
}

/// Whether the vehicle's value is the one asked for: integers exactly, floats to an `f32`'s
/// precision.
pub fn same(kind: MavParamType, got: f64, want: f64) -> bool {
    match integer(kind) {
        Some(_) => got == want,
        None => (got as f32) == (want as f32),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use MavParamType::*;
    use proptest::prelude::*;

    #[test]
    fn px4_packs_integers_bytewise_and_ardupilot_casts_them() {
        assert_eq!(encode(Firmware::Px4, MAV_PARAM_TYPE_INT32, 4.0).unwrap().to_bits(), 4);
        assert_eq!(encode(Firmware::Px4, MAV_PARAM_TYPE_INT32, -1.0).unwrap().to_bits(), u32::MAX);
        assert_eq!(encode(Firmware::Px4, MAV_PARAM_TYPE_INT8, -1.0).unwrap().to_bits(), 0xff);
        assert_eq!(encode(Firmware::ArduPilot, MAV_PARAM_TYPE_INT8, -1.0).unwrap(), -1.0);
        assert_eq!(encode(Firmware::Px4, MAV_PARAM_TYPE_REAL32, 1.8).unwrap(), 1.8f32);
        assert_eq!(decode(Firmware::Px4, MAV_PARAM_TYPE_INT32, f32::from_bits(4)), 4.0);
        assert_eq!(decode(Firmware::Px4, MAV_PARAM_TYPE_INT16, f32::from_bits(0xffff)), -1.0);
        assert_eq!(decode(Firmware::Px4, MAV_PARAM_TYPE_UINT16, f32::from_bits(0xffff)), 65535.0);
    }

    #[test]
    fn values_a_parameter_cannot_hold_are_refused_with_the_reason() {
        let refused = |kind, v| encode(Firmware::Px4, kind, v).unwrap_err();
        assert!(refused(MAV_PARAM_TYPE_INT32, 1.5).contains("integer"));
        assert!(refused(MAV_PARAM_TYPE_UINT8, 256.0).contains("0..=255"));
        assert!(refused(MAV_PARAM_TYPE_UINT8, -1.0).contains("0..=255"));
        assert!(refused(MAV_PARAM_TYPE_INT64, 1.0).contains("does not fit"));
        assert!(refused(MAV_PARAM_TYPE_REAL64, 1.0).contains("does not fit"));
        assert!(refused(MAV_PARAM_TYPE_REAL32, f64::NAN).contains("not a number"));
        assert!(refused(MAV_PARAM_TYPE_REAL32, 1e300).contains("range"));
    }

    #[test]
    fn names_are_what_param_set_can_carry() {
        assert!(check_name("MPC_XY_P").is_ok());
        assert!(check_name("EKF2_GPS_P_NOISE").is_ok());
        assert!(check_name("").is_err());
        assert!(check_name("SEVENTEEN_CHARS_X").is_err());
        assert!(check_name("MPC XY").is_err());
        assert!(check_name("MPC_É").is_err());
    }

    proptest! {
        #[test]
        fn every_integer_round_trips_on_both_firmwares(v in any::<i32>(), k in 0usize..6, px4 in any::<bool>()) {
            let kind = [MAV_PARAM_TYPE_UINT8, MAV_PARAM_TYPE_INT8, MAV_PARAM_TYPE_UINT16, MAV_PARAM_TYPE_INT16,
                MAV_PARAM_TYPE_UINT32, MAV_PARAM_TYPE_INT32][k];
            let firmware = if px4 { Firmware::Px4 } else { Firmware::ArduPilot };
            let (_, min, max) = integer(kind).unwrap();
            let v = (i64::from(v)).clamp(min, max) as f64;
            match encode(firmware, kind, v) {
                Ok(raw) => prop_assert!(same(kind, decode(firmware, kind, raw), v), "{kind:?} {v} on {firmware:?}"),
                // ArduPilot's cast would lose integers past 2^24: refused, never another value sent.
                Err(e) => prop_assert!(!px4 && v.abs() > f64::from(1 << 24), "{kind:?} {v}: {e}"),
            }
        }
    }
}
