//! What the console knows about each UAV: the latest telemetry, decision and camera frame, and a
//! bounded history, folded from the messages on Zenoh. Every change returns the [`Frame`]s that
//! browsers must see, so the pushing side never has to diff.

use crate::alerts::{self, Alert, AlertKind, Alerts, NoSuchAlert};
use dreamfly_proto::{
    Battery, CameraFrame, CommandAck, CommandKind, DecisionEvent, FlightStatus, ImageEncoding, ImagePayload,
    OperatorCommand, Pose, Telemetry, Termination, Timing,
};
use serde::Serialize;
use std::collections::{BTreeMap, VecDeque};
use std::time::{Duration, Instant};

/// UAVs tracked at most: a publisher inventing names cannot grow the console without bound.
pub const MAX_UAVS: usize = 4096;

/// The fleet page's row for one UAV (and the head of its page).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct UavSummary {
    /// The UAV's name.
    pub uav: String,
    /// The edge's `FlightStatus` in its wire spelling, or `OFFLINE`; a string so that the
    /// console's own `OFFLINE` needs no protocol status.
    pub status: String,
    /// The latest telemetry's reason for that status.
    pub reason: Option<String>,
    /// False once no message arrived for `offline_after_s`.
    pub online: bool,
    /// The backend's mode name, from telemetry.
    pub mode: String,
    /// From telemetry.
    pub instruction: Option<String>,
    /// From telemetry; a change clears the old episode's history.
    pub episode: Option<String>,
    /// From telemetry.
    pub step: u32,
    /// From telemetry, world frame.
    pub pose: Pose,
    /// Ground and vertical speed together, m/s, from the last two telemetry positions.
    pub speed_mps: Option<f32>,
    /// Where the current episode was first reported, world frame: its start on the map.
    pub start: Option<[f64; 3]>,
    /// From telemetry: the map the pose is on ([`crate::maps`]).
    pub world: Option<String>,
    /// From telemetry.
    pub battery: Option<Battery>,
    /// From telemetry: plan misses in a row (the cloud link's health).
    pub consecutive_misses: u32,
    /// From telemetry: moves blocked by an obstacle this episode.
    pub collisions: u32,
    /// The latest operator command seen for this UAV (from any console), with the edge's
    /// answer once it came.
    pub last_command: Option<CommandView>,
    /// The edge-measured round trip of the last plan, milliseconds.
    pub last_latency_ms: Option<f32>,
    /// From the last decision event; `None` before the first of this episode.
    pub p_stop: Option<f32>,
    /// From the last decision event.
    pub threshold: Option<f32>,
    /// From the last decision event.
    pub termination: Option<Termination>,
    /// The mission's goal, world frame, when the edge reports one.
    pub goal: Option<[f64; 3]>,
    /// The latest command acknowledgement; kept until the next one arrives.
    pub ack: Option<CommandAck>,
    /// Wall clock of the last message, ms since the Unix epoch.
    pub last_seen_ms: u64,
    /// Camera frames received, 0 = none yet; the browser appends it to the image URL so a
    /// new frame is a new URL.
    pub camera_seq: u64,
    /// The autopilot's latest lines (STATUSTEXT, from telemetry), oldest first, at most
    /// [`NOTICES_SHOWN`]; kept across missions (they are about the vehicle).
    pub notices: VecDeque<NoticeView>,
}

/// How many autopilot lines a UAV's summary keeps.
pub const NOTICES_SHOWN: usize = 20;

/// The speed is the distance flown over about this long (µs): a simulated vehicle jumps a
/// whole move at once, a real one reports ten times a second; both read as a speed over it.
pub const SPEED_WINDOW_US: u64 = 2_000_000;

/// How many operator commands a UAV's page lists.
pub const COMMANDS_KEPT: usize = 50;

/// One operator command and the edge's answer, as the browser lists it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CommandView {
    /// [`OperatorCommand::id`].
    pub id: String,
    /// When the console sent it, ms since the Unix epoch.
    pub time_ms: u64,
    /// The operator who sent it.
    pub operator: String,
    /// What it asks, in words ([`CommandKind::name`]).
    pub command: &'static str,
    /// The mission's instruction, for a start.
    pub instruction: Option<String>,
    /// The edge's answer; `None` while it has not come.
    pub ack: Option<CommandAck>,
}

