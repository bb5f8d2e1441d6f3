//! The flight as a state machine (DESIGN §7): which phase a flight is in and what it does next.
//!
//! [`Machine::on`] is the whole decision logic of the edge loop as one pure function: the
//! machine, an [`Event`] (what the last piece of I/O brought) and the clock go in; the next
//! machine and the [`Output`]s to send now (telemetry, command acks, the record of a hover
//! fallback) come out, and the new machine's [`Machine::effect`] names the one piece of I/O
//! the loop does next, whose result is the next event. It touches no vehicle, planner, link or
//! timer, so when to hover, when the failsafe runs, which status is published and how a flight
//! ends are all tested here, exhaustively; [`super::fly`] only carries the effects out.
//!
//! The phases are the protocol's statuses:
//!
//! ```text
//! Idle → TakingOff → Flying ⇄ HoverFallback      (a plan missed its deadline: hover, retry)
//!                      ↺                         (the envelope vetoed the move: hover, replan)
//!                      ⇅  ⇅
//!                Holding  LinkLost               (operator hover / the vehicle went silent)
//!                      ↓
//!                   Landing → Landed             (operator land, or the land failsafe)
//!                   Stopped                      (the episode's Stop, a limit, return failsafe)
//! ```
//!
//! Every change of phase is published in the transition that makes it, and a flight ends in
//! exactly one [`FlightState::Ended`] whose status (STOPPED, LANDED, or LINK_LOST when the
//! vehicle is out of reach) is the last telemetry of the flight. An ended machine ignores
//! every event: nothing flies after it without a new mission, which is a new machine.

use super::{Failsafe, FlightConfig};
use crate::vehicle::VehicleError;
use dreamfly_proto::{Action, CommandKind, FlightStatus, OperatorCommand, PlanError, PlanReply, Termination};
use dreamfly_sim::metrics::EndReason;
use std::time::Duration;

/// How often a holding vehicle checks for the operator's next command.
pub const HOLD_POLL: Duration = Duration::from_millis(20);

/// How long the loop waits before trying a lost vehicle link again.
pub const LINK_RETRY: Duration = Duration::from_millis(250);

/// The phase of one flight. Each phase is one [`FlightStatus`] ([`FlightState::status`]); the
/// data a phase carries is what its later transitions need to decide.
#[derive(Debug, Clone, PartialEq)]
pub enum FlightState {
    /// A mission is loaded and nothing has been flown yet.
    Idle,
    /// The vehicle is getting airborne (arming, climbing), or confirming that it already is.
    TakingOff,
    /// Deciding and executing: the normal loop.
    Flying,
    /// The last plan missed (late, failed, not answering); the vehicle hovers and the loop retries.
    HoverFallback,
    /// Hovering on an operator's command until they resume or land.
    Holding {
        /// Who ordered the hold ("hold ordered by alice"): the reason every HOLDING telemetry carries.
        by: String,
    },
    /// The vehicle's own link is silent; nothing is sent to it until it answers again.
    LinkLost {
        /// When the outage began, on the flight's clock: the grace is counted from here.
        since: Duration,
    },
    /// Landing (operator land or the land failsafe); ends LANDED.
    Landing,
    /// The flight is over; published once, and the machine does nothing more.
    Ended {
        /// What the last telemetry of the flight says: STOPPED, LANDED or LINK_LOST.
        status: FlightStatus,
        /// How the flight ended, for the report or the error the loop returns.
        outcome: Outcome,
    },
}

impl FlightState {
    /// The protocol status this phase is published as.
    pub fn status(&self) -> FlightStatus {
        match self {
            FlightState::Idle => FlightStatus::Idle,
            FlightState::TakingOff => FlightStatus::TakingOff,
            FlightState::Flying => FlightStatus::Flying,
            FlightState::HoverFallback => FlightStatus::HoverFallback,
            FlightState::Holding { .. } => FlightStatus::Holding,
            FlightState::LinkLost { .. } => FlightStatus::LinkLost,
            FlightState::Landing => FlightStatus::Landing,
            FlightState::Ended { status, .. } => *status,
        }
    }

    /// True once the flight is over.
    pub fn is_ended(&self) -> bool {
        matches!(self, FlightState::Ended { .. })
    }
}

