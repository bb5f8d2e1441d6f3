//! The edge control loop (DESIGN §7), with the hover fallback.
//!
//! Per decision: observe → ask the planner with a deadline → execute â⁰, or end the episode
//! on a termination, or — on a timeout, an error or a reply that does not answer the request
//! — hover at once, publish HOVER_FALLBACK with the reason, and retry with a fresh
//! observation. After `max_misses` misses in a row the configured failsafe runs. Between
//! decisions the loop obeys operator commands from its [`Link`] (hover, resume, land) and
//! acknowledges each in the next telemetry.
//!
//! What to do when is decided by the pure state machine in [`state`]; [`fly`] only carries
//! its effects out (vehicle calls, plan requests, waits) and turns their results into events,
//! so every status the protocol names is published from one place. The loop is written
//! against `Planner`, `Vehicle` and `Link` only, so evaluation and flight share it.

pub mod state;

use crate::envelope::{self, EnvelopeConfig};
use crate::vehicle::{Vehicle, VehicleError};
use dreamfly_proto::codec::Validate;
use dreamfly_proto::now_us;
use dreamfly_proto::planner::check_reply;
use dreamfly_proto::{
    Action, CameraFrame, CommandAck, FlightStatus, ImagePayload, OperatorCommand, PROTOCOL_VERSION, PlanError,
    PlanReply, PlanRequest, Planner, Pose, Telemetry,
};
use dreamfly_sim::metrics::{EndReason, Trajectory};
use serde::{Deserialize, Serialize};
use state::{Decision, Effect, Event, FlightState, Machine, Outcome, Output};
use std::time::{Duration, Instant};

/// What the loop does after `max_misses` plan misses in a row.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Failsafe {
    /// Keep hovering and keep asking (until the request budget runs out).
    Hover,
    /// Land where it is; the flight ends LANDED.
    Land,
    /// Hand the vehicle to its return mode (back to where the episode started); ends STOPPED.
    ReturnToStart,
}

/// How one flight is flown: the deadline, the miss budget and failsafe, the episode's limits.
/// Read from `[flight]` in the edge config; unknown keys are refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlightConfig {
    /// How long a plan may take before the vehicle hovers, in ms.
    pub deadline_ms: u32,
    /// Consecutive misses before the failsafe.
    pub max_misses: u32,
    /// What happens after `max_misses` misses in a row.
    pub failsafe: Failsafe,
    /// Executed decisions per episode (OpenFly's MAX_STEP).
    pub max_steps: u32,
    /// Plan requests per episode, retries included: bounds a flight with a dead cloud.
    pub max_requests: u32,
    /// How long the vehicle's own link (MAVLink) may stay lost before the flight gives up;
    /// meanwhile the edge reports LINK_LOST and sends the vehicle nothing.
    #[serde(default = "default_link_grace_s")]
    pub link_grace_s: f64,
    /// The check every move passes before it is flown ([`crate::envelope`]). Always on in a
    /// config file (`[flight.envelope]` tunes it); `None` only where evaluation measures what
    /// flying without it would hit.
    #[serde(default = "default_envelope")]
    pub envelope: Option<EnvelopeConfig>,
}

fn default_envelope() -> Option<EnvelopeConfig> {
    Some(EnvelopeConfig::default())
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
            envelope: default_envelope(),
        }
    }
}

/// What to fly.
#[derive(Debug, Clone, PartialEq)]
pub struct Mission {
    /// The UAV's name, as in its Zenoh keys.
    pub uav: String,
    /// The episode id every request and telemetry of this flight carries.
    pub episode: String,
    /// The natural-language instruction the planner follows.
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
            notices: Vec::new(),
            world: vehicle.world(),
            battery: vehicle.battery(),
        }
    }
}

