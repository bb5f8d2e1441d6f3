//! The edge against real autopilots — ArduPilot ArduCopter SITL and PX4 with SIH physics
//! (`tests/autopilots`): a cloud (the plan service over Zenoh, the expert as its policy) plans
//! every kind of action; the cloud is killed for 10 s mid-route and a new one takes over; the
//! vehicle lands. Everything is asserted from the poses the vehicle itself reports
//! (LOCAL_POSITION_NED / ATTITUDE): each action ends where `Action::apply` chained from the
//! take-off says, moves keep the heading, the hover holds still while no cloud is up. On PX4
//! also: the edge dies in the air (PX4 takes its setpoint-loss failsafe), a new edge takes the
//! vehicle over where it is, and a second mission flies from where the first landed, its city
//! frame anchored at the new take-off point. Skipped, with a message, where the autopilots
//! are absent.

mod autopilots;
mod common;
mod port;

use common::{open, replace_cloud_at, route, start_cloud};
use dreamfly_edge::flight::{FlightConfig, FlightReport, Mission, fly};
use dreamfly_edge::mavlink::Firmware;
use dreamfly_edge::mavlink::MavLandedState;
use dreamfly_edge::mavlink::autopilot::{AutopilotConfig, MavlinkVehicle};
use dreamfly_edge::mavlink::check::EVERY_KIND;
use dreamfly_edge::vehicle::{Vehicle, VehicleError};
use dreamfly_edge::zenoh_planner::ZenohPlanner;
use dreamfly_proto::pose::wrap_yaw;
use dreamfly_proto::{Action, FlightStatus, Pose, Telemetry};
use dreamfly_sim::city::City;
use dreamfly_sim::dataset::Episode;
use dreamfly_sim::metrics::EndReason;
use dreamfly_sim::render::POLICY_RESOLUTION;
use port::free_port;
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

/// One real-autopilot test at a time: each measures flight quality, which a CPU shared with
/// eight autopilots would spoil.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// Take-off height above the take-off point, metres.
const ALT_M: f64 = 10.0;

/// Every kind of move and turn (the preflight's list), then Stop.
fn every_kind_then_stop() -> Vec<Action> {
    EVERY_KIND.iter().copied().chain([Action::Stop]).collect()
}

/// A benchmark route's city and start, flying `actions` instead of the expert's.
fn mission_route(actions: &[Action]) -> (Arc<City>, Episode) {
    let (city, mut e) = route();
    e.actions = actions.to_vec();
    (city, e)
}

/// The shipped PX4 SIH edge config's `[mavlink]` table: its position gains, tolerance and
/// settle speed are what these tests fly PX4 with.
fn px4_sih() -> AutopilotConfig {
    #[derive(serde::Deserialize)]
    struct Table {
        mavlink: AutopilotConfig,
    }
    let text = include_str!("../config/edge-px4-sih.toml");
    toml::from_str::<Table>(text).expect("config/edge-px4-sih.toml parses").mavlink
}

/// The autopilot config for flying `e` from its start: the take-off point is the route start,
/// ALT_M below it. PX4 is flown as config/edge-px4-sih.toml says.
fn autopilot(url: &str, firmware: Firmware, e: &Episode) -> AutopilotConfig {
    let start = e.start();
    let base = match firmware {
        Firmware::ArduPilot => AutopilotConfig::default(),
        Firmware::Px4 => px4_sih(),
    };
    AutopilotConfig {
        url: url.into(),
        firmware: Some(firmware),
        takeoff_alt_m: ALT_M,
        city_origin: [start.x, start.y, start.z - ALT_M],
        move_timeout_s: 60.0,
        ready_timeout_s: 120.0,
        ..base
    }
}

