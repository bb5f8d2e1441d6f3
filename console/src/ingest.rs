//! The Zenoh side: one subscriber on `dreamfly/<fleet>/**`, each sample decoded by its topic
//! and folded into the [`FleetState`]; what does not decode is counted, logged and skipped.

use crate::hub::{Hub, bump};
use crate::state::FleetState;
use dreamfly_proto::keys::{Topic, UavKey};
use dreamfly_proto::{CameraFrame, DecisionEvent, OperatorCommand, Telemetry, decode};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Session;

/// The fleet state as every task holds it. A std `Mutex`, not tokio's: each hold is a short
/// fold or read, never across an await.
pub type Shared = Arc<Mutex<FleetState>>;

/// Locks the state, recovering it if a panicking holder poisoned the lock.
pub fn lock(s: &Shared) -> std::sync::MutexGuard<'_, FleetState> {
    // The state is plain data; a panic elsewhere cannot leave it half-written in a way that
    // matters more than going dark would.
    s.lock().unwrap_or_else(|p| p.into_inner())
}

/// Folds one sample into the state and pushes what changed.
pub fn ingest(key: &str, payload: &[u8], state: &Shared, hub: &Hub) {
    let c = &hub.counters;
    let Ok((uav, topic)) = UavKey::parse(key) else {
        bump(&c.malformed.other, 1);
        return;
    };
    let now = Instant::now();
    let mismatch = |who: &str| who != uav.uav;
    let frames = match topic {
        Topic::Telemetry => match decode::<Telemetry>(payload) {
            Ok(t) if !mismatch(&t.uav) => Ok(lock(state).apply_telemetry(t, now)),
            Ok(t) => Err((&c.malformed.telemetry, format!("telemetry of {} on {key}", t.uav))),
            Err(e) => Err((&c.malformed.telemetry, e.to_string())),
        },
        Topic::Event => match decode::<DecisionEvent>(payload) {
            Ok(e) if !mismatch(&e.uav) => {
                bump(&c.events, 1);
                Ok(lock(state).apply_event(e, now))
            }
            Ok(e) => Err((&c.malformed.event, format!("event of {} on {key}", e.uav))),
            Err(e) => Err((&c.malformed.event, e.to_string())),
        },
        Topic::Camera => match decode::<CameraFrame>(payload) {
            Ok(f) if !mismatch(&f.uav) => Ok(lock(state).apply_camera(f, now)),
            Ok(f) => Err((&c.malformed.camera, format!("camera frame of {} on {key}", f.uav))),
            Err(e) => Err((&c.malformed.camera, e.to_string())),
        },
        // Commands, ours or another console's, go into the UAV's log; the edge's ack answers them.
        Topic::Command => match decode::<OperatorCommand>(payload) {
            Ok(cmd) => Ok(lock(state).apply_command(&uav.uav, cmd)),
            Err(e) => Err((&c.malformed.command, e.to_string())),
        },
        Topic::Plan => Ok(Vec::new()),
    };
    match frames {
        Ok(frames) => hub.publish(frames),
        Err((counter, why)) => {
            bump(counter, 1);
            tracing::warn!(%key, "skipped a malformed {topic} message: {why}");
        }
    }
}

/// Subscribes and ingests until the session closes.
pub async fn run(session: Session, fleet: &str, state: Shared, hub: Hub) -> Result<(), zenoh::Error> {
    let key = dreamfly_proto::keys::fleet_all(fleet)?;
    let sub = session.declare_subscriber(&key).await?;
    tracing::info!(%key, "console subscribed");
    while let Ok(sample) = sub.recv_async().await {
        let payload = sample.payload().to_bytes();
        ingest(sample.key_expr().as_str(), &payload, &state, &hub);
    }
    Ok(())
}

/// Marks silent UAVs OFFLINE, twice a second, forever.
pub async fn sweep(state: Shared, hub: Hub) {
    let mut tick = tokio::time::interval(Duration::from_millis(500));
    loop {
        tick.tick().await;
        let frames = lock(&state).sweep(Instant::now());
        hub.publish(frames);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::state::{Bounds, test_event, test_telemetry};
    use dreamfly_proto::{FlightStatus, encode};

    fn setup() -> (Shared, Hub) {
        let bounds = Bounds { history: 10, path_points: 10, offline_after: Duration::from_secs(5) };
        (Arc::new(Mutex::new(FleetState::new(bounds))), Hub::new(16))
    }

    #[test]
    fn malformed_messages_are_counted_and_never_shown() {
        let (state, hub) = setup();
        let mut rx = hub.subscribe();
        ingest("dreamfly/f/u/telemetry", b"\x93garbage", &state, &hub);
        ingest("dreamfly/f/u/event", &[], &state, &hub);
        ingest("dreamfly/f/u/camera", &encode(&test_telemetry("u", 0, FlightStatus::Flying)).unwrap(), &state, &hub);
        ingest("dreamfly/f/u/nonsense", b"x", &state, &hub);
        // A valid message about another UAV on this UAV's key is also refused.
        ingest("dreamfly/f/u/telemetry", &encode(&test_telemetry("v", 0, FlightStatus::Flying)).unwrap(), &state, &hub);
        let s = hub.counters.snapshot().malformed;
        assert_eq!((s.telemetry, s.event, s.camera, s.other), (2, 1, 1, 1));
        assert!(lock(&state).summaries().is_empty());
        assert!(rx.try_recv().is_err(), "nothing reached the browsers");
        ingest("dreamfly/f/u/event", &encode(&test_event("u", 0, 0.2)).unwrap(), &state, &hub);
        assert_eq!(lock(&state).summaries().len(), 1);
        assert!(rx.try_recv().unwrap().text.contains("\"type\":\"uav\""));
        assert_eq!(hub.counters.snapshot().events, 1);
    }
}
