//! The transition function on its own: named paths (what the loop publishes and acknowledges),
//! then every reachable machine of small configurations checked against the invariants, then
//! seeded random walks for the properties of whole flights.

use super::*;
use dreamfly_proto::PROTOCOL_VERSION;
use std::collections::{HashSet, VecDeque};

const T0: Duration = Duration::ZERO;

fn cfg(failsafe: Failsafe) -> FlightConfig {
    FlightConfig { deadline_ms: 100, max_misses: 2, failsafe, max_steps: 3, max_requests: 6, ..FlightConfig::default() }
}

fn order(id: &str, command: CommandKind) -> OperatorCommand {
    OperatorCommand { version: PROTOCOL_VERSION, id: id.into(), operator: "alice".into(), time_us: 0, command }
}

fn link_down() -> VehicleError {
    VehicleError::Link("no heartbeat".into())
}

fn refused() -> VehicleError {
    VehicleError::Refused { what: "GUIDED".into(), why: "not armable".into() }
}

fn late() -> PlanError {
    PlanError::Timeout { after_ms: 100 }
}

/// Feeds `events` (all at `T0`) and collects every output.
fn run(mut m: Machine, events: impl IntoIterator<Item = Event>, cfg: &FlightConfig) -> (Machine, Vec<Output>) {
    let mut all = Vec::new();
    for e in events {
        let (next, out) = m.on(e, T0, cfg);
        m = next;
        all.extend(out);
    }
    (m, all)
}

fn statuses(out: &[Output]) -> Vec<FlightStatus> {
    out.iter()
        .filter_map(|o| match o {
            Output::Publish { status, .. } => Some(*status),
            _ => None,
        })
        .collect()
}

fn reasons(out: &[Output]) -> Vec<Option<String>> {
    out.iter()
        .filter_map(|o| match o {
            Output::Publish { reason, .. } => Some(reason.clone()),
            _ => None,
        })
        .collect()
}

fn acks(out: &[Output]) -> Vec<(String, bool, String)> {
    out.iter()
        .filter_map(|o| match o {
            Output::Ack { command, accepted, message } => Some((command.id.clone(), *accepted, message.clone())),
            _ => None,
        })
        .collect()
}

fn ok() -> Event {
    Event::Vehicle(Ok(()))
}

fn none() -> Event {
    Event::Command(None)
}

fn mv() -> Event {
    Event::Planned(Ok(Decision::Move(Action::Forward3)))
}

/// Start, take off: the machine flying, about to poll the link.
fn airborne(cfg: &FlightConfig) -> Machine {
    run(Machine::new(), [Event::Start, ok()], cfg).0
}

/// One decision flown: poll, observe, plan, execute.
fn decision() -> [Event; 4] {
    [none(), ok(), mv(), ok()]
}

use FlightStatus as S;

#[test]
fn a_flight_publishes_idle_taking_off_flying_and_how_it_ended() {
    let c = cfg(Failsafe::Hover);
    let (m, out) = run(Machine::new(), [Event::Start], &c);
    assert_eq!((statuses(&out), &m.effect), (vec![S::Idle, S::TakingOff], &Effect::TakeOff));
    let (m, out) = run(m, [ok()], &c);
    assert_eq!((statuses(&out), &m.effect), (vec![S::Flying], &Effect::PollCommand));
    let (m, out) = run(m, decision(), &c);
    assert_eq!((statuses(&out), m.step, m.requests), (vec![S::Flying], 1, 1));
    let (m, out) = run(m, [none(), ok(), Event::Planned(Ok(Decision::End(EndReason::LiteStop)))], &c);
    assert!(out.is_empty());
    assert_eq!(m.effect, Effect::Hover(HoverFor::End(EndReason::LiteStop)), "the episode's end holds position");
    let (m, out) = run(m, [ok()], &c);
    assert_eq!(statuses(&out), [S::Stopped]);
    assert_eq!(m.outcome(), Some(&Outcome::Finished(EndReason::LiteStop)));
    assert_eq!(m.effect, Effect::Finish);
}

