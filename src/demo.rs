//! `dreamfly demo`: the README's main command.
//!
//! Everything on one machine over real Zenoh: a cloud session on loopback serving the shipped
//! DreamFly checkpoint (router + causal memory + diffusion policy + LiteStop, behind the
//! batcher with the cloud's default settings), and three simulated UAVs, each with its own Zenoh session, flying benchmark routes
//! through the edge loop (deadline, hover fallback, telemetry, camera, operator commands), and the
//! operator console on http://127.0.0.1:8080/ with a fresh login token. It writes each UAV's
//! flown path on a map and prints the metrics table; with `--keep-open` the UAVs then take new
//! missions from the console until Ctrl-C. Ctrl-C stops everything and closes the sessions.

use crate::models::ModelArgs;
use anyhow::{Context, Result, anyhow};
use clap::Args;
use dreamfly_cloud::serve::batcher::{BatchConfig, Batcher};
use dreamfly_cloud::serve::seal::SnapshotSeal;
use dreamfly_cloud::serve::service::{DecisionPolicy, PlanService};
use dreamfly_cloud::serve::zenoh_server;
use dreamfly_console::config::{ConsoleConfig, OperatorConfig, random_token};
use dreamfly_edge::flight::{FlightConfig, FlightReport, Mission};
use dreamfly_edge::sim_vehicle::SimVehicle;
use dreamfly_edge::zenoh_edge::{FlightSetup, LinkConfig, serve_missions};
use dreamfly_sim::city::{City, Style};
use dreamfly_sim::dataset::Episode;
use dreamfly_sim::map::MapImage;
use dreamfly_sim::metrics::Summary;
use dreamfly_sim::render::POLICY_RESOLUTION;
use dreamfly_sim::splits::{self, EnvGroup, SplitSpec};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

#[derive(Args)]
pub struct DemoArgs {
    /// Where each UAV's map goes, and each flight's recording (`recordings/`, MCAP).
    #[arg(long, default_value = "out/demo")]
    out_dir: PathBuf,
    #[command(flatten)]
    models: ModelArgs,
    /// Loopback port of the cloud's Zenoh session.
    #[arg(long, default_value_t = 7460)]
    port: u16,
    /// The console's HTTP port on 127.0.0.1; 0 runs no console.
    #[arg(long, default_value_t = 8080)]
    console_port: u16,
    /// The console's login token (default: a fresh random one, printed).
    #[arg(long)]
    token: Option<String>,
    /// Wall time each simulated action takes, so the flight can be watched (0: as fast as it plans).
    #[arg(long, default_value_t = 250)]
    pace_ms: u64,
    /// After the episodes, keep the console and the UAVs up (they take new missions) until Ctrl-C.
    #[arg(long)]
    keep_open: bool,
}

const FLEET: &str = "demo";

