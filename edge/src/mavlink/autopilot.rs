//! A [`Vehicle`] over MAVLink: an ArduCopter autopilot in GUIDED or a PX4 one in OFFBOARD.
//!
//! A reader task keeps the latest HEARTBEAT (firmware, mode, armed), LOCAL_POSITION_NED,
//! ATTITUDE and EXTENDED_SYS_STATE (landed state) and forwards COMMAND_ACKs; a heartbeat task
//! announces us as a GCS at 1 Hz. ArduPilot: moves are SET_POSITION_TARGET_LOCAL_NED body
//! offsets (frame 9, position only), turns MAV_CMD_CONDITION_YAW (relative), hover = BRAKE.
//! PX4: a setpoint task streams an absolute LOCAL_NED position + yaw at `setpoint_hz` (OFFBOARD
//! is entered only after the stream runs, and PX4 leaves it when the stream stops); moves and
//! turns are new setpoints computed from the current pose, hover holds the current pose. Each
//! move waits until the pose is within tolerance; one that does not get there in time hovers
//! and fails. With no heartbeat for `link_timeout_s` nothing is sent, setpoints included: every
//! call fails with a link error until the heartbeat returns.

use super::Firmware;
use super::frame::{BODY_OFFSET_NED, Ned, POSITION_ONLY, body_offset, body_to_ned, from_ned, to_ned, yaw_command};
use super::streams::{Link, OUR_HEADER, Seen, announce, lock, read, stream_setpoints};
use crate::vehicle::{Executed, Vehicle, VehicleError};
use ::mavlink::AsyncMavConnection;
use ::mavlink::dialects::ardupilotmega::{
    COMMAND_LONG_DATA, MavCmd, MavLandedState, MavMessage, MavResult, PositionTargetTypemask,
    SET_POSITION_TARGET_LOCAL_NED_DATA,
};
use dreamfly_proto::{Action, ImageEncoding, ImagePayload, Pose};
use dreamfly_sim::city::City;
use dreamfly_sim::render::{Camera, render};
use serde::{Deserialize, Serialize};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::broadcast;

/// How to reach and fly one autopilot: its URL and firmware, where its home is in the city,
/// and the tolerances and timeouts of every wait. `[mavlink]` in the edge config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AutopilotConfig {
    /// `udpin:host:port`, `udpout:host:port` or `tcpout:host:port` (the mavlink crate's URLs).
    pub url: String,
    /// `ardupilot` or `px4`; left out, the vehicle's HEARTBEAT decides. Set, it must agree.
    #[serde(default)]
    pub firmware: Option<Firmware>,
    /// Take-off altitude above home, metres.
    pub takeoff_alt_m: f64,
    /// World position (city frame) of the autopilot's home / LOCAL_NED origin.
    pub city_origin: [f64; 3],
    /// A move is done when the vehicle is this close to its target, metres.
    pub position_tolerance_m: f64,
    /// A turn is done when the heading is this close to its target, degrees.
    pub yaw_tolerance_deg: f64,
    /// A move or turn not completed in this time hovers and fails.
    pub move_timeout_s: f64,
    /// No vehicle heartbeat for this long: the link is lost, nothing is sent.
    pub link_timeout_s: f64,
    /// How long to wait for a COMMAND_ACK.
    pub ack_timeout_s: f64,
    /// PX4 OFFBOARD setpoint rate; PX4 drops out of OFFBOARD when it falls under 2 Hz.
    #[serde(default = "default_setpoint_hz")]
    pub setpoint_hz: f64,
    /// How long a landing may take before [`MavlinkVehicle::land_and_wait`] gives up.
    #[serde(default = "default_land_timeout_s")]
    pub land_timeout_s: f64,
}

fn default_setpoint_hz() -> f64 {
    10.0
}

fn default_land_timeout_s() -> f64 {
    120.0
}

impl Default for AutopilotConfig {
    fn default() -> Self {
        AutopilotConfig {
            url: "udpin:0.0.0.0:14550".into(),
            firmware: None,
            takeoff_alt_m: 10.0,
            city_origin: [0.0, 0.0, 0.0],
            position_tolerance_m: 0.5,
            yaw_tolerance_deg: 3.0,
            move_timeout_s: 30.0,
            link_timeout_s: 3.0,
            ack_timeout_s: 3.0,
            setpoint_hz: default_setpoint_hz(),
            land_timeout_s: default_land_timeout_s(),
        }
    }
}

