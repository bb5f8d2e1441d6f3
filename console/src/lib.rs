//! DreamFly operator console (DESIGN §8): an axum server that watches one fleet on Zenoh and
//! shows it live in the browser, and the only way operators' commands reach the edges.
//!
//! [`ingest`] folds Zenoh messages into [`state`] (and raises [`alerts`]); [`hub`] fans changes out to browsers with a
//! bounded, drop-oldest queue each; [`http`] serves the embedded UI, the JSON API and the
//! WebSocket; [`auth`] decides who is an operator; [`guard`] keeps other pages and guessers
//! out; [`flights`] replays the edges' recordings; [`maps`] has the cities' top-down maps.
//! docs/console.md has the API.

#![warn(missing_docs)]

pub mod alerts;
pub mod auth;
pub mod config;
pub mod flights;
pub mod guard;
pub mod http;
pub mod hub;
pub mod ingest;
pub mod maps;
pub mod state;

use auth::Auth;
use config::ConsoleConfig;
use hub::Hub;
use ingest::Shared;
use state::{Bounds, FleetState};
use std::future::Future;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use zenoh::Session;

/// What every route handler shares. Cloning is shallow: every field is a handle.
#[derive(Clone)]
pub struct App {
    /// The fleet watched and commanded.
    pub fleet: String,
    /// What the console knows of each UAV, written by ingestion, read by the routes.
    pub state: Shared,
    /// Fan-out to browsers, and the counters.
    pub hub: Hub,
    /// Operators and their sessions.
    pub auth: Arc<Auth>,
    /// Failed credentials per peer address.
    pub throttle: Arc<guard::Throttle>,
    /// How long a login lasts (the cookie's Max-Age).
    pub session_ttl: Duration,
    /// The Zenoh session commands are published on and ingestion subscribes with.
    pub session: Session,
    /// Past flights, from the `recordings` directory.
    pub flights: Arc<flights::Flights>,
    /// Top-down maps, from the `maps` directory.
    pub maps: Arc<maps::Maps>,
}

/// Why the console did not start or stopped serving.
#[derive(Debug, thiserror::Error)]
pub enum ConsoleError {
    /// The config failed [`ConsoleConfig::validate`].
    #[error(transparent)]
    Config(#[from] config::ConfigError),
    /// The HTTP server failed (the listener's I/O).
    #[error("http server: {0}")]
    Http(#[from] std::io::Error),
}

impl App {
    /// Validates `cfg` and builds the shared state on an open Zenoh `session`; nothing runs
    /// until [`serve`].
    pub fn new(cfg: &ConsoleConfig, session: Session) -> Result<Self, ConsoleError> {
        cfg.validate()?;
        let bounds = Bounds {
            history: cfg.history,
            path_points: cfg.path_points,
            offline_after: Duration::from_secs_f64(cfg.offline_after_s),
        };
        let session_ttl = Duration::from_secs_f64(cfg.session_hours * 3600.0);
        Ok(App {
            fleet: cfg.fleet.clone(),
            state: Arc::new(Mutex::new(FleetState::new(bounds))),
            hub: Hub::new(cfg.client_queue),
            auth: Arc::new(Auth::new(cfg.operators.clone(), session_ttl)),
            throttle: Arc::default(),
            session_ttl,
            session,
            flights: Arc::new(flights::Flights::new(cfg.recordings.clone())),
            maps: Arc::new(maps::Maps::new(cfg.maps.clone())),
        })
    }
}

/// Runs the console on `listener` until `shutdown` completes: the Zenoh subscriber, the
/// offline sweep and the HTTP server, all stopped together.
pub async fn serve(
    app: App,
    listener: tokio::net::TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ConsoleError> {
    let ingest = tokio::spawn({
        let (session, fleet, state, hub) = (app.session.clone(), app.fleet.clone(), app.state.clone(), app.hub.clone());
        async move {
            if let Err(e) = ingest::run(session, &fleet, state, hub).await {
                tracing::error!("console subscriber ended: {e}");
            }
        }
    });
    let sweep = tokio::spawn(ingest::sweep(app.state.clone(), app.hub.clone()));
    let routes = http::router(app).into_make_service_with_connect_info::<SocketAddr>();
    let served = axum::serve(listener, routes).with_graceful_shutdown(shutdown).await;
    ingest.abort();
    sweep.abort();
    Ok(served?)
}