/// How a flight ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    /// The episode ended, for this reason (OpenFly's end reasons: the metrics use them).
    Finished(EndReason),
    /// The vehicle refused or failed in a way the loop cannot fly through.
    Vehicle(VehicleError),
    /// The vehicle's link stayed lost for longer than the configured grace.
    LinkLost {
        /// How long the link had been lost when the loop gave up.
        seconds: f64,
        /// The configured grace ([`FlightConfig::link_grace_s`]).
        grace_s: f64,
        /// The vehicle's last word on why (its link error).
        why: String,
    },
}

/// What a plan reply asks of the vehicle: one move, or the end of the episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decision {
    /// Execute this action (â⁰ of the chunk).
    Move(Action),
    /// The episode ends here (LiteStop, the action model's Stop, or the cloud's step limit).
    End(EndReason),
}

impl Decision {
    /// Reads a (checked) reply: its termination, or a Stop action, ends the episode.
    pub fn of(reply: &PlanReply) -> Decision {
        match reply.termination {
            Termination::LiteStop => Decision::End(EndReason::LiteStop),
            Termination::ActionStop => Decision::End(EndReason::ActionStop),
            Termination::StepLimit => Decision::End(EndReason::StepLimit),
            Termination::None if reply.action == Action::Stop => Decision::End(EndReason::ActionStop),
            Termination::None => Decision::Move(reply.action),
        }
    }
}

/// What the last piece of I/O brought: the answer to the machine's outstanding [`Effect`].
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// The loop starts the mission (answers [`Effect::Start`]).
    Start,
    /// The vehicle did what the effect asked (take off, observe, execute, hover, land, return),
    /// or failed to.
    Vehicle(Result<(), VehicleError>),
    /// The link was polled (answers [`Effect::PollCommand`]): the operator's next command, if any.
    Command(Option<OperatorCommand>),
    /// The planner answered within the deadline with a reply to this request, or did not.
    Planned(Result<Decision, PlanError>),
    /// A wait ([`Effect::Pace`], [`Effect::Wait`]) is over.
    Waited,
    /// The flight envelope refused the move (answers [`Effect::Execute`]): it was not flown.
    Vetoed(String),
}

/// The one piece of I/O the loop does next. Its result is the next [`Event`]; some carry
/// what the machine must remember until that result arrives (why it hovers, who ordered a land).
#[derive(Debug, Clone, PartialEq)]
pub enum Effect {
    /// Wait for the loop to start the mission ([`Event::Start`]).
    Start,
    /// Get the vehicle airborne ([`crate::vehicle::Vehicle::take_off`]).
    TakeOff,
    /// Take the operator's next command from the link, without waiting.
    PollCommand,
    /// Take an observation (and send it as a camera frame).
    Observe,
    /// Ask the planner for this step, with the deadline.
    Plan,
    /// Fly this action.
    Execute(Action),
    /// Hover now.
    Hover(HoverFor),
    /// Land.
    Land(LandFor),
    /// Go back to the start: the return failsafe, or an operator's return to launch.
    ReturnToStart(ReturnFor),
    /// Wait until one deadline after the last request was sent, so that an early failure (no
    /// cloud reachable, a refusal) does not turn into a request storm.
    Pace,
    /// Wait this long ([`HOLD_POLL`], [`LINK_RETRY`]).
    Wait(Duration),
    /// Nothing more: the flight is over ([`FlightState::Ended`] says how).
    Finish,
}

/// Why the vehicle is asked to hover.
#[derive(Debug, Clone, PartialEq)]
pub enum HoverFor {
    /// An operator's hover command (acknowledged once the vehicle holds).
    Operator(OperatorCommand),
    /// The plan for this step missed, with this error.
    Miss {
        /// The plan error's text.
        error: String,
    },
    /// The episode ends here: hold where it stopped.
    End(EndReason),
    /// The envelope refused the planned move; the step is planned again.
    Veto {
        /// The envelope's reason.
        reason: String,
    },
}

/// Why the vehicle is asked to go back to its start.
#[derive(Debug, Clone, PartialEq)]
pub enum ReturnFor {
    /// An operator's return to launch (acknowledged once the vehicle is on its way).
    Operator(OperatorCommand),
    /// The return failsafe, with its reason.
    Failsafe {
        /// "failsafe ReturnToStart after N misses".
        why: String,
    },
}

/// Who ordered what, as the reason of the status it leads to ("hold ordered by alice").
pub fn ordered(command: &OperatorCommand) -> String {
    format!("{} ordered by {}", command.command.name(), command.operator)
}

/// Why the vehicle is asked to land.
#[derive(Debug, Clone, PartialEq)]
pub enum LandFor {
    /// An operator's land command (acknowledged once the vehicle has landed).
    Operator(OperatorCommand),
    /// The land failsafe, with its reason.
    Failsafe {
        /// "failsafe Land after N misses".
        why: String,
    },
}

