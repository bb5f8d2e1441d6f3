//! A flight's recording: every plan request and reply, decision, telemetry message, camera
//! frame and operator command of one flight, in one MCAP file (Foxglove opens it).
//!
//! Topics and what they carry:
//!
//! | topic | message encoding | schema | what |
//! |---|---|---|---|
//! | `/plan/request` | `msgpack` | none | the protocol's `PlanRequest` bytes, as sent |
//! | `/plan/reply` | `msgpack` | none | the `PlanReply` bytes, as received |
//! | `/plan/error` | `json` | none | `{"step", "error"}` for a request that got no plan |
//! | `/decision` | `json` | `dreamfly.Decision` | step, chunk, action, p_stop, η, termination, round trip |
//! | `/telemetry` | `json` | none | the edge's `Telemetry` |
//! | `/command` | `json` | none | an operator's `OperatorCommand` |
//! | `/camera` | `json` | `foxglove.CompressedImage` | the observation JPEG, base64 |
//!
//! Requests and replies keep the protocol's own bytes so that `dreamfly replay` re-plans exactly
//! what was sent; the JSON topics are for people (Foxglove's plots, image and raw message panels).
//! Recording never stops a flight: the first write that fails is logged and recording ends.
//! The edge records its flights (`dreamfly_edge::recording::fly_recorded`); `dreamfly replay`
//! and the console's past flights read them back.

use crate::{CameraFrame, OperatorCommand, PlanError, PlanReply, PlanRequest, Telemetry, Termination, decode, encode};
use base64::Engine;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

/// The `/decision` topic's JSON schema ([`RecordedDecision`]).
const DECISION_SCHEMA: &str = r#"{"type":"object","properties":{"time_ms":{"type":"integer"},"step":{"type":"integer"},"chunk":{"type":"array","items":{"type":"string"}},"action":{"type":"string"},"p_stop":{"type":"number"},"threshold":{"type":"number"},"termination":{"type":"string"},"round_trip_ms":{"type":"number"},"model_id":{"type":"string"}}}"#;

/// Foxglove's `CompressedImage`, in its JSON-schema form.
const COMPRESSED_IMAGE_SCHEMA: &str = r#"{"title":"foxglove.CompressedImage","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}},"frame_id":{"type":"string"},"data":{"type":"string","contentEncoding":"base64"},"format":{"type":"string"}}}"#;

/// One `/decision` message: what the cloud decided for a step, for people and viewers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordedDecision {
    /// When the reply arrived, ms since the Unix epoch.
    pub time_ms: u64,
    /// The decision step.
    pub step: u32,
    /// The planned actions by name; the first is executed.
    pub chunk: Vec<String>,
    /// What the edge executes, by name.
    pub action: String,
    /// LiteStop's stop probability.
    pub p_stop: f32,
    /// The threshold η.
    pub threshold: f32,
    /// Whether and why the episode ended here.
    pub termination: Termination,
    /// The edge-measured round trip, ms.
    pub round_trip_ms: f64,
    /// Which checkpoint decided.
    pub model_id: String,
}

/// One `/camera` frame of a recording.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedImage {
    /// When it was taken, ms since the Unix epoch.
    pub time_ms: u64,
    /// `jpeg` or `png`.
    pub format: String,
    /// The encoded image.
    pub data: Vec<u8>,
}

/// What a viewer shows of a recording: every topic but the plan bytes, in the order written.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RecordedFlight {
    /// `/telemetry`.
    pub telemetry: Vec<Telemetry>,
    /// `/decision`.
    pub decisions: Vec<RecordedDecision>,
    /// `/command`.
    pub commands: Vec<OperatorCommand>,
    /// `/camera`.
    pub camera: Vec<RecordedImage>,
}

/// Why a recording could not be made or read.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// The file could not be created, written or read.
    #[error("{path}: {why}")]
    Io {
        /// The recording.
        path: PathBuf,
        /// The I/O or MCAP error.
        why: String,
    },
    /// A message in the file is not what its topic says.
    #[error("{path}: message {index} on {topic}: {why}")]
    Bad {
        /// The recording.
        path: PathBuf,
        /// Its place among the file's messages.
        index: usize,
        /// Its topic.
        topic: String,
        /// What is wrong with it.
        why: String,
    },
}

#[derive(Clone, Copy)]
struct Channels {
    request: u16,
    reply: u16,
    error: u16,
    decision: u16,
    telemetry: u16,
    command: u16,
    camera: u16,
}

/// Writes one flight's recording; [`Recorder::finish`] completes the file (its summary and
/// index). A recorder dropped unfinished leaves a file that MCAP readers can still stream.
pub struct Recorder {
    path: PathBuf,
    writer: Option<mcap::Writer<BufWriter<File>>>,
    channels: Channels,
    sequence: u32,
}

