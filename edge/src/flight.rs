//! The edge control loop (DESIGN §7), with the hover fallback.
//!
//! Per decision: observe → ask the planner with a deadline → execute â⁰, or end the episode
//! on a termination, or — on a timeout, an error or a reply that does not answer the request
//! — hover at once, publish HOVER_FALLBACK with the reason, and retry with a fresh
//! observation. After `max_misses` misses in a row the configured failsafe runs. Between
//! decisions the loop obeys operator commands from its [`Link`] (hover, resume, land) and
//! acknowledges each in the next telemetry. The loop is written against `Planner`, `Vehicle`
//! and `Link` only, so evaluation and flight share it.

use crate::vehicle::{Vehicle, VehicleError};
use dreamfly_proto::codec::Validate;
use dreamfly_proto::now_us;
use dreamfly_proto::planner::check_reply;
use dreamfly_proto::{
    Action, CameraFrame, CommandAck, CommandKind, FlightStatus, OperatorCommand, PROTOCOL_VERSION, PlanError,
    PlanReply, PlanRequest, Planner, Pose, Telemetry, Termination,
};
use dreamfly_sim::metrics::{EndReason, Trajectory};
use serde::{Deserialize, Serialize};
use std::time::{Duration, Instant};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Failsafe {
    /// Keep hovering and keep asking (until the request budget runs out).
    Hover,
    Land,
    ReturnToStart,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlightConfig {
    /// How long a plan may take before the vehicle hovers, in ms.
    pub deadline_ms: u32,
    /// Consecutive misses before the failsafe.
    pub max_misses: u32,
    pub failsafe: Failsafe,
    /// Executed decisions per episode (OpenFly's MAX_STEP).
    pub max_steps: u32,
    /// Plan requests per episode, retries included: bounds a flight with a dead cloud.
    pub max_requests: u32,
    /// How long the vehicle's own link (MAVLink) may stay lost before the flight gives up;
    /// meanwhile the edge reports LINK_LOST and sends the vehicle nothing.
    #[serde(default = "default_link_grace_s")]
    pub link_grace_s: f64,
}

fn default_link_grace_s() -> f64 {
    30.0
}

impl Default for FlightConfig {
    fn default() -> Self {
        FlightConfig {
            deadline_ms: 500,
            max_misses: 5,
            failsafe: Failsafe::Hover,
            max_steps: 100,
            max_requests: 300,
            link_grace_s: default_link_grace_s(),
        }
    }
}

/// What to fly.
#[derive(Debug, Clone, PartialEq)]
pub struct Mission {
    pub uav: String,
    pub episode: String,
    pub instruction: String,
    /// Where the mission should end, when known (benchmark routes): shown on the console's map.
    pub goal: Option<[f64; 3]>,
}

impl Mission {
    /// Telemetry about this mission's vehicle now: step 0, nothing measured, no ack yet.
    pub fn telemetry<V: Vehicle>(&self, vehicle: &V, status: FlightStatus) -> Telemetry {
        Telemetry {
            version: PROTOCOL_VERSION,
            uav: self.uav.clone(),
            time_us: now_us(),
            seq: 0,
            status,
            reason: None,
            pose: vehicle.pose(),
            mode: vehicle.mode(),
            episode: Some(self.episode.clone()),
            step: 0,
            instruction: Some(self.instruction.clone()),
            last_latency_ms: None,
            consecutive_misses: 0,
            collisions: 0,
            ack: None,
            goal: self.goal,
        }
    }
}

/// What the loop tells the world and hears from it: telemetry out, camera frames out,
/// operator commands in. A closure over `Telemetry` is a link that ignores the rest.
pub trait Link: Send {
    fn telemetry(&mut self, t: Telemetry);
    fn camera(&mut self, _frame: CameraFrame) {}
    /// The next operator command, if one is waiting; never blocks.
    fn command(&mut self) -> Option<OperatorCommand> {
        None
    }
}

impl<F: FnMut(Telemetry) + Send> Link for F {
    fn telemetry(&mut self, t: Telemetry) {
        self(t)
    }
}

/// How often a holding vehicle checks for the operator's next command.
const HOLD_POLL: Duration = Duration::from_millis(20);

/// One hover fallback.
#[derive(Debug, Clone, PartialEq)]
pub struct Fallback {
    pub step: u32,
    pub reason: String,
    /// From sending the request to issuing the hover command.
    pub hover_issued_after: Duration,
}

#[derive(Debug, Clone, PartialEq)]
pub struct FlightReport {
    pub start: Pose,
    /// Pose after each executed decision.
    pub poses: Vec<Pose>,
    /// The action of each executed decision (`actions[i]` led to `poses[i]`).
    pub actions: Vec<Action>,
    pub path_length: f64,
    pub collisions: u32,
    pub end: EndReason,
    pub requests: u32,
    pub fallbacks: Vec<Fallback>,
    /// Round trip of each answered request.
    pub latencies: Vec<Duration>,
    pub last_reply: Option<PlanReply>,
}

impl FlightReport {
    /// The trajectory for OpenFly's metrics, given the goal.
    pub fn trajectory(&self, goal: [f64; 3]) -> Trajectory {
        Trajectory {
            start: self.start.position(),
            goal,
            positions: self.poses.iter().map(|p| p.position()).collect(),
            path_length: self.path_length,
            collisions: self.collisions,
            end: self.end,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum FlightError {
    #[error(transparent)]
    Vehicle(#[from] VehicleError),
    #[error("vehicle link lost for {seconds:.1} s (grace {grace_s} s): {why}")]
    LinkLost { seconds: f64, grace_s: f64, why: String },
}

/// How often a lost vehicle link is retried.
const LINK_RETRY: Duration = Duration::from_millis(250);

/// Asks the planner for one decision within the deadline and checks the reply answers it.
async fn ask<P: Planner>(planner: &P, req: &PlanRequest, deadline: Duration) -> Result<PlanReply, PlanError> {
    let reply = tokio::time::timeout(deadline, planner.plan(req.clone()))
        .await
        .map_err(|_| PlanError::Timeout { after_ms: req.deadline_ms })??;
    check_reply(req, &reply)?;
    reply.validate().map_err(|reason| PlanError::Mismatch(format!("invalid reply: {reason}")))?;
    Ok(reply)
}

/// Flies one episode. `link` receives telemetry after every request and every command, and a
/// camera frame per observation.
pub async fn fly<P: Planner, V: Vehicle>(
    planner: &P,
    vehicle: &mut V,
    mission: &Mission,
    cfg: &FlightConfig,
    link: &mut dyn Link,
) -> Result<FlightReport, FlightError> {
    let deadline = Duration::from_millis(cfg.deadline_ms as u64);
    let start = vehicle.pose();
    let mut report = FlightReport {
        start,
        poses: Vec::new(),
        actions: Vec::new(),
        path_length: 0.0,
        collisions: 0,
        end: EndReason::StepLimit,
        requests: 0,
        fallbacks: Vec::new(),
        latencies: Vec::new(),
        last_reply: None,
    };
    let (mut step, mut misses) = (0u32, 0u32);
    let mut out = Emitter { link, mission, seq: 0, ack: None };
    let mut snapshot = None;
    let mut lost: Option<Instant> = None;
    loop {
        if let Some(cmd) = out.link.command()
            && let Some(end) = obey(cmd, vehicle, &mut out, step, &report).await?
        {
            report.end = end;
            break;
        }
        if step >= cfg.max_steps {
            report.end = EndReason::StepLimit;
            break;
        }
        if report.requests >= cfg.max_requests {
            report.end = EndReason::Failsafe;
            break;
        }
        let image = match vehicle.observe().await {
            Ok(image) => image,
            Err(VehicleError::Link(why)) => {
                out.link_lost(vehicle, step, why, &mut lost, cfg, &report).await?;
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        lost = None;
        out.link.camera(CameraFrame {
            version: PROTOCOL_VERSION,
            uav: mission.uav.clone(),
            time_us: now_us(),
            step,
            pose: vehicle.pose(),
            image: image.clone(),
        });
        let req = PlanRequest {
            version: PROTOCOL_VERSION,
            uav: mission.uav.clone(),
            episode: mission.episode.clone(),
            step,
            instruction: mission.instruction.clone(),
            image,
            pose: vehicle.pose(),
            deadline_ms: cfg.deadline_ms,
            sent_at_us: now_us(),
            memory_snapshot: snapshot.clone(),
        };
        let sent = Instant::now();
        report.requests += 1;
        let (status, reason) = match ask(planner, &req, deadline).await {
            Ok(reply) => {
                misses = 0;
                report.latencies.push(sent.elapsed());
                let before = std::mem::replace(&mut snapshot, reply.memory_snapshot.clone());
                let end = match reply.termination {
                    Termination::LiteStop => Some(EndReason::LiteStop),
                    Termination::ActionStop => Some(EndReason::ActionStop),
                    Termination::StepLimit => Some(EndReason::StepLimit),
                    Termination::None if reply.action == Action::Stop => Some(EndReason::ActionStop),
                    Termination::None => None,
                };
                let action = reply.action;
                report.last_reply = Some(reply);
                if let Some(end) = end {
                    match vehicle.hover().await {
                        Ok(()) => {}
                        // Nothing can reach the vehicle; it holds its last target by itself.
                        Err(VehicleError::Link(why)) => tracing::warn!(uav = %mission.uav, "ended, link lost: {why}"),
                        Err(e) => return Err(e.into()),
                    }
                    report.end = end;
                    out.emit(vehicle, step, FlightStatus::Stopped, None, misses, &report);
                    break;
                }
                let ex = match vehicle.execute(action).await {
                    Ok(ex) => ex,
                    Err(VehicleError::Link(why)) => {
                        // Not known to be executed: plan this step again, from the memory before it.
                        snapshot = before;
                        out.link_lost(vehicle, step, why, &mut lost, cfg, &report).await?;
                        continue;
                    }
                    Err(e) => return Err(e.into()),
                };
                report.collisions += ex.collided as u32;
                report.path_length += ex.travelled;
                report.poses.push(ex.pose);
                report.actions.push(action);
                step += 1;
                (FlightStatus::Flying, None)
            }
            Err(e) => {
                match vehicle.hover().await {
                    Ok(()) => {}
                    Err(VehicleError::Link(why)) => {
                        out.link_lost(vehicle, step, why, &mut lost, cfg, &report).await?;
                        continue;
                    }
                    Err(e) => return Err(e.into()),
                }
                let issued = sent.elapsed();
                misses += 1;
                let reason = format!("{e} (miss {misses} of {})", cfg.max_misses);
                tracing::warn!(uav = %mission.uav, step, ?issued, "hover fallback: {reason}");
                report.fallbacks.push(Fallback { step, reason: reason.clone(), hover_issued_after: issued });
                if misses >= cfg.max_misses && cfg.failsafe != Failsafe::Hover {
                    match cfg.failsafe {
                        Failsafe::Land => vehicle.land().await?,
                        _ => vehicle.return_to_start().await?,
                    }
                    report.end = EndReason::Failsafe;
                    let status =
                        if cfg.failsafe == Failsafe::Land { FlightStatus::Landed } else { FlightStatus::Holding };
                    let why = format!("failsafe {:?} after {misses} misses", cfg.failsafe);
                    out.emit(vehicle, step, status, Some(why), misses, &report);
                    break;
                }
                // An early failure (no cloud reachable, a refusal) must not turn into a
                // request storm: retry no sooner than one deadline after the last request.
                if let Some(rest) = deadline.checked_sub(sent.elapsed()) {
                    tokio::time::sleep(rest).await;
                }
                (FlightStatus::HoverFallback, Some(reason))
            }
        };
        out.emit(vehicle, step, status, reason, misses, &report);
    }
    Ok(report)
}

/// Carries one episode's telemetry out: numbering, and the ack of the last command.
struct Emitter<'a> {
    link: &'a mut dyn Link,
    mission: &'a Mission,
    seq: u64,
    ack: Option<CommandAck>,
}

impl Emitter<'_> {
    fn emit<V: Vehicle>(
        &mut self,
        vehicle: &V,
        step: u32,
        status: FlightStatus,
        reason: Option<String>,
        misses: u32,
        report: &FlightReport,
    ) {
        self.seq += 1;
        self.link.telemetry(Telemetry {
            seq: self.seq,
            reason,
            step,
            last_latency_ms: report.latencies.last().map(|d| d.as_secs_f32() * 1e3),
            consecutive_misses: misses,
            collisions: report.collisions,
            ack: self.ack.take(),
            ..self.mission.telemetry(vehicle, status)
        });
    }

    /// Reports LINK_LOST and waits a little before the caller retries; gives up after the grace.
    async fn link_lost<V: Vehicle>(
        &mut self,
        vehicle: &V,
        step: u32,
        why: String,
        lost: &mut Option<Instant>,
        cfg: &FlightConfig,
        report: &FlightReport,
    ) -> Result<(), FlightError> {
        let seconds = lost.get_or_insert_with(Instant::now).elapsed().as_secs_f64();
        tracing::warn!(uav = %self.mission.uav, step, "vehicle link lost for {seconds:.1} s: {why}");
        self.emit(vehicle, step, FlightStatus::LinkLost, Some(why.clone()), 0, report);
        if seconds > cfg.link_grace_s {
            return Err(FlightError::LinkLost { seconds, grace_s: cfg.link_grace_s, why });
        }
        tokio::time::sleep(LINK_RETRY).await;
        Ok(())
    }

    fn acknowledge(&mut self, cmd: &OperatorCommand, accepted: bool, message: impl Into<String>) {
        let message = message.into();
        tracing::info!(uav = %self.mission.uav, operator = %cmd.operator, accepted, "command {:?}: {message}", cmd.command);
        self.ack = Some(CommandAck { command_id: cmd.id.clone(), accepted, message });
    }
}

/// Carries out an operator command between decisions. Hover holds here until the operator
/// resumes or lands; returns how the episode ends, if it does.
async fn obey<V: Vehicle>(
    cmd: OperatorCommand,
    vehicle: &mut V,
    out: &mut Emitter<'_>,
    step: u32,
    report: &FlightReport,
) -> Result<Option<EndReason>, FlightError> {
    match cmd.command {
        CommandKind::Hover => {
            vehicle.hover().await?;
            out.acknowledge(&cmd, true, "holding position");
            let by = format!("operator {}", cmd.operator);
            out.emit(vehicle, step, FlightStatus::Holding, Some(by.clone()), 0, report);
            loop {
                let Some(next) = out.link.command() else {
                    tokio::time::sleep(HOLD_POLL).await;
                    continue;
                };
                match next.command {
                    CommandKind::Resume => {
                        out.acknowledge(&next, true, "resuming the mission");
                        return Ok(None);
                    }
                    CommandKind::Land => return land(next, vehicle, out, step, report).await.map(Some),
                    CommandKind::Hover => out.acknowledge(&next, true, "already holding"),
                    CommandKind::StartMission { .. } => {
                        out.acknowledge(&next, false, "a mission is in progress: land first")
                    }
                }
                out.emit(vehicle, step, FlightStatus::Holding, Some(by.clone()), 0, report);
            }
        }
        CommandKind::Land => land(cmd, vehicle, out, step, report).await.map(Some),
        CommandKind::Resume => {
            out.acknowledge(&cmd, false, "not holding: nothing to resume");
            Ok(None)
        }
        CommandKind::StartMission { .. } => {
            out.acknowledge(&cmd, false, "a mission is in progress: land first");
            Ok(None)
        }
    }
}

async fn land<V: Vehicle>(
    cmd: OperatorCommand,
    vehicle: &mut V,
    out: &mut Emitter<'_>,
    step: u32,
    report: &FlightReport,
) -> Result<EndReason, FlightError> {
    vehicle.land().await?;
    out.acknowledge(&cmd, true, "landed");
    out.emit(vehicle, step, FlightStatus::Landed, Some(format!("operator {}", cmd.operator)), 0, report);
    Ok(EndReason::Operator)
}
