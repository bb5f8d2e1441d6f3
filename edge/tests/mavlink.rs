//! The MAVLink backend end to end over UDP loopback against the project's own vehicle, with
//! ArduCopter (GUIDED) and PX4 (OFFBOARD) semantics: connect (heartbeat, firmware, streams),
//! arm + take-off, each kind of action flown and landing where the world action model says,
//! hover = a held target in GUIDED / OFFBOARD, land until on the ground; the link cut for seconds mid-flight
//! (LINK_LOST, nothing but heartbeats sent, the flight goes on when it returns); and the bad
//! cases — an unknown URL scheme, a silent vehicle, a refused command, the wrong firmware —
//! each a clear error, never a hang.

// The root package's port helper: one place that keeps test ports out of the ephemeral range.
#[path = "../../tests/port/mod.rs"]
mod port;

use dreamfly_edge::flight::{FlightConfig, Mission, fly};
use dreamfly_edge::mavlink::autopilot::{AutopilotConfig, MavlinkVehicle};
use dreamfly_edge::mavlink::copter_sim::{self, Copter, CopterSimConfig};
use dreamfly_edge::mavlink::{Firmware, px4};
use dreamfly_edge::replay::ReplayPlanner;
use dreamfly_edge::vehicle::{Vehicle, VehicleError};
use dreamfly_proto::{Action, FlightStatus, PlanError, PlanReply, PlanRequest, Planner, Pose, Telemetry};
use dreamfly_sim::city::{City, CitySpec, Style};
use dreamfly_sim::metrics::EndReason;
use mavlink::dialects::ardupilotmega::{MavLandedState, MavMessage};
use port::free_port;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::watch;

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

type SimTask = tokio::task::JoinHandle<std::io::Result<()>>;

/// The vehicle on `port`, and a view of its state.
fn start_vehicle(port: u16, firmware: Firmware) -> (SimTask, watch::Receiver<Copter>) {
    let cfg = CopterSimConfig {
        url: format!("udpin:127.0.0.1:{port}"),
        firmware,
        speed_m_s: 25.0,
        climb_m_s: 15.0,
        yaw_rate_deg_s: 180.0,
        ..CopterSimConfig::default()
    };
    let (tx, rx) = watch::channel(Copter::new(firmware));
    (tokio::spawn(copter_sim::serve(cfg, tx)), rx)
}

fn near(a: &Pose, b: &Pose, tol_m: f64) -> bool {
    let yaw = dreamfly_proto::pose::wrap_yaw(a.yaw - b.yaw).abs();
    ((a.x - b.x).powi(2) + (a.y - b.y).powi(2) + (a.z - b.z).powi(2)).sqrt() <= tol_m && yaw.to_degrees() <= 3.5
}