fn now_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64)
}

impl Recorder {
    /// Creates `path` (and its directory) and declares the topics.
    pub fn create(path: &Path) -> Result<Self, RecordingError> {
        let io = |why: String| RecordingError::Io { path: path.to_path_buf(), why };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| io(format!("cannot create the directory: {e}")))?;
        }
        let file = File::create(path).map_err(|e| io(format!("cannot create: {e}")))?;
        let mut w = mcap::WriteOptions::new()
            .compression(None)
            .profile("dreamfly")
            .create(BufWriter::new(file))
            .map_err(|e| io(e.to_string()))?;
        let none = BTreeMap::new();
        let channel = |w: &mut mcap::Writer<_>, schema: Option<(&str, &str)>, topic: &str, encoding: &str| {
            let schema = match schema {
                Some((name, text)) => w.add_schema(name, "jsonschema", text.as_bytes())?,
                None => 0,
            };
            w.add_channel(schema, topic, encoding, &none)
        };
        let mut make = || -> Result<Channels, mcap::McapError> {
            Ok(Channels {
                request: channel(&mut w, None, "/plan/request", "msgpack")?,
                reply: channel(&mut w, None, "/plan/reply", "msgpack")?,
                error: channel(&mut w, None, "/plan/error", "json")?,
                decision: channel(&mut w, Some(("dreamfly.Decision", DECISION_SCHEMA)), "/decision", "json")?,
                telemetry: channel(&mut w, None, "/telemetry", "json")?,
                command: channel(&mut w, None, "/command", "json")?,
                camera: channel(
                    &mut w,
                    Some(("foxglove.CompressedImage", COMPRESSED_IMAGE_SCHEMA)),
                    "/camera",
                    "json",
                )?,
            })
        };
        let channels = make().map_err(|e| io(e.to_string()))?;
        Ok(Recorder { path: path.to_path_buf(), writer: Some(w), channels, sequence: 0 })
    }

    /// Where it writes.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write(&mut self, channel_id: u16, time_ns: u64, data: &[u8]) {
        let Some(w) = self.writer.as_mut() else { return };
        self.sequence += 1;
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: self.sequence,
            log_time: now_ns(),
            publish_time: time_ns,
        };
        if let Err(e) = w.write_to_known_channel(&header, data) {
            tracing::error!(path = %self.path.display(), "recording stopped: {e}");
            self.writer = None;
        }
    }

    fn json(&mut self, channel_id: u16, time_ns: u64, value: &impl Serialize) {
        match serde_json::to_vec(value) {
            Ok(bytes) => self.write(channel_id, time_ns, &bytes),
            Err(e) => tracing::error!("not recorded: {e}"),
        }
    }

    /// A plan request, as sent.
    pub fn request(&mut self, req: &PlanRequest) {
        match encode(req) {
            Ok(bytes) => self.write(self.channels.request, req.sent_at_us * 1000, &bytes),
            Err(e) => tracing::error!("request not recorded: {e}"),
        }
    }

    /// What came back for the request of `step` after `round_trip_ms`: a plan (its bytes and
    /// a decision summary) or why there was none.
    pub fn answer(&mut self, step: u32, answer: &Result<PlanReply, PlanError>, round_trip_ms: f64) {
        let now = now_ns();
        match answer {
            Ok(reply) => {
                match encode(reply) {
                    Ok(bytes) => self.write(self.channels.reply, reply.replied_at_us * 1000, &bytes),
                    Err(e) => tracing::error!("reply not recorded: {e}"),
                }
                let decision = RecordedDecision {
                    time_ms: now / 1_000_000,
                    step: reply.step,
                    chunk: reply.chunk.iter().map(|a| a.name().to_string()).collect(),
                    action: reply.action.name().to_string(),
                    p_stop: reply.p_stop,
                    threshold: reply.threshold,
                    termination: reply.termination,
                    round_trip_ms,
                    model_id: reply.model_id.clone(),
                };
                self.json(self.channels.decision, now, &decision);
            }
            Err(e) => self.json(self.channels.error, now, &serde_json::json!({"step": step, "error": e.to_string()})),
        }
    }

    /// One telemetry message.
    pub fn telemetry(&mut self, t: &Telemetry) {
        self.json(self.channels.telemetry, t.time_us * 1000, t);
    }

    /// One operator command, as received.
    pub fn command(&mut self, c: &OperatorCommand) {
        self.json(self.channels.command, c.time_us * 1000, c);
    }

    /// One camera frame, as Foxglove's `CompressedImage`.
    pub fn camera(&mut self, f: &CameraFrame) {
        let image = serde_json::json!({
            "timestamp": {"sec": f.time_us / 1_000_000, "nsec": (f.time_us % 1_000_000) * 1000},
            "frame_id": format!("{}/camera", f.uav),
            "data": base64::engine::general_purpose::STANDARD.encode(&f.image.data),
            "format": format!("{:?}", f.image.encoding).to_lowercase(),
        });
        self.json(self.channels.camera, f.time_us * 1000, &image);
    }

    /// Completes the file.
    pub fn finish(mut self) -> Result<PathBuf, RecordingError> {
        if let Some(mut w) = self.writer.take() {
            w.finish().map_err(|e| RecordingError::Io { path: self.path.clone(), why: e.to_string() })?;
        }
        Ok(self.path.clone())
    }
}

