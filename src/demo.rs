//! `dreamfly demo`: the README's main command.
//!
//! Until the policy issue lands there is no trained planner to serve, so the demo says so and
//! flies the expert on three benchmark routes through the simulator, writing each UAV's frames
//! and map and printing the metrics table. The edge/cloud/console parts join as they land.

use crate::sim_cmd::{self, CityArgs, FlyArgs};
use anyhow::Result;
use clap::Args;
use dreamfly_sim::metrics::Summary;
use std::path::PathBuf;

#[derive(Args)]
pub struct DemoArgs {
    /// Where each UAV's frames and map go.
    #[arg(long, default_value = "out/demo")]
    out_dir: PathBuf,
}

pub fn run(a: DemoArgs) -> Result<()> {
    println!("planner not trained yet: the DreamFly policy is not in models/; flying the expert instead.\n");
    let flights = [
        ("uav0", 0, "bigcity", "short", "low"),
        ("uav1", 3, "bigcity", "average", "medium"),
        ("uav2", 100, "smallcity", "long", "high"),
    ];
    let mut results = Vec::new();
    for (uav, seed, style, distance, altitude) in flights {
        println!("== {uav}");
        let m = sim_cmd::fly_cmd(FlyArgs {
            city: CityArgs { seed, style: style.into() },
            route_seed: 1,
            distance: distance.into(),
            altitude: altitude.into(),
            out_dir: a.out_dir.join(uav),
            resolution: dreamfly_sim::render::POLICY_RESOLUTION,
        })?;
        results.push(m);
        println!();
    }
    println!("expert on {} routes: {}", results.len(), Summary::of(&results).row());
    Ok(())
}
