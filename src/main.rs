//! `dreamfly`: one binary for every DreamFly process and job.
//!
//! The product's commands come first (demo, cloud, edge, console, the simulator, datagen, the
//! MAVLink tools, the benchmarks); each lives in its own module and is a thin shell over the
//! crates: argument parsing and printing here, the work in them. Research (training,
//! evaluation, DAgger) is one subcommand, `dreamfly lab`, implemented by `dreamfly-lab`.

mod bench_fleet;
mod bench_policy;
mod bench_zenoh;
mod cloud_cmd;
mod compute;
mod config;
mod console_cmd;
mod console_load;
mod datagen;
mod demo;
mod edge_cmd;
mod hub_acl;
mod loopback;
mod mavlink_cmd;
mod models;
mod replay_cmd;
mod router_cmd;
mod sim_cmd;
mod sim_vehicle_cmd;
mod stats;

use anyhow::Result;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "dreamfly", version, about = "Fly UAVs by natural-language instruction (DreamFly)")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the whole system on the embedded defaults: cloud, three simulated UAVs, the console.
    Demo(demo::DemoArgs),
    /// The plan service on Zenoh (memory + the configured policy).
    Cloud(cloud_cmd::CloudArgs),
    /// The operator console: the fleet live in the browser, operator commands.
    Console(console_cmd::ConsoleArgs),
    /// A Zenoh router from a zenohd-format config (auth, ACL), for sites without zenohd.
    Router(router_cmd::RouterArgs),
    /// The access control of a fleet's hub from its users file: every edge user may publish only
    /// under its own UAV's keys.
    HubAcl(hub_acl::HubAclArgs),
    /// A synthetic fleet of N UAVs publishing telemetry and decisions, to load-test the console.
    ConsoleLoad(console_load::ConsoleLoadArgs),
    /// One simulated UAV flying a benchmark route against the cloud over Zenoh.
    Edge(edge_cmd::EdgeArgs),
    /// What Zenoh adds to a plan request on loopback, against the same planner in-process.
    BenchZenoh(bench_zenoh::BenchZenohArgs),
    /// What one DreamFly decision costs: batch 1 latency, forwards, batch-16 throughput.
    BenchPolicy(bench_policy::BenchPolicyArgs),
    /// Many simulated UAVs against the cloud over Zenoh: decisions/s and latency, batching on/off,
    /// one cloud or several instances.
    BenchFleet(bench_fleet::BenchFleetArgs),
    /// Re-plan a recorded flight (MCAP) and report every decision that differs from the recording.
    Replay(replay_cmd::ReplayArgs),
    /// A MAVLink multicopter with ArduCopter GUIDED semantics, for the MAVLink edge backend.
    SimVehicle(sim_vehicle_cmd::SimVehicleArgs),
    /// Check a MAVLink autopilot: connect, GUIDED, arm, take off, move, turn, climb, hover, land.
    MavlinkPreflight(mavlink_cmd::PreflightArgs),
    /// The built-in simulator: render, map, fly the expert, benchmark.
    #[command(subcommand)]
    Sim(sim_cmd::SimCommand),
    /// Generate the benchmark splits in OpenFly's annotation format.
    Datagen(datagen::DatagenArgs),
    /// Validate a dataset split and replay its expert actions.
    Check(datagen::CheckArgs),
    /// Research: train, evaluate, DAgger, fits and memory studies (the `dreamfly-lab` crate).
    #[command(subcommand)]
    Lab(dreamfly_lab::cli::LabCommand),
}

/// Keeps the networks' buffers in the heap. candle allocates a fresh buffer for every tensor
/// op, megabytes each at batch 16 and up; glibc's malloc maps blocks that large from the kernel
/// and unmaps them on free, so every op paid its page faults again (the kernel took a third of
/// `bench-policy`'s time). With both thresholds raised a freed buffer serves the next op: one
/// full forward at batch 16 went from 116–125 to 76–80 ms (docs/benchmarks.md, `bench-policy`).
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets the allocator's tunables; it is called before any thread starts.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 256 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 512 << 20);
    }
}

fn main() {
    keep_freed_memory();
    let cli = Cli::parse();
    // A router (the fleet's hub) logs every connection it accepts, with the peer's address (Zenoh's
    // TCP and TLS links), every refused login (bad password, unknown user, no credentials) and
    // every session it admits: Zenoh says these only at debug.
    let default_filter = match cli.command {
        Command::Router(_) => {
            "info,zenoh=warn,zenoh_link_tcp::unicast=debug,zenoh_link_tls::unicast=debug,zenoh_transport::unicast::establishment::accept=debug"
        }
        _ => "info,zenoh=warn",
    };
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| default_filter.into()),
        )
        .with_writer(std::io::stderr)
        .init();
    // What plans runs its kernels on its planning threads alone; what trains uses every core.
    match cli.command {
        Command::Lab(_) | Command::Datagen(_) | Command::Check(_) | Command::Sim(_) => {
            compute::kernel_thread_per_core()
        }
        _ => compute::plan_on_one_kernel_thread(),
    }
    let result: Result<()> = match cli.command {
        Command::Demo(a) => demo::run(a),
        Command::Cloud(a) => cloud_cmd::run(a),
        Command::BenchZenoh(a) => bench_zenoh::run(a),
        Command::BenchPolicy(a) => bench_policy::run(a),
        Command::BenchFleet(a) => bench_fleet::run(a),
        Command::Replay(a) => replay_cmd::run(a),
        Command::Edge(a) => edge_cmd::run(a),
        Command::Console(a) => console_cmd::run(a),
        Command::ConsoleLoad(a) => console_load::run(a),
        Command::Router(a) => router_cmd::run(a),
        Command::HubAcl(a) => hub_acl::run(a),
        Command::Sim(c) => sim_cmd::run(c),
        Command::SimVehicle(a) => sim_vehicle_cmd::run(a),
        Command::MavlinkPreflight(a) => mavlink_cmd::run(a),
        Command::Datagen(a) => datagen::run(a),
        Command::Check(a) => datagen::check(a),
        Command::Lab(c) => dreamfly_lab::cli::run(c),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
