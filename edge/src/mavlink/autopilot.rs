//! A [`Vehicle`] over MAVLink: an ArduCopter autopilot in GUIDED or a PX4 one in OFFBOARD.
//!
//! A reader task keeps the latest HEARTBEAT (firmware, mode, armed), LOCAL_POSITION_NED,
//! ATTITUDE, EXTENDED_SYS_STATE (landed state), HOME_POSITION and the autopilot's STATUSTEXT
//! lines and forwards COMMAND_ACKs; a heartbeat task announces us as a GCS at 1 Hz.
//!
//! Both firmwares are steered the same way: an absolute LOCAL_NED position **and** heading
//! (SET_POSITION_TARGET_LOCAL_NED, frame 1, type mask 2552). ArduPilot takes it once (GUIDED
//! holds the last target); PX4 needs it streamed at `setpoint_hz` (OFFBOARD is entered only
//! after the stream runs, and PX4 leaves it when the stream stops). A target names the heading,
//! so a sideways move does not turn the copter (ArduCopter faces its direction of travel when
//! the yaw is ignored) and a turn goes the short way round.
//!
//! Every action's target is [`Action::apply`] on the *intended* pose — where the previous
//! actions should have left the vehicle — never on where it happens to be when the edge moves
//! on, so errors do not add up along a route. An action is done when the vehicle is within
//! `position_tolerance_m` and `yaw_tolerance_deg` of its target and slower than
//! `settle_speed_m_s`; one that does not get there in `move_timeout_s` hovers and fails.
//! Hover holds a fixed target (the intended pose, or where the vehicle is when it was still
//! moving) and keeps holding that same target however often it is asked again.
//!
//! The city frame is anchored at the take-off point of each mission (the local position where
//! the vehicle armed), not at the autopilot's local origin, which stays where it booted.
//! With no heartbeat for `link_timeout_s` nothing is sent, setpoints included: every call fails
//! with a link error until the heartbeat returns.

use super::Firmware;
use super::frame::{Ned, from_ned, to_ned};
use super::params::{self, ParamValue};
use super::streams::{Link, Notice, OUR_HEADER, Reply, Seen, announce, lock, position_target, read, stream_setpoints};
use crate::vehicle::{Executed, Vehicle, VehicleError};
use ::mavlink::AsyncMavConnection;
use ::mavlink::dialects::ardupilotmega::{
    COMMAND_LONG_DATA, MavCmd, MavLandedState, MavMessage, MavParamType, MavResult, PARAM_REQUEST_READ_DATA,
    PARAM_SET_DATA,
};
use dreamfly_proto::pose::wrap_yaw;
use dreamfly_proto::{Action, ImageEncoding, ImagePayload, Pose};
use dreamfly_sim::city::City;
use dreamfly_sim::render::{Camera, render};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::broadcast;