/// PX4 wants setpoints already flowing when OFFBOARD is requested; this many go out first.
const SETPOINTS_BEFORE_OFFBOARD: u64 = 5;

/// A vehicle flown over MAVLink. Owns the link and its background tasks (reader, GCS
/// heartbeat, PX4 setpoint stream), which stop when it is dropped; what the reader last saw
/// is shared with them behind a std mutex (never held across an await).
pub struct MavlinkVehicle {
    link: Arc<Link>,
    seen: Arc<Mutex<Seen>>,
    acks: broadcast::Sender<(MavCmd, MavResult)>,
    cfg: AutopilotConfig,
    firmware: Firmware,
    city: Arc<City>,
    pitch_deg: f64,
    resolution: u32,
    tasks: Vec<tokio::task::JoinHandle<()>>,
}

impl Drop for MavlinkVehicle {
    fn drop(&mut self) {
        for t in &self.tasks {
            t.abort();
        }
    }
}

fn link_err(what: impl Into<String>) -> VehicleError {
    VehicleError::Link(what.into())
}

impl MavlinkVehicle {
    /// Connects, waits for the vehicle's first heartbeat (which names its firmware) and asks
    /// for position and attitude at 10 Hz and the landed state at 1 Hz. Fails with a clear
    /// error on a bad URL, a silent vehicle or a firmware other than the configured one.
    pub async fn connect(
        cfg: AutopilotConfig,
        city: Arc<City>,
        pitch_deg: f64,
        resolution: u32,
    ) -> Result<Self, VehicleError> {
        let link = ::mavlink::connect_async::<MavMessage>(&cfg.url)
            .await
            .map_err(|e| link_err(format!("cannot open {:?}: {e}", cfg.url)))?;
        let link = Arc::new(link);
        let seen = Arc::new(Mutex::new(Seen::default()));
        let (acks, _) = broadcast::channel(64);
        let reader = tokio::spawn(read(link.clone(), seen.clone(), acks.clone()));
        let heartbeat = tokio::spawn(announce(link.clone()));
        let mut v = MavlinkVehicle {
            link,
            seen,
            acks,
            firmware: cfg.firmware.unwrap_or_default(),
            cfg,
            city,
            pitch_deg,
            resolution,
            tasks: vec![reader, heartbeat],
        };
        let wait = Duration::from_secs_f64(v.cfg.link_timeout_s);
        v.wait_until(wait, "HEARTBEAT", |s| s.target.is_some()).await?;
        v.firmware = v.identify()?;
        if v.firmware == Firmware::Px4 {
            if !(v.cfg.setpoint_hz > 2.0 && v.cfg.setpoint_hz <= 100.0) {
                return Err(VehicleError::Refused {
                    what: "setpoint_hz".into(),
                    why: format!(
                        "{} Hz: PX4 OFFBOARD needs a setpoint stream above 2 Hz (at most 100)",
                        v.cfg.setpoint_hz
                    ),
                });
            }
            let period = Duration::from_secs_f64(1.0 / v.cfg.setpoint_hz);
            v.tasks.push(tokio::spawn(stream_setpoints(v.link.clone(), v.seen.clone(), period, v.cfg.link_timeout_s)));
        }
        v.request_streams().await?;
        v.wait_until(wait, "LOCAL_POSITION_NED", |s| s.ned.is_some()).await?;
        Ok(v)
    }

    /// The firmware to fly, from the heartbeat and the config.
    fn identify(&self) -> Result<Firmware, VehicleError> {
        let said = lock(&self.seen).autopilot;
        let detected = said.and_then(Firmware::from_autopilot);
        let refuse = |why: String| VehicleError::Refused { what: format!("the vehicle on {}", self.cfg.url), why };
        match (self.cfg.firmware, detected) {
            (Some(want), Some(got)) if want != got => {
                Err(refuse(format!("its HEARTBEAT says {got:?} but the config says firmware = {want:?}")))
            }
            (Some(want), _) => Ok(want),
            (None, Some(got)) => Ok(got),
            (None, None) => Err(refuse(format!("autopilot {said:?} is neither ArduPilot nor PX4; set `firmware`"))),
        }
    }

    /// The firmware flown (from the HEARTBEAT, checked against the config).
    pub fn firmware(&self) -> Firmware {
        self.firmware
    }

    /// The vehicle's EXTENDED_SYS_STATE landed state, if it sends one.
    pub fn landed_state(&self) -> Option<MavLandedState> {
        lock(&self.seen).landed
    }

