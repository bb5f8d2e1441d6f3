//! The edge loop against in-process planners in the simulator: normal flight, late plans,
//! failsafes and replies that answer the wrong request. Timings are asserted, not hoped for.

use dreamfly_edge::flight::{Failsafe, FlightConfig, Link, Mission, fly};
use dreamfly_edge::replay::ReplayPlanner;
use dreamfly_edge::sim_vehicle::SimVehicle;
use dreamfly_edge::vehicle::Vehicle;
use dreamfly_proto::{
    CameraFrame, CommandKind, FlightStatus, OperatorCommand, PROTOCOL_VERSION, PlanError, PlanReply, PlanRequest,
    Planner, Telemetry,
};
use dreamfly_sim::city::{City, CitySpec, Style};
use dreamfly_sim::dataset::Episode;
use dreamfly_sim::metrics::EndReason;
use dreamfly_sim::splits::{self, EnvGroup, SplitSpec};
use std::sync::Arc;
use std::time::Duration;

fn route() -> (Arc<City>, Episode) {
    let spec = SplitSpec {
        name: "t".into(),
        routes_per_env: 1,
        route_seed: 5,
        envs: vec![EnvGroup { style: Style::BigCity, seeds: vec![2] }],
        ..Default::default()
    };
    let ep = splits::generate(&spec, &|| {}).remove(0).episodes.remove(0);
    (Arc::new(City::generate(CitySpec::new(2, Style::BigCity))), ep)
}

fn mission(e: &Episode) -> Mission {
    Mission { uav: "uav0".into(), episode: "ep0".into(), instruction: e.instruction.clone(), goal: Some(e.goal()) }
}

fn vehicle(city: &Arc<City>, e: &Episode) -> SimVehicle {
    SimVehicle::new(city.clone(), e.start(), e.pitch_deg(), 64)
}

/// Hover must be commanded within the deadline plus this, every time.
const HOVER_BOUND: Duration = Duration::from_millis(50);

#[tokio::test]
async fn expert_replay_flies_the_route_through_the_loop() {
    let (city, e) = route();
    let planner = ReplayPlanner::new(e.actions.clone());
    let mut v = vehicle(&city, &e);
    let mut statuses = Vec::new();
    let mut batteries = Vec::new();
    let r = fly(&planner, &mut v, &mission(&e), &FlightConfig::default(), &mut |t: Telemetry| {
        statuses.push(t.status);
        batteries.push(t.battery.and_then(|b| b.modelled.then_some(b.percent)).flatten());
    })
    .await
    .unwrap();
    let m = r.trajectory(e.goal()).metrics();
    assert!(m.success && m.ne < 1e-6, "{m:?}");
    // The modelled battery: full at the start, drained by every action and metre flown.
    let drained = dreamfly_edge::sim_vehicle::DRAIN_PER_ACTION * r.poses.len() as f64
        + dreamfly_edge::sim_vehicle::DRAIN_PER_METRE * r.path_length;
    assert_eq!(batteries[0], Some(100.0));
    let last = batteries.last().copied().flatten().unwrap();
    assert!((f64::from(last) - (100.0 - drained)).abs() < 1e-3, "{last} after {drained} % drained");
    assert_eq!((r.end, r.collisions, r.fallbacks.len()), (EndReason::ActionStop, 0, 0));
    assert_eq!(r.poses.len(), e.actions.len() - 1);
    // Every state the flight went through, published: on the ground, up, flying, stopped.
    assert_eq!(statuses[..3], [FlightStatus::Idle, FlightStatus::TakingOff, FlightStatus::Flying]);
    assert_eq!(statuses.last(), Some(&FlightStatus::Stopped));
    assert_eq!(statuses.len(), 3 + r.poses.len() + 1, "{statuses:?}");
}

#[tokio::test]
async fn a_flight_at_its_step_limit_ends_stopped_and_says_why() {
    let (city, e) = route();
    let planner = ReplayPlanner::new(e.actions.clone());
    let mut v = vehicle(&city, &e);
    let cfg = FlightConfig { max_steps: 2, ..FlightConfig::default() };
    let mut tel = Vec::new();
    let r = fly(&planner, &mut v, &mission(&e), &cfg, &mut |t: Telemetry| tel.push(t)).await.unwrap();
    assert_eq!((r.end, r.poses.len()), (EndReason::StepLimit, 2));
    let last = tel.last().unwrap();
    assert_eq!(
        (last.status, last.reason.as_deref(), last.step),
        (FlightStatus::Stopped, Some("step limit: 2 decisions"), 2)
    );
    let seqs: Vec<u64> = tel.iter().map(|t| t.seq).collect();
    assert_eq!(seqs, (1..=tel.len() as u64).collect::<Vec<_>>(), "numbered in order");
}

