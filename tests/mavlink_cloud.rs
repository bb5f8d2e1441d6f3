//! The whole loop on a MAVLink vehicle: the cloud (plan service over Zenoh), the edge (MAVLink
//! backend) and the project's ArduCopter-style vehicle fly a benchmark route. The cloud is killed
//! mid-flight: the edge's hover fallback is issued within deadline + 50 ms and the vehicle holds
//! still in GUIDED while no cloud is up; when a second cloud comes up the flight goes on to the
//! route's end.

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
use std::time::{Duration, Instant, SystemTime};
use tokio::sync::watch;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cloud_killed_mid_flight_holds_the_vehicle_and_a_new_cloud_flies_on() {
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
    // The vehicle's mode and position at every tick, stamped like telemetry (µs since the epoch).
    let samples = {
        let mut state = state.clone();
        tokio::spawn(async move {
            let mut seen: Vec<(u64, u32, [f64; 3])> = Vec::new();
            while state.changed().await.is_ok() {
                let c = state.borrow().clone();
                seen.push((now_us(), c.mode, c.pos));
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
    let planner = ZenohPlanner::new(edge.clone(), "f").await.unwrap();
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
    let (killed_ms, back_ms) = (epoch_ms(killed), epoch_ms(back));
    sim.abort();
    let samples = samples.await.unwrap();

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
    assert!(tel.iter().any(|t| t.status == FlightStatus::HoverFallback && t.mode == "GUIDED"));

    // On the vehicle: from the first fallback to the last, it holds still (no creeping, no mode
    // change); GUIDED throughout the flight.
    let fallbacks: Vec<u64> =
        tel.iter().filter(|t| t.status == FlightStatus::HoverFallback).map(|t| t.time_us).collect();
    let (from, until) = (fallbacks[0], fallbacks[fallbacks.len() - 1]);
    let held: Vec<[f64; 3]> = samples.iter().filter(|s| s.0 >= from && s.0 <= until).map(|s| s.2).collect();
    assert!(held.len() > 10, "the hold lasted a while: {} ticks", held.len());
    let drift = held.iter().map(|p| p.iter().zip(&held[0]).map(|(a, b)| (a - b).powi(2)).sum::<f64>().sqrt());
    let drift = drift.fold(0.0, f64::max);
    assert!(drift < 0.3, "held still while the cloud was down: drifted {drift:.2} m");
    let guided = samples.iter().position(|s| s.1 == mode::GUIDED).unwrap();
    assert!(samples[guided..].iter().all(|s| s.1 == mode::GUIDED), "GUIDED from take-off to the end");
    assert!(from / 1000 + 5 >= killed_ms && until / 1000 <= back_ms + 1000, "the hold came with the outage");
    serving_b.abort();
    let _ = hub.close().await;
}

fn now_us() -> u64 {
    SystemTime::now().duration_since(SystemTime::UNIX_EPOCH).map_or(0, |d| d.as_micros() as u64)
}

/// An `Instant` in the past as milliseconds since the epoch.
fn epoch_ms(t: Instant) -> u64 {
    (now_us() / 1000).saturating_sub(t.elapsed().as_millis() as u64)
}
