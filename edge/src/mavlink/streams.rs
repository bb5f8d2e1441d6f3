//! The MAVLink backend's background tasks and what they share: a reader keeping the latest
//! vehicle state ([`Seen`]), the autopilot's STATUSTEXT lines ([`Notice`]) and forwarding
//! COMMAND_ACKs and PARAM_VALUEs ([`Reply`]), our 1 Hz GCS heartbeat, and PX4's setpoint stream (which, like every command,
//! stops while the vehicle's heartbeat is stale).

use super::frame::{Ned, POSITION_AND_YAW};
use super::params::ParamValue;
use ::mavlink::dialects::ardupilotmega::{
    HEARTBEAT_DATA, MavAutopilot, MavCmd, MavFrame, MavLandedState, MavMessage, MavModeFlag, MavResult, MavSeverity,
    MavState, MavType, PositionTargetTypemask, SET_POSITION_TARGET_LOCAL_NED_DATA,
};
use ::mavlink::{AsyncMavConnection, MavHeader};
use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::broadcast;

/// One STATUSTEXT line from the autopilot: why it refused an arming, what its EKF is doing,
/// which failsafe it took.
#[derive(Debug, Clone, PartialEq)]
pub struct Notice {
    /// When it arrived.
    pub at: Instant,
    /// RFC-5424 severity (EMERGENCY .. DEBUG).
    pub severity: MavSeverity,
    /// The text, as the autopilot wrote it.
    pub text: String,
}

/// What the reader hands to whoever waits on an answer: a command's COMMAND_ACK or a
/// parameter's PARAM_VALUE.
#[derive(Debug, Clone, PartialEq)]
pub(super) enum Reply {
    Ack(MavCmd, MavResult),
    Param(ParamValue),
}

/// How many STATUSTEXT lines are kept.
const NOTICES_KEPT: usize = 64;

#[derive(Debug, Default)]
pub(super) struct Seen {
    pub(super) ned: Option<Ned>,
    /// Ground speed from LOCAL_POSITION_NED, m/s (3-D).
    pub(super) speed: f64,
    /// HOME_POSITION's local position (NED, metres), once sent.
    pub(super) home: Option<[f64; 3]>,
    pub(super) notices: VecDeque<Notice>,
    /// The lines not yet handed to telemetry ([`crate::vehicle::Vehicle::notices`]).
    pub(super) unreported: VecDeque<String>,
    pub(super) custom_mode: u32,
    pub(super) armed: bool,
    pub(super) autopilot: Option<MavAutopilot>,
    pub(super) landed: Option<MavLandedState>,
    pub(super) heartbeat: Option<Instant>,
    pub(super) target: Option<(u8, u8)>,
    /// Other systems heard on the link (and ignored): a MAVProxy or mavlink-router link can
    /// carry several vehicles, and only the first autopilot heard is flown.
    pub(super) others: std::collections::BTreeSet<u8>,
    /// The system to fly, if the config names one; otherwise the first autopilot heard.
    pub(super) only_system: Option<u8>,
    /// PX4: what the setpoint task streams; `None` streams nothing.
    pub(super) setpoint: Option<Ned>,
    pub(super) setpoints_sent: u64,
    /// From SYS_STATUS, once sent.
    pub(super) battery: Option<dreamfly_proto::Battery>,
}

