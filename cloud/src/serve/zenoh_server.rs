//! The plan service on Zenoh queryables, plus one event per decision on
//! `dreamfly/<fleet>/<uav>/event`.
//!
//! Every instance serves two keys. `dreamfly/<fleet>/*/plan/<instance>` is its own: edges pick
//! one live instance per UAV (rendezvous hashing over the `_cloud` liveliness tokens, in the
//! edge's `ZenohPlanner`) and ask it alone, so N instances share a fleet. `dreamfly/<fleet>/*/plan`
//! is the fleet's, for clients that do not pick: it is declared complete, so a best-matching
//! query reaches one instance per router on its way, not all.
//!
//! Each query is decoded on arrival and handed to the [`Batcher`], whose worker thread runs
//! the CPU work (router, memory, policy) for every request that arrived together, so a slow
//! decision never stalls the queryable; a payload that does not decode, or whose UAV differs
//! from the key it was sent on, gets an error reply and a log line, and serving goes on.

use super::batcher::Batcher;
use dreamfly_proto::keys::{self, Topic, UavKey};
use dreamfly_proto::{ErrorCode, ErrorReply, PROTOCOL_VERSION, PlanRequest, decode, encode};
use zenoh::Session;
use zenoh::query::Query;

/// Why serving could not start.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The fleet name does not make a valid key expression.
    #[error("bad fleet name: {0}")]
    Fleet(#[from] keys::KeyError),
    /// Zenoh refused to declare the queryable or the liveliness token.
    #[error("zenoh: {0}")]
    Zenoh(String),
}

/// Serves until the session closes, holding a liveliness token
/// `dreamfly/<fleet>/_cloud/<session id>` for as long as it does.
pub async fn serve(session: Session, fleet: String, batcher: Batcher) -> Result<(), ServeError> {
    let instance = session.zid().to_string();
    let shared = keys::fleet_topic(&fleet, Topic::Plan)?;
    let own = keys::fleet_instance_plan(&fleet, &instance)?;
    let zerr = |e: zenoh::Error| ServeError::Zenoh(e.to_string());
    let alive = keys::cloud_liveliness(&fleet, &instance)?;
    let shared = session.declare_queryable(&shared).complete(true).await.map_err(zerr)?;
    let own = session.declare_queryable(&own).await.map_err(zerr)?;
    // The token last: an edge that sees it can already reach the instance's own key.
    let _token = session.liveliness().declare_token(&alive).await.map_err(zerr)?;
    tracing::info!(shared = %shared.key_expr(), own = %own.key_expr(), %alive, "serving plans");
    loop {
        let query = tokio::select! {
            q = shared.recv_async() => q,
            q = own.recv_async() => q,
        };
        let Ok(query) = query else { return Ok(()) };
        let (session, batcher) = (session.clone(), batcher.clone());
        tokio::spawn(async move { answer(session, batcher, query).await });
    }
}

async fn answer(session: Session, batcher: Batcher, query: Query) {
    let key = query.key_expr().as_str().to_string();
    let payload = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
    let target = UavKey::parse_plan(&key).ok();
    let refuse = |message: String| {
        batcher.metrics().refused(ErrorCode::BadRequest);
        ErrorReply { version: PROTOCOL_VERSION, code: ErrorCode::BadRequest, message }
    };
    let outcome = match decode::<PlanRequest>(&payload) {
        Err(e) => Err(refuse(e.to_string())),
        Ok(req) if target.as_ref().is_none_or(|k| k.uav != req.uav) => {
            Err(refuse(format!("request for {} sent on {key}", req.uav)))
        }
        Ok(req) => batcher.submit(req).await,
    };
    match outcome {
        Ok((reply, event)) => {
            let (Ok(reply_bytes), Ok(event_bytes)) = (encode(&reply), encode(&event)) else {
                tracing::error!(%key, "could not encode a reply");
                return;
            };
            if let Err(e) = query.reply(query.key_expr().clone(), reply_bytes).await {
                tracing::warn!(%key, "reply failed: {e}");
            }
            if let Some(uav) = target
                && let Err(e) = session.put(uav.key(Topic::Event), event_bytes).await
            {
                tracing::warn!(%key, "event publish failed: {e}");
            }
        }
        Err(err) => {
            tracing::warn!(%key, code = ?err.code, "refused: {}", err.message);
            if let Ok(bytes) = encode(&err)
                && let Err(e) = query.reply_err(bytes).await
            {
                tracing::warn!(%key, "error reply failed: {e}");
            }
        }
    }
}
