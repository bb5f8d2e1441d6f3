//! The axum routes (docs/console.md lists them): the embedded UI, login, the fleet and UAV
//! views, images, operator commands onto Zenoh, and the WebSocket push.

use crate::auth::{AuthError, COOKIE, Operator, session_cookie};
use crate::flights::{FlightsError, Opened};
use crate::guard::{self, Peer};
use crate::hub::{Route, SUMMARY_PERIOD, bump};
use crate::ingest::lock;
use crate::state::{Frame, content_type};
use crate::{App, hub::Stats};
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{DefaultBodyLimit, FromRequestParts, Path, State};
use axum::http::request::Parts;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use dreamfly_proto::keys::{Topic, UavKey};
use dreamfly_proto::{CommandKind, ImagePayload, OperatorCommand, PROTOCOL_VERSION, Validate, encode, now_us};
use serde::Deserialize;
use serde_json::json;
use std::collections::HashMap;
use std::sync::Arc;
use tokio::sync::broadcast::error::RecvError;

/// Largest command body accepted (an instruction is at most 16 KiB of the protocol's limit,
/// so this leaves no room for anything else that big).
pub const MAX_COMMAND_BODY: usize = 16 * 1024;

/// Every route of the console, sharing `app`; docs/console.md is the API. The UI's files are
/// compiled in, so the binary needs nothing beside it.
pub fn router(app: App) -> Router {
    Router::new()
        .route("/", get(|| async { Html(include_str!("../assets/index.html")) }))
        .route("/assets/app.js", get(|| async { asset("text/javascript", include_str!("../assets/app.js")) }))
        .route("/assets/maps.js", get(|| async { asset("text/javascript", include_str!("../assets/maps.js")) }))
        .route("/assets/replay.js", get(|| async { asset("text/javascript", include_str!("../assets/replay.js")) }))
        .route("/assets/style.css", get(|| async { asset("text/css", include_str!("../assets/style.css")) }))
        .route("/api/login", post(login))
        .route("/api/logout", post(logout))
        .route("/api/me", get(|Authed(op): Authed| async move { Json(json!({ "operator": op.name })) }))
        .route("/api/fleet", get(fleet))
        .route("/api/stats", get(stats))
        .route("/api/uav/{uav}", get(uav))
        .route("/api/uav/{uav}/camera.jpg", get(camera))
        .route("/api/uav/{uav}/slot/{file}", get(slot))
        .route("/api/uav/{uav}/command", post(command).layer(DefaultBodyLimit::max(MAX_COMMAND_BODY)))
        .route("/api/fleet/command", post(fleet_command).layer(DefaultBodyLimit::max(MAX_COMMAND_BODY)))
        .route("/api/alerts", get(alerts))
        .route("/api/flights", get(flights))
        .route("/api/flights/{name}", get(flight))
        .route("/api/flights/{name}/camera/{index}", get(flight_camera))
        .route("/api/maps/{file}", get(map_file))
        .route("/api/alerts/{id}/ack", post(ack_alert))
        .route("/ws", get(ws))
        .layer(axum::middleware::from_fn_with_state(app.clone(), guard::protect))
        .with_state(app)
}

fn asset(kind: &'static str, body: &'static str) -> Response {
    ([(header::CONTENT_TYPE, kind)], body).into_response()
}

fn error(code: StatusCode, message: impl Into<String>) -> Response {
    (code, Json(json!({ "error": message.into() }))).into_response()
}

/// An authenticated operator, from the session cookie or a bearer token; anything else is a
/// logged, counted 401, and a peer that sent too many wrong credentials gets a 429 first.
pub struct Authed(pub Operator);

impl FromRequestParts<App> for Authed {
    type Rejection = Response;

    async fn from_request_parts(parts: &mut Parts, app: &App) -> Result<Self, Self::Rejection> {
        let peer = Peer::of(parts);
        if let Some(refused) = guard::throttled(app, peer) {
            return Err(refused);
        }
        app.auth.from_headers(&parts.headers).map(Authed).map_err(|e| {
            tracing::warn!(path = %parts.uri.path(), %peer, "refused: {e}");
            if matches!(e, AuthError::Rejected) {
                app.throttle.failed(peer);
            }
            bump(&app.hub.counters.unauthorized, 1);
            error(StatusCode::UNAUTHORIZED, e.to_string())
        })
    }
}

#[derive(Deserialize)]
struct Login {
    token: String,
}