#[test]
fn a_missed_plan_hovers_at_once_then_publishes_the_fallback_and_paces() {
    let c = cfg(Failsafe::Hover);
    let (m, out) = run(airborne(&c), [none(), ok(), Event::Planned(Err(late()))], &c);
    assert!(out.is_empty(), "nothing before the hover: {out:?}");
    assert_eq!(m.effect, Effect::Hover(HoverFor::Miss { error: "no plan within 100 ms".into() }));
    let (m, out) = run(m, [ok()], &c);
    let reason = "no plan within 100 ms (miss 1 of 2)".to_string();
    assert_eq!(
        out,
        [
            Output::Fallback { reason: reason.clone(), step: 0 },
            Output::Publish { status: S::HoverFallback, reason: Some(reason), step: 0, misses: 1 }
        ]
    );
    assert_eq!((&m.state, &m.effect), (&FlightState::HoverFallback, &Effect::Pace));
    // The next answer resets the count and flies on.
    let (m, out) = run(m, [Event::Waited, none(), ok(), mv(), ok()], &c);
    assert_eq!((statuses(&out), m.misses, m.step, m.requests), (vec![S::Flying], 0, 1, 2));
}

#[test]
fn the_land_failsafe_publishes_landing_then_landed() {
    let c = cfg(Failsafe::Land);
    let miss = [Event::Planned(Err(late())), ok()];
    let (m, out) = run(airborne(&c), [none(), ok(), miss[0].clone(), miss[1].clone(), Event::Waited], &c);
    assert_eq!(statuses(&out), [S::HoverFallback]);
    let (m, out) = run(m, [none(), ok(), miss[0].clone(), miss[1].clone()], &c);
    let why = "failsafe Land after 2 misses".to_string();
    assert_eq!(statuses(&out), [S::Landing]);
    assert_eq!(m.effect, Effect::Land(LandFor::Failsafe { why: why.clone() }));
    let (m, out) = run(m, [ok()], &c);
    assert_eq!((statuses(&out), reasons(&out)), (vec![S::Landed], vec![Some(why)]));
    assert_eq!(m.outcome(), Some(&Outcome::Finished(EndReason::Failsafe)));
}

#[test]
fn the_return_failsafe_ends_stopped_and_the_hover_failsafe_spends_the_budget() {
    let c = cfg(Failsafe::ReturnToStart);
    let miss = [none(), ok(), Event::Planned(Err(late())), ok()];
    let (m, _) = run(airborne(&c), miss.clone().into_iter().chain([Event::Waited]).chain(miss.clone()), &c);
    assert_eq!(
        m.effect,
        Effect::ReturnToStart(ReturnFor::Failsafe { why: "failsafe ReturnToStart after 2 misses".into() })
    );
    let (m, out) = run(m, [ok()], &c);
    assert_eq!(statuses(&out), [S::Stopped]);
    assert_eq!(m.outcome(), Some(&Outcome::Finished(EndReason::Failsafe)));

    let c = cfg(Failsafe::Hover);
    let mut m = airborne(&c);
    let mut published = Vec::new();
    for _ in 0..c.max_requests {
        let out;
        (m, out) = run(m, miss.clone().into_iter().chain([Event::Waited]), &c);
        published.extend(statuses(&out));
    }
    assert_eq!(published, vec![S::HoverFallback; 6], "keeps hovering and asking");
    let (m, out) = run(m, [none()], &c);
    assert_eq!((statuses(&out), m.requests), (vec![S::Stopped], 6));
    assert_eq!(reasons(&out), [Some("failsafe: all 6 plan requests spent".to_string())]);
    assert_eq!(m.outcome(), Some(&Outcome::Finished(EndReason::Failsafe)));
}

#[test]
fn the_step_limit_ends_stopped() {
    let c = cfg(Failsafe::Hover);
    let (m, _) = run(airborne(&c), decision().into_iter().cycle().take(12), &c);
    assert_eq!(m.step, 3);
    let (m, out) = run(m, [none()], &c);
    assert_eq!((statuses(&out), reasons(&out)), (vec![S::Stopped], vec![Some("step limit: 3 decisions".into())]));
    assert_eq!(m.outcome(), Some(&Outcome::Finished(EndReason::StepLimit)));
}

