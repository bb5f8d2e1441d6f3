//! `dreamfly sim-vehicle`: a MAVLink multicopter of our own with ArduCopter GUIDED semantics
//! (or, with `firmware = px4`, PX4 OFFBOARD semantics), so the MAVLink path is tested end to end
//! with no autopilot installed.
//!
//! ArduPilot: modes GUIDED / LOITER / RTL / LAND / BRAKE / STABILIZE by DO_SET_MODE; arming only
//! in an armable mode; NAV_TAKEOFF only armed, in GUIDED, on the ground; position targets
//! (BODY_OFFSET_NED, LOCAL_OFFSET_NED, LOCAL_NED; position only — then it turns to face its
//! direction of travel, as ArduCopter does — or position + yaw) and CONDITION_YAW only in GUIDED
//! and airborne. PX4: modes OFFBOARD / POSCTL / AUTO.LOITER / AUTO.RTL / AUTO.LAND;
//! OFFBOARD only while LOCAL_NED setpoints (position, or position + yaw) are streaming, and
//! left for AUTO.LOITER when they stop for COM_OF_LOSS_T (default [`OFFBOARD_LOSS_S`]); arming in OFFBOARD climbs to
//! the setpoint; no NAV_TAKEOFF or CONDITION_YAW (PX4 ignores them in OFFBOARD). Both: every
//! COMMAND_LONG answered by a COMMAND_ACK; motion rate-limited (horizontal speed, climb rate, yaw
//! rate); HEARTBEAT at 1 Hz, EXTENDED_SYS_STATE at 2 Hz, LOCAL_POSITION_NED and ATTITUDE at
//! 10 Hz; PARAM_REQUEST_READ / PARAM_SET answered with PARAM_VALUE (packed as its firmware packs
//! it) for the few parameters it has ([`Copter::params`]), unknown names with silence, as the
//! autopilots do. It talks to whoever last sent it something.

use super::Firmware;
use super::frame::body_to_ned;
use super::frame::{BODY_OFFSET_NED, POSITION_AND_YAW, POSITION_ONLY};
use super::params;
use super::{mode, px4};
use ::mavlink::dialects::ardupilotmega::{
    ATTITUDE_DATA, COMMAND_ACK_DATA, COMMAND_LONG_DATA, EXTENDED_SYS_STATE_DATA, HEARTBEAT_DATA,
    LOCAL_POSITION_NED_DATA, MavCmd, MavFrame, MavLandedState, MavMessage, MavModeFlag, MavParamType, MavResult,
    MavSeverity, MavState, MavType, MavVtolState, PARAM_SET_DATA, PARAM_VALUE_DATA, SET_POSITION_TARGET_LOCAL_NED_DATA,
    STATUSTEXT_DATA, SYS_STATUS_DATA,
};
use ::mavlink::{AsyncMavConnection, MavHeader};
use dreamfly_proto::pose::wrap_yaw;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;

/// How the simulated vehicle listens and moves (`dreamfly sim-vehicle`'s config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CopterSimConfig {
    /// Where to listen, e.g. `udpin:0.0.0.0:14550` or `tcpin:0.0.0.0:5760`.
    pub url: String,
    /// Whose semantics to imitate.
    #[serde(default)]
    pub firmware: Firmware,
    /// Horizontal speed, m/s.
    pub speed_m_s: f64,
    /// Climb and descent rate, m/s.
    pub climb_m_s: f64,
    /// Turn rate, degrees per second.
    pub yaw_rate_deg_s: f64,
    /// The MAVLink system id it sends as.
    pub system_id: u8,
}

impl Default for CopterSimConfig {
    fn default() -> Self {
        CopterSimConfig {
            url: "udpin:0.0.0.0:14550".into(),
            firmware: Firmware::ArduPilot,
            speed_m_s: 5.0,
            climb_m_s: 2.5,
            yaw_rate_deg_s: 60.0,
            system_id: 1,
        }
    }
}

/// PX4's COM_OF_LOSS_T default: OFFBOARD is left this long after the last setpoint.
pub const OFFBOARD_LOSS_S: f64 = 1.0;

/// OFFBOARD is granted only if a setpoint arrived this recently.
const OFFBOARD_READY_S: f64 = 0.5;