    async fn wait_until(&self, wait: Duration, what: &str, ok: impl Fn(&Seen) -> bool) -> Result<(), VehicleError> {
        let started = Instant::now();
        while !ok(&lock(&self.seen)) {
            if started.elapsed() > wait {
                return Err(link_err(format!("no {what} from the vehicle on {} within {wait:?}", self.cfg.url)));
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        Ok(())
    }

    async fn request_streams(&self) -> Result<(), VehicleError> {
        // LOCAL_POSITION_NED (32) and ATTITUDE (30) every 100 ms: without them nothing flies.
        for id in [32.0, 30.0] {
            self.command(MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, [id, 100_000.0, 0.0, 0.0, 0.0, 0.0, 0.0]).await?;
        }
        // EXTENDED_SYS_STATE (245) once a second: helpful, not needed.
        if let Err(e) = self.command(MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, [245.0, 1e6, 0.0, 0.0, 0.0, 0.0, 0.0]).await
        {
            tracing::warn!("no EXTENDED_SYS_STATE stream ({e}); the landed state comes from arming and altitude");
        }
        Ok(())
    }

    fn check_link(&self) -> Result<(u8, u8), VehicleError> {
        lock(&self.seen)
            .live_target(self.cfg.link_timeout_s)
            .ok_or_else(|| link_err(format!("LINK_LOST: no heartbeat for {} s; nothing sent", self.cfg.link_timeout_s)))
    }

    async fn send(&self, msg: &MavMessage) -> Result<(), VehicleError> {
        self.link.send(&OUR_HEADER, msg).await.map(|_| ()).map_err(|e| link_err(format!("send failed: {e}")))
    }

    /// Sends a COMMAND_LONG and waits for its COMMAND_ACK (matched by command id).
    pub async fn command(&self, command: MavCmd, p: [f32; 7]) -> Result<(), VehicleError> {
        let (sys, comp) = self.check_link()?;
        let mut acks = self.acks.subscribe();
        let msg = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: p[0],
            param2: p[1],
            param3: p[2],
            param4: p[3],
            param5: p[4],
            param6: p[5],
            param7: p[6],
            command,
            target_system: sys,
            target_component: comp,
            confirmation: 0,
        });
        self.send(&msg).await?;
        let wait = Duration::from_secs_f64(self.cfg.ack_timeout_s);
        let answer = tokio::time::timeout(wait, async {
            loop {
                match acks.recv().await {
                    Ok((c, r)) if c == command => return Some(r),
                    Ok(_) | Err(broadcast::error::RecvError::Lagged(_)) => continue,
                    Err(broadcast::error::RecvError::Closed) => return None,
                }
            }
        })
        .await;
        match answer {
            Ok(Some(MavResult::MAV_RESULT_ACCEPTED)) => Ok(()),
            Ok(Some(r)) => Err(VehicleError::Refused { what: format!("{command:?}"), why: format!("{r:?}") }),
            Ok(None) | Err(_) => Err(link_err(format!("no COMMAND_ACK for {command:?} within {wait:?}"))),
        }
    }

    /// DO_SET_MODE to a custom mode of the vehicle's firmware (see [`super::mode`], [`super::px4`]).
    pub async fn set_mode(&self, custom_mode: u32) -> Result<(), VehicleError> {
        self.command(MavCmd::MAV_CMD_DO_SET_MODE, self.firmware.set_mode_params(custom_mode)).await?;
        // Accepted: the vehicle is in that mode now, whatever its last heartbeat (≤ 1 s old) said.
        lock(&self.seen).custom_mode = custom_mode;
        Ok(())
    }

    /// Into the mode the edge steers in (GUIDED / OFFBOARD), if not there. PX4 refuses
    /// OFFBOARD unless setpoints are already flowing, so a hold setpoint streams first.
    async fn enter_flight_mode(&self) -> Result<(), VehicleError> {
        let want = self.firmware.flight_mode();
        if lock(&self.seen).custom_mode == want {
            return Ok(());
        }
        if self.firmware == Firmware::Px4 {
            self.hold_here()?;
            let sent = lock(&self.seen).setpoints_sent;
            let wait = Duration::from_secs_f64(self.cfg.link_timeout_s);
            self.wait_until(wait, "setpoint stream", |s| s.setpoints_sent >= sent + SETPOINTS_BEFORE_OFFBOARD).await?;
        }
        self.set_mode(want).await
    }

