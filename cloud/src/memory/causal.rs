//! F_mem with its temporal boundary enforced by the types.
//!
//! [`CausalMemory`] holds M_<t. The only way forward is [`CausalMemory::decide`]: it hands the
//! decision a read-only [`MemoryView`] of M_<t, lets it run, and only then writes O_t,
//! consuming the old state and returning M_<t+1 — so nothing derived from O_t can reach the
//! decision at t. Training (prefix memories along expert trajectories) and deployment (online)
//! both go through `decide`: one code path.
//!
//! Per observation: candidates → track association → promotion → ranking by write utility →
//! at most `max_writes` slot writes → track expiry.
//! - Persistent promotion: a track with at least `persistent_support` observations in the FIFO
//!   window whose mean association similarity is at least `stable_similarity`.
//! - Single-observation promotion, for a track not yet persistent and not promoted before, when
//!   all four hold: confidence (score ≥ `confidence`), region validity (box area within
//!   [`min_area`, `max_area`]), score separation (score beats the runner-up candidate of the same
//!   observation, or the mean cell relevance if it is alone, by `separation`), and novelty
//!   (similarity to every valid slot below `novelty_similarity`).
//! - Write utility: score × (1 + ¼·min(support, 4)) × (1 − ½·max slot similarity).

use super::candidates::{self, Candidate, CandidateConfig};
use super::router::RouterOutput;
use super::slots::{CROP, Slot, SlotBank, SlotConfig, Write, WriteOutcome};
use super::tracks::{TrackConfig, Tracker};
use dreamfly_proto::{Action, SlotSummary};
use serde::{Deserialize, Serialize};

/// When a track is written into the slots (`[promotion]` in `config/memory.toml`; the module doc
/// says how each threshold is used).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PromotionConfig {
    /// Observations in the FIFO window a track needs for persistent promotion.
    pub persistent_support: usize,
    /// Mean association similarity (`Track::stability`) a track needs for persistent promotion.
    pub stable_similarity: f32,
    /// Single-observation promotion: the lowest candidate score.
    pub confidence: f32,
    /// Single-observation promotion: the smallest box area, as a fraction of the image.
    pub min_area: f32,
    /// Single-observation promotion: the largest box area, as a fraction of the image.
    pub max_area: f32,
    /// Single-observation promotion: the margin by which the score must beat the runner-up.
    pub separation: f32,
    /// Single-observation promotion: the candidate's similarity to every valid slot stays below this.
    pub novelty_similarity: f32,
    /// At most this many slot writes per observation, the highest write utility first.
    pub max_writes: usize,
}

impl Default for PromotionConfig {
    fn default() -> Self {
        PromotionConfig {
            persistent_support: 3,
            stable_similarity: 0.85,
            confidence: 0.3,
            min_area: 0.01,
            max_area: 0.5,
            separation: 0.05,
            novelty_similarity: 0.85,
            max_writes: 2,
        }
    }
}

/// Every threshold of the memory: `config/memory.toml`, one table per stage. A snapshot only
/// restores under the config it was made with.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MemoryConfig {
    /// Candidates from one router output.
    pub candidates: CandidateConfig,
    /// Association of candidates with tracks, and their expiry.
    pub tracks: TrackConfig,
    /// Which tracks are written into slots.
    pub promotion: PromotionConfig,
    /// The slot bank: capacity, compatibility, retention.
    pub slots: SlotConfig,
}

/// The shipped thresholds, `config/memory.toml`, embedded so that every process runs without it.
pub const MEMORY_TOML: &str = include_str!("../../../config/memory.toml");

impl MemoryConfig {
    /// The shipped thresholds ([`MEMORY_TOML`]).
    pub fn shipped() -> Result<Self, String> {
        Self::parse(MEMORY_TOML, "config/memory.toml (embedded)")
    }

    /// Thresholds from a TOML file (unknown keys rejected); the error names the file, the key
    /// and the reason.
    pub fn load(path: &std::path::Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
        Self::parse(&text, &path.display().to_string())
    }

    fn parse(text: &str, origin: &str) -> Result<Self, String> {
        toml::from_str(text).map_err(|e| format!("{origin}: {e}"))
    }
}

