//! Plans that come after their deadline, told apart from plans that never come.
//!
//! A decision whose plan is not back by its deadline is hovered (the flight loop's fallback).
//! Whether that plan was *late* (a slow or swamped cloud, a congested link) or *lost* (dropped
//! on the way, an instance that died holding the query) is what whoever runs the fleet needs to
//! know, and the deadline alone cannot say. So the planner keeps each query open
//! [`LATE_GRACE`] past its deadline and, when the deadline passes, hands the query to a
//! background watcher: an answer within the grace (a plan or the cloud's error) is counted late,
//! with how late; a query that Zenoh closes with no answer (the instance holding it went) is
//! dropped; one that runs out the grace with none is unanswered.
//! The late answer itself is never used: its decision has already been hovered.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};
use zenoh::handlers::FifoChannelHandler;
use zenoh::query::Reply;

/// How long past its deadline a query stays open to tell a late plan from a lost one.
pub const LATE_GRACE: Duration = Duration::from_secs(5);

/// Counts of the plans that missed their deadline, for one planner (all its UAVs' decisions).
#[derive(Default)]
pub struct LateReplies {
    late: AtomicU64,
    dropped: AtomicU64,
    unanswered: AtomicU64,
    watching: AtomicU64,
    /// The slowest late plan's time from its decision's first query, in µs.
    worst_late_us: AtomicU64,
}

/// What [`LateReplies`] has seen so far.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Misses {
    /// Plans that came after their deadline but within [`LATE_GRACE`] of it.
    pub late: u64,
    /// Queries closed with no answer before the grace ran out: the instance holding them went
    /// (or this session closed).
    pub dropped: u64,
    /// Queries that ran out the grace with no answer from a live instance.
    pub unanswered: u64,
    /// Queries past their deadline still being watched.
    pub watching: u64,
    /// The slowest late plan, from its decision's first query, in ms.
    pub worst_late_ms: f64,
}

impl LateReplies {
    /// The counts now.
    pub fn misses(&self) -> Misses {
        Misses {
            late: self.late.load(Ordering::Relaxed),
            dropped: self.dropped.load(Ordering::Relaxed),
            unanswered: self.unanswered.load(Ordering::Relaxed),
            watching: self.watching.load(Ordering::Relaxed),
            worst_late_ms: self.worst_late_us.load(Ordering::Relaxed) as f64 / 1e3,
        }
    }

    /// Waits (at most `patience`) until every watched query has been answered or given up.
    pub async fn settled(&self, patience: Duration) -> Misses {
        let until = Instant::now() + patience;
        while self.watching.load(Ordering::Relaxed) > 0 && Instant::now() < until {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        self.misses()
    }
}

/// One query in flight: its replies, and what to say if it is given up before it settles.
pub(crate) struct Pending {
    pub(crate) replies: Option<FifoChannelHandler<Reply>>,
    /// When the decision asked its first instance (its deadline counts from then).
    pub(crate) decision: Instant,
    pub(crate) key: String,
    pub(crate) deadline_ms: u32,
    pub(crate) watcher: Arc<LateReplies>,
}

impl Pending {
    /// The first answer within `within` (`Some(None)`: the query ended with none), settling the
    /// query; `None` when `within` passed first, and the query is watched once this is dropped.
    pub(crate) async fn first_within(&mut self, within: Duration) -> Option<Option<Reply>> {
        let replies = self.replies.as_ref()?;
        let answer = tokio::time::timeout(within, replies.recv_async()).await.ok()?;
        self.replies = None;
        Some(answer.ok())
    }
}

impl Drop for Pending {
    /// Given up unsettled (its deadline passed, here or in the flight loop that dropped the
    /// decision): watch it for a late answer.
    fn drop(&mut self) {
        let Some(replies) = self.replies.take() else { return };
        let Ok(runtime) = tokio::runtime::Handle::try_current() else { return };
        let (watcher, key, decision, deadline_ms) =
            (self.watcher.clone(), std::mem::take(&mut self.key), self.decision, self.deadline_ms);
        watcher.watching.fetch_add(1, Ordering::Relaxed);
        runtime.spawn(async move {
            // Ends with the first answer, or when Zenoh closes the query (its timeout is the
            // deadline plus the grace, or the instance went).
            match replies.recv_async().await {
                // Given up before its deadline (the flight ended or was cut short): on time.
                Ok(reply) if !is_zenoh_timeout(&reply) && decision.elapsed() <= Duration::from_millis(deadline_ms as u64) => {}
                Ok(reply) if !is_zenoh_timeout(&reply) => {
                    let after = decision.elapsed();
                    watcher.late.fetch_add(1, Ordering::Relaxed);
                    watcher.worst_late_us.fetch_max(after.as_micros() as u64, Ordering::Relaxed);
                    tracing::warn!(
                        "{key}: the answer came {:.0} ms after the decision asked, past its {deadline_ms} ms deadline (it was hovered)",
                        after.as_secs_f64() * 1e3
                    );
                }
                Ok(_) => {
                    watcher.unanswered.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(
                        "{key}: no answer {:.1} s after the decision asked (deadline {deadline_ms} ms): the plan was lost",
                        decision.elapsed().as_secs_f64()
                    );
                }
                Err(_) => {
                    watcher.dropped.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(
                        "{key}: the query closed with no answer {:.1} s after the decision asked (deadline {deadline_ms} ms): the instance holding it went",
                        decision.elapsed().as_secs_f64()
                    );
                }
            }
            watcher.watching.fetch_sub(1, Ordering::Relaxed);
        });
    }
}

/// Zenoh's own answer to a query whose timeout passed: an error reply that says "Timeout" and
/// is not one of ours (ours decode as `ErrorReply`).
pub(crate) fn is_zenoh_timeout(reply: &Reply) -> bool {
    match reply.result() {
        Ok(_) => false,
        Err(err) => {
            let raw = err.payload().to_bytes();
            dreamfly_proto::decode::<dreamfly_proto::ErrorReply>(&raw).is_err()
                && String::from_utf8_lossy(&raw).contains("Timeout")
        }
    }
}