/// The session cookie: as long-lived as the session, and `Secure` when the browser reached
/// the console over TLS (through a terminating proxy, which says so in `X-Forwarded-Proto`).
fn cookie(id: &str, ttl: std::time::Duration, headers: &axum::http::HeaderMap) -> String {
    let tls = headers.get("x-forwarded-proto").is_some_and(|v| v.as_bytes().eq_ignore_ascii_case(b"https"))
        || headers.get(header::ORIGIN).is_some_and(|v| v.as_bytes().starts_with(b"https://"));
    let secure = if tls { "; Secure" } else { "" };
    format!("{COOKIE}={id}; HttpOnly; SameSite=Strict; Path=/; Max-Age={}{secure}", ttl.as_secs())
}

async fn login(State(app): State<App>, peer: Peer, headers: axum::http::HeaderMap, body: Json<Login>) -> Response {
    if let Some(refused) = guard::throttled(&app, peer) {
        tracing::warn!(%peer, "login refused: too many failures from this address");
        return refused;
    }
    match app.auth.login(&body.token) {
        Ok((op, id)) => {
            tracing::info!(operator = %op.name, %peer, "logged in");
            app.throttle.succeeded(peer);
            let mut r = Json(json!({ "operator": op.name })).into_response();
            match HeaderValue::from_str(&cookie(&id, app.session_ttl, &headers)) {
                Ok(v) => drop(r.headers_mut().insert(header::SET_COOKIE, v)),
                Err(e) => return error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
            }
            r
        }
        Err(e @ AuthError::Random(_)) => error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
        Err(e) => {
            tracing::warn!(%peer, "login refused: {e}");
            app.throttle.failed(peer);
            bump(&app.hub.counters.unauthorized, 1);
            error(StatusCode::UNAUTHORIZED, "wrong token")
        }
    }
}

async fn logout(State(app): State<App>, Authed(_): Authed, headers: axum::http::HeaderMap) -> StatusCode {
    if let Some(id) = session_cookie(&headers) {
        app.auth.logout(&id);
    }
    StatusCode::NO_CONTENT
}

async fn fleet(State(app): State<App>, Authed(_): Authed) -> Response {
    let uavs = lock(&app.state).summaries();
    Json(json!({ "fleet": app.fleet, "uavs": uavs, "stats": app.hub.counters.snapshot() })).into_response()
}

async fn stats(State(app): State<App>, Authed(_): Authed) -> Json<Stats> {
    Json(app.hub.counters.snapshot())
}

async fn uav(State(app): State<App>, Authed(_): Authed, Path(uav): Path<String>) -> Response {
    match lock(&app.state).detail(&uav) {
        Some(d) => Json(d).into_response(),
        None => error(StatusCode::NOT_FOUND, format!("no UAV {uav:?} in fleet {}", app.fleet)),
    }
}

fn image(img: Option<&ImagePayload>, what: &str) -> Response {
    match img {
        Some(i) => ([(header::CONTENT_TYPE, content_type(i)), (header::CACHE_CONTROL, "no-store")], i.data.clone())
            .into_response(),
        None => error(StatusCode::NOT_FOUND, format!("no {what} yet")),
    }
}

async fn camera(State(app): State<App>, Authed(_): Authed, Path(uav): Path<String>) -> Response {
    image(lock(&app.state).camera(&uav), "camera frame")
}

async fn slot(State(app): State<App>, Authed(_): Authed, Path((uav, file)): Path<(String, String)>) -> Response {
    let Some(index) = file.strip_suffix(".png").and_then(|i| i.parse::<usize>().ok()) else {
        return error(StatusCode::NOT_FOUND, format!("{file:?} is not <slot>.png"));
    };
    image(lock(&app.state).crop(&uav, index), "crop for this slot")
}

async fn command(
    State(app): State<App>,
    Authed(op): Authed,
    Path(uav): Path<String>,
    body: Result<Json<CommandKind>, axum::extract::rejection::JsonRejection>,
) -> Response {
    let kind = match body {
        Ok(Json(k)) => k,
        Err(e) => return error(e.status(), e.body_text()),
    };
    if !lock(&app.state).contains(&uav) {
        return error(StatusCode::NOT_FOUND, format!("no UAV {uav:?} in fleet {}", app.fleet));
    }
    match send_command(&app, &op, &uav, kind).await {
        Ok(id) => (StatusCode::ACCEPTED, Json(json!({ "id": id }))).into_response(),
        Err(refused) => refused,
    }
}

