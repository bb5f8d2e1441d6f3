//! `dreamfly demo`: the README's main command.
//!
//! Everything on one machine over real Zenoh: a cloud session on loopback serving the shipped
//! DreamFly checkpoint (router + causal memory + diffusion policy + LiteStop, behind the
//! batcher with the cloud's default settings), and three simulated UAVs, each with its own Zenoh session, flying benchmark routes
//! through the edge loop (deadline, hover fallback, telemetry). It writes each UAV's flown
//! path on a map and prints the metrics table; Ctrl-C lands everything and closes the
//! sessions.

use crate::policy_data;
use anyhow::{Context, Result, anyhow};
use clap::Args;
use dreamfly_cloud::policy::DreamFlyPlanner;
use dreamfly_cloud::serve::batcher::{BatchConfig, Batcher};
use dreamfly_cloud::serve::service::{DecisionPolicy, PlanService};
use dreamfly_cloud::serve::zenoh_server;
use dreamfly_edge::flight::{FlightConfig, Mission};
use dreamfly_edge::sim_vehicle::SimVehicle;
use dreamfly_edge::zenoh_edge::fly_over_zenoh;
use dreamfly_sim::city::{City, Style};
use dreamfly_sim::map::MapImage;
use dreamfly_sim::metrics::Summary;
use dreamfly_sim::render::POLICY_RESOLUTION;
use dreamfly_sim::splits::{self, EnvGroup, SplitSpec};
use std::path::PathBuf;
use std::sync::Arc;

#[derive(Args)]
pub struct DemoArgs {
    /// Where each UAV's map goes.
    #[arg(long, default_value = "out/demo")]
    out_dir: PathBuf,
    #[arg(long, default_value = "models/policy")]
    model: PathBuf,
    #[arg(long, default_value = "models/router")]
    router: PathBuf,
    /// Loopback port of the cloud's Zenoh session.
    #[arg(long, default_value_t = 7460)]
    port: u16,
}

const FLEET: &str = "demo";

pub fn run(a: DemoArgs) -> Result<()> {
    let router = Arc::new(policy_data::router(&a.router)?);
    let planner = DreamFlyPlanner::load(&a.model, router.vocab().clone())
        .map_err(|e| anyhow!("{e} (train it with `dreamfly train policy`)"))?;
    println!(
        "cloud: {} with K = {}, LiteStop {}",
        planner.model_id(),
        planner.model.cfg.k,
        match &planner.litestop {
            Some((_, eta)) => format!("η = {eta}"),
            None => "off (not trained)".into(),
        }
    );
    let dim = router.model().cfg.dim;
    let service = Arc::new(PlanService {
        router,
        memory: policy_data::memory_config()?,
        policy: Arc::new(planner),
        dim,
        max_steps: FlightConfig::default().max_steps,
    });
    // Three routes in calibration-split cities: two big-city ones and the small-city one.
    let spec = SplitSpec {
        name: "demo".into(),
        routes_per_env: 9,
        route_seed: 4,
        envs: vec![
            EnvGroup { style: Style::BigCity, seeds: vec![0, 3] },
            EnvGroup { style: Style::SmallCity, seeds: vec![100] },
        ],
    };
    let data = splits::generate(&spec, &|| {});
    let picks: Vec<_> = spec
        .cities()
        .into_iter()
        .enumerate()
        .filter_map(|(i, c)| {
            let env = splits::env_name(&c);
            // One route per city: low/short, medium/average, high/long (routes cycle the classes).
            data.episodes
                .iter()
                .find(|e| e.env == env && e.image_path.ends_with(&format!("route_{:04}", 4 * i)))
                .cloned()
                .map(|e| (c, e))
        })
        .collect();
    let endpoint = format!("tcp/127.0.0.1:{}", a.port);
    let runtime = tokio::runtime::Runtime::new().context("cannot start the async runtime")?;
    let results = runtime.block_on(async {
        let open = crate::loopback::session;
        let cloud =
            open(vec![endpoint.clone()], vec![]).await.with_context(|| format!("cloud session on {endpoint}"))?;
        let serving = tokio::spawn(zenoh_server::serve(
            cloud.clone(),
            FLEET.into(),
            Batcher::spawn(service, BatchConfig::default()),
        ));
        println!(
            "cloud serving dreamfly/{FLEET}/*/plan on {endpoint}; {} UAVs taking off (Ctrl-C to stop)\n",
            picks.len()
        );
        let mut set = tokio::task::JoinSet::new();
        for (i, (spec, episode)) in picks.into_iter().enumerate() {
            let edge = open(vec![], vec![endpoint.clone()]).await?;
            set.spawn(async move {
                let city = Arc::new(City::generate(spec));
                let mut vehicle =
                    SimVehicle::new(city.clone(), episode.start(), episode.pitch_deg(), POLICY_RESOLUTION);
                let mission = Mission {
                    uav: format!("uav{i}"),
                    episode: format!("demo-{i}"),
                    instruction: episode.instruction.clone(),
                };
                let report = fly_over_zenoh(&edge, FLEET, &mut vehicle, &mission, &FlightConfig::default()).await;
                let _ = edge.close().await;
                (i, city, episode, report)
            });
        }
        let mut out = Vec::new();
        let interrupted = loop {
            tokio::select! {
                r = set.join_next() => match r {
                    Some(r) => out.push(r),
                    None => break false,
                },
                _ = tokio::signal::ctrl_c() => break true,
            }
        };
        if interrupted {
            println!("interrupted: stopping the UAVs and the cloud");
            set.shutdown().await;
        }
        serving.abort();
        cloud.close().await.map_err(|e| anyhow!("zenoh close: {e}"))?;
        anyhow::Ok(out)
    })?;
    let mut metrics = Vec::new();
    let mut results: Vec<_> = results.into_iter().collect::<Result<Vec<_>, _>>().context("a UAV task failed")?;
    if results.is_empty() {
        return Ok(());
    }
    results.sort_by_key(|r| r.0);
    for (i, city, episode, report) in results {
        let report = report.map_err(|e| anyhow!("uav{i}: {e}"))?;
        let m = report.trajectory(episode.goal()).metrics();
        let dir = a.out_dir.join(format!("uav{i}"));
        std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let mut map = MapImage::of_city(&city, 768);
        let path: Vec<[f64; 3]> =
            std::iter::once(report.start.position()).chain(report.poses.iter().map(|p| p.position())).collect();
        map.path(&path, [255, 220, 0]);
        map.start_and_goal(report.start.position(), episode.goal());
        map.save(&dir.join("map.png")).context("cannot write map.png")?;
        let median_ms = {
            let mut l: Vec<f64> = report.latencies.iter().map(|d| d.as_secs_f64() * 1e3).collect();
            l.sort_by(f64::total_cmp);
            l.get(l.len() / 2).copied().unwrap_or(f64::NAN)
        };
        println!(
            "== uav{i}  {}  {} decisions, {} plan requests, {} hover fallbacks, median round trip {median_ms:.1} ms, ended by {:?}",
            episode.image_path,
            report.poses.len(),
            report.requests,
            report.fallbacks.len(),
            report.end
        );
        println!("instruction: {}", episode.instruction);
        println!(
            "NE {:.2} m  success {}  SPL {:.3}  collisions {}  -> {}\n",
            m.ne,
            m.success,
            m.spl,
            m.collisions,
            dir.join("map.png").display()
        );
        metrics.push(m);
    }
    println!("DreamFly over Zenoh, {} UAVs: {}", metrics.len(), Summary::of(&metrics).row());
    Ok(())
}