/// The plan traffic of a recording, in the order it was written.
#[derive(Debug, Clone, PartialEq)]
pub enum Exchange {
    /// A request as sent.
    Request(PlanRequest),
    /// A plan as received.
    Reply(PlanReply),
}

/// Calls `each(index, topic, data)` for every message of the recording at `path`, in order.
/// A file cut short (an edge that lost power) still gives every message before the cut.
fn read_messages(
    path: &Path,
    mut each: impl FnMut(usize, &str, &[u8]) -> Result<(), String>,
) -> Result<(), RecordingError> {
    let io = |why: String| RecordingError::Io { path: path.to_path_buf(), why };
    let bytes = std::fs::read(path).map_err(|e| io(format!("cannot read: {e}")))?;
    if !bytes.starts_with(mcap::MAGIC) {
        return Err(io("not an MCAP file (no MCAP magic at the start)".into()));
    }
    let stream = mcap::MessageStream::new(&bytes).map_err(|e| io(format!("not an MCAP file: {e}")))?;
    // mcap 0.26's reader can panic on a corrupt chunk (an inner record longer than its chunk
    // underflows a length; found by `fuzz_recordings`): a damaged file is an error, not a crash
    // of the console that lists it.
    let read = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        for (index, message) in stream.enumerate() {
            let message = match message {
                Ok(m) => m,
                Err(e) if index > 0 => {
                    tracing::warn!(path = %path.display(), "read up to message {index}: {e}");
                    break;
                }
                Err(e) => return Err(io(format!("message {index}: {e}"))),
            };
            let topic = message.channel.topic.as_str();
            each(index, topic, &message.data).map_err(|why| RecordingError::Bad {
                path: path.to_path_buf(),
                index,
                topic: topic.to_string(),
                why,
            })?;
        }
        Ok(())
    }));
    read.unwrap_or_else(|_| Err(io("corrupt MCAP file: the reader gave up on a damaged record".into())))
}

/// Reads a recording's plan requests and replies (the other topics are for viewers).
pub fn read_exchanges(path: &Path) -> Result<Vec<Exchange>, RecordingError> {
    let mut out = Vec::new();
    read_messages(path, |_, topic, data| {
        match topic {
            "/plan/request" => out.push(Exchange::Request(decode(data).map_err(|e| e.to_string())?)),
            "/plan/reply" => out.push(Exchange::Reply(decode(data).map_err(|e| e.to_string())?)),
            _ => {}
        }
        Ok(())
    })?;
    Ok(out)
}

/// The `/camera` message as [`Recorder::camera`] writes it.
#[derive(Deserialize)]
struct CompressedImage {
    timestamp: Timestamp,
    data: String,
    format: String,
}

#[derive(Deserialize)]
struct Timestamp {
    sec: u64,
    nsec: u64,
}

/// Reads what a viewer shows of a recording (the console's past flights).
pub fn read_flight(path: &Path) -> Result<RecordedFlight, RecordingError> {
    let mut f = RecordedFlight::default();
    read_messages(path, |_, topic, data| {
        match topic {
            "/telemetry" => f.telemetry.push(serde_json::from_slice(data).map_err(|e| e.to_string())?),
            "/decision" => f.decisions.push(serde_json::from_slice(data).map_err(|e| e.to_string())?),
            "/command" => f.commands.push(serde_json::from_slice(data).map_err(|e| e.to_string())?),
            "/camera" => {
                let c: CompressedImage = serde_json::from_slice(data).map_err(|e| e.to_string())?;
                let data = base64::engine::general_purpose::STANDARD.decode(c.data).map_err(|e| e.to_string())?;
                let time_ms = c.timestamp.sec * 1000 + c.timestamp.nsec / 1_000_000;
                f.camera.push(RecordedImage { time_ms, format: c.format, data });
            }
            _ => {}
        }
        Ok(())
    })?;
    Ok(f)
}