/// The vehicle's state, in LOCAL_NED (home at the origin, on the ground).
#[derive(Debug, Clone, PartialEq)]
pub struct Copter {
    /// Whose semantics it follows.
    pub firmware: Firmware,
    /// The current custom mode.
    pub mode: u32,
    /// Whether the motors are armed.
    pub armed: bool,
    /// Position, LOCAL_NED metres.
    pub pos: [f64; 3],
    /// Heading, radians clockwise from north.
    pub yaw: f64,
    /// Where it is flying to, LOCAL_NED metres.
    pub target: [f64; 3],
    /// The heading it is turning to.
    pub target_yaw: f64,
    /// Simulated seconds since start, and when the last setpoint came (PX4's OFFBOARD needs them).
    clock: f64,
    setpoint_at: Option<f64>,
    /// Why the last command was refused, as the autopilot's STATUSTEXT would say it.
    said: Option<String>,
    /// Its parameters: type and value, by name.
    pub params: BTreeMap<String, (MavParamType, f64)>,
}

const TICK: Duration = Duration::from_millis(20);

impl Copter {
    /// On the ground at home, disarmed, in the firmware's start mode.
    pub fn new(firmware: Firmware) -> Copter {
        let mode = match firmware {
            Firmware::ArduPilot => mode::STABILIZE,
            Firmware::Px4 => px4::POSCTL,
        };
        Copter {
            firmware,
            mode,
            armed: false,
            pos: [0.0; 3],
            yaw: 0.0,
            target: [0.0; 3],
            target_yaw: 0.0,
            clock: 0.0,
            setpoint_at: None,
            said: None,
            params: Copter::default_params(firmware),
        }
    }

    /// The parameters it has, as its firmware types them: two that change how it flies —
    /// ArduCopter's WP_YAW_BEHAVIOR (0: a position-only target keeps the heading; default 1,
    /// face the way it goes) and PX4's COM_OF_LOSS_T (how long OFFBOARD outlives its setpoints,
    /// s) — and an integer PX4 only keeps (COM_RC_IN_MODE).
    fn default_params(firmware: Firmware) -> BTreeMap<String, (MavParamType, f64)> {
        let named: &[(&str, MavParamType, f64)] = match firmware {
            Firmware::ArduPilot => &[("WP_YAW_BEHAVIOR", MavParamType::MAV_PARAM_TYPE_INT8, 1.0)],
            Firmware::Px4 => &[
                ("COM_OF_LOSS_T", MavParamType::MAV_PARAM_TYPE_REAL32, OFFBOARD_LOSS_S),
                ("COM_RC_IN_MODE", MavParamType::MAV_PARAM_TYPE_INT32, 0.0),
            ],
        };
        named.iter().map(|&(name, kind, v)| (name.to_string(), (kind, v))).collect()
    }

    fn param(&self, name: &str) -> f64 {
        self.params.get(name).map_or(0.0, |&(_, v)| v)
    }

