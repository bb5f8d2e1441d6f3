//! The plan service's Prometheus metrics: answers by outcome, decision and queueing latency,
//! batch sizes — and the HTTP endpoint (`GET /metrics`, text exposition format) that exports
//! them. Recorded where every request passes: the [`Batcher`](super::batcher::Batcher), plus
//! the queryable's own refusals (payloads that never became a request).

use super::service::Answer;
use dreamfly_proto::ErrorCode;
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct Outcome {
    /// `ok`, or the error code (`bad_request`, `out_of_order`, `snapshot_rejected`, `overloaded`, `internal`).
    outcome: &'static str,
}

/// The plan service's counters and histograms in one Prometheus registry (prefix
/// `dreamfly_cloud`), shared through an `Arc` by the batcher and the queryable.
pub struct ServeMetrics {
    registry: Registry,
    answers: Family<Outcome, Counter>,
    decision_ms: Histogram,
    queue_ms: Histogram,
    batch_size: Histogram,
}

fn code_name(code: ErrorCode) -> &'static str {
    match code {
        ErrorCode::BadRequest => "bad_request",
        ErrorCode::OutOfOrder => "out_of_order",
        ErrorCode::SnapshotRejected => "snapshot_rejected",
        ErrorCode::Overloaded => "overloaded",
        ErrorCode::Internal => "internal",
    }
}

impl Default for ServeMetrics {
    fn default() -> Self {
        let mut registry = Registry::with_prefix("dreamfly_cloud");
        let answers = Family::<Outcome, Counter>::default();
        registry.register("plan_answers", "Plan requests answered, by outcome", answers.clone());
        // 0.5 ms .. ~1 s: a decision is tens of ms here; the deadline is 500 ms.
        let decision_ms = Histogram::new(exponential_buckets(0.5, 2.0, 12));
        registry.register("decision_ms", "Request arrival to reply in the cloud, ms", decision_ms.clone());
        let queue_ms = Histogram::new(exponential_buckets(0.05, 2.0, 15));
        registry.register("queue_ms", "Time waiting for a batch slot, ms", queue_ms.clone());
        let batch_size = Histogram::new(exponential_buckets(1.0, 2.0, 8));
        registry.register("batch_size", "UAVs sharing one policy call", batch_size.clone());
        ServeMetrics { registry, answers, decision_ms, queue_ms, batch_size }
    }
}

impl ServeMetrics {
    /// Counts one answer by outcome; a reply also adds its total and queue times and batch size.
    pub fn record(&self, answer: &Answer) {
        match answer {
            Ok((reply, _)) => {
                self.answers.get_or_create(&Outcome { outcome: "ok" }).inc();
                let t = &reply.timing;
                self.decision_ms.observe(t.total_ms as f64);
                self.queue_ms.observe(t.queue_ms as f64);
                self.batch_size.observe(t.batch_size as f64);
            }
            Err(e) => self.refused(e.code),
        }
    }

    /// Counts one refusal with `code`, including those that never became a request.
    pub fn refused(&self, code: ErrorCode) {
        self.answers.get_or_create(&Outcome { outcome: code_name(code) }).inc();
    }

    /// Requests answered with a plan so far.
    pub fn plans(&self) -> u64 {
        self.answers.get_or_create(&Outcome { outcome: "ok" }).get()
    }

    /// The text exposition format.
    pub fn render(&self) -> String {
        let mut out = String::new();
        // Writing into a String cannot fail.
        let _ = prometheus_client::encoding::text::encode(&mut out, &self.registry);
        out
    }
}

/// Serves `GET /metrics` on `listener` until the task is dropped.
pub async fn serve_http(
    listener: tokio::net::TcpListener,
    metrics: std::sync::Arc<ServeMetrics>,
) -> Result<(), std::io::Error> {
    use axum::routing::get;
    let app = axum::Router::new().route(
        "/metrics",
        get(move || {
            let m = metrics.clone();
            async move { ([(axum::http::header::CONTENT_TYPE, "text/plain; version=0.0.4")], m.render()) }
        }),
    );
    axum::serve(listener, app).await
}

#[cfg(test)]
mod tests {
    use super::*;
    use dreamfly_proto::{ErrorReply, PROTOCOL_VERSION};

    #[test]
    fn counts_outcomes_and_exports_text() {
        let m = ServeMetrics::default();
        m.refused(ErrorCode::BadRequest);
        m.record(&Err(ErrorReply { version: PROTOCOL_VERSION, code: ErrorCode::Overloaded, message: "x".into() }));
        m.record(&Err(ErrorReply { version: PROTOCOL_VERSION, code: ErrorCode::Overloaded, message: "y".into() }));
        let text = m.render();
        assert!(text.contains(r#"dreamfly_cloud_plan_answers_total{outcome="overloaded"} 2"#), "{text}");
        assert!(text.contains(r#"dreamfly_cloud_plan_answers_total{outcome="bad_request"} 1"#), "{text}");
        assert!(text.contains("# TYPE dreamfly_cloud_decision_ms histogram"), "{text}");
        assert!(text.contains("dreamfly_cloud_decision_ms_count 0"), "{text}");
    }

    #[tokio::test]
    async fn the_endpoint_serves_the_text() {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let m = std::sync::Arc::new(ServeMetrics::default());
        m.refused(ErrorCode::Internal);
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let server = tokio::spawn(serve_http(listener, m));
        let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
        s.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").await.unwrap();
        let mut body = String::new();
        s.read_to_string(&mut body).await.unwrap();
        server.abort();
        assert!(body.starts_with("HTTP/1.1 200"), "{body}");
        assert!(body.contains(r#"outcome="internal"} 1"#), "{body}");
    }
}
