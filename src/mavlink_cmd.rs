//! `dreamfly mavlink-preflight`: checks a MAVLink autopilot before a mission — connect (firmware
//! from the heartbeat), GUIDED / OFFBOARD, arm, take off, one short move, one turn, one climb,
//! hover (BRAKE / hold setpoint), land until on the ground — and prints each step with the pose
//! it reached. The same code path the edge flies with.

use anyhow::{Context, Result, anyhow};
use clap::Args;
use dreamfly_edge::mavlink::Firmware;
use dreamfly_edge::mavlink::autopilot::{AutopilotConfig, MavlinkVehicle};
use dreamfly_edge::vehicle::Vehicle;
use dreamfly_proto::Action;
use dreamfly_sim::city::{City, CitySpec, Style};
use std::sync::Arc;

#[derive(Args)]
pub struct PreflightArgs {
    /// The vehicle: `udpout:HOST:PORT`, `udpin:HOST:PORT` or `tcpout:HOST:PORT`.
    #[arg(long, default_value = "udpout:127.0.0.1:14550")]
    url: String,
    /// Take-off altitude, metres above home.
    #[arg(long, default_value_t = 10.0)]
    alt: f64,
    /// `ardupilot` or `px4`; left out, the vehicle's heartbeat decides.
    #[arg(long, value_parser = parse_firmware)]
    firmware: Option<Firmware>,
}

pub fn parse_firmware(s: &str) -> Result<Firmware, String> {
    match s {
        "ardupilot" => Ok(Firmware::ArduPilot),
        "px4" => Ok(Firmware::Px4),
        _ => Err(format!("{s:?}: expected ardupilot or px4")),
    }
}

pub fn run(a: PreflightArgs) -> Result<()> {
    let cfg = AutopilotConfig {
        url: a.url.clone(),
        takeoff_alt_m: a.alt,
        firmware: a.firmware,
        ..AutopilotConfig::default()
    };
    let runtime = tokio::runtime::Runtime::new().context("cannot start the async runtime")?;
    runtime.block_on(async {
        // The camera is not used here; any city will do.
        let city = Arc::new(City::generate(CitySpec::new(0, Style::SmallCity)));
        let fail = |what: &'static str| move |e| anyhow!("{what}: {e}");
        let mut v = MavlinkVehicle::connect(cfg, city, 0.0, 32).await.map_err(fail("connect"))?;
        println!("connected to {} ({:?}): mode {}, pose {:?}", a.url, v.firmware(), v.mode(), v.pose());
        v.take_off().await.map_err(fail("take-off"))?;
        println!("airborne: mode {}, pose {:?}", v.mode(), v.pose());
        for action in [Action::Forward3, Action::TurnLeft, Action::Up] {
            let done = v.execute(action).await.map_err(|e| anyhow!("{action}: {e}"))?;
            println!("{action}: pose {:?}", done.pose);
        }
        v.hover().await.map_err(fail("hover"))?;
        println!("hover: mode {}", v.mode());
        v.land_and_wait().await.map_err(fail("land"))?;
        println!("landed ({:?}): mode {}; preflight passed", v.landed_state(), v.mode());
        Ok(())
    })
}
