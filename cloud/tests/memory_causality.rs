//! Causality and bookkeeping invariants of the memory operator, over random observation
//! sequences (synthetic router outputs, so no checkpoint is needed).

use dreamfly_cloud::memory::causal::{CausalMemory, EXECUTED_KEPT, MemoryConfig, Observation, SlotTensor};
use dreamfly_cloud::memory::router::{RouterOutput, propose_regions};
use dreamfly_proto::Action;
use proptest::prelude::*;

const GRID: usize = 4;
const DIM: usize = 6;

/// A router output from raw numbers: features normalised per cell, regions by the real
/// proposal rule. A few "objects" (base directions) make repeated content likely.
fn routed(raw: &(Vec<u8>, Vec<f32>, Vec<f32>)) -> RouterOutput {
    let (objects, noise, relevance) = raw;
    let mut features = Vec::with_capacity(GRID * GRID * DIM);
    for c in 0..GRID * GRID {
        let obj = objects[c] as usize % DIM;
        let mut v: Vec<f32> = (0..DIM).map(|d| if d == obj { 1.0 } else { 0.0 } + 0.2 * noise[c * DIM + d]).collect();
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.iter_mut().for_each(|x| *x /= n);
        features.extend(v);
    }
    let regions = propose_regions(relevance, GRID, 0.5);
    RouterOutput { grid: GRID, dim: DIM, features, relevance: relevance.clone(), regions }
}

fn raw_obs() -> impl Strategy<Value = (Vec<u8>, Vec<f32>, Vec<f32>)> {
    (
        prop::collection::vec(0u8..4, GRID * GRID),
        prop::collection::vec(-1.0f32..1.0, GRID * GRID * DIM),
        prop::collection::vec(0.0f32..1.0, GRID * GRID),
    )
}

const RGB: [u8; 8 * 8 * 3] = [90; 8 * 8 * 3];

fn obs(r: &RouterOutput) -> Observation<'_> {
    Observation { routed: r, rgb: &RGB, width: 8, height: 8 }
}

/// The action "executed" after decision t in these runs.
fn action_at(t: usize) -> Action {
    Action::ALL[(t * 7 + 3) % Action::COUNT]
}

/// Decision t, then its action recorded, as the plan service does.
fn step(mem: CausalMemory, t: usize, r: &RouterOutput) -> (SlotTensor, CausalMemory) {
    let before = mem.view().tensor();
    let (seen, mut next) = mem.decide(&obs(r), |view| {
        let executed: Vec<Action> = (t.saturating_sub(EXECUTED_KEPT)..t).map(action_at).collect();
        assert_eq!(view.executed(), &executed[..], "decision {t} reads the actions before it, and only those");
        view.tensor()
    });
    assert_eq!(seen, before, "the decision reads M_<t exactly as it was before O_t");
    next.record_executed(action_at(t));
    (seen, next)
}