/// Publishes one command to `uav` as `op`; its id, or the response that says why not.
async fn send_command(app: &App, op: &Operator, uav: &str, kind: CommandKind) -> Result<String, Response> {
    let key = UavKey::new(&app.fleet, uav).map_err(|e| error(StatusCode::BAD_REQUEST, format!("uav: {e}")))?;
    let id = crate::config::random_token().map_err(|e| error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?;
    let cmd =
        OperatorCommand { version: PROTOCOL_VERSION, id, operator: op.name.clone(), time_us: now_us(), command: kind };
    cmd.validate().map_err(|e| error(StatusCode::UNPROCESSABLE_ENTITY, e))?;
    let bytes = encode(&cmd).map_err(|e| error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?;
    app.session
        .put(key.key(Topic::Command), bytes)
        .await
        .map_err(|e| error(StatusCode::BAD_GATEWAY, format!("zenoh: {e}")))?;
    bump(&app.hub.counters.commands_sent, 1);
    tracing::info!(operator = %op.name, %uav, command = ?cmd.command, id = %cmd.id, "command sent");
    Ok(cmd.id)
}

/// The same command to every UAV the console sees online: a fleet-wide hold, resume, land or
/// return to launch (never a mission: one instruction for every UAV is not a plan).
async fn fleet_command(
    State(app): State<App>,
    Authed(op): Authed,
    body: Result<Json<CommandKind>, axum::extract::rejection::JsonRejection>,
) -> Response {
    let kind = match body {
        Ok(Json(k)) => k,
        Err(e) => return error(e.status(), e.body_text()),
    };
    if matches!(kind, CommandKind::StartMission { .. }) {
        return error(StatusCode::UNPROCESSABLE_ENTITY, "a mission is started per UAV, not for the whole fleet");
    }
    let (online, offline): (Vec<_>, Vec<_>) = lock(&app.state).summaries().into_iter().partition(|s| s.online);
    let mut sent = serde_json::Map::new();
    for s in &online {
        match send_command(&app, &op, &s.uav, kind.clone()).await {
            Ok(id) => drop(sent.insert(s.uav.clone(), id.into())),
            // Whatever went out stays out; the operator learns which UAVs it reached.
            Err(refused) if sent.is_empty() => return refused,
            Err(_) => break,
        }
    }
    let skipped: Vec<String> = offline.into_iter().map(|s| s.uav).collect();
    let missed: Vec<&str> = online.iter().map(|s| s.uav.as_str()).filter(|u| !sent.contains_key(*u)).collect();
    (StatusCode::ACCEPTED, Json(json!({ "ids": sent, "offline": skipped, "failed": missed }))).into_response()
}

fn flights_error(e: FlightsError) -> Response {
    let code = match e {
        FlightsError::BadName(_) | FlightsError::NotFound(_) | FlightsError::NotConfigured => StatusCode::NOT_FOUND,
        FlightsError::Unreadable(_) => StatusCode::UNPROCESSABLE_ENTITY,
    };
    error(code, e.to_string())
}

async fn flights(State(app): State<App>, Authed(_): Authed) -> Response {
    let flights = app.flights.clone();
    match tokio::task::spawn_blocking(move || flights.list()).await {
        Ok(Ok(list)) => Json(json!({ "flights": list })).into_response(),
        Ok(Err(FlightsError::NotConfigured)) => Json(json!({ "flights": [], "configured": false })).into_response(),
        Ok(Err(e)) => flights_error(e),
        Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    }
}

/// Parses a recording off the runtime (a long flight is megabytes).
async fn opened(app: &App, name: String) -> Result<Arc<Opened>, Response> {
    let flights = app.flights.clone();
    match tokio::task::spawn_blocking(move || flights.open(&name)).await {
        Ok(r) => r.map_err(flights_error),
        Err(e) => Err(error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string())),
    }
}

async fn flight(State(app): State<App>, Authed(_): Authed, Path(name): Path<String>) -> Response {
    match opened(&app, name).await {
        Ok(o) => Json(&o.timeline).into_response(),
        Err(refused) => refused,
    }
}

async fn flight_camera(
    State(app): State<App>,
    Authed(_): Authed,
    Path((name, index)): Path<(String, String)>,
) -> Response {
    let o = match opened(&app, name).await {
        Ok(o) => o,
        Err(refused) => return refused,
    };
    match index.parse::<usize>().ok().and_then(|i| o.camera.get(i)) {
        Some(img) => {
            let kind = if img.format == "png" { "image/png" } else { "image/jpeg" };
            ([(header::CONTENT_TYPE, kind)], img.data.clone()).into_response()
        }
        None => error(StatusCode::NOT_FOUND, format!("no camera frame {index:?} in this flight")),
    }
}

async fn map_file(State(app): State<App>, Authed(_): Authed, Path(file): Path<String>) -> Response {
    let maps = app.maps.clone();
    let name = file.clone();
    match tokio::task::spawn_blocking(move || maps.read(&name)).await {
        Ok(Some((kind, bytes))) => ([(header::CONTENT_TYPE, kind.content_type())], bytes).into_response(),
        Ok(None) => error(StatusCode::NOT_FOUND, format!("no map {file:?}")),
        Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    }
}

async fn alerts(State(app): State<App>, Authed(_): Authed) -> Response {
    Json(json!({ "alerts": lock(&app.state).alerts() })).into_response()
}

async fn ack_alert(State(app): State<App>, Authed(op): Authed, Path(id): Path<String>) -> Response {
    let Ok(id) = id.parse::<u64>() else {
        return error(StatusCode::NOT_FOUND, format!("{id:?} is not an alert id"));
    };
    let acked = lock(&app.state).ack_alert(id, &op.name);
    match acked {
        Ok((alert, frame)) => {
            tracing::info!(operator = %op.name, id, uav = %alert.uav, kind = ?alert.kind, "alert acknowledged");
            app.hub.publish(vec![frame]);
            Json(alert).into_response()
        }
        Err(e) => error(StatusCode::NOT_FOUND, e.to_string()),
    }
}

async fn ws(State(app): State<App>, Authed(op): Authed, upgrade: WebSocketUpgrade) -> Response {
    upgrade.on_upgrade(move |socket| push(app, op, socket))
}

/// What a browser says on its socket: which UAV's page it shows (`null`: the fleet page).
#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Watch {
    watch: Option<String>,
}

