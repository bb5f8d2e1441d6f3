//! Every message that crosses Zenoh, with its field-level checks.
//!
//! Each message carries `version` (= [`PROTOCOL_VERSION`](crate::PROTOCOL_VERSION)) first and a timestamp; all are
//! MessagePack maps with the field names below (see `docs/protocol.md`). Enums travel as
//! snake_case strings, actions as their OpenFly id, bytes as MessagePack `bin`.

use crate::action::Action;
use crate::codec::Validate;
use crate::image::ImagePayload;
use crate::keys;
use crate::pose::Pose;
use serde::{Deserialize, Serialize};
use serde_bytes::ByteBuf;

/// Now, in microseconds since the Unix epoch: the unit of every `*_us` field.
pub fn now_us() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_micros() as u64)
}

/// Longest instruction accepted (bytes of UTF-8). OpenFly's longest are ~2 KB.
pub const MAX_INSTRUCTION_BYTES: usize = 16 * 1024;
/// Longest action chunk a reply may carry.
pub const MAX_CHUNK: usize = 64;
/// Most memory slots a summary may carry.
pub const MAX_SLOTS: usize = 64;
/// Largest opaque memory snapshot, in bytes.
pub const MAX_SNAPSHOT_BYTES: usize = 4 * 1024 * 1024;
/// Longest free-text field other than the instruction (reasons, messages, model ids).
pub const MAX_TEXT_BYTES: usize = 1024;
/// The most autopilot lines one telemetry message carries.
pub const MAX_NOTICES: usize = 64;

/// Edge → cloud, as the payload of a `get` on `dreamfly/<fleet>/<uav>/plan`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanRequest {
    /// [`PROTOCOL_VERSION`](crate::PROTOCOL_VERSION); read first by [`crate::codec::decode`].
    pub version: u16,
    /// The asking UAV's name; must match the key's `<uav>` chunk.
    pub uav: String,
    /// Episode id chosen by the edge; a new id starts a new memory.
    pub episode: String,
    /// Decision step t within the episode, from 0.
    pub step: u32,
    /// The whole natural-language instruction, sent every step so the cloud keeps no session.
    pub instruction: String,
    /// The egocentric observation O_t.
    pub image: ImagePayload,
    /// Pose when O_t was taken. For logging and the console only: never a policy input.
    pub pose: Pose,
    /// How long the edge waits for the reply before it hovers, in milliseconds.
    pub deadline_ms: u32,
    /// When the edge sent the request, microseconds since the Unix epoch.
    pub sent_at_us: u64,
    /// The `memory_snapshot` of the previous reply in this episode, returned unchanged, so
    /// that any cloud instance can continue the episode. Absent on step 0.
    #[serde(default)]
    pub memory_snapshot: Option<ByteBuf>,
    /// Moves the edge's flight envelope refused at this step (they would have hit something or
    /// left the geofence); the plan's first action is none of them. Empty until a veto.
    #[serde(default)]
    pub vetoed: Vec<Action>,
}

/// Why an episode ends at this decision, if it does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Termination {
    /// Keep flying: execute `action`.
    None,
    /// LiteStop's p_stop reached the threshold η.
    LiteStop,
    /// The first planned action â⁰ is Stop.
    ActionStop,
    /// The step limit (100 in the benchmark) was reached.
    StepLimit,
}

/// Where the time of one decision went, in milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Timing {
    /// Waiting for a batch slot in the cloud.
    pub queue_ms: f32,
    /// The router: instruction relevance and region proposals on O_t.
    pub router_ms: f32,
    /// Reading and writing the causal memory, sampler excluded.
    pub memory_ms: f32,
    /// All denoising steps of the origin sampler.
    pub sampler_ms: f32,
    /// The LiteStop head's p_stop.
    pub litestop_ms: f32,
    /// From request arrival to reply, in the cloud.
    pub total_ms: f32,
    /// How many UAVs shared the policy forward.
    pub batch_size: u32,
}

