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
//! The simulated edges share one [`FrameCache`]: a camera that some UAV rendered before (to the
//! millimetre) gives the same JPEG again without rendering it, so that the edges' CPU (ray casting and JPEG
//! encoding were ≈ 78 % of it) stays out of the cores the cloud is measured on; the hit rate is
//! printed. The simulated edges (their flight loops, the renders they miss) run on a runtime of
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
use dreamfly_edge::late_replies::{LATE_GRACE, Misses};
use dreamfly_edge::sim_vehicle::{FrameCache, SimVehicle};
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
    /// Every this many seconds of the window, SIGKILL the newest cloud instance and start a
    /// new one (the soak: the others, and the bench process, run the whole window). Resident
    /// memory of every process is then sampled every 10 s and printed.
    #[arg(long)]
    restart_every: Option<f64>,
}

/// Frames the simulated edges keep (a 128×128 JPEG is ≈ 9 KB: ≈ 75 MB at most).
const FRAME_CACHE: usize = 8192;

#[derive(Default)]
struct Record {
    latencies_ms: Vec<f64>,
    fallbacks: usize,
    /// Hover fallbacks by cause (the first words of the edge's reason).
    causes: std::collections::BTreeMap<&'static str, usize>,
    /// The first few reasons of no known cause, as the edge gave them.
    other_reasons: Vec<String>,
}

/// What a hover fallback's reason says went wrong.
fn cause(reason: &str) -> &'static str {
    const CAUSES: [(&str, &str); 6] = [
        ("no plan within", "no reply within the deadline"),
        ("no cloud answered", "no instance answered (query ended)"),
        ("reply does not answer", "mismatched reply"),
        ("reply did not decode", "undecodable reply"),
        ("planner refused", "refused by the cloud"),
        ("transport", "transport error"),
    ];
    CAUSES.iter().find(|(prefix, _)| reason.starts_with(prefix)).map_or("other", |(_, c)| c)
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
    if a.clouds == 0 && (a.pin || a.kill_at.is_some() || a.join_at.is_some() || a.restart_every.is_some()) {
        bail!("--pin, --kill-at, --join-at and --restart-every need --clouds");
    }
    if a.restart_every.is_some_and(|s| !(s >= 5.0 && s < a.seconds)) {
        bail!("--restart-every needs 5 s or more, and less than the {} s window", a.seconds);
    }
    if !in_window(a.kill_at) || !in_window(a.join_at) {
        bail!("--kill-at and --join-at are seconds into the {} s window", a.seconds);
    }
    if a.clouds > 0 && a.batching.as_deref().is_some_and(|b| b != "off") {
        bail!("--clouds runs with batching off (the shipped cloud config's)");
    }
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
            let mut planners = Vec::new();
            let mut misses = Misses::default();
            let frames = Arc::new(FrameCache::new(FRAME_CACHE));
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
                    planners.push(planner.clone());
                    let (city, episodes, record) = (city.clone(), episodes.clone(), record.clone());
                    let frames = frames.clone();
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
                                        .with_frame_period(period)
                                        .with_frame_cache(frames.clone());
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
                                        // A veto while hovering re-publishes the hover with the
                                        // envelope's reason: the cloud answered, not a miss.
                                        (FlightStatus::HoverFallback, _)
                                            if t.reason.as_deref().is_some_and(|r| r.starts_with("envelope:")) => {}
                                        (FlightStatus::HoverFallback, _) => {
                                            r.fallbacks += 1;
                                            let reason = t.reason.as_deref().unwrap_or("");
                                            let c = cause(reason);
                                            *r.causes.entry(c).or_default() += 1;
                                            if c == "other" && r.other_reasons.len() < 3 {
                                                r.other_reasons.push(reason.to_string());
                                            }
                                        }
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
                            // Plans past their deadline are watched a grace longer (late, or
                            // lost): closing the session first would lose them.
                            planner.late_replies().settled(LATE_GRACE + Duration::from_secs(1)).await;
                            let _ = edge.close().await;
                        },
                        edges.handle(),
                    );
                }
                let warmed_up = tokio::spawn({
                    let planners = planners.clone();
                    async move {
                        tokio::time::sleep_until(measure_from.into()).await;
                        total(&planners)
                    }
                });
                if let Some(p) = processes.as_mut() {
                    let changes = Changes { kill_at: a.kill_at, join_at: a.join_at, restart_every: a.restart_every };
                    usage = change_clouds(p, &hub, measure_from, stop_at, &changes).await?;
                }
                while set.join_next().await.is_some() {}
                let (end, start) = (total(&planners), warmed_up.await.unwrap_or_default());
                misses = Misses {
                    late: end.late - start.late,
                    dropped: end.dropped - start.dropped,
                    unanswered: end.unanswered - start.unanswered,
                    ..end
                };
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
            let (hits, renders) = frames.hits_and_misses();
            println!(
                "  camera frames: {:.0} % from the shared cache, {renders} rendered",
                100.0 * hits as f64 / (hits + renders).max(1) as f64
            );
            if !r.causes.is_empty() {
                let causes: Vec<String> = r.causes.iter().map(|(c, n)| format!("{n} {c}")).collect();
                println!("  hover fallbacks by cause: {}", causes.join(", "));
            }
            if misses != Misses::default() {
                println!(
                    "  plans past their deadline: {} came late (the slowest of the run {:.0} ms after its decision asked), {} dropped by an instance that went, {} unanswered (no answer within {} s more){}",
                    misses.late,
                    misses.worst_late_ms,
                    misses.dropped,
                    misses.unanswered,
                    LATE_GRACE.as_secs(),
                    if misses.watching > 0 { format!(", {} still unanswered", misses.watching) } else { String::new() }
                );
            }
            for reason in &r.other_reasons {
                println!("  a fallback of no known cause: {reason}");
            }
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