/// What the loop tells the world and hears from it: telemetry out, camera frames out,
/// operator commands in. A closure over `Telemetry` is a link that ignores the rest.
pub trait Link: Send {
    /// Sends one telemetry message; must not block (the loop may be about to hover).
    fn telemetry(&mut self, t: Telemetry);
    /// Sends one camera frame (the observation just taken); a link may thin them out.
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

/// One move the envelope refused.
#[derive(Debug, Clone, PartialEq)]
pub struct Vetoed {
    /// The step it was planned for.
    pub step: u32,
    /// The move.
    pub action: Action,
    /// Why ([`crate::envelope::Veto`]'s words).
    pub reason: String,
}

/// One hover fallback.
#[derive(Debug, Clone, PartialEq)]
pub struct Fallback {
    /// The step that had no plan.
    pub step: u32,
    /// The miss, as published in HOVER_FALLBACK's reason.
    pub reason: String,
    /// From sending the request to issuing the hover command.
    pub hover_issued_after: Duration,
}

/// What one flight did: its path, how it ended and how the planner kept up. Enough for
/// OpenFly's metrics ([`FlightReport::trajectory`]) and the latency benchmarks.
#[derive(Debug, Clone, PartialEq)]
pub struct FlightReport {
    /// The pose the flight started from.
    pub start: Pose,
    /// Pose after each executed decision.
    pub poses: Vec<Pose>,
    /// The action of each executed decision (`actions[i]` led to `poses[i]`).
    pub actions: Vec<Action>,
    /// Metres actually travelled.
    pub path_length: f64,
    /// Moves blocked by an obstacle.
    pub collisions: u32,
    /// Moves the envelope refused (not flown), in order.
    pub vetoes: Vec<Vetoed>,
    /// How the episode ended.
    pub end: EndReason,
    /// Plan requests sent, retries included.
    pub requests: u32,
    /// Every hover fallback, in order.
    pub fallbacks: Vec<Fallback>,
    /// Round trip of each answered request.
    pub latencies: Vec<Duration>,
    /// The last reply that answered its request.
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

/// Why a flight could not be flown to its end (the telemetry said so first).
#[derive(Debug, thiserror::Error)]
pub enum FlightError {
    /// The vehicle refused or failed where the loop cannot fly on.
    #[error(transparent)]
    Vehicle(#[from] VehicleError),
    /// The vehicle's link stayed lost past the grace.
    #[error("vehicle link lost for {seconds:.1} s (grace {grace_s} s): {why}")]
    LinkLost {
        /// How long it had been lost.
        seconds: f64,
        /// The configured grace, seconds.
        grace_s: f64,
        /// The vehicle's link error.
        why: String,
    },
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

/// Flies one episode: IDLE, TAKING_OFF (the vehicle's [`Vehicle::take_off`]), then decisions
/// until the episode ends, each state published. `link` receives telemetry on every change of
/// state, after every request and every command, and a camera frame per observation. An
/// `Err` comes after the telemetry that says what went wrong.
pub async fn fly<P: Planner, V: Vehicle>(
    planner: &P,
    vehicle: &mut V,
    mission: &Mission,
    cfg: &FlightConfig,
    link: &mut dyn Link,
) -> Result<FlightReport, FlightError> {
    let deadline = Duration::from_millis(cfg.deadline_ms as u64);
    let clock = Instant::now();
    let mut report = FlightReport {
        start: vehicle.pose(),
        poses: Vec::new(),
        actions: Vec::new(),
        path_length: 0.0,
        collisions: 0,
        vetoes: Vec::new(),
        end: EndReason::StepLimit,
        requests: 0,
        fallbacks: Vec::new(),
        latencies: Vec::new(),
        last_reply: None,
    };
    let mut out = Emitter { link, mission, seq: 0, ack: None };
    // What the loop holds between effects: the observation to send, the memory the cloud
    // keeps for this flight, and when the last request went out.
    let mut image: Option<ImagePayload> = None;
    let mut snapshot = None;
    let mut proposed = None;
    // Moves the envelope refused at this step, named in its next request.
    let mut vetoed: Vec<Action> = Vec::new();
    let mut sent = clock;
    let mut hover_issued = Duration::ZERO;
    let mut machine = Machine::new();
    let mut event = Event::Start;
    loop {
        let outputs;
        (machine, outputs) = machine.on(event, clock.elapsed(), cfg);
        for o in outputs {
            out.carry(o, vehicle, &mut report, hover_issued);
        }
        event = match &machine.effect {
            Effect::Start => Event::Start,
            Effect::TakeOff => Event::Vehicle(vehicle.take_off().await),
            Effect::PollCommand => Event::Command(out.link.command()),
            Effect::Observe => match vehicle.observe().await {
                Ok(frame) => {
                    out.link.camera(CameraFrame {
                        version: PROTOCOL_VERSION,
                        uav: mission.uav.clone(),
                        time_us: now_us(),
                        step: machine.step,
                        pose: vehicle.pose(),
                        image: frame.clone(),
                    });
                    image = Some(frame);
                    Event::Vehicle(Ok(()))
                }
                Err(e) => Event::Vehicle(Err(e)),
            },
            Effect::Plan => {
                let Some(image) = image.take() else {
                    // The machine plans only after an observation; without one this is a miss
                    // (hover, then a fresh observation), never a request without an image.
                    event = Event::Planned(Err(PlanError::Transport("no observation to plan from".into())));
                    continue;
                };
                let req = PlanRequest {
                    version: PROTOCOL_VERSION,
                    uav: mission.uav.clone(),
                    episode: mission.episode.clone(),
                    step: machine.step,
                    instruction: mission.instruction.clone(),
                    image,
                    pose: vehicle.pose(),
                    deadline_ms: cfg.deadline_ms,
                    sent_at_us: now_us(),
                    memory_snapshot: snapshot.clone(),
                    vetoed: vetoed.clone(),
                };
                sent = Instant::now();
                report.requests += 1;
                match ask(planner, &req, deadline).await {
                    Ok(reply) => {
                        report.latencies.push(sent.elapsed());
                        // The cloud's memory after this step counts once the step is flown.
                        proposed = reply.memory_snapshot.clone();
                        let decision = Decision::of(&reply);
                        report.last_reply = Some(reply);
                        Event::Planned(Ok(decision))
                    }
                    Err(e) => Event::Planned(Err(e)),
                }
            }
            Effect::Execute(action) => {
                let action = *action;
                let checked = cfg.envelope.as_ref().map_or(Ok(()), |env| envelope::check(env, vehicle, action));
                if let Err(veto) = checked {
                    if !vetoed.contains(&action) {
                        vetoed.push(action);
                    }
                    event = Event::Vetoed(veto.to_string());
                    continue;
                }
                match vehicle.execute(action).await {
                    Ok(ex) => {
                        report.collisions += ex.collided as u32;
                        report.path_length += ex.travelled;
                        report.poses.push(ex.pose);
                        report.actions.push(action);
                        snapshot = proposed.take();
                        vetoed.clear();
                        Event::Vehicle(Ok(()))
                    }
                    // Not known to be executed: the step is planned again from the memory before it.
                    Err(e) => Event::Vehicle(Err(e)),
                }
            }
            Effect::Hover(_) => {
                let done = vehicle.hover().await;
                hover_issued = sent.elapsed();
                Event::Vehicle(done)
            }
            Effect::Land(_) => Event::Vehicle(vehicle.land().await),
            Effect::ReturnToStart(_) => Event::Vehicle(vehicle.return_to_start().await),
            Effect::Pace => {
                if let Some(rest) = deadline.checked_sub(sent.elapsed()) {
                    tokio::time::sleep(rest).await;
                }
                Event::Waited
            }
            Effect::Wait(d) => {
                tokio::time::sleep(*d).await;
                Event::Waited
            }
            Effect::Finish => break,
        };
    }
    match machine.state {
        FlightState::Ended { outcome: Outcome::Finished(end), .. } => {
            report.end = end;
            Ok(report)
        }
        FlightState::Ended { outcome: Outcome::Vehicle(e), .. } => Err(e.into()),
        FlightState::Ended { outcome: Outcome::LinkLost { seconds, grace_s, why }, .. } => {
            Err(FlightError::LinkLost { seconds, grace_s, why })
        }
        // `Finish` is the effect of an ended machine only.
        _ => Ok(report),
    }
}

/// Carries one episode's telemetry out: numbering, and the ack of the last command.
struct Emitter<'a> {
    link: &'a mut dyn Link,
    mission: &'a Mission,
    seq: u64,
    ack: Option<CommandAck>,
}

impl Emitter<'_> {
    /// Does what the machine's output says: telemetry, an ack for the next telemetry, or
    /// recording a fallback (with when its hover was issued).
    fn carry<V: Vehicle>(&mut self, o: Output, vehicle: &V, report: &mut FlightReport, hover_issued: Duration) {
        match o {
            Output::Publish { status, reason, step, misses } => {
                match status {
                    FlightStatus::LinkLost => {
                        tracing::warn!(uav = %self.mission.uav, step, "vehicle link lost: {}", reason.as_deref().unwrap_or(""))
                    }
                    // Every flight passes through these: not worth a line each (evaluation flies thousands).
                    FlightStatus::HoverFallback
                    | FlightStatus::Flying
                    | FlightStatus::Idle
                    | FlightStatus::TakingOff => {
                        tracing::debug!(uav = %self.mission.uav, step, ?status)
                    }
                    _ => {
                        tracing::info!(uav = %self.mission.uav, step, ?status, reason = reason.as_deref().unwrap_or(""))
                    }
                }
                self.emit(vehicle, step, status, reason, misses, report);
            }
            Output::Ack { command, accepted, message } => {
                tracing::info!(uav = %self.mission.uav, operator = %command.operator, accepted, "command {:?}: {message}", command.command);
                self.ack = Some(CommandAck { command_id: command.id, accepted, message });
            }
            Output::Veto { action, reason, step } => {
                // Published in telemetry (the console shows it); evaluation vetoes thousands.
                tracing::debug!(uav = %self.mission.uav, step, "{reason}");
                report.vetoes.push(Vetoed { step, action, reason });
            }
            Output::Fallback { reason, step } => {
                tracing::warn!(uav = %self.mission.uav, step, issued = ?hover_issued, "hover fallback: {reason}");
                report.fallbacks.push(Fallback { step, reason, hover_issued_after: hover_issued });
            }
        }
    }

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
            notices: vehicle.notices(),
            ..self.mission.telemetry(vehicle, status)
        });
    }
}