/// How to reach and fly one autopilot: its URL and firmware, where its take-off point is in
/// the city, and the tolerances and timeouts of every wait. `[mavlink]` in the edge config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AutopilotConfig {
    /// `udpin:host:port`, `udpout:host:port` or `tcpout:host:port` (the mavlink crate's URLs).
    pub url: String,
    /// `ardupilot` or `px4`; left out, the vehicle's HEARTBEAT decides. Set, it must agree.
    #[serde(default)]
    pub firmware: Option<Firmware>,
    /// The MAVLink system id to fly where the link carries several vehicles (MAVProxy,
    /// mavlink-router, PX4's GCS port shared by every instance); left out, the first autopilot
    /// heard. Every other system's messages are ignored.
    #[serde(default)]
    pub system_id: Option<u8>,
    /// Take-off altitude above the take-off point, metres.
    pub takeoff_alt_m: f64,
    /// World position (city frame) of the take-off point: where the vehicle is on the ground
    /// when the mission starts (or, taken over in the air, its home).
    pub city_origin: [f64; 3],
    /// An action is done when the vehicle is this close to its target, metres; left out, the
    /// firmware's [`Firmware::position_tolerance_m`].
    #[serde(default)]
    pub position_tolerance_m: Option<f64>,
    /// ... and its heading this close to the target's, degrees.
    pub yaw_tolerance_deg: f64,
    /// ... and it moves slower than this, m/s (so the next action starts from a hover); left
    /// out, the firmware's [`Firmware::settle_speed_m_s`].
    #[serde(default)]
    pub settle_speed_m_s: Option<f64>,
    /// A move or turn not completed in this time hovers and fails.
    pub move_timeout_s: f64,
    /// No vehicle heartbeat for this long: the link is lost, nothing is sent.
    pub link_timeout_s: f64,
    /// How long to wait for a COMMAND_ACK.
    pub ack_timeout_s: f64,
    /// How long a vehicle that just booted may take to report a position and to accept arming
    /// (its EKF settling: ~40 s on ArduCopter SITL, ~9 s on PX4 SIH); refusals are retried
    /// once a second until then.
    #[serde(default = "default_ready_timeout_s")]
    pub ready_timeout_s: f64,
    /// PX4 OFFBOARD setpoint rate; PX4 drops out of OFFBOARD when it falls under 2 Hz.
    #[serde(default = "default_setpoint_hz")]
    pub setpoint_hz: f64,
    /// How long a landing may take before [`MavlinkVehicle::land_and_wait`] gives up.
    #[serde(default = "default_land_timeout_s")]
    pub land_timeout_s: f64,
    /// Autopilot parameters set at connect, by name (`[mavlink.params]`): each is read first
    /// (its type decides how the value is sent), set, and confirmed by the autopilot's echo; a
    /// name the autopilot does not know, a value its type cannot hold or a set it does not keep
    /// fails the connect. The autopilot keeps them (both firmwares save parameters).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub params: BTreeMap<String, f64>,
}

fn default_ready_timeout_s() -> f64 {
    90.0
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
            system_id: None,
            takeoff_alt_m: 10.0,
            city_origin: [0.0, 0.0, 0.0],
            position_tolerance_m: None,
            yaw_tolerance_deg: 1.0,
            settle_speed_m_s: None,
            move_timeout_s: 30.0,
            link_timeout_s: 3.0,
            ack_timeout_s: 3.0,
            ready_timeout_s: default_ready_timeout_s(),
            setpoint_hz: default_setpoint_hz(),
            land_timeout_s: default_land_timeout_s(),
            params: BTreeMap::new(),
        }
    }
}

/// PX4 wants setpoints already flowing when OFFBOARD is requested; this many go out first.
const SETPOINTS_BEFORE_OFFBOARD: u64 = 5;

/// How long a vehicle that has touched down may take to disarm by itself (PX4's
/// COM_DISARM_LAND is 2 s; ArduCopter's LAND disarms within a few seconds).
const AUTO_DISARM: Duration = Duration::from_secs(10);

/// How long after a refusal the autopilot's STATUSTEXT explaining it may still arrive.
const REASON_GRACE: Duration = Duration::from_millis(150);

/// A vehicle flown over MAVLink. Owns the link and its background tasks (reader, GCS
/// heartbeat, PX4 setpoint stream), which stop when it is dropped; what the reader last saw
/// is shared with them behind a std mutex (never held across an await).
pub struct MavlinkVehicle {
    link: Arc<Link>,
    seen: Arc<Mutex<Seen>>,
    replies: broadcast::Sender<Reply>,
    cfg: AutopilotConfig,
    firmware: Firmware,
    city: Arc<City>,
    pitch_deg: f64,
    resolution: u32,
    /// The LOCAL_NED position of the city frame's `city_origin`: the take-off point.
    anchor: [f64; 3],
    /// Where the action model says the vehicle is (LOCAL_NED): the last target reached.
    intended: Option<Ned>,
    /// The target a hover holds, while hovering.
    holding: Option<Ned>,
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

fn distance(a: &Ned, b: &Ned) -> f64 {
    ((a.n - b.n).powi(2) + (a.e - b.e).powi(2) + (a.d - b.d).powi(2)).sqrt()
}

fn heading_error_deg(a: &Ned, b: &Ned) -> f64 {
    wrap_yaw(a.yaw - b.yaw).abs().to_degrees()
}

/// The first reply `pick` takes within `wait` (skipping the others), or `None`.
async fn first_reply<T>(
    replies: &mut broadcast::Receiver<Reply>,
    wait: Duration,
    pick: impl Fn(Reply) -> Option<T>,
) -> Option<T> {
    let found = tokio::time::timeout(wait, async {
        loop {
            match replies.recv().await {
                Ok(r) => {
                    if let Some(t) = pick(r) {
                        return Some(t);
                    }
                }
                Err(broadcast::error::RecvError::Lagged(_)) => continue,
                Err(broadcast::error::RecvError::Closed) => return None,
            }
        }
    })
    .await;
    found.ok().flatten()
}

/// What [`MavlinkVehicle::wait_for`] checks: position alone (the climb of a take-off, whose
/// heading is the autopilot's business) or position and heading.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Check {
    Position,
    Pose,
}

