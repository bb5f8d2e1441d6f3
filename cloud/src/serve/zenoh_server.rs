//! The plan service on a Zenoh queryable, `dreamfly/<fleet>/*/plan`, plus one event per
//! decision on `dreamfly/<fleet>/<uav>/event`.
//!
//! Each query is handled on the blocking pool (the router and policy are CPU work), so a slow
//! decision never stalls the queryable; a payload that does not decode, or whose UAV differs
//! from the key it was sent on, gets an error reply and a log line, and serving goes on.

use super::service::PlanService;
use dreamfly_proto::keys::{self, Topic, UavKey};
use dreamfly_proto::{ErrorCode, ErrorReply, PROTOCOL_VERSION, encode};
use std::sync::Arc;
use zenoh::Session;
use zenoh::query::Query;

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("bad fleet name: {0}")]
    Fleet(#[from] keys::KeyError),
    #[error("zenoh: {0}")]
    Zenoh(String),
}

/// Serves until the session closes, holding a liveliness token
/// `dreamfly/<fleet>/_cloud/<session id>` for as long as it does.
pub async fn serve(session: Session, fleet: String, service: Arc<PlanService>) -> Result<(), ServeError> {
    let key = keys::fleet_topic(&fleet, Topic::Plan)?;
    let zerr = |e: zenoh::Error| ServeError::Zenoh(e.to_string());
    let alive = keys::cloud_liveliness(&fleet, &session.zid().to_string())?;
    let _token = session.liveliness().declare_token(&alive).await.map_err(zerr)?;
    let queryable = session.declare_queryable(&key).await.map_err(zerr)?;
    tracing::info!(%key, %alive, "serving plans");
    while let Ok(query) = queryable.recv_async().await {
        let (session, service) = (session.clone(), service.clone());
        tokio::spawn(async move { answer(session, service, query).await });
    }
    Ok(())
}

async fn answer(session: Session, service: Arc<PlanService>, query: Query) {
    let key = query.key_expr().as_str().to_string();
    let payload = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
    let target = UavKey::parse(&key).ok();
    let handled = tokio::task::spawn_blocking(move || service.handle_bytes(&payload)).await;
    let outcome = match handled {
        Ok(Ok((reply, event))) if target.as_ref().is_some_and(|(k, _)| k.uav == reply.uav) => Ok((reply, event)),
        Ok(Ok((reply, _))) => Err(ErrorReply {
            version: PROTOCOL_VERSION,
            code: ErrorCode::BadRequest,
            message: format!("request for {} sent on {key}", reply.uav),
        }),
        Ok(Err(e)) => Err(e),
        Err(e) => Err(ErrorReply {
            version: PROTOCOL_VERSION,
            code: ErrorCode::Internal,
            message: format!("planner task failed: {e}"),
        }),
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
            if let Some((uav, _)) = target {
                if let Err(e) = session.put(uav.key(Topic::Event), event_bytes).await {
                    tracing::warn!(%key, "event publish failed: {e}");
                }
            }
        }
        Err(err) => {
            tracing::warn!(%key, code = ?err.code, "refused: {}", err.message);
            if let Ok(bytes) = encode(&err) {
                if let Err(e) = query.reply_err(bytes).await {
                    tracing::warn!(%key, "error reply failed: {e}");
                }
            }
        }
    }
}