impl Seen {
    /// Folds one message from the link into what is known of the vehicle; a COMMAND_ACK or a
    /// PARAM_VALUE is handed back for whoever waits on it. Only the vehicle's own messages count.
    pub(super) fn absorb(&mut self, header: &MavHeader, msg: MavMessage) -> Option<Reply> {
        // System ids are one byte on the wire; the crate widens them.
        let system = u8::try_from(header.system_id).unwrap_or(u8::MAX);
        let autopilot_beat = matches!(&msg, MavMessage::HEARTBEAT(h)
            if h.mavtype != MavType::MAV_TYPE_GCS && h.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID);
        match self.target {
            // The first autopilot heard (or the one asked for) is the vehicle; until then only
            // its heartbeat counts.
            None if !autopilot_beat || self.only_system.is_some_and(|only| only != system) => {
                if autopilot_beat && self.others.insert(system) {
                    tracing::warn!("ignoring system {system} on the link: waiting for system {:?}", self.only_system);
                }
                return None;
            }
            Some((sys, _)) if sys != system => {
                if self.others.insert(system) {
                    tracing::warn!("ignoring system {system} on the link: flying system {sys}");
                }
                return None;
            }
            _ => {}
        }
        match msg {
            MavMessage::HEARTBEAT(h) if autopilot_beat => {
                self.heartbeat = Some(Instant::now());
                self.target = Some((system, header.component_id));
                self.custom_mode = h.custom_mode;
                self.autopilot = Some(h.autopilot);
                self.armed = h.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
            }
            // A position or heading that is not a number is no estimate: the last one stands.
            MavMessage::LOCAL_POSITION_NED(p) if [p.x, p.y, p.z, p.vx, p.vy, p.vz].iter().all(|v| v.is_finite()) => {
                let yaw = self.ned.map_or(0.0, |n| n.yaw);
                self.ned = Some(Ned { n: p.x as f64, e: p.y as f64, d: p.z as f64, yaw });
                // In f64: squaring a large f32 velocity would overflow to infinity.
                self.speed = [p.vx, p.vy, p.vz].iter().map(|v| f64::from(*v).powi(2)).sum::<f64>().sqrt();
            }
            MavMessage::ATTITUDE(a) if a.yaw.is_finite() => {
                if let Some(n) = self.ned.as_mut() {
                    n.yaw = a.yaw as f64;
                }
            }
            MavMessage::EXTENDED_SYS_STATE(x) => self.landed = Some(x.landed_state),
            // -1 and UINT16_MAX are MAVLink's "not known".
            MavMessage::SYS_STATUS(x) => {
                self.battery = Some(dreamfly_proto::Battery {
                    percent: (x.battery_remaining >= 0).then_some(f32::from(x.battery_remaining)),
                    voltage_v: (x.voltage_battery != u16::MAX).then(|| f32::from(x.voltage_battery) / 1000.0),
                    modelled: false,
                })
            }
            MavMessage::HOME_POSITION(h) if [h.x, h.y, h.z].iter().all(|v| v.is_finite()) => {
                self.home = Some([h.x as f64, h.y as f64, h.z as f64])
            }
            MavMessage::STATUSTEXT(t) => {
                let text = match t.text.to_str() {
                    Ok(text) => text.to_string(),
                    Err(_) => String::from_utf8_lossy(&t.text[..]).trim_end_matches('\0').to_string(),
                };
                self.notice(t.severity, text);
            }
            MavMessage::COMMAND_ACK(a) => return Some(Reply::Ack(a.command, a.result)),
            // A name that is not text names no parameter the edge asked for.
            MavMessage::PARAM_VALUE(p) => {
                let name = p.param_id.to_str().ok()?.to_string();
                return Some(Reply::Param(ParamValue { name, raw: p.param_value, kind: p.param_type }));
            }
            _ => {}
        }
        None
    }

    /// The vehicle's ids while its heartbeat is fresh.
    pub(super) fn live_target(&self, link_timeout_s: f64) -> Option<(u8, u8)> {
        let fresh = self.heartbeat.is_some_and(|t| t.elapsed().as_secs_f64() < link_timeout_s);
        self.target.filter(|_| fresh)
    }

    /// The texts of the notices that arrived since `t`.
    pub(super) fn notices_since(&self, t: Instant) -> Vec<String> {
        self.notices.iter().filter(|n| n.at >= t).map(|n| n.text.clone()).collect()
    }

    fn notice(&mut self, severity: MavSeverity, text: String) {
        if severity as u32 <= MavSeverity::MAV_SEVERITY_WARNING as u32 {
            tracing::warn!("autopilot: {text}");
        } else {
            tracing::info!("autopilot: {text}");
        }
        if self.notices.len() == NOTICES_KEPT {
            self.notices.pop_front();
        }
        if self.unreported.len() == NOTICES_KEPT {
            self.unreported.pop_front();
        }
        self.unreported.push_back(text.clone());
        self.notices.push_back(Notice { at: Instant::now(), severity, text });
    }
}

