//! The MAVLink backend (DESIGN §7): fly an autopilot — ArduCopter in GUIDED or PX4 in OFFBOARD,
//! a SITL instance or the project's own [`copter_sim`] — with the built-in renderer as its camera.
//!
//! [`frame`] is the one place where the world's ENU meets MAVLink's NED; [`autopilot`] is the
//! `Vehicle` over a MAVLink link, `streams` its background tasks (reader, heartbeat, setpoints); [`copter_sim`] is a MAVLink vehicle with ArduCopter GUIDED
//! (or PX4 OFFBOARD) semantics for tests and for `dreamfly sim-vehicle`. The two firmwares
//! differ in how modes are numbered and how the vehicle is steered; [`Firmware`] says which.

pub mod autopilot;
pub mod check;
pub mod copter_sim;
pub mod frame;
pub mod params;
mod streams;

/// The landed state [`autopilot::MavlinkVehicle::landed_state`] reports.
pub use ::mavlink::dialects::ardupilotmega::MavLandedState;
pub use streams::Notice;

use ::mavlink::dialects::ardupilotmega::MavAutopilot;
use serde::{Deserialize, Serialize};

/// ArduCopter custom modes used here.
pub mod mode {
    /// Manual flight; where a copter starts.
    pub const STABILIZE: u32 = 0;
    /// The mode the edge steers in (position targets, yaw commands).
    pub const GUIDED: u32 = 4;
    /// Position hold under the autopilot's own control.
    pub const LOITER: u32 = 5;
    /// Return to launch: the return failsafe.
    pub const RTL: u32 = 6;
    /// Land where it is.
    pub const LAND: u32 = 9;
    /// Stop now and hold: the edge's hover.
    pub const BRAKE: u32 = 17;
}

/// PX4 custom modes: the main mode in byte 2 and the sub mode in byte 3 of `custom_mode`
/// (PX4's `px4_custom_mode` union).
pub mod px4 {
    /// The `custom_mode` of a main mode and a sub mode.
    pub const fn custom_mode(main: u8, sub: u8) -> u32 {
        ((main as u32) << 16) | ((sub as u32) << 24)
    }
    /// Manual flight.
    pub const MANUAL: u32 = custom_mode(1, 0);
    /// Position control (the pilot's stick, position held).
    pub const POSCTL: u32 = custom_mode(3, 0);
    /// Hold where it is; where PX4 goes when the OFFBOARD stream stops.
    pub const AUTO_LOITER: u32 = custom_mode(4, 3);
    /// Return to launch: the return failsafe.
    pub const AUTO_RTL: u32 = custom_mode(4, 5);
    /// Land where it is.
    pub const AUTO_LAND: u32 = custom_mode(4, 6);
    /// Follow the streamed setpoints: the mode the edge steers in.
    pub const OFFBOARD: u32 = custom_mode(6, 0);

    /// The (main, sub) modes of a `custom_mode`.
    pub fn main_sub(mode: u32) -> (u8, u8) {
        (((mode >> 16) & 0xff) as u8, ((mode >> 24) & 0xff) as u8)
    }
}

/// Which autopilot is on the other end: decides mode numbers and steering.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Firmware {
    /// ArduCopter: GUIDED, each position + heading target sent once, NAV_TAKEOFF.
    #[default]
    ArduPilot,
    /// PX4: OFFBOARD with a streamed absolute LOCAL_NED setpoint (position + yaw); hover holds it.
    Px4,
}

impl Firmware {
    /// The firmware a HEARTBEAT's `autopilot` field names, if we fly it.
    pub fn from_autopilot(a: MavAutopilot) -> Option<Firmware> {
        match a {
            MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA => Some(Firmware::ArduPilot),
            MavAutopilot::MAV_AUTOPILOT_PX4 => Some(Firmware::Px4),
            _ => None,
        }
    }

    /// The HEARTBEAT `autopilot` value this firmware sends.
    pub fn autopilot(self) -> MavAutopilot {
        match self {
            Firmware::ArduPilot => MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            Firmware::Px4 => MavAutopilot::MAV_AUTOPILOT_PX4,
        }
    }

    /// How close to its target an action must get before it is done, metres, unless the config
    /// says otherwise. With PX4's default position gains SIH wanders up to ~0.7 m around a fixed
    /// setpoint (docs/sitl.md, "PX4 position gains"), so a tighter radius there only waits for
    /// a lucky moment; config/edge-px4-sih.toml raises the gains and takes 0.25 m.
    pub fn position_tolerance_m(self) -> f64 {
        match self {
            Firmware::ArduPilot => 0.2,
            Firmware::Px4 => 0.6,
        }
    }