    /// The PARAM_VALUE for `name`, if it has that parameter.
    pub fn param_value(&self, name: &str) -> Option<MavMessage> {
        let index = self.params.keys().position(|k| k == name)?;
        let &(kind, value) = self.params.get(name)?;
        let raw = params::encode(self.firmware, kind, value).ok()?;
        Some(MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
            param_value: raw,
            param_count: self.params.len() as u16,
            param_index: index as u16,
            param_id: name.into(),
            param_type: kind,
        }))
    }

    /// A PARAM_SET: a known parameter takes the value (read as its own type, whatever the
    /// message says) and is echoed; an unknown one gets nothing.
    pub fn set_param(&mut self, p: &PARAM_SET_DATA) -> Option<MavMessage> {
        let name = p.param_id.to_str().ok()?;
        let (kind, value) = self.params.get_mut(name)?;
        *value = params::decode(self.firmware, *kind, p.param_value);
        self.param_value(name)
    }

    fn airborne(&self) -> bool {
        self.pos[2] < -0.2
    }

    fn hold(&mut self) {
        self.target = self.pos;
        self.target_yaw = self.yaw;
    }

    fn streaming(&self, within_s: f64) -> bool {
        self.setpoint_at.is_some_and(|t| self.clock - t <= within_s)
    }

    /// What EXTENDED_SYS_STATE reports: on the ground, taking off, in the air or landing.
    pub fn landed_state(&self) -> MavLandedState {
        use MavLandedState::*;
        match (self.airborne(), self.mode == self.firmware.land_mode()) {
            (false, _) if self.armed && self.target[2] < self.pos[2] => MAV_LANDED_STATE_TAKEOFF,
            (false, _) => MAV_LANDED_STATE_ON_GROUND,
            (true, true) => MAV_LANDED_STATE_LANDING,
            (true, false) => MAV_LANDED_STATE_IN_AIR,
        }
    }

    /// A mode change; `false` if this firmware has no such mode or refuses it now.
    fn enter(&mut self, m: u32) -> bool {
        let fw = self.firmware;
        let holds = match fw {
            Firmware::ArduPilot => [mode::GUIDED, mode::LOITER, mode::STABILIZE, mode::BRAKE].contains(&m),
            Firmware::Px4 => [px4::POSCTL, px4::AUTO_LOITER, px4::MANUAL].contains(&m),
        };
        if holds {
            self.hold();
        } else if m == fw.flight_mode() {
            // PX4: OFFBOARD needs the setpoint stream first (and then steers to it).
            if !self.streaming(OFFBOARD_READY_S) {
                return false;
            }
        } else if m == fw.land_mode() {
            self.target = [self.pos[0], self.pos[1], 0.0];
        } else if m == fw.return_mode() {
            self.target = [0.0, 0.0, self.pos[2]];
        } else {
            return false;
        }
        self.mode = m;
        true
    }

    /// Carries out one COMMAND_LONG; the result goes into the COMMAND_ACK.
    pub fn command(&mut self, c: &COMMAND_LONG_DATA) -> MavResult {
        use MavResult::*;
        let ardupilot = self.firmware == Firmware::ArduPilot;
        let guided_air = ardupilot && self.mode == mode::GUIDED && self.armed && self.airborne();
        match c.command {
            MavCmd::MAV_CMD_DO_SET_MODE => {
                let m = self.firmware.mode_from_params(c.param2, c.param3);
                match (self.enter(m), self.firmware) {
                    (true, _) => MAV_RESULT_ACCEPTED,
                    (false, Firmware::Px4) if m == px4::OFFBOARD => MAV_RESULT_TEMPORARILY_REJECTED,
                    (false, _) => MAV_RESULT_FAILED,
                }
            }
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM if c.param1 == 1.0 => {
                let armable = match self.firmware {
                    Firmware::ArduPilot => [mode::GUIDED, mode::LOITER, mode::STABILIZE].contains(&self.mode),
                    Firmware::Px4 => [px4::OFFBOARD, px4::POSCTL, px4::AUTO_LOITER].contains(&self.mode),
                };
                if !armable {
                    let mode = self.firmware.mode_name(self.mode);
                    self.said = Some(match self.firmware {
                        Firmware::ArduPilot => format!("Arm: Mode not armable ({mode})"),
                        Firmware::Px4 => format!("Arming denied: not in an armable mode ({mode})"),
                    });
                    return MAV_RESULT_FAILED;
                }
                self.armed = true;
                MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                if self.airborne() {
                    return MAV_RESULT_FAILED;
                }
                self.armed = false;
                MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_NAV_TAKEOFF if ardupilot => {
                let ready = self.armed && self.mode == mode::GUIDED && !self.airborne();
                // A NaN or non-positive altitude is no take-off.
                if !ready || c.param7.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
                    return MAV_RESULT_FAILED;
                }
                self.target = [self.pos[0], self.pos[1], -(c.param7 as f64)];
                MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_CONDITION_YAW if ardupilot => {
                if !guided_air {
                    return MAV_RESULT_FAILED;
                }
                let angle = (c.param1 as f64).to_radians();
                let dir = if c.param3 < 0.0 { -1.0 } else { 1.0 };
                self.target_yaw = wrap_yaw(if c.param4 == 1.0 { self.target_yaw + dir * angle } else { angle });
                MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => MAV_RESULT_ACCEPTED,
            _ => MAV_RESULT_UNSUPPORTED,
        }
    }

    /// A position target; ignored (as the autopilots do) when the mode or the mask does not
    /// allow it. Returns whether it was taken.
    pub fn position_target(&mut self, t: &SET_POSITION_TARGET_LOCAL_NED_DATA) -> bool {
        let mask = t.type_mask.bits();
        let v = [t.x as f64, t.y as f64, t.z as f64];
        if self.firmware == Firmware::Px4 {
            if t.coordinate_frame != MavFrame::MAV_FRAME_LOCAL_NED
                || !(mask == POSITION_ONLY || mask == POSITION_AND_YAW)
            {
                return false;
            }
            // Any setpoint keeps OFFBOARD alive; only OFFBOARD flies to it.
            self.setpoint_at = Some(self.clock);
            if self.mode != px4::OFFBOARD {
                return false;
            }
            self.target = v;
            if mask == POSITION_AND_YAW {
                self.target_yaw = wrap_yaw(t.yaw as f64);
            }
            return true;
        }
        let with_yaw = mask == POSITION_AND_YAW;
        if !(self.mode == mode::GUIDED && self.armed && self.airborne() && (mask == POSITION_ONLY || with_yaw)) {
            return false;
        }
        // Offsets are from where the vehicle is now, as ArduPilot takes them.
        let base = self.pos;
        self.target = match t.coordinate_frame {
            f if f == BODY_OFFSET_NED => {
                let d = body_to_ned(v, self.yaw);
                [base[0] + d[0], base[1] + d[1], base[2] + d[2]]
            }
            MavFrame::MAV_FRAME_LOCAL_OFFSET_NED => [base[0] + v[0], base[1] + v[1], base[2] + v[2]],
            MavFrame::MAV_FRAME_LOCAL_NED => v,
            _ => return false,
        };
        let (dn, de) = (self.target[0] - base[0], self.target[1] - base[1]);
        self.target_yaw = if with_yaw {
            // A body-frame target's yaw is relative to the heading, a local one's absolute.
            let relative = t.coordinate_frame == BODY_OFFSET_NED;
            wrap_yaw(if relative { self.yaw + t.yaw as f64 } else { t.yaw as f64 })
        } else if dn.hypot(de) >= 1.0 && self.param("WP_YAW_BEHAVIOR") != 0.0 {
            // Yaw ignored: ArduCopter turns to face where it is going (WP_YAW_BEHAVIOR's default).
            de.atan2(dn)
        } else {
            self.target_yaw
        };
        true
    }

    /// Moves toward the target for `dt` at the configured rates.
    pub fn step(&mut self, cfg: &CopterSimConfig, dt: f64) {
        self.clock += dt;
        if self.mode == px4::OFFBOARD && self.firmware == Firmware::Px4 && !self.streaming(self.param("COM_OF_LOSS_T"))
        {
            tracing::warn!("sim-vehicle: offboard setpoints lost; AUTO.LOITER");
            self.enter(px4::AUTO_LOITER);
        }
        if !self.armed {
            return;
        }
        let (dn, de) = (self.target[0] - self.pos[0], self.target[1] - self.pos[1]);
        let horizontal = (dn * dn + de * de).sqrt();
        let reach = cfg.speed_m_s * dt;
        if horizontal > 0.0 {
            let k = (reach / horizontal).min(1.0);
            self.pos[0] += dn * k;
            self.pos[1] += de * k;
        }
        let dd = self.target[2] - self.pos[2];
        self.pos[2] += dd.clamp(-cfg.climb_m_s * dt, cfg.climb_m_s * dt);
        let dy = wrap_yaw(self.target_yaw - self.yaw);
        let turn = cfg.yaw_rate_deg_s.to_radians() * dt;
        self.yaw = wrap_yaw(self.yaw + dy.clamp(-turn, turn));
        if self.mode == self.firmware.land_mode() && self.pos[2] >= 0.0 {
            self.pos[2] = 0.0;
            self.armed = false;
        }
    }

    fn heartbeat(&self) -> MavMessage {
        let mut flags = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
        if self.armed {
            flags |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: self.mode,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: self.firmware.autopilot(),
            base_mode: flags,
            system_status: if self.armed { MavState::MAV_STATE_ACTIVE } else { MavState::MAV_STATE_STANDBY },
            mavlink_version: 3,
        })
    }

    fn extended_state(&self) -> MavMessage {
        MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
            vtol_state: MavVtolState::MAV_VTOL_STATE_MC,
            landed_state: self.landed_state(),
        })
    }
}