/// A vehicle landed between missions takes off again on the next one.
#[tokio::test]
async fn a_landed_sim_vehicle_takes_off_for_the_next_flight() {
    let (city, e) = route();
    let planner = ReplayPlanner::new(e.actions.clone());
    let mut v = vehicle(&city, &e);
    v.land().await.unwrap();
    let cfg = FlightConfig { max_steps: 1, ..FlightConfig::default() };
    let mut tel = Vec::new();
    fly(&planner, &mut v, &mission(&e), &cfg, &mut |t: Telemetry| tel.push(t)).await.unwrap();
    assert_eq!(tel[..2].iter().map(|t| t.status).collect::<Vec<_>>(), [FlightStatus::Idle, FlightStatus::TakingOff]);
    assert_eq!(
        (tel[0].pose.z, tel[2].pose.z),
        (0.0, e.start().z),
        "IDLE on the ground, FLYING at the start's altitude"
    );
}

#[tokio::test]
async fn late_plans_hover_within_the_bound_then_resume() {
    let (city, e) = route();
    let deadline = Duration::from_millis(120);
    let late = Duration::from_millis(400);
    // Two on-time answers, three late ones, then on time again.
    let delays = vec![Duration::ZERO, Duration::ZERO, late, late, late, Duration::ZERO];
    let planner = ReplayPlanner::new(e.actions.clone()).with_delays(delays);
    let mut v = vehicle(&city, &e);
    let cfg = FlightConfig { deadline_ms: deadline.as_millis() as u32, ..FlightConfig::default() };
    let mut tel = Vec::new();
    let r = fly(&planner, &mut v, &mission(&e), &cfg, &mut |t: Telemetry| tel.push(t)).await.unwrap();
    assert_eq!(r.fallbacks.len(), 3);
    for f in &r.fallbacks {
        assert!(f.hover_issued_after >= deadline, "{:?}", f.hover_issued_after);
        assert!(
            f.hover_issued_after <= deadline + HOVER_BOUND,
            "hover issued {:?} after the request",
            f.hover_issued_after
        );
        assert_eq!(f.step, 2, "retries stay at the step that had no plan");
        assert!(f.reason.contains("no plan within 120 ms"), "{}", f.reason);
    }
    assert!(v.hovers >= 3);
    let fallback_tel: Vec<&Telemetry> = tel.iter().filter(|t| t.status == FlightStatus::HoverFallback).collect();
    assert_eq!(fallback_tel.len(), 3);
    assert!(fallback_tel.iter().all(|t| t.reason.as_deref().is_some_and(|r| r.contains("no plan"))));
    assert_eq!(fallback_tel.last().map(|t| t.consecutive_misses), Some(3));
    // It resumed and still reached the goal.
    assert!(r.trajectory(e.goal()).metrics().success);
    assert_eq!(r.end, EndReason::ActionStop);
}

#[tokio::test]
async fn dead_planner_triggers_the_failsafe() {
    let (city, e) = route();
    let planner = ReplayPlanner::new(e.actions.clone()).with_delays(vec![Duration::from_secs(10)]);
    let mut v = vehicle(&city, &e);
    let cfg = FlightConfig { deadline_ms: 50, max_misses: 3, failsafe: Failsafe::Land, ..FlightConfig::default() };
    let mut tel = Vec::new();
    let r = fly(&planner, &mut v, &mission(&e), &cfg, &mut |t: Telemetry| tel.push(t)).await.unwrap();
    assert_eq!((r.end, r.fallbacks.len(), r.requests), (EndReason::Failsafe, 3, 3));
    assert_eq!(v.pose().z, 0.0, "landed");
    let statuses: Vec<FlightStatus> = tel.iter().map(|t| t.status).collect();
    assert_eq!(statuses[statuses.len() - 2..], [FlightStatus::Landing, FlightStatus::Landed]);
    assert!(tel.last().unwrap().reason.as_deref().is_some_and(|r| r.contains("failsafe Land after 3 misses")));
    // With the hover failsafe it keeps trying until the request budget is spent.
    let mut v = vehicle(&city, &e);
    let cfg = FlightConfig {
        deadline_ms: 20,
        max_misses: 3,
        failsafe: Failsafe::Hover,
        max_requests: 8,
        ..FlightConfig::default()
    };
    let mut last = None;
    let r = fly(&planner, &mut v, &mission(&e), &cfg, &mut |t: Telemetry| last = Some(t)).await.unwrap();
    assert_eq!((r.end, r.fallbacks.len()), (EndReason::Failsafe, 8));
    assert_eq!(v.pose(), e.start(), "never moved without a plan");
    let last = last.unwrap();
    assert_eq!(
        (last.status, last.reason.as_deref()),
        (FlightStatus::Stopped, Some("failsafe: all 8 plan requests spent"))
    );
}

