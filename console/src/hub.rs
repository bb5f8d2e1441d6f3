//! Fan-out from the Zenoh side to every browser, and the console's counters.
//!
//! A `tokio::sync::broadcast` channel is the per-client bounded queue: a browser that falls
//! more than `client_queue` frames behind loses the oldest (its receiver reports how many, and
//! we count them), while the sender never waits, so a slow browser cannot slow ingestion.
//!
//! What a browser gets depends on the page it shows ([`Outgoing::route`]): a UAV's decisions,
//! camera notices and summaries go only to browsers watching that UAV, and a fleet page gets
//! every UAV's summary coalesced to the latest per UAV every [`SUMMARY_PERIOD`]; so a fleet
//! page's traffic grows with the fleet at that rate, not with its decisions, and a UAV page's
//! not at all. Alerts go to every browser at once.

use crate::state::Frame;
use serde::Serialize;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::broadcast;

/// How often a browser gets the summaries of UAVs whose page it is not showing (the latest of
/// each): the fleet table's refresh rate.
pub const SUMMARY_PERIOD: Duration = Duration::from_millis(500);

/// Messages that failed to decode, by topic.
#[derive(Debug, Default)]
pub struct Malformed {
    /// On `.../telemetry`.
    pub telemetry: AtomicU64,
    /// On `.../event`.
    pub event: AtomicU64,
    /// On `.../camera`.
    pub camera: AtomicU64,
    /// On `.../command` (another console's, or a forgery).
    pub command: AtomicU64,
    /// Keys that are not `dreamfly/<fleet>/<uav>/<topic>`.
    pub other: AtomicU64,
}

/// The console's health counters, bumped from any task without a lock (relaxed atomics:
/// each is an independent tally, read only for display).
#[derive(Debug, Default)]
pub struct Counters {
    /// Zenoh messages skipped, by topic.
    pub malformed: Malformed,
    /// Frames dropped from slow browsers' queues.
    pub ws_dropped: AtomicU64,
    /// Browsers connected now (the one gauge here; decremented on disconnect).
    pub ws_clients: AtomicU64,
    /// Operator commands published onto Zenoh.
    pub commands_sent: AtomicU64,
    /// Requests and logins refused for want of valid credentials.
    pub unauthorized: AtomicU64,
    /// State-changing requests and WebSocket upgrades refused as started by another origin.
    pub forbidden_origin: AtomicU64,
    /// Requests refused because their address sent too many wrong credentials.
    pub throttled: AtomicU64,
    /// Decision events ingested.
    pub events: AtomicU64,
}

/// `GET /api/stats`: a plain copy of [`Counters`], for JSON.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Stats {
    /// See [`Counters::malformed`].
    pub malformed: MalformedStats,
    /// See [`Counters::ws_dropped`].
    pub ws_dropped: u64,
    /// See [`Counters::ws_clients`].
    pub ws_clients: u64,
    /// See [`Counters::commands_sent`].
    pub commands_sent: u64,
    /// See [`Counters::unauthorized`].
    pub unauthorized: u64,
    /// See [`Counters::forbidden_origin`].
    pub forbidden_origin: u64,
    /// See [`Counters::throttled`].
    pub throttled: u64,
    /// See [`Counters::events`].
    pub events: u64,
}

/// A plain copy of [`Malformed`], for JSON.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct MalformedStats {
    /// See [`Malformed::telemetry`].
    pub telemetry: u64,
    /// See [`Malformed::event`].
    pub event: u64,
    /// See [`Malformed::camera`].
    pub camera: u64,
    /// See [`Malformed::command`].
    pub command: u64,
    /// See [`Malformed::other`].
    pub other: u64,
}

fn get(c: &AtomicU64) -> u64 {
    c.load(Ordering::Relaxed)
}

/// Adds `by` to a counter.
pub fn bump(c: &AtomicU64, by: u64) {
    c.fetch_add(by, Ordering::Relaxed);
}

impl Counters {
    /// Reads every counter. Not one atomic instant: counters bumped meanwhile may disagree by
    /// a few, which a display does not mind.
    pub fn snapshot(&self) -> Stats {
        let m = &self.malformed;
        Stats {
            malformed: MalformedStats {
                telemetry: get(&m.telemetry),
                event: get(&m.event),
                camera: get(&m.camera),
                command: get(&m.command),
                other: get(&m.other),
            },
            ws_dropped: get(&self.ws_dropped),
            ws_clients: get(&self.ws_clients),
            commands_sent: get(&self.commands_sent),
            unauthorized: get(&self.unauthorized),
            forbidden_origin: get(&self.forbidden_origin),
            throttled: get(&self.throttled),
            events: get(&self.events),
        }
    }
}

/// The one sender of browser frames, and the counters. Cloning is shallow: clones share the
/// channel and the counters.
#[derive(Clone)]
pub struct Hub {
    tx: broadcast::Sender<Outgoing>,
    /// Shared with every clone, and read by `GET /api/stats`.
    pub counters: Arc<Counters>,
    /// How many browsers show each UAV's page: a decision nobody watches is not even
    /// serialised (at 64 UAVs that was most of the console's work).
    watched: Arc<Mutex<HashMap<String, usize>>>,
}

/// One browser's claim on a UAV's page; dropping it (the page changes, the socket closes)
/// releases it.
pub struct Watching {
    watched: Arc<Mutex<HashMap<String, usize>>>,
    uav: String,
}

impl Drop for Watching {
    fn drop(&mut self) {
        let mut w = self.watched.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(n) = w.get_mut(&self.uav) {
            *n -= 1;
            if *n == 0 {
                w.remove(&self.uav);
            }
        }
    }
}

