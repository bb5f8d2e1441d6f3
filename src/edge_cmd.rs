//! `dreamfly edge`: one simulated UAV flies one benchmark route against the cloud over Zenoh.

use crate::config;
use anyhow::{Context, Result, anyhow};
use clap::Args;
use dreamfly_edge::flight::{FlightConfig, FlightReport, Mission};
use dreamfly_edge::mavlink::autopilot::{AutopilotConfig, MavlinkVehicle};
use dreamfly_edge::sim_vehicle::SimVehicle;
use dreamfly_edge::vehicle::Vehicle;
use dreamfly_edge::zenoh_edge::{FlightSetup, LinkConfig, fly_over_zenoh};
use dreamfly_proto::keys::UavKey;
use dreamfly_proto::transport::ZenohSettings;
use dreamfly_sim::city::{City, CitySpec, Style};
use dreamfly_sim::metrics::EndReason;
use dreamfly_sim::render::POLICY_RESOLUTION;
use dreamfly_sim::splits::{self, EnvGroup, SplitSpec};
use serde::Deserialize;
use std::path::PathBuf;
use std::sync::Arc;

pub const EDGE_DEFAULT: &str = include_str!("../config/edge.toml");

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct EdgeConfig {
    fleet: String,
    uav: String,
    /// Each flight is recorded into this directory (MCAP); absent: none.
    #[serde(default)]
    recordings: Option<PathBuf>,
    zenoh: ZenohSettings,
    flight: FlightConfig,
    #[serde(default)]
    link: LinkConfig,
    route: RouteChoice,
    /// Fly a MAVLink autopilot (SITL or `dreamfly sim-vehicle`) instead of the simulator;
    /// its home is put at the route's start on the ground (docs/sitl.md).
    #[serde(default)]
    mavlink: Option<AutopilotConfig>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RouteChoice {
    style: Style,
    seed: u64,
    route_seed: u64,
    index: usize,
}

#[derive(Args)]
pub struct EdgeArgs {
    /// Defaults to the embedded config/edge.toml.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override the config's UAV name.
    #[arg(long)]
    uav: Option<String>,
}

pub fn run(a: EdgeArgs) -> Result<()> {
    let mut cfg: EdgeConfig = config::load(a.config.as_deref(), EDGE_DEFAULT, "config/edge.toml (embedded)")?;
    if let Some(envelope) = &cfg.flight.envelope {
        envelope.validate().map_err(|e| anyhow!("[flight.{e}"))?;
    }
    if let Some(u) = a.uav {
        cfg.uav = u;
    }
    UavKey::new(&cfg.fleet, &cfg.uav).map_err(|e| anyhow!("fleet/uav: {e}"))?;
    let r = &cfg.route;
    let spec = SplitSpec {
        name: "edge".into(),
        routes_per_env: r.index + 1,
        route_seed: r.route_seed,
        envs: vec![EnvGroup { style: r.style, seeds: vec![r.seed] }],
        ..Default::default()
    };
    let episode =
        splits::generate(&spec, &|| {}).remove(0).episodes.into_iter().nth(r.index).context("no such route")?;
    let city = Arc::new(City::generate(CitySpec::new(r.seed, r.style)));
    let zcfg = crate::config::zenoh_config("edge", &cfg.zenoh)?;
    let runtime = tokio::runtime::Runtime::new().context("cannot start the async runtime")?;
    runtime.block_on(async {
        let session = zenoh::open(zcfg).await.map_err(|e| anyhow!("zenoh: {e}"))?;
        let mission = Mission {
            uav: cfg.uav.clone(),
            episode: format!("{}-{}", cfg.uav, episode.image_path.replace('/', "_")),
            instruction: episode.instruction.clone(),
            goal: Some(episode.goal()),
        };
        println!("{} flying {}: {}", cfg.uav, episode.image_path, episode.instruction);
        let flight = async {
            match cfg.mavlink.clone() {
                Some(mut ap) => {
                    let start = episode.start();
                    ap.city_origin = [start.x, start.y, 0.0];
                    ap.takeoff_alt_m = start.z;
                    let url = ap.url.clone();
                    let mut v = MavlinkVehicle::connect(ap, city, episode.pitch_deg(), POLICY_RESOLUTION)
                        .await
                        .map_err(|e| anyhow!("MAVLink vehicle at {url}: {e}"))?;
                    v.take_off().await.map_err(|e| anyhow!("take-off: {e}"))?;
                    v.face(start.yaw).await.map_err(|e| anyhow!("turning to the route's heading: {e}"))?;
                    println!("{} airborne over MAVLink ({url}, {:?}), mode {}", cfg.uav, v.firmware(), v.mode());
                    let report = fly(&session, &cfg, &mut v, &mission).await?;
                    // The episode's Stop: the autopilot lands (the simulator just stays put).
                    if matches!(report.end, EndReason::ActionStop | EndReason::LiteStop) {
                        v.land_and_wait().await.map_err(|e| anyhow!("landing after {:?}: {e}", report.end))?;
                        println!("{} landed ({:?})", cfg.uav, v.landed_state());
                    }
                    Ok(report)
                }
                None => {
                    let mut v = SimVehicle::new(city, episode.start(), episode.pitch_deg(), POLICY_RESOLUTION);
                    fly(&session, &cfg, &mut v, &mission).await
                }
            }
        };
        let report = tokio::select! {
            r = flight => r?,
            _ = tokio::signal::ctrl_c() => {
                println!("interrupted");
                return session.close().await.map_err(|e| anyhow!("zenoh close: {e}"));
            }
        };
        let m = report.trajectory(episode.goal()).metrics();
        println!(
            "{}: {:?} after {} decisions, {} requests, {} hover fallbacks; NE {:.1} m, success {}, SPL {:.3}, collisions {}",
            cfg.uav, report.end, report.poses.len(), report.requests, report.fallbacks.len(), m.ne, m.success, m.spl, m.collisions
        );
        session.close().await.map_err(|e| anyhow!("zenoh close: {e}"))
    })
}

async fn fly<V: Vehicle>(session: &zenoh::Session, cfg: &EdgeConfig, v: &mut V, m: &Mission) -> Result<FlightReport> {
    let setup =
        FlightSetup { fleet: &cfg.fleet, flight: &cfg.flight, link: cfg.link, recordings: cfg.recordings.as_deref() };
    Ok(fly_over_zenoh(session, setup, v, m).await?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_config_parses() {
        let c: EdgeConfig = config::parse(EDGE_DEFAULT, "edge.toml").unwrap();
        assert_eq!((c.uav.as_str(), c.flight.deadline_ms, c.route.style), ("uav0", 500, Style::BigCity));
        assert!(c.zenoh.to_config().is_ok());
        let bad = EDGE_DEFAULT.replace("failsafe = \"hover\"", "failsafe = \"panic\"");
        let e = config::parse::<EdgeConfig>(&bad, "edge.toml").unwrap_err().to_string();
        assert!(e.contains("edge.toml") && e.contains("panic"), "{e}");
        let m: EdgeConfig = config::parse(include_str!("../config/edge-mavlink.toml"), "edge-mavlink.toml").unwrap();
        assert_eq!(m.mavlink.map(|a| a.url), Some("udpout:127.0.0.1:14550".to_string()));
        let px4: EdgeConfig = config::parse(include_str!("../config/edge-px4-sih.toml"), "edge-px4-sih.toml").unwrap();
        let px4 = px4.mavlink.unwrap();
        assert_eq!((px4.firmware, px4.position_tolerance_m), (Some(dreamfly_edge::mavlink::Firmware::Px4), Some(0.25)));
        assert_eq!(px4.params.get("MPC_XY_P"), Some(&1.8));
    }
}
