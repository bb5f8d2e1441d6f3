//! Cloud instances that share a fleet: each UAV is planned by one instance (rendezvous hashing
//! over the `_cloud` liveliness tokens), never by all; instances meet through two connected
//! routers; when one dies its UAVs continue on another within one deadline, with the memory
//! intact; a new one takes a share at the next decision; one that hangs costs its UAVs one
//! missed decision each, then they move on; its plans are counted late when they come after the
//! deadline, lost when they never do.

mod common;
mod port;

use common::{Expert, Serving, open_as, route, service};
use dreamfly_cloud::serve::batcher::{BatchConfig, Batcher};
use dreamfly_cloud::serve::metrics::ServeMetrics;
use dreamfly_cloud::serve::seal::SnapshotSeal;
use dreamfly_cloud::serve::service::{Decision, DecisionPolicy, LocalPlanner, PlanService, PolicyInput};
use dreamfly_cloud::serve::zenoh_server;
use dreamfly_edge::cloud_instances::rendezvous_score;
use dreamfly_edge::flight::{FlightConfig, FlightReport, Mission, fly};
use dreamfly_edge::late_replies::LATE_GRACE;
use dreamfly_edge::sim_vehicle::SimVehicle;
use dreamfly_edge::zenoh_planner::ZenohPlanner;
use dreamfly_proto::{ImageEncoding, ImagePayload, PROTOCOL_VERSION, PlanRequest, Planner, Telemetry};
use dreamfly_sim::city::City;
use dreamfly_sim::dataset::Episode;
use dreamfly_sim::metrics::EndReason;
use port::free_port;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::time::Duration;

const UAVS: [&str; 8] = ["u0", "u1", "u2", "u3", "u4", "u5", "u6", "u7"];
const DEADLINE_MS: u32 = 400;

struct Cloud {
    session: zenoh::Session,
    metrics: Arc<ServeMetrics>,
    serving: Serving,
}

/// The expert, unless `hung` is set: then every decision takes longer than any deadline.
struct Hanging {
    expert: Expert,
    hung: Arc<AtomicBool>,
}

impl DecisionPolicy for Hanging {
    fn model_id(&self) -> String {
        self.expert.model_id()
    }
    fn decide_batch(&self, inputs: &[PolicyInput<'_>]) -> Result<Vec<Decision>, String> {
        if self.hung.load(Ordering::SeqCst) {
            std::thread::sleep(Duration::from_millis(3 * DEADLINE_MS as u64));
        }
        self.expert.decide_batch(inputs)
    }
}

async fn cloud(id: &str, endpoint: &str, e: &Episode) -> Cloud {
    cloud_with(id, endpoint, service(e)).await
}

async fn cloud_with(id: &str, endpoint: &str, service: Arc<PlanService>) -> Cloud {
    let session = open_as("client", vec![], vec![endpoint.to_string()], Some(id)).await;
    let batcher = Batcher::spawn(service, BatchConfig::default());
    let metrics = batcher.metrics();
    let serving = tokio::spawn(zenoh_server::serve(session.clone(), "f".into(), batcher));
    Cloud { session, metrics, serving }
}

impl Cloud {
    async fn kill(self) {
        self.session.close().await.unwrap();
        let _ = self.serving.await;
    }
}

fn owner<'a>(uav: &str, instances: &[&'a str]) -> &'a str {
    instances.iter().copied().max_by_key(|i| rendezvous_score(uav, i)).unwrap()
}

fn mission(uav: &str, e: &Episode) -> Mission {
    Mission { uav: uav.into(), episode: format!("ep-{uav}"), instruction: e.instruction.clone(), goal: None }
}

