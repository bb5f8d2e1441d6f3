//! `dreamfly bench-fleet`: many simulated UAVs against the cloud over Zenoh on loopback.
//!
//! For each fleet size, the cloud and one Zenoh client session per UAV. The cloud is either one
//! session in this process (the shipped policy behind the batcher, batching on or off,
//! `--workers` planning threads), or `--clouds N` instances as `dreamfly cloud` processes
//! ([`cloud_processes`]), one planning worker each, pinned to one core each with `--pin`, all
//! clients of a router in this process; every edge asks the instance its UAV ranks first (the
//! edge's rendezvous hashing), `--kill-at` kills one mid-window and `--join-at` starts one more.
//! Every UAV flies
//! benchmark routes back to back in closed loop (observe → plan → execute) for the measuring
//! window, at `--rate-hz` decisions a second or as fast as it is answered. Reported:
//! decisions/s for the fleet and per UAV, the edge-measured round trip median and p99, hover
//! fallbacks, and the mean batch the cloud formed.
//!
//! The simulated edges (their flight loops, ray casting and JPEG encoding) run on a runtime of
//! their own whose threads have a lower priority (`--edge-nice`): they stand in for the drones'
//! own computers, so they take the cores the cloud leaves idle instead of splitting them with
//! its planning workers, as separate machines would. They still have to keep up: a starved
//! edge asks less often, which the per-UAV rate shows.

mod cloud_processes;

use crate::models::ModelArgs;
use crate::stats::quantile;
use anyhow::{Context, Result, anyhow, bail};
use clap::Args;
use cloud_processes::{CloudProcesses, Usage};
use dreamfly_cloud::serve::batcher::{BatchConfig, Batcher};
use dreamfly_cloud::serve::seal::SnapshotSeal;
use dreamfly_cloud::serve::service::PlanService;
use dreamfly_cloud::serve::zenoh_server;
use dreamfly_edge::flight::{FlightConfig, Mission, fly};
use dreamfly_edge::sim_vehicle::SimVehicle;
use dreamfly_edge::zenoh_planner::ZenohPlanner;
use dreamfly_proto::{FlightStatus, Telemetry};
use dreamfly_sim::city::{City, CitySpec, Style};
use dreamfly_sim::render::POLICY_RESOLUTION;
use dreamfly_sim::splits::{self, EnvGroup, SplitSpec};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