/// Runs a sequence; returns the tensor each decision read and the final memory.
fn run(seq: &[RouterOutput]) -> (Vec<SlotTensor>, CausalMemory) {
    let mut mem = CausalMemory::new(MemoryConfig::default(), DIM);
    let mut read = Vec::new();
    for (t, r) in seq.iter().enumerate() {
        let (seen, next) = step(mem, t, r);
        read.push(seen);
        mem = next;
    }
    (read, mem)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// M_<t depends only on O_<t: sequences that share a prefix give the same memory at every
    /// step inside it, whatever comes later.
    #[test]
    fn later_observations_never_reach_earlier_decisions(
        prefix in prop::collection::vec(raw_obs(), 1..12),
        tail_a in prop::collection::vec(raw_obs(), 1..6),
        tail_b in prop::collection::vec(raw_obs(), 1..6),
    ) {
        let a: Vec<RouterOutput> = prefix.iter().chain(&tail_a).map(routed).collect();
        let b: Vec<RouterOutput> = prefix.iter().chain(&tail_b).map(routed).collect();
        let (ra, _) = run(&a);
        let (rb, _) = run(&b);
        // Decision t reads M_<t; with a shared prefix of k observations, decisions 0..=k agree.
        for t in 0..=prefix.len().min(ra.len() - 1).min(rb.len() - 1) {
            prop_assert_eq!(&ra[t], &rb[t], "decision {}", t);
        }
    }

    /// Same observations and instruction → bit-identical memory; capacity and write limits hold.
    #[test]
    fn deterministic_and_bounded(seq in prop::collection::vec(raw_obs(), 1..20)) {
        let seq: Vec<RouterOutput> = seq.iter().map(routed).collect();
        let (_, m1) = run(&seq);
        let (_, m2) = run(&seq);
        prop_assert_eq!(m1.snapshot(), m2.snapshot());
        let mut mem = CausalMemory::new(MemoryConfig::default(), DIM);
        for r in &seq {
            let ((), next) = mem.decide(&obs(r), |_| ());
            mem = next;
            let t = mem.view().tensor();
            prop_assert_eq!(t.slots, 16);
            prop_assert!(t.valid.iter().filter(|v| **v == 1.0).count() <= 16);
            prop_assert!(mem.writes_last_step() <= 2);
            // Invalid slots are zero rows; ρ ∈ {0, 1}.
            for j in 0..t.slots {
                let row = &t.rows[j * t.width..(j + 1) * t.width];
                if t.valid[j] == 0.0 {
                    prop_assert!(row.iter().all(|x| *x == 0.0));
                } else {
                    prop_assert!(row[2 * DIM] == 0.0 || row[2 * DIM] == 1.0);
                }
            }
        }
    }

    /// Snapshot bodies of real episodes, mutated, restored directly (under the seal that the
    /// service checks first): an error or a memory that works — it can be viewed, step on and
    /// be snapshotted again — never a panic.
    #[test]
    fn fuzz_memory_snapshots(seq in prop::collection::vec(raw_obs(), 1..6), changes in dreamfly_proto::fuzz::mutations()) {
        let seq: Vec<RouterOutput> = seq.iter().map(routed).collect();
        let (_, m) = run(&seq);
        let mutated = dreamfly_proto::fuzz::apply(&m.snapshot(), &changes);
        if let Ok(back) = CausalMemory::restore(&mutated, &MemoryConfig::default(), DIM) {
            let _ = back.view().tensor();
            let (_, mut next) = back.decide(&obs(&seq[0]), |view| view.tensor());
            next.record_executed(Action::Forward3);
            let _ = next.snapshot();
        }
    }

    /// A second instance restored from the snapshot continues exactly as the first would.
    #[test]
    fn snapshot_takeover_is_seamless(seq in prop::collection::vec(raw_obs(), 2..14), cut in 1usize..13) {
        let seq: Vec<RouterOutput> = seq.iter().map(routed).collect();
        let cut = cut.min(seq.len() - 1);
        let (_, whole) = run(&seq);
        let (_, first) = run(&seq[..cut]);
        let mut second = CausalMemory::restore(&first.snapshot(), &MemoryConfig::default(), DIM).unwrap();
        for (t, r) in seq.iter().enumerate().skip(cut) {
            second = step(second, t, r).1;
        }
        prop_assert_eq!(second.snapshot(), whole.snapshot());
    }
}

#[test]
fn bad_snapshots_are_errors() {
    let m = CausalMemory::new(MemoryConfig::default(), DIM);
    let snap = m.snapshot();
    assert!(CausalMemory::restore(&snap[..snap.len() / 2], &MemoryConfig::default(), DIM).is_err());
    assert!(CausalMemory::restore(b"nonsense", &MemoryConfig::default(), DIM).is_err());
    assert!(CausalMemory::restore(&snap, &MemoryConfig::default(), DIM + 1).is_err());
    let mut other = MemoryConfig::default();
    other.slots.capacity = 8;
    assert!(CausalMemory::restore(&snap, &other, DIM).is_err());
    // A step whose action was never recorded, or recorded twice, does not restore.
    let r = routed(&(vec![0; GRID * GRID], vec![0.0; GRID * GRID * DIM], vec![0.5; GRID * GRID]));
    let mut m = m.decide(&obs(&r), |_| ()).1;
    let err = CausalMemory::restore(&m.snapshot(), &MemoryConfig::default(), DIM).unwrap_err();
    assert_eq!(err.to_string(), "memory snapshot at step 1 records 0 executed actions, expected 1");
    m.record_executed(Action::Up);
    m.record_executed(Action::Up);
    assert!(CausalMemory::restore(&m.snapshot(), &MemoryConfig::default(), DIM).is_err());
}

/// The record keeps the latest EXECUTED_KEPT actions, and a long episode still restores.
#[test]
fn the_record_is_bounded() {
    let r = routed(&(vec![1; GRID * GRID], vec![0.1; GRID * GRID * DIM], vec![0.2; GRID * GRID]));
    let seq = vec![r; EXECUTED_KEPT + 9];
    let (_, m) = run(&seq);
    let back = CausalMemory::restore(&m.snapshot(), &MemoryConfig::default(), DIM).unwrap();
    let want: Vec<Action> = (9..EXECUTED_KEPT + 9).map(action_at).collect();
    assert_eq!(back.view().executed(), &want[..]);
}
