//! One UAV on Zenoh: the flight loop with the Zenoh planner and a [`ZenohLink`] — telemetry on
//! `dreamfly/<fleet>/<uav>/telemetry` after every request and at a fixed rate, camera frames on
//! `.../camera` at a low rate, operator commands from `.../command`.
//!
//! Outgoing messages go through a bounded, drop-oldest [`outbox`](crate::outbox) to a
//! publisher task, so a slow network never delays a hover command and a cut one never grows
//! memory: the newest messages are kept, the dropped ones counted and logged. Which
//! publishers may send commands is Zenoh's access control (config/zenoh/); a command that
//! does not decode is logged and dropped here.

use crate::flight::{FlightConfig, FlightError, FlightReport, Link, Mission};
use crate::outbox::{self, Outbox, OutboxReader};
use crate::recording::fly_recorded;
use crate::vehicle::Vehicle;
use crate::zenoh_planner::ZenohPlanner;
use dreamfly_proto::keys::{KeyError, Topic, UavKey};
use dreamfly_proto::{
    CameraFrame, CommandAck, CommandKind, FlightStatus, OperatorCommand, Telemetry, decode, encode, now_us,
};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::mpsc;
use std::time::{Duration, Instant};
use zenoh::Session;
use zenoh::pubsub::Subscriber;

/// Why an edge on Zenoh stopped.
#[derive(Debug, thiserror::Error)]
pub enum EdgeError {
    /// The fleet or UAV name cannot be a key-expression chunk.
    #[error("fleet/uav name: {0}")]
    Key(#[from] KeyError),
    /// Zenoh refused to declare what the edge needs (the command subscriber).
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The flight itself failed (see [`FlightError`]).
    #[error(transparent)]
    Flight(#[from] FlightError),
}

/// How chatty the edge is on Zenoh.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkConfig {
    /// The latest telemetry is re-sent at this rate even when nothing happens (a heartbeat the
    /// console's OFFLINE detection relies on).
    pub telemetry_hz: f64,
    /// Camera frames per second at most; 0 sends none.
    pub camera_hz: f64,
    /// Messages (telemetry and camera frames) waiting to be published at most; when the
    /// network falls behind, the oldest are dropped and counted.
    #[serde(default = "default_outbox")]
    pub outbox: usize,
}

fn default_outbox() -> usize {
    outbox::DEFAULT_CAPACITY
}

impl Default for LinkConfig {
    fn default() -> Self {
        LinkConfig { telemetry_hz: 2.0, camera_hz: 2.0, outbox: default_outbox() }
    }
}

/// One message waiting in the outbox.
enum Out {
    /// Boxed: a telemetry message is three times a camera frame's header.
    Telemetry(Box<Telemetry>),
    Camera(CameraFrame),
}

/// The flight loop's [`Link`] over Zenoh: owns the command subscriber and the outbox the
/// publisher task reads. Dropping it stops the publisher after it drains.
pub struct ZenohLink {
    tx: Outbox<Out>,
    commands: mpsc::Receiver<OperatorCommand>,
    camera_every: Option<Duration>,
    last_camera: Option<Instant>,
    _subscriber: Subscriber<()>,
    publisher: tokio::task::JoinHandle<()>,
}

impl ZenohLink {
    /// Subscribes to `uav`'s commands and starts its publisher (telemetry heartbeat at
    /// `cfg.telemetry_hz`, camera frames thinned to `cfg.camera_hz`).
    pub async fn open(session: &Session, uav: &UavKey, cfg: LinkConfig) -> Result<Self, EdgeError> {
        let (tx, rx) = outbox::channel("edge telemetry", cfg.outbox);
        let (cmd_tx, commands) = mpsc::channel();
        let command_key = uav.key(Topic::Command);
        let subscriber = session
            .declare_subscriber(&command_key)
            .callback(move |sample| match decode::<OperatorCommand>(&sample.payload().to_bytes()) {
                Ok(c) => drop(cmd_tx.send(c)),
                Err(e) => tracing::warn!(key = %sample.key_expr(), "dropped a malformed command: {e}"),
            })
            .await
            .map_err(|e| EdgeError::Zenoh(e.to_string()))?;
        let heartbeat = (cfg.telemetry_hz > 0.0).then(|| Duration::from_secs_f64(1.0 / cfg.telemetry_hz));
        let publisher = tokio::spawn(publish(session.clone(), uav.clone(), rx, heartbeat));
        Ok(ZenohLink {
            tx,
            commands,
            camera_every: (cfg.camera_hz > 0.0).then(|| Duration::from_secs_f64(1.0 / cfg.camera_hz)),
            last_camera: None,
            _subscriber: subscriber,
            publisher,
        })
    }

    /// Messages the outbox has dropped so far because the network was behind.
    pub fn dropped(&self) -> u64 {
        self.tx.dropped()
    }