/// One point of a UAV's plots over time, from telemetry.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Sample {
    /// When the edge sent it, ms since the Unix epoch.
    pub time_ms: u64,
    /// Height above the city's ground, metres.
    pub altitude_m: f64,
    /// [`UavSummary::speed_mps`] then.
    pub speed_mps: Option<f32>,
    /// The round trip of the last plan then, ms.
    pub latency_ms: Option<f32>,
}

/// One autopilot line as the browser shows it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NoticeView {
    /// When the telemetry carrying it was sent, ms since the Unix epoch.
    pub time_ms: u64,
    /// The autopilot's text.
    pub text: String,
}

/// One memory slot as the browser draws it; the crop is served separately.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SlotView {
    /// [`dreamfly_proto::SlotSummary::index`].
    pub index: u8,
    /// [`dreamfly_proto::SlotSummary::valid`].
    pub valid: bool,
    /// [`dreamfly_proto::SlotSummary::has_prototype`].
    pub has_prototype: bool,
    /// [`dreamfly_proto::SlotSummary::age`], decision steps.
    pub age: u32,
    /// [`dreamfly_proto::SlotSummary::source_step`].
    pub source_step: u32,
    /// [`dreamfly_proto::SlotSummary::bbox`], normalised `[x0, y0, x1, y1]`.
    pub bbox: [f32; 4],
    /// [`dreamfly_proto::SlotSummary::utility`].
    pub utility: f32,
    /// Whether `GET /api/uav/{uav}/slot/{index}.png` has an image.
    pub has_crop: bool,
}

/// One decision of the cloud, as the browser draws it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EventView {
    /// The decision step.
    pub step: u32,
    /// When the cloud replied, microseconds since the Unix epoch.
    pub time_us: u64,
    /// The episode it belongs to.
    pub episode: String,
    /// The planned actions by [`dreamfly_proto::Action::name`]; `chunk[0]` is executed.
    pub chunk: Vec<&'static str>,
    /// The action executed, by name.
    pub action: &'static str,
    /// LiteStop's stop probability.
    pub p_stop: f32,
    /// The threshold η.
    pub threshold: f32,
    /// Whether and why the episode ended here.
    pub termination: Termination,
    /// Where the observation was taken, world frame.
    pub pose: Pose,
    /// The memory the decision read.
    pub memory: Vec<SlotView>,
    /// The cloud's time breakdown.
    pub timing: Timing,
    /// The edge's round trip minus the cloud's own time, once the edge has reported it.
    pub network_ms: Option<f32>,
}

/// Server → browser, as JSON text.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Frame {
    /// First on every connection.
    Hello {
        /// The fleet this console watches.
        fleet: String,
        /// The logged-in operator's name.
        operator: String,
    },
    /// A UAV's summary changed.
    Uav {
        /// The whole new summary (small, so no diffs; boxed, the other frames are smaller).
        summary: Box<UavSummary>,
    },
    /// One decision of the cloud, or an earlier one now carrying its `network_ms`.
    Event {
        /// The UAV decided for.
        uav: String,
        /// The decision.
        event: EventView,
    },
    /// A new camera frame is ready; the image itself is fetched over HTTP, so the queue
    /// carries no image bytes.
    Camera {
        /// The UAV whose frame it is.
        uav: String,
        /// Its [`UavSummary::camera_seq`].
        seq: u64,
    },
    /// An alert was raised, or acknowledged (same id: replace it).
    Alert {
        /// The alert as it now is.
        alert: Alert,
    },
    /// This browser fell behind and lost frames; it should re-fetch what it shows.
    Lagged {
        /// How many frames were dropped.
        dropped: u64,
    },
}

/// The UAV page's whole state, for `GET /api/uav/{uav}`.
#[derive(Debug, Clone, Serialize)]
pub struct UavDetail {
    /// As on the fleet page.
    pub summary: UavSummary,
    /// The kept decisions of the current episode, oldest first.
    pub events: Vec<EventView>,
    /// The kept positions, world frame metres, oldest first.
    pub path: Vec<[f64; 3]>,
    /// The mission's goal, when the edge reports one.
    pub goal: Option<[f64; 3]>,
    /// Altitude, speed and latency over time, oldest first.
    pub series: Vec<Sample>,
    /// The latest operator commands, oldest first.
    pub commands: Vec<CommandView>,
}

