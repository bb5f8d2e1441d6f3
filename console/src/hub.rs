//! Fan-out from the Zenoh side to every browser, and the console's counters.
//!
//! A `tokio::sync::broadcast` channel is the per-client bounded queue: a browser that falls
//! more than `client_queue` frames behind loses the oldest (its receiver reports how many, and
//! we count them), while the sender never waits, so a slow browser cannot slow ingestion.

use crate::state::Frame;
use serde::Serialize;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use tokio::sync::broadcast;

/// Messages that failed to decode, by topic.
#[derive(Debug, Default)]
pub struct Malformed {
    pub telemetry: AtomicU64,
    pub event: AtomicU64,
    pub camera: AtomicU64,
    pub command: AtomicU64,
    /// Keys that are not `dreamfly/<fleet>/<uav>/<topic>`, and UAVs past the fleet limit.
    pub other: AtomicU64,
}

#[derive(Debug, Default)]
pub struct Counters {
    pub malformed: Malformed,
    pub ws_dropped: AtomicU64,
    pub ws_clients: AtomicU64,
    pub commands_sent: AtomicU64,
    pub unauthorized: AtomicU64,
    pub events: AtomicU64,
}

/// `GET /api/stats`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Stats {
    pub malformed: MalformedStats,
    pub ws_dropped: u64,
    pub ws_clients: u64,
    pub commands_sent: u64,
    pub unauthorized: u64,
    pub events: u64,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct MalformedStats {
    pub telemetry: u64,
    pub event: u64,
    pub camera: u64,
    pub command: u64,
    pub other: u64,
}

fn get(c: &AtomicU64) -> u64 {
    c.load(Ordering::Relaxed)
}

pub fn bump(c: &AtomicU64, by: u64) {
    c.fetch_add(by, Ordering::Relaxed);
}

impl Counters {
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
            events: get(&self.events),
        }
    }
}

#[derive(Clone)]
pub struct Hub {
    tx: broadcast::Sender<Arc<str>>,
    pub counters: Arc<Counters>,
}

impl Hub {
    pub fn new(client_queue: usize) -> Self {
        let (tx, _) = broadcast::channel(client_queue.max(1));
        Hub { tx, counters: Arc::new(Counters::default()) }
    }

    /// Sends frames to every connected browser; never blocks. Frames are serialised once.
    pub fn publish(&self, frames: Vec<Frame>) {
        for f in frames {
            match serde_json::to_string(&f) {
                // An error only means no browser is connected.
                Ok(text) => drop(self.tx.send(Arc::from(text))),
                Err(e) => tracing::error!("frame not serialisable: {e}"),
            }
        }
    }

    pub fn subscribe(&self) -> broadcast::Receiver<Arc<str>> {
        self.tx.subscribe()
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
        for seq in 0..10 {
            hub.publish(vec![Frame::Camera { uav: "u".into(), seq }]);
        }
        match slow.try_recv() {
            Err(TryRecvError::Lagged(n)) => assert_eq!(n, 6),
            other => panic!("expected lag, got {other:?}"),
        }
        let next = slow.try_recv().unwrap();
        assert!(next.contains("\"seq\":6"), "{next}");
    }
}
