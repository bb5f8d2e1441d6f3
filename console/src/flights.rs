//! Past flights: the edges' MCAP recordings (`<uav>-<episode>.mcap`, written by
//! `dreamfly_edge::recording`) in the console's `recordings` directory, listed and turned into
//! a timeline the browser replays — telemetry, decisions, commands and camera frames on one
//! clock. The last flight opened stays parsed while its file does not change, so its camera
//! frames are served without reading the file again (a flight still being recorded is read
//! afresh when it has grown).

use dreamfly_proto::recording::{RecordedDecision, RecordedImage, read_flight};
use dreamfly_proto::{FlightStatus, Pose};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::UNIX_EPOCH;

/// Flights listed at most, newest first.
pub const MAX_LISTED: usize = 500;

/// One recording in the list.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FlightFile {
    /// The file name, which names the flight in the API.
    pub name: String,
    /// Its size.
    pub bytes: u64,
    /// When it was last written, ms since the Unix epoch.
    pub modified_ms: u64,
}

/// One telemetry message on the timeline.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TelemetryPoint {
    /// When the edge sent it, ms since the Unix epoch.
    pub time_ms: u64,
    /// What the edge was doing.
    pub status: FlightStatus,
    /// Why.
    pub reason: Option<String>,
    /// The decision step.
    pub step: u32,
    /// Where, world frame.
    pub pose: Pose,
}

/// One operator command on the timeline.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CommandPoint {
    /// When the console sent it, ms since the Unix epoch.
    pub time_ms: u64,
    /// Who sent it.
    pub operator: String,
    /// What it asked, in words.
    pub command: &'static str,
}

/// A recording as the browser replays it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Timeline {
    /// The file name.
    pub name: String,
    /// From the telemetry (empty when it has none).
    pub uav: String,
    /// From the telemetry.
    pub episode: Option<String>,
    /// From the telemetry.
    pub instruction: Option<String>,
    /// The map it flew on ([`dreamfly_proto::Telemetry::world`]).
    pub world: Option<String>,
    /// The mission's goal, when the edge knew it.
    pub goal: Option<[f64; 3]>,
    /// Every telemetry message, in order.
    pub telemetry: Vec<TelemetryPoint>,
    /// Every decision, in order.
    pub decisions: Vec<RecordedDecision>,
    /// Every command the edge received.
    pub commands: Vec<CommandPoint>,
    /// When each camera frame was taken, ms; frame `i` is `GET .../camera/{i}`.
    pub camera_ms: Vec<u64>,
}

/// Why a flight cannot be listed or shown.
#[derive(Debug, thiserror::Error)]
pub enum FlightsError {
    /// The console has no `recordings` directory configured.
    #[error("this console has no recordings directory (set `recordings` in its config)")]
    NotConfigured,
    /// Not the name of a recording in the directory.
    #[error("{0:?} is not a recording name (<uav>-<episode>.mcap, no path)")]
    BadName(String),
    /// No such file.
    #[error("no recording {0:?}")]
    NotFound(String),
    /// It could not be read.
    #[error("{0}")]
    Unreadable(String),
}

/// The recordings directory and the last flight opened.
#[derive(Default)]
pub struct Flights {
    dir: Option<PathBuf>,
    open: Mutex<Option<(Version, Arc<Opened>)>>,
}

/// A recording as it was when parsed: its name, size and modification time.
type Version = (String, u64, Option<std::time::SystemTime>);

/// A parsed recording: its timeline and its camera frames.
pub struct Opened {
    /// What the browser gets.
    pub timeline: Timeline,
    /// The frames, by index.
    pub camera: Vec<RecordedImage>,
}

/// A plain file name ending `.mcap`: nothing that could name a file outside the directory.
fn checked(name: &str) -> Result<&str, FlightsError> {
    let plain = name.len() <= 255
        && name.ends_with(".mcap")
        && !name.starts_with('.')
        && name.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c));
    if plain { Ok(name) } else { Err(FlightsError::BadName(name.to_string())) }
}

impl Flights {
    /// Recordings in `dir` (`None`: the console shows no past flights).
    pub fn new(dir: Option<PathBuf>) -> Self {
        Flights { dir, open: Mutex::new(None) }
    }

    fn dir(&self) -> Result<&Path, FlightsError> {
        self.dir.as_deref().ok_or(FlightsError::NotConfigured)
    }