/// Further than this from the intended pose when an action starts (an operator or a failsafe
/// moved it), the vehicle's own pose is the start instead.
const REANCHOR_M: f64 = 3.0;

impl MavlinkVehicle {
    /// Connects, waits for the vehicle's first heartbeat (which names its firmware), asks for
    /// position and attitude at 10 Hz and the landed state at 1 Hz, and waits (up to
    /// `ready_timeout_s`) for a position. Fails with a clear error on a bad URL, a silent
    /// vehicle or a firmware other than the configured one.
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
        let seen = Arc::new(Mutex::new(Seen { only_system: cfg.system_id, ..Seen::default() }));
        let (replies, _) = broadcast::channel(64);
        let reader = tokio::spawn(read(link.clone(), seen.clone(), replies.clone()));
        let heartbeat = tokio::spawn(announce(link.clone()));
        let mut v = MavlinkVehicle {
            link,
            seen,
            replies,
            firmware: cfg.firmware.unwrap_or_default(),
            cfg,
            city,
            pitch_deg,
            resolution,
            anchor: [0.0; 3],
            intended: None,
            holding: None,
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
        v.set_params().await?;
        let ready = Duration::from_secs_f64(v.cfg.ready_timeout_s);
        v.wait_until(ready, "LOCAL_POSITION_NED (the autopilot's position estimate)", |s| s.ned.is_some()).await?;
        v.anchor = v.find_anchor().await?;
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

    /// Where the take-off point is in LOCAL_NED: on the ground (disarmed), where the vehicle
    /// is; in the air, its home, which both firmwares put where they armed.
    async fn find_anchor(&self) -> Result<[f64; 3], VehicleError> {
        let (armed, here) = {
            let s = lock(&self.seen);
            (s.armed, s.ned)
        };
        let here = here.ok_or_else(|| link_err("no LOCAL_POSITION_NED yet"))?;
        if !armed {
            return Ok([here.n, here.e, here.d]);
        }
        if let Err(e) = self.command(MavCmd::MAV_CMD_REQUEST_MESSAGE, [242.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).await {
            tracing::warn!("HOME_POSITION not sent on request: {e}");
        }
        let wait = Duration::from_secs_f64(self.cfg.ack_timeout_s);
        let _ = self.wait_until(wait, "HOME_POSITION", |s| s.home.is_some()).await;
        Ok(lock(&self.seen).home.unwrap_or_else(|| {
            tracing::warn!("no HOME_POSITION from the airborne vehicle: the city frame starts at its local origin");
            [0.0; 3]
        }))
    }

    /// The firmware flown (from the HEARTBEAT, checked against the config).
    pub fn firmware(&self) -> Firmware {
        self.firmware
    }

    /// The vehicle's EXTENDED_SYS_STATE landed state, if it sends one.
    pub fn landed_state(&self) -> Option<MavLandedState> {
        lock(&self.seen).landed
    }

    /// The autopilot's latest STATUSTEXT lines (at most the last 64), oldest first.
    pub fn notices(&self) -> Vec<Notice> {
        lock(&self.seen).notices.iter().cloned().collect()
    }

    /// The pose the action model says the vehicle is at (world frame): where the actions
    /// flown since take-off should have put it. `None` before take-off and after a landing.
    pub fn intended_pose(&self) -> Option<Pose> {
        self.intended.map(|n| self.to_world(&n))
    }

    /// A world pose in the autopilot's LOCAL_NED.
    fn to_local(&self, p: &Pose) -> Ned {
        let n = to_ned(p, self.cfg.city_origin);
        Ned { n: n.n + self.anchor[0], e: n.e + self.anchor[1], d: n.d + self.anchor[2], yaw: n.yaw }
    }

    /// A LOCAL_NED pose in the world (city) frame.
    fn to_world(&self, n: &Ned) -> Pose {
        let rel = Ned { n: n.n - self.anchor[0], e: n.e - self.anchor[1], d: n.d - self.anchor[2], yaw: n.yaw };
        from_ned(&rel, self.cfg.city_origin)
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

    /// Sets the config's `params` (see [`AutopilotConfig::params`]), each read first for its
    /// type and confirmed by the autopilot's echo.
    async fn set_params(&self) -> Result<(), VehicleError> {
        for (name, &want) in &self.cfg.params {
            let refuse = |why: String| VehicleError::Refused { what: format!("parameter {name}"), why };
            params::check_name(name).map_err(refuse)?;
            let was = self.exchange_param(name, None).await?;
            let old = was.value(self.firmware);
            if params::same(was.kind, old, want) {
                tracing::info!("parameter {name} is already {want}");
                continue;
            }
            let raw = params::encode(self.firmware, was.kind, want).map_err(refuse)?;
            let now = self.exchange_param(name, Some((raw, was.kind))).await?;
            let got = now.value(self.firmware);
            if !params::same(now.kind, got, want) {
                return Err(refuse(format!("asked for {want}, the autopilot kept {got}")));
            }
            tracing::info!("parameter {name}: {old} -> {got}");
        }
        Ok(())
    }

    /// PARAM_REQUEST_READ (`set` None) or PARAM_SET, and the PARAM_VALUE that answers it: up to
    /// three tries of `ack_timeout_s` each (the request or its answer may be lost on UDP).
    async fn exchange_param(&self, name: &str, set: Option<(f32, MavParamType)>) -> Result<ParamValue, VehicleError> {
        const TRIES: u32 = 3;
        let wait = Duration::from_secs_f64(self.cfg.ack_timeout_s);
        for _ in 0..TRIES {
            let (sys, comp) = self.check_link()?;
            let mut replies = self.replies.subscribe();
            let msg = match set {
                None => MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
                    param_index: -1,
                    target_system: sys,
                    target_component: comp,
                    param_id: name.into(),
                }),
                Some((raw, kind)) => MavMessage::PARAM_SET(PARAM_SET_DATA {
                    param_value: raw,
                    target_system: sys,
                    target_component: comp,
                    param_id: name.into(),
                    param_type: kind,
                }),
            };
            self.send(&msg).await?;
            let answer = first_reply(&mut replies, wait, |r| match r {
                Reply::Param(p) if p.name == name => Some(p),
                _ => None,
            })
            .await;
            if let Some(p) = answer {
                return Ok(p);
            }
        }
        let asked = if set.is_some() { "PARAM_SET" } else { "PARAM_REQUEST_READ" };
        Err(VehicleError::Refused {
            what: format!("parameter {name}"),
            why: format!(
                "no PARAM_VALUE answered {TRIES} tries of {asked} ({wait:?} each): the autopilot has no such parameter, or the link drops it"
            ),
        })
    }

    fn check_link(&self) -> Result<(u8, u8), VehicleError> {
        lock(&self.seen)
            .live_target(self.cfg.link_timeout_s)
            .ok_or_else(|| link_err(format!("LINK_LOST: no heartbeat for {} s; nothing sent", self.cfg.link_timeout_s)))
    }

    async fn send(&self, msg: &MavMessage) -> Result<(), VehicleError> {
        self.link.send(&OUR_HEADER, msg).await.map(|_| ()).map_err(|e| link_err(format!("send failed: {e}")))
    }

    /// Sends a COMMAND_LONG and waits for its COMMAND_ACK (matched by command id). A refusal
    /// carries the STATUSTEXT lines the autopilot sent about it ("PreArm: ...").
    pub async fn command(&self, command: MavCmd, p: [f32; 7]) -> Result<(), VehicleError> {
        let (sys, comp) = self.check_link()?;
        let mut replies = self.replies.subscribe();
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
        let sent = Instant::now();
        self.send(&msg).await?;
        let wait = Duration::from_secs_f64(self.cfg.ack_timeout_s);
        let answer = first_reply(&mut replies, wait, |r| match r {
            Reply::Ack(c, r) if c == command => Some(r),
            _ => None,
        })
        .await;
        match answer {
            Some(MavResult::MAV_RESULT_ACCEPTED) => Ok(()),
            Some(r) => {
                // The reason is a STATUSTEXT, which may trail the ACK by a moment.
                tokio::time::sleep(REASON_GRACE).await;
                let said = lock(&self.seen).notices_since(sent);
                let why = if said.is_empty() {
                    format!("{r:?}")
                } else {
                    format!("{r:?} (the autopilot said: {})", said.join("; "))
                };
                Err(VehicleError::Refused { what: format!("{command:?}"), why })
            }
            None => Err(link_err(format!("no COMMAND_ACK for {command:?} within {wait:?}"))),
        }
    }

    /// DO_SET_MODE to a custom mode of the vehicle's firmware (see [`super::mode`], [`super::px4`]).
    pub async fn set_mode(&self, custom_mode: u32) -> Result<(), VehicleError> {
        self.command(MavCmd::MAV_CMD_DO_SET_MODE, self.firmware.set_mode_params(custom_mode)).await?;
        // Accepted: the vehicle is in that mode now, whatever its last heartbeat (≤ 1 s old) said.
        lock(&self.seen).custom_mode = custom_mode;
        Ok(())
    }

    /// The mode the edge steers in (GUIDED / OFFBOARD), if not in it. PX4 grants OFFBOARD only
    /// to a running stream — and may still say OFFBOARD with none running (after a landing) —
    /// so a hold where the vehicle is streams first.
    async fn enter_flight_mode(&self) -> Result<(), VehicleError> {
        let want = self.firmware.flight_mode();
        let (mode, streaming) = {
            let s = lock(&self.seen);
            (s.custom_mode, s.setpoint.is_some())
        };
        match self.firmware {
            Firmware::ArduPilot if mode == want => return Ok(()),
            Firmware::ArduPilot => {}
            Firmware::Px4 if mode == want && streaming => return Ok(()),
            Firmware::Px4 => {
                if !streaming {
                    lock(&self.seen).setpoint = Some(self.ned()?);
                }
                self.await_stream().await?;
            }
        }
        self.set_mode(want).await
    }

    /// PX4: waits until the setpoint stream has sent a few more (OFFBOARD wants one running).
    async fn await_stream(&self) -> Result<(), VehicleError> {
        let sent = lock(&self.seen).setpoints_sent;
        let wait = Duration::from_secs_f64(self.cfg.link_timeout_s);
        self.wait_until(wait, "setpoint stream", |s| s.setpoints_sent >= sent + SETPOINTS_BEFORE_OFFBOARD).await
    }

    /// Sends the vehicle to an absolute LOCAL_NED position and heading: once (ArduPilot GUIDED
    /// holds its last target) or as the streamed setpoint (PX4).
    async fn steer(&self, target: Ned) -> Result<(), VehicleError> {
        let (sys, comp) = self.check_link()?;
        match self.firmware {
            Firmware::ArduPilot => self.send(&position_target(&target, sys, comp, 0)).await,
            Firmware::Px4 => {
                lock(&self.seen).setpoint = Some(target);
                Ok(())
            }
        }
    }

    /// How close to its target an action must get: the config's, or the firmware's.
    fn position_tolerance_m(&self) -> f64 {
        self.cfg.position_tolerance_m.unwrap_or(self.firmware.position_tolerance_m())
    }

    /// Whether `now` is within tolerance of `want` (×`scale`) and settled.
    fn reached(&self, now: &Ned, want: &Ned, check: Check, scale: f64) -> bool {
        let speed = lock(&self.seen).speed;
        let tolerance = self.position_tolerance_m();
        let settled = self.cfg.settle_speed_m_s.unwrap_or(self.firmware.settle_speed_m_s());
        distance(now, want) <= tolerance * scale
            && (check == Check::Position || heading_error_deg(now, want) <= self.cfg.yaw_tolerance_deg * scale)
            && speed <= settled * scale
    }

    /// Stops where it is and stays there: a fixed target held in the flight mode — the
    /// intended pose if the vehicle is near it, else where it is now. Asked again while holding,
    /// it keeps the same target (a hover never creeps). If the flight mode is refused, the
    /// autopilot's own hold mode (BRAKE, AUTO.LOITER) instead.
    async fn hover_now(&mut self) -> Result<(), VehicleError> {
        self.check_link()?;
        let mode = lock(&self.seen).custom_mode;
        if self.holding.is_some() && mode == self.firmware.flight_mode() {
            return Ok(());
        }
        // Near the intended pose (between actions, or early in one), hold exactly that, so the
        // action model's chain goes on unbroken whatever the heading's wobble; further (well into
        // a move), stop where it is.
        let here = self.ned()?;
        let tolerance = self.position_tolerance_m();
        let hold = match self.intended {
            Some(i) if distance(&here, &i) <= 2.0 * tolerance => i,
            _ => here,
        };
        if let Err(e) = self.enter_flight_mode().await {
            // Refused (say, a failsafe has the vehicle): the autopilot's own hold instead.
            let fallback = self.firmware.hold_mode();
            tracing::warn!("hover: {e}; {} instead", self.firmware.mode_name(fallback));
            return self.set_mode(fallback).await;
        }
        self.steer(hold).await?;
        self.holding = Some(hold);
        self.intended = Some(hold);
        Ok(())
    }

    /// Into the flight mode and armed, retried once a second while the vehicle refuses (up to
    /// `ready_timeout_s`: a vehicle that just booted refuses until its EKF has settled).
    async fn arm_when_ready(&self) -> Result<(), VehicleError> {
        let limit = Duration::from_secs_f64(self.cfg.ready_timeout_s);
        let started = Instant::now();
        let arm = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        loop {
            let tried = match self.enter_flight_mode().await {
                Ok(()) => self.command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, arm).await,
                Err(e) => Err(e),
            };
            match tried {
                Ok(()) => return Ok(()),
                Err(VehicleError::Refused { what, why }) if started.elapsed() < limit => {
                    tracing::info!("{what} refused ({why}); retrying while the autopilot gets ready");
                    tokio::time::sleep(Duration::from_secs(1)).await;
                }
                Err(VehicleError::Refused { what, why }) => {
                    return Err(VehicleError::Refused { what, why: format!("{why}, still after {limit:?}") });
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// Into the flight mode, armed and at `takeoff_alt_m` above where it stands, which becomes
    /// the city frame's take-off point. A vehicle already flying (say, the edge restarted
    /// mid-flight) is taken over where it is instead, holding there.
    pub async fn take_off(&mut self) -> Result<(), VehicleError> {
        let (armed, landed) = {
            let s = lock(&self.seen);
            (s.armed, s.landed)
        };
        let flying = match landed {
            Some(MavLandedState::MAV_LANDED_STATE_IN_AIR) => true,
            Some(MavLandedState::MAV_LANDED_STATE_ON_GROUND) => false,
            // Taking off (the last report may predate the climb's end), landing, or not
            // reported: the altitude above the take-off point decides.
            _ => self.ned()?.d - self.anchor[2] < -1.0,
        };
        // Reported in the air, it is armed whatever the last HEARTBEAT (1 Hz) said: that may
        // predate the arming this flight's take-off did a moment ago. Judged by altitude alone
        // (a roof is not the air), it must also say it is armed.
        if flying && (armed || landed == Some(MavLandedState::MAV_LANDED_STATE_IN_AIR)) {
            // Holding where it is — at the intended pose if it is there (this edge flew it up
            // and turned it), so the action model's chain goes on unbroken.
            tracing::info!("vehicle already airborne ({landed:?}): taking it over without a take-off");
            return self.hover_now().await;
        }
        // Just landed and still armed: the autopilot's own disarm would cut this take-off short.
        if armed {
            self.await_disarm().await;
        }
        let here = self.ned()?;
        self.anchor = [here.n, here.e, here.d];
        self.intended = None;
        self.holding = None;
        let want = Ned { d: here.d - self.cfg.takeoff_alt_m, ..here };
        if self.firmware == Firmware::Px4 {
            // PX4's offboard take-off: a hold streams on the ground, OFFBOARD — asked for anew
            // whatever PX4 reports (after a landing it may still say OFFBOARD while its
            // commander is not following setpoints) — arm, climb.
            lock(&self.seen).setpoint = Some(here);
            self.await_stream().await?;
            if let Err(e) = self.set_mode(Firmware::Px4.flight_mode()).await {
                tracing::info!("OFFBOARD not granted yet ({e}); retried with the arming");
            }
        }
        self.arm_when_ready().await?;
        match self.firmware {
            Firmware::ArduPilot => {
                let alt = self.cfg.takeoff_alt_m as f32;
                self.command(MavCmd::MAV_CMD_NAV_TAKEOFF, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, alt]).await?;
                self.wait_for(want, Check::Position).await?;
                // Hold the heading it took off with, exactly.
                self.steer(want).await?;
            }
            Firmware::Px4 => self.steer(want).await?,
        }
        self.wait_for(want, Check::Pose).await?;
        self.intended = Some(want);
        Ok(())
    }

    /// Flies to a target in the flight mode and waits; on arrival it is the intended pose.
    async fn fly_to(&mut self, want: Ned) -> Result<(), VehicleError> {
        self.enter_flight_mode().await?;
        self.holding = None;
        self.steer(want).await?;
        self.wait_for(want, Check::Pose).await?;
        self.intended = Some(want);
        Ok(())
    }

    /// The pose actions start from: the intended one, unless the vehicle is far from it.
    fn start_pose(&self) -> Result<Ned, VehicleError> {
        let here = self.ned()?;
        Ok(match self.intended {
            Some(i) if distance(&i, &here) <= REANCHOR_M => i,
            Some(i) => {
                tracing::warn!(
                    "vehicle {:.1} m from its intended pose: flying on from where it is",
                    distance(&i, &here)
                );
                here
            }
            None => here,
        })
    }

    /// Turns to a world heading (ENU yaw, radians) where it is and waits.
    pub async fn face(&mut self, enu_yaw: f64) -> Result<(), VehicleError> {
        self.check_link()?;
        let start = self.start_pose()?;
        let want = Ned { yaw: to_ned(&Pose::new(0.0, 0.0, 0.0, enu_yaw), [0.0; 3]).yaw, ..start };
        self.fly_to(want).await
    }

    /// LAND, then waits until the vehicle says it is on the ground (EXTENDED_SYS_STATE) or,
    /// if it sends no landed state, until it disarms; then a little longer for the disarm both
    /// firmwares do by themselves after touching down (a mission started before it would be
    /// disarmed under it).
    pub async fn land_and_wait(&mut self) -> Result<(), VehicleError> {
        self.land().await?;
        let wait = Duration::from_secs_f64(self.cfg.land_timeout_s);
        self.wait_until(wait, "landing (ON_GROUND or disarmed)", |s| match s.landed {
            Some(l) if l != MavLandedState::MAV_LANDED_STATE_UNDEFINED => {
                l == MavLandedState::MAV_LANDED_STATE_ON_GROUND
            }
            _ => !s.armed,
        })
        .await?;
        self.await_disarm().await;
        Ok(())
    }

    /// Waits (up to [`AUTO_DISARM`]) for a vehicle on the ground to disarm by itself.
    async fn await_disarm(&self) {
        if self.wait_until(AUTO_DISARM, "the disarm after landing", |s| !s.armed).await.is_err() {
            tracing::info!("still armed {AUTO_DISARM:?} after touching down");
        }
    }

    fn ned(&self) -> Result<Ned, VehicleError> {
        lock(&self.seen).ned.ok_or_else(|| link_err("no LOCAL_POSITION_NED yet"))
    }

    /// Waits until the vehicle is at `want` and settled; not in `move_timeout_s`, it hovers
    /// and fails, saying how far off it was.
    async fn wait_for(&mut self, want: Ned, check: Check) -> Result<(), VehicleError> {
        let limit = Duration::from_secs_f64(self.cfg.move_timeout_s);
        let started = Instant::now();
        loop {
            self.check_link()?;
            let now = self.ned()?;
            if self.reached(&now, &want, check, 1.0) {
                return Ok(());
            }
            if started.elapsed() > limit {
                let off = format!("{:.2} m and {:.1}° away", distance(&now, &want), heading_error_deg(&now, &want));
                let _ = self.hover_now().await;
                return Err(link_err(format!("target not reached in {limit:?} ({off}); hovering")));
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// Leaves the steered mode for one the autopilot flies by itself; PX4's stream stops.
    async fn hand_over(&mut self, custom_mode: u32) -> Result<(), VehicleError> {
        self.set_mode(custom_mode).await?;
        lock(&self.seen).setpoint = None;
        self.intended = None;
        self.holding = None;
        Ok(())
    }
}

impl Vehicle for MavlinkVehicle {
    /// Moves chain from the intended pose (see the module doc).
    fn move_start(&self) -> Pose {
        self.start_pose().map(|n| self.to_world(&n)).unwrap_or_else(|_| self.pose())
    }

    /// The same range sensing as the simulator's, from the city the camera is rendered from.
    fn free_along(&self, from: Pose, to: Pose) -> Option<f64> {
        crate::envelope::sensed_in_city(&self.city, from, to)
    }

    fn area(&self) -> Option<crate::vehicle::Area> {
        Some(crate::vehicle::Area::of_city(&self.city))
    }

    fn mode(&self) -> String {
        self.firmware.mode_name(lock(&self.seen).custom_mode)
    }

    fn pose(&self) -> Pose {
        self.to_world(&lock(&self.seen).ned.unwrap_or_default())
    }

    async fn observe(&mut self) -> Result<ImagePayload, VehicleError> {
        self.check_link()?;
        let f = render(&self.city, &Camera::new(self.pose(), self.pitch_deg, self.resolution, self.resolution));
        ImagePayload::encode(ImageEncoding::Jpeg, f.width, f.height, &f.rgb)
            .map_err(|e| VehicleError::Camera(e.to_string()))
    }

    /// Flies `action` from the intended pose to where [`Action::apply`] puts it, heading
    /// included, and waits until the vehicle is there.
    async fn execute(&mut self, action: Action) -> Result<Executed, VehicleError> {
        self.check_link()?;
        let before = self.pose();
        if action != Action::Stop {
            let start = self.start_pose()?;
            let want = self.to_local(&action.apply(&self.to_world(&start)));
            self.fly_to(want).await?;
        }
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

    /// From SYS_STATUS.
    fn battery(&self) -> Option<dreamfly_proto::Battery> {
        lock(&self.seen).battery
    }

    /// The autopilot's STATUSTEXT lines not reported yet (at most the last 64).
    fn notices(&self) -> Vec<String> {
        lock(&self.seen).unreported.drain(..).collect()
    }

    /// [`MavlinkVehicle::take_off`]: a vehicle already airborne is taken over where it is.
    async fn take_off(&mut self) -> Result<(), VehicleError> {
        MavlinkVehicle::take_off(self).await
    }
}