struct UavState {
    summary: UavSummary,
    flight_status: Option<FlightStatus>,
    events: VecDeque<EventView>,
    path: VecDeque<[f64; 3]>,
    /// The anchor crops of the latest decision's slots, by slot index.
    crops: Vec<Option<ImagePayload>>,
    camera: Option<ImagePayload>,
    last_seen: Instant,
    /// The telemetry positions of about the last [`SPEED_WINDOW_US`] (time µs, pose), for the speed.
    fixes: VecDeque<(u64, Pose)>,
    series: VecDeque<Sample>,
    commands: VecDeque<CommandView>,
}

/// How much [`FleetState`] keeps per UAV, from the config.
#[derive(Debug, Clone, Copy)]
pub struct Bounds {
    /// Decision events kept.
    pub history: usize,
    /// Positions kept for the map.
    pub path_points: usize,
    /// Silence after which a UAV shows as OFFLINE.
    pub offline_after: Duration,
}

/// Every UAV the console has heard from, by name. Plain data with no I/O: each `apply_*`
/// folds one message and returns the frames browsers must see. Once [`MAX_UAVS`] are known,
/// messages about a new one are dropped (no frames, no counter).
pub struct FleetState {
    bounds: Bounds,
    uavs: BTreeMap<String, UavState>,
    alerts: Alerts,
}

/// The wire name of a status (`HOVER_FALLBACK`...), from its serde form so there is one spelling.
fn status_name(s: FlightStatus) -> String {
    serde_json::to_value(s).ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_else(|| format!("{s:?}"))
}

fn now_ms() -> u64 {
    dreamfly_proto::now_us() / 1000
}

impl UavState {
    fn new(uav: &str) -> Self {
        UavState {
            summary: UavSummary {
                uav: uav.to_string(),
                status: "IDLE".into(),
                reason: None,
                online: true,
                mode: String::new(),
                instruction: None,
                episode: None,
                step: 0,
                pose: Pose::default(),
                speed_mps: None,
                start: None,
                world: None,
                battery: None,
                consecutive_misses: 0,
                collisions: 0,
                last_command: None,
                last_latency_ms: None,
                p_stop: None,
                threshold: None,
                termination: None,
                goal: None,
                ack: None,
                notices: VecDeque::new(),
                last_seen_ms: now_ms(),
                camera_seq: 0,
            },
            flight_status: None,
            events: VecDeque::new(),
            path: VecDeque::new(),
            crops: Vec::new(),
            camera: None,
            last_seen: Instant::now(),
            fixes: VecDeque::new(),
            series: VecDeque::new(),
            commands: VecDeque::new(),
        }
    }

    fn seen(&mut self, now: Instant) {
        self.last_seen = now;
        self.summary.last_seen_ms = now_ms();
        self.summary.online = true;
        self.refresh_status();
    }

    fn refresh_status(&mut self) {
        self.summary.status = match (self.summary.online, self.flight_status) {
            (false, _) => "OFFLINE".into(),
            (true, Some(s)) => status_name(s),
            (true, None) => "IDLE".into(),
        };
    }

    fn push_point(&mut self, p: [f64; 3], max: usize) {
        if self.path.back() != Some(&p) {
            self.path.push_back(p);
            while self.path.len() > max {
                self.path.pop_front();
            }
        }
    }
}

fn event_view(e: &DecisionEvent) -> EventView {
    EventView {
        step: e.step,
        time_us: e.time_us,
        episode: e.episode.clone(),
        chunk: e.chunk.iter().map(|a| a.name()).collect(),
        action: e.action.name(),
        p_stop: e.p_stop,
        threshold: e.threshold,
        termination: e.termination,
        pose: e.pose,
        memory: e
            .memory
            .iter()
            .map(|s| SlotView {
                index: s.index,
                valid: s.valid,
                has_prototype: s.has_prototype,
                age: s.age,
                source_step: s.source_step,
                bbox: s.bbox,
                utility: s.utility,
                has_crop: s.crop.is_some(),
            })
            .collect(),
        timing: e.timing,
        network_ms: None,
    }
}

impl FleetState {
    /// An empty fleet.
    pub fn new(bounds: Bounds) -> Self {
        FleetState { bounds, uavs: BTreeMap::new(), alerts: Alerts::default() }
    }