async fn planner_seeing(session: &zenoh::Session, n: usize) -> ZenohPlanner {
    let planner = ZenohPlanner::new(session.clone(), "f").await.unwrap();
    for _ in 0..200 {
        if planner.instances().live().len() == n {
            return planner;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    panic!("saw {:?}, expected {n} instances", planner.instances().live());
}

/// The flight every UAV should fly: the same service in-process, uninterrupted.
async fn reference(city: &Arc<City>, e: &Episode) -> FlightReport {
    let mut v = SimVehicle::new(city.clone(), e.start(), e.pitch_deg(), 128);
    let cfg = FlightConfig { deadline_ms: DEADLINE_MS, ..FlightConfig::default() };
    fly(&LocalPlanner(service(e)), &mut v, &mission("ref", e), &cfg, &mut |_: Telemetry| {}).await.unwrap()
}

/// Flies every UAV at once, each reporting its step into `steps[i]`.
async fn fly_all(
    planners: Vec<ZenohPlanner>,
    city: &Arc<City>,
    e: &Episode,
    frame: Duration,
    steps: Arc<Vec<AtomicU32>>,
) -> Vec<FlightReport> {
    let cfg = FlightConfig { deadline_ms: DEADLINE_MS, max_misses: 1000, ..FlightConfig::default() };
    let flights = planners.into_iter().enumerate().map(|(i, planner)| {
        let (city, e, cfg, steps) = (city.clone(), e.clone(), cfg.clone(), steps.clone());
        async move {
            let mut v = SimVehicle::new(city, e.start(), e.pitch_deg(), 128).with_frame_period(frame);
            let mut on_telemetry = |t: Telemetry| steps[i].store(t.step, Ordering::SeqCst);
            fly(&planner, &mut v, &mission(UAVS[i], &e), &cfg, &mut on_telemetry).await.unwrap()
        }
    });
    futures_util::future::join_all(flights).await
}

/// The late, dropped and unanswered plans of `planners`, once every query past its deadline
/// has settled.
async fn late_and_lost(planners: &[ZenohPlanner]) -> (u64, u64, u64) {
    let mut sum = (0, 0, 0);
    for p in planners {
        let m = p.late_replies().settled(LATE_GRACE + Duration::from_secs(2)).await;
        assert_eq!(m.watching, 0, "a query outlived its grace");
        sum = (sum.0 + m.late, sum.1 + m.dropped, sum.2 + m.unanswered);
    }
    sum
}

fn check_flown(reports: &[FlightReport], reference: &FlightReport) {
    for (uav, r) in UAVS.iter().zip(reports) {
        assert_eq!(r.end, EndReason::ActionStop, "{uav}");
        assert_eq!(r.poses, reference.poses, "{uav}: the same flight as uninterrupted");
        for f in &r.fallbacks {
            // Within the deadline, plus scheduling slack on a loaded 2-core CI machine (it once
            // ran 455 ms here); the benchmark measures the real figure (docs/benchmarks.md).
            assert!(f.hover_issued_after <= Duration::from_millis(DEADLINE_MS as u64 + 150), "{uav}: {f:?}");
            assert!(!f.reason.contains("does not answer"), "{uav}: a mismatched reply: {}", f.reason);
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_instances_behind_two_routers_plan_each_uav_once() {
    let (city, e) = route();
    let reference = reference(&city, &e).await;
    let (site_a, site_b) = (format!("tcp/127.0.0.1:{}", free_port()), format!("tcp/127.0.0.1:{}", free_port()));
    let _router_a = open_as("router", vec![site_a.clone()], vec![], None).await;
    let _router_b = open_as("router", vec![site_b.clone()], vec![site_a.clone()], None).await;
    let (a, b) = (cloud("a1", &site_a, &e).await, cloud("b2", &site_b, &e).await);
    let mine = |who: &str| UAVS.iter().filter(|u| owner(u, &["a1", "b2"]) == who).count();
    assert!(mine("a1") >= 2 && mine("b2") >= 2, "the fixed names split the fleet");

    // Half the edges at each site.
    let mut planners = Vec::new();
    for i in 0..UAVS.len() {
        let site = if i % 2 == 0 { &site_a } else { &site_b };
        let edge = open_as("client", vec![], vec![site.clone()], None).await;
        planners.push(planner_seeing(&edge, 2).await);
    }
    let steps = Arc::new(UAVS.map(|_| AtomicU32::new(0)).into_iter().collect::<Vec<_>>());
    let watching = planners.clone();
    let reports = fly_all(planners, &city, &e, Duration::ZERO, steps).await;
    check_flown(&reports, &reference);
    assert_eq!(late_and_lost(&watching).await, (0, 0, 0), "no plan late, none lost");

    let decisions = |who: &str| -> u64 {
        UAVS.iter()
            .zip(&reports)
            .filter(|(u, _)| owner(u, &["a1", "b2"]) == who)
            .map(|(_, r)| r.latencies.len() as u64)
            .sum()
    };
    assert!(reports.iter().all(|r| r.fallbacks.is_empty()), "both instances stayed up");
    assert_eq!(a.metrics.plans(), decisions("a1"), "instance a planned exactly its UAVs' decisions");
    assert_eq!(b.metrics.plans(), decisions("b2"), "instance b planned exactly its UAVs' decisions");

    // A client that does not pick asks the fleet's shared key. With a and b, and c beside b:
    // Zenoh sends it to one complete queryable per router (b or c at site b, and a), not to all.
    let client = open_as("client", vec![], vec![site_b.clone()], None).await;
    let c = cloud("c3", &site_b, &e).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let replies = client.get("dreamfly/f/u0/plan").payload(vec![0xc1u8]).timeout(Duration::from_secs(1)).await.unwrap();
    let mut answers = 0;
    while replies.recv_async().await.is_ok() {
        answers += 1;
    }
    assert_eq!(answers, 2, "the shared key reaches one instance per router, of three");
    c.kill().await;
    a.kill().await;
    b.kill().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dead_instances_uavs_move_on_and_a_new_one_takes_a_share() {
    let (city, e) = route();
    assert!(e.actions.len() > 20, "a route long enough for a death and a join");
    let reference = reference(&city, &e).await;
    let hub = format!("tcp/127.0.0.1:{}", free_port());
    let _router = open_as("router", vec![hub.clone()], vec![], None).await;
    let (a, b) = (cloud("a1", &hub, &e).await, cloud("b2", &hub, &e).await);
    let owned = |set: &[&str], who: &str| UAVS.iter().filter(|u| owner(u, set) == who).count();
    assert!(owned(&["a1", "b2"], "a1") >= 2, "a has UAVs to lose");
    assert!(owned(&["b2", "c3"], "c3") >= 2, "c takes UAVs from b");

    let mut planners = Vec::new();
    for _ in UAVS {
        let edge = open_as("client", vec![], vec![hub.clone()], None).await;
        planners.push(planner_seeing(&edge, 2).await);
    }
    let steps = Arc::new(UAVS.map(|_| AtomicU32::new(0)).into_iter().collect::<Vec<_>>());
    let slowest = {
        let steps = steps.clone();
        move || steps.iter().map(|s| s.load(Ordering::SeqCst)).min().unwrap_or(0)
    };
    let events = tokio::spawn({
        let (slowest, hub, e) = (slowest.clone(), hub.clone(), e.clone());
        async move {
            while slowest() < 6 {
                tokio::time::sleep(Duration::from_millis(2)).await;
            }
            let planned_by_a = a.metrics.clone();
            a.kill().await;
            // A decision already in its batcher still finishes (its reply goes nowhere).
            tokio::time::sleep(Duration::from_millis(100)).await;
            let a_final = planned_by_a.plans();
            while slowest() < 12 {
                tokio::time::sleep(Duration::from_millis(2)).await;
            }
            let c = cloud("c3", &hub, &e).await;
            (planned_by_a, a_final, c)
        }
    });
    // 40 ms a frame: the flights last long enough for the instance changes to land mid-route.
    let reports = fly_all(planners, &city, &e, Duration::from_millis(40), steps).await;
    let (planned_by_a, a_final, c) = events.await.unwrap();
    check_flown(&reports, &reference);

    assert_eq!(planned_by_a.plans(), a_final, "nothing reached the dead instance");
    assert!(a_final > 0, "a planned before it died");
    assert!(c.metrics.plans() > 0, "the new instance took a share");
    let answered: u64 = reports.iter().map(|r| r.latencies.len() as u64).sum();
    let planned = a_final + b.metrics.plans() + c.metrics.plans();
    // Planned once each, but for those in flight at a's death (one per UAV of a's at most).
    let in_flight = owned(&["a1", "b2"], "a1") as u64;
    assert!((answered..=answered + in_flight).contains(&planned), "planned {planned}, answered {answered}");
    b.kill().await;
    c.kill().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_hung_instance_costs_its_uavs_one_decision_then_they_move_on() {
    let (city, e) = route();
    let reference = reference(&city, &e).await;
    let hub = format!("tcp/127.0.0.1:{}", free_port());
    let _router = open_as("router", vec![hub.clone()], vec![], None).await;
    let hung = Arc::new(AtomicBool::new(false));
    let base = service(&e);
    let hanging = Arc::new(PlanService {
        router: base.router.clone(),
        memory: base.memory.clone(),
        policy: Arc::new(Hanging { expert: Expert(e.actions.clone()), hung: hung.clone() }),
        dim: base.dim,
        max_steps: base.max_steps,
        seal: SnapshotSeal::with_key("f", [7; 32]),
    });
    let (a, b) = (cloud_with("a1", &hub, hanging).await, cloud("b2", &hub, &e).await);
    let of_a: Vec<usize> = (0..UAVS.len()).filter(|&i| owner(UAVS[i], &["a1", "b2"]) == "a1").collect();
    assert!(of_a.len() >= 2, "a has UAVs to strand");

    let mut planners = Vec::new();
    for _ in UAVS {
        let edge = open_as("client", vec![], vec![hub.clone()], None).await;
        planners.push(planner_seeing(&edge, 2).await);
    }
    let steps = Arc::new(UAVS.map(|_| AtomicU32::new(0)).into_iter().collect::<Vec<_>>());
    let hang = tokio::spawn({
        let (steps, hung) = (steps.clone(), hung.clone());
        async move {
            while steps.iter().map(|s| s.load(Ordering::SeqCst)).min().unwrap_or(0) < 6 {
                tokio::time::sleep(Duration::from_millis(2)).await;
            }
            hung.store(true, Ordering::SeqCst);
        }
    });
    let watching = planners.clone();
    let reports = fly_all(planners, &city, &e, Duration::from_millis(20), steps).await;
    hang.await.unwrap();
    check_flown(&reports, &reference);
    // The hung instance answered every query it held, after the deadline: late, none lost.
    let fallbacks: usize = reports.iter().map(|r| r.fallbacks.len()).sum();
    assert_eq!(late_and_lost(&watching).await, (fallbacks as u64, 0, 0), "every missed plan came late");
    // The hung instance keeps its token (its session is alive): each of its UAVs loses the
    // decisions in flight when it hung (one, or two when a worker was mid-decision) to a
    // timeout, then asks b. The others never notice.
    for (i, r) in reports.iter().enumerate() {
        let misses = r.fallbacks.len();
        if of_a.contains(&i) {
            assert!((1..=2).contains(&misses), "{}: {:?}", UAVS[i], r.fallbacks);
            assert!(r.fallbacks.iter().all(|f| f.reason.contains("no plan within")), "{:?}", r.fallbacks);
        } else {
            assert_eq!(misses, 0, "{}: {:?}", UAVS[i], r.fallbacks);
        }
    }
    assert!(b.metrics.plans() > 0);
    hung.store(false, Ordering::SeqCst);
    a.kill().await;
    b.kill().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_instance_that_never_answers_costs_its_uavs_one_decision_each() {
    let (city, e) = route();
    let reference = reference(&city, &e).await;
    let hub = format!("tcp/127.0.0.1:{}", free_port());
    let _router = open_as("router", vec![hub.clone()], vec![], None).await;
    let b = cloud("b2", &hub, &e).await;
    // A frozen process, as the network sees it: its token and queryable stay, no reply comes.
    let frozen = open_as("client", vec![], vec![hub.clone()], Some("c3")).await;
    let _token = frozen.liveliness().declare_token("dreamfly/f/_cloud/c3").await.unwrap();
    let held = Arc::new(std::sync::Mutex::new(Vec::new()));
    let _queryable = frozen
        .declare_queryable("dreamfly/f/*/plan/c3")
        .callback({
            let held = held.clone();
            move |q| held.lock().unwrap().push(q)
        })
        .await
        .unwrap();
    let of_c: Vec<usize> = (0..UAVS.len()).filter(|&i| owner(UAVS[i], &["b2", "c3"]) == "c3").collect();
    assert!(of_c.len() >= 2, "c has UAVs to strand");

    // An edge loop that gives up before the query's own timeout (it drops the plan future)
    // still ranks the silent instance last.
    let edge = open_as("client", vec![], vec![hub.clone()], None).await;
    let probe = planner_seeing(&edge, 2).await;
    let stranded = UAVS[of_c[0]];
    assert_eq!(probe.instances().ranked(stranded)[0], "c3");
    let rgb = vec![90u8; 8 * 8 * 3];
    let req = PlanRequest {
        version: PROTOCOL_VERSION,
        uav: stranded.into(),
        episode: "probe".into(),
        step: 0,
        instruction: e.instruction.clone(),
        image: ImagePayload::encode(ImageEncoding::Jpeg, 8, 8, &rgb).unwrap(),
        pose: e.start(),
        deadline_ms: DEADLINE_MS,
        sent_at_us: 0,
        memory_snapshot: None,
        vetoed: Vec::new(),
    };
    assert!(tokio::time::timeout(Duration::from_millis(50), probe.plan(req)).await.is_err());
    assert_eq!(probe.instances().ranked(stranded)[0], "b2");

    let mut planners = Vec::new();
    for _ in UAVS {
        let edge = open_as("client", vec![], vec![hub.clone()], None).await;
        planners.push(planner_seeing(&edge, 2).await);
    }
    let steps = Arc::new(UAVS.map(|_| AtomicU32::new(0)).into_iter().collect::<Vec<_>>());
    let mut watching = planners.clone();
    let reports = fly_all(planners, &city, &e, Duration::ZERO, steps).await;
    check_flown(&reports, &reference);
    // No answer ever came from the live instance: each held query (the probe's too, given up
    // by its caller) is unanswered.
    watching.push(probe);
    assert_eq!(late_and_lost(&watching).await, (0, 0, of_c.len() as u64 + 1));
    for (i, r) in reports.iter().enumerate() {
        let expected = usize::from(of_c.contains(&i));
        assert_eq!(r.fallbacks.len(), expected, "{}: {:?}", UAVS[i], r.fallbacks);
    }
    assert_eq!(held.lock().unwrap().len(), of_c.len() + 1, "the probe and each of c's UAVs asked it once");
    b.kill().await;
}
