//! `dreamfly mavlink-preflight`: checks a MAVLink autopilot before a mission with the same code
//! path the edge flies with — connect (firmware from the heartbeat; waiting, bounded, for the
//! autopilot's position estimate), flight mode and arming (retried while the autopilot says it
//! is not ready, with its reasons), take-off, every kind of action, a hover held for
//! `--hover-s`, land until on the ground — and prints, from the vehicle's own reported poses,
//! how far each action landed from where the action model says.

use crate::config;
use anyhow::{Context, Result, anyhow, bail};
use clap::Args;
use dreamfly_edge::mavlink::Firmware;
use dreamfly_edge::mavlink::autopilot::{AutopilotConfig, MavlinkVehicle};
use dreamfly_edge::mavlink::check::{EVERY_KIND, fly_check};
use dreamfly_edge::vehicle::Vehicle;
use dreamfly_proto::Action;
use dreamfly_sim::city::{City, CitySpec, Style};
use serde::Deserialize;
use std::path::PathBuf;
use std::sync::Arc;

#[derive(Args)]
pub struct PreflightArgs {
    /// An edge config (e.g. config/edge-px4-sih.toml) whose `[mavlink]` table says how to fly
    /// the vehicle: URL, tolerances, timeouts, the autopilot parameters to set. The options
    /// below override it; left out, the defaults of `[mavlink]`.
    #[arg(long)]
    config: Option<PathBuf>,
    /// The vehicle: `udpout:HOST:PORT`, `udpin:HOST:PORT` or `tcpout:HOST:PORT` (default: the
    /// config's, or udpout:127.0.0.1:14550).
    #[arg(long)]
    url: Option<String>,
    /// Take-off altitude, metres above the take-off point.
    #[arg(long, default_value_t = 10.0)]
    alt: f64,
    /// `ardupilot` or `px4`; left out, the vehicle's heartbeat decides.
    #[arg(long, value_parser = parse_firmware)]
    firmware: Option<Firmware>,
    /// The MAVLink system id to fly where the link carries several vehicles; left out, the
    /// first autopilot heard.
    #[arg(long)]
    system_id: Option<u8>,
    /// The actions to fly, by name, comma-separated (default: every kind once).
    #[arg(long, value_delimiter = ',', value_parser = parse_action)]
    actions: Vec<Action>,
    /// How long to hold the hover, seconds.
    #[arg(long, default_value_t = 10.0)]
    hover_s: f64,
    /// Fail if a move turns the vehicle more than this, or a turn ends further than this from
    /// its heading, degrees.
    #[arg(long, default_value_t = 2.0)]
    max_heading_error_deg: f64,
    /// Fail if the hover drifts further than this, metres (left out: 0.3 on ArduPilot, 1.0 on
    /// PX4, whose SIH wanders up to ~0.7 m around a fixed setpoint with its default gains).
    #[arg(long)]
    max_drift_m: Option<f64>,
    /// Fail if the route ends further than this from its dead reckoning, metres.
    #[arg(long, default_value_t = 3.0)]
    max_route_error_m: f64,
}

pub fn parse_firmware(s: &str) -> Result<Firmware, String> {
    match s {
        "ardupilot" => Ok(Firmware::ArduPilot),
        "px4" => Ok(Firmware::Px4),
        _ => Err(format!("{s:?}: expected ardupilot or px4")),
    }
}

fn parse_action(s: &str) -> Result<Action, String> {
    match Action::from_name(s) {
        Some(Action::Stop) => Err("stop is not a flight action here".into()),
        Some(a) => Ok(a),
        None => Err(format!("{s:?} is not an action (forward_3m, turn_left, up, left, ...)")),
    }
}

/// The one table of an edge config the preflight reads.
#[derive(Deserialize)]
struct MavlinkTable {
    mavlink: AutopilotConfig,
}

pub fn run(a: PreflightArgs) -> Result<()> {
    let mut cfg = match &a.config {
        Some(path) => config::load::<MavlinkTable>(Some(path), "", "")?.mavlink,
        None => AutopilotConfig { url: "udpout:127.0.0.1:14550".into(), ..AutopilotConfig::default() },
    };
    cfg.takeoff_alt_m = a.alt;
    if let Some(url) = &a.url {
        cfg.url = url.clone();
    }
    cfg.firmware = a.firmware.or(cfg.firmware);
    cfg.system_id = a.system_id.or(cfg.system_id);
    let actions = if a.actions.is_empty() { EVERY_KIND.to_vec() } else { a.actions.clone() };
    let runtime = tokio::runtime::Runtime::new().context("cannot start the async runtime")?;
    let report = runtime.block_on(async {
        // The camera is not used here; any city will do.
        let city = Arc::new(City::generate(CitySpec::new(0, Style::SmallCity)));
        println!("connecting to {} (waiting up to {} s for a position estimate)", cfg.url, cfg.ready_timeout_s);
        let mut v = MavlinkVehicle::connect(cfg, city, 0.0, 32).await.map_err(|e| anyhow!("connect: {e}"))?;
        println!("connected ({:?}): mode {}", v.firmware(), v.mode());
        let report = fly_check(&mut v, &actions, a.hover_s, &mut |line| println!("{line}")).await;
        report.map(|r| (r, v.firmware())).map_err(|e| anyhow!("{e}"))
    })?;
    let (report, firmware) = report;
    println!("\n{}", report.table());
    let heading = report
        .flown
        .iter()
        .map(|f| if f.action.translates() { f.heading_change_deg() } else { f.heading_error_deg() })
        .fold(0.0, f64::max);
    let max_drift = a.max_drift_m.unwrap_or(match firmware {
        Firmware::ArduPilot => 0.3,
        Firmware::Px4 => 1.0,
    });
    if heading > a.max_heading_error_deg {
        bail!("a heading was off by {heading:.2}° (limit {}°)", a.max_heading_error_deg);
    }
    if report.hover.drift_m > max_drift {
        bail!("the hover drifted {:.3} m (limit {max_drift} m)", report.hover.drift_m);
    }
    if report.route_error_m() > a.max_route_error_m {
        bail!(
            "the route ended {:.3} m from its dead reckoning (limit {} m)",
            report.route_error_m(),
            a.max_route_error_m
        );
    }
    println!("preflight passed");
    Ok(())
}