/// Answers for the wrong step: a late reply to an earlier request must never be executed.
struct WrongStep(ReplayPlanner);

impl Planner for WrongStep {
    async fn plan(&self, req: PlanRequest) -> Result<PlanReply, PlanError> {
        let mut r = self.0.plan(req).await?;
        r.step += 1;
        Ok(r)
    }
}

#[tokio::test]
async fn replies_to_another_request_are_misses() {
    let (city, e) = route();
    let planner = WrongStep(ReplayPlanner::new(e.actions.clone()));
    let mut v = vehicle(&city, &e);
    let cfg = FlightConfig { max_misses: 2, failsafe: Failsafe::ReturnToStart, ..FlightConfig::default() };
    let r = fly(&planner, &mut v, &mission(&e), &cfg, &mut |_: Telemetry| {}).await.unwrap();
    assert_eq!(r.end, EndReason::Failsafe);
    assert!(r.fallbacks.iter().all(|f| f.reason.contains("does not answer")), "{:?}", r.fallbacks);
    assert!(r.poses.is_empty());
}

/// Telemetry and camera frames recorded; operator commands handed out once the loop has
/// sent `after` telemetry messages, one per poll.
struct ScriptedLink {
    script: Vec<(usize, OperatorCommand)>,
    telemetry: Vec<Telemetry>,
    frames: usize,
}

impl Link for ScriptedLink {
    fn telemetry(&mut self, t: Telemetry) {
        self.telemetry.push(t);
    }
    fn camera(&mut self, _: CameraFrame) {
        self.frames += 1;
    }
    fn command(&mut self) -> Option<OperatorCommand> {
        let ready = self.script.first().is_some_and(|(after, _)| self.telemetry.len() >= *after);
        ready.then(|| self.script.remove(0).1)
    }
}

fn order(id: &str, command: CommandKind) -> OperatorCommand {
    OperatorCommand { version: PROTOCOL_VERSION, id: id.into(), operator: "alice".into(), time_us: 0, command }
}

#[tokio::test]
async fn operator_hover_holds_until_resume_and_land_ends_the_episode() {
    let (city, e) = route();
    let planner = ReplayPlanner::new(e.actions.clone());
    let mut v = vehicle(&city, &e);
    // Telemetry 0–2: IDLE, TAKING_OFF, FLYING; then one FLYING per decision.
    let mut link = ScriptedLink {
        script: vec![
            (5, order("c1", CommandKind::Hover)),
            (6, order("c2", CommandKind::StartMission { instruction: "elsewhere".into() })),
            (7, order("c3", CommandKind::Resume)),
            (9, order("c4", CommandKind::Resume)),
            (11, order("c5", CommandKind::Land)),
        ],
        telemetry: Vec::new(),
        frames: 0,
    };
    let r = fly(&planner, &mut v, &mission(&e), &FlightConfig::default(), &mut link).await.unwrap();
    assert_eq!(r.end, EndReason::Operator);
    assert_eq!(v.pose().z, 0.0, "landed");
    let acks: Vec<(String, bool)> =
        link.telemetry.iter().filter_map(|t| t.ack.clone()).map(|a| (a.command_id, a.accepted)).collect();
    let expected = [("c1", true), ("c2", false), ("c3", true), ("c4", false), ("c5", true)];
    assert_eq!(acks, expected.map(|(id, ok)| (id.to_string(), ok)));
    let statuses: Vec<FlightStatus> = link.telemetry.iter().map(|t| t.status).collect();
    // Two decisions flown, held (while a start_mission was refused), resumed, flown, landed.
    assert_eq!(
        &statuses[3..8],
        &[
            FlightStatus::Flying,
            FlightStatus::Flying,
            FlightStatus::Holding,
            FlightStatus::Holding,
            FlightStatus::Flying
        ]
    );
    assert_eq!(statuses[statuses.len() - 2..], [FlightStatus::Landing, FlightStatus::Landed]);
    let held_at = link.telemetry[5].pose;
    assert_eq!(link.telemetry[6].pose, held_at, "nothing moved while holding");
    assert_eq!(link.telemetry[7].pose, held_at, "resumed from where it held");
    assert!(v.hovers >= 1 && r.poses.len() >= 4);
    assert_eq!(link.frames as u32, r.requests, "one camera frame per observation");
    assert!(link.telemetry.iter().all(|t| t.goal == Some(e.goal())));
}