#[test]
fn operator_hover_holds_until_resume_and_land_lands_with_acks() {
    let c = cfg(Failsafe::Hover);
    let by = Some("hold ordered by alice".to_string());
    let hover = order("c1", CommandKind::Hover);
    let (m, out) = run(airborne(&c), [Event::Command(Some(hover.clone()))], &c);
    assert!(out.is_empty(), "acknowledged once the vehicle holds");
    assert_eq!(m.effect, Effect::Hover(HoverFor::Operator(hover)));
    let (m, out) = run(m, [ok()], &c);
    assert_eq!(acks(&out), [("c1".into(), true, "holding position".into())]);
    assert_eq!((statuses(&out), reasons(&out)), (vec![S::Holding], vec![by.clone()]));
    // Nothing flies while holding: it polls, and waits between polls.
    let (m, out) = run(m, [none()], &c);
    assert!(out.is_empty());
    assert_eq!(m.effect, Effect::Wait(HOLD_POLL));
    let start = order("c2", CommandKind::StartMission { instruction: "elsewhere".into() });
    let (m, out) = run(m, [Event::Waited, Event::Command(Some(start))], &c);
    assert_eq!(acks(&out), [("c2".into(), false, "a mission is in progress: land first".into())]);
    assert_eq!((statuses(&out), reasons(&out)), (vec![S::Holding], vec![by.clone()]));
    let (m, out) = run(m, [Event::Command(Some(order("c3", CommandKind::Hover)))], &c);
    assert_eq!(acks(&out), [("c3".into(), true, "already holding".into())]);
    assert_eq!(statuses(&out), [S::Holding]);
    let (m, out) = run(m, [Event::Command(Some(order("c4", CommandKind::Resume)))], &c);
    assert_eq!(acks(&out), [("c4".into(), true, "resuming the mission".into())]);
    assert_eq!((statuses(&out), &m.effect), (vec![S::Flying], &Effect::Observe));
    // Resume when not holding is refused, and the flight goes on.
    let (m, _) = run(m, [ok(), mv(), ok()], &c);
    let (m, out) = run(m, [Event::Command(Some(order("c5", CommandKind::Resume)))], &c);
    assert_eq!(acks(&out), [("c5".into(), false, "not holding: nothing to resume".into())]);
    assert_eq!(m.effect, Effect::Observe);
    let (m, _) = run(m, [ok(), mv(), ok()], &c);
    let land = order("c6", CommandKind::Land);
    let (m, out) = run(m, [Event::Command(Some(land.clone()))], &c);
    let landing = Some("land ordered by alice".to_string());
    assert_eq!((statuses(&out), reasons(&out), acks(&out)), (vec![S::Landing], vec![landing.clone()], vec![]));
    assert_eq!(m.effect, Effect::Land(LandFor::Operator(land)));
    let (m, out) = run(m, [ok()], &c);
    assert_eq!(acks(&out), [("c6".into(), true, "landed".into())]);
    assert_eq!((statuses(&out), reasons(&out)), (vec![S::Landed], vec![landing]));
    assert_eq!(m.outcome(), Some(&Outcome::Finished(EndReason::Operator)));
}

#[test]
fn return_to_launch_ends_the_flight_once_the_vehicle_is_on_its_way_while_flying_or_holding() {
    let c = cfg(Failsafe::Hover);
    for held in [false, true] {
        let mut m = airborne(&c);
        if held {
            (m, _) = run(m, [Event::Command(Some(order("h", CommandKind::Hover))), ok()], &c);
            assert!(matches!(m.state, FlightState::Holding { .. }));
        }
        let rtl = order("r", CommandKind::ReturnToLaunch);
        let (m, out) = run(m, [Event::Command(Some(rtl.clone()))], &c);
        assert!(out.is_empty(), "acknowledged once the vehicle goes");
        assert_eq!(m.effect, Effect::ReturnToStart(ReturnFor::Operator(rtl)));
        let (m, out) = run(m, [ok()], &c);
        assert_eq!(acks(&out), [("r".into(), true, "returning to launch".into())]);
        assert_eq!(
            (statuses(&out), reasons(&out)),
            (vec![S::Stopped], vec![Some("return to launch ordered by alice".to_string())])
        );
        assert_eq!(m.outcome(), Some(&Outcome::Finished(EndReason::Operator)));
    }
}