/// What a transition sends out right away, in order, before the next effect.
#[derive(Debug, Clone, PartialEq)]
pub enum Output {
    /// Telemetry with this status (the loop adds the pose, the mission and the pending ack).
    Publish {
        /// The status published.
        status: FlightStatus,
        /// Why the status is what it is (a fallback's cause, who holds, how the flight ended).
        reason: Option<String>,
        /// The step the flight is at (decisions executed so far).
        step: u32,
        /// Plan misses in a row.
        misses: u32,
    },
    /// The answer to an operator command; it rides on the next telemetry.
    Ack {
        /// The command answered.
        command: OperatorCommand,
        /// Whether it is carried out.
        accepted: bool,
        /// What the edge does about it, for the operator.
        message: String,
    },
    /// The envelope refused a move (the loop records it).
    Veto {
        /// The move not flown.
        action: Action,
        /// Why, as published.
        reason: String,
        /// The step it was planned for.
        step: u32,
    },
    /// A hover fallback happened (the loop records it with the time the hover was issued).
    Fallback {
        /// The miss and its count ("no plan within 500 ms (miss 2 of 5)").
        reason: String,
        /// The step that had no plan.
        step: u32,
    },
}

/// A flight's state: its phase, its outstanding effect and its counters. Built by
/// [`Machine::new`] and changed only by [`Machine::on`]; the fields are public to read.
#[derive(Debug, Clone, PartialEq)]
pub struct Machine {
    /// The phase, as published.
    pub state: FlightState,
    /// The I/O the loop does next; the next event answers it.
    pub effect: Effect,
    /// Decisions executed so far.
    pub step: u32,
    /// Plan requests sent so far, retries included.
    pub requests: u32,
    /// Plan misses in a row.
    pub misses: u32,
}

impl Default for Machine {
    fn default() -> Self {
        Machine::new()
    }
}

impl Machine {
    /// A flight with a mission loaded and nothing flown: IDLE, waiting for [`Event::Start`].
    pub fn new() -> Machine {
        Machine { state: FlightState::Idle, effect: Effect::Start, step: 0, requests: 0, misses: 0 }
    }

    /// How the flight ended, once it has.
    pub fn outcome(&self) -> Option<&Outcome> {
        match &self.state {
            FlightState::Ended { outcome, .. } => Some(outcome),
            _ => None,
        }
    }