/// One observation as the memory needs it: the router's output and the pixels (for crops).
pub struct Observation<'a> {
    /// The router's output for this observation.
    pub routed: &'a RouterOutput,
    /// Row-major RGB8 of `width`×`height`, for the crops of slots it writes.
    pub rgb: &'a [u8],
    /// Width of `rgb` in pixels.
    pub width: u32,
    /// Height of `rgb` in pixels.
    pub height: u32,
}

/// The state after t observations, i.e. what the decision at step t may read.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MemoryState {
    /// t: the number of observations written so far, and the step of the next decision.
    pub step: u32,
    /// The long-term slots the policy reads.
    pub bank: SlotBank,
    /// The live tracks: evidence not yet (or not only) in slots.
    pub tracker: Tracker,
    /// Writes made by each observation so far (for the write-limit invariant and the console).
    pub writes_last_step: usize,
    /// The actions executed at steps max(0, t − EXECUTED_KEPT) … t − 1, oldest first: as causal
    /// as the slots (the action of step t is recorded only after O_t is written).
    pub executed: Vec<Action>,
}

/// How many of the latest executed actions a memory keeps (a policy reads at most this many).
pub const EXECUTED_KEPT: usize = 64;

/// The policy-facing memory M_<t: per slot r = [e_anc; e_pro; ρ; log(1+δ)] and validity μ.
#[derive(Debug, Clone, PartialEq)]
pub struct SlotTensor {
    /// Rows: the slot capacity, valid or not.
    pub slots: usize,
    /// 2·dim + 2.
    pub width: usize,
    /// (slots, width), zero rows for invalid slots.
    pub rows: Vec<f32>,
    /// μ: 1 for valid slots.
    pub valid: Vec<f32>,
}

/// Read-only M_<t.
#[derive(Clone, Copy)]
pub struct MemoryView<'a> {
    state: &'a MemoryState,
    dim: usize,
}

impl<'a> MemoryView<'a> {
    /// t: the observations already written, and so the step this view is read at.
    pub fn step(&self) -> u32 {
        self.state.step
    }

    /// The executed actions before t, oldest first (at most [`EXECUTED_KEPT`]).
    pub fn executed(&self) -> &'a [Action] {
        &self.state.executed
    }

    /// The valid slots with their indices in the bank.
    pub fn slots(&self) -> impl Iterator<Item = (usize, &'a Slot)> {
        self.state.bank.slots.iter().enumerate().filter_map(|(j, s)| s.as_ref().map(|s| (j, s)))
    }

    /// M_<t as the policy reads it: one row per slot of the bank, zero for an empty one.
    pub fn tensor(&self) -> SlotTensor {
        let width = 2 * self.dim + 2;
        let n = self.state.bank.slots.len();
        let mut rows = vec![0.0f32; n * width];
        let mut valid = vec![0.0f32; n];
        for (j, s) in self.slots() {
            let r = &mut rows[j * width..(j + 1) * width];
            r[..self.dim].copy_from_slice(&s.anchor);
            if let Some((p, _)) = &s.prototype {
                r[self.dim..2 * self.dim].copy_from_slice(p);
                r[2 * self.dim] = 1.0;
            }
            r[2 * self.dim + 1] = (1.0 + s.age(self.state.step) as f32).ln();
            valid[j] = 1.0;
        }
        SlotTensor { slots: n, width, rows, valid }
    }

    /// The operator-facing summary (crops as PNG).
    pub fn summaries(&self) -> Vec<SlotSummary> {
        self.state
            .bank
            .slots
            .iter()
            .enumerate()
            .map(|(j, s)| match s {
                Some(s) => SlotSummary {
                    index: j as u8,
                    valid: true,
                    has_prototype: s.prototype.is_some(),
                    age: s.age(self.state.step),
                    source_step: s.source_step,
                    bbox: s.bbox,
                    utility: s.anchor_utility,
                    crop: dreamfly_proto::ImagePayload::encode(
                        dreamfly_proto::ImageEncoding::Png,
                        CROP as u32,
                        CROP as u32,
                        &s.crop,
                    )
                    .ok(),
                },
                None => SlotSummary {
                    index: j as u8,
                    valid: false,
                    has_prototype: false,
                    age: 0,
                    source_step: 0,
                    bbox: [0.0; 4],
                    utility: 0.0,
                    crop: None,
                },
            })
            .collect()
    }
}