    /// Closes the outgoing channel and waits until everything queued is published.
    pub async fn close(self) {
        let ZenohLink { tx, publisher, .. } = self;
        drop(tx);
        let _ = publisher.await;
    }
}

impl Link for ZenohLink {
    fn telemetry(&mut self, t: Telemetry) {
        self.tx.push(Out::Telemetry(Box::new(t)));
    }

    fn camera(&mut self, frame: CameraFrame) {
        let Some(every) = self.camera_every else { return };
        if self.last_camera.is_none_or(|t| t.elapsed() >= every) {
            self.last_camera = Some(Instant::now());
            self.tx.push(Out::Camera(frame));
        }
    }

    fn command(&mut self) -> Option<OperatorCommand> {
        self.commands.try_recv().ok()
    }
}

/// Publishes what the loop sends, numbering telemetry, and re-sends the latest telemetry
/// (without its notices, which are said once) whenever `heartbeat` passes without one.
///
/// The latest command's ack rides on every telemetry after it until the next command's: a put
/// is dropped when Zenoh's queue is full and the outbox drops its oldest when the network is
/// behind, and an ack said once was lost that way on a loaded machine (the operator saw
/// "waiting for the edge" for a command the edge had carried out). Receivers key an ack by its
/// command id, so hearing it again changes nothing.
async fn publish(session: Session, uav: UavKey, mut rx: OutboxReader<Out>, heartbeat: Option<Duration>) {
    let (tkey, ckey) = (uav.key(Topic::Telemetry), uav.key(Topic::Camera));
    let mut last: Option<Telemetry> = None;
    let mut seq = 0u64;
    let beat = heartbeat.unwrap_or(Duration::from_secs(3600));
    loop {
        let out = tokio::select! {
            m = rx.recv() => match m {
                Some(m) => m,
                None => break,
            },
            _ = tokio::time::sleep(beat), if heartbeat.is_some() && last.is_some() => {
                let Some(mut t) = last.clone() else { continue };
                t.notices.clear();
                t.time_us = now_us();
                Out::Telemetry(Box::new(t))
            }
        };
        let (key, bytes) = match out {
            Out::Telemetry(mut t) => {
                seq += 1;
                t.seq = seq;
                if t.ack.is_none() {
                    t.ack = last.as_ref().and_then(|l| l.ack.clone());
                }
                last = Some((*t).clone());
                (&tkey, encode(&*t))
            }
            Out::Camera(f) => (&ckey, encode(&f)),
        };
        match bytes {
            Ok(b) => {
                if let Err(e) = session.put(key, b).await {
                    tracing::debug!(%key, "not published: {e}");
                }
            }
            Err(e) => tracing::error!(%key, "cannot encode: {e}"),
        }
    }
}

/// How a UAV flies on Zenoh: its fleet, its loop, its link and where its flights are recorded.
#[derive(Debug, Clone, Copy)]
pub struct FlightSetup<'a> {
    /// The fleet whose cloud plans for it.
    pub fleet: &'a str,
    /// The edge loop's settings.
    pub flight: &'a FlightConfig,
    /// Telemetry and camera rates.
    pub link: LinkConfig,
    /// Each flight is recorded here ([`crate::recording`]); `None`: not recorded.
    pub recordings: Option<&'a Path>,
}

/// Flies `mission` with plans from the fleet's cloud.
pub async fn fly_over_zenoh<V: Vehicle>(
    session: &Session,
    setup: FlightSetup<'_>,
    vehicle: &mut V,
    mission: &Mission,
) -> Result<FlightReport, EdgeError> {
    let uav = UavKey::new(setup.fleet, &mission.uav)?;
    let mut link = ZenohLink::open(session, &uav, setup.link).await?;
    let planner = ZenohPlanner::new(session.clone(), setup.fleet).await.map_err(|e| EdgeError::Zenoh(e.to_string()))?;
    let report = fly_recorded(setup.recordings, &planner, vehicle, mission, setup.flight, &mut link).await;
    link.close().await;
    Ok(report?)
}

/// Flies `first`, then keeps the UAV available to operators: each `start_mission` command
/// flies a new episode from where the UAV is; `land` and `hover` are obeyed while idle.
/// Runs until the task is dropped; `on_report` sees every finished flight.
pub async fn serve_missions<V: Vehicle>(
    session: &Session,
    setup: FlightSetup<'_>,
    vehicle: &mut V,
    first: Mission,
    on_report: &mut (dyn FnMut(&Mission, FlightReport) + Send),
) -> Result<(), EdgeError> {
    let uav = UavKey::new(setup.fleet, &first.uav)?;
    let mut link = ZenohLink::open(session, &uav, setup.link).await?;
    let planner = ZenohPlanner::new(session.clone(), setup.fleet).await.map_err(|e| EdgeError::Zenoh(e.to_string()))?;
    let mut mission = first;
    loop {
        let report = fly_recorded(setup.recordings, &planner, vehicle, &mission, setup.flight, &mut link).await?;
        let steps = u32::try_from(report.actions.len()).unwrap_or(u32::MAX);
        on_report(&mission, report);
        mission = next_mission(vehicle, &mut link, &mission, steps).await?;
    }
}