/// The late and lost plans of every planner so far (the slowest late one of them all).
fn total(planners: &[ZenohPlanner]) -> Misses {
    planners.iter().map(|p| p.late_replies().misses()).fold(Misses::default(), |a, m| Misses {
        late: a.late + m.late,
        dropped: a.dropped + m.dropped,
        unanswered: a.unanswered + m.unanswered,
        watching: a.watching + m.watching,
        worst_late_ms: a.worst_late_ms.max(m.worst_late_ms),
    })
}

/// The changes to the cloud instances during the window, in seconds into it.
struct Changes {
    kill_at: Option<f64>,
    join_at: Option<f64>,
    restart_every: Option<f64>,
}

#[derive(Clone, Copy)]
enum Change {
    Kill,
    Join,
    Restart,
}

/// Makes the changes at their times into the window (from `measure_from`), sampling every
/// process's resident memory every 10 s when instances are restarted (printed at the end),
/// and yields each instance's core and plans and CPU seconds over the window (from its start
/// for one that joined; `None` for one killed).
async fn change_clouds(
    p: &mut CloudProcesses,
    hub: &zenoh::Session,
    measure_from: Instant,
    stop_at: Instant,
    changes: &Changes,
) -> Result<Vec<(Option<usize>, Option<(u64, f64)>)>> {
    let window = stop_at.duration_since(measure_from).as_secs_f64();
    let mut events: Vec<(f64, Change)> = changes
        .kill_at
        .map(|t| (t, Change::Kill))
        .into_iter()
        .chain(changes.join_at.map(|t| (t, Change::Join)))
        .collect();
    if let Some(every) = changes.restart_every {
        events.extend((1..).map(|k| k as f64 * every).take_while(|t| *t < window).map(|t| (t, Change::Restart)));
    }
    events.sort_by(|x, y| x.0.total_cmp(&y.0));
    let sample_memory = changes.restart_every.is_some();
    let mut memory: Vec<MemorySample> = Vec::new();
    let mut next_sample = 0.0;
    tokio::time::sleep_until(measure_from.into()).await;
    let before = p.sample();
    let mut events = events.into_iter().peekable();
    loop {
        let next_event = events.peek().map(|e| e.0);
        let at = match (sample_memory, next_event) {
            (true, Some(t)) => t.min(next_sample),
            (true, None) => next_sample,
            (false, Some(t)) => t,
            (false, None) => break,
        };
        if at >= window {
            break;
        }
        tokio::time::sleep_until((measure_from + Duration::from_secs_f64(at)).into()).await;
        if sample_memory && at == next_sample {
            memory.push((at, cloud_processes::rss_mib(std::process::id()).ok(), p.rss_mib()));
            next_sample += 10.0;
            continue;
        }
        let Some((t, change)) = events.next() else { break };
        match change {
            Change::Kill => println!("  killed cloud instance {} at {t:.1} s", p.kill_one()?),
            Change::Join | Change::Restart => {
                if let Change::Restart = change {
                    println!("  killed cloud instance {} at {t:.1} s", p.kill_newest()?);
                }
                let started = Instant::now();
                p.start()?;
                let n = p.running();
                cloud_processes::wait_for(hub, p, n).await?;
                println!("  cloud instance joined at {t:.1} s, serving after {:.1} s", started.elapsed().as_secs_f64());
            }
        }
    }
    tokio::time::sleep_until(stop_at.into()).await;
    let after = p.sample();
    if sample_memory {
        print_memory(&memory);
    }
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

/// One memory sample: seconds into the window, this process's and each instance's MiB.
type MemorySample = (f64, Option<f64>, Vec<Option<f64>>);

/// The memory samples as a table, and for each process sampled at least twice after the first
/// minute (the warm-up) how far its samples there stray from their mean.
fn print_memory(samples: &[MemorySample]) {
    const WARM_UP_S: f64 = 60.0;
    let instances = samples.iter().map(|s| s.2.len()).max().unwrap_or(0);
    let mib = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{v:.0}"));
    println!("  resident memory (MiB) every 10 s: time | bench process (edges, router) | each cloud instance");
    for (t, own, clouds) in samples {
        let clouds: Vec<String> = (0..instances).map(|i| mib(clouds.get(i).copied().flatten())).collect();
        println!("  {t:>5.0} s | {} | {}", mib(*own), clouds.join(" "));
    }
    let stray = |values: Vec<f64>| -> Option<(f64, f64, f64)> {
        (values.len() >= 2).then(|| {
            let mean = values.iter().sum::<f64>() / values.len() as f64;
            let (lo, hi) = values.iter().fold((f64::MAX, f64::MIN), |(lo, hi), x| (lo.min(*x), hi.max(*x)));
            (lo, hi, 100.0 * (hi - mean).max(mean - lo) / mean)
        })
    };
    let late: Vec<_> = samples.iter().filter(|s| s.0 >= WARM_UP_S).collect();
    let report = |what: String, values: Vec<f64>| {
        if let Some((lo, hi, pct)) = stray(values) {
            println!("  after the first minute: {what} {lo:.0}–{hi:.0} MiB, within ±{pct:.1} % of its mean");
        }
    };
    report("bench process".into(), late.iter().filter_map(|s| s.1).collect());
    for i in 0..instances {
        report(format!("cloud instance {i}"), late.iter().filter_map(|x| x.2.get(i).copied().flatten()).collect());
    }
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

    #[test]
    fn every_plan_error_has_its_cause() {
        use dreamfly_proto::{ErrorCode, PlanError};
        let errors = [
            PlanError::Timeout { after_ms: 500 },
            PlanError::NoPlanner { key: "k".into(), after_ms: 0.5 },
            PlanError::Mismatch("asked a, got b".into()),
            PlanError::Rejected { code: ErrorCode::Overloaded, message: "busy".into() },
            PlanError::Transport("closed".into()),
        ];
        for e in errors {
            // As the edge's hover reason says it.
            assert_ne!(cause(&format!("{e} (miss 1 of 5)")), "other", "{e}");
        }
    }
}