    /// The UAV's state, created on its first message unless the fleet is full.
    fn entry(&mut self, uav: &str) -> Option<&mut UavState> {
        if !self.uavs.contains_key(uav) {
            if self.uavs.len() >= MAX_UAVS {
                return None;
            }
            self.uavs.insert(uav.to_string(), UavState::new(uav));
        }
        self.uavs.get_mut(uav)
    }

    /// Folds telemetry into the UAV's summary and path. A new episode clears the old one's
    /// decisions and path; the telemetry that reports the round trip of the last decision
    /// also re-sends that decision with its `network_ms`.
    pub fn apply_telemetry(&mut self, t: Telemetry, now: Instant) -> Vec<Frame> {
        let max_path = self.bounds.path_points;
        let Some(u) = self.entry(&t.uav) else { return Vec::new() };
        let before = u.flight_status.map(|s| (s, u.summary.reason.as_deref()));
        let raised = alerts::from_telemetry(before, &t);
        u.flight_status = Some(t.status);
        u.seen(now);
        let other_episode = |e: Option<&String>| e.is_some_and(|e| Some(e) != t.episode.as_ref());
        let stale = other_episode(u.summary.episode.as_ref()) || other_episode(u.events.back().map(|e| &e.episode));
        let s = &mut u.summary;
        s.reason = t.reason;
        s.mode = t.mode;
        s.instruction = t.instruction;
        if stale {
            // A new mission: the old one's decisions, path and plots would only mislead.
            u.events.clear();
            u.path.clear();
            u.series.clear();
            u.fixes.clear();
            s.p_stop = None;
            s.threshold = None;
            s.termination = None;
            s.start = None;
        }
        if s.start.is_none() && t.episode.is_some() {
            s.start = Some(t.pose.position());
        }
        if u.fixes.back().is_none_or(|(time_us, _)| t.time_us > *time_us) {
            u.fixes.push_back((t.time_us, t.pose));
            // Keep one fix at least a window old, so the window is always spanned.
            while u.fixes.get(1).is_some_and(|(time_us, _)| t.time_us - time_us >= SPEED_WINDOW_US) {
                u.fixes.pop_front();
            }
            if let (Some((t0, p0)), Some((t1, p1))) = (u.fixes.front(), u.fixes.back())
                && t1 > t0
            {
                s.speed_mps = Some((p0.distance(p1) / ((t1 - t0) as f64 / 1e6)) as f32);
            }
        }
        s.episode = t.episode;
        s.step = t.step;
        s.pose = t.pose;
        s.last_latency_ms = t.last_latency_ms;
        s.goal = t.goal;
        s.consecutive_misses = t.consecutive_misses;
        s.world = t.world;
        s.battery = t.battery;
        s.collisions = t.collisions;
        if let Some(ack) = t.ack {
            if let Some(c) = u.commands.iter_mut().find(|c| c.id == ack.command_id) {
                c.ack = Some(ack.clone());
                if s.last_command.as_ref().is_some_and(|l| l.id == c.id) {
                    s.last_command = Some(c.clone());
                }
            }
            s.ack = Some(ack);
        }
        for text in t.notices {
            if s.notices.len() == NOTICES_SHOWN {
                s.notices.pop_front();
            }
            s.notices.push_back(NoticeView { time_ms: t.time_us / 1000, text });
        }
        let summary = s.summary_frame();
        let sample = Sample {
            time_ms: t.time_us / 1000,
            altitude_m: t.pose.z,
            speed_mps: s.speed_mps,
            latency_ms: s.last_latency_ms,
        };
        if u.series.back().is_none_or(|b| b.time_ms < sample.time_ms) {
            u.series.push_back(sample);
            while u.series.len() > max_path {
                u.series.pop_front();
            }
        }
        u.push_point(t.pose.position(), max_path);
        let mut frames = vec![summary];
        // The round trip of decision `step - 1` (or of the stopping one) arrives with this telemetry.
        if let (Some(rtt), Some(last)) = (t.last_latency_ms, u.events.back_mut()) {
            let answered = last.step + 1 == t.step || (last.step == t.step && last.termination != Termination::None);
            if answered && last.network_ms.is_none() {
                last.network_ms = Some((rtt - last.timing.total_ms).max(0.0));
                frames.push(Frame::Event { uav: t.uav.clone(), event: last.clone() });
            }
        }
        for (kind, message) in raised {
            frames.push(self.raise(&t.uav, kind, message));
        }
        frames
    }