/// SET_POSITION_TARGET_LOCAL_NED to an absolute LOCAL_NED position and heading (frame 1,
/// position + yaw): how both firmwares are steered.
pub(super) fn position_target(t: &Ned, sys: u8, comp: u8, time_boot_ms: u32) -> MavMessage {
    MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms,
        x: t.n as f32,
        y: t.e as f32,
        z: t.d as f32,
        yaw: t.yaw as f32,
        type_mask: PositionTargetTypemask::from_bits_truncate(POSITION_AND_YAW),
        target_system: sys,
        target_component: comp,
        coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
        ..Default::default()
    })
}

pub(super) type Link = ::mavlink::AsyncConnection<MavMessage>;

/// Our identity on the link: a ground station.
pub(super) const OUR_HEADER: MavHeader = MavHeader { system_id: 255, component_id: 190, sequence: 0 };

pub(super) fn lock(s: &Mutex<Seen>) -> std::sync::MutexGuard<'_, Seen> {
    s.lock().unwrap_or_else(|p| p.into_inner())
}

/// PX4: sends the current setpoint every `period` while there is one and the link is alive.
pub(super) async fn stream_setpoints(link: Arc<Link>, seen: Arc<Mutex<Seen>>, period: Duration, link_timeout_s: f64) {
    let started = Instant::now();
    let mut tick = tokio::time::interval(period);
    loop {
        tick.tick().await;
        let (setpoint, target) = {
            let s = lock(&seen);
            (s.setpoint, s.live_target(link_timeout_s))
        };
        let (Some(sp), Some((sys, comp))) = (setpoint, target) else { continue };
        let msg = position_target(&sp, sys, comp, started.elapsed().as_millis() as u32);
        match link.send(&OUR_HEADER, &msg).await {
            Ok(_) => lock(&seen).setpoints_sent += 1,
            Err(e) => tracing::debug!("setpoint not sent: {e}"),
        }
    }
}

pub(super) async fn read(link: Arc<Link>, seen: Arc<Mutex<Seen>>, replies: broadcast::Sender<Reply>) {
    loop {
        let (header, msg) = match link.recv().await {
            Ok(m) => m,
            Err(e) => {
                tracing::debug!("mavlink read: {e}");
                tokio::time::sleep(Duration::from_millis(10)).await;
                continue;
            }
        };
        let reply = lock(&seen).absorb(&header, msg);
        if let Some(reply) = reply {
            let _ = replies.send(reply);
        }
    }
}

