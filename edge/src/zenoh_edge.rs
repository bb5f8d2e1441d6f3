//! One UAV on Zenoh: the flight loop with the Zenoh planner, telemetry published on
//! `dreamfly/<fleet>/<uav>/telemetry` after every request.
//!
//! Telemetry goes through an unbounded channel to a publisher task, so a slow network never
//! delays a hover command; the task drains and ends when the flight does.

use crate::flight::{FlightConfig, FlightError, FlightReport, Mission, fly};
use crate::vehicle::Vehicle;
use crate::zenoh_planner::ZenohPlanner;
use dreamfly_proto::Telemetry;
use dreamfly_proto::keys::{KeyError, Topic, UavKey};
use zenoh::Session;

#[derive(Debug, thiserror::Error)]
pub enum EdgeError {
    #[error("fleet/uav name: {0}")]
    Key(#[from] KeyError),
    #[error(transparent)]
    Flight(#[from] FlightError),
}

/// Flies `mission` with plans from whichever cloud answers on `fleet`.
pub async fn fly_over_zenoh<V: Vehicle>(
    session: &Session,
    fleet: &str,
    vehicle: &mut V,
    mission: &Mission,
    cfg: &FlightConfig,
) -> Result<FlightReport, EdgeError> {
    let key = UavKey::new(fleet, &mission.uav)?.key(Topic::Telemetry);
    let planner = ZenohPlanner { session: session.clone(), fleet: fleet.to_string() };
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<Telemetry>();
    let publisher = {
        let session = session.clone();
        tokio::spawn(async move {
            while let Some(t) = rx.recv().await {
                if let Ok(bytes) = dreamfly_proto::encode(&t) {
                    if let Err(e) = session.put(&key, bytes).await {
                        tracing::debug!("telemetry not published: {e}");
                    }
                }
            }
        })
    };
    let mut publish = move |t| {
        let _ = tx.send(t);
    };
    let report = fly(&planner, vehicle, mission, cfg, &mut publish).await;
    drop(publish); // closes the channel, so the publisher drains and ends
    let _ = publisher.await;
    Ok(report?)
}