    /// The transition function: this machine, the event answering its effect and the time
    /// `at` (on the flight's clock, only compared with itself) → the next machine and what to
    /// send now. An event that does not answer the outstanding effect changes nothing.
    pub fn on(self, event: Event, at: Duration, cfg: &FlightConfig) -> (Machine, Vec<Output>) {
        let mut t = Transition { m: self, out: Vec::new() };
        let effect = t.m.effect.clone();
        match (effect, event) {
            (Effect::Start, Event::Start) => {
                t.publish(None);
                t.enter(FlightState::TakingOff, None);
                t.then(Effect::TakeOff);
            }
            (Effect::TakeOff, Event::Vehicle(Ok(()))) => {
                t.enter(FlightState::Flying, None);
                t.then(Effect::PollCommand);
            }
            (Effect::PollCommand, Event::Command(command)) => t.command(command, cfg),
            (Effect::Observe, Event::Vehicle(Ok(()))) => {
                if matches!(t.m.state, FlightState::LinkLost { .. }) {
                    t.enter(FlightState::Flying, None);
                }
                t.m.requests += 1;
                t.then(Effect::Plan);
            }
            (Effect::Plan, Event::Planned(Ok(Decision::Move(action)))) => {
                t.m.misses = 0;
                t.then(Effect::Execute(action));
            }
            (Effect::Plan, Event::Planned(Ok(Decision::End(end)))) => {
                t.m.misses = 0;
                t.then(Effect::Hover(HoverFor::End(end)));
            }
            (Effect::Plan, Event::Planned(Err(e))) => t.then(Effect::Hover(HoverFor::Miss { error: e.to_string() })),
            (Effect::Execute(_), Event::Vehicle(Ok(()))) => {
                t.m.step += 1;
                t.enter(FlightState::Flying, None);
                t.then(Effect::PollCommand);
            }
            (Effect::Execute(action), Event::Vetoed(reason)) => {
                t.out.push(Output::Veto { action, reason: reason.clone(), step: t.m.step });
                t.then(Effect::Hover(HoverFor::Veto { reason }));
            }
            (Effect::Hover(why), Event::Vehicle(Ok(()))) => t.hovered(why, cfg),
            // Nothing can reach the vehicle; it holds its last target by itself.
            (Effect::Hover(HoverFor::End(end)), Event::Vehicle(Err(VehicleError::Link(why)))) => t.end(
                FlightStatus::Stopped,
                Some(format!("ended; the vehicle's link is lost: {why}")),
                Outcome::Finished(end),
            ),
            (Effect::Land(LandFor::Operator(command)), Event::Vehicle(Ok(()))) => {
                let by = ordered(&command);
                t.ack(command, true, "landed");
                t.end(FlightStatus::Landed, Some(by), Outcome::Finished(EndReason::Operator));
            }
            (Effect::Land(LandFor::Failsafe { why }), Event::Vehicle(Ok(()))) => {
                t.end(FlightStatus::Landed, Some(why), Outcome::Finished(EndReason::Failsafe))
            }
            (Effect::ReturnToStart(ReturnFor::Failsafe { why }), Event::Vehicle(Ok(()))) => {
                t.end(FlightStatus::Stopped, Some(why), Outcome::Finished(EndReason::Failsafe))
            }
            (Effect::ReturnToStart(ReturnFor::Operator(command)), Event::Vehicle(Ok(()))) => {
                let by = ordered(&command);
                t.ack(command, true, "returning to launch");
                t.end(FlightStatus::Stopped, Some(by), Outcome::Finished(EndReason::Operator));
            }
            // A lost link while observing, executing or hovering after a miss is waited out:
            // the step is planned again from a fresh observation once the vehicle answers.
            (
                Effect::Observe | Effect::Execute(_) | Effect::Hover(HoverFor::Miss { .. }),
                Event::Vehicle(Err(VehicleError::Link(why))),
            ) => t.link_lost(why, at, cfg),
            // Anything else the vehicle refuses ends the flight (an operator's hover or land that
            // does not reach the vehicle included: there is no safe way to fly on).
            (
                Effect::TakeOff
                | Effect::Observe
                | Effect::Execute(_)
                | Effect::Hover(_)
                | Effect::Land(_)
                | Effect::ReturnToStart(_),
                Event::Vehicle(Err(e)),
            ) => t.fail(e),
            (Effect::Pace | Effect::Wait(_), Event::Waited) => t.then(Effect::PollCommand),
            // Not an answer to the outstanding effect (and everything once the flight is over).
            _ => {}
        }
        (t.m, t.out)
    }
}

/// One transition under construction: the machine as it becomes, and what it sends.
struct Transition {
    m: Machine,
    out: Vec<Output>,
}

impl Transition {
    /// Publishes the current state.
    fn publish(&mut self, reason: Option<String>) {
        let m = &self.m;
        self.out.push(Output::Publish { status: m.state.status(), reason, step: m.step, misses: m.misses });
    }

    /// Moves to `state` and publishes it.
    fn enter(&mut self, state: FlightState, reason: Option<String>) {
        self.m.state = state;
        self.publish(reason);
    }

    fn then(&mut self, effect: Effect) {
        self.m.effect = effect;
    }

    fn ack(&mut self, command: OperatorCommand, accepted: bool, message: &str) {
        self.out.push(Output::Ack { command, accepted, message: message.to_string() });
    }

    /// The flight is over: publishes how, and does nothing more.
    fn end(&mut self, status: FlightStatus, reason: Option<String>, outcome: Outcome) {
        self.enter(FlightState::Ended { status, outcome }, reason);
        self.then(Effect::Finish);
    }

    /// The vehicle failed in a way the loop cannot fly through. LINK_LOST when nothing reaches
    /// it, STOPPED otherwise (the loop stops commanding; the vehicle keeps its last order).
    fn fail(&mut self, e: VehicleError) {
        let status = if matches!(e, VehicleError::Link(_)) { FlightStatus::LinkLost } else { FlightStatus::Stopped };
        self.end(status, Some(e.to_string()), Outcome::Vehicle(e));
    }