#[test]
fn a_lost_link_is_published_per_try_waited_out_and_given_up_after_the_grace() {
    let c = cfg(Failsafe::Hover);
    let (m, _) = run(airborne(&c), [none()], &c);
    let (m, out) = m.on(Event::Vehicle(Err(link_down())), Duration::from_secs(100), &c);
    assert_eq!(out, [Output::Publish { status: S::LinkLost, reason: Some("no heartbeat".into()), step: 0, misses: 0 }]);
    assert_eq!(m.state, FlightState::LinkLost { since: Duration::from_secs(100) });
    assert_eq!(m.effect, Effect::Wait(LINK_RETRY));
    // Still lost 20 s later: published again, the outage counted from its start.
    let (m, _) = run(m, [Event::Waited, none()], &c);
    let (m, out) = m.on(Event::Vehicle(Err(link_down())), Duration::from_secs(120), &c);
    assert_eq!(statuses(&out), [S::LinkLost]);
    assert_eq!(m.state, FlightState::LinkLost { since: Duration::from_secs(100) });
    // Back: FLYING again, and the step is planned from the fresh observation.
    let (back, _) = run(m.clone(), [Event::Waited, none()], &c);
    let (back, out) = run(back, [ok()], &c);
    assert_eq!((statuses(&out), &back.effect, back.requests), (vec![S::Flying], &Effect::Plan, 1));
    // Or still lost past the grace: the flight ends LINK_LOST.
    let (m, _) = run(m, [Event::Waited, none()], &c);
    let (m, out) = m.on(Event::Vehicle(Err(link_down())), Duration::from_secs(131), &c);
    assert_eq!(statuses(&out), [S::LinkLost]);
    assert_eq!(
        m.outcome(),
        Some(&Outcome::LinkLost { seconds: 31.0, grace_s: 30.0, why: "no heartbeat".into() }),
        "{:?}",
        reasons(&out)
    );
    assert_eq!(m.effect, Effect::Finish);
}

#[test]
fn a_lost_link_while_executing_or_hovering_after_a_miss_is_waited_out_not_counted() {
    let c = cfg(Failsafe::Land);
    let (m, out) = run(airborne(&c), [none(), ok(), mv(), Event::Vehicle(Err(link_down()))], &c);
    assert_eq!((statuses(&out), m.step), (vec![S::LinkLost], 0), "not executed: the step is not counted");
    let (m, out) =
        run(m, [Event::Waited, none(), ok(), Event::Planned(Err(late())), Event::Vehicle(Err(link_down()))], &c);
    assert_eq!(statuses(&out), [S::Flying, S::LinkLost]);
    assert_eq!((m.misses, m.effect.clone()), (0, Effect::Wait(LINK_RETRY)), "a miss the hover did not follow");
}