/// Operator-facing view of one memory slot (the console draws these).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SlotSummary {
    /// Position in the slot bank, 0-based.
    pub index: u8,
    /// False for an empty slot; its other fields are then zero.
    pub valid: bool,
    /// True when the slot has a prototype besides its anchor (ρ = 1).
    pub has_prototype: bool,
    /// δ: decision steps since the slot was last written.
    pub age: u32,
    /// Step of the observation the anchor came from.
    pub source_step: u32,
    /// Anchor box in that observation, normalised [x0, y0, x1, y1] in 0..=1.
    pub bbox: [f32; 4],
    /// The anchor's write utility (detection score weighted by support and novelty); higher
    /// is kept longer.
    pub utility: f32,
    /// A small crop of the anchor instance.
    #[serde(default)]
    pub crop: Option<ImagePayload>,
}

/// Cloud → edge, the reply to a [`PlanRequest`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanReply {
    /// [`PROTOCOL_VERSION`](crate::PROTOCOL_VERSION); read first by [`crate::codec::decode`].
    pub version: u16,
    /// Echoes the request; see [`crate::planner::check_reply`].
    pub uav: String,
    /// Echoes the request.
    pub episode: String,
    /// Echoes the request.
    pub step: u32,
    /// The K planned actions (â⁰ … â^{K-1}); only the first is ever executed.
    pub chunk: Vec<Action>,
    /// What the edge executes now: â⁰, or Stop when `termination` is not `none`.
    pub action: Action,
    /// LiteStop's stop probability for this decision.
    pub p_stop: f32,
    /// The threshold η it was compared with.
    pub threshold: f32,
    /// Whether this decision ends the episode, and why.
    pub termination: Termination,
    /// Where the cloud's time went.
    pub timing: Timing,
    /// The memory M_<t the decision read.
    pub memory: Vec<SlotSummary>,
    /// Opaque, versioned cloud state after writing O_t (M_<t+1); the edge returns it.
    #[serde(default)]
    pub memory_snapshot: Option<ByteBuf>,
    /// Which checkpoint produced the plan.
    pub model_id: String,
    /// When the cloud sent the reply, microseconds since the Unix epoch.
    pub replied_at_us: u64,
}

/// Cloud → edge when a request cannot be planned (sent as a Zenoh error reply).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ErrorReply {
    /// [`PROTOCOL_VERSION`](crate::PROTOCOL_VERSION); read first by [`crate::codec::decode`].
    pub version: u16,
    /// What kind of refusal; every kind makes the edge hover and retry.
    pub code: ErrorCode,
    /// For logs and the operator, at most [`MAX_TEXT_BYTES`].
    pub message: String,
}

/// Why the cloud refused a plan request (`"bad_request"`, ... on the wire).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// The request did not decode or failed validation.
    BadRequest,
    /// The request's step does not follow the episode's state (a step past 0 without a
    /// memory snapshot).
    OutOfOrder,
    /// The memory snapshot is not this UAV's next step of this episode, was altered, was
    /// sealed with a key this cloud does not hold, or was made under another memory config.
    SnapshotRejected,
    /// The cloud is shedding load.
    Overloaded,
    /// The cloud's own failure (e.g. the policy errored); not the request's fault.
    Internal,
}

/// What an edge is doing, as the console shows it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum FlightStatus {
    /// No flight under way: a mission is awaited, or loaded and nothing flown yet.
    Idle,
    /// Getting airborne (arming, climbing) before the first decision.
    TakingOff,
    /// Executing planned actions.
    Flying,
    /// No usable plan arrived in time; the vehicle holds position. See `reason`.
    HoverFallback,
    /// Hovering on an operator's command.
    Holding,
    /// The episode ended (Stop); the vehicle holds where it stopped.
    Stopped,
    /// Descending, on an operator's land or the land failsafe; ends in `Landed`.
    Landing,
    /// On the ground; the flight is over.
    Landed,
    /// The vehicle's own link (MAVLink) is silent; nothing is sent blind.
    LinkLost,
}

/// The edge's reply to an operator command, carried in telemetry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CommandAck {
    /// The [`OperatorCommand::id`] answered.
    pub command_id: String,
    /// False when the edge refused it (e.g. a `resume` while not holding).
    pub accepted: bool,
    /// What the edge did or why it refused, for the operator.
    pub message: String,
}