/// Holds M_<t; see the module doc.
#[derive(Debug, Clone, PartialEq)]
pub struct CausalMemory {
    state: MemoryState,
    cfg: MemoryConfig,
    dim: usize,
}

/// Why a memory snapshot was refused on restore.
#[derive(Debug, thiserror::Error)]
pub enum SnapshotError {
    /// The bytes are not a MessagePack snapshot.
    #[error("memory snapshot does not decode: {0}")]
    Decode(String),
    /// Written by a build with another `SNAPSHOT_FORMAT`.
    #[error("memory snapshot format {got}, this build reads {SNAPSHOT_FORMAT}")]
    Format {
        /// The snapshot's format.
        got: u32,
    },
    /// Made with another memory config or feature size, or its slots have the wrong shapes.
    #[error("memory snapshot was made with a different memory config or feature size")]
    ConfigMismatch,
    /// The record of executed actions does not match the step (one action per decision).
    #[error("memory snapshot at step {step} records {got} executed actions, expected {expected}")]
    Executed {
        /// The snapshot's step t.
        step: u32,
        /// Actions it records.
        got: usize,
        /// Actions a memory at step t holds: min(t, `EXECUTED_KEPT`).
        expected: usize,
    },
}

/// 2: the executed actions joined the state.
pub const SNAPSHOT_FORMAT: u32 = 2;

#[derive(Serialize, Deserialize)]
struct Snapshot {
    format: u32,
    config: MemoryConfig,
    dim: usize,
    state: MemoryState,
}

/// At step t the record holds the actions of steps before t, up to [`EXECUTED_KEPT`].
fn expected_executed(step: u32) -> usize {
    (step as usize).min(EXECUTED_KEPT)
}

/// A `CROP`×`CROP` nearest-neighbour crop of a normalised box.
fn crop(rgb: &[u8], width: u32, height: u32, bbox: &[f32; 4]) -> Vec<u8> {
    let (w, h) = (width as usize, height as usize);
    let mut out = vec![0u8; CROP * CROP * 3];
    if rgb.len() != w * h * 3 || w == 0 || h == 0 {
        return out;
    }
    for j in 0..CROP {
        for i in 0..CROP {
            let u = bbox[0] + (bbox[2] - bbox[0]) * (i as f32 + 0.5) / CROP as f32;
            let v = bbox[1] + (bbox[3] - bbox[1]) * (j as f32 + 0.5) / CROP as f32;
            let x = ((u * w as f32) as usize).min(w - 1);
            let y = ((v * h as f32) as usize).min(h - 1);
            out[(j * CROP + i) * 3..(j * CROP + i) * 3 + 3].copy_from_slice(&rgb[(y * w + x) * 3..(y * w + x) * 3 + 3]);
        }
    }
    out
}

impl CausalMemory {
    /// An empty memory for a new episode, for router features of `dim` dimensions.
    pub fn new(cfg: MemoryConfig, dim: usize) -> Self {
        let state = MemoryState {
            step: 0,
            bank: SlotBank::new(cfg.slots.capacity),
            tracker: Tracker::default(),
            writes_last_step: 0,
            executed: Vec::new(),
        };
        CausalMemory { state, cfg, dim }
    }