impl Hub {
    /// A hub whose browsers may each fall `client_queue` frames behind (at least 1) before
    /// they lose the oldest.
    pub fn new(client_queue: usize) -> Self {
        let (tx, _) = broadcast::channel(client_queue.max(1));
        Hub { tx, counters: Arc::new(Counters::default()), watched: Arc::default() }
    }

    /// Records that a browser shows `uav`'s page until the returned claim is dropped.
    pub fn watch(&self, uav: &str) -> Watching {
        *self.watched.lock().unwrap_or_else(|p| p.into_inner()).entry(uav.to_string()).or_insert(0) += 1;
        Watching { watched: self.watched.clone(), uav: uav.to_string() }
    }

    fn is_watched(&self, uav: &str) -> bool {
        self.watched.lock().unwrap_or_else(|p| p.into_inner()).contains_key(uav)
    }

    /// Sends frames to the connected browsers; never blocks. Frames are serialised once, and
    /// a UAV's decisions and camera notices only while some browser watches it.
    pub fn publish(&self, frames: Vec<Frame>) {
        for f in frames {
            let about = match &f {
                Frame::Event { uav, .. } | Frame::Camera { uav, .. } => {
                    if !self.is_watched(uav) {
                        continue;
                    }
                    Some((Arc::from(uav.as_str()), true))
                }
                Frame::Uav { summary } => Some((Arc::from(summary.uav.as_str()), false)),
                _ => None,
            };
            match serde_json::to_string(&f) {
                // An error only means no browser is connected.
                Ok(text) => drop(self.tx.send(Outgoing { about, text: Arc::from(text) })),
                Err(e) => tracing::error!("frame not serialisable: {e}"),
            }
        }
    }

    /// A new browser's queue: it receives frames published from now on.
    pub fn subscribe(&self) -> broadcast::Receiver<Outgoing> {
        self.tx.subscribe()
    }
}

/// One frame on its way to the browsers, as JSON text.
#[derive(Debug, Clone)]
pub struct Outgoing {
    /// The UAV it is about, and whether it is detail (a decision or camera notice) rather than
    /// its summary; `None` for frames about no UAV.
    about: Option<(Arc<str>, bool)>,
    /// The frame.
    pub text: Arc<str>,
}

/// What a browser does with an [`Outgoing`] frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Route {
    /// Send it now.
    Now,
    /// Keep it as this UAV's latest summary, sent at the next [`SUMMARY_PERIOD`] tick.
    Coalesce(Arc<str>),
    /// Not for this browser.
    Skip,
}

impl Outgoing {
    /// Where it goes for a browser showing `watching`'s page (`None`: the fleet page). A UAV's
    /// page shows no other UAV, so it gets no other UAV's summary either (the browser fetches
    /// the fleet again when it goes back to the fleet page).
    pub fn route(&self, watching: Option<&str>) -> Route {
        match (&self.about, watching) {
            (None, _) => Route::Now,
            (Some((uav, _)), Some(w)) if w == &**uav => Route::Now,
            (Some(_), Some(_)) | (Some((_, true)), None) => Route::Skip,
            (Some((uav, false)), None) => Route::Coalesce(uav.clone()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::sync::broadcast::error::TryRecvError;

    #[test]
    fn a_slow_receiver_loses_the_oldest_and_learns_how_many() {
        let hub = Hub::new(4);
        let mut slow = hub.subscribe();
        let _watching = hub.watch("u");
        for seq in 0..10 {
            hub.publish(vec![Frame::Camera { uav: "u".into(), seq }]);
        }
        match slow.try_recv() {
            Err(TryRecvError::Lagged(n)) => assert_eq!(n, 6),
            other => panic!("expected lag, got {other:?}"),
        }
        let next = slow.try_recv().unwrap();
        assert!(next.text.contains("\"seq\":6"), "{}", next.text);
    }

    #[test]
    fn a_uavs_details_go_to_its_watchers_and_other_summaries_are_coalesced() {
        use crate::state::{Bounds, FleetState, test_telemetry};
        let hub = Hub::new(8);
        let mut rx = hub.subscribe();
        hub.publish(vec![Frame::Camera { uav: "u0".into(), seq: 1 }]);
        assert!(rx.try_recv().is_err(), "nobody watches u0: not even serialised");
        let watching = hub.watch("u1");
        hub.publish(vec![Frame::Camera { uav: "u1".into(), seq: 1 }, Frame::Lagged { dropped: 2 }]);
        let bounds = Bounds { history: 10, path_points: 10, offline_after: Duration::from_secs(5) };
        let state = std::sync::Arc::new(std::sync::Mutex::new(FleetState::new(bounds)));
        let telemetry = dreamfly_proto::encode(&test_telemetry("u1", 0, dreamfly_proto::FlightStatus::Flying)).unwrap();
        crate::ingest::ingest("dreamfly/f/u1/telemetry", &telemetry, &state, &hub);
        let camera = rx.try_recv().unwrap();
        assert_eq!(camera.route(Some("u1")), Route::Now);
        assert_eq!((camera.route(Some("u2")), camera.route(None)), (Route::Skip, Route::Skip));
        let lagged = rx.try_recv().unwrap();
        assert_eq!((lagged.route(None), lagged.route(Some("u2"))), (Route::Now, Route::Now));
        let summary = rx.try_recv().unwrap();
        assert_eq!(summary.route(Some("u1")), Route::Now);
        assert_eq!(summary.route(None), Route::Coalesce("u1".into()));
        assert_eq!(summary.route(Some("u2")), Route::Skip, "another UAV's page does not show u1");
        drop(watching);
        hub.publish(vec![Frame::Camera { uav: "u1".into(), seq: 2 }]);
        assert!(rx.try_recv().is_err(), "u1's last watcher left");
    }
}