/// One browser: a hello, every UAV's summary, then the live frames until either side closes.
/// A UAV's decisions and camera notices are sent only while the browser says it watches that
/// UAV (`{"watch": "<uav>"}`; `{"watch": null}` for the fleet page, where it starts).
async fn push(app: App, op: Operator, mut socket: WebSocket) {
    let counters = app.hub.counters.clone();
    bump(&counters.ws_clients, 1);
    let mut rx = app.hub.subscribe();
    let op_name = op.name.clone();
    let mut first = vec![Frame::Hello { fleet: app.fleet.clone(), operator: op.name }];
    first.extend(lock(&app.state).summaries().into_iter().map(|summary| Frame::Uav { summary: Box::new(summary) }));
    let mut ok = true;
    for f in first {
        ok &= send(&mut socket, &f).await;
    }
    // The UAV whose page this browser shows, and the claim that makes the hub serialise its
    // decisions while it does.
    let mut watching: Option<(String, crate::hub::Watching)> = None;
    // The latest summary of each UAV not watched, until the next tick.
    let mut pending: HashMap<Arc<str>, Arc<str>> = HashMap::new();
    let mut tick = tokio::time::interval(SUMMARY_PERIOD);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    while ok {
        tokio::select! {
            r = rx.recv() => match r {
                Ok(out) => match out.route(watching.as_ref().map(|(u, _)| u.as_str())) {
                    Route::Now => ok = socket.send(Message::Text(out.text.as_ref().into())).await.is_ok(),
                    Route::Coalesce(uav) => drop(pending.insert(uav, out.text)),
                    Route::Skip => {}
                },
                Err(RecvError::Lagged(n)) => {
                    bump(&counters.ws_dropped, n);
                    ok = send(&mut socket, &Frame::Lagged { dropped: n }).await;
                }
                Err(RecvError::Closed) => ok = false,
            },
            _ = tick.tick(), if !pending.is_empty() => {
                // One WebSocket message per tick, `{"type": "batch", "frames": [...]}` (docs/
                // console.md): the texts are frames already, so nothing is serialised again.
                let texts: Vec<Arc<str>> = pending.drain().map(|(_, text)| text).collect();
                let batch = format!("{{\"type\":\"batch\",\"frames\":[{}]}}", texts.join(","));
                ok = socket.send(Message::Text(batch.into())).await.is_ok();
            }
            m = socket.recv() => match m {
                Some(Ok(Message::Text(t))) => match serde_json::from_str::<Watch>(&t) {
                    Ok(w) => {
                        // The newly watched UAV's summary is not held back.
                        if let Some(text) = w.watch.as_deref().and_then(|u| pending.remove(u)) {
                            ok &= socket.send(Message::Text(text.as_ref().into())).await.is_ok();
                        }
                        if w.watch.is_some() {
                            // Its page shows no other UAV.
                            pending.clear();
                        }
                        watching = w.watch.map(|u| {
                            let claim = app.hub.watch(&u);
                            (u, claim)
                        });
                    }
                    Err(e) => tracing::debug!(operator = %op_name, "ignored a browser message: {e}"),
                },
                Some(Ok(Message::Close(_))) | Some(Err(_)) | None => ok = false,
                Some(Ok(_)) => {}
            },
        }
    }
    counters.ws_clients.fetch_sub(1, std::sync::atomic::Ordering::Relaxed);
}

async fn send(socket: &mut WebSocket, f: &Frame) -> bool {
    match serde_json::to_string(f) {
        Ok(t) => socket.send(Message::Text(t.into())).await.is_ok(),
        Err(_) => false,
    }
}