    /// How slow the vehicle must be before an action is done, m/s, unless the config says
    /// otherwise (PX4 SIH's wander alone moves it at 0.3-0.7 m/s).
    pub fn settle_speed_m_s(self) -> f64 {
        match self {
            Firmware::ArduPilot => 0.3,
            Firmware::Px4 => 0.8,
        }
    }

    /// The mode the edge steers the vehicle in.
    pub fn flight_mode(self) -> u32 {
        match self {
            Firmware::ArduPilot => mode::GUIDED,
            Firmware::Px4 => px4::OFFBOARD,
        }
    }

    /// The autopilot's own hold, for a hover when the flight mode is refused (the edge's hover
    /// is a held target in GUIDED / OFFBOARD).
    pub fn hold_mode(self) -> u32 {
        match self {
            Firmware::ArduPilot => mode::BRAKE,
            Firmware::Px4 => px4::AUTO_LOITER,
        }
    }

    /// The mode that lands where the vehicle is.
    pub fn land_mode(self) -> u32 {
        match self {
            Firmware::ArduPilot => mode::LAND,
            Firmware::Px4 => px4::AUTO_LAND,
        }
    }

    /// The mode that flies back to launch (the return failsafe).
    pub fn return_mode(self) -> u32 {
        match self {
            Firmware::ArduPilot => mode::RTL,
            Firmware::Px4 => px4::AUTO_RTL,
        }
    }

    /// MAV_CMD_DO_SET_MODE's parameters for a custom mode: param1 = CUSTOM_MODE_ENABLED, then
    /// ArduPilot's mode number, or PX4's main and sub mode.
    pub fn set_mode_params(self, custom_mode: u32) -> [f32; 7] {
        match self {
            Firmware::ArduPilot => [1.0, custom_mode as f32, 0.0, 0.0, 0.0, 0.0, 0.0],
            Firmware::Px4 => {
                let (main, sub) = px4::main_sub(custom_mode);
                [1.0, main as f32, sub as f32, 0.0, 0.0, 0.0, 0.0]
            }
        }
    }

    /// The inverse of [`Firmware::set_mode_params`], as a vehicle reads the command.
    pub fn mode_from_params(self, param2: f32, param3: f32) -> u32 {
        match self {
            Firmware::ArduPilot => param2 as u32,
            Firmware::Px4 => px4::custom_mode(param2 as u8, param3 as u8),
        }
    }

    /// The firmware's own name for a mode ("GUIDED", "AUTO.LOITER"), or `MODE_0x..` if unknown.
    pub fn mode_name(self, custom_mode: u32) -> String {
        let known = match (self, custom_mode) {
            (Firmware::ArduPilot, mode::STABILIZE) => "STABILIZE",
            (Firmware::ArduPilot, mode::GUIDED) => "GUIDED",
            (Firmware::ArduPilot, mode::LOITER) => "LOITER",
            (Firmware::ArduPilot, mode::RTL) => "RTL",
            (Firmware::ArduPilot, mode::LAND) => "LAND",
            (Firmware::ArduPilot, mode::BRAKE) => "BRAKE",
            (Firmware::Px4, px4::MANUAL) => "MANUAL",
            (Firmware::Px4, px4::POSCTL) => "POSCTL",
            (Firmware::Px4, px4::AUTO_LOITER) => "AUTO.LOITER",
            (Firmware::Px4, px4::AUTO_RTL) => "AUTO.RTL",
            (Firmware::Px4, px4::AUTO_LAND) => "AUTO.LAND",
            (Firmware::Px4, px4::OFFBOARD) => "OFFBOARD",
            _ => "",
        };
        if known.is_empty() { format!("MODE_{custom_mode:#x}") } else { known.into() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn px4_modes_round_trip_through_do_set_mode() {
        // PX4's OFFBOARD is main mode 6; AUTO.LAND is main 4, sub 6.
        assert_eq!(px4::OFFBOARD, 6 << 16);
        assert_eq!(px4::AUTO_LAND, (4 << 16) | (6 << 24));
        for fw in [Firmware::ArduPilot, Firmware::Px4] {
            for m in [fw.flight_mode(), fw.hold_mode(), fw.land_mode(), fw.return_mode()] {
                let p = fw.set_mode_params(m);
                assert_eq!(fw.mode_from_params(p[1], p[2]), m, "{fw:?} {}", fw.mode_name(m));
                assert!(!fw.mode_name(m).starts_with("MODE_"));
            }
        }
        assert_eq!(Firmware::Px4.set_mode_params(px4::AUTO_LAND)[1..3], [4.0, 6.0]);
        assert_eq!(Firmware::ArduPilot.mode_name(99), "MODE_0x63");
    }
}
