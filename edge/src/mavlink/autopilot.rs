//! A [`Vehicle`] over MAVLink: an ArduCopter (or compatible) autopilot in GUIDED mode.
//!
//! A reader task keeps the latest HEARTBEAT (mode, armed), LOCAL_POSITION_NED and ATTITUDE
//! and forwards COMMAND_ACKs; a heartbeat task announces us as a GCS at 1 Hz. Moves are
//! SET_POSITION_TARGET_LOCAL_NED body offsets (frame 9, position only), turns
//! MAV_CMD_CONDITION_YAW (relative); each waits until the pose is within tolerance, and a move
//! that does not get there in time brakes and fails. Hover = BRAKE, land = LAND, return = RTL.
//! With no heartbeat for `link_timeout_s` nothing is sent: every call fails with a link error.

use super::frame::{Ned, body_offset, body_to_ned, from_ned, yaw_command};
use super::mode;
use crate::vehicle::{Executed, Vehicle, VehicleError};
use ::mavlink::dialects::ardupilotmega::{
    COMMAND_LONG_DATA, HEARTBEAT_DATA, MavAutopilot, MavCmd, MavFrame, MavMessage, MavModeFlag, MavResult, MavState,
    MavType, PositionTargetTypemask, SET_POSITION_TARGET_LOCAL_NED_DATA,
};
use ::mavlink::{AsyncMavConnection, MavHeader};
use dreamfly_proto::{Action, ImageEncoding, ImagePayload, Pose};
use dreamfly_sim::city::City;
use dreamfly_sim::render::{Camera, render};
use serde::{Deserialize, Serialize};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::broadcast;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AutopilotConfig {
    /// `udpin:host:port`, `udpout:host:port` or `tcpout:host:port` (the mavlink crate's URLs).
    pub url: String,
    /// Take-off altitude above home, metres.
    pub takeoff_alt_m: f64,
    /// World position (city frame) of the autopilot's home / LOCAL_NED origin.
    pub city_origin: [f64; 3],
    pub position_tolerance_m: f64,
    pub yaw_tolerance_deg: f64,
    /// A move or turn not completed in this time brakes and fails.
    pub move_timeout_s: f64,
    /// No vehicle heartbeat for this long: the link is lost, nothing is sent.
    pub link_timeout_s: f64,
    /// How long to wait for a COMMAND_ACK.
    pub ack_timeout_s: f64,
}

impl Default for AutopilotConfig {
    fn default() -> Self {
        AutopilotConfig {
            url: "udpin:0.0.0.0:14550".into(),
            takeoff_alt_m: 10.0,
            city_origin: [0.0, 0.0, 0.0],
            position_tolerance_m: 0.5,
            yaw_tolerance_deg: 3.0,
            move_timeout_s: 30.0,
            link_timeout_s: 3.0,
            ack_timeout_s: 3.0,
        }
    }
}

#[derive(Debug, Default)]
struct Seen {
    ned: Option<Ned>,
    custom_mode: u32,
    armed: bool,
    heartbeat: Option<Instant>,
    target: Option<(u8, u8)>,
}

type Link = ::mavlink::AsyncConnection<MavMessage>;

/// Our identity on the link: a ground station.
const OUR_HEADER: MavHeader = MavHeader { system_id: 255, component_id: 190, sequence: 0 };

pub struct MavlinkVehicle {
    link: Arc<Link>,
    seen: Arc<Mutex<Seen>>,
    acks: broadcast::Sender<(MavCmd, MavResult)>,
    cfg: AutopilotConfig,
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

fn lock(s: &Mutex<Seen>) -> std::sync::MutexGuard<'_, Seen> {
    s.lock().unwrap_or_else(|p| p.into_inner())
}

impl MavlinkVehicle {
    /// Connects, waits for the vehicle's first heartbeat and asks for position and attitude
    /// at 10 Hz. Fails with a clear error on a bad URL or a silent vehicle.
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
        let v = MavlinkVehicle { link, seen, acks, cfg, city, pitch_deg, resolution, tasks: vec![reader, heartbeat] };
        let wait = Duration::from_secs_f64(v.cfg.link_timeout_s);
        v.wait_until(wait, "HEARTBEAT", |s| s.target.is_some()).await?;
        v.request_streams().await?;
        v.wait_until(wait, "LOCAL_POSITION_NED", |s| s.ned.is_some()).await?;
        Ok(v)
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
        for id in [32.0, 30.0] {
            // LOCAL_POSITION_NED (32) and ATTITUDE (30) every 100 ms.
            self.command(MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, [id, 100_000.0, 0.0, 0.0, 0.0, 0.0, 0.0]).await?;
        }
        Ok(())
    }

    fn check_link(&self) -> Result<(u8, u8), VehicleError> {
        let s = lock(&self.seen);
        let fresh = s.heartbeat.is_some_and(|t| t.elapsed().as_secs_f64() < self.cfg.link_timeout_s);
        match (fresh, s.target) {
            (true, Some(t)) => Ok(t),
            _ => Err(link_err(format!("LINK_LOST: no heartbeat for {} s; nothing sent", self.cfg.link_timeout_s))),
        }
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

    pub async fn set_mode(&self, custom_mode: u32) -> Result<(), VehicleError> {
        // param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 = the autopilot's custom mode.
        self.command(MavCmd::MAV_CMD_DO_SET_MODE, [1.0, custom_mode as f32, 0.0, 0.0, 0.0, 0.0, 0.0]).await?;
        // Accepted: the vehicle is in that mode now, whatever its last heartbeat (≤ 1 s old) said.
        lock(&self.seen).custom_mode = custom_mode;
        Ok(())
    }

    /// GUIDED, arm, take off to `takeoff_alt_m`, and wait until there.
    pub async fn take_off(&mut self) -> Result<(), VehicleError> {
        self.set_mode(mode::GUIDED).await?;
        self.command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).await?;
        let alt = self.cfg.takeoff_alt_m as f32;
        self.command(MavCmd::MAV_CMD_NAV_TAKEOFF, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, alt]).await?;
        let mut want = self.ned()?;
        want.d = -self.cfg.takeoff_alt_m;
        self.wait_for(want, false).await
    }

    /// Turns to a world heading (ENU yaw, radians) with an absolute CONDITION_YAW and waits.
    pub async fn face(&self, enu_yaw: f64) -> Result<(), VehicleError> {
        let want = Ned { yaw: super::frame::to_ned(&Pose::new(0.0, 0.0, 0.0, enu_yaw), [0.0; 3]).yaw, ..self.ned()? };
        let deg = want.yaw.to_degrees().rem_euclid(360.0) as f32;
        self.command(MavCmd::MAV_CMD_CONDITION_YAW, [deg, 30.0, 1.0, 0.0, 0.0, 0.0, 0.0]).await?;
        self.wait_for(want, true).await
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
                let _ = self.set_mode(mode::BRAKE).await;
                return Err(link_err(format!("target not reached in {limit:?}; braked")));
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    async fn ensure_guided(&self) -> Result<(), VehicleError> {
        if lock(&self.seen).custom_mode != mode::GUIDED {
            self.set_mode(mode::GUIDED).await?;
        }
        Ok(())
    }
}

