//! The edge control loop (DESIGN §7), with the hover fallback.
//!
//! Per decision: observe → ask the planner with a deadline → execute â⁰, or end the episode
//! on a termination, or — on a timeout, an error or a reply that does not answer the request
//! — hover at once, publish HOVER_FALLBACK with the reason, and retry with a fresh
//! observation. After `max_misses` misses in a row the configured failsafe runs. The loop is
//! written against `Planner` and `Vehicle` only, so evaluation and flight share it.

use crate::vehicle::{Vehicle, VehicleError};
use dreamfly_proto::codec::Validate;
use dreamfly_proto::now_us;
use dreamfly_proto::planner::check_reply;
use dreamfly_proto::{
    Action, FlightStatus, PROTOCOL_VERSION, PlanError, PlanReply, PlanRequest, Planner, Pose, Telemetry, Termination,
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
}

impl Default for FlightConfig {
    fn default() -> Self {
        FlightConfig { deadline_ms: 500, max_misses: 5, failsafe: Failsafe::Hover, max_steps: 100, max_requests: 300 }
    }
}

/// What to fly.
#[derive(Debug, Clone, PartialEq)]
pub struct Mission {
    pub uav: String,
    pub episode: String,
    pub instruction: String,
}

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
}

/// Asks the planner for one decision within the deadline and checks the reply answers it.
async fn ask<P: Planner>(planner: &P, req: &PlanRequest, deadline: Duration) -> Result<PlanReply, PlanError> {
    let reply = tokio::time::timeout(deadline, planner.plan(req.clone()))
        .await
        .map_err(|_| PlanError::Timeout { after_ms: req.deadline_ms })??;
    check_reply(req, &reply)?;
    reply.validate().map_err(|reason| PlanError::Mismatch(format!("invalid reply: {reason}")))?;
    Ok(reply)
}

/// Flies one episode. `telemetry` receives a message after every request.
pub async fn fly<P: Planner, V: Vehicle>(
    planner: &P,
    vehicle: &mut V,
    mission: &Mission,
    cfg: &FlightConfig,
    telemetry: &mut (dyn FnMut(Telemetry) + Send),
) -> Result<FlightReport, FlightError> {
    let deadline = Duration::from_millis(cfg.deadline_ms as u64);
    let start = vehicle.pose();
    let mut report = FlightReport {
        start,
        poses: Vec::new(),
        path_length: 0.0,
        collisions: 0,
        end: EndReason::StepLimit,
        requests: 0,
        fallbacks: Vec::new(),
        latencies: Vec::new(),
        last_reply: None,
    };
    let (mut step, mut misses, mut seq) = (0u32, 0u32, 0u64);
    let mut snapshot = None;
    loop {
        if step >= cfg.max_steps {
            report.end = EndReason::StepLimit;
            break;
        }
        if report.requests >= cfg.max_requests {
            report.end = EndReason::Failsafe;
            break;
        }
        let image = vehicle.observe().await?;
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
                snapshot = reply.memory_snapshot.clone();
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
                    vehicle.hover().await?;
                    report.end = end;
                    emit(telemetry, vehicle, mission, &mut seq, step, FlightStatus::Stopped, None, misses, &report);
                    break;
                }
                let ex = vehicle.execute(action).await?;
                report.collisions += ex.collided as u32;
                report.path_length += ex.travelled;
                report.poses.push(ex.pose);
                step += 1;
                (FlightStatus::Flying, None)
            }
            Err(e) => {
                vehicle.hover().await?;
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
                    emit(
                        telemetry,
                        vehicle,
                        mission,
                        &mut seq,
                        step,
                        status,
                        Some(format!("failsafe {:?} after {misses} misses", cfg.failsafe)),
                        misses,
                        &report,
                    );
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
        emit(telemetry, vehicle, mission, &mut seq, step, status, reason, misses, &report);
    }
    Ok(report)
}

#[allow(clippy::too_many_arguments)]
fn emit<V: Vehicle>(
    telemetry: &mut (dyn FnMut(Telemetry) + Send),
    vehicle: &V,
    mission: &Mission,
    seq: &mut u64,
    step: u32,
    status: FlightStatus,
    reason: Option<String>,
    misses: u32,
    report: &FlightReport,
) {
    *seq += 1;
    telemetry(Telemetry {
        version: PROTOCOL_VERSION,
        uav: mission.uav.clone(),
        time_us: now_us(),
        seq: *seq,
        status,
        reason,
        pose: vehicle.pose(),
        mode: vehicle.mode(),
        episode: Some(mission.episode.clone()),
        step,
        instruction: Some(mission.instruction.clone()),
        last_latency_ms: report.latencies.last().map(|d| d.as_secs_f32() * 1e3),
        consecutive_misses: misses,
        collisions: report.collisions,
        ack: None,
    });
}