/// Edge → console, on `dreamfly/<fleet>/<uav>/telemetry`, at a fixed rate and on every step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Telemetry {
    /// [`PROTOCOL_VERSION`](crate::PROTOCOL_VERSION); read first by [`crate::codec::decode`].
    pub version: u16,
    /// The reporting UAV; must match the key's `<uav>` chunk.
    pub uav: String,
    /// When the edge sent it, microseconds since the Unix epoch.
    pub time_us: u64,
    /// Increases by one per message from this edge process.
    pub seq: u64,
    /// What the edge is doing now.
    pub status: FlightStatus,
    /// Why the status is what it is (the fallback's cause, the failsafe taken...).
    #[serde(default)]
    pub reason: Option<String>,
    /// The vehicle's last known pose, world frame.
    pub pose: Pose,
    /// The backend's own mode name (e.g. "GUIDED", "sim").
    pub mode: String,
    /// The current or last episode's id; absent before the first mission.
    #[serde(default)]
    pub episode: Option<String>,
    /// The decision step the edge is at within that episode.
    pub step: u32,
    /// The mission's instruction; absent before the first mission.
    #[serde(default)]
    pub instruction: Option<String>,
    /// Round trip of the last plan request, edge-measured, in milliseconds.
    #[serde(default)]
    pub last_latency_ms: Option<f32>,
    /// Plan misses in a row (timeouts, errors, malformed replies).
    pub consecutive_misses: u32,
    /// Moves blocked by an obstacle so far in the episode.
    pub collisions: u32,
    /// The answer to the latest operator command, when there is one to report.
    #[serde(default)]
    pub ack: Option<CommandAck>,
    /// The mission's goal position when the edge knows it (benchmark routes), for the
    /// console's map. Never a policy input.
    #[serde(default)]
    pub goal: Option<[f64; 3]>,
    /// What the autopilot said (MAVLink STATUSTEXT: refusals, failsafes, EKF state) since the
    /// previous telemetry message, oldest first; each line is sent once.
    #[serde(default)]
    pub notices: Vec<String>,
    /// The vehicle's battery, when it reports one (MAVLink SYS_STATUS; modelled in the sim).
    #[serde(default)]
    pub battery: Option<Battery>,
    /// The map the pose is on: a simulator city's name (`env_sim_<style>_<seed>`), whose
    /// top-down map the console may have; absent for real vehicles (a grid in metres).
    #[serde(default)]
    pub world: Option<String>,
}

/// A vehicle's battery, as its autopilot reports it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Battery {
    /// Charge left, 0–100 %; `None` when the autopilot does not estimate it.
    pub percent: Option<f32>,
    /// Pack voltage; `None` when not measured.
    pub voltage_v: Option<f32>,
    /// True when the edge modelled it (the simulator), not measured.
    pub modelled: bool,
}

/// Cloud → console, on `dreamfly/<fleet>/<uav>/event`, one per decision: the request's
/// context and the reply's plan in one message, so the console needs no join. Fields mean what
/// they mean in [`PlanRequest`] and [`PlanReply`]; the memory snapshot is left out.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecisionEvent {
    /// [`PROTOCOL_VERSION`](crate::PROTOCOL_VERSION); read first by [`crate::codec::decode`].
    pub version: u16,
    /// The UAV decided for; must match the key's `<uav>` chunk.
    pub uav: String,
    /// The request's episode.
    pub episode: String,
    /// The request's decision step.
    pub step: u32,
    /// When the cloud replied, microseconds since the Unix epoch.
    pub time_us: u64,
    /// The request's instruction.
    pub instruction: String,
    /// The request's pose (where O_t was taken).
    pub pose: Pose,
    /// The K planned actions; only the first is executed.
    pub chunk: Vec<Action>,
    /// What the edge executes: â⁰, or Stop on a termination.
    pub action: Action,
    /// LiteStop's stop probability.
    pub p_stop: f32,
    /// The threshold η it was compared with.
    pub threshold: f32,
    /// Whether and why the episode ends here.
    pub termination: Termination,
    /// The memory M_<t the decision read, with crops for the console.
    pub memory: Vec<SlotSummary>,
    /// Where the cloud's time went.
    pub timing: Timing,
    /// Which checkpoint decided.
    pub model_id: String,
}