    /// PX4: stream the current pose as the setpoint.
    fn hold_here(&self) -> Result<Ned, VehicleError> {
        let here = self.ned()?;
        lock(&self.seen).setpoint = Some(here);
        Ok(here)
    }

    /// Stops where it is: BRAKE (ArduPilot) or a hold setpoint (PX4).
    async fn hover_now(&self) -> Result<(), VehicleError> {
        self.check_link()?;
        match self.firmware {
            Firmware::ArduPilot => self.set_mode(self.firmware.hold_mode()).await,
            Firmware::Px4 => self.hold_here().map(|_| ()),
        }
    }

    /// Into the flight mode, armed and at `takeoff_alt_m`. A vehicle already flying (say, the
    /// edge restarted mid-flight) is taken over where it is instead.
    pub async fn take_off(&mut self) -> Result<(), VehicleError> {
        let (armed, landed) = {
            let s = lock(&self.seen);
            (s.armed, s.landed)
        };
        let flying = match landed {
            Some(MavLandedState::MAV_LANDED_STATE_IN_AIR) => true,
            Some(MavLandedState::MAV_LANDED_STATE_ON_GROUND) => false,
            // Taking off (the last report may predate the climb's end), landing, or not
            // reported: the altitude decides.
            _ => self.ned()?.d < -1.0,
        };
        // Reported in the air, it is armed whatever the last HEARTBEAT (1 Hz) said: that may
        // predate the arming this flight's take-off did a moment ago. Judged by altitude alone
        // (a roof is not the air), it must also say it is armed.
        if flying && (armed || landed == Some(MavLandedState::MAV_LANDED_STATE_IN_AIR)) {
            tracing::info!("vehicle already airborne ({landed:?}): taking it over without a take-off");
            return self.enter_flight_mode().await;
        }
        let mut want = self.ned()?;
        want.d = -self.cfg.takeoff_alt_m;
        let arm = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        match self.firmware {
            Firmware::ArduPilot => {
                self.set_mode(self.firmware.flight_mode()).await?;
                self.command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, arm).await?;
                let alt = self.cfg.takeoff_alt_m as f32;
                self.command(MavCmd::MAV_CMD_NAV_TAKEOFF, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, alt]).await?;
            }
            Firmware::Px4 => {
                // PX4's offboard take-off: stream a hold on the ground, OFFBOARD, arm, climb.
                self.enter_flight_mode().await?;
                self.command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, arm).await?;
                lock(&self.seen).setpoint = Some(want);
            }
        }
        self.wait_for(want, false).await
    }

    /// Turns to a world heading (ENU yaw, radians) and waits.
    pub async fn face(&self, enu_yaw: f64) -> Result<(), VehicleError> {
        self.check_link()?;
        let want = Ned { yaw: to_ned(&Pose::new(0.0, 0.0, 0.0, enu_yaw), [0.0; 3]).yaw, ..self.ned()? };
        match self.firmware {
            Firmware::ArduPilot => {
                let deg = want.yaw.to_degrees().rem_euclid(360.0) as f32;
                self.command(MavCmd::MAV_CMD_CONDITION_YAW, [deg, 30.0, 1.0, 0.0, 0.0, 0.0, 0.0]).await?;
            }
            Firmware::Px4 => {
                self.enter_flight_mode().await?;
                lock(&self.seen).setpoint = Some(want);
            }
        }
        self.wait_for(want, true).await
    }

    /// LAND, then waits until the vehicle says it is on the ground (EXTENDED_SYS_STATE) or,
    /// if it sends no landed state, until it disarms.
    pub async fn land_and_wait(&mut self) -> Result<(), VehicleError> {
        self.land().await?;
        let wait = Duration::from_secs_f64(self.cfg.land_timeout_s);
        self.wait_until(wait, "landing (ON_GROUND or disarmed)", |s| match s.landed {
            Some(l) if l != MavLandedState::MAV_LANDED_STATE_UNDEFINED => {
                l == MavLandedState::MAV_LANDED_STATE_ON_GROUND
            }
            _ => !s.armed,
        })
        .await
    }

    fn ned(&self) -> Result<Ned, VehicleError> {
        lock(&self.seen).ned.ok_or_else(|| link_err("no LOCAL_POSITION_NED yet"))
    }

    /// Waits until the pose is within tolerance of `want` (position, or yaw when `turning`).
    async fn wait_for(&self, want: Ned, turning: bool) -> Result<(), VehicleError> {
        let limit = Duration::from_secs_f64(self.cfg.move_timeout_s);
        let started = Instant::now();
        loop {
            self.check_link()?;
            let now = self.ned()?;
            let reached = if turning {
                dreamfly_proto::pose::wrap_yaw(now.yaw - want.yaw).abs().to_degrees() <= self.cfg.yaw_tolerance_deg
            } else {
                let (dn, de, dd) = (now.n - want.n, now.e - want.e, now.d - want.d);
                (dn * dn + de * de + dd * dd).sqrt() <= self.cfg.position_tolerance_m
            };
            if reached {
                return Ok(());
            }
            if started.elapsed() > limit {
                let _ = self.hover_now().await;
                return Err(link_err(format!("target not reached in {limit:?}; hovering")));
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// Leaves the steered mode for one the autopilot flies by itself; PX4's stream stops.
    async fn hand_over(&self, custom_mode: u32) -> Result<(), VehicleError> {
        self.set_mode(custom_mode).await?;
        lock(&self.seen).setpoint = None;
        Ok(())
    }
}

impl Vehicle for MavlinkVehicle {
    fn mode(&self) -> String {
        self.firmware.mode_name(lock(&self.seen).custom_mode)
    }

    fn pose(&self) -> Pose {
        from_ned(&lock(&self.seen).ned.unwrap_or_default(), self.cfg.city_origin)
    }

    async fn observe(&mut self) -> Result<ImagePayload, VehicleError> {
        self.check_link()?;
        let f = render(&self.city, &Camera::new(self.pose(), self.pitch_deg, self.resolution, self.resolution));
        ImagePayload::encode(ImageEncoding::Jpeg, f.width, f.height, &f.rgb)
            .map_err(|e| VehicleError::Camera(e.to_string()))
    }

    async fn execute(&mut self, action: Action) -> Result<Executed, VehicleError> {
        let (sys, comp) = self.check_link()?;
        self.enter_flight_mode().await?;
        let before = self.pose();
        let start = self.ned()?;
        let offset = body_offset(action);
        let turn = yaw_command(action);
        let want = match (offset, turn) {
            (Some(o), _) => {
                let d = body_to_ned(o, start.yaw);
                Ned { n: start.n + d[0], e: start.e + d[1], d: start.d + d[2], yaw: start.yaw }
            }
            // NED yaw grows clockwise: direction 1 (clockwise) adds, −1 subtracts.
            (None, Some((deg, dir))) => Ned { yaw: start.yaw + dir as f64 * deg.to_radians(), ..start },
            (None, None) => start,
        };
        match (self.firmware, offset, turn) {
            (Firmware::Px4, ..) => lock(&self.seen).setpoint = Some(want),
            (Firmware::ArduPilot, Some(o), _) => {
                self.send(&MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
                    time_boot_ms: 0,
                    x: o[0] as f32,
                    y: o[1] as f32,
                    z: o[2] as f32,
                    type_mask: PositionTargetTypemask::from_bits_truncate(POSITION_ONLY),
                    target_system: sys,
                    target_component: comp,
                    coordinate_frame: BODY_OFFSET_NED,
                    ..Default::default()
                }))
                .await?
            }
            (Firmware::ArduPilot, None, Some((deg, dir))) => {
                self.command(MavCmd::MAV_CMD_CONDITION_YAW, [deg as f32, 30.0, dir, 1.0, 0.0, 0.0, 0.0]).await?
            }
            (Firmware::ArduPilot, None, None) => {}
        }
        self.wait_for(want, turn.is_some()).await?;
        let after = self.pose();
        let travelled =
            ((after.x - before.x).powi(2) + (after.y - before.y).powi(2) + (after.z - before.z).powi(2)).sqrt();
        // The autopilot reports no collisions; obstacle avoidance is its business.
        Ok(Executed { pose: after, collided: false, travelled })
    }

    async fn hover(&mut self) -> Result<(), VehicleError> {
        self.hover_now().await
    }

    async fn land(&mut self) -> Result<(), VehicleError> {
        self.hand_over(self.firmware.land_mode()).await
    }

    async fn return_to_start(&mut self) -> Result<(), VehicleError> {
        self.hand_over(self.firmware.return_mode()).await
    }

    /// [`MavlinkVehicle::take_off`]: a vehicle already airborne is taken over where it is.
    async fn take_off(&mut self) -> Result<(), VehicleError> {
        MavlinkVehicle::take_off(self).await
    }
}