/// Connects, retrying while the autopilot is still starting (its port not open yet, no
/// heartbeat yet), up to 60 s.
async fn connect(cfg: AutopilotConfig, city: Arc<City>, e: &Episode) -> MavlinkVehicle {
    let started = Instant::now();
    loop {
        match MavlinkVehicle::connect(cfg.clone(), city.clone(), e.pitch_deg(), POLICY_RESOLUTION).await {
            Ok(v) => return v,
            Err(VehicleError::Link(why)) if started.elapsed() < Duration::from_secs(60) => {
                eprintln!("waiting for the autopilot on {}: {why}", cfg.url);
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
            Err(e) => panic!("connect to {}: {e}", cfg.url),
        }
    }
}

fn metres(a: &Pose, b: &Pose) -> f64 {
    ((a.x - b.x).powi(2) + (a.y - b.y).powi(2) + (a.z - b.z).powi(2)).sqrt()
}

fn degrees(a: f64, b: f64) -> f64 {
    wrap_yaw(a - b).abs().to_degrees()
}

/// Flies `e` from a cloud that is killed once the flight reaches step `cut_at` and replaced
/// `gap` later; returns the report and every telemetry message.
async fn fly_through_an_outage(
    v: &mut MavlinkVehicle,
    e: &Episode,
    uav: &str,
    cut_at: u32,
    gap: Duration,
) -> (FlightReport, Vec<Telemetry>) {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let hub = open("router", vec![endpoint.clone()], vec![]).await;
    let edge = open("client", vec![], vec![endpoint.clone()]).await;
    let cloud = start_cloud(&endpoint, e).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let step = Arc::new(AtomicU32::new(0));
    let outage = replace_cloud_at(step.clone(), cut_at, cloud, gap, endpoint, e.clone());
    let cfg = FlightConfig { deadline_ms: 400, max_misses: 1000, ..FlightConfig::default() };
    let planner = ZenohPlanner::new(edge.clone(), "f").await.unwrap();
    let mission =
        Mission { uav: uav.into(), episode: format!("{uav}-e"), instruction: e.instruction.clone(), goal: None };
    let mut tel: Vec<Telemetry> = Vec::new();
    let report = fly(&planner, v, &mission, &cfg, &mut |t: Telemetry| {
        step.store(t.step, Ordering::SeqCst);
        tel.push(t);
    })
    .await
    .unwrap();
    let (_, _, serving) = outage.await.unwrap();
    serving.abort();
    let _ = edge.close().await;
    let _ = hub.close().await;
    (report, tel)
}

/// Each action of the report against the action model chained from `start`: position within
/// `max_m`, heading within 2°, moves turning the vehicle by ≤ 2°; the route's end ≤ 3 m from
/// its dead reckoning. Returns the per-action lines.
fn check_actions(who: &str, start: Pose, report: &FlightReport, max_m: f64) -> Vec<String> {
    assert_eq!(report.actions.len(), report.poses.len());
    let (mut want, mut before) = (start, start);
    let (mut lines, mut wrong) = (Vec::new(), Vec::new());
    for (a, got) in report.actions.iter().zip(&report.poses) {
        want = a.apply(&want);
        let (off, head) = (metres(got, &want), degrees(got.yaw, want.yaw));
        let turned = degrees(got.yaw, before.yaw);
        lines.push(format!("{a}: {off:.3} m, {head:.2}° off; heading moved {turned:.2}°"));
        if off > max_m || head > 2.0 || (a.translates() && turned > 2.0) {
            wrong.push(a.to_string());
        }
        before = *got;
    }
    let end = metres(report.poses.last().unwrap(), &want);
    assert!(wrong.is_empty() && end <= 3.0, "{who}: {wrong:?} off the action model (limits {max_m} m, 2°): {lines:#?}");
    lines
}

/// While the cloud was down: the telemetry's poses (the vehicle's reported ones) from the
/// first hover fallback on stay within `max_drift_m` of the pose the hover holds — where the
/// actions flown so far put it by the action model — for ≥ 8 s.
fn check_hold(tel: &[Telemetry], start: Pose, report: &FlightReport, max_drift_m: f64) -> f64 {
    let held: Vec<&Telemetry> = tel.iter().filter(|t| t.status == FlightStatus::HoverFallback).collect();
    assert!(!held.is_empty(), "hovered while no cloud was up");
    let span_s = (held.last().unwrap().time_us - held[0].time_us) as f64 / 1e6;
    assert!(span_s >= 8.0, "the hold was watched for {span_s:.1} s");
    let flown = held[0].step as usize;
    let target = report.actions[..flown].iter().fold(start, |p, a| a.apply(&p));
    let drift = held.iter().map(|t| metres(&t.pose, &target)).fold(0.0, f64::max);
    assert!(drift <= max_drift_m, "the hover drifted {drift:.3} m in {span_s:.1} s");
    drift
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn arducopter_flies_every_action_as_the_action_model_says_and_holds_through_a_cloud_outage() {
    let _alone = ONE_AT_A_TIME.lock().await;
    let Some(sitl) = autopilots::arducopter(4) else { return };
    let (city, e) = mission_route(&every_kind_then_stop());
    let mut v = connect(autopilot(&sitl.url, Firmware::ArduPilot, &e), city, &e).await;
    let t = Instant::now();
    v.take_off().await.unwrap_or_else(|err| panic!("take-off: {err}\n{}", sitl.log()));
    let takeoff_s = t.elapsed().as_secs_f64();
    v.face(e.start().yaw).await.unwrap();
    let start = v.intended_pose().unwrap();
    assert!(metres(&start, &e.start()) < 1e-6, "the city frame starts at the route start: {start:?}");
    assert!(metres(&v.pose(), &e.start()) <= 0.3, "took off to the route start: {:?}", v.pose());

    let t = Instant::now();
    let (report, tel) = fly_through_an_outage(&mut v, &e, "ac0", 4, Duration::from_secs(10)).await;
    let route_s = t.elapsed().as_secs_f64();
    assert_eq!(report.end, EndReason::ActionStop, "resumed after the outage and flew to the end");
    assert_eq!(report.actions, EVERY_KIND.to_vec());
    let lines = check_actions("ArduCopter", start, &report, 0.3);
    let drift = check_hold(&tel, start, &report, 0.3);
    assert!(tel.iter().all(|t| t.mode == "GUIDED"), "GUIDED all along, the hover included");

    let t = Instant::now();
    v.land_and_wait().await.unwrap();
    assert_eq!(v.landed_state(), Some(MavLandedState::MAV_LANDED_STATE_ON_GROUND));
    eprintln!(
        "ArduCopter SITL: take-off {takeoff_s:.1} s, route {route_s:.1} s (10 s outage), land {:.1} s, hover drift {drift:.3} m\n{}",
        t.elapsed().as_secs_f64(),
        lines.join("\n")
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn px4_flies_every_action_survives_its_failsafe_and_flies_a_second_mission() {
    let _alone = ONE_AT_A_TIME.lock().await;
    let Some(sitl) = autopilots::px4(4) else { return };
    let (city, e) = mission_route(&every_kind_then_stop());
    let cfg = autopilot(&sitl.url, Firmware::Px4, &e);
    let mut v = connect(cfg.clone(), city.clone(), &e).await;
    v.take_off().await.unwrap_or_else(|err| panic!("take-off: {err}\n{}", sitl.log()));
    v.face(e.start().yaw).await.unwrap();
    let start = v.intended_pose().unwrap();
    let (report, tel) = fly_through_an_outage(&mut v, &e, "px0", 4, Duration::from_secs(10)).await;
    assert_eq!(report.end, EndReason::ActionStop, "resumed after the outage and flew to the end");
    // With the shipped config's position gains an action is done within 0.25 m.
    let lines = check_actions("PX4", start, &report, 0.3);
    let drift = check_hold(&tel, start, &report, 1.0);
    assert!(tel.iter().all(|t| t.mode == "OFFBOARD"), "OFFBOARD all along, the hover included");

    // The edge dies in the air: the setpoint stream stops and PX4 takes its failsafe.
    let last = v.pose();
    drop(v);
    tokio::time::sleep(Duration::from_secs(3)).await;
    let mut v = connect(cfg.clone(), city.clone(), &e).await;
    assert_ne!(v.mode(), "OFFBOARD", "PX4 left OFFBOARD when the setpoints stopped");
    v.take_off().await.unwrap(); // airborne: taken over where it is, holding
    assert_eq!(v.mode(), "OFFBOARD");
    // Anchored at HOME_POSITION, the new edge places it where the old one left it (the failsafe
    // may have let it sink a few metres since).
    let here = v.pose();
    let across = ((here.x - last.x).powi(2) + (here.y - last.y).powi(2)).sqrt();
    let sank = last.z - here.z;
    assert!(across <= 1.5 && (-1.0..=8.0).contains(&sank), "the new edge places it where it was: {here:?} vs {last:?}");
    let want = Action::Forward3.apply(&v.intended_pose().unwrap());
    let done = v.execute(Action::Forward3).await.unwrap();
    assert!(metres(&done.pose, &want) <= 0.3, "{:?} vs {want:?}", done.pose);
    v.land_and_wait().await.unwrap();

    // A second mission on the same vehicle, from where the first landed: the city frame is
    // anchored at this take-off point, so it starts at the route start again.
    v.take_off().await.unwrap_or_else(|err| panic!("second take-off: {err}\n{}", sitl.log()));
    assert!(metres(&v.pose(), &e.start()) <= 0.3, "second mission starts at the route start: {:?}", v.pose());
    let want = Action::Right.apply(&v.intended_pose().unwrap());
    let done = v.execute(Action::Right).await.unwrap();
    assert!(metres(&done.pose, &want) <= 0.3, "{:?} vs {want:?}", done.pose);
    v.land_and_wait().await.unwrap();
    assert_eq!(v.landed_state(), Some(MavLandedState::MAV_LANDED_STATE_ON_GROUND));
    eprintln!("PX4 SIH: hover drift {drift:.3} m\n{}", lines.join("\n"));
}

/// Three edges per firmware at once, each flying its own autopilot, all planned by one cloud:
/// every reply reaches the edge that asked (no fallback, no mismatch), every vehicle ends where
/// its own actions say.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_vehicles_of_each_firmware_fly_at_once_against_one_cloud() {
    let (Some(_), Some(_)) = (autopilots::folder(), autopilots::folder().filter(|d| d.join("px4").exists())) else {
        eprintln!("skipped: no ArduCopter and PX4 SITL");
        return;
    };
    let _alone = ONE_AT_A_TIME.lock().await;
    let actions = [Action::Forward3, Action::TurnLeft, Action::Right, Action::Up, Action::Stop];
    let (city, e) = mission_route(&actions);
    let mut sitls = Vec::new();
    for i in 5..8 {
        sitls.push((Firmware::ArduPilot, autopilots::arducopter(i).unwrap()));
        sitls.push((Firmware::Px4, autopilots::px4(i).unwrap()));
    }
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let hub = open("router", vec![endpoint.clone()], vec![]).await;
    let (cloud, serving) = start_cloud(&endpoint, &e).await;
    let flights = sitls.iter().enumerate().map(|(n, (firmware, sitl))| {
        let (city, e, endpoint) = (city.clone(), e.clone(), endpoint.clone());
        let (firmware, url) = (*firmware, sitl.url.clone());
        async move {
            let mut v = connect(autopilot(&url, firmware, &e), city, &e).await;
            v.take_off().await.unwrap_or_else(|err| panic!("{url}: take-off: {err}\n{}", sitl.log()));
            v.face(e.start().yaw).await.unwrap();
            let start = v.intended_pose().unwrap();
            let edge = open("client", vec![], vec![endpoint]).await;
            let planner = ZenohPlanner::new(edge.clone(), "f").await.unwrap();
            let uav = format!("v{n}");
            let mission = Mission {
                uav: uav.clone(),
                episode: format!("{uav}-e"),
                instruction: e.instruction.clone(),
                goal: None,
            };
            let cfg = FlightConfig { deadline_ms: 1000, ..FlightConfig::default() };
            let report = fly(&planner, &mut v, &mission, &cfg, &mut |_| {}).await.unwrap();
            let _ = edge.close().await;
            v.land_and_wait().await.unwrap();
            (firmware, url, start, report)
        }
    });
    let flown = futures_util::future::join_all(flights).await;
    // Every vehicle checked (and reported) before any failure is.
    let checked: Vec<std::thread::Result<Vec<String>>> = flown
        .iter()
        .map(|(_, url, start, report)| {
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                assert_eq!(report.end, EndReason::ActionStop, "{url}");
                assert!(
                    report.fallbacks.is_empty(),
                    "{url}: every reply on time, for this edge: {:?}",
                    report.fallbacks
                );
                assert_eq!(report.actions, actions[..4].to_vec(), "{url}");
                check_actions(url, *start, report, 0.3)
            }))
        })
        .collect();
    for ((_, url, ..), lines) in flown.iter().zip(&checked) {
        if let Ok(lines) = lines {
            eprintln!("{url}:\n{}", lines.join("\n"));
        }
    }
    assert!(checked.iter().all(|c| c.is_ok()), "a vehicle failed (above)");
    serving.abort();
    let _ = cloud.close().await;
    let _ = hub.close().await;
}
