//! The MAVLink backend (DESIGN §7): fly an ArduCopter-style autopilot in GUIDED mode — a SITL
//! instance, or the project's own [`copter_sim`] — with the built-in renderer as its camera.
//!
//! [`frame`] is the one place where the world's ENU meets MAVLink's NED; [`autopilot`] is the
//! `Vehicle` over a MAVLink link; [`copter_sim`] is a MAVLink vehicle with ArduCopter GUIDED
//! semantics for tests and for `dreamfly sim-vehicle`.

pub mod autopilot;
pub mod copter_sim;
pub mod frame;

/// ArduCopter custom modes used here.
pub mod mode {
    pub const STABILIZE: u32 = 0;
    pub const GUIDED: u32 = 4;
    pub const LOITER: u32 = 5;
    pub const RTL: u32 = 6;
    pub const LAND: u32 = 9;
    pub const BRAKE: u32 = 17;

    pub fn name(mode: u32) -> String {
        match mode {
            STABILIZE => "STABILIZE".into(),
            GUIDED => "GUIDED".into(),
            LOITER => "LOITER".into(),
            RTL => "RTL".into(),
            LAND => "LAND".into(),
            BRAKE => "BRAKE".into(),
            m => format!("MODE_{m}"),
        }
    }
}
