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

    proptest::proptest! {
        /// What arrives on the fleet's keys, valid messages of each topic mutated, in any order
        /// and on any UAV's key: never a panic, and what the console holds still serialises for
        /// the browser.
        #[test]
        fn fuzz_console_ingest(
            sends in proptest::collection::vec((0..4usize, 0..3usize, dreamfly_proto::fuzz::mutations()), 1..12),
        ) {
            let (state, hub) = setup();
            let _rx = hub.subscribe();
            let camera = dreamfly_proto::CameraFrame {
                version: dreamfly_proto::PROTOCOL_VERSION,
                uav: "u0".into(),
                time_us: 1,
                step: 1,
                pose: dreamfly_proto::Pose::default(),
                image: dreamfly_proto::ImagePayload::encode(dreamfly_proto::ImageEncoding::Jpeg, 8, 8, &[7u8; 8 * 8 * 3]).unwrap(),
            };
            let command = dreamfly_proto::OperatorCommand {
                version: dreamfly_proto::PROTOCOL_VERSION,
                id: "c1".into(),
                operator: "alice".into(),
                time_us: 1,
                command: dreamfly_proto::CommandKind::Hover,
            };
            for (topic, uav, changes) in sends {
                let (name, valid) = match topic {
                    0 => ("telemetry", encode(&test_telemetry("u0", 3, FlightStatus::Flying)).unwrap()),
                    1 => ("event", encode(&test_event("u0", 3, 0.4)).unwrap()),
                    2 => ("camera", encode(&camera).unwrap()),
                    _ => ("command", encode(&command).unwrap()),
                };
                let key = format!("dreamfly/f/u{uav}/{name}");
                ingest(&key, &dreamfly_proto::fuzz::apply(&valid, &changes), &state, &hub);
            }
            let s = lock(&state);
            proptest::prop_assert!(serde_json::to_string(&s.summaries()).is_ok());
            for u in ["u0", "u1", "u2"] {
                proptest::prop_assert!(serde_json::to_string(&s.detail(u)).is_ok());
            }
        }
    }
}
