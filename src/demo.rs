//! `dreamfly demo`: the README's main command.
//!
//! Until the policy issue lands there is no trained planner to serve, so the demo says so and
//! flies the expert — replayed by an in-process planner through the real edge loop, hover
//! fallback and all — on three benchmark routes at once, writing each UAV's flown path on a
//! map and printing the metrics table. Zenoh, the cloud and the console join as they land.

use anyhow::{Context, Result};
use clap::Args;
use dreamfly_edge::flight::{FlightConfig, Mission, fly};
use dreamfly_edge::replay::ReplayPlanner;
use dreamfly_edge::sim_vehicle::SimVehicle;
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
}

pub fn run(a: DemoArgs) -> Result<()> {
    println!("planner not trained yet: the DreamFly policy is not in models/; flying the expert instead.\n");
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
    let runtime = tokio::runtime::Runtime::new().context("cannot start the async runtime")?;
    let results = runtime.block_on(async {
        let mut set = tokio::task::JoinSet::new();
        for (i, (spec, episode)) in picks.into_iter().enumerate() {
            set.spawn(async move {
                let city = Arc::new(City::generate(spec));
                let planner = ReplayPlanner::new(episode.actions.clone());
                let mut vehicle =
                    SimVehicle::new(city.clone(), episode.start(), episode.pitch_deg(), POLICY_RESOLUTION);
                let mission = Mission {
                    uav: format!("uav{i}"),
                    episode: format!("demo-{i}"),
                    instruction: episode.instruction.clone(),
                };
                let report = fly(&planner, &mut vehicle, &mission, &FlightConfig::default(), &mut |_| {}).await;
                (i, city, episode, report)
            });
        }
        let mut out = Vec::new();
        while let Some(r) = set.join_next().await {
            out.push(r);
        }
        out
    });
    let mut metrics = Vec::new();
    let mut results: Vec<_> = results.into_iter().collect::<Result<Vec<_>, _>>().context("a UAV task failed")?;
    results.sort_by_key(|r| r.0);
    for (i, city, episode, report) in results {
        let report = report.with_context(|| format!("uav{i}"))?;
        let m = report.trajectory(episode.goal()).metrics();
        let dir = a.out_dir.join(format!("uav{i}"));
        std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let mut map = MapImage::of_city(&city, 768);
        let path: Vec<[f64; 3]> =
            std::iter::once(report.start.position()).chain(report.poses.iter().map(|p| p.position())).collect();
        map.path(&path, [255, 220, 0]);
        map.start_and_goal(report.start.position(), episode.goal());
        map.save(&dir.join("map.png")).context("cannot write map.png")?;
        println!(
            "== uav{i}  {}  {} decisions, {} plan requests, {} hover fallbacks",
            episode.image_path,
            report.poses.len(),
            report.requests,
            report.fallbacks.len()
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
    println!("expert through the edge loop, {} UAVs: {}", metrics.len(), Summary::of(&metrics).row());
    Ok(())
}