/// A simulated vehicle whose link drops for observations number `drop_from..drop_to`, and for
/// its first `hover_drops` hovers.
struct Flaky {
    inner: SimVehicle,
    calls: u32,
    drop_from: u32,
    drop_to: u32,
    hover_drops: u32,
}

impl Vehicle for Flaky {
    fn mode(&self) -> String {
        self.inner.mode()
    }
    fn pose(&self) -> dreamfly_proto::Pose {
        self.inner.pose()
    }
    async fn observe(&mut self) -> Result<dreamfly_proto::ImagePayload, dreamfly_edge::vehicle::VehicleError> {
        self.calls += 1;
        if (self.drop_from..self.drop_to).contains(&self.calls) {
            return Err(dreamfly_edge::vehicle::VehicleError::Link("no heartbeat".into()));
        }
        self.inner.observe().await
    }
    async fn execute(
        &mut self,
        a: dreamfly_proto::Action,
    ) -> Result<dreamfly_edge::vehicle::Executed, dreamfly_edge::vehicle::VehicleError> {
        self.inner.execute(a).await
    }
    async fn hover(&mut self) -> Result<(), dreamfly_edge::vehicle::VehicleError> {
        if self.hover_drops > 0 {
            self.hover_drops -= 1;
            return Err(dreamfly_edge::vehicle::VehicleError::Link("no heartbeat".into()));
        }
        self.inner.hover().await
    }
    async fn land(&mut self) -> Result<(), dreamfly_edge::vehicle::VehicleError> {
        self.inner.land().await
    }
    async fn return_to_start(&mut self) -> Result<(), dreamfly_edge::vehicle::VehicleError> {
        self.inner.return_to_start().await
    }
}

#[tokio::test]
async fn a_lost_vehicle_link_is_reported_and_waited_out_then_given_up() {
    let (city, e) = route();
    let planner = ReplayPlanner::new(e.actions.clone());
    let mut v = Flaky { inner: vehicle(&city, &e), calls: 0, drop_from: 3, drop_to: 6, hover_drops: 0 };
    let mut tel = Vec::new();
    let r =
        fly(&planner, &mut v, &mission(&e), &FlightConfig::default(), &mut |t: Telemetry| tel.push(t)).await.unwrap();
    let lost: Vec<&Telemetry> = tel.iter().filter(|t| t.status == FlightStatus::LinkLost).collect();
    assert_eq!(lost.len(), 3, "one LINK_LOST per failed observation");
    assert!(lost.iter().all(|t| t.reason.as_deref() == Some("no heartbeat") && t.step == 2));
    assert_eq!(r.requests as usize, e.actions.len(), "no plan requested while the link was down");
    assert!(r.trajectory(e.goal()).metrics().success, "resumed and reached the goal");

    let mut v = Flaky { inner: vehicle(&city, &e), calls: 0, drop_from: 1, drop_to: u32::MAX, hover_drops: 0 };
    let cfg = FlightConfig { link_grace_s: 0.4, ..FlightConfig::default() };
    let started = std::time::Instant::now();
    let err = fly(&planner, &mut v, &mission(&e), &cfg, &mut |_: Telemetry| {}).await.unwrap_err();
    assert!(err.to_string().contains("link lost"), "{err}");
    assert!(started.elapsed() < Duration::from_secs(2), "gave up after the grace");
}

