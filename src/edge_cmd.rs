//! `dreamfly edge`: one simulated UAV flies one benchmark route against the cloud over Zenoh.

use crate::config;
use anyhow::{Context, Result, anyhow};
use clap::Args;
use dreamfly_edge::flight::{FlightConfig, Mission};
use dreamfly_edge::sim_vehicle::SimVehicle;
use dreamfly_edge::zenoh_edge::{LinkConfig, fly_over_zenoh};
use dreamfly_proto::keys::UavKey;
use dreamfly_proto::transport::ZenohSettings;
use dreamfly_sim::city::{City, CitySpec, Style};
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
    zenoh: ZenohSettings,
    flight: FlightConfig,
    #[serde(default)]
    link: LinkConfig,
    route: RouteChoice,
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
    };
    let episode = splits::generate(&spec, &|| {}).episodes.into_iter().nth(r.index).context("no such route")?;
    let city = Arc::new(City::generate(CitySpec::new(r.seed, r.style)));
    let zcfg = cfg.zenoh.to_config()?;
    let runtime = tokio::runtime::Runtime::new().context("cannot start the async runtime")?;
    runtime.block_on(async {
        let session = zenoh::open(zcfg).await.map_err(|e| anyhow!("zenoh: {e}"))?;
        let mut vehicle = SimVehicle::new(city, episode.start(), episode.pitch_deg(), POLICY_RESOLUTION);
        let mission = Mission {
            uav: cfg.uav.clone(),
            episode: format!("{}-{}", cfg.uav, episode.image_path.replace('/', "_")),
            instruction: episode.instruction.clone(),
            goal: Some(episode.goal()),
        };
        println!("{} flying {}: {}", cfg.uav, episode.image_path, episode.instruction);
        let report = tokio::select! {
            r = fly_over_zenoh(&session, &cfg.fleet, &mut vehicle, &mission, &cfg.flight, cfg.link) => r?,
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
    }
}