    /// Between decisions: the operator's command first, then the limits, then an observation.
    fn command(&mut self, command: Option<OperatorCommand>, cfg: &FlightConfig) {
        let holding = match &self.m.state {
            FlightState::Holding { by } => Some(by.clone()),
            _ => None,
        };
        match (holding, command) {
            (Some(_), None) => self.then(Effect::Wait(HOLD_POLL)),
            (None, None) => self.proceed(cfg),
            (_, Some(c)) if matches!(c.command, CommandKind::Land) => {
                self.enter(FlightState::Landing, Some(ordered(&c)));
                self.then(Effect::Land(LandFor::Operator(c)));
            }
            (_, Some(c)) if matches!(c.command, CommandKind::ReturnToLaunch) => {
                self.then(Effect::ReturnToStart(ReturnFor::Operator(c)));
            }
            (Some(by), Some(c)) => match c.command {
                CommandKind::Resume => {
                    self.ack(c, true, "resuming the mission");
                    self.enter(FlightState::Flying, None);
                    self.proceed(cfg);
                }
                CommandKind::Hover => {
                    self.ack(c, true, "already holding");
                    self.publish(Some(by));
                    self.then(Effect::PollCommand);
                }
                _ => {
                    self.ack(c, false, "a mission is in progress: land first");
                    self.publish(Some(by));
                    self.then(Effect::PollCommand);
                }
            },
            (None, Some(c)) => match c.command {
                CommandKind::Hover => self.then(Effect::Hover(HoverFor::Operator(c))),
                CommandKind::Resume => {
                    self.ack(c, false, "not holding: nothing to resume");
                    self.proceed(cfg);
                }
                _ => {
                    self.ack(c, false, "a mission is in progress: land first");
                    self.proceed(cfg);
                }
            },
        }
    }

    /// On to the next decision, unless a limit ends the flight.
    fn proceed(&mut self, cfg: &FlightConfig) {
        if self.m.step >= cfg.max_steps {
            let why = format!("step limit: {} decisions", cfg.max_steps);
            self.end(FlightStatus::Stopped, Some(why), Outcome::Finished(EndReason::StepLimit));
        } else if self.m.requests >= cfg.max_requests {
            let why = format!("failsafe: all {} plan requests spent", cfg.max_requests);
            self.end(FlightStatus::Stopped, Some(why), Outcome::Finished(EndReason::Failsafe));
        } else {
            self.then(Effect::Observe);
        }
    }

    /// The vehicle holds; what that hover was for decides what comes next.
    fn hovered(&mut self, why: HoverFor, cfg: &FlightConfig) {
        match why {
            HoverFor::Operator(c) => {
                let by = ordered(&c);
                self.ack(c, true, "holding position");
                self.enter(FlightState::Holding { by: by.clone() }, Some(by));
                self.then(Effect::PollCommand);
            }
            HoverFor::End(end) => self.end(FlightStatus::Stopped, None, Outcome::Finished(end)),
            // Not a miss: the cloud answered. The console hears why; the step is asked again.
            HoverFor::Veto { reason } => {
                self.publish(Some(reason));
                self.then(Effect::PollCommand);
            }
            HoverFor::Miss { error } => {
                self.m.misses += 1;
                let misses = self.m.misses;
                let reason = format!("{error} (miss {misses} of {})", cfg.max_misses);
                self.out.push(Output::Fallback { reason: reason.clone(), step: self.m.step });
                let why = format!("failsafe {:?} after {misses} misses", cfg.failsafe);
                match cfg.failsafe {
                    Failsafe::Land if misses >= cfg.max_misses => {
                        self.enter(FlightState::Landing, Some(why.clone()));
                        self.then(Effect::Land(LandFor::Failsafe { why }));
                    }
                    Failsafe::ReturnToStart if misses >= cfg.max_misses => {
                        self.then(Effect::ReturnToStart(ReturnFor::Failsafe { why }));
                    }
                    _ => {
                        self.enter(FlightState::HoverFallback, Some(reason));
                        self.then(Effect::Pace);
                    }
                }
            }
        }
    }

    /// Reports LINK_LOST and waits to retry; after the grace, the flight ends.
    fn link_lost(&mut self, why: String, at: Duration, cfg: &FlightConfig) {
        let since = match self.m.state {
            FlightState::LinkLost { since } => since,
            _ => at,
        };
        let seconds = at.saturating_sub(since).as_secs_f64();
        if seconds > cfg.link_grace_s {
            let grace_s = cfg.link_grace_s;
            let reason = format!("gave up after {seconds:.1} s without the vehicle (grace {grace_s} s): {why}");
            self.end(FlightStatus::LinkLost, Some(reason), Outcome::LinkLost { seconds, grace_s, why });
        } else {
            self.enter(FlightState::LinkLost { since }, Some(why));
            self.then(Effect::Wait(LINK_RETRY));
        }
    }
}

#[cfg(test)]
mod tests;