#[derive(Args)]
pub struct BenchFleetArgs {
    #[arg(long, value_delimiter = ',', default_value = "1,8,32,64")]
    uavs: Vec<usize>,
    /// Measuring window per run, seconds (after a 3 s warm-up).
    #[arg(long, default_value_t = 20.0)]
    seconds: f64,
    /// Largest batch when batching is on.
    #[arg(long, default_value_t = 64)]
    max_batch: usize,
    #[command(flatten)]
    models: ModelArgs,
    #[arg(long, default_value_t = 7470)]
    port: u16,
    /// Only this batching mode (`on` or `off`); both when absent.
    #[arg(long)]
    batching: Option<String>,
    /// Planning workers in the cloud (batches planned at once).
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Decisions per second each UAV asks for (its camera's frame rate): a plan request goes out
    /// every 1 / rate s, or at once when the previous answer took longer. 0: as fast as the
    /// answers come (the most demanding load: with every UAV always waiting, the round trip
    /// is the fleet size over the cloud's throughput).
    #[arg(long, default_value_t = 0.0)]
    rate_hz: f64,
    /// Nice value of the simulated edges' threads (0: the cloud's priority; Linux only).
    #[arg(long, default_value_t = 10)]
    edge_nice: i32,
    /// Cloud instances as their own processes (one planning worker each); 0: one cloud in
    /// this process with `--workers` workers.
    #[arg(long, default_value_t = 0)]
    clouds: usize,
    /// Pin cloud instance i to core i (`taskset`), with `--clouds`.
    #[arg(long)]
    pin: bool,
    /// Kill (SIGKILL) one cloud instance this many seconds into the measuring window.
    #[arg(long)]
    kill_at: Option<f64>,
    /// Start one more cloud instance this many seconds into the measuring window.
    #[arg(long)]
    join_at: Option<f64>,
}

#[derive(Default)]
struct Record {
    latencies_ms: Vec<f64>,
    fallbacks: usize,
}

pub fn run(a: BenchFleetArgs) -> Result<()> {
    if a.uavs.is_empty()
        || a.uavs.contains(&0)
        || a.seconds <= 0.0
        || a.workers == 0
        || a.rate_hz.is_nan()
        || a.rate_hz < 0.0
        || !(0..=19).contains(&a.edge_nice)
    {
        bail!(
            "--uavs needs positive fleet sizes, --seconds a positive window, --workers at least 1, --rate-hz ≥ 0 \
             and --edge-nice 0 to 19"
        );
    }
    let in_window = |t: Option<f64>| t.is_none_or(|t| (0.0..a.seconds).contains(&t));
    if a.clouds == 0 && (a.pin || a.kill_at.is_some() || a.join_at.is_some()) {
        bail!("--pin, --kill-at and --join-at need --clouds");
    }
    if !in_window(a.kill_at) || !in_window(a.join_at) {
        bail!("--kill-at and --join-at are seconds into the {} s window", a.seconds);
    }
    if a.clouds > 0 && a.batching.as_deref().is_some_and(|b| b != "off") {
        bail!("--clouds runs with batching off (the shipped cloud config's)");
    }
    crate::compute::set_kernel_threads(a.workers);
    let (router, planner) = a.models.load()?;
    let planner = Arc::new(planner);
    let modes: Vec<bool> = match a.batching.as_deref() {
        None if a.clouds > 0 => vec![false],
        None => vec![false, true],
        Some("on") => vec![true],
        Some("off") => vec![false],
        Some(other) => bail!("--batching {other:?}: expected on or off"),
    };
    let dim = router.model().cfg.dim;
    let spec = SplitSpec {
        name: "fleet".into(),
        routes_per_env: 16,
        route_seed: 9,
        envs: vec![EnvGroup { style: Style::BigCity, seeds: vec![0] }],
        ..Default::default()
    };
    let episodes = splits::generate(&spec, &|| {}).remove(0).episodes;
    let city = Arc::new(City::generate(CitySpec::new(0, Style::BigCity)));
    let runtime = tokio::runtime::Runtime::new().context("cannot start the async runtime")?;
    let nice = a.edge_nice;
    let edges = tokio::runtime::Builder::new_multi_thread()
        .thread_name("sim-edge")
        .on_thread_start(move || lower_thread_priority(nice))
        .enable_all()
        .build()
        .context("cannot start the simulated edges' runtime")?;
    let cloud = match (a.clouds, a.pin) {
        (0, _) => format!("1 in-process, {} workers", a.workers),
        (n, false) => format!("{n} processes"),
        (n, true) => format!("{n} processes, one core each"),
    };
    println!("cloud: {cloud}");
    println!(
        "| UAVs | batching | decisions/s | per UAV | round trip median (ms) | p99 (ms) | hover fallbacks | mean batch |"
    );
    println!("|---:|---|---:|---:|---:|---:|---:|---:|");
    for &n in &a.uavs {
        for &batching in &modes {
            let service = Arc::new(PlanService {
                router: router.clone(),
                memory: crate::models::memory_config()?,
                policy: planner.clone(),
                dim,
                max_steps: 100,
                seal: SnapshotSeal::ephemeral("fleet")?,
            });
            let before = planner.counters();
            let cfg =
                BatchConfig { max_batch: if batching { a.max_batch } else { 1 }, max_wait_ms: 0.0, workers: a.workers };
            let record = Arc::new(Mutex::new(Record::default()));
            let endpoint = format!("tcp/127.0.0.1:{}", a.port);
            let window = Duration::from_secs_f64(a.seconds);
            let period = if a.rate_hz > 0.0 { Duration::from_secs_f64(1.0 / a.rate_hz) } else { Duration::ZERO };
            let mut processes = None;
            let mut usage = Vec::new();
            runtime.block_on(async {
                // In this process: the cloud, listening. As processes: a router they and the edges meet at.
                let hub = crate::loopback::session(vec![endpoint.clone()], vec![]).await?;
                let serving = if a.clouds == 0 {
                    let batcher = Batcher::spawn(service, cfg);
                    Some(tokio::spawn(zenoh_server::serve(hub.clone(), "fleet".into(), batcher)))
                } else {
                    let mut p = CloudProcesses::new(cloud_processes::Spec {
                        endpoint: endpoint.clone(),
                        models: a.models.clone(),
                        pin: a.pin,
                    })?;
                    for _ in 0..a.clouds {
                        p.start()?;
                    }
                    cloud_processes::wait_for(&hub, &mut p, a.clouds).await?;
                    processes = Some(p);
                    None
                };
                tokio::time::sleep(Duration::from_millis(300)).await;
                let start = Instant::now();
                let measure_from = start + Duration::from_secs(3);
                let stop_at = measure_from + window;
                let mut set = tokio::task::JoinSet::new();
                for u in 0..n {
                    let edge = crate::loopback::client(vec![endpoint.clone()]).await?;
                    let planner = ZenohPlanner::new(edge.clone(), "fleet").await?;
                    let (city, episodes, record) = (city.clone(), episodes.clone(), record.clone());
                    set.spawn_on(
                        async move {
                            // Independent UAVs are not in step: spread their frame phases over a period.
                            tokio::time::sleep(period.mul_f64(u as f64 / n as f64)).await;
                            let mut k = u;
                            while Instant::now() < stop_at {
                                let e = &episodes[k % episodes.len()];
                                k += n;
                                let mut vehicle =
                                    SimVehicle::new(city.clone(), e.start(), e.pitch_deg(), POLICY_RESOLUTION)
                                        .with_frame_period(period);
                                let mission = Mission {
                                    uav: format!("u{u}"),
                                    episode: format!("u{u}-{k}"),
                                    instruction: e.instruction.clone(),
                                    goal: None,
                                };
                                let mut on_telemetry = |t: Telemetry| {
                                    let now = Instant::now();
                                    if now < measure_from || now > stop_at {
                                        return;
                                    }
                                    let mut r = record.lock().unwrap_or_else(|p| p.into_inner());
                                    match (t.status, t.last_latency_ms) {
                                        (FlightStatus::HoverFallback, _) => r.fallbacks += 1,
                                        (_, Some(ms)) => r.latencies_ms.push(ms as f64),
                                        _ => {}
                                    }
                                };
                                let flight = FlightConfig::default();
                                let left = stop_at.saturating_duration_since(Instant::now());
                                let _ = tokio::time::timeout(
                                    left,
                                    fly(&planner, &mut vehicle, &mission, &flight, &mut on_telemetry),
                                )
                                .await;
                            }
                            let _ = edge.close().await;
                        },
                        edges.handle(),
                    );
                }
                if let Some(p) = processes.as_mut() {
                    usage = change_clouds(p, &hub, measure_from, stop_at, a.kill_at, a.join_at).await?;
                }
                while set.join_next().await.is_some() {}
                if let Some(serving) = serving {
                    serving.abort();
                }
                hub.close().await.map_err(|e| anyhow!("zenoh close: {e}"))
            })?;
            let after = planner.counters();
            let mut r = record.lock().unwrap_or_else(|p| p.into_inner());
            r.latencies_ms.sort_by(f64::total_cmp);
            let rate = r.latencies_ms.len() as f64 / a.seconds;
            let calls = (after.calls - before.calls).max(1);
            let mean_batch = (after.decisions - before.decisions) as f64 / calls as f64;
            let mean_batch = if a.clouds == 0 { format!("{mean_batch:.1}") } else { "–".into() };
            println!(
                "| {n} | {} | {:.1} | {:.2} | {:.1} | {:.1} | {} | {} |",
                if batching { "on" } else { "off" },
                rate,
                rate / n as f64,
                quantile(&r.latencies_ms, 0.5),
                quantile(&r.latencies_ms, 0.99),
                r.fallbacks,
                mean_batch
            );
            for (i, (core, window)) in usage.iter().enumerate() {
                let core = core.map_or(String::new(), |c| format!(" (core {c})"));
                match window {
                    Some((plans, cpu_s)) => println!(
                        "  cloud instance {i}{core}: {plans} plans, {:.2} cores busy, {:.2} ms CPU per plan",
                        cpu_s / a.seconds,
                        1e3 * cpu_s / (*plans).max(1) as f64
                    ),
                    None => println!("  cloud instance {i}{core}: killed in the window"),
                }
            }
        }
    }
    Ok(())
}

/// Kills one instance and starts one more at their times into the window (from `measure_from`),
/// and yields each instance's core and plans and CPU seconds over the window (from its start
/// for one that joined; `None` for one killed).
async fn change_clouds(
    p: &mut CloudProcesses,
    hub: &zenoh::Session,
    measure_from: Instant,
    stop_at: Instant,
    kill_at: Option<f64>,
    join_at: Option<f64>,
) -> Result<Vec<(Option<usize>, Option<(u64, f64)>)>> {
    let mut events: Vec<(f64, bool)> =
        kill_at.map(|t| (t, true)).into_iter().chain(join_at.map(|t| (t, false))).collect();
    events.sort_by(|x, y| x.0.total_cmp(&y.0));
    tokio::time::sleep_until(measure_from.into()).await;
    let before = p.sample();
    for (t, kill) in events {
        tokio::time::sleep_until((measure_from + Duration::from_secs_f64(t)).into()).await;
        if kill {
            let i = p.kill_one()?;
            println!("  killed cloud instance {i} at {t:.1} s");
        } else {
            let started = Instant::now();
            p.start()?;
            let n = p.running();
            cloud_processes::wait_for(hub, p, n).await?;
            println!("  cloud instance joined at {t:.1} s, serving after {:.1} s", started.elapsed().as_secs_f64());
        }
    }
    tokio::time::sleep_until(stop_at.into()).await;
    let after = p.sample();
    Ok(after
        .into_iter()
        .enumerate()
        .map(|(i, (core, end))| {
            // One that joined in the window counts from its start.
            let start = before.get(i).map_or(Some(Usage { plans: 0, cpu_s: 0.0 }), |b| b.1);
            (core, start.zip(end).map(|(s, e)| (e.plans - s.plans, e.cpu_s - s.cpu_s)))
        })
        .collect())
}

/// Gives the calling thread the nice value `nice` (Linux keeps one per thread).
fn lower_thread_priority(nice: i32) {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: plain system calls on the calling thread's own id; no memory is passed.
        let failed = unsafe {
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            libc::setpriority(libc::PRIO_PROCESS, tid, nice) != 0
        };
        if failed {
            tracing::warn!(
                "cannot set a simulated edge thread's nice value to {nice}: {}",
                std::io::Error::last_os_error()
            );
        }
    }
    #[cfg(not(target_os = "linux"))]
    if nice != 0 {
        tracing::warn!("--edge-nice is Linux only: the simulated edges run at the cloud's priority");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(target_os = "linux")]
    #[test]
    fn the_edge_threads_get_the_nice_value_and_others_keep_theirs() {
        // SAFETY: reads the calling thread's own nice value.
        let nice_here = || unsafe {
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            libc::getpriority(libc::PRIO_PROCESS, tid)
        };
        let before = nice_here();
        let edge = std::thread::spawn(move || {
            // The lowest priority: any thread may lower its own, whatever it started at.
            lower_thread_priority(19);
            nice_here()
        })
        .join()
        .expect("thread");
        assert_eq!((edge, nice_here()), (19, before));
    }
}
