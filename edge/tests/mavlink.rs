//! The MAVLink backend end to end over UDP loopback against the project's own ArduCopter-style
//! vehicle: connect (heartbeat, streams), GUIDED + arm + take-off, each kind of action flown
//! and landing where the world action model says, hover = BRAKE, land; and the bad cases —
//! an unknown URL scheme, a silent vehicle, a refused command — each a clear error, never a hang.

use dreamfly_edge::mavlink::autopilot::{AutopilotConfig, MavlinkVehicle};
use dreamfly_edge::mavlink::copter_sim::{self, CopterSimConfig};
use dreamfly_edge::vehicle::{Vehicle, VehicleError};
use dreamfly_proto::{Action, Pose};
use dreamfly_sim::city::{City, CitySpec, Style};
use std::sync::Arc;
use std::time::{Duration, Instant};

fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn city() -> Arc<City> {
    Arc::new(City::generate(CitySpec::new(0, Style::SmallCity)))
}

fn autopilot(port: u16) -> AutopilotConfig {
    AutopilotConfig {
        url: format!("udpout:127.0.0.1:{port}"),
        takeoff_alt_m: 12.0,
        city_origin: [5.0, -3.0, 0.0],
        move_timeout_s: 10.0,
        ..AutopilotConfig::default()
    }
}

fn start_vehicle(port: u16) -> tokio::task::JoinHandle<std::io::Result<()>> {
    let cfg = CopterSimConfig {
        url: format!("udpin:127.0.0.1:{port}"),
        speed_m_s: 25.0,
        climb_m_s: 15.0,
        yaw_rate_deg_s: 180.0,
        ..CopterSimConfig::default()
    };
    tokio::spawn(copter_sim::run(cfg))
}

fn near(a: &Pose, b: &Pose, tol_m: f64) -> bool {
    let yaw = dreamfly_proto::pose::wrap_yaw(a.yaw - b.yaw).abs();
    ((a.x - b.x).powi(2) + (a.y - b.y).powi(2) + (a.z - b.z).powi(2)).sqrt() <= tol_m && yaw.to_degrees() <= 3.5
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn flies_every_kind_of_action_through_guided_mode() {
    let port = free_udp_port();
    let sim = start_vehicle(port);
    let mut v = MavlinkVehicle::connect(autopilot(port), city(), -45.0, 64).await.unwrap();
    assert_eq!(v.mode(), "STABILIZE");
    v.take_off().await.unwrap();
    assert_eq!(v.mode(), "GUIDED");
    let mut want = v.pose();
    assert!((want.z - 12.0).abs() < 0.6 && (want.x - 5.0).abs() < 0.6, "took off above home: {want:?}");
    for a in [
        Action::Forward3,
        Action::TurnLeft,
        Action::Forward6,
        Action::Up,
        Action::Right,
        Action::TurnRight,
        Action::Down,
        Action::Left,
    ] {
        want = a.apply(&want);
        let done = v.execute(a).await.unwrap();
        assert!(near(&done.pose, &want, 0.8), "{a:?}: at {:?}, expected {want:?}", done.pose);
    }
    let frame = v.observe().await.unwrap();
    assert_eq!((frame.width, frame.height), (64, 64));
    v.hover().await.unwrap();
    assert_eq!(v.mode(), "BRAKE");
    // The next action puts it back in GUIDED by itself.
    want = Action::Forward3.apply(&v.pose());
    assert!(near(&v.execute(Action::Forward3).await.unwrap().pose, &want, 0.8));
    v.land().await.unwrap();
    let started = Instant::now();
    while v.pose().z > 0.01 && started.elapsed() < Duration::from_secs(10) {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(v.pose().z <= 0.01, "landed: {:?}", v.pose());
    sim.abort();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_urls_silent_vehicles_and_refusals_are_clear_errors() {
    let c = city();
    let bad = AutopilotConfig { url: "carrier-pigeon:somewhere".into(), ..AutopilotConfig::default() };
    let e = MavlinkVehicle::connect(bad, c.clone(), 0.0, 32).await.err().expect("bad scheme refused");
    assert!(e.to_string().contains("carrier-pigeon"), "{e}");

    let silent = AutopilotConfig { link_timeout_s: 0.5, ..autopilot(free_udp_port()) };
    let started = Instant::now();
    let e = MavlinkVehicle::connect(silent, c.clone(), 0.0, 32).await.err().expect("no vehicle there");
    assert!(e.to_string().contains("no HEARTBEAT"), "{e}");
    assert!(started.elapsed() < Duration::from_secs(3), "gave up in time");

    let port = free_udp_port();
    let sim = start_vehicle(port);
    let v = MavlinkVehicle::connect(autopilot(port), c, 0.0, 32).await.unwrap();
    // Taking off without arming: the vehicle NACKs and we say so.
    let e = v
        .command(mavlink::dialects::ardupilotmega::MavCmd::MAV_CMD_NAV_TAKEOFF, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 10.0])
        .await
        .unwrap_err();
    assert!(matches!(&e, VehicleError::Refused { why, .. } if why.contains("FAILED")), "{e}");
    // An unknown mode is refused too.
    assert!(matches!(v.set_mode(99).await, Err(VehicleError::Refused { .. })));
    sim.abort();
}

/// The flight loop itself on the MAVLink backend: a late plan makes the edge hover, which the
/// vehicle sees as BRAKE; the next plan puts it back in GUIDED and the flight goes on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_edge_loop_flies_mavlink_and_hovers_as_brake() {
    use dreamfly_edge::flight::{FlightConfig, Mission, fly};
    use dreamfly_edge::replay::ReplayPlanner;
    use dreamfly_proto::{FlightStatus, Telemetry};
    let port = free_udp_port();
    let sim = start_vehicle(port);
    let mut v = MavlinkVehicle::connect(autopilot(port), city(), -45.0, 64).await.unwrap();
    v.take_off().await.unwrap();
    let actions = vec![Action::Forward3, Action::TurnRight, Action::Forward3, Action::Up, Action::Stop];
    let late = Duration::from_millis(400);
    let planner = ReplayPlanner::new(actions.clone()).with_delays(vec![Duration::ZERO, late, Duration::ZERO]);
    let cfg = FlightConfig { deadline_ms: 150, ..FlightConfig::default() };
    let mission = Mission { uav: "m0".into(), episode: "e0".into(), instruction: "fly".into(), goal: None };
    let start = v.pose();
    let mut modes = Vec::new();
    let r = fly(&planner, &mut v, &mission, &cfg, &mut |t: Telemetry| modes.push((t.status, t.mode))).await.unwrap();
    assert_eq!(r.fallbacks.len(), 1, "{} fallbacks", r.fallbacks.len());
    assert!(r.fallbacks[0].hover_issued_after <= Duration::from_millis(150 + 50), "{:?}", r.fallbacks[0]);
    assert!(modes.contains(&(FlightStatus::HoverFallback, "BRAKE".to_string())), "{modes:?}");
    let want = actions[..4].iter().fold(start, |p, a| a.apply(&p));
    assert!(near(r.poses.last().unwrap(), &want, 0.8), "{:?} vs {want:?}", r.poses.last());
    sim.abort();
}