/// Edge → console, on `dreamfly/<fleet>/<uav>/camera`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraFrame {
    /// [`PROTOCOL_VERSION`](crate::PROTOCOL_VERSION); read first by [`crate::codec::decode`].
    pub version: u16,
    /// The UAV whose camera this is; must match the key's `<uav>` chunk.
    pub uav: String,
    /// When the frame was taken, microseconds since the Unix epoch.
    pub time_us: u64,
    /// The decision step it was taken at.
    pub step: u32,
    /// The pose it was taken from, world frame.
    pub pose: Pose,
    /// The frame itself (the edge sends its observation JPEG).
    pub image: ImagePayload,
}

/// What an operator asks of one UAV; `{"kind": "hover"}` etc. on the wire and in the
/// console's command API.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum CommandKind {
    /// Fly a new episode from where the UAV is; refused while a mission is flying.
    StartMission {
        /// The natural-language instruction, non-empty, at most [`MAX_INSTRUCTION_BYTES`].
        instruction: String,
    },
    /// Hold position at the next decision boundary and ask for no plans ([`FlightStatus::Holding`]).
    Hover,
    /// Continue the mission after a [`CommandKind::Hover`]; refused when not holding.
    Resume,
    /// End the episode and land.
    Land,
    /// End the episode and go back to where the UAV took off (the autopilot's RTL mode on
    /// MAVLink; the simulator moves it back to its start).
    ReturnToLaunch,
}

impl CommandKind {
    /// What it asks, in words ("start mission", "return to launch").
    pub fn name(&self) -> &'static str {
        match self {
            CommandKind::StartMission { .. } => "start mission",
            CommandKind::Hover => "hold",
            CommandKind::Resume => "resume",
            CommandKind::Land => "land",
            CommandKind::ReturnToLaunch => "return to launch",
        }
    }
}

/// Console → edge, on `dreamfly/<fleet>/<uav>/command`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OperatorCommand {
    /// [`PROTOCOL_VERSION`](crate::PROTOCOL_VERSION); read first by [`crate::codec::decode`].
    pub version: u16,
    /// Unique per command; echoed in the edge's [`CommandAck`].
    pub id: String,
    /// The authenticated operator who sent it.
    pub operator: String,
    /// When the console sent it, microseconds since the Unix epoch.
    pub time_us: u64,
    /// What is asked.
    pub command: CommandKind,
}

/// A field that failed validation: which, and why.
fn invalid(field: &str, why: impl std::fmt::Display) -> String {
    format!("{field}: {why}")
}

fn check_text(field: &str, s: &str, max: usize) -> Result<(), String> {
    if s.len() > max {
        return Err(invalid(field, format!("{} bytes, at most {max}", s.len())));
    }
    Ok(())
}

fn check_name(field: &str, s: &str) -> Result<(), String> {
    keys::validate_name(s).map_err(|e| invalid(field, e))
}

fn check_pose(field: &str, p: &Pose) -> Result<(), String> {
    if !p.is_finite() {
        return Err(invalid(field, "not finite"));
    }
    Ok(())
}

fn check_probability(field: &str, p: f32) -> Result<(), String> {
    if !(0.0..=1.0).contains(&p) {
        return Err(invalid(field, format!("{p} is not a probability")));
    }
    Ok(())
}

fn check_snapshot(s: &Option<ByteBuf>) -> Result<(), String> {
    match s {
        Some(b) if b.len() > MAX_SNAPSHOT_BYTES => {
            Err(invalid("memory_snapshot", format!("{} bytes, at most {MAX_SNAPSHOT_BYTES}", b.len())))
        }
        _ => Ok(()),
    }
}

fn check_plan(chunk: &[Action], p_stop: f32, threshold: f32, memory: &[SlotSummary]) -> Result<(), String> {
    if chunk.is_empty() || chunk.len() > MAX_CHUNK {
        return Err(invalid("chunk", format!("{} actions, expected 1..={MAX_CHUNK}", chunk.len())));
    }
    check_probability("p_stop", p_stop)?;
    check_probability("threshold", threshold)?;
    if memory.len() > MAX_SLOTS {
        return Err(invalid("memory", format!("{} slots, at most {MAX_SLOTS}", memory.len())));
    }
    for s in memory {
        if s.bbox.iter().any(|v| !v.is_finite()) || !s.utility.is_finite() {
            return Err(invalid("memory.bbox", format!("slot {} is not finite", s.index)));
        }
        if let Some(crop) = &s.crop {
            crop.validate().map_err(|e| invalid("memory.crop", e))?;
        }
    }
    Ok(())
}