/// Runs the vehicle on `cfg.url` until the task is dropped.
pub async fn run(cfg: CopterSimConfig) -> std::io::Result<()> {
    let initial = Copter::new(cfg.firmware);
    serve(cfg, watch::channel(initial).0).await
}

/// Runs the vehicle on `cfg.url` until the task is dropped, publishing its state on `state`
/// after every tick (for observers: tests, a console).
pub async fn serve(cfg: CopterSimConfig, state: watch::Sender<Copter>) -> std::io::Result<()> {
    let link = Arc::new(::mavlink::connect_async::<MavMessage>(&cfg.url).await?);
    let header = MavHeader { system_id: cfg.system_id.into(), component_id: 1, sequence: 0 };
    // Reading in its own task: a `recv` cancelled by `select!` could lose half a frame.
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
    let reader = {
        let link = link.clone();
        tokio::spawn(async move {
            loop {
                match link.recv().await {
                    Ok((_, msg)) => {
                        if tx.send(msg).is_err() {
                            break;
                        }
                    }
                    Err(e) => {
                        tracing::debug!("sim-vehicle read: {e}");
                        tokio::time::sleep(Duration::from_millis(10)).await;
                    }
                }
            }
        })
    };
    let mut copter = Copter::new(cfg.firmware);
    let mut tick = tokio::time::interval(TICK);
    let mut n = 0u64;
    let started = std::time::Instant::now();
    let result = loop {
        let out: Vec<MavMessage> = tokio::select! {
            m = rx.recv() => match m {
                Some(MavMessage::COMMAND_LONG(c)) => {
                    let result = copter.command(&c);
                    tracing::info!(command = ?c.command, ?result, "sim-vehicle command");
                    // The reason first, as the autopilots send it.
                    let reason = copter.said.take().map(|text| {
                        MavMessage::STATUSTEXT(STATUSTEXT_DATA {
                            severity: MavSeverity::MAV_SEVERITY_CRITICAL,
                            text: text.as_str().into(),
                        })
                    });
                    reason.into_iter().chain([MavMessage::COMMAND_ACK(COMMAND_ACK_DATA { command: c.command, result })]).collect()
                }
                Some(MavMessage::PARAM_REQUEST_READ(r)) => {
                    r.param_id.to_str().ok().and_then(|name| copter.param_value(name)).into_iter().collect()
                }
                Some(MavMessage::PARAM_SET(p)) => copter.set_param(&p).into_iter().collect(),
                Some(MavMessage::SET_POSITION_TARGET_LOCAL_NED(t)) => {
                    let taken = copter.position_target(&t);
                    tracing::info!(frame = ?t.coordinate_frame, taken, "sim-vehicle position target");
                    Vec::new()
                }
                Some(_) => Vec::new(),
                None => break Ok(()),
            },
            _ = tick.tick() => {
                copter.step(&cfg, TICK.as_secs_f64());
                state.send_replace(copter.clone());
                n += 1;
                let mut out = Vec::new();
                if n.is_multiple_of(5) {
                    let time_boot_ms = started.elapsed().as_millis() as u32;
                    let [x, y, z] = copter.pos.map(|v| v as f32);
                    out.push(MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA { time_boot_ms, x, y, z, vx: 0.0, vy: 0.0, vz: 0.0 }));
                    out.push(MavMessage::ATTITUDE(ATTITUDE_DATA { time_boot_ms, yaw: copter.yaw as f32, ..Default::default() }));
                }
                if n % 50 == 1 {
                    out.push(copter.heartbeat());
                }
                if n % 25 == 2 {
                    out.push(copter.extended_state());
                    // A pack that does not drain: the point is that the edge reads it.
                    out.push(MavMessage::SYS_STATUS(SYS_STATUS_DATA {
                        voltage_battery: 16_200,
                        battery_remaining: 87,
                        current_battery: -1,
                        ..Default::default()
                    }));
                }
                out
            }
        };
        for m in out {
            // On udpin nothing goes out until a peer has spoken: that is not an error.
            if let Err(e) = link.send(&header, &m).await {
                tracing::debug!("sim-vehicle send: {e}");
            }
        }
    };
    reader.abort();
    result
}

