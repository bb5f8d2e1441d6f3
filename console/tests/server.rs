//! The console server end to end: auth on every route, commands onto Zenoh with the
//! operator's name, the WebSocket stream built from recorded messages, back-pressure.

use axum::body::Body;
use axum::http::{Request, StatusCode, header};
use dreamfly_console::config::{ConsoleConfig, OperatorConfig};
use dreamfly_console::{App, http, ingest};
use dreamfly_proto::keys::{Topic, UavKey};
use dreamfly_proto::{
    Action, DecisionEvent, FlightStatus, OperatorCommand, PROTOCOL_VERSION, Pose, SlotSummary, Telemetry, Termination,
    Timing, decode, encode,
};
use futures_util::{SinkExt, StreamExt};
use http_body_util::BodyExt;
use serde_json::Value;
use std::time::Duration;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tower::ServiceExt;

const TOKEN: &str = "alice-secret-token-0123456789";
const FLEET: &str = "t";

async fn app(client_queue: usize) -> App {
    let mut z = zenoh::Config::default();
    z.insert_json5("scouting/multicast/enabled", "false").unwrap();
    z.insert_json5("listen/endpoints", "[]").unwrap();
    let session = zenoh::open(z).await.unwrap();
    let mut cfg = ConsoleConfig::new(FLEET, OperatorConfig { name: "alice".into(), token: TOKEN.into() });
    cfg.client_queue = client_queue;
    App::new(&cfg, session).unwrap()
}

fn telemetry(uav: &str, step: u32, status: FlightStatus) -> Telemetry {
    Telemetry {
        version: PROTOCOL_VERSION,
        uav: uav.into(),
        time_us: 1,
        seq: 1,
        status,
        reason: None,
        pose: Pose::new(1.0, 2.0, 30.0, 0.0),
        mode: "sim".into(),
        episode: Some("ep".into()),
        step,
        instruction: Some("fly to the red tower".into()),
        last_latency_ms: Some(40.0),
        consecutive_misses: 0,
        collisions: 0,
        ack: None,
        notices: Vec::new(),
        world: None,
        battery: None,
        goal: None,
    }
}

fn event(uav: &str, step: u32) -> DecisionEvent {
    DecisionEvent {
        version: PROTOCOL_VERSION,
        uav: uav.into(),
        episode: "ep".into(),
        step,
        time_us: 1,
        instruction: "fly to the red tower".into(),
        pose: Pose::new(step as f64, 0.0, 30.0, 0.0),
        chunk: vec![Action::Forward9, Action::TurnLeft, Action::Up, Action::Stop],
        action: Action::Forward9,
        p_stop: 0.3,
        threshold: 0.8,
        termination: Termination::None,
        memory: (0..16)
            .map(|i| SlotSummary {
                index: i,
                valid: i < 2,
                has_prototype: false,
                age: 1,
                source_step: step,
                bbox: [0.0, 0.0, 1.0, 1.0],
                utility: 0.5,
                crop: None,
            })
            .collect(),
        timing: Timing { total_ms: 30.0, batch_size: 1, ..Timing::default() },
        model_id: "test".into(),
    }
}

fn key(uav: &str, t: Topic) -> String {
    UavKey::new(FLEET, uav).unwrap().key(t)
}

/// Feeds a message through the same path the Zenoh subscriber uses.
fn feed<T: serde::Serialize>(app: &App, uav: &str, t: Topic, msg: &T) {
    ingest::ingest(&key(uav, t), &encode(msg).unwrap(), &app.state, &app.hub);
}

async fn call(app: &App, req: Request<Body>) -> (StatusCode, axum::http::HeaderMap, Value) {
    let r = http::router(app.clone()).oneshot(req).await.unwrap();
    let (status, headers) = (r.status(), r.headers().clone());
    let bytes = r.into_body().collect().await.unwrap().to_bytes();
    (status, headers, serde_json::from_slice(&bytes).unwrap_or(Value::Null))
}

fn get(path: &str, auth: Option<(&str, &str)>) -> Request<Body> {
    let mut b = Request::get(path);
    if let Some((k, v)) = auth {
        b = b.header(k, v);
    }
    b.body(Body::empty()).unwrap()
}