#[test]
fn vehicle_failures_end_the_flight_with_a_published_status() {
    let c = cfg(Failsafe::Hover);
    // A refusal: STOPPED, with the vehicle's words.
    let (m, out) = run(airborne(&c), [none(), Event::Vehicle(Err(refused()))], &c);
    assert_eq!(statuses(&out), [S::Stopped]);
    assert_eq!(reasons(&out), [Some("vehicle refused GUIDED: not armable".into())]);
    assert_eq!(m.outcome(), Some(&Outcome::Vehicle(refused())));
    // A take-off that cannot reach the vehicle: LINK_LOST.
    let (m, out) = run(Machine::new(), [Event::Start, Event::Vehicle(Err(link_down()))], &c);
    assert_eq!(statuses(&out), [S::Idle, S::TakingOff, S::LinkLost]);
    assert_eq!(m.outcome(), Some(&Outcome::Vehicle(link_down())));
    // An operator's hover that cannot reach the vehicle ends it too (no ack: it was not done).
    let (m, out) =
        run(airborne(&c), [Event::Command(Some(order("h", CommandKind::Hover))), Event::Vehicle(Err(link_down()))], &c);
    assert_eq!((statuses(&out), acks(&out)), (vec![S::LinkLost], vec![]));
    assert!(m.state.is_ended());
    // The episode's end with the link gone is still the episode's end.
    let end = Event::Planned(Ok(Decision::End(EndReason::ActionStop)));
    let (m, out) = run(airborne(&c), [none(), ok(), end, Event::Vehicle(Err(link_down()))], &c);
    assert_eq!(statuses(&out), [S::Stopped]);
    assert_eq!(m.outcome(), Some(&Outcome::Finished(EndReason::ActionStop)));
}

#[test]
fn an_event_that_does_not_answer_the_effect_changes_nothing() {
    let c = cfg(Failsafe::Hover);
    for m in [Machine::new(), airborne(&c), run(airborne(&c), [none(), ok()], &c).0] {
        for e in [Event::Waited, Event::Planned(Err(late())), Event::Command(None), ok(), Event::Start] {
            if answers(&m.effect).contains(&e) {
                continue;
            }
            let (after, out) = m.clone().on(e.clone(), T0, &c);
            assert_eq!((&after, out.len()), (&m, 0), "{e:?} to {:?}", m.effect);
        }
    }
}

#[test]
fn decisions_follow_the_reply() {
    let reply = |termination, action| PlanReply {
        version: PROTOCOL_VERSION,
        uav: "u".into(),
        episode: "e".into(),
        step: 0,
        chunk: vec![action],
        action,
        p_stop: 0.0,
        threshold: 1.0,
        termination,
        timing: Default::default(),
        memory: Vec::new(),
        memory_snapshot: None,
        model_id: "m".into(),
        replied_at_us: 0,
    };
    use Termination as T;
    assert_eq!(Decision::of(&reply(T::None, Action::Left)), Decision::Move(Action::Left));
    assert_eq!(Decision::of(&reply(T::None, Action::Stop)), Decision::End(EndReason::ActionStop));
    assert_eq!(Decision::of(&reply(T::LiteStop, Action::Left)), Decision::End(EndReason::LiteStop));
    assert_eq!(Decision::of(&reply(T::ActionStop, Action::Left)), Decision::End(EndReason::ActionStop));
    assert_eq!(Decision::of(&reply(T::StepLimit, Action::Left)), Decision::End(EndReason::StepLimit));
}

// ---- every reachable machine ----

/// Every event that answers `effect`, each outcome the world can give (commands get `id`).
fn answers_with(effect: &Effect, id: &str) -> Vec<Event> {
    match effect {
        Effect::Start => vec![Event::Start],
        Effect::TakeOff
        | Effect::Observe
        | Effect::Execute(_)
        | Effect::Hover(_)
        | Effect::Land(_)
        | Effect::ReturnToStart(_) => {
            vec![ok(), Event::Vehicle(Err(link_down())), Event::Vehicle(Err(refused()))]
        }
        Effect::PollCommand => {
            let kinds = [
                CommandKind::Hover,
                CommandKind::Land,
                CommandKind::ReturnToLaunch,
                CommandKind::Resume,
                CommandKind::StartMission { instruction: "x".into() },
            ];
            std::iter::once(none()).chain(kinds.map(|k| Event::Command(Some(order(id, k))))).collect()
        }
        Effect::Plan => vec![
            mv(),
            Event::Planned(Ok(Decision::End(EndReason::ActionStop))),
            Event::Planned(Ok(Decision::End(EndReason::LiteStop))),
            Event::Planned(Err(late())),
        ],
        Effect::Pace | Effect::Wait(_) => vec![Event::Waited],
        Effect::Finish => vec![],
    }
}

fn answers(effect: &Effect) -> Vec<Event> {
    answers_with(effect, "c")
}