    fn raise(&mut self, uav: &str, kind: AlertKind, message: String) -> Frame {
        Frame::Alert { alert: self.alerts.raise(uav, kind, message, now_ms()) }
    }

    /// Records an operator command seen on Zenoh (this console's or another's) in the UAV's
    /// command log; the edge's ack fills in its answer. Commands for UAVs never heard from
    /// are not recorded.
    pub fn apply_command(&mut self, uav: &str, c: OperatorCommand) -> Vec<Frame> {
        let Some(u) = self.uavs.get_mut(uav) else { return Vec::new() };
        if u.commands.iter().any(|k| k.id == c.id) {
            return Vec::new();
        }
        let instruction = match &c.command {
            CommandKind::StartMission { instruction } => Some(instruction.clone()),
            _ => None,
        };
        let view = CommandView {
            id: c.id,
            time_ms: c.time_us / 1000,
            operator: c.operator,
            command: c.command.name(),
            instruction,
            ack: None,
        };
        if u.commands.len() == COMMANDS_KEPT {
            u.commands.pop_front();
        }
        u.commands.push_back(view.clone());
        u.summary.last_command = Some(view);
        vec![u.summary.summary_frame()]
    }

    /// Acknowledges alert `id` for `operator`; the frame tells every browser.
    pub fn ack_alert(&mut self, id: u64, operator: &str) -> Result<(Alert, Frame), NoSuchAlert> {
        let alert = self.alerts.ack(id, operator, now_ms())?;
        Ok((alert.clone(), Frame::Alert { alert }))
    }

    /// Every kept alert, oldest first.
    pub fn alerts(&self) -> Vec<Alert> {
        self.alerts.list()
    }

    /// Folds a decision: the summary's p_stop, the bounded history, the slots' crops.
    pub fn apply_event(&mut self, e: DecisionEvent, now: Instant) -> Vec<Frame> {
        let history = self.bounds.history;
        let Some(u) = self.entry(&e.uav) else { return Vec::new() };
        u.seen(now);
        let view = event_view(&e);
        u.crops = e.memory.into_iter().map(|s| s.crop).collect();
        let s = &mut u.summary;
        s.p_stop = Some(view.p_stop);
        s.threshold = Some(view.threshold);
        s.termination = Some(view.termination);
        u.events.push_back(view.clone());
        while u.events.len() > history {
            u.events.pop_front();
        }
        let mut frames = vec![u.summary.summary_frame()];
        if view.termination == Termination::LiteStop {
            let why = format!(
                "LiteStop ended the episode at step {}: p_stop {:.2} ≥ η {:.2}",
                view.step, view.p_stop, view.threshold
            );
            frames.push(self.raise(&e.uav, AlertKind::LiteStop, why));
        }
        frames.push(Frame::Event { uav: e.uav, event: view });
        frames
    }

    /// Keeps the frame as the UAV's latest and announces it.
    pub fn apply_camera(&mut self, c: CameraFrame, now: Instant) -> Vec<Frame> {
        let Some(u) = self.entry(&c.uav) else { return Vec::new() };
        u.seen(now);
        u.camera = Some(c.image);
        u.summary.camera_seq += 1;
        vec![Frame::Camera { uav: c.uav, seq: u.summary.camera_seq }]
    }

    /// Marks UAVs silent for longer than `offline_after` as OFFLINE.
    pub fn sweep(&mut self, now: Instant) -> Vec<Frame> {
        let after = self.bounds.offline_after;
        let mut frames = Vec::new();
        let mut silent = Vec::new();
        for u in self.uavs.values_mut() {
            if u.summary.online && now.duration_since(u.last_seen) > after {
                u.summary.online = false;
                u.refresh_status();
                frames.push(u.summary.summary_frame());
                silent.push(u.summary.uav.clone());
            }
        }
        for uav in silent {
            let why = format!("nothing heard for {:.0} s", after.as_secs_f64());
            frames.push(self.raise(&uav, AlertKind::Offline, why));
        }
        frames
    }

    /// Every UAV's summary, sorted by name.
    pub fn summaries(&self) -> Vec<UavSummary> {
        self.uavs.values().map(|u| u.summary.clone()).collect()
    }