/// Waits, idle, for an operator's `start_mission`; acknowledges every command in telemetry,
/// which keeps reporting the last mission and the `steps` it flew.
async fn next_mission<V: Vehicle>(
    vehicle: &mut V,
    link: &mut ZenohLink,
    last: &Mission,
    steps: u32,
) -> Result<Mission, EdgeError> {
    loop {
        let Some(cmd) = link.command() else {
            tokio::time::sleep(Duration::from_millis(20)).await;
            continue;
        };
        let landed = vehicle.pose().z <= 0.0;
        let mut status = if landed { FlightStatus::Landed } else { FlightStatus::Stopped };
        let (accepted, message, next) = match &cmd.command {
            CommandKind::StartMission { instruction } => {
                let next = Mission {
                    uav: last.uav.clone(),
                    episode: format!("{}-{}", last.uav, now_us()),
                    instruction: instruction.clone(),
                    goal: None,
                };
                (true, format!("starting {}", next.episode), Some(next))
            }
            CommandKind::Land => {
                vehicle.land().await.map_err(FlightError::from)?;
                status = FlightStatus::Landed;
                (true, "landed".to_string(), None)
            }
            CommandKind::Hover => {
                vehicle.hover().await.map_err(FlightError::from)?;
                status = FlightStatus::Holding;
                (true, "holding position".to_string(), None)
            }
            CommandKind::ReturnToLaunch => {
                vehicle.return_to_start().await.map_err(FlightError::from)?;
                (true, "returning to launch".to_string(), None)
            }
            CommandKind::Resume => (false, "no mission to resume: start one".to_string(), None),
        };
        tracing::info!(uav = %last.uav, operator = %cmd.operator, accepted, "command {:?}: {message}", cmd.command);
        let ack = CommandAck { command_id: cmd.id.clone(), accepted, message };
        let reason = accepted.then(|| crate::flight::state::ordered(&cmd));
        link.telemetry(Telemetry { ack: Some(ack), step: steps, reason, ..last.telemetry(vehicle, status) });
        if let Some(next) = next {
            return Ok(next);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dreamfly_proto::transport::ZenohSettings;
    use dreamfly_proto::{PROTOCOL_VERSION, Pose};

    fn telemetry(ack: Option<&str>) -> Telemetry {
        Telemetry {
            version: PROTOCOL_VERSION,
            uav: "u".into(),
            time_us: 1,
            seq: 0,
            status: FlightStatus::Flying,
            reason: None,
            pose: Pose::new(0.0, 0.0, 30.0, 0.0),
            mode: "sim".into(),
            episode: Some("ep".into()),
            step: 1,
            instruction: None,
            last_latency_ms: None,
            consecutive_misses: 0,
            collisions: 0,
            ack: ack.map(|id| CommandAck { command_id: id.into(), accepted: true, message: "ok".into() }),
            notices: vec!["said once".into()],
            world: None,
            battery: None,
            goal: None,
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_latest_ack_rides_on_every_telemetry_after_it_and_notices_are_said_once() {
        let session = zenoh::open(ZenohSettings::default().to_config().unwrap()).await.unwrap();
        let uav = UavKey::new("f", "u").unwrap();
        let heard = session.declare_subscriber(uav.key(Topic::Telemetry)).await.unwrap();
        let cfg = LinkConfig { telemetry_hz: 20.0, camera_hz: 0.0, outbox: 64 };
        let mut link = ZenohLink::open(&session, &uav, cfg).await.unwrap();
        // The next message: its ack's command id, and whether it is a step's (with its notice)
        // or a heartbeat (notices cleared).
        let next = async || {
            let sample = tokio::time::timeout(Duration::from_secs(10), heard.recv_async()).await.unwrap().unwrap();
            let t: Telemetry = decode(&sample.payload().to_bytes()).unwrap();
            (t.ack.map(|a| a.command_id), !t.notices.is_empty())
        };
        // Steps' telemetry, with heartbeats between them wherever the scheduler puts them.
        let step = async || loop {
            let (heard_ack, is_step) = next().await;
            if is_step {
                return heard_ack;
            }
        };
        link.telemetry(telemetry(None));
        assert_eq!(step().await, None, "no command yet");
        link.telemetry(telemetry(Some("c1")));
        assert_eq!(step().await.as_deref(), Some("c1"));
        link.telemetry(telemetry(None));
        assert_eq!(step().await.as_deref(), Some("c1"), "the next step's telemetry repeats it");
        let (heartbeat, is_step) = next().await;
        assert!(!is_step, "a step's telemetry nobody sent");
        assert_eq!(heartbeat.as_deref(), Some("c1"), "so does the heartbeat");
        link.telemetry(telemetry(Some("c2")));
        assert_eq!(step().await.as_deref(), Some("c2"), "a newer ack replaces it");
        link.close().await;
    }
}