/// The command an effect is carrying out, whose ack follows the vehicle's result.
fn carried(effect: &Effect) -> Option<&OperatorCommand> {
    match effect {
        Effect::Hover(HoverFor::Operator(c))
        | Effect::Land(LandFor::Operator(c))
        | Effect::ReturnToStart(ReturnFor::Operator(c)) => Some(c),
        _ => None,
    }
}

/// The invariants of one transition `m --e--> (n, out)`.
fn check(m: &Machine, e: &Event, n: &Machine, out: &[Output], c: &FlightConfig) {
    let ctx = || format!("{m:?}\n --{e:?}-->\n{n:?}\n{out:?}");
    let published = statuses(out);
    // An ended flight is over: nothing changes, nothing is sent.
    if m.state.is_ended() {
        assert!(n == m && out.is_empty(), "{}", ctx());
        return;
    }
    // An event that answers nothing changes nothing (checked on its own above); a real answer
    // always moves the machine on.
    if n == m && out.is_empty() {
        assert!(!answers(&m.effect).contains(e), "stuck: {}", ctx());
        return;
    }
    // Every change of phase is published in the transition that makes it, and the last
    // telemetry of a transition is the state it leaves the machine in.
    if n.state.status() != m.state.status() {
        assert!(!published.is_empty(), "unpublished change: {}", ctx());
    }
    if let Some(last) = published.last() {
        assert_eq!(*last, n.state.status(), "{}", ctx());
    }
    for o in out {
        if let Output::Publish { step, misses, .. } = o {
            assert_eq!((*step, *misses), (n.step, n.misses), "{}", ctx());
        }
    }
    // STOPPED and LANDED are published only as the flight ends; an ended machine finishes,
    // and only an ended one does, with one terminal status.
    for s in &published {
        if matches!(s, S::Stopped | S::Landed) {
            assert!(n.state.is_ended(), "{}", ctx());
        }
    }
    assert_eq!(n.state.is_ended(), n.effect == Effect::Finish, "{}", ctx());
    if let FlightState::Ended { status, .. } = &n.state {
        assert!(matches!(status, S::Stopped | S::Landed | S::LinkLost), "{}", ctx());
        assert_eq!(published.iter().filter(|s| *s == status).count(), 1, "{}", ctx());
        // LANDED means the vehicle said it landed.
        if *status == S::Landed {
            assert!(matches!(m.effect, Effect::Land(_)) && *e == ok(), "{}", ctx());
        }
    }
    // Idle is only the beginning; TAKING_OFF only after it.
    assert!(n.state != FlightState::Idle || *n == Machine::new(), "{}", ctx());
    if published.contains(&S::TakingOff) {
        assert_eq!((published[0], m), (S::Idle, &Machine::new()), "{}", ctx());
    }
    // Nothing moves without a plan for it, and a miss hovers at once, before anything else.
    if let Effect::Execute(a) = n.effect {
        assert_eq!(*e, Event::Planned(Ok(Decision::Move(a))), "{}", ctx());
    }
    if matches!(e, Event::Planned(Err(_))) {
        assert!(out.is_empty() && matches!(n.effect, Effect::Hover(HoverFor::Miss { .. })), "{}", ctx());
    }
    // While holding the vehicle is only polled for the next command, or handed its return to
    // launch (it holds until the return takes over); landing only lands.
    if let FlightState::Holding { .. } = n.state {
        let next = &n.effect;
        let allowed = matches!(next, Effect::PollCommand | Effect::Wait(HOLD_POLL))
            || matches!(next, Effect::ReturnToStart(ReturnFor::Operator(_)));
        assert!(allowed, "{}", ctx());
    }
    if n.state == FlightState::Landing {
        assert!(matches!(n.effect, Effect::Land(_)), "{}", ctx());
    }
    // The limits hold, and each request is counted as it is made.
    assert!(n.step <= c.max_steps && n.requests <= c.max_requests, "{}", ctx());
    if c.failsafe != Failsafe::Hover {
        assert!(n.misses <= c.max_misses, "{}", ctx());
    }
    assert_eq!(n.requests - m.requests, (n.effect == Effect::Plan) as u32, "requests: {}", ctx());
    assert!(n.step == m.step || (n.step == m.step + 1 && matches!(m.effect, Effect::Execute(_))), "{}", ctx());
    // A fallback is a hover after a miss, counted once.
    let fallbacks = out.iter().filter(|o| matches!(o, Output::Fallback { .. })).count();
    let after_miss = matches!(m.effect, Effect::Hover(HoverFor::Miss { .. })) && *e == ok();
    assert_eq!(fallbacks, after_miss as usize, "{}", ctx());
    if after_miss {
        assert_eq!(n.misses, m.misses + 1, "{}", ctx());
    }
    // Acks answer the command just polled, or the one whose hover, land or return just
    // finished — those are acknowledged only once done.
    for (id, ..) in acks(out) {
        let polled = matches!(e, Event::Command(Some(c)) if c.id == id);
        let done = carried(&m.effect).is_some_and(|c| c.id == id) && *e == ok();
        assert!(polled || done, "{}", ctx());
    }
    if let (Effect::PollCommand, Event::Command(Some(_))) = (&m.effect, e) {
        let acked = acks(out).len();
        assert_eq!(acked + carried(&n.effect).is_some() as usize, 1, "one ack or one carried command: {}", ctx());
    }
}