    /// The UAV page's state; `None` for a UAV never heard from.
    pub fn detail(&self, uav: &str) -> Option<UavDetail> {
        self.uavs.get(uav).map(|u| UavDetail {
            summary: u.summary.clone(),
            events: u.events.iter().cloned().collect(),
            path: u.path.iter().copied().collect(),
            goal: u.summary.goal,
            series: u.series.iter().copied().collect(),
            commands: u.commands.iter().cloned().collect(),
        })
    }

    /// The UAV's latest camera frame, if any arrived.
    pub fn camera(&self, uav: &str) -> Option<&ImagePayload> {
        self.uavs.get(uav)?.camera.as_ref()
    }

    /// The anchor crop of slot `index` in the UAV's latest decision, if it has one.
    pub fn crop(&self, uav: &str, index: usize) -> Option<&ImagePayload> {
        self.uavs.get(uav)?.crops.get(index)?.as_ref()
    }

    /// Whether the console has heard from this UAV (commands go only to those).
    pub fn contains(&self, uav: &str) -> bool {
        self.uavs.contains_key(uav)
    }
}

impl UavSummary {
    fn summary_frame(&self) -> Frame {
        Frame::Uav { summary: Box::new(self.clone()) }
    }
}

/// The HTTP content type of an image payload.
pub fn content_type(img: &ImagePayload) -> &'static str {
    match img.encoding {
        ImageEncoding::Jpeg => "image/jpeg",
        ImageEncoding::Png => "image/png",
    }
}

/// Only for tests across the crate: a decision at `step` with `slots` memory slots.
#[cfg(test)]
pub(crate) fn test_event(uav: &str, step: u32, p_stop: f32) -> DecisionEvent {
    use dreamfly_proto::{Action, PROTOCOL_VERSION, SlotSummary};
    let crop = ImagePayload::encode(ImageEncoding::Png, 2, 2, &[200; 12]).ok();
    DecisionEvent {
        version: PROTOCOL_VERSION,
        uav: uav.into(),
        episode: "ep".into(),
        step,
        time_us: 1,
        instruction: "fly to the red tower".into(),
        pose: Pose::new(step as f64, 0.0, 30.0, 0.0),
        chunk: vec![Action::Forward9, Action::TurnLeft, Action::Forward3, Action::Up],
        action: Action::Forward9,
        p_stop,
        threshold: 0.8,
        termination: Termination::None,
        memory: (0..16)
            .map(|i| SlotSummary {
                index: i,
                valid: i < 3,
                has_prototype: i == 0,
                age: i as u32,
                source_step: step.saturating_sub(i as u32),
                bbox: [0.1, 0.1, 0.5, 0.5],
                utility: 0.5,
                crop: if i < 3 { crop.clone() } else { None },
            })
            .collect(),
        timing: Timing { total_ms: 30.0, sampler_ms: 20.0, batch_size: 1, ..Timing::default() },
        model_id: "test".into(),
    }
}