impl Validate for PlanRequest {
    fn validate(&self) -> Result<(), String> {
        check_name("uav", &self.uav)?;
        check_name("episode", &self.episode)?;
        check_text("instruction", &self.instruction, MAX_INSTRUCTION_BYTES)?;
        check_pose("pose", &self.pose)?;
        self.image.validate().map_err(|e| invalid("image", e))?;
        if let Some(a) = self.vetoed.iter().find(|a| !a.translates()) {
            return Err(invalid("vetoed", format!("{a:?} does not move the UAV; only moves are vetoed")));
        }
        if self.vetoed.len() > Action::COUNT {
            return Err(invalid("vetoed", format!("{} actions, at most {}", self.vetoed.len(), Action::COUNT)));
        }
        check_snapshot(&self.memory_snapshot)
    }
}

impl Validate for PlanReply {
    fn validate(&self) -> Result<(), String> {
        check_name("uav", &self.uav)?;
        check_name("episode", &self.episode)?;
        check_plan(&self.chunk, self.p_stop, self.threshold, &self.memory)?;
        check_text("model_id", &self.model_id, MAX_TEXT_BYTES)?;
        check_snapshot(&self.memory_snapshot)
    }
}

impl Validate for ErrorReply {
    fn validate(&self) -> Result<(), String> {
        check_text("message", &self.message, MAX_TEXT_BYTES)
    }
}

impl Validate for Telemetry {
    fn validate(&self) -> Result<(), String> {
        check_name("uav", &self.uav)?;
        check_pose("pose", &self.pose)?;
        check_text("mode", &self.mode, MAX_TEXT_BYTES)?;
        check_text("reason", self.reason.as_deref().unwrap_or(""), MAX_TEXT_BYTES)?;
        check_text("instruction", self.instruction.as_deref().unwrap_or(""), MAX_INSTRUCTION_BYTES)?;
        if self.goal.is_some_and(|g| g.iter().any(|v| !v.is_finite())) {
            return Err(invalid("goal", "not finite"));
        }
        if let Some(ack) = &self.ack {
            check_text("ack.message", &ack.message, MAX_TEXT_BYTES)?;
            check_text("ack.command_id", &ack.command_id, MAX_TEXT_BYTES)?;
        }
        if self.notices.len() > MAX_NOTICES {
            return Err(invalid("notices", format!("{} lines, at most {MAX_NOTICES}", self.notices.len())));
        }
        for n in &self.notices {
            check_text("notices", n, MAX_TEXT_BYTES)?;
        }
        Ok(())
    }
}

impl Validate for DecisionEvent {
    fn validate(&self) -> Result<(), String> {
        check_name("uav", &self.uav)?;
        check_name("episode", &self.episode)?;
        check_text("instruction", &self.instruction, MAX_INSTRUCTION_BYTES)?;
        check_pose("pose", &self.pose)?;
        check_plan(&self.chunk, self.p_stop, self.threshold, &self.memory)?;
        check_text("model_id", &self.model_id, MAX_TEXT_BYTES)
    }
}

impl Validate for CameraFrame {
    fn validate(&self) -> Result<(), String> {
        check_name("uav", &self.uav)?;
        check_pose("pose", &self.pose)?;
        self.image.validate().map_err(|e| invalid("image", e))
    }
}

impl Validate for OperatorCommand {
    fn validate(&self) -> Result<(), String> {
        check_text("id", &self.id, MAX_TEXT_BYTES)?;
        if self.id.is_empty() {
            return Err(invalid("id", "empty"));
        }
        check_text("operator", &self.operator, MAX_TEXT_BYTES)?;
        if let CommandKind::StartMission { instruction } = &self.command {
            check_text("command.instruction", instruction, MAX_INSTRUCTION_BYTES)?;
            if instruction.trim().is_empty() {
                return Err(invalid("command.instruction", "empty"));
            }
        }
        Ok(())
    }
}
