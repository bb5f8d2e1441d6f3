//! `dreamfly sim-vehicle`: the project's MAVLink multicopter (ArduCopter GUIDED or PX4 OFFBOARD
//! semantics) on a UDP or TCP endpoint, until Ctrl-C — a stand-in for ArduPilot SITL (docs/sitl.md).

use anyhow::{Context, Result};
use clap::Args;
use dreamfly_edge::mavlink::Firmware;
use dreamfly_edge::mavlink::copter_sim::{self, CopterSimConfig};

#[derive(Args)]
pub struct SimVehicleArgs {
    /// `udpin:HOST:PORT` (the edge connects with `udpout:`) or `tcpin:HOST:PORT`.
    #[arg(long, default_value = "udpin:127.0.0.1:14550")]
    url: String,
    /// Horizontal speed, m/s.
    #[arg(long, default_value_t = 5.0)]
    speed: f64,
    /// Climb and descent rate, m/s.
    #[arg(long, default_value_t = 2.5)]
    climb: f64,
    /// Yaw rate, degrees/s.
    #[arg(long, default_value_t = 60.0)]
    yaw_rate: f64,
    /// Whose semantics to follow: `ardupilot` (GUIDED) or `px4` (OFFBOARD).
    #[arg(long, default_value = "ardupilot", value_parser = crate::mavlink_cmd::parse_firmware)]
    firmware: Firmware,
}

pub fn run(a: SimVehicleArgs) -> Result<()> {
    let cfg = CopterSimConfig {
        url: a.url,
        firmware: a.firmware,
        speed_m_s: a.speed,
        climb_m_s: a.climb,
        yaw_rate_deg_s: a.yaw_rate,
        ..CopterSimConfig::default()
    };
    let runtime = tokio::runtime::Runtime::new().context("cannot start the async runtime")?;
    runtime.block_on(async {
        println!("sim-vehicle ({:?} semantics) on {}, Ctrl-C to stop", cfg.firmware, cfg.url);
        let url = cfg.url.clone();
        tokio::select! {
            r = copter_sim::run(cfg) => r.with_context(|| format!("sim-vehicle on {url}")),
            _ = tokio::signal::ctrl_c() => Ok(()),
        }
    })
}