#[cfg(test)]
pub(crate) fn test_telemetry(uav: &str, step: u32, status: FlightStatus) -> Telemetry {
    Telemetry {
        version: dreamfly_proto::PROTOCOL_VERSION,
        uav: uav.into(),
        time_us: 1,
        seq: step as u64,
        status,
        reason: None,
        pose: Pose::new(step as f64, 0.0, 30.0, 0.0),
        mode: "sim".into(),
        episode: Some("ep".into()),
        step,
        instruction: Some("fly to the red tower".into()),
        last_latency_ms: Some(42.0),
        consecutive_misses: 0,
        collisions: 0,
        ack: None,
        notices: Vec::new(),
        world: None,
        battery: None,
        goal: Some([100.0, 0.0, 30.0]),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fleet(history: usize) -> FleetState {
        FleetState::new(Bounds { history, path_points: 4, offline_after: Duration::from_secs(5) })
    }

    #[test]
    fn folds_events_and_telemetry_into_one_summary() {
        let mut f = fleet(10);
        let t0 = Instant::now();
        let frames = f.apply_event(test_event("u1", 0, 0.25), t0);
        assert!(
            matches!(&frames[1], Frame::Event { event, .. } if event.chunk[0] == "forward_9m" && event.memory.len() == 16)
        );
        let frames = f.apply_telemetry(test_telemetry("u1", 1, FlightStatus::Flying), t0);
        let s = &f.summaries()[0];
        assert_eq!((s.status.as_str(), s.p_stop, s.step), ("FLYING", Some(0.25), 1));
        // The edge's 42 ms round trip less the cloud's 30 ms is the network's share.
        assert!(matches!(&frames[1], Frame::Event { event, .. } if event.network_ms == Some(12.0)));
        assert!(f.crop("u1", 0).is_some() && f.crop("u1", 5).is_none() && f.crop("u1", 99).is_none());
    }

    #[test]
    fn autopilot_lines_are_kept_in_order_bounded_and_across_missions() {
        let mut f = fleet(10);
        let t0 = Instant::now();
        for i in 0..(NOTICES_SHOWN + 5) {
            let mut t = test_telemetry("u1", 1, FlightStatus::Flying);
            t.notices = vec![format!("PreArm: check {i}")];
            if i > NOTICES_SHOWN {
                t.episode = Some(format!("another-{i}"));
            }
            f.apply_telemetry(t, t0);
        }
        let s = &f.summaries()[0];
        assert_eq!(s.notices.len(), NOTICES_SHOWN);
        assert_eq!(s.notices.front().map(|n| n.text.as_str()), Some("PreArm: check 5"));
        assert_eq!(s.notices.back().map(|n| n.text.as_str()), Some("PreArm: check 24"));
    }

    #[test]
    fn history_and_path_stay_bounded() {
        let mut f = fleet(3);
        let t0 = Instant::now();
        for step in 0..10 {
            f.apply_event(test_event("u", step, 0.1), t0);
            f.apply_telemetry(test_telemetry("u", step + 1, FlightStatus::Flying), t0);
        }
        let d = f.detail("u").unwrap();
        assert_eq!(d.events.iter().map(|e| e.step).collect::<Vec<_>>(), vec![7, 8, 9]);
        assert_eq!(d.path.len(), 4);
        assert_eq!(d.path.last(), Some(&[10.0, 0.0, 30.0]));
    }

    #[test]
    fn a_new_episode_clears_the_old_one() {
        let mut f = fleet(10);
        let t0 = Instant::now();
        f.apply_event(test_event("u", 0, 0.1), t0);
        let mut t = test_telemetry("u", 0, FlightStatus::Flying);
        t.episode = Some("next".into());
        f.apply_telemetry(t, t0);
        let d = f.detail("u").unwrap();
        assert!(d.events.is_empty() && d.summary.p_stop.is_none());
    }

    #[test]
    fn silent_uavs_go_offline_and_come_back() {
        let mut f = fleet(10);
        let t0 = Instant::now();
        f.apply_telemetry(test_telemetry("u", 0, FlightStatus::HoverFallback), t0);
        assert!(f.sweep(t0 + Duration::from_secs(1)).is_empty());
        let frames = f.sweep(t0 + Duration::from_secs(6));
        assert!(matches!(&frames[0], Frame::Uav { summary } if summary.status == "OFFLINE" && !summary.online));
        assert!(matches!(&frames[1], Frame::Alert { alert } if alert.kind == AlertKind::Offline && alert.uav == "u"));
        assert!(f.sweep(t0 + Duration::from_secs(7)).is_empty(), "reported once");
        f.apply_telemetry(test_telemetry("u", 1, FlightStatus::HoverFallback), t0 + Duration::from_secs(8));
        assert_eq!(f.summaries()[0].status, "HOVER_FALLBACK");
    }

    #[test]
    fn commands_are_logged_with_who_sent_them_and_the_edges_answer() {
        let mut f = fleet(10);
        let t0 = Instant::now();
        f.apply_telemetry(test_telemetry("u", 1, FlightStatus::Flying), t0);
        let cmd = |id: &str, command| OperatorCommand {
            version: dreamfly_proto::PROTOCOL_VERSION,
            id: id.into(),
            operator: "alice".into(),
            time_us: 5_000,
            command,
        };
        assert!(f.apply_command("nobody", cmd("c0", CommandKind::Hover)).is_empty(), "unknown UAV");
        let frames = f.apply_command("u", cmd("c1", CommandKind::Hover));
        assert!(
            matches!(&frames[..], [Frame::Uav { summary }] if summary.last_command.as_ref().is_some_and(|c| c.operator == "alice" && c.command == "hold"))
        );
        assert!(f.apply_command("u", cmd("c1", CommandKind::Hover)).is_empty(), "seen once");
        let mut t = test_telemetry("u", 1, FlightStatus::Holding);
        t.ack = Some(CommandAck { command_id: "c1".into(), accepted: true, message: "holding position".into() });
        f.apply_telemetry(t, t0);
        let d = f.detail("u").unwrap();
        let last = d.summary.last_command.unwrap();
        assert_eq!((last.id.as_str(), last.ack.map(|a| a.accepted)), ("c1", Some(true)));
        assert_eq!(d.commands.len(), 1);
        assert!(d.commands[0].ack.is_some());
    }

    #[test]
    fn speed_start_and_series_come_from_telemetry() {
        let mut f = fleet(10);
        let t0 = Instant::now();
        let at = |time_ms: u64, x: f64| {
            let mut t = test_telemetry("u", 1, FlightStatus::Flying);
            t.time_us = time_ms * 1000;
            t.pose = Pose::new(x, 0.0, 30.0, 0.0);
            t
        };
        f.apply_telemetry(at(1000, 10.0), t0);
        f.apply_telemetry(at(1500, 13.0), t0);
        // A repeat (the heartbeat re-sending) changes neither the speed nor the series.
        f.apply_telemetry(at(1500, 13.0), t0);
        let d = f.detail("u").unwrap();
        assert_eq!(d.summary.speed_mps, Some(6.0));
        // Over the window: 3 m in 0.5 s then standing still for 1.5 s is 1.5 m/s.
        f.apply_telemetry(at(3000, 13.0), t0);
        assert_eq!(f.detail("u").unwrap().summary.speed_mps, Some(1.5));
        f.apply_telemetry(at(5500, 13.0), t0);
        assert_eq!(f.detail("u").unwrap().summary.speed_mps, Some(0.0), "the move is out of the window");
        assert_eq!(d.summary.start, Some([10.0, 0.0, 30.0]));
        assert_eq!(d.series.iter().map(|s| s.time_ms).collect::<Vec<_>>(), [1000, 1500]);
        let mut next = at(2000, 50.0);
        next.episode = Some("next".into());
        f.apply_telemetry(next, t0);
        let d = f.detail("u").unwrap();
        assert_eq!((d.summary.start, d.series.len()), (Some([50.0, 0.0, 30.0]), 1), "a new episode starts afresh");
    }

    #[test]
    fn alerts_are_raised_for_fallbacks_and_lite_stop_and_acknowledged_once() {
        let mut f = fleet(10);
        let t0 = Instant::now();
        f.apply_telemetry(test_telemetry("u", 1, FlightStatus::Flying), t0);
        let frames = f.apply_telemetry(test_telemetry("u", 2, FlightStatus::HoverFallback), t0);
        assert!(matches!(frames.last(), Some(Frame::Alert { alert }) if alert.kind == AlertKind::HoverFallback));
        let again = f.apply_telemetry(test_telemetry("u", 2, FlightStatus::HoverFallback), t0);
        assert!(!again.iter().any(|f| matches!(f, Frame::Alert { .. })));
        let mut stop = test_event("u", 3, 0.93);
        stop.termination = Termination::LiteStop;
        let frames = f.apply_event(stop, t0);
        assert!(
            matches!(&frames[1], Frame::Alert { alert } if alert.kind == AlertKind::LiteStop && alert.message.contains("step 3"))
        );
        let alerts = f.alerts();
        assert_eq!(alerts.len(), 2);
        let (acked, frame) = f.ack_alert(alerts[0].id, "bob").unwrap();
        assert_eq!(acked.acked_by.as_deref(), Some("bob"));
        assert!(matches!(frame, Frame::Alert { alert } if alert.id == alerts[0].id));
        assert!(f.ack_alert(999, "bob").is_err());
    }

    #[test]
    fn frames_serialise_as_the_documented_json() {
        let mut f = fleet(10);
        let frames = f.apply_event(test_event("u", 3, 0.5), Instant::now());
        let v = serde_json::to_value(&frames[1]).unwrap();
        assert_eq!(v["type"], "event");
        assert_eq!(v["event"]["termination"], "none");
        assert_eq!(v["event"]["memory"][0]["has_crop"], true);
        let v = serde_json::to_value(&frames[0]).unwrap();
        assert_eq!((v["type"].as_str(), v["summary"]["uav"].as_str()), (Some("uav"), Some("u")));
    }
}