impl Vehicle for MavlinkVehicle {
    fn mode(&self) -> String {
        mode::name(lock(&self.seen).custom_mode)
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
        self.ensure_guided().await?;
        let before = self.pose();
        let start = self.ned()?;
        if let Some(offset) = body_offset(action) {
            let d = body_to_ned(offset, start.yaw);
            let want = Ned { n: start.n + d[0], e: start.e + d[1], d: start.d + d[2], yaw: start.yaw };
            self.send(&MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
                time_boot_ms: 0,
                x: offset[0] as f32,
                y: offset[1] as f32,
                z: offset[2] as f32,
                type_mask: PositionTargetTypemask::from_bits_truncate(POSITION_ONLY),
                target_system: sys,
                target_component: comp,
                coordinate_frame: BODY_OFFSET_NED,
                ..Default::default()
            }))
            .await?;
            self.wait_for(want, false).await?;
        } else if let Some((deg, dir)) = yaw_command(action) {
            // NED yaw grows clockwise: direction 1 (clockwise) adds, −1 subtracts.
            let want = Ned { yaw: start.yaw + dir as f64 * deg.to_radians(), ..start };
            self.command(MavCmd::MAV_CMD_CONDITION_YAW, [deg as f32, 30.0, dir, 1.0, 0.0, 0.0, 0.0]).await?;
            self.wait_for(want, true).await?;
        }
        let after = self.pose();
        let travelled =
            ((after.x - before.x).powi(2) + (after.y - before.y).powi(2) + (after.z - before.z).powi(2)).sqrt();
        // The autopilot reports no collisions; obstacle avoidance is its business.
        Ok(Executed { pose: after, collided: false, travelled })
    }

    async fn hover(&mut self) -> Result<(), VehicleError> {
        self.set_mode(mode::BRAKE).await
    }

    async fn land(&mut self) -> Result<(), VehicleError> {
        self.set_mode(mode::LAND).await
    }

    async fn return_to_start(&mut self) -> Result<(), VehicleError> {
        self.set_mode(mode::RTL).await
    }
}

/// ArduPilot's frame 9 for body-relative moves. MAVLink deprecated the name in favour of
/// BODY_FRD, but ArduCopter's GUIDED mode documents and accepts 9.
#[allow(deprecated)]
pub const BODY_OFFSET_NED: MavFrame = MavFrame::MAV_FRAME_BODY_OFFSET_NED;

/// ArduPilot's "position only" type mask (ignore velocity, acceleration, yaw and yaw rate).
pub const POSITION_ONLY: u16 = 3576;

async fn read(link: Arc<Link>, seen: Arc<Mutex<Seen>>, acks: broadcast::Sender<(MavCmd, MavResult)>) {
    loop {
        let (header, msg) = match link.recv().await {
            Ok(m) => m,
            Err(e) => {
                tracing::debug!("mavlink read: {e}");
                tokio::time::sleep(Duration::from_millis(10)).await;
                continue;
            }
        };
        let mut s = lock(&seen);
        match msg {
            MavMessage::HEARTBEAT(h) if h.mavtype != MavType::MAV_TYPE_GCS => {
                s.heartbeat = Some(Instant::now());
                // System ids are one byte on the wire; the crate widens them.
                s.target = Some((u8::try_from(header.system_id).unwrap_or(u8::MAX), header.component_id));
                s.custom_mode = h.custom_mode;
                s.armed = h.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
            }
            MavMessage::LOCAL_POSITION_NED(p) => {
                let yaw = s.ned.map_or(0.0, |n| n.yaw);
                s.ned = Some(Ned { n: p.x as f64, e: p.y as f64, d: p.z as f64, yaw });
            }
            MavMessage::ATTITUDE(a) => {
                if let Some(n) = s.ned.as_mut() {
                    n.yaw = a.yaw as f64;
                }
            }
            MavMessage::COMMAND_ACK(a) => {
                drop(s);
                let _ = acks.send((a.command, a.result));
            }
            _ => {}
        }
    }
}

async fn announce(link: Arc<Link>) {
    let beat = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_GCS,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    });
    let mut tick = tokio::time::interval(Duration::from_secs(1));
    loop {
        tick.tick().await;
        if let Err(e) = link.send(&OUR_HEADER, &beat).await {
            tracing::debug!("heartbeat not sent: {e}");
        }
    }
}