/// Flies every kind of action, hovers, flies again and lands; `flying` and `hovering` are the
/// modes the firmware should show.
async fn fly_every_kind_of_action(firmware: Firmware, flying: &str, hovering: &str) {
    let port = free_port();
    let (sim, state) = start_vehicle(port, firmware);
    let mut v = MavlinkVehicle::connect(autopilot(port), city(), -45.0, 64).await.unwrap();
    assert_eq!(v.firmware(), firmware, "learnt from the heartbeat");
    v.take_off().await.unwrap();
    assert_eq!(v.mode(), flying);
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
    assert_eq!(v.landed_state(), Some(MavLandedState::MAV_LANDED_STATE_IN_AIR));
    // SYS_STATUS, as the vehicle sends it (87 %, 16.2 V), measured not modelled.
    let battery = Vehicle::battery(&v).expect("SYS_STATUS read");
    assert_eq!((battery.percent, battery.voltage_v, battery.modelled), (Some(87.0), Some(16.2), false));
    let frame = v.observe().await.unwrap();
    assert_eq!((frame.width, frame.height), (64, 64));
    v.hover().await.unwrap();
    assert_eq!(v.mode(), hovering);
    // On the vehicle: it holds where it is.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let c = state.borrow().clone();
    let held = c.target.iter().zip(&c.pos).all(|(t, p)| (t - p).abs() < 0.05);
    assert!(held, "{firmware:?} hovers in place: target {:?}, at {:?}", c.target, c.pos);
    // The next action steers again by itself.
    want = Action::Forward3.apply(&v.pose());
    assert!(near(&v.execute(Action::Forward3).await.unwrap().pose, &want, 0.8));
    assert_eq!(v.mode(), flying);
    v.land_and_wait().await.unwrap();
    assert_eq!(v.landed_state(), Some(MavLandedState::MAV_LANDED_STATE_ON_GROUND));
    // ON_GROUND can arrive a telemetry frame before the last position and the disarm.
    let settled = async {
        while v.pose().z > 0.01 || state.borrow().armed {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    };
    let settled = tokio::time::timeout(Duration::from_secs(2), settled).await.is_ok();
    assert!(settled, "landed and disarmed: {:?}", v.pose());
    sim.abort();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn flies_every_kind_of_action_through_ardupilot_guided() {
    fly_every_kind_of_action(Firmware::ArduPilot, "GUIDED", "GUIDED").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn flies_every_kind_of_action_through_px4_offboard() {
    // PX4 hovers by holding its setpoint: it stays in OFFBOARD.
    fly_every_kind_of_action(Firmware::Px4, "OFFBOARD", "OFFBOARD").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_urls_silent_vehicles_and_refusals_are_clear_errors() {
    let c = city();
    let bad = AutopilotConfig { url: "carrier-pigeon:somewhere".into(), ..AutopilotConfig::default() };
    let e = MavlinkVehicle::connect(bad, c.clone(), 0.0, 32).await.err().expect("bad scheme refused");
    assert!(e.to_string().contains("carrier-pigeon"), "{e}");

    let silent = AutopilotConfig { link_timeout_s: 0.5, ..autopilot(free_port()) };
    let started = Instant::now();
    let e = MavlinkVehicle::connect(silent, c.clone(), 0.0, 32).await.err().expect("no vehicle there");
    assert!(e.to_string().contains("no HEARTBEAT"), "{e}");
    assert!(started.elapsed() < Duration::from_secs(3), "gave up in time");

    let port = free_port();
    let (sim, _) = start_vehicle(port, Firmware::ArduPilot);
    let v = MavlinkVehicle::connect(autopilot(port), c.clone(), 0.0, 32).await.unwrap();
    // Taking off without arming: the vehicle NACKs and we say so.
    let e = v
        .command(mavlink::dialects::ardupilotmega::MavCmd::MAV_CMD_NAV_TAKEOFF, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 10.0])
        .await
        .unwrap_err();
    assert!(matches!(&e, VehicleError::Refused { why, .. } if why.contains("FAILED")), "{e}");
    // An unknown mode is refused too.
    assert!(matches!(v.set_mode(99).await, Err(VehicleError::Refused { .. })));
    // Arming where the vehicle cannot: its STATUSTEXT reason is in the error, kept, and handed
    // to telemetry once.
    v.set_mode(dreamfly_edge::mavlink::mode::BRAKE).await.unwrap();
    let arm = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let e = v.command(mavlink::dialects::ardupilotmega::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, arm).await.unwrap_err();
    let said = "Arm: Mode not armable (BRAKE)";
    assert!(matches!(&e, VehicleError::Refused { why, .. } if why.contains(said)), "{e}");
    assert!(v.notices().iter().any(|n| n.text == said));
    assert_eq!(Vehicle::notices(&v), vec![said.to_string()]);
    assert!(Vehicle::notices(&v).is_empty(), "each line once");
    sim.abort();

    // A PX4 where the config says ArduPilot: refused at connect, naming both.
    let port = free_port();
    let (sim, _) = start_vehicle(port, Firmware::Px4);
    let wrong = AutopilotConfig { firmware: Some(Firmware::ArduPilot), ..autopilot(port) };
    let e = MavlinkVehicle::connect(wrong, c.clone(), 0.0, 32).await.err().expect("firmware mismatch");
    assert!(e.to_string().contains("Px4") && e.to_string().contains("ArduPilot"), "{e}");
    // A PX4 setpoint stream of 2 Hz or less would drop out of OFFBOARD: refused up front.
    let slow = AutopilotConfig { setpoint_hz: 2.0, ..autopilot(port) };
    let e = MavlinkVehicle::connect(slow, c, 0.0, 32).await.err().expect("too slow a stream");
    assert!(e.to_string().contains("above 2 Hz"), "{e}");
    sim.abort();
}

/// `[mavlink.params]`: each parameter read for its type, set (packed as the firmware packs it:
/// PX4 integers bytewise, ArduPilot's cast) and confirmed by the vehicle's echo; and the bad
/// cases — a name the vehicle does not have, a value its type cannot hold, a name no PARAM_SET
/// can carry — each a clear error at connect.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn autopilot_parameters_are_set_at_connect_and_confirmed() {
    let c = city();
    let with = |port, params: &[(&str, f64)]| AutopilotConfig {
        params: params.iter().map(|&(k, v)| (k.to_string(), v)).collect(),
        ack_timeout_s: 0.3,
        ..autopilot(port)
    };

    let port = free_port();
    let (sim, state) = start_vehicle(port, Firmware::Px4);
    let v = MavlinkVehicle::connect(with(port, &[("COM_OF_LOSS_T", 2.5), ("COM_RC_IN_MODE", 4.0)]), c.clone(), 0.0, 32)
        .await
        .unwrap();
    let kept = state.borrow().params.clone();
    assert_eq!(kept["COM_OF_LOSS_T"].1, 2.5);
    assert_eq!(kept["COM_RC_IN_MODE"].1, 4.0, "an INT32 sent bytewise arrives as 4, not as 4's float bits");
    drop(v);
    // Already at the value: connects again without a change.
    MavlinkVehicle::connect(with(port, &[("COM_RC_IN_MODE", 4.0)]), c.clone(), 0.0, 32).await.unwrap();
    let e = MavlinkVehicle::connect(with(port, &[("NO_SUCH_PARAM", 1.0)]), c.clone(), 0.0, 32)
        .await
        .err()
        .expect("an unknown parameter fails the connect");
    assert!(e.to_string().contains("NO_SUCH_PARAM") && e.to_string().contains("no such parameter"), "{e}");
    let e = MavlinkVehicle::connect(with(port, &[("COM_RC_IN_MODE", 1.5)]), c.clone(), 0.0, 32)
        .await
        .err()
        .expect("a fraction for an integer fails");
    assert!(e.to_string().contains("COM_RC_IN_MODE") && e.to_string().contains("integer"), "{e}");
    let e = MavlinkVehicle::connect(with(port, &[("MPC XY P", 1.0)]), c.clone(), 0.0, 32)
        .await
        .err()
        .expect("a name PARAM_SET cannot carry");
    assert!(e.to_string().contains("ASCII letters"), "{e}");
    assert_eq!(state.borrow().params["COM_RC_IN_MODE"].1, 4.0, "nothing changed by the refusals");
    sim.abort();

    // ArduPilot: WP_YAW_BEHAVIOR = 0 keeps the heading on a position-only target.
    let port = free_port();
    let (sim, state) = start_vehicle(port, Firmware::ArduPilot);
    let _v = MavlinkVehicle::connect(with(port, &[("WP_YAW_BEHAVIOR", 0.0)]), c, 0.0, 32).await.unwrap();
    assert_eq!(state.borrow().params["WP_YAW_BEHAVIOR"].1, 0.0);
    sim.abort();
}

/// The flight loop itself on the MAVLink backend: a late plan makes the edge hover, which the
/// vehicle holds in GUIDED at the pose it had reached (no creeping); the next plan flies on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_edge_loop_flies_mavlink_and_hovers_in_place() {
    let port = free_port();
    let (sim, state) = start_vehicle(port, Firmware::ArduPilot);
    let mut v = MavlinkVehicle::connect(autopilot(port), city(), -45.0, 64).await.unwrap();
    v.take_off().await.unwrap();
    let actions = vec![Action::Forward3, Action::TurnRight, Action::Forward3, Action::Up, Action::Stop];
    let late = Duration::from_millis(400);
    let planner = ReplayPlanner::new(actions.clone()).with_delays(vec![Duration::ZERO, late, Duration::ZERO]);
    // Fixed action lists through a city not chosen for clearance: the envelope (tests/flight.rs)
    // would veto some of them, and a replay cannot plan around a veto.
    let cfg = FlightConfig { deadline_ms: 150, envelope: None, ..FlightConfig::default() };
    let mission = Mission { uav: "m0".into(), episode: "e0".into(), instruction: "fly".into(), goal: None };
    let start = v.pose();
    let mut modes = Vec::new();
    let mut held = Vec::new();
    let r = fly(&planner, &mut v, &mission, &cfg, &mut |t: Telemetry| {
        if t.status == FlightStatus::HoverFallback {
            let c = state.borrow().clone();
            held.push((c.pos, c.target));
        }
        modes.push((t.status, t.mode));
    })
    .await
    .unwrap();
    assert_eq!(r.fallbacks.len(), 1, "{} fallbacks", r.fallbacks.len());
    assert!(r.fallbacks[0].hover_issued_after <= Duration::from_millis(150 + 50), "{:?}", r.fallbacks[0]);
    assert!(modes.contains(&(FlightStatus::HoverFallback, "GUIDED".to_string())), "{modes:?}");
    // On the vehicle: holding a target where it is.
    for (pos, target) in &held {
        let off = pos.iter().zip(target).map(|(p, t)| (p - t).powi(2)).sum::<f64>().sqrt();
        assert!(off < 0.3, "hover holds where it is: at {pos:?}, target {target:?}");
    }
    let want = actions[..4].iter().fold(start, |p, a| a.apply(&p));
    assert!(near(r.poses.last().unwrap(), &want, 0.8), "{:?} vs {want:?}", r.poses.last());
    sim.abort();
}

type CutLog = (Option<Instant>, Vec<(Instant, Vec<u8>)>);

/// A UDP relay between the edge and the vehicle that can be cut; while cut it drops both ways
/// and keeps what the edge tried to send.
struct Relay {
    port: u16,
    cut: Arc<AtomicBool>,
    /// When the cut began, and what the edge sent while it lasted (with when).
    sent_while_cut: Arc<Mutex<CutLog>>,
    task: tokio::task::JoinHandle<()>,
}

async fn relay(vehicle_port: u16) -> Relay {
    let front = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let back = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
    back.connect(("127.0.0.1", vehicle_port)).await.unwrap();
    let port = front.local_addr().unwrap().port();
    let cut = Arc::new(AtomicBool::new(false));
    let sent_while_cut = Arc::new(Mutex::new((None, Vec::new())));
    let (c, kept) = (cut.clone(), sent_while_cut.clone());
    let task = tokio::spawn(async move {
        let (mut a, mut b) = ([0u8; 2048], [0u8; 2048]);
        let mut edge = None;
        loop {
            tokio::select! {
                Ok((n, from)) = front.recv_from(&mut a) => {
                    edge = Some(from);
                    if c.load(Ordering::SeqCst) {
                        let mut k = kept.lock().unwrap();
                        k.0.get_or_insert_with(Instant::now);
                        k.1.push((Instant::now(), a[..n].to_vec()));
                    } else {
                        let _ = back.send(&a[..n]).await;
                    }
                }
                Ok(n) = back.recv(&mut b) => {
                    if let (false, Some(to)) = (c.load(Ordering::SeqCst), edge) {
                        let _ = front.send_to(&b[..n], to).await;
                    }
                }
            }
        }
    });
    Relay { port, cut, sent_while_cut, task }
}

/// The replay planner, cutting the relay for `outage` when asked for step `at`.
struct CutAtStep {
    inner: ReplayPlanner,
    at: u32,
    outage: Duration,
    cut: Arc<AtomicBool>,
    done: AtomicBool,
}

impl Planner for CutAtStep {
    async fn plan(&self, req: PlanRequest) -> Result<PlanReply, PlanError> {
        if req.step == self.at && !self.done.swap(true, Ordering::SeqCst) {
            self.cut.store(true, Ordering::SeqCst);
            let (cut, outage) = (self.cut.clone(), self.outage);
            tokio::spawn(async move {
                tokio::time::sleep(outage).await;
                cut.store(false, Ordering::SeqCst);
            });
        }
        self.inner.plan(req).await
    }
}

/// The vehicle's link goes silent for 3 s in the middle of a flight: the edge reports
/// LINK_LOST, sends nothing but its own heartbeats meanwhile (no command, no setpoint), and
/// when the link is back flies on to the same end as an uncut flight — re-entering OFFBOARD on
/// PX4, which left it for AUTO.LOITER when the setpoints stopped.
async fn survive_a_link_outage(firmware: Firmware) {
    let vehicle_port = free_port();
    let (sim, state) = start_vehicle(vehicle_port, firmware);
    let r = relay(vehicle_port).await;
    // Heartbeats come at 1 Hz: 1.5 s without one is a lost link.
    let cfg = AutopilotConfig { link_timeout_s: 1.5, ..autopilot(r.port) };
    let mut v = MavlinkVehicle::connect(cfg, city(), -45.0, 64).await.unwrap();
    v.take_off().await.unwrap();
    let actions = vec![Action::Forward3, Action::TurnRight, Action::Forward6, Action::Up, Action::Left, Action::Stop];
    let outage = Duration::from_secs(3);
    let planner =
        CutAtStep { inner: ReplayPlanner::new(actions.clone()), at: 2, outage, cut: r.cut.clone(), done: false.into() };
    let flight = FlightConfig { deadline_ms: 300, link_grace_s: 20.0, envelope: None, ..FlightConfig::default() };
    let mission = Mission { uav: "m1".into(), episode: "e1".into(), instruction: "fly".into(), goal: None };
    let start = v.pose();
    let modes = {
        let mut state = state.clone();
        tokio::spawn(async move {
            let mut seen = vec![state.borrow().mode];
            while state.changed().await.is_ok() {
                let m = state.borrow().mode;
                if seen.last() != Some(&m) {
                    seen.push(m);
                }
            }
            seen
        })
    };
    let mut tel = Vec::new();
    let report = fly(&planner, &mut v, &mission, &flight, &mut |t: Telemetry| tel.push(t)).await.unwrap();
    assert_eq!(report.end, EndReason::ActionStop);
    let lost: Vec<_> = tel.iter().filter(|t| t.status == FlightStatus::LinkLost).collect();
    assert!(!lost.is_empty(), "LINK_LOST reported");
    assert!(lost.iter().all(|t| t.step == 2 && t.reason.as_deref().is_some_and(|r| r.contains("LINK_LOST"))));
    // Every action flown exactly once: the one cut off was planned again, not repeated.
    let want = actions[..5].iter().fold(start, |p, a| a.apply(&p));
    assert!(near(report.poses.last().unwrap(), &want, 0.8), "{:?} vs {want:?}", report.poses.last());
    assert_eq!(report.poses.len(), 5);
    // Once the edge knew the link was down (no heartbeat for link_timeout_s), nothing but its
    // own GCS heartbeats went out: no command, no target, no setpoint.
    let (cut_at, kept) = r.sent_while_cut.lock().unwrap().clone();
    let known_lost = cut_at.expect("the edge sent something during the cut") + Duration::from_secs_f64(1.5 + 0.05);
    let kinds: Vec<String> = kept
        .iter()
        .filter(|(at, _)| *at > known_lost)
        .map(|(_, b)| match mavlink::MavlinkReader::new(&b[..]).read_any_message::<MavMessage>() {
            Ok((_, m)) => format!("{m:?}").split('(').next().unwrap_or("").to_string(),
            Err(e) => format!("unparsable: {e}"),
        })
        .collect();
    assert!(!kinds.is_empty() && kinds.iter().all(|k| k == "HEARTBEAT"), "sent blind: {kinds:?}");
    // PX4 fell back to AUTO.LOITER during the outage and was put back.
    r.task.abort();
    sim.abort();
    let modes = modes.await.unwrap();
    if firmware == Firmware::Px4 {
        assert_eq!(modes, [px4::OFFBOARD, px4::AUTO_LOITER, px4::OFFBOARD], "left OFFBOARD when the stream stopped");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ardupilot_link_outage_is_link_lost_then_resumed() {
    survive_a_link_outage(Firmware::ArduPilot).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn px4_link_outage_is_link_lost_then_resumed() {
    survive_a_link_outage(Firmware::Px4).await;
}