pub(super) async fn announce(link: Arc<Link>) {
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

#[cfg(test)]
mod tests {
    use super::*;
    use ::mavlink::dialects::ardupilotmega::LOCAL_POSITION_NED_DATA;

    fn beat(autopilot: MavAutopilot, mavtype: MavType) -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 4,
            mavtype,
            autopilot,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    fn at(x: f32) -> MavMessage {
        MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA { x, ..Default::default() })
    }

    #[tokio::test]
    async fn only_the_first_autopilot_heard_is_read() {
        // A shared link (MAVProxy, mavlink-router) can carry a ground station and several vehicles.
        let port = std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let link = Arc::new(::mavlink::connect_async::<MavMessage>(&format!("udpin:127.0.0.1:{port}")).await.unwrap());
        let seen = Arc::new(Mutex::new(Seen::default()));
        let (acks, _) = broadcast::channel(4);
        let reader = tokio::spawn(read(link, seen.clone(), acks));
        let peer = ::mavlink::connect_async::<MavMessage>(&format!("udpout:127.0.0.1:{port}")).await.unwrap();
        let from = |system_id| MavHeader { system_id, component_id: 1, sequence: 0 };
        let sends = [
            (200, beat(MavAutopilot::MAV_AUTOPILOT_INVALID, MavType::MAV_TYPE_GCS)),
            (3, at(99.0)),
            (1, beat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, MavType::MAV_TYPE_QUADROTOR)),
            (1, at(1.0)),
            (9, beat(MavAutopilot::MAV_AUTOPILOT_PX4, MavType::MAV_TYPE_QUADROTOR)),
            (9, at(50.0)),
        ];
        for (system, msg) in sends.clone() {
            peer.send(&from(system), &msg).await.unwrap();
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
        {
            let s = lock(&seen);
            assert_eq!(s.target, Some((1, 1)), "the first autopilot's heartbeat");
            assert_eq!(s.ned.map(|n| n.n), Some(1.0), "its position, not the others'");
            assert_eq!(s.autopilot, Some(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA));
            assert_eq!(s.others.iter().copied().collect::<Vec<_>>(), vec![9]);
        }
        reader.abort();

        // Asked for system 9, the same traffic gives system 9.
        let seen = Arc::new(Mutex::new(Seen { only_system: Some(9), ..Seen::default() }));
        let port = std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let link = Arc::new(::mavlink::connect_async::<MavMessage>(&format!("udpin:127.0.0.1:{port}")).await.unwrap());
        let (acks, _) = broadcast::channel(4);
        let reader = tokio::spawn(read(link, seen.clone(), acks));
        let peer = ::mavlink::connect_async::<MavMessage>(&format!("udpout:127.0.0.1:{port}")).await.unwrap();
        for (system, msg) in sends {
            peer.send(&from(system), &msg).await.unwrap();
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
        {
            let s = lock(&seen);
            assert_eq!((s.target, s.ned.map(|n| n.n)), (Some((9, 1)), Some(50.0)));
            assert_eq!(s.others.iter().copied().collect::<Vec<_>>(), vec![1]);
        }
        reader.abort();
    }

    fn messages(v: &[f32; 6]) -> Vec<MavMessage> {
        use ::mavlink::dialects::ardupilotmega::{
            ATTITUDE_DATA, COMMAND_ACK_DATA, HOME_POSITION_DATA, STATUSTEXT_DATA, SYS_STATUS_DATA,
        };
        vec![
            beat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, MavType::MAV_TYPE_QUADROTOR),
            MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                x: v[0],
                y: v[1],
                z: v[2],
                vx: v[3],
                vy: v[4],
                vz: v[5],
                ..Default::default()
            }),
            MavMessage::ATTITUDE(ATTITUDE_DATA { yaw: v[3], ..Default::default() }),
            MavMessage::HOME_POSITION(HOME_POSITION_DATA { x: v[4], y: v[5], z: v[0], ..Default::default() }),
            MavMessage::STATUSTEXT(STATUSTEXT_DATA::default()),
            MavMessage::SYS_STATUS(SYS_STATUS_DATA::default()),
            MavMessage::COMMAND_ACK(COMMAND_ACK_DATA::default()),
        ]
    }

    proptest::proptest! {
        /// What the edge reads off a MAVLink link: real frames (any float values, NaN and
        /// infinities included) mutated, parsed by the mavlink crate and folded into the
        /// vehicle state. Never a panic; never a position, heading or home that is not a number.
        #[test]
        fn fuzz_mavlink_frames(
            values in proptest::array::uniform6(proptest::num::f32::ANY),
            changes in dreamfly_proto::fuzz::mutations(),
        ) {
            let mut bytes = Vec::new();
            for (sequence, m) in messages(&values).iter().enumerate() {
                let header = MavHeader { system_id: 1, component_id: 1, sequence: sequence as u8 };
                ::mavlink::write_v2_msg(&mut bytes, header, m).unwrap();
            }
            let bytes = dreamfly_proto::fuzz::apply(&bytes, &changes);
            let mut reader = ::mavlink::MavlinkReader::new(&bytes[..]);
            let mut seen = Seen::default();
            for _ in 0..=bytes.len() {
                match reader.read_any_message::<MavMessage>() {
                    Ok((header, msg)) => drop(seen.absorb(&header, msg)),
                    Err(::mavlink::error::MessageReadError::Io(_)) => break,
                    Err(_) => {}
                }
            }
            if let Some(n) = seen.ned {
                proptest::prop_assert!([n.n, n.e, n.d, n.yaw].iter().all(|v| v.is_finite()), "{n:?}");
            }
            proptest::prop_assert!(seen.speed.is_finite());
            proptest::prop_assert!(seen.home.is_none_or(|h| h.iter().all(|v| v.is_finite())));
            proptest::prop_assert!(seen.notices.len() <= NOTICES_KEPT);
        }
    }
}