fn post_json(path: &str, auth: Option<(&str, &str)>, body: String) -> Request<Body> {
    let mut b = Request::post(path).header(header::CONTENT_TYPE, "application/json");
    if let Some((k, v)) = auth {
        b = b.header(k, v);
    }
    b.body(Body::from(body)).unwrap()
}

fn bearer() -> Option<(&'static str, &'static str)> {
    Some(("authorization", "Bearer alice-secret-token-0123456789"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_api_route_needs_an_operator_and_login_sets_a_session() {
    let app = app(16).await;
    feed(&app, "u1", Topic::Telemetry, &telemetry("u1", 0, FlightStatus::Flying));
    for path in ["/api/fleet", "/api/uav/u1", "/api/uav/u1/camera.jpg", "/api/uav/u1/slot/0.png", "/api/stats", "/ws"] {
        assert_eq!(call(&app, get(path, None)).await.0, StatusCode::UNAUTHORIZED, "{path}");
        let wrong = Some(("authorization", "Bearer not-the-token-at-all-nope"));
        assert_eq!(call(&app, get(path, wrong)).await.0, StatusCode::UNAUTHORIZED, "{path}");
    }
    let cmd = post_json("/api/uav/u1/command", None, r#"{"kind":"hover"}"#.into());
    assert_eq!(call(&app, cmd).await.0, StatusCode::UNAUTHORIZED);
    let (code, _, _) = call(&app, post_json("/api/login", None, r#"{"token":"guess"}"#.into())).await;
    assert_eq!(code, StatusCode::UNAUTHORIZED);
    let (code, headers, body) = call(&app, post_json("/api/login", None, format!(r#"{{"token":"{TOKEN}"}}"#))).await;
    assert_eq!((code, body["operator"].as_str()), (StatusCode::OK, Some("alice")));
    let cookie = headers[header::SET_COOKIE].to_str().unwrap();
    assert!(cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"), "{cookie}");
    assert!(cookie.contains(&format!("Max-Age={}", 12 * 3600)) && !cookie.contains("Secure"), "{cookie}");
    let session = cookie.split(';').next().unwrap().to_string();
    let (code, _, fleet) = call(&app, get("/api/fleet", Some(("cookie", &session)))).await;
    assert_eq!(code, StatusCode::OK);
    assert_eq!(fleet["uavs"][0]["status"], "FLYING");
    assert_eq!(fleet["stats"]["unauthorized"], 14);
    // The UI itself is public; it asks for a login.
    let (code, _, _) = call(&app, get("/", None)).await;
    assert_eq!(code, StatusCode::OK);
    let r = http::router(app.clone()).oneshot(get("/assets/app.js", None)).await.unwrap();
    assert_eq!(r.headers()[header::CONTENT_TYPE], "text/javascript");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn commands_reach_zenoh_with_the_operator_and_bad_bodies_are_refused() {
    let app = app(16).await;
    let sub = app.session.declare_subscriber(key("u1", Topic::Command)).await.unwrap();
    feed(&app, "u1", Topic::Telemetry, &telemetry("u1", 0, FlightStatus::Flying));
    let (code, _, body) = call(
        &app,
        post_json(
            "/api/uav/u1/command",
            bearer(),
            r#"{"kind":"start_mission","instruction":"land on the roof"}"#.into(),
        ),
    )
    .await;
    assert_eq!(code, StatusCode::ACCEPTED);
    let sample = tokio::time::timeout(Duration::from_secs(5), sub.recv_async()).await.unwrap().unwrap();
    let cmd: OperatorCommand = decode(&sample.payload().to_bytes()).unwrap();
    assert_eq!((cmd.operator.as_str(), cmd.id.as_str()), ("alice", body["id"].as_str().unwrap()));
    assert!(
        matches!(cmd.command, dreamfly_proto::CommandKind::StartMission { ref instruction } if instruction == "land on the roof")
    );

    let huge = format!(r#"{{"kind":"start_mission","instruction":"{}"}}"#, "a".repeat(20_000));
    assert_eq!(call(&app, post_json("/api/uav/u1/command", bearer(), huge)).await.0, StatusCode::PAYLOAD_TOO_LARGE);
    let (code, _, _) =
        call(&app, post_json("/api/uav/u1/command", bearer(), r#"{"kind":"self_destruct"}"#.into())).await;
    assert!(code.is_client_error(), "{code}");
    let (code, _, _) = call(&app, post_json("/api/uav/u1/command", bearer(), "{not json".into())).await;
    assert_eq!(code, StatusCode::BAD_REQUEST);
    let blank = r#"{"kind":"start_mission","instruction":"  "}"#.to_string();
    assert_eq!(call(&app, post_json("/api/uav/u1/command", bearer(), blank)).await.0, StatusCode::UNPROCESSABLE_ENTITY);
    let hover = r#"{"kind":"hover"}"#.to_string();
    assert_eq!(call(&app, post_json("/api/uav/nobody/command", bearer(), hover)).await.0, StatusCode::NOT_FOUND);
    assert!(
        tokio::time::timeout(Duration::from_millis(300), sub.recv_async()).await.is_err(),
        "refused ones never sent"
    );
    assert_eq!(app.hub.counters.snapshot().commands_sent, 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn another_origins_page_can_neither_command_nor_log_out_nor_open_the_feed() {
    let app = app(16).await;
    let sub = app.session.declare_subscriber(key("u1", Topic::Command)).await.unwrap();
    feed(&app, "u1", Topic::Telemetry, &telemetry("u1", 0, FlightStatus::Flying));
    let (_, headers, _) = call(&app, post_json("/api/login", None, format!(r#"{{"token":"{TOKEN}"}}"#))).await;
    let session = headers[header::SET_COOKIE].to_str().unwrap().split(';').next().unwrap().to_string();
    let from = |origin: Option<&str>, site: Option<&str>, path: &str, body: &str| {
        let mut b = Request::post(path)
            .header(header::CONTENT_TYPE, "application/json")
            .header(header::HOST, "127.0.0.1:8080")
            .header(header::COOKIE, &session);
        if let Some(o) = origin {
            b = b.header(header::ORIGIN, o);
        }
        if let Some(s) = site {
            b = b.header("sec-fetch-site", s);
        }
        b.body(Body::from(body.to_string())).unwrap()
    };
    let hover = r#"{"kind":"hover"}"#;
    for (origin, site) in [(Some("http://127.0.0.1:9999"), None), (Some("null"), None), (None, Some("same-site"))] {
        let (code, headers, body) = call(&app, from(origin, site, "/api/uav/u1/command", hover)).await;
        assert_eq!(code, StatusCode::FORBIDDEN, "{origin:?} {site:?}: {body}");
        assert_eq!(headers[header::X_FRAME_OPTIONS], "DENY");
        assert_eq!(call(&app, from(origin, site, "/api/logout", "")).await.0, StatusCode::FORBIDDEN);
    }
    let mut upgrade = get("/ws", Some(("cookie", &session)));
    for (k, v) in [
        ("host", "127.0.0.1:8080"),
        ("origin", "http://127.0.0.1:9999"),
        ("connection", "upgrade"),
        ("upgrade", "websocket"),
        ("sec-websocket-version", "13"),
        ("sec-websocket-key", "dGhlIHNhbXBsZSBub25jZQ=="),
    ] {
        upgrade.headers_mut().insert(k, v.parse().unwrap());
    }
    assert_eq!(call(&app, upgrade).await.0, StatusCode::FORBIDDEN, "the live feed from another origin");
    assert!(tokio::time::timeout(Duration::from_millis(300), sub.recv_async()).await.is_err(), "nothing was sent");
    assert_eq!(app.hub.counters.snapshot().forbidden_origin, 7);
    // The console's own page, and a script with no browser headers, still may.
    let (code, _, _) =
        call(&app, from(Some("http://127.0.0.1:8080"), Some("same-origin"), "/api/uav/u1/command", hover)).await;
    assert_eq!(code, StatusCode::ACCEPTED);
    assert_eq!(call(&app, from(None, None, "/api/uav/u1/command", hover)).await.0, StatusCode::ACCEPTED);
    assert_eq!(call(&app, get("/api/fleet", Some(("cookie", &session)))).await.0, StatusCode::OK, "still logged in");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_response_forbids_framing_sniffing_and_caching_the_api() {
    let app = app(16).await;
    for (path, api) in [("/", false), ("/assets/app.js", false), ("/api/fleet", true), ("/api/login", true)] {
        let (_, h, _) = call(&app, get(path, bearer())).await;
        assert!(h[header::CONTENT_SECURITY_POLICY].to_str().unwrap().contains("frame-ancestors 'none'"), "{path}");
        assert_eq!(h[header::X_CONTENT_TYPE_OPTIONS], "nosniff", "{path}");
        assert_eq!(h[header::X_FRAME_OPTIONS], "DENY", "{path}");
        assert_eq!(h.get(header::CACHE_CONTROL).is_some_and(|v| v == "no-store"), api, "{path}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_guesser_is_throttled_even_when_it_finally_guesses_right() {
    let app = app(16).await;
    for i in 0..dreamfly_console::guard::MAX_FAILURES {
        let (code, _, _) = call(&app, post_json("/api/login", None, format!(r#"{{"token":"guess-{i}"}}"#))).await;
        assert_eq!(code, StatusCode::UNAUTHORIZED);
    }
    let (code, headers, body) = call(&app, post_json("/api/login", None, format!(r#"{{"token":"{TOKEN}"}}"#))).await;
    assert_eq!(code, StatusCode::TOO_MANY_REQUESTS, "{body}");
    assert!(headers[header::RETRY_AFTER].to_str().unwrap().parse::<u64>().unwrap() >= 55);
    assert_eq!(call(&app, get("/api/fleet", bearer())).await.0, StatusCode::TOO_MANY_REQUESTS, "bearer tokens too");
    let s = app.hub.counters.snapshot();
    assert_eq!((s.unauthorized, s.throttled), (10, 2));
}

async fn serve(app: &App) -> (String, tokio::sync::oneshot::Sender<()>) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    tokio::spawn(dreamfly_console::serve(app.clone(), listener, async {
        let _ = stopped.await;
    }));
    (format!("ws://{addr}/ws"), stop)
}

async fn connect(
    url: &str,
) -> tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>> {
    let mut req = url.into_client_request().unwrap();
    req.headers_mut().insert("authorization", format!("Bearer {TOKEN}").parse().unwrap());
    tokio_tungstenite::connect_async(req).await.unwrap().0
}

async fn next_json<S>(ws: &mut S) -> Value
where
    S: futures_util::Stream<
            Item = Result<tokio_tungstenite::tungstenite::Message, tokio_tungstenite::tungstenite::Error>,
        > + Unpin,
{
    loop {
        let m = tokio::time::timeout(Duration::from_secs(5), ws.next()).await.unwrap().unwrap().unwrap();
        if let tokio_tungstenite::tungstenite::Message::Text(t) = m {
            return serde_json::from_str(&t).unwrap();
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_websocket_streams_recorded_messages_and_never_garbage() {
    let app = app(64).await;
    feed(&app, "u1", Topic::Telemetry, &telemetry("u1", 0, FlightStatus::Flying));
    let (url, _stop) = serve(&app).await;
    let mut ws = connect(&url).await;
    let hello = next_json(&mut ws).await;
    assert_eq!((hello["type"].as_str(), hello["operator"].as_str()), (Some("hello"), Some("alice")));
    let first = next_json(&mut ws).await;
    assert_eq!((first["type"].as_str(), first["summary"]["uav"].as_str()), (Some("uav"), Some("u1")));
    // This browser shows u1's page; a second one stays on the fleet page.
    watch(&mut ws, Some("u1")).await;
    let mut fleet = connect(&url).await;
    let _ = (next_json(&mut fleet).await, next_json(&mut fleet).await);
    tokio::time::sleep(Duration::from_millis(200)).await;

    // Over real Zenoh this time: garbage first, then a decision.
    app.session.put(key("u1", Topic::Event), b"\xc1not msgpack".to_vec()).await.unwrap();
    app.session.put(key("u1", Topic::Event), encode(&event("u1", 0)).unwrap()).await.unwrap();
    let summary = next_json(&mut ws).await;
    assert_eq!((summary["type"].as_str(), summary["summary"]["p_stop"].as_f64()), (Some("uav"), Some(0.3)));
    let ev = next_json(&mut ws).await;
    assert_eq!(ev["type"], "event");
    assert_eq!(ev["event"]["chunk"], serde_json::json!(["forward_9m", "turn_left", "up", "stop"]));
    assert_eq!(ev["event"]["memory"].as_array().unwrap().len(), 16);
    assert_eq!(app.hub.counters.snapshot().malformed.event, 1);

    // The telemetry answering decision 0 completes its latency breakdown.
    feed(&app, "u1", Topic::Telemetry, &telemetry("u1", 1, FlightStatus::HoverFallback));
    let s = next_json(&mut ws).await;
    assert_eq!(s["summary"]["status"], "HOVER_FALLBACK");
    let ev = next_json(&mut ws).await;
    assert_eq!((ev["event"]["step"].as_u64(), ev["event"]["network_ms"].as_f64()), (Some(0), Some(10.0)));
    let alert = next_json(&mut ws).await;
    assert_eq!((alert["type"].as_str(), alert["alert"]["kind"].as_str()), (Some("alert"), Some("hover_fallback")));

    // The fleet page got the summaries (coalesced to the latest per half second), the alert
    // (not held back), and no decision.
    let alerts = summaries_until(&mut fleet, |f| f["summary"]["status"] == "HOVER_FALLBACK").await;
    assert_eq!(alerts.iter().map(|a| a["alert"]["kind"].as_str()).collect::<Vec<_>>(), [Some("hover_fallback")]);
    // Back on the fleet page, the watcher gets no more decisions either; a message that is not a
    // watch is ignored and the feed goes on.
    ws.send(Message::Text("{\"watch\": 5}".into())).await.unwrap();
    watch(&mut ws, None).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    feed(&app, "u1", Topic::Event, &event("u1", 1));
    feed(&app, "u1", Topic::Telemetry, &telemetry("u1", 2, FlightStatus::Flying));
    for socket in [&mut ws, &mut fleet] {
        summaries_until(socket, |f| f["summary"]["step"] == 2).await;
    }
}

/// Reads frames (batches unpacked) until one satisfies `done`; every one on the way must be a
/// UAV summary or an alert (every browser gets those), and the alerts are returned.
async fn summaries_until<S>(ws: &mut S, done: impl Fn(&Value) -> bool) -> Vec<Value>
where
    S: futures_util::Stream<
            Item = Result<tokio_tungstenite::tungstenite::Message, tokio_tungstenite::tungstenite::Error>,
        > + Unpin,
{
    let mut alerts = Vec::new();
    let mut queued = std::collections::VecDeque::new();
    loop {
        let f = match queued.pop_front() {
            Some(f) => f,
            None => next_json(ws).await,
        };
        if f["type"] == "batch" {
            queued.extend(f["frames"].as_array().expect("a batch has frames").iter().cloned());
            continue;
        }
        if f["type"] == "alert" {
            alerts.push(f);
            continue;
        }
        assert_eq!(f["type"], "uav", "only summaries and alerts: {f}");
        if done(&f) {
            return alerts;
        }
    }
}

/// Tells the console which UAV's page this browser shows.
async fn watch<S: futures_util::Sink<Message> + Unpin>(ws: &mut S, uav: Option<&str>)
where
    S::Error: std::fmt::Debug,
{
    ws.send(Message::Text(serde_json::json!({ "watch": uav }).to_string().into())).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_browser_that_does_not_read_loses_old_frames_and_never_slows_ingestion() {
    let app = app(8).await;
    let (url, _stop) = serve(&app).await;
    let mut stalled = connect(&url).await;
    let _hello = next_json(&mut stalled).await;
    watch(&mut stalled, Some("u1")).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    let started = std::time::Instant::now();
    // Far more than the socket buffers hold: the push task blocks on the socket, its queue
    // overflows, and the ingesting side carries on regardless.
    for step in 0..20_000 {
        feed(&app, "u1", Topic::Event, &event("u1", step));
    }
    let took = started.elapsed();
    assert!(took < Duration::from_secs(20), "ingestion took {took:?}");
    assert_eq!(app.hub.counters.snapshot().events, 20_000);
    let mut lagged = None;
    for _ in 0..100_000 {
        let f = next_json(&mut stalled).await;
        if f["type"] == "lagged" {
            lagged = f["dropped"].as_u64();
            break;
        }
    }
    let dropped = lagged.expect("a lagged frame");
    assert!(dropped > 0);
    assert!(app.hub.counters.snapshot().ws_dropped >= dropped);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fleet_command_reaches_every_online_uav_and_the_log_shows_who_sent_it() {
    let app = app(16).await;
    let sub = app.session.declare_subscriber(format!("dreamfly/{FLEET}/*/command")).await.unwrap();
    for u in ["u1", "u2"] {
        feed(&app, u, Topic::Telemetry, &telemetry(u, 0, FlightStatus::Flying));
    }
    let (code, _, body) = call(&app, post_json("/api/fleet/command", bearer(), r#"{"kind":"hover"}"#.into())).await;
    assert_eq!(code, StatusCode::ACCEPTED);
    assert_eq!(body["ids"].as_object().map(|o| o.len()), Some(2));
    assert_eq!((body["offline"].as_array().map(Vec::len), body["failed"].as_array().map(Vec::len)), (Some(0), Some(0)));
    let mut reached = Vec::new();
    for _ in 0..2 {
        let s = tokio::time::timeout(Duration::from_secs(5), sub.recv_async()).await.unwrap().unwrap();
        let cmd: OperatorCommand = decode(&s.payload().to_bytes()).unwrap();
        assert_eq!((cmd.operator.as_str(), &cmd.command), ("alice", &dreamfly_proto::CommandKind::Hover));
        // The console's own subscriber logs it as it logs another console's.
        ingest::ingest(s.key_expr().as_str(), &s.payload().to_bytes(), &app.state, &app.hub);
        reached.push(s.key_expr().as_str().to_string());
    }
    reached.sort();
    assert_eq!(reached, [key("u1", Topic::Command), key("u2", Topic::Command)]);
    let (_, _, u1) = call(&app, get("/api/uav/u1", bearer())).await;
    assert_eq!(
        (u1["commands"][0]["operator"].as_str(), u1["commands"][0]["command"].as_str()),
        (Some("alice"), Some("hold"))
    );
    assert_eq!(u1["summary"]["last_command"]["id"], body["ids"]["u1"]);

    // A mission is per UAV: refused for the fleet, nothing sent.
    let mission = r#"{"kind":"start_mission","instruction":"everyone to the tower"}"#.to_string();
    assert_eq!(
        call(&app, post_json("/api/fleet/command", bearer(), mission)).await.0,
        StatusCode::UNPROCESSABLE_ENTITY
    );
    assert_eq!(
        call(&app, post_json("/api/fleet/command", None, r#"{"kind":"land"}"#.into())).await.0,
        StatusCode::UNAUTHORIZED
    );
    assert!(tokio::time::timeout(Duration::from_millis(300), sub.recv_async()).await.is_err());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn alerts_are_listed_and_acknowledged_by_name() {
    let app = app(16).await;
    feed(&app, "u1", Topic::Telemetry, &telemetry("u1", 0, FlightStatus::Flying));
    let mut lost = telemetry("u1", 1, FlightStatus::LinkLost);
    lost.reason = Some("no heartbeat for 2.0 s".into());
    feed(&app, "u1", Topic::Telemetry, &lost);
    let (code, _, body) = call(&app, get("/api/alerts", bearer())).await;
    assert_eq!(code, StatusCode::OK);
    let alert = &body["alerts"][0];
    assert_eq!((alert["kind"].as_str(), alert["severity"].as_str()), (Some("link_lost"), Some("warning")));
    assert_eq!(alert["message"], "vehicle link lost: no heartbeat for 2.0 s");
    assert!(alert["acked_by"].is_null());
    let id = alert["id"].as_u64().unwrap();
    assert_eq!(call(&app, get("/api/alerts", None)).await.0, StatusCode::UNAUTHORIZED);
    let ack =
        |path: String| Request::post(path).header("authorization", bearer().unwrap().1).body(Body::empty()).unwrap();
    let (code, _, acked) = call(&app, ack(format!("/api/alerts/{id}/ack"))).await;
    assert_eq!((code, acked["acked_by"].as_str()), (StatusCode::OK, Some("alice")));
    assert_eq!(call(&app, ack("/api/alerts/999/ack".into())).await.0, StatusCode::NOT_FOUND);
    assert_eq!(call(&app, ack("/api/alerts/x/ack".into())).await.0, StatusCode::NOT_FOUND);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn past_flights_are_listed_and_replayed_and_maps_served_from_their_directories_only() {
    use dreamfly_proto::recording::Recorder;
    let dir = tempfile::tempdir().unwrap();
    let (recordings, maps) = (dir.path().join("recordings"), dir.path().join("maps"));
    let mut rec = Recorder::create(&recordings.join("u1-ep.mcap")).unwrap();
    for step in 0..3 {
        let mut t = telemetry("u1", step, FlightStatus::Flying);
        t.time_us = 1_000_000 * (u64::from(step) + 1);
        t.world = Some("env_sim_grid_01".into());
        rec.telemetry(&t);
    }
    rec.finish().unwrap();
    std::fs::write(recordings.join("notes.txt"), b"not a flight").unwrap();
    std::fs::create_dir_all(&maps).unwrap();
    std::fs::write(maps.join("env_sim_grid_01.json"), br#"{"x_min":-10,"x_max":10,"y_min":-10,"y_max":10}"#).unwrap();
    std::fs::write(dir.path().join("secret.json"), b"{}").unwrap();

    let mut z = zenoh::Config::default();
    z.insert_json5("scouting/multicast/enabled", "false").unwrap();
    z.insert_json5("listen/endpoints", "[]").unwrap();
    let session = zenoh::open(z).await.unwrap();
    let mut cfg = ConsoleConfig::new(FLEET, OperatorConfig { name: "alice".into(), token: TOKEN.into() });
    cfg.recordings = Some(recordings);
    cfg.maps = Some(maps);
    let app = App::new(&cfg, session).unwrap();

    let (code, _, list) = call(&app, get("/api/flights", bearer())).await;
    assert_eq!(code, StatusCode::OK);
    assert_eq!(
        list["flights"].as_array().unwrap().iter().map(|f| f["name"].as_str()).collect::<Vec<_>>(),
        [Some("u1-ep.mcap")]
    );
    let (code, _, t) = call(&app, get("/api/flights/u1-ep.mcap", bearer())).await;
    assert_eq!(code, StatusCode::OK);
    assert_eq!((t["uav"].as_str(), t["world"].as_str()), (Some("u1"), Some("env_sim_grid_01")));
    assert_eq!(
        t["telemetry"].as_array().unwrap().iter().map(|p| p["time_ms"].as_u64()).collect::<Vec<_>>(),
        [Some(1000), Some(2000), Some(3000)]
    );
    for bad in ["/api/flights/..%2Fsecret.json", "/api/flights/notes.txt", "/api/flights/none.mcap"] {
        assert_eq!(call(&app, get(bad, bearer())).await.0, StatusCode::NOT_FOUND, "{bad}");
    }
    assert_eq!(call(&app, get("/api/flights/u1-ep.mcap/camera/0", bearer())).await.0, StatusCode::NOT_FOUND);
    assert_eq!(call(&app, get("/api/flights", None)).await.0, StatusCode::UNAUTHORIZED);

    let (code, _, bounds) = call(&app, get("/api/maps/env_sim_grid_01.json", bearer())).await;
    assert_eq!((code, bounds["x_max"].as_f64()), (StatusCode::OK, Some(10.0)));
    for bad in ["/api/maps/..%2Fsecret.json", "/api/maps/env_sim_grid_01.png", "/api/maps/x.txt"] {
        assert_eq!(call(&app, get(bad, bearer())).await.0, StatusCode::NOT_FOUND, "{bad}");
    }
}
