//! The plan service on a Zenoh queryable, `dreamfly/<fleet>/*/plan`, plus one event per
//! decision on `dreamfly/<fleet>/<uav>/event`.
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
    let key = keys::fleet_topic(&fleet, Topic::Plan)?;
    let zerr = |e: zenoh::Error| ServeError::Zenoh(e.to_string());
    let alive = keys::cloud_liveliness(&fleet, &session.zid().to_string())?;
    let _token = session.liveliness().declare_token(&alive).await.map_err(zerr)?;
    let queryable = session.declare_queryable(&key).await.map_err(zerr)?;
    tracing::info!(%key, %alive, "serving plans");
    while let Ok(query) = queryable.recv_async().await {
        let (session, batcher) = (session.clone(), batcher.clone());
        tokio::spawn(async move { answer(session, batcher, query).await });
    }
    Ok(())
}

async fn answer(session: Session, batcher: Batcher, query: Query) {
    let key = query.key_expr().as_str().to_string();
    let payload = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
    let target = UavKey::parse(&key).ok();
    let refuse = |message: String| {
        batcher.metrics().refused(ErrorCode::BadRequest);
        ErrorReply { version: PROTOCOL_VERSION, code: ErrorCode::BadRequest, message }
    };
    let outcome = match decode::<PlanRequest>(&payload) {
        Err(e) => Err(refuse(e.to_string())),
        Ok(req) if target.as_ref().is_none_or(|(k, _)| k.uav != req.uav) => {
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
            if let Some((uav, _)) = target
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
