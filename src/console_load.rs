//! `dreamfly console-load`: a synthetic fleet for load-testing the console. N made-up UAVs
//! (`load-000`...) publish telemetry and a decision event each per tick on a fleet, as real
//! edges and the cloud would, with 16 memory slots and a random-walk pose. Nothing plans or
//! flies: it exercises only what the console sees.

use anyhow::{Context, Result, anyhow};
use clap::Args;
use dreamfly_proto::keys::{Topic, UavKey};
use dreamfly_proto::{
    Action, DecisionEvent, FlightStatus, PROTOCOL_VERSION, Pose, SlotSummary, Telemetry, Termination, Timing, encode,
    now_us,
};
use rand::{Rng, SeedableRng};
use std::time::Duration;

#[derive(Args)]
pub struct ConsoleLoadArgs {
    /// Zenoh endpoint to connect to (the cloud's or a router's).
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    connect: String,
    #[arg(long, default_value = "fleet0")]
    fleet: String,
    #[arg(long, default_value_t = 64)]
    uavs: usize,
    /// Decisions per second per UAV.
    #[arg(long, default_value_t = 4.0)]
    rate: f64,
    /// Stop after this many seconds (0: until Ctrl-C).
    #[arg(long, default_value_t = 0)]
    seconds: u64,
}

fn messages(uav: &str, step: u32, pose: Pose, rng: &mut impl Rng) -> (Telemetry, DecisionEvent) {
    let chunk: Vec<Action> = (0..4).map(|_| Action::ALL[rng.random_range(1..Action::COUNT)]).collect();
    let memory = (0..16u8)
        .map(|i| SlotSummary {
            index: i,
            valid: u32::from(i) < step.min(16),
            has_prototype: i % 3 == 0,
            age: u32::from(i),
            source_step: step.saturating_sub(u32::from(i)),
            bbox: [0.2, 0.2, 0.6, 0.6],
            utility: 0.5,
            crop: None,
        })
        .collect();
    let event = DecisionEvent {
        version: PROTOCOL_VERSION,
        uav: uav.into(),
        episode: format!("{uav}-load"),
        step,
        time_us: now_us(),
        instruction: "synthetic load: fly in circles".into(),
        pose,
        action: chunk[0],
        chunk,
        p_stop: rng.random_range(0.0..0.3),
        threshold: 0.8,
        termination: Termination::None,
        memory,
        timing: Timing { total_ms: 30.0, sampler_ms: 25.0, router_ms: 3.0, batch_size: 1, ..Timing::default() },
        model_id: "console-load".into(),
    };
    let telemetry = Telemetry {
        version: PROTOCOL_VERSION,
        uav: uav.into(),
        time_us: now_us(),
        seq: u64::from(step),
        status: FlightStatus::Flying,
        reason: None,
        pose,
        mode: "synthetic".into(),
        episode: Some(event.episode.clone()),
        step: step + 1,
        instruction: Some(event.instruction.clone()),
        last_latency_ms: Some(35.0),
        consecutive_misses: 0,
        collisions: 0,
        ack: None,
        notices: Vec::new(),
        world: None,
        battery: None,
        goal: Some([0.0, 0.0, 30.0]),
    };
    (telemetry, event)
}

pub fn run(a: ConsoleLoadArgs) -> Result<()> {
    let keys: Vec<UavKey> = (0..a.uavs)
        .map(|i| UavKey::new(&a.fleet, &format!("load-{i:03}")))
        .collect::<Result<_, _>>()
        .map_err(|e| anyhow!("fleet: {e}"))?;
    if !(a.rate.is_finite() && a.rate > 0.0) {
        anyhow::bail!("--rate {} is not a positive number", a.rate);
    }
    let runtime = tokio::runtime::Runtime::new().context("cannot start the async runtime")?;
    runtime.block_on(async {
        let session = crate::loopback::session(vec![], vec![a.connect.clone()]).await?;
        println!("{} synthetic UAVs on dreamfly/{}/load-*, {} decisions/s each", a.uavs, a.fleet, a.rate);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let mut poses: Vec<Pose> = (0..a.uavs).map(|i| Pose::new(i as f64 * 5.0, 0.0, 30.0, 0.0)).collect();
        let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / a.rate));
        let started = std::time::Instant::now();
        let mut step = 0u32;
        loop {
            tokio::select! {
                _ = tick.tick() => {}
                _ = tokio::signal::ctrl_c() => break,
            }
            if a.seconds > 0 && started.elapsed() >= Duration::from_secs(a.seconds) {
                break;
            }
            for (k, pose) in keys.iter().zip(poses.iter_mut()) {
                *pose = Pose::new(pose.x + pose.yaw.cos() * 3.0, pose.y + pose.yaw.sin() * 3.0, pose.z, pose.yaw + 0.2);
                let (t, e) = messages(&k.uav, step, *pose, &mut rng);
                for (topic, bytes) in [(Topic::Event, encode(&e)), (Topic::Telemetry, encode(&t))] {
                    let bytes = bytes.map_err(|e| anyhow!("{e}"))?;
                    session.put(k.key(topic), bytes).await.map_err(|e| anyhow!("zenoh: {e}"))?;
                }
            }
            step += 1;
        }
        session.close().await.map_err(|e| anyhow!("zenoh close: {e}"))
    })
}