    /// The recordings, newest first, at most [`MAX_LISTED`]. A directory not made yet (no
    /// flight recorded) is an empty list.
    pub fn list(&self) -> Result<Vec<FlightFile>, FlightsError> {
        let dir = self.dir()?;
        let entries = match std::fs::read_dir(dir) {
            Ok(e) => e,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
            Err(e) => return Err(FlightsError::Unreadable(format!("{}: {e}", dir.display()))),
        };
        let mut files: Vec<FlightFile> = entries
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                let name = e.file_name().into_string().ok()?;
                checked(&name).ok()?;
                let meta = e.metadata().ok().filter(|m| m.is_file())?;
                let modified_ms = meta
                    .modified()
                    .ok()
                    .and_then(|t| t.duration_since(UNIX_EPOCH).ok())
                    .map_or(0, |d| d.as_millis() as u64);
                Some(FlightFile { name, bytes: meta.len(), modified_ms })
            })
            .collect();
        files.sort_by(|a, b| b.modified_ms.cmp(&a.modified_ms).then_with(|| a.name.cmp(&b.name)));
        files.truncate(MAX_LISTED);
        Ok(files)
    }

    /// The flight `name`, parsed (or the one kept from the last call). Blocking file I/O:
    /// call it off the async runtime.
    pub fn open(&self, name: &str) -> Result<Arc<Opened>, FlightsError> {
        let name = checked(name)?;
        let path = self.dir()?.join(name);
        let meta = std::fs::metadata(&path).ok().filter(|m| m.is_file());
        let Some(meta) = meta else { return Err(FlightsError::NotFound(name.to_string())) };
        let version = (name.to_string(), meta.len(), meta.modified().ok());
        if let Some((kept, opened)) = self.open.lock().unwrap_or_else(|p| p.into_inner()).as_ref()
            && *kept == version
        {
            return Ok(opened.clone());
        }
        let flight = read_flight(&path).map_err(|e| FlightsError::Unreadable(e.to_string()))?;
        let first = flight.telemetry.first();
        let timeline = Timeline {
            name: name.to_string(),
            uav: first.map(|t| t.uav.clone()).unwrap_or_default(),
            episode: first.and_then(|t| t.episode.clone()),
            instruction: first.and_then(|t| t.instruction.clone()),
            world: first.and_then(|t| t.world.clone()),
            goal: flight.telemetry.iter().find_map(|t| t.goal),
            telemetry: flight
                .telemetry
                .iter()
                .map(|t| TelemetryPoint {
                    time_ms: t.time_us / 1000,
                    status: t.status,
                    reason: t.reason.clone(),
                    step: t.step,
                    pose: t.pose,
                })
                .collect(),
            decisions: flight.decisions,
            commands: flight
                .commands
                .iter()
                .map(|c| CommandPoint {
                    time_ms: c.time_us / 1000,
                    operator: c.operator.clone(),
                    command: c.command.name(),
                })
                .collect(),
            camera_ms: flight.camera.iter().map(|c| c.time_ms).collect(),
        };
        let opened = Arc::new(Opened { timeline, camera: flight.camera });
        *self.open.lock().unwrap_or_else(|p| p.into_inner()) = Some((version, opened.clone()));
        Ok(opened)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_plain_recording_names_are_accepted() {
        for ok in ["uav0-demo-0.mcap", "a_b.c-1.mcap"] {
            assert!(checked(ok).is_ok(), "{ok}");
        }
        for bad in ["../x.mcap", "/etc/passwd", "x.mcap/..", "a/b.mcap", ".hidden.mcap", "x.txt", "x y.mcap", ""] {
            assert!(matches!(checked(bad), Err(FlightsError::BadName(_))), "{bad}");
        }
    }

    #[test]
    fn without_a_directory_nothing_is_listed_and_a_missing_one_is_empty() {
        assert!(matches!(Flights::new(None).list(), Err(FlightsError::NotConfigured)));
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(Flights::new(Some(dir.path().join("not-yet"))).list().unwrap(), vec![]);
        std::fs::write(dir.path().join("junk.mcap"), b"not mcap").unwrap();
        std::fs::write(dir.path().join("notes.txt"), b"x").unwrap();
        let f = Flights::new(Some(dir.path().to_path_buf()));
        let listed = f.list().unwrap();
        assert_eq!(listed.iter().map(|f| f.name.as_str()).collect::<Vec<_>>(), ["junk.mcap"]);
        let err = f.open("junk.mcap").err().unwrap().to_string();
        assert!(err.contains("not an MCAP file"), "{err}");
        assert!(matches!(f.open("gone.mcap"), Err(FlightsError::NotFound(_))));
    }
}