/// Explores every machine reachable from `Machine::new()` under `c`, at two times (the
/// beginning, and long past the link grace), checking every transition.
fn explore(c: &FlightConfig) -> (usize, HashSet<FlightStatus>, Vec<Outcome>) {
    let times = [T0, Duration::from_secs_f64(c.link_grace_s * 4.0)];
    let mut seen = HashSet::new();
    let mut queue = VecDeque::from([Machine::new()]);
    let mut published = HashSet::new();
    let mut outcomes = Vec::new();
    seen.insert(format!("{:?}", Machine::new()));
    while let Some(m) = queue.pop_front() {
        if let Some(o) = m.outcome()
            && !outcomes.contains(o)
        {
            outcomes.push(o.clone());
        }
        for e in answers(&m.effect) {
            for at in times {
                let (n, out) = m.clone().on(e.clone(), at, c);
                check(&m, &e, &n, &out, c);
                published.extend(statuses(&out));
                if seen.insert(format!("{n:?}")) {
                    queue.push_back(n);
                }
            }
        }
        // Ended machines ignore everything, answers or not.
        if m.state.is_ended() {
            for e in [Event::Start, ok(), none(), mv(), Event::Waited] {
                let (n, out) = m.clone().on(e.clone(), T0, c);
                check(&m, &e, &n, &out, c);
            }
        }
    }
    (seen.len(), published, outcomes)
}

#[test]
fn every_reachable_machine_keeps_the_invariants_and_every_status_is_published() {
    for failsafe in [Failsafe::Hover, Failsafe::Land, Failsafe::ReturnToStart] {
        let c = cfg(failsafe);
        let (machines, published, outcomes) = explore(&c);
        assert!(machines > 100, "{failsafe:?}: only {machines} machines");
        let all = [
            S::Idle,
            S::TakingOff,
            S::Flying,
            S::HoverFallback,
            S::Holding,
            S::Stopped,
            S::Landing,
            S::Landed,
            S::LinkLost,
        ];
        for s in all {
            assert!(published.contains(&s), "{failsafe:?}: {s:?} never published");
        }
        let mut ends: Vec<EndReason> = outcomes
            .iter()
            .filter_map(|o| match o {
                Outcome::Finished(r) => Some(*r),
                _ => None,
            })
            .collect();
        ends.sort_by_key(|r| format!("{r:?}"));
        ends.dedup();
        let want = [
            EndReason::ActionStop,
            EndReason::Failsafe,
            EndReason::LiteStop,
            EndReason::Operator,
            EndReason::StepLimit,
        ];
        assert_eq!(ends.len(), want.len(), "{failsafe:?}: {ends:?}");
        assert!(outcomes.iter().any(|o| matches!(o, Outcome::LinkLost { .. })), "{failsafe:?}");
        assert!(outcomes.iter().any(|o| matches!(o, Outcome::Vehicle(_))), "{failsafe:?}");
    }
}