    /// M_<t, read-only.
    pub fn view(&self) -> MemoryView<'_> {
        MemoryView { state: &self.state, dim: self.dim }
    }

    /// t: the observations written so far, and the step of the next decision.
    pub fn step(&self) -> u32 {
        self.state.step
    }

    /// Slot writes made by the last observation (never more than `max_writes`).
    pub fn writes_last_step(&self) -> usize {
        self.state.writes_last_step
    }

    /// The thresholds this memory runs with.
    pub fn config(&self) -> &MemoryConfig {
        &self.cfg
    }

    /// Decision t: `decision` reads M_<t; then O_t is written, giving M_<t+1.
    pub fn decide<D>(self, obs: &Observation<'_>, decision: impl FnOnce(MemoryView<'_>) -> D) -> (D, CausalMemory) {
        let d = decision(self.view());
        (d, self.write(obs))
    }

    /// Decision t for several episodes at once (one policy forward for many UAVs): every
    /// `decision` reads its own M_<t, then each O_t is written into its own memory only.
    pub fn decide_batch<D>(
        memories: Vec<CausalMemory>,
        observations: &[Observation<'_>],
        decision: impl FnOnce(&[MemoryView<'_>]) -> D,
    ) -> (D, Vec<CausalMemory>) {
        assert_eq!(memories.len(), observations.len(), "one observation per memory");
        let d = {
            let views: Vec<MemoryView> = memories.iter().map(CausalMemory::view).collect();
            decision(&views)
        };
        (d, memories.into_iter().zip(observations).map(|(m, o)| m.write(o)).collect())
    }

    /// Records the action decided at step t − 1, once O_{t−1} is written, so the snapshot the
    /// edge returns with step t carries it. Once per decision: a snapshot whose record does
    /// not match its step is refused on restore. (An edge that could not execute the action
    /// returns the snapshot before this one, and the step is planned again.)
    pub fn record_executed(&mut self, action: Action) {
        let e = &mut self.state.executed;
        e.push(action);
        if e.len() > EXECUTED_KEPT {
            e.remove(0);
        }
    }

    fn write(mut self, obs: &Observation<'_>) -> CausalMemory {
        let t = self.state.step;
        let cfg = &self.cfg;
        let p = &cfg.promotion;
        let cands: Vec<Candidate> = candidates::build(obs.routed, &cfg.candidates);
        let of_track = self.state.tracker.observe(t, &cands, &cfg.tracks);
        let mean_relevance = obs.routed.relevance.iter().sum::<f32>() / obs.routed.relevance.len().max(1) as f32;
        let mut writes: Vec<(f32, usize, bool)> = Vec::new(); // (utility, candidate, persistent)
        for (ci, c) in cands.iter().enumerate() {
            let track = &self.state.tracker.tracks[of_track[ci]];
            let support = track.support.len();
            let novelty_sim = self.state.bank.max_similarity(&c.feature);
            let persistent = support >= p.persistent_support && track.stability() >= p.stable_similarity;
            let single = !persistent && !track.promoted_once && {
                let runner_up = cands
                    .iter()
                    .enumerate()
                    .filter(|(k, _)| *k != ci)
                    .map(|(_, o)| o.score)
                    .fold(mean_relevance, f32::max);
                let a = candidates::area(&c.bbox);
                c.score >= p.confidence
                    && (p.min_area..=p.max_area).contains(&a)
                    && c.score - runner_up >= p.separation
                    && novelty_sim < p.novelty_similarity
            };
            if persistent || single {
                let utility =
                    c.score * (1.0 + 0.25 * support.min(4) as f32) * (1.0 - 0.5 * novelty_sim.clamp(0.0, 1.0));
                writes.push((utility, ci, persistent));
            }
        }
        writes.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        writes.truncate(p.max_writes);
        let mut made = 0;
        for (utility, ci, persistent) in writes {
            let c = &cands[ci];
            let w = Write {
                feature: c.feature.clone(),
                bbox: c.bbox,
                score: c.score,
                utility,
                persistent,
                step: t,
                crop: crop(obs.rgb, obs.width, obs.height, &c.bbox),
            };
            if self.state.bank.write(w, &cfg.slots) != WriteOutcome::Dropped {
                made += 1;
            }
            if !persistent {
                self.state.tracker.tracks[of_track[ci]].promoted_once = true;
            }
        }
        self.state.tracker.expire(t + 1, &cfg.tracks);
        self.state.writes_last_step = made;
        self.state.step = t + 1;
        self
    }

    /// Versioned bytes another cloud instance can continue from.
    pub fn snapshot(&self) -> Vec<u8> {
        let s =
            Snapshot { format: SNAPSHOT_FORMAT, config: self.cfg.clone(), dim: self.dim, state: self.state.clone() };
        // Serialising plain data structures into a Vec cannot fail.
        rmp_serde::to_vec_named(&s).unwrap_or_default()
    }

    /// Restores a snapshot; it must come from the same memory config and feature size.
    pub fn restore(bytes: &[u8], cfg: &MemoryConfig, dim: usize) -> Result<CausalMemory, SnapshotError> {
        #[derive(Deserialize)]
        struct Probe {
            format: u32,
        }
        let probe: Probe = rmp_serde::from_slice(bytes).map_err(|e| SnapshotError::Decode(e.to_string()))?;
        if probe.format != SNAPSHOT_FORMAT {
            return Err(SnapshotError::Format { got: probe.format });
        }
        let s: Snapshot = rmp_serde::from_slice(bytes).map_err(|e| SnapshotError::Decode(e.to_string()))?;
        let shapes_ok = s.state.bank.slots.len() == cfg.slots.capacity
            && s.state
                .bank
                .valid()
                .all(|slot| slot.anchor.len() == dim && slot.prototype.as_ref().is_none_or(|(p, _)| p.len() == dim));
        if &s.config != cfg || s.dim != dim || !shapes_ok {
            return Err(SnapshotError::ConfigMismatch);
        }
        let expected = expected_executed(s.state.step);
        if s.state.executed.len() != expected {
            return Err(SnapshotError::Executed { step: s.state.step, got: s.state.executed.len(), expected });
        }
        Ok(CausalMemory { state: s.state, cfg: s.config, dim })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::memory::router::propose_regions;

    /// A 4×4 grid, dim 4: background cells along axis 3, one object (axis `obj`) on `cells`.
    fn scene(obj: usize, cells: &[usize], relevance: f32) -> RouterOutput {
        let mut features = Vec::new();
        let mut rel = vec![0.05f32; 16];
        for (c, r) in rel.iter_mut().enumerate() {
            let mut v = [0.0f32; 4];
            if cells.contains(&c) {
                v[obj] = 1.0;
                *r = relevance;
            } else {
                v[3] = 1.0;
            }
            features.extend(v);
        }
        let regions = propose_regions(&rel, 4, 0.5);
        RouterOutput { grid: 4, dim: 4, features, relevance: rel, regions }
    }

    fn step(mem: CausalMemory, r: &RouterOutput) -> CausalMemory {
        let rgb = vec![7u8; 8 * 8 * 3];
        mem.decide(&Observation { routed: r, rgb: &rgb, width: 8, height: 8 }, |_| ()).1
    }

    #[test]
    fn single_observation_then_persistent_promotion() {
        let mut mem = CausalMemory::new(MemoryConfig::default(), 4);
        // A confident, separated, novel object: an anchor-only slot at once.
        mem = step(mem, &scene(0, &[5, 6], 0.9));
        let slots: Vec<_> = mem.view().slots().map(|(_, s)| s.clone()).collect();
        assert_eq!(slots.len(), 1, "{slots:?}");
        assert!(slots[0].prototype.is_none());
        assert_eq!(mem.view().tensor().rows[2 * 4], 0.0, "ρ = 0");
        // Seen twice more: persistent support, the same slot gains a prototype (ρ = 1).
        mem = step(mem, &scene(0, &[5, 6], 0.8));
        mem = step(mem, &scene(0, &[6, 7], 0.8));
        let slots: Vec<_> = mem.view().slots().map(|(_, s)| s.clone()).collect();
        assert_eq!(slots.len(), 1);
        assert!(slots[0].prototype.is_some());
        let t = mem.view().tensor();
        assert_eq!((t.rows[2 * 4], t.rows[2 * 4 + 1]), (1.0, 0.0), "ρ = 1, δ = 0 right after the write");
        // Unseen for three steps: δ grows, the slot stays.
        for _ in 0..3 {
            mem = step(mem, &scene(1, &[], 0.0));
        }
        assert_eq!(mem.view().slots().next().map(|(_, s)| s.age(mem.step())), Some(3));
        assert!((mem.view().tensor().rows[2 * 4 + 1] - 4f32.ln()).abs() < 1e-6);
    }

    #[test]
    fn weak_or_unseparated_candidates_are_not_promoted() {
        let mem = CausalMemory::new(MemoryConfig::default(), 4);
        let mem = step(mem, &scene(0, &[5], 0.25));
        assert_eq!(mem.view().slots().count(), 0, "below confidence");
        let mut flat = scene(0, &[5], 0.9);
        flat.relevance = vec![0.9; 16]; // nothing stands out
        let mem = step(mem, &flat);
        assert_eq!(mem.view().slots().count(), 0, "no score separation");
    }
}