#[cfg(test)]
mod tests {
    use super::*;
    use ::mavlink::dialects::ardupilotmega::PositionTargetTypemask;

    fn cmd(command: MavCmd, p1: f32, p2: f32, p3: f32, p4: f32, p7: f32) -> COMMAND_LONG_DATA {
        COMMAND_LONG_DATA { command, param1: p1, param2: p2, param3: p3, param4: p4, param7: p7, ..Default::default() }
    }

    fn fly_until_still(c: &mut Copter) {
        let cfg = CopterSimConfig { speed_m_s: 50.0, climb_m_s: 50.0, yaw_rate_deg_s: 900.0, ..Default::default() };
        for _ in 0..500 {
            c.step(&cfg, 0.02);
        }
    }

    #[test]
    fn guided_semantics() {
        use MavResult::*;
        let mut c = Copter::new(Firmware::ArduPilot);
        let takeoff = cmd(MavCmd::MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, 0.0, 0.0, 10.0);
        assert_eq!(c.command(&takeoff), MAV_RESULT_FAILED, "not armed");
        assert_eq!(c.command(&cmd(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 99.0, 0.0, 0.0, 0.0)), MAV_RESULT_FAILED);
        assert_eq!(c.command(&cmd(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 4.0, 0.0, 0.0, 0.0)), MAV_RESULT_ACCEPTED);
        assert_eq!(c.command(&cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0, 0.0, 0.0, 0.0)), MAV_RESULT_ACCEPTED);
        let yaw = cmd(MavCmd::MAV_CMD_CONDITION_YAW, 30.0, 30.0, 1.0, 1.0, 0.0);
        assert_eq!(c.command(&yaw), MAV_RESULT_FAILED, "not airborne");
        assert_eq!(c.command(&takeoff), MAV_RESULT_ACCEPTED);
        fly_until_still(&mut c);
        assert!((c.pos[2] + 10.0).abs() < 1e-6);
        assert_eq!(c.command(&yaw), MAV_RESULT_ACCEPTED);
        fly_until_still(&mut c);
        assert!((c.yaw - 30f64.to_radians()).abs() < 1e-6, "clockwise is positive NED yaw");
        let ahead = SET_POSITION_TARGET_LOCAL_NED_DATA {
            x: 3.0,
            type_mask: PositionTargetTypemask::from_bits_truncate(super::POSITION_ONLY),
            coordinate_frame: BODY_OFFSET_NED,
            ..Default::default()
        };
        assert!(c.position_target(&ahead));
        fly_until_still(&mut c);
        let want = [3.0 * 30f64.to_radians().cos(), 3.0 * 30f64.to_radians().sin()];
        assert!((c.pos[0] - want[0]).abs() < 1e-6 && (c.pos[1] - want[1]).abs() < 1e-6, "{:?}", c.pos);
        // Sideways with the yaw ignored, ArduCopter turns to face its way (90° right here) ...
        let right = SET_POSITION_TARGET_LOCAL_NED_DATA { x: 0.0, y: 3.0, ..ahead };
        assert!(c.position_target(&right));
        fly_until_still(&mut c);
        assert!((c.yaw - 120f64.to_radians()).abs() < 1e-6, "faces its direction of travel: {}", c.yaw.to_degrees());
        // ... and holds the heading it is given with the position + yaw mask, in the local frame.
        let held = SET_POSITION_TARGET_LOCAL_NED_DATA {
            x: (c.pos[0] + 3.0) as f32,
            y: c.pos[1] as f32,
            z: c.pos[2] as f32,
            yaw: 120f64.to_radians() as f32,
            type_mask: PositionTargetTypemask::from_bits_truncate(POSITION_AND_YAW),
            coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
            ..Default::default()
        };
        assert!(c.position_target(&held));
        fly_until_still(&mut c);
        assert!((c.yaw - 120f64.to_radians()).abs() < 1e-6 && (c.pos[0] - held.x as f64).abs() < 1e-5);
        let velocity = SET_POSITION_TARGET_LOCAL_NED_DATA { type_mask: PositionTargetTypemask::empty(), ..ahead };
        assert!(!c.position_target(&velocity), "only position targets");
        assert_eq!(c.command(&cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 0.0, 0.0, 0.0, 0.0)), MAV_RESULT_FAILED);
        assert_eq!(c.command(&cmd(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 9.0, 0.0, 0.0, 0.0)), MAV_RESULT_ACCEPTED);
        assert!(!c.position_target(&ahead), "targets are ignored outside GUIDED");
        fly_until_still(&mut c);
        assert!(c.pos[2] == 0.0 && !c.armed, "landed and disarmed");
        assert_eq!(c.command(&cmd(MavCmd::MAV_CMD_DO_REPOSITION, 0.0, 0.0, 0.0, 0.0, 0.0)), MAV_RESULT_UNSUPPORTED);
    }

    #[test]
    fn px4_offboard_semantics() {
        use MavResult::*;
        let cfg = CopterSimConfig { speed_m_s: 50.0, climb_m_s: 50.0, yaw_rate_deg_s: 900.0, ..Default::default() };
        let mut c = Copter::new(Firmware::Px4);
        let offboard = Firmware::Px4.set_mode_params(px4::OFFBOARD);
        let set_offboard = cmd(MavCmd::MAV_CMD_DO_SET_MODE, offboard[0], offboard[1], offboard[2], 0.0, 0.0);
        assert_eq!(c.command(&set_offboard), MAV_RESULT_TEMPORARILY_REJECTED, "no setpoint stream yet");
        let climb = SET_POSITION_TARGET_LOCAL_NED_DATA {
            x: 4.0,
            y: -2.0,
            z: -15.0,
            yaw: 1.0,
            type_mask: PositionTargetTypemask::from_bits_truncate(POSITION_AND_YAW),
            coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
            ..Default::default()
        };
        assert!(!c.position_target(&climb), "setpoints before OFFBOARD only count as a stream");
        assert_eq!(c.command(&set_offboard), MAV_RESULT_ACCEPTED);
        let takeoff = cmd(MavCmd::MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, 0.0, 0.0, 10.0);
        assert_eq!(c.command(&takeoff), MAV_RESULT_UNSUPPORTED, "PX4 takes off through OFFBOARD here");
        assert_eq!(c.command(&cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0, 0.0, 0.0, 0.0)), MAV_RESULT_ACCEPTED);
        assert_eq!(c.landed_state(), MavLandedState::MAV_LANDED_STATE_ON_GROUND);
        let body = SET_POSITION_TARGET_LOCAL_NED_DATA { coordinate_frame: BODY_OFFSET_NED, ..climb };
        assert!(!c.position_target(&body), "PX4 offboard takes LOCAL_NED here");
        // Streamed at 10 Hz: it flies to the setpoint, heading included.
        for i in 0..100 {
            if i % 5 == 0 {
                assert!(c.position_target(&climb));
            }
            c.step(&cfg, 0.02);
        }
        assert!((c.pos[0] - 4.0).abs() < 1e-6 && (c.pos[2] + 15.0).abs() < 1e-6 && (c.yaw - 1.0).abs() < 1e-6);
        assert_eq!(c.landed_state(), MavLandedState::MAV_LANDED_STATE_IN_AIR);
        assert_eq!(c.mode, px4::OFFBOARD);
        // The stream stops: after COM_OF_LOSS_T it holds in AUTO.LOITER where it is.
        for _ in 0..((OFFBOARD_LOSS_S / 0.02) as usize + 2) {
            c.step(&cfg, 0.02);
        }
        assert_eq!(c.mode, px4::AUTO_LOITER);
        assert_eq!(c.target, c.pos);
        let land = Firmware::Px4.set_mode_params(px4::AUTO_LAND);
        assert_eq!(c.command(&cmd(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, land[1], land[2], 0.0, 0.0)), MAV_RESULT_ACCEPTED);
        assert_eq!(c.landed_state(), MavLandedState::MAV_LANDED_STATE_LANDING);
        fly_until_still(&mut c);
        assert!(c.pos[2] == 0.0 && !c.armed, "landed and disarmed");
        assert_eq!(c.landed_state(), MavLandedState::MAV_LANDED_STATE_ON_GROUND);
    }
}