// ---- whole flights, at random ----

/// SplitMix64: a small seeded generator, so every walk can be replayed from its seed.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

#[test]
fn random_flights_end_in_a_terminal_status_and_never_fly_after_landing() {
    let configs = [cfg(Failsafe::Hover), cfg(Failsafe::Land), cfg(Failsafe::ReturnToStart)];
    for seed in 0..3000u64 {
        let mut rng = Rng(seed);
        let c = &configs[seed as usize % configs.len()];
        let mut m = Machine::new();
        let mut clock = Duration::ZERO;
        let mut published = Vec::new();
        let mut commands = Vec::new();
        let mut acked: Vec<String> = Vec::new();
        for i in 0..400 {
            if m.state.is_ended() {
                break;
            }
            // Mostly a real answer; now and then one that answers nothing.
            let mut options = answers_with(&m.effect, &format!("c{i}"));
            let e = if rng.below(10) == 0 || options.is_empty() {
                vec![Event::Waited, none(), ok(), mv(), Event::Start].swap_remove(rng.below(5))
            } else {
                options.swap_remove(rng.below(options.len()))
            };
            clock += Duration::from_secs(rng.below(8) as u64);
            let before = m.clone();
            let (n, out) = m.on(e.clone(), clock, c);
            check(&before, &e, &n, &out, c);
            if let Event::Command(Some(cmd)) = &e
                && answers(&before.effect).contains(&none())
            {
                commands.push(cmd.id.clone());
            }
            acked.extend(acks(&out).into_iter().map(|(id, ..)| id));
            published.extend(statuses(&out));
            m = n;
        }
        let ctx = format!("seed {seed}: {published:?}");
        assert_eq!(published[..2], [S::Idle, S::TakingOff], "{ctx}");
        // Never flying (or anything) after LANDED without a new mission (a new machine).
        if let Some(i) = published.iter().position(|s| *s == S::Landed) {
            assert_eq!(i, published.len() - 1, "{ctx}");
        }
        // Every ack answers a command, once.
        let mut unique = acked.clone();
        unique.sort();
        unique.dedup();
        assert_eq!(unique.len(), acked.len(), "{ctx}");
        assert!(acked.iter().all(|id| commands.contains(id)), "{ctx}");
        if let FlightState::Ended { status, outcome } = &m.state {
            // Every terminal path passes through its terminal status, as the last telemetry.
            assert_eq!(published.last(), Some(status), "{ctx}");
            // A flight that ended well answered every command it was given.
            if matches!(outcome, Outcome::Finished(_)) {
                assert_eq!(acked.len(), commands.len(), "{ctx}: {commands:?} vs {acked:?}");
            }
        }
    }
}

#[test]
fn a_vetoed_move_hovers_says_why_and_plans_the_same_step_again_without_a_miss() {
    let c = cfg(Failsafe::Land);
    let (m, _) = run(Machine::new(), [Event::Start, ok(), none(), ok(), mv()], &c);
    assert_eq!(m.effect, Effect::Execute(Action::Forward3));
    let why = "envelope: Forward3 needs 3.5 m free, the vehicle senses 1.0 m".to_string();
    let (m, out) = m.on(Event::Vetoed(why.clone()), T0, &c);
    assert_eq!(m.effect, Effect::Hover(HoverFor::Veto { reason: why.clone() }));
    assert_eq!(out, [Output::Veto { action: Action::Forward3, reason: why.clone(), step: 0 }]);
    let (m, out) = m.on(ok(), T0, &c);
    assert_eq!((statuses(&out), reasons(&out)), (vec![FlightStatus::Flying], vec![Some(why)]));
    assert_eq!((m.step, m.misses, &m.effect), (0, 0, &Effect::PollCommand));
    let (m, _) = run(m, [none(), ok()], &c);
    assert_eq!((m.step, m.requests, &m.effect), (0, 2, &Effect::Plan), "the same step, asked again");
}