/// The plan is late and the vehicle's link is gone when the edge tries to hover: that is a
/// lost link (reported, waited out), not the end of the flight.
#[tokio::test]
async fn a_hover_that_meets_a_lost_link_is_link_lost_not_a_crash() {
    let (city, e) = route();
    let late = Duration::from_millis(300);
    let planner = ReplayPlanner::new(e.actions.clone()).with_delays(vec![Duration::ZERO, late, Duration::ZERO]);
    let mut v = Flaky { inner: vehicle(&city, &e), calls: 0, drop_from: 0, drop_to: 0, hover_drops: 1 };
    let cfg = FlightConfig { deadline_ms: 100, ..FlightConfig::default() };
    let mut tel = Vec::new();
    let r = fly(&planner, &mut v, &mission(&e), &cfg, &mut |t: Telemetry| tel.push(t)).await.unwrap();
    let lost: Vec<&Telemetry> = tel.iter().filter(|t| t.status == FlightStatus::LinkLost).collect();
    assert_eq!(lost.len(), 1, "{:?}", tel.iter().map(|t| t.status).collect::<Vec<_>>());
    assert_eq!(lost[0].step, 1);
    assert!(r.trajectory(e.goal()).metrics().success, "flew on and reached the goal");
}

/// Flies 9 m ahead until the envelope vetoes that, then turns left: what a policy that honours
/// `vetoed` does (the DreamFly sampler never picks a vetoed first action). Stops at step 30.
struct Straight {
    requests: std::sync::Mutex<Vec<PlanRequest>>,
}

impl Planner for Straight {
    async fn plan(&self, req: PlanRequest) -> Result<PlanReply, PlanError> {
        use dreamfly_proto::Action;
        self.requests.lock().unwrap().push(req.clone());
        let action = match req.step {
            30.. => Action::Stop,
            _ if req.vetoed.contains(&Action::Forward9) => Action::TurnLeft,
            _ => Action::Forward9,
        };
        Ok(dreamfly_edge::replay::reply_with(req, vec![action], "straight"))
    }
}

#[tokio::test]
async fn the_envelope_refuses_moves_into_buildings_and_the_cloud_hears_which() {
    use dreamfly_proto::Action;
    use dreamfly_sim::dynamics::{self, Blocked, Limits};
    let (city, e) = route();
    // Without the envelope, straight ahead hits something (a building or the city's edge).
    let mut p = e.start();
    let blocked = (0..30).find_map(|_| {
        let out = dynamics::step(&city, &Limits::default(), &p, Action::Forward9);
        p = out.pose;
        out.blocked
    });
    assert!(blocked.is_some(), "this route's heading must run into something within 270 m");

    let straight = Straight { requests: Default::default() };
    let mut v = vehicle(&city, &e);
    let mut tel = Vec::new();
    let cfg = FlightConfig::default();
    let r = fly(&straight, &mut v, &mission(&e), &cfg, &mut |t: Telemetry| tel.push(t)).await.unwrap();
    assert_eq!(r.collisions, 0, "nothing was hit: {:?}", r.vetoes);
    assert!(!r.vetoes.is_empty(), "something was vetoed");
    assert!(r.vetoes.iter().all(|v| v.action == Action::Forward9 && v.reason.starts_with("envelope: ")));
    assert_eq!(r.end, EndReason::ActionStop);
    assert_eq!(v.hovers as usize, r.vetoes.len() + 1, "each veto hovered (and the Stop)");
    // The request after each veto names it, for the same step; the next step starts clean.
    let requests = straight.requests.lock().unwrap();
    for veto in &r.vetoes {
        let asked: Vec<_> = requests.iter().filter(|q| q.step == veto.step).collect();
        assert_eq!(asked.len(), 2, "step {} asked twice", veto.step);
        assert_eq!((asked[0].vetoed.as_slice(), asked[1].vetoed.as_slice()), (&[][..], &[Action::Forward9][..]));
    }
    // The console is told why, with the UAV still flying.
    let told: Vec<_> =
        tel.iter().filter(|t| t.reason.as_deref().is_some_and(|r| r.starts_with("envelope: "))).collect();
    assert_eq!(told.len(), r.vetoes.len());
    assert!(told.iter().all(|t| t.status == FlightStatus::Flying));
    if blocked == Some(Blocked::Collision) {
        assert!(r.vetoes.iter().any(|v| v.reason.contains("senses")), "a building was sensed: {:?}", r.vetoes);
    }
}
