//! Defences against a hostile page in the operator's own browser and against token guessing.
//!
//! - Every state-changing request and the WebSocket upgrade must come from the console's own
//!   origin. A browser sends the operator's cookie with requests that another page starts
//!   (a page on another port of the same host is "same-site", so `SameSite=Strict` does not stop
//!   it), but it always says whose page started them in `Origin` (and `Sec-Fetch-Site`), which
//!   a page cannot forge. Clients that are not browsers (curl, scripts with a bearer token) send
//!   neither header and are let through: they hold the token, not a borrowed cookie.
//! - Every response carries headers that forbid framing, MIME sniffing, reading it from another
//!   origin and, for the API, caching.
//! - Failed credentials are counted per peer address: past [`MAX_FAILURES`] in [`FAILURE_WINDOW`]
//!   that address gets 429 for the rest of the window, whatever it sends.

use crate::App;
use crate::hub::bump;
use axum::extract::{ConnectInfo, FromRequestParts, Request, State};
use axum::http::request::Parts;
use axum::http::{HeaderMap, HeaderValue, Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use serde_json::json;
use std::collections::HashMap;
use std::convert::Infallible;
use std::net::{IpAddr, SocketAddr};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Failed logins or bearer tokens one peer address may send in [`FAILURE_WINDOW`].
pub const MAX_FAILURES: u32 = 10;
/// The window [`MAX_FAILURES`] is counted over.
pub const FAILURE_WINDOW: Duration = Duration::from_secs(60);
/// Peer addresses tracked at once. A spray from more addresses than this is refused for new
/// addresses until the oldest windows end (fail closed: the tokens stay unguessed).
pub const MAX_TRACKED_PEERS: usize = 16_384;

/// The page may load only its own script, style and images, open sockets only to its own
/// origin, and be framed by nobody.
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'self'; script-src 'self'; style-src 'self'; \
     img-src 'self'; connect-src 'self'; object-src 'none'; base-uri 'none'; form-action 'self'; \
     frame-ancestors 'none'";

/// The peer's address, when the server was started with connect info (tests calling the
/// router directly have none).
#[derive(Debug, Clone, Copy)]
pub struct Peer(pub Option<SocketAddr>);

impl<S: Send + Sync> FromRequestParts<S> for Peer {
    type Rejection = Infallible;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        Ok(Peer::of(parts))
    }
}

impl Peer {
    /// The peer of the request these parts belong to.
    pub fn of(parts: &Parts) -> Peer {
        Peer(parts.extensions.get::<ConnectInfo<SocketAddr>>().map(|c| c.0))
    }
}

impl std::fmt::Display for Peer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.0 {
            Some(a) => write!(f, "{a}"),
            None => f.write_str("unknown peer"),
        }
    }
}

/// Why a request was refused before any handler saw it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Foreign {
    /// `Origin` names another origin than the `Host` this request was sent to.
    Origin(String),
    /// No `Origin`, but the browser says another site or origin started the request.
    FetchSite(String),
}

impl std::fmt::Display for Foreign {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Foreign::Origin(o) => write!(f, "request from another origin ({o:?}) refused"),
            Foreign::FetchSite(s) => write!(f, "request started by another page (Sec-Fetch-Site: {s}) refused"),
        }
    }
}

/// Whether a request with these headers may change state or open the live feed: its `Origin`,
/// if any, must be `http(s)://<Host>`; without one, `Sec-Fetch-Site` (if any) must say the
/// console's own page or the user started it.
pub fn check_origin(headers: &HeaderMap) -> Result<(), Foreign> {
    let text = |name| headers.get(name).map(|v: &HeaderValue| String::from_utf8_lossy(v.as_bytes()).into_owned());
    if let Some(origin) = text(header::ORIGIN) {
        let host = text(header::HOST).unwrap_or_default();
        let authority = origin.strip_prefix("http://").or_else(|| origin.strip_prefix("https://"));
        return match authority {
            Some(a) if !host.is_empty() && a.eq_ignore_ascii_case(&host) => Ok(()),
            _ => Err(Foreign::Origin(origin)),
        };
    }
    match text(header::HeaderName::from_static("sec-fetch-site")) {
        Some(site) if site != "same-origin" && site != "none" => Err(Foreign::FetchSite(site)),
        _ => Ok(()),
    }
}

/// Middleware: refuses a foreign state-changing request or WebSocket upgrade with 403 (logged
/// with the peer, counted in `forbidden_origin`), and stamps the security headers on every
/// response.
pub async fn protect(State(app): State<App>, peer: Peer, req: Request, next: Next) -> Response {
    let path = req.uri().path().to_string();
    let changes_state = !matches!(*req.method(), Method::GET | Method::HEAD | Method::OPTIONS);
    let mut response = match check_origin(req.headers()) {
        Err(e) if changes_state || path == "/ws" => {
            tracing::warn!(%path, %peer, "{e}");
            bump(&app.hub.counters.forbidden_origin, 1);
            (StatusCode::FORBIDDEN, axum::Json(json!({ "error": e.to_string() }))).into_response()
        }
        _ => next.run(req).await,
    };
    let h = response.headers_mut();
    let mut set = |name: header::HeaderName, value: &'static str| {
        h.entry(name).or_insert(HeaderValue::from_static(value));
    };
    set(header::CONTENT_SECURITY_POLICY, CONTENT_SECURITY_POLICY);
    set(header::X_FRAME_OPTIONS, "DENY");
    set(header::X_CONTENT_TYPE_OPTIONS, "nosniff");
    set(header::REFERRER_POLICY, "no-referrer");
    set(header::HeaderName::from_static("cross-origin-resource-policy"), "same-origin");
    set(header::HeaderName::from_static("cross-origin-opener-policy"), "same-origin");
    if path.starts_with("/api/") || path == "/ws" {
        set(header::CACHE_CONTROL, "no-store");
    }
    response
}