pub fn run(a: DemoArgs) -> Result<()> {
    let (router, planner) = a.models.load()?;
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
        memory: crate::models::memory_config()?,
        policy: Arc::new(planner),
        dim,
        max_steps: FlightConfig::default().max_steps,
        seal: SnapshotSeal::ephemeral(FLEET)?,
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
        ..Default::default()
    };
    let data = splits::generate(&spec, &|| {}).remove(0);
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
    let token = match a.token.clone() {
        Some(t) => t,
        None => random_token().map_err(|e| anyhow!("no randomness for the console token: {e}"))?,
    };
    let pace = Duration::from_millis(a.pace_ms);
    let routes: Vec<(Arc<City>, Episode)> =
        picks.into_iter().map(|(spec, episode)| (Arc::new(City::generate(spec)), episode)).collect();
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
        let console = match a.console_port {
            0 => None,
            port => Some(start_console(&endpoint, port, &token, &a.out_dir, &routes).await?),
        };
        println!("cloud serving dreamfly/{FLEET}/*/plan on {endpoint}");
        if let Some(c) = &console {
            println!("console: {}  (log in with token {token})", c.url);
        }
        println!("{} UAVs taking off (Ctrl-C to stop)\n", routes.len());
        let (done_tx, mut done) = tokio::sync::mpsc::unbounded_channel();
        let mut set = tokio::task::JoinSet::new();
        let mut edges = Vec::new();
        for (i, (city, episode)) in routes.iter().enumerate() {
            let edge = open(vec![], vec![endpoint.clone()]).await?;
            edges.push(edge.clone());
            let mut vehicle =
                SimVehicle::new(city.clone(), episode.start(), episode.pitch_deg(), POLICY_RESOLUTION).with_pace(pace);
            let mission = Mission {
                uav: format!("uav{i}"),
                episode: format!("demo-{i}"),
                instruction: episode.instruction.clone(),
                goal: Some(episode.goal()),
            };
            let done_tx = done_tx.clone();
            let recordings = a.out_dir.join("recordings");
            set.spawn(async move {
                let mut first = true;
                let mut on_report = |m: &Mission, r: FlightReport| {
                    if std::mem::take(&mut first) {
                        let _ = done_tx.send((i, r));
                    } else {
                        println!("{}: {} ended by {:?} after {} decisions", m.uav, m.episode, r.end, r.poses.len());
                    }
                };
                let flight = FlightConfig::default();
                let setup = FlightSetup {
                    fleet: FLEET,
                    flight: &flight,
                    link: LinkConfig::default(),
                    recordings: Some(&recordings),
                };
                let served = serve_missions(&edge, setup, &mut vehicle, mission, &mut on_report).await;
                if let Err(e) = served {
                    tracing::error!("uav{i}: {e}");
                }
            });
        }
        drop(done_tx);
        let mut out = Vec::new();
        let mut interrupted = false;
        while out.len() < routes.len() {
            tokio::select! {
                r = done.recv() => match r {
                    Some(r) => out.push(r),
                    None => break,
                },
                _ = tokio::signal::ctrl_c() => { interrupted = true; break }
            }
        }
        if !interrupted && a.keep_open {
            print_results(&a, &routes, std::mem::take(&mut out))?;
            println!("the UAVs take new missions from the console; Ctrl-C to stop");
            let _ = tokio::signal::ctrl_c().await;
        }
        println!("stopping the UAVs, the console and the cloud");
        set.shutdown().await;
        if let Some(c) = console {
            c.stop().await;
        }
        for e in edges {
            let _ = e.close().await;
        }
        serving.abort();
        cloud.close().await.map_err(|e| anyhow!("zenoh close: {e}"))?;
        anyhow::Ok(out)
    })?;
    print_results(&a, &routes, results)
}

/// A running console: its URL, and how to stop it.
struct RunningConsole {
    url: String,
    stop: tokio::sync::oneshot::Sender<()>,
    task: tokio::task::JoinHandle<()>,
    session: zenoh::Session,
}

impl RunningConsole {
    async fn stop(self) {
        let _ = self.stop.send(());
        let _ = self.task.await;
        let _ = self.session.close().await;
    }
}

/// The console, with the past flights the UAVs record into `out/recordings` and a top-down map
/// of each city flown (`out/maps`).
async fn start_console(
    endpoint: &str,
    port: u16,
    token: &str,
    out: &std::path::Path,
    routes: &[(Arc<City>, Episode)],
) -> Result<RunningConsole> {
    let maps = out.join("maps");
    for (city, _) in routes {
        let world = dreamfly_sim::splits::env_name(&city.spec);
        MapImage::of_city(city, 512)
            .save_for_console(&maps, &world)
            .with_context(|| format!("cannot write the map of {world} into {}", maps.display()))?;
    }
    let session = crate::loopback::session(vec![], vec![endpoint.to_string()]).await?;
    let mut cfg = ConsoleConfig::new(FLEET, OperatorConfig { name: "operator".into(), token: token.into() });
    cfg.recordings = Some(out.join("recordings"));
    cfg.maps = Some(maps);
    let app = dreamfly_console::App::new(&cfg, session.clone())?;
    let addr = format!("127.0.0.1:{port}");
    let listener =
        tokio::net::TcpListener::bind(&addr).await.with_context(|| format!("console cannot listen on {addr}"))?;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let task = tokio::spawn(async move {
        let shutdown = async {
            let _ = stopped.await;
        };
        if let Err(e) = dreamfly_console::serve(app, listener, shutdown).await {
            tracing::error!("console: {e}");
        }
    });
    Ok(RunningConsole { url: format!("http://{addr}/"), stop, task, session })
}

fn print_results(a: &DemoArgs, routes: &[(Arc<City>, Episode)], mut results: Vec<(usize, FlightReport)>) -> Result<()> {
    if results.is_empty() {
        return Ok(());
    }
    let mut metrics = Vec::new();
    results.sort_by_key(|r| r.0);
    for (i, report) in results {
        let (city, episode) = &routes[i];
        let m = report.trajectory(episode.goal()).metrics();
        let dir = a.out_dir.join(format!("uav{i}"));
        std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let mut map = MapImage::of_city(city, 768);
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
