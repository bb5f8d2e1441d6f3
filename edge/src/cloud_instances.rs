//! Which cloud instance answers a UAV.
//!
//! The live instances of a fleet are seen through their liveliness tokens
//! (`dreamfly/<fleet>/_cloud/<instance>`) and ranked per UAV by rendezvous (highest random
//! weight) hashing: every edge computes the same ranking from the same set without talking to
//! anyone, so each UAV has one instance; when an instance goes only its UAVs move, each to its
//! next-ranked instance, and a new instance takes about 1/N of the UAVs. Any instance can answer
//! any step because the memory travels in the request's sealed snapshot.
//!
//! An instance that did not answer is ranked last for [`SUSPECT_FOR`] (or until it answers or
//! its token goes): a dead one's token can outlive it by Zenoh's lease, and a hung one keeps it.

use dreamfly_proto::keys;
use std::collections::{BTreeSet, HashMap};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};
use zenoh::Session;
use zenoh::pubsub::Subscriber;
use zenoh::sample::SampleKind;

/// How long an instance that failed to answer stays ranked after every other.
pub const SUSPECT_FOR: Duration = Duration::from_secs(10);

/// The instances of one fleet, kept current by a liveliness subscriber for as long as this lives.
pub struct CloudInstances {
    state: Arc<Mutex<State>>,
    _watch: Subscriber<()>,
}

#[derive(Default)]
struct State {
    live: BTreeSet<String>,
    failed: HashMap<String, Instant>,
}

impl CloudInstances {
    /// Starts watching `fleet`'s cloud tokens (those already declared arrive as history).
    pub async fn watch(session: &Session, fleet: &str) -> Result<Self, String> {
        let key = keys::cloud_liveliness_all(fleet).map_err(|e| e.to_string())?;
        let state = Arc::new(Mutex::new(State::default()));
        let (seen, fleet) = (state.clone(), fleet.to_string());
        let watch = session
            .liveliness()
            .declare_subscriber(&key)
            .history(true)
            .callback(move |sample| {
                let Some(instance) = keys::cloud_instance_of(sample.key_expr().as_str(), &fleet) else { return };
                let mut s = lock(&seen);
                match sample.kind() {
                    SampleKind::Put => {
                        s.live.insert(instance.to_string());
                    }
                    SampleKind::Delete => {
                        s.live.remove(instance);
                        s.failed.remove(instance);
                    }
                }
            })
            .await
            .map_err(|e| format!("cannot watch {key}: {e}"))?;
        Ok(CloudInstances { state, _watch: watch })
    }

    /// The live instances, the one that should answer `uav` first.
    pub fn ranked(&self, uav: &str) -> Vec<String> {
        lock(&self.state).ranked(uav)
    }

    /// The live instances, by name.
    pub fn live(&self) -> Vec<String> {
        lock(&self.state).live.iter().cloned().collect()
    }

    /// Ranks `instance` last for a while: it did not answer.
    pub fn failed(&self, instance: &str) {
        lock(&self.state).failed.insert(instance.to_string(), Instant::now());
    }

    /// `instance` answered: it is ranked by its score again.
    pub fn answered(&self, instance: &str) {
        lock(&self.state).failed.remove(instance);
    }
}

impl State {
    /// Healthy instances by weight, then those that failed lately, by weight.
    fn ranked(&mut self, uav: &str) -> Vec<String> {
        self.failed.retain(|_, at| at.elapsed() < SUSPECT_FOR);
        let mut ranked: Vec<_> =
            self.live.iter().map(|i| (self.failed.contains_key(i), rendezvous_score(uav, i), i)).collect();
        ranked.sort_by(|a, b| a.0.cmp(&b.0).then(b.1.cmp(&a.1)));
        ranked.into_iter().map(|(_, _, i)| i.clone()).collect()
    }
}

/// A poisoned lock only means a callback panicked mid-update of two plain sets; keep using them.
fn lock(state: &Mutex<State>) -> MutexGuard<'_, State> {
    state.lock().unwrap_or_else(|p| p.into_inner())
}

/// The weight of `instance` for `uav`: FNV-1a over both names, then SplitMix64's finalizer so
/// that names differing in one byte get unrelated weights. Fixed here (not `std`'s hasher, which
/// may change between Rust releases) so that every edge build ranks alike.
pub fn rendezvous_score(uav: &str, instance: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in uav.bytes().chain([0xff]).chain(instance.bytes()) {
        h = (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3);
    }
    h = (h ^ (h >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    h = (h ^ (h >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    h ^ (h >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn owner<'a>(uav: &str, instances: &[&'a str]) -> &'a str {
        instances.iter().copied().max_by_key(|i| rendezvous_score(uav, i)).unwrap()
    }

    #[test]
    fn instances_share_uavs_about_evenly() {
        let instances = ["a3f1", "77c2", "0b9e", "d410"];
        let mut counts = HashMap::new();
        for n in 0..4000 {
            *counts.entry(owner(&format!("uav{n}"), &instances)).or_insert(0) += 1;
        }
        for i in instances {
            let share = counts[i] as f64 / 4000.0;
            assert!((0.2..0.3).contains(&share), "{i}: {share}");
        }
    }

    proptest! {
        /// Removing an instance moves only the UAVs it had; adding one takes UAVs only for itself.
        #[test]
        fn only_the_changed_instances_uavs_move(uavs in prop::collection::vec("[a-z0-9]{1,12}", 1..50), gone in 0usize..3) {
            let all = ["i0", "i1", "i2"];
            let left: Vec<&str> = all.iter().copied().filter(|i| *i != all[gone]).collect();
            for u in &uavs {
                let before = owner(u, &all);
                let after = owner(u, &left);
                if before != all[gone] {
                    prop_assert_eq!(before, after);
                }
                // Joining is the same move backwards.
                prop_assert!(owner(u, &all) == after || owner(u, &all) == all[gone]);
            }
        }
    }

    #[test]
    fn a_failed_instance_ranks_last_until_it_answers_or_goes() {
        let mut s = State::default();
        s.live.extend(["a", "b", "c"].map(String::from));
        let first = s.ranked("u")[0].clone();
        assert_eq!(first, owner("u", &["a", "b", "c"]));
        s.failed.insert(first.clone(), Instant::now());
        let after = s.ranked("u");
        assert_eq!(after.len(), 3);
        assert_eq!(after.last(), Some(&first));
        // Long enough ago, it is trusted again.
        s.failed.insert(first.clone(), Instant::now() - SUSPECT_FOR);
        assert_eq!(s.ranked("u")[0], first);
        assert!(s.failed.is_empty());
    }
}