/// Failed credentials per peer address over a sliding [`FAILURE_WINDOW`]. A std `Mutex`: held
/// for a map update only, never across an await.
#[derive(Default)]
pub struct Throttle {
    peers: Mutex<HashMap<Option<IpAddr>, (u32, Instant)>>,
}

impl Throttle {
    /// How long `peer` must wait before its credentials are looked at again; `None` if it may try.
    pub fn blocked(&self, peer: Peer) -> Option<Duration> {
        let now = Instant::now();
        let mut peers = self.peers.lock().unwrap_or_else(|p| p.into_inner());
        let key = peer.0.map(|a| a.ip());
        match peers.get(&key) {
            Some(&(n, since)) if now < since + FAILURE_WINDOW => {
                (n >= MAX_FAILURES).then(|| since + FAILURE_WINDOW - now)
            }
            Some(_) => {
                peers.remove(&key);
                None
            }
            None if peers.len() >= MAX_TRACKED_PEERS => {
                peers.retain(|_, (_, since)| now < *since + FAILURE_WINDOW);
                (peers.len() >= MAX_TRACKED_PEERS).then_some(FAILURE_WINDOW)
            }
            None => None,
        }
    }

    /// Counts one failed login or bearer token from `peer`.
    pub fn failed(&self, peer: Peer) {
        let now = Instant::now();
        let mut peers = self.peers.lock().unwrap_or_else(|p| p.into_inner());
        let entry = peers.entry(peer.0.map(|a| a.ip())).or_insert((0, now));
        if now >= entry.1 + FAILURE_WINDOW {
            *entry = (0, now);
        }
        entry.0 = entry.0.saturating_add(1);
    }

    /// A peer that proved itself starts afresh.
    pub fn succeeded(&self, peer: Peer) {
        self.peers.lock().unwrap_or_else(|p| p.into_inner()).remove(&peer.0.map(|a| a.ip()));
    }
}

/// The 429 (with `Retry-After`, counted in `throttled`) for a peer that sent too many wrong
/// credentials; `None` if it may try.
pub fn throttled(app: &App, peer: Peer) -> Option<Response> {
    let wait = app.throttle.blocked(peer)?;
    bump(&app.hub.counters.throttled, 1);
    let secs = wait.as_secs().max(1);
    let body = json!({ "error": format!("too many failed logins from this address; retry in {secs} s") });
    Some((StatusCode::TOO_MANY_REQUESTS, [(header::RETRY_AFTER, secs.to_string())], axum::Json(body)).into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(pairs: &[(&'static str, &'static str)]) -> HeaderMap {
        let mut h = HeaderMap::new();
        for (k, v) in pairs {
            h.insert(*k, HeaderValue::from_static(v));
        }
        h
    }

    #[test]
    fn only_the_consoles_own_origin_passes() {
        let host = ("host", "127.0.0.1:8080");
        assert!(check_origin(&headers(&[host, ("origin", "http://127.0.0.1:8080")])).is_ok());
        assert!(check_origin(&headers(&[("host", "console.example"), ("origin", "https://console.example")])).is_ok());
        for bad in
            ["http://127.0.0.1:9999", "http://evil.example", "null", "127.0.0.1:8080", "http://127.0.0.1:8080.evil"]
        {
            let h = headers(&[host, ("origin", bad)]);
            assert_eq!(check_origin(&h), Err(Foreign::Origin(bad.into())), "{bad}");
        }
        assert!(check_origin(&headers(&[("origin", "http://127.0.0.1:8080")])).is_err(), "no Host: nothing to match");
        assert!(check_origin(&headers(&[host])).is_ok(), "curl and scripts send no Origin");
        assert!(check_origin(&headers(&[host, ("sec-fetch-site", "same-origin")])).is_ok());
        assert!(check_origin(&headers(&[host, ("sec-fetch-site", "none")])).is_ok());
        assert!(check_origin(&headers(&[host, ("sec-fetch-site", "same-site")])).is_err());
        assert!(check_origin(&headers(&[host, ("sec-fetch-site", "cross-site")])).is_err());
    }

    #[test]
    fn failures_block_one_address_for_the_window() {
        let t = Throttle::default();
        let a = Peer(Some("10.0.0.1:5000".parse().unwrap()));
        let a_other_port = Peer(Some("10.0.0.1:6000".parse().unwrap()));
        let b = Peer(Some("10.0.0.2:5000".parse().unwrap()));
        for _ in 0..MAX_FAILURES - 1 {
            t.failed(a);
        }
        assert!(t.blocked(a).is_none());
        t.failed(a_other_port);
        let wait = t.blocked(a).expect("blocked after MAX_FAILURES");
        assert!(wait <= FAILURE_WINDOW && wait > FAILURE_WINDOW - Duration::from_secs(5));
        assert!(t.blocked(b).is_none(), "another address is not");
        t.succeeded(a);
        assert!(t.blocked(a).is_none());
    }
}
