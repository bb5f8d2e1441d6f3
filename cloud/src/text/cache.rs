//! A bounded cache of what instructions were encoded into, so that an episode's instruction is
//! encoded once and not at every decision.
//!
//! It is only a cache: a miss recomputes the same value, so the cloud stays stateless for
//! correctness and any cloud instance can serve any decision. Keyed by a hash of the text,
//! with the text kept beside it so that two texts of one hash are told apart; the newest
//! `capacity` texts are kept.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};

/// Counts of the cache's work since start.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CacheCounters {
    /// Instructions found in the cache.
    pub hits: u64,
    /// Instructions encoded.
    pub misses: u64,
}

/// What the newest `capacity` instructions were encoded into.
pub struct EncodingCache<T> {
    capacity: usize,
    entries: HashMap<u64, (String, Arc<T>)>,
    order: VecDeque<u64>,
    counters: CacheCounters,
}

/// FNV-1a over the text's bytes: stable across runs and Rust versions.
fn text_hash(text: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in text.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

impl<T> EncodingCache<T> {
    /// An empty cache keeping at most `capacity` instructions (at least one).
    pub fn new(capacity: usize) -> Self {
        EncodingCache {
            capacity: capacity.max(1),
            entries: HashMap::new(),
            order: VecDeque::new(),
            counters: CacheCounters::default(),
        }
    }

    /// The cache's counts.
    pub fn counters(&self) -> CacheCounters {
        self.counters
    }

    fn get(&mut self, text: &str) -> Option<Arc<T>> {
        let found = self.entries.get(&text_hash(text)).filter(|(t, _)| t == text).map(|(_, v)| v.clone());
        if found.is_some() {
            self.counters.hits += 1;
        }
        found
    }

    fn put(&mut self, text: &str, value: Arc<T>) {
        self.counters.misses += 1;
        let key = text_hash(text);
        if self.entries.insert(key, (text.to_string(), value)).is_none() {
            self.order.push_back(key);
        }
        while self.entries.len() > self.capacity {
            match self.order.pop_front() {
                Some(old) => {
                    self.entries.remove(&old);
                }
                None => break,
            }
        }
    }
}

/// `text` from `cache`, or `encode(text)` put there. The lock is not held while encoding, so
/// decisions of other instructions do not wait; two decisions of a new text may both encode
/// it, which costs time and never a wrong answer. A poisoned lock only means another decision
/// panicked mid-insert; the map is still a valid cache.
pub fn get_or_encode<T, E>(
    cache: &Mutex<EncodingCache<T>>,
    text: &str,
    encode: impl FnOnce(&str) -> Result<T, E>,
) -> Result<Arc<T>, E> {
    if let Some(hit) = cache.lock().unwrap_or_else(|p| p.into_inner()).get(text) {
        return Ok(hit);
    }
    let value = Arc::new(encode(text)?);
    cache.lock().unwrap_or_else(|p| p.into_inner()).put(text, value.clone());
    Ok(value)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cache_keeps_the_newest_and_tells_texts_apart() {
        let mut c = EncodingCache::new(2);
        c.put("a", Arc::new(1));
        c.put("b", Arc::new(2));
        c.put("c", Arc::new(3));
        assert!(c.get("a").is_none(), "the oldest is dropped");
        assert_eq!(c.get("c").as_deref(), Some(&3));
        assert_eq!(c.entries.len(), 2);
        // The same hash with another text is a miss, never another instruction's value.
        let key = text_hash("b");
        c.entries.insert(key, ("not b".into(), Arc::new(9)));
        assert!(c.get("b").is_none());
        assert_eq!(c.counters(), CacheCounters { hits: 1, misses: 3 });
    }

    #[test]
    fn a_miss_encodes_once_and_a_failure_keeps_nothing() {
        let cache = Mutex::new(EncodingCache::new(4));
        let mut calls = 0;
        for _ in 0..3 {
            let v = get_or_encode(&cache, "fly up", |t| {
                calls += 1;
                Ok::<_, ()>(t.len())
            });
            assert_eq!(v.as_deref(), Ok(&6));
        }
        assert_eq!(calls, 1);
        assert_eq!(get_or_encode(&cache, "", |_| Err::<usize, _>("no words")), Err("no words"));
        let c = cache.lock().unwrap_or_else(|p| p.into_inner()).counters();
        assert_eq!(c, CacheCounters { hits: 2, misses: 1 });
    }
}
