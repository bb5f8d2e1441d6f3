//! Edges and clouds over real Zenoh sessions on loopback, all connected to one router session
//! (as they would be to a zenohd): three UAVs flying at once, the cloud killed mid-episode —
//! every edge hovers within deadline + 50 ms — a second cloud taking over with every UAV's
//! memory intact, and a garbage payload on `plan`.

mod common;
mod port;

use common::{open, replace_cloud_at, route, service, start_cloud};
use dreamfly_cloud::serve::seal::Binding;
use dreamfly_cloud::serve::service::LocalPlanner;
use dreamfly_edge::flight::{FlightConfig, Mission, fly};
use dreamfly_edge::sim_vehicle::SimVehicle;
use dreamfly_edge::zenoh_planner::ZenohPlanner;
use dreamfly_proto::{ErrorReply, Telemetry, decode};
use dreamfly_sim::dataset::Episode;
use dreamfly_sim::metrics::EndReason;
use port::free_port;
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::Duration;

const UAVS: [&str; 3] = ["uav7", "uav8", "uav9"];

fn mission(uav: &str, e: &Episode) -> Mission {
    Mission { uav: uav.into(), episode: format!("ep-{uav}"), instruction: e.instruction.clone(), goal: None }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cloud_takeover_keeps_the_memory_and_garbage_gets_an_error() {
    let (city, e) = route();
    assert!(e.actions.len() > 12, "a route long enough to cut");
    let cfg = FlightConfig { deadline_ms: 400, max_misses: 1000, ..FlightConfig::default() };

    // Reference: the same service in-process, uninterrupted.
    let local = LocalPlanner(service(&e));
    let mut v = SimVehicle::new(city.clone(), e.start(), e.pitch_deg(), 128);
    let reference = fly(&local, &mut v, &mission(UAVS[0], &e), &cfg, &mut |_: Telemetry| {}).await.unwrap();
    assert_eq!(reference.end, EndReason::ActionStop);

    // Everyone connects to the router, so a replacement cloud needs no new address.
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let hub = open("router", vec![endpoint.clone()], vec![]).await;
    let mut edges = Vec::new();
    for _ in UAVS {
        edges.push(open("client", vec![], vec![endpoint.clone()]).await);
    }
    let edge = edges[0].clone();
    let cloud_a = start_cloud(&endpoint, &e).await;
    tokio::time::sleep(Duration::from_millis(500)).await;

    // The instance is visible by its liveliness token.
    let live = edge
        .liveliness()
        .get(dreamfly_proto::keys::cloud_liveliness_all("f").unwrap())
        .timeout(Duration::from_secs(2))
        .await
        .unwrap();
    let mut tokens = 0;
    while let Ok(r) = live.recv_async().await {
        tokens += r.result().is_ok() as usize;
    }
    assert_eq!(tokens, 1, "one live cloud instance");

    // A garbage payload on `plan`: an error reply, and the cloud keeps serving.
    let replies = edge
        .get("dreamfly/f/uav7/plan")
        .payload(vec![0xc1u8, 0xff, 0x00])
        .timeout(Duration::from_secs(2))
        .await
        .unwrap();
    let reply = replies.recv_async().await.unwrap();
    let err = reply.into_result().expect_err("an error reply");
    let err: ErrorReply = decode(&err.payload().to_bytes()).unwrap();
    assert_eq!(err.code, dreamfly_proto::ErrorCode::BadRequest);

    // Kill cloud A once the first UAV is past step 8; cloud B connects a little later.
    let steps = Arc::new(AtomicU32::new(0));
    let watcher = replace_cloud_at(steps.clone(), 8, cloud_a, Duration::from_millis(600), endpoint.clone(), e.clone());
    let flights = UAVS.iter().zip(&edges).enumerate().map(|(i, (uav, session))| {
        let (city, e, cfg, steps, session) = (city.clone(), e.clone(), cfg.clone(), steps.clone(), session.clone());
        async move {
            let planner = ZenohPlanner::new(session, "f").await.unwrap();
            let mut v = SimVehicle::new(city, e.start(), e.pitch_deg(), 128);
            let mut tel: Vec<Telemetry> = Vec::new();
            let report = fly(&planner, &mut v, &mission(uav, &e), &cfg, &mut |t: Telemetry| {
                if i == 0 {
                    steps.store(t.step, Ordering::SeqCst);
                }
                tel.push(t);
            })
            .await
            .unwrap();
            (report, tel)
        }
    });
    let flown = futures_util::future::join_all(flights).await;
    let (_, _, serving_b) = watcher.await.unwrap();
    serving_b.abort();

    for (uav, (report, tel)) in UAVS.iter().zip(flown) {
        assert!(!report.fallbacks.is_empty(), "{uav} hovered while no cloud was up");
        for f in &report.fallbacks {
            let bound = Duration::from_millis(400 + 50);
            assert!(f.hover_issued_after <= bound, "{uav}: hover after {:?}", f.hover_issued_after);
        }
        // With no cloud on the network the query ends at once: the reason says so, not "timeout".
        let said: Vec<_> = report.fallbacks.iter().map(|f| f.reason.as_str()).collect();
        assert!(said.iter().any(|r| r.starts_with("no cloud answered dreamfly/f/")), "{uav}: {said:?}");
        assert_eq!(report.end, EndReason::ActionStop);
        assert_eq!(report.poses, reference.poses, "{uav}: same flight");
        let (a, b) = (report.last_reply.unwrap(), reference.last_reply.clone().unwrap());
        assert_eq!(a.memory, b.memory, "{uav}: memory slots after takeover equal the uninterrupted run's");
        // Each snapshot is sealed for its own UAV and episode; the memories inside are the same.
        let seal = &service(&e).seal;
        let body = |r: &dreamfly_proto::PlanReply| {
            let at = Binding { uav: &r.uav, episode: &r.episode, step: r.step + 1 };
            seal.open(at, r.memory_snapshot.as_deref().unwrap()).unwrap().to_vec()
        };
        assert_eq!(body(&a), body(&b));
        assert!(a.memory.iter().any(|s| s.valid), "the memory did hold something");
        assert!(tel.iter().any(|t| t.status == dreamfly_proto::FlightStatus::HoverFallback));
    }
    let _ = hub.close().await;
}
