//! The whole loop on a MAVLink vehicle: the cloud (plan service over Zenoh), the edge (MAVLink
//! backend) and the project's ArduCopter-style vehicle fly a benchmark route. The cloud is killed mid-flight:
//! the edge's hover fallback shows up on the vehicle as BRAKE within deadline + 50 ms, and when a
//! second cloud comes up the flight goes on, back in GUIDED, to the route's end.

mod common;
mod port;

use common::{open, replace_cloud_at, route, start_cloud};
use dreamfly_edge::flight::{FlightConfig, Mission, fly};
use dreamfly_edge::mavlink::autopilot::{AutopilotConfig, MavlinkVehicle};
use dreamfly_edge::mavlink::copter_sim::{self, Copter, CopterSimConfig};
use dreamfly_edge::mavlink::{Firmware, mode};
use dreamfly_edge::zenoh_planner::ZenohPlanner;
use dreamfly_proto::{FlightStatus, Telemetry};
use dreamfly_sim::metrics::EndReason;
use dreamfly_sim::render::POLICY_RESOLUTION;
use port::free_port;
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};
use tokio::sync::watch;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cloud_killed_mid_flight_brakes_the_vehicle_and_a_new_cloud_flies_on() {
    let (city, e) = route();
    let cut_at = 6;
    assert!(e.actions.len() > cut_at as usize + 4, "a route long enough to cut");

    // The vehicle, at fast but rate-limited speeds so the test stays short.
    let udp = free_port();
    let sim_cfg = CopterSimConfig {
        url: format!("udpin:127.0.0.1:{udp}"),
        speed_m_s: 30.0,
        climb_m_s: 15.0,
        yaw_rate_deg_s: 180.0,
        ..CopterSimConfig::default()
    };
    let (state_tx, state) = watch::channel(Copter::new(Firmware::ArduPilot));
    let sim = tokio::spawn(copter_sim::serve(sim_cfg, state_tx));
    let modes = {
        let mut state = state.clone();
        tokio::spawn(async move {
            let mut seen: Vec<(Instant, u32)> = vec![(Instant::now(), state.borrow().mode)];
            while state.changed().await.is_ok() {
                let m = state.borrow().mode;
                if seen.last().map(|s| s.1) != Some(m) {
                    seen.push((Instant::now(), m));
                }
            }
            seen
        })
    };

    // The edge side, as `dreamfly edge --config config/edge-mavlink.toml` sets it up.
    let start = e.start();
    let ap = AutopilotConfig {
        url: format!("udpout:127.0.0.1:{udp}"),
        takeoff_alt_m: start.z,
        city_origin: [start.x, start.y, 0.0],
        ..AutopilotConfig::default()
    };
    let mut v = MavlinkVehicle::connect(ap, city, e.pitch_deg(), POLICY_RESOLUTION).await.unwrap();
    v.take_off().await.unwrap();
    v.face(start.yaw).await.unwrap();

    // Everyone on one router, so the replacement cloud needs no new address.
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let hub = open("router", vec![endpoint.clone()], vec![]).await;
    let edge = open("client", vec![], vec![endpoint.clone()]).await;
    let cloud_a = start_cloud(&endpoint, &e).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let step = Arc::new(AtomicU32::new(0));
    let outage =
        replace_cloud_at(step.clone(), cut_at, cloud_a, Duration::from_millis(1500), endpoint.clone(), e.clone());

    let cfg = FlightConfig { deadline_ms: 400, max_misses: 1000, ..FlightConfig::default() };
    let planner = ZenohPlanner { session: edge.clone(), fleet: "f".into() };
    let mission =
        Mission { uav: "uav3".into(), episode: "ep-mav".into(), instruction: e.instruction.clone(), goal: None };
    let mut tel: Vec<Telemetry> = Vec::new();
    let report = fly(&planner, &mut v, &mission, &cfg, &mut |t: Telemetry| {
        step.store(t.step, Ordering::SeqCst);
        tel.push(t);
    })
    .await
    .unwrap();
    let (killed, back, serving_b) = outage.await.unwrap();
    sim.abort();
    let modes = modes.await.unwrap();

    // The route flown to its end, every action once.
    assert_eq!(report.end, EndReason::ActionStop);
    assert_eq!(report.poses.len(), e.actions.len() - 1, "every expert action but the final Stop");
    let want = e.actions.iter().take_while(|a| **a != dreamfly_proto::Action::Stop).fold(start, |p, a| a.apply(&p));
    let got = report.poses.last().unwrap();
    assert!(
        ((got.x - want.x).powi(2) + (got.y - want.y).powi(2) + (got.z - want.z).powi(2)).sqrt() < 2.0,
        "{got:?} vs {want:?}"
    );

    // Hover fallbacks while no cloud was up, each issued within deadline + 50 ms, seen in telemetry.
    // All at one step: the cut step, or the next one when the request in flight as the cut
    // landed was still answered (the cut polls the step every 5 ms, late on a loaded machine).
    assert!(!report.fallbacks.is_empty(), "hovered while no cloud was up");
    let hovered_at = report.fallbacks[0].step;
    assert!(hovered_at == cut_at || hovered_at == cut_at + 1, "hovered at step {hovered_at}, cut at {cut_at}");
    for f in &report.fallbacks {
        assert!(f.step == hovered_at, "fallbacks all at one step ({hovered_at}): {f:?}");
        assert!(f.hover_issued_after <= Duration::from_millis(400 + 50), "hover after {:?}", f.hover_issued_after);
    }
    assert!(tel.iter().any(|t| t.status == FlightStatus::HoverFallback && t.mode == "BRAKE"));

    // On the vehicle: GUIDED, BRAKE while the cloud was down, GUIDED again after it returned.
    let brake = modes.iter().position(|(_, m)| *m == mode::BRAKE).expect("the vehicle braked");
    let (braked_at, _) = modes[brake];
    assert!(braked_at > killed && braked_at < back, "braked during the outage");
    assert_eq!(modes[brake - 1].1, mode::GUIDED);
    assert!(modes[brake + 1..].iter().any(|(t, m)| *m == mode::GUIDED && *t > back), "{modes:?}");
    serving_b.abort();
    let _ = hub.close().await;
}
