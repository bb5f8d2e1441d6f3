//! A bounded, drop-oldest queue between the flight loop and the task that publishes.
//!
//! The loop must never wait on the network: a hover command is due within the deadline
//! whatever Zenoh is doing. So pushing never blocks, and when the publisher falls behind
//! (a slow or cut network) the queue keeps the newest messages and drops the oldest — the
//! console wants the vehicle's state now, not a backlog — counting what it dropped. The
//! count is logged (at the first drop, then at every power of two, and when the queue closes)
//! and readable from either end.
//!
//! [`channel`] gives the two ends. Dropping the [`Outbox`] closes the queue: the
//! [`OutboxReader`] still drains what is queued, then reads `None`.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};
use tokio::sync::Notify;

/// The queue's default capacity, in messages: about 30 s of the loop's telemetry at two a
/// second with camera frames, a few MiB at most.
pub const DEFAULT_CAPACITY: usize = 64;

/// The producer's end: pushes never block. Dropping it closes the queue.
#[derive(Debug)]
pub struct Outbox<T> {
    shared: Arc<Shared<T>>,
}

/// The consumer's end: [`OutboxReader::recv`] waits for the next message.
#[derive(Debug)]
pub struct OutboxReader<T> {
    shared: Arc<Shared<T>>,
}

#[derive(Debug)]
struct Shared<T> {
    // A std mutex, not tokio's: it is never held across an await.
    queue: Mutex<Queue<T>>,
    ready: Notify,
    /// What the log calls this queue.
    name: &'static str,
}

#[derive(Debug)]
struct Queue<T> {
    items: VecDeque<T>,
    capacity: usize,
    dropped: u64,
    closed: bool,
}

/// A queue holding at most `capacity` messages (at least one); `name` labels its log lines.
pub fn channel<T>(name: &'static str, capacity: usize) -> (Outbox<T>, OutboxReader<T>) {
    let capacity = capacity.max(1);
    let shared = Arc::new(Shared {
        queue: Mutex::new(Queue { items: VecDeque::with_capacity(capacity), capacity, dropped: 0, closed: false }),
        ready: Notify::new(),
        name,
    });
    (Outbox { shared: shared.clone() }, OutboxReader { shared })
}

impl<T> Shared<T> {
    fn lock(&self) -> MutexGuard<'_, Queue<T>> {
        // A panic elsewhere cannot leave a VecDeque half-changed; the queue stays usable.
        self.queue.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl<T> Outbox<T> {
    /// Queues `item`; when the queue is full the oldest message is dropped (and counted) to make
    /// room. Returns whether one was dropped. After the reader is gone, the item is dropped.
    pub fn push(&self, item: T) -> bool {
        let mut q = self.shared.lock();
        if q.closed {
            return false;
        }
        let full = q.items.len() >= q.capacity;
        if full {
            q.items.pop_front();
            q.dropped += 1;
            let dropped = q.dropped;
            if dropped.is_power_of_two() {
                tracing::warn!(
                    outbox = self.shared.name,
                    capacity = q.capacity,
                    dropped,
                    "the publisher is behind: dropped the oldest message"
                );
            }
        }
        q.items.push_back(item);
        drop(q);
        self.shared.ready.notify_one();
        full
    }

    /// Messages dropped so far to make room.
    pub fn dropped(&self) -> u64 {
        self.shared.lock().dropped
    }

    /// Messages waiting.
    pub fn len(&self) -> usize {
        self.shared.lock().items.len()
    }

    /// True when nothing waits.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl<T> Drop for Outbox<T> {
    fn drop(&mut self) {
        self.shared.lock().closed = true;
        self.shared.ready.notify_one();
    }
}

impl<T> OutboxReader<T> {
    /// The oldest message waiting; waits for one if none does. `None` once the [`Outbox`] is
    /// dropped and everything queued has been read. Cancel-safe: a message is taken only by the
    /// call that returns it.
    pub async fn recv(&mut self) -> Option<T> {
        loop {
            {
                let mut q = self.shared.lock();
                if let Some(item) = q.items.pop_front() {
                    return Some(item);
                }
                if q.closed {
                    if q.dropped > 0 {
                        tracing::info!(
                            outbox = self.shared.name,
                            dropped = q.dropped,
                            "closed; messages dropped in all"
                        );
                    }
                    return None;
                }
            }
            // `notify_one` stores a permit when nobody waits, so a push between the check
            // above and this await still wakes it.
            self.shared.ready.notified().await;
        }
    }

    /// Messages dropped so far to make room.
    pub fn dropped(&self) -> u64 {
        self.shared.lock().dropped
    }
}

impl<T> Drop for OutboxReader<T> {
    fn drop(&mut self) {
        // Nobody will read: what is queued goes, and later pushes are dropped at once.
        let mut q = self.shared.lock();
        q.closed = true;
        q.items.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[tokio::test]
    async fn a_full_outbox_drops_the_oldest_and_counts() {
        let (tx, mut rx) = channel("test", 3);
        for i in 0..3 {
            assert!(!tx.push(i), "room for {i}");
        }
        assert!(tx.push(3) && tx.push(4), "full: the oldest go");
        assert_eq!((tx.len(), tx.dropped(), rx.dropped()), (3, 2, 2));
        drop(tx);
        let mut got = Vec::new();
        while let Some(i) = rx.recv().await {
            got.push(i);
        }
        assert_eq!(got, [2, 3, 4], "the newest kept, in order, then closed");
    }

    #[tokio::test]
    async fn pushing_never_blocks_however_far_behind_the_reader_is() {
        let (tx, mut rx) = channel("test", 8);
        for i in 0..10_000u32 {
            tx.push(i);
        }
        assert_eq!((tx.len(), tx.dropped()), (8, 10_000 - 8));
        assert_eq!(rx.recv().await, Some(10_000 - 8));
    }

    #[tokio::test]
    async fn recv_waits_for_a_push_and_ends_when_closed() {
        let (tx, mut rx) = channel::<u32>("test", 2);
        let waiting = tokio::time::timeout(Duration::from_millis(30), rx.recv()).await;
        assert!(waiting.is_err(), "nothing queued: it waits");
        let reader = tokio::spawn(async move {
            let first = rx.recv().await;
            let end = rx.recv().await;
            (first, end)
        });
        tokio::time::sleep(Duration::from_millis(10)).await;
        tx.push(7);
        tokio::time::sleep(Duration::from_millis(10)).await;
        drop(tx);
        let got = tokio::time::timeout(Duration::from_secs(5), reader).await.expect("woken").expect("no panic");
        assert_eq!(got, (Some(7), None));
    }

    #[test]
    fn capacity_zero_still_holds_the_latest_and_a_gone_reader_drops_everything() {
        let (tx, rx) = channel("test", 0);
        tx.push(1);
        tx.push(2);
        assert_eq!((tx.len(), tx.dropped()), (1, 1));
        drop(rx);
        assert!(!tx.push(3));
        assert!(tx.is_empty());
    }
}
