//! The long-term slots: what the policy sees.
//!
//! Each valid slot has an anchor — the feature, box and crop of the concrete instance with the
//! highest write utility so far — and, once a persistent write has matched it, a prototype
//! (the normalised running mean of the compatible persistent evidence, ρ = 1). A write updates
//! the most compatible slot, else fills an empty one, else replaces the slot with the lowest
//! retention, if the newcomer's utility beats it.
//!
//! Retention (our definition; the paper leaves it open): utility × exp(−δ / age_scale) ×
//! (1 + ρ/2). Old, weak, anchor-only slots go first; a slot that keeps being confirmed is kept.

use super::candidates::{dot, normalize};
use serde::{Deserialize, Serialize};

/// Side of the anchor crop kept for the console, in pixels.
pub const CROP: usize = 16;

/// The slot bank's size, compatibility and retention (`[slots]` in `config/memory.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlotConfig {
    /// Number of slots: the rows of the policy's memory tensor.
    pub capacity: usize,
    /// A slot is compatible with a write when its anchor or prototype has at least this cosine.
    pub compatible_similarity: f32,
    /// δ at which retention has fallen to 1/e.
    pub age_scale: f32,
}

impl Default for SlotConfig {
    fn default() -> Self {
        SlotConfig { capacity: 16, compatible_similarity: 0.85, age_scale: 20.0 }
    }
}

/// A promoted candidate on its way into a slot.
#[derive(Debug, Clone, PartialEq)]
pub struct Write {
    /// Unit-norm feature of the candidate.
    pub feature: Vec<f32>,
    /// Normalised `[x0, y0, x1, y1]` of the candidate.
    pub bbox: [f32; 4],
    /// The candidate's relevance score.
    pub score: f32,
    /// Write utility (module doc of `causal`): decides anchors and replacements.
    pub utility: f32,
    /// Made by persistent promotion: only such writes feed a prototype.
    pub persistent: bool,
    /// Step of the observation the candidate came from.
    pub step: u32,
    /// CROP×CROP RGB8 of the candidate's box.
    pub crop: Vec<u8>,
}

/// One long-term memory slot: an anchor instance and, once persistent evidence matched it,
/// a prototype.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Slot {
    /// Unit-norm feature of the anchor: the instance with the highest write utility so far.
    pub anchor: Vec<f32>,
    /// Write utility of the anchor; a write must beat it to replace the anchor.
    pub anchor_utility: f32,
    /// Normalised box of the anchor in its observation.
    pub bbox: [f32; 4],
    /// Step of the observation the anchor came from.
    pub source_step: u32,
    /// CROP×CROP RGB8 of the anchor instance.
    #[serde(with = "serde_bytes")]
    pub crop: Vec<u8>,
    /// Running mean of compatible persistent evidence and its count.
    pub prototype: Option<(Vec<f32>, u32)>,
    /// Step of the observation that last wrote the slot.
    pub last_update: u32,
}

impl Slot {
    fn similarity(&self, f: &[f32]) -> f32 {
        let a = dot(&self.anchor, f);
        self.prototype.as_ref().map_or(a, |(p, _)| a.max(dot(p, f)))
    }

    /// δ as seen by the decision at step `t` (0 when written by O_{t−1}).
    pub fn age(&self, t: u32) -> u32 {
        t.saturating_sub(self.last_update + 1)
    }

    fn retention(&self, t: u32, cfg: &SlotConfig) -> f32 {
        let rho = if self.prototype.is_some() { 1.0 } else { 0.0 };
        self.anchor_utility * (-(self.age(t) as f32) / cfg.age_scale).exp() * (1.0 + rho / 2.0)
    }

    fn accumulate(&mut self, f: &[f32]) {
        match &mut self.prototype {
            Some((p, n)) => {
                let k = *n as f32;
                for (a, b) in p.iter_mut().zip(f) {
                    *a = *a * k + b;
                }
                normalize(p);
                *n += 1;
            }
            None => self.prototype = Some((f.to_vec(), 1)),
        }
    }
}

/// What one write did to the bank; the index is the slot's.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WriteOutcome {
    /// Merged into the most compatible slot.
    Updated(usize),
    /// Filled an empty slot.
    Created(usize),
    /// Evicted the slot with the lowest retention, which the write's utility beat.
    Replaced(usize),
    /// Nothing written: the bank is full and no slot's retention is below the write's utility.
    Dropped,
}

/// The fixed-size bank of slots, M in the paper.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SlotBank {
    /// `capacity` entries; `None` is an empty slot (μ = 0).
    pub slots: Vec<Option<Slot>>,
}

impl SlotBank {
    /// A bank of `capacity` empty slots.
    pub fn new(capacity: usize) -> Self {
        SlotBank { slots: vec![None; capacity] }
    }

    /// The filled slots, in bank order.
    pub fn valid(&self) -> impl Iterator<Item = &Slot> {
        self.slots.iter().flatten()
    }

    /// Highest similarity of `f` to any valid slot (0 for an empty memory): novelty's measure.
    pub fn max_similarity(&self, f: &[f32]) -> f32 {
        self.valid().map(|s| s.similarity(f)).fold(0.0, f32::max)
    }

    /// Applies one write made from the observation at `w.step`.
    pub fn write(&mut self, w: Write, cfg: &SlotConfig) -> WriteOutcome {
        let fresh = |w: &Write| Slot {
            anchor: w.feature.clone(),
            anchor_utility: w.utility,
            bbox: w.bbox,
            source_step: w.step,
            crop: w.crop.clone(),
            prototype: w.persistent.then(|| (w.feature.clone(), 1)),
            last_update: w.step,
        };
        let compatible = self
            .slots
            .iter()
            .enumerate()
            .filter_map(|(j, s)| s.as_ref().map(|s| (j, s.similarity(&w.feature))))
            .filter(|(_, sim)| *sim >= cfg.compatible_similarity)
            .max_by(|a, b| a.1.total_cmp(&b.1).then(b.0.cmp(&a.0)));
        if let Some((j, _)) = compatible {
            let Some(s) = self.slots[j].as_mut() else { return WriteOutcome::Dropped };
            if w.utility > s.anchor_utility {
                s.anchor = w.feature.clone();
                s.anchor_utility = w.utility;
                s.bbox = w.bbox;
                s.source_step = w.step;
                s.crop = w.crop.clone();
            }
            if w.persistent {
                s.accumulate(&w.feature);
            }
            s.last_update = w.step;
            return WriteOutcome::Updated(j);
        }
        if let Some(j) = self.slots.iter().position(Option::is_none) {
            self.slots[j] = Some(fresh(&w));
            return WriteOutcome::Created(j);
        }
        // Retention is judged as the next decision (t = w.step + 1) will see the slots.
        let weakest = self
            .slots
            .iter()
            .enumerate()
            .filter_map(|(j, s)| s.as_ref().map(|s| (j, s.retention(w.step + 1, cfg))))
            .min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        match weakest {
            Some((j, r)) if w.utility > r => {
                self.slots[j] = Some(fresh(&w));
                WriteOutcome::Replaced(j)
            }
            _ => WriteOutcome::Dropped,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn w(f: [f32; 2], utility: f32, persistent: bool, step: u32) -> Write {
        Write {
            feature: f.to_vec(),
            bbox: [0.0, 0.0, 0.1, 0.1],
            score: utility,
            utility,
            persistent,
            step,
            crop: vec![0; CROP * CROP * 3],
        }
    }

    #[test]
    fn update_create_replace_drop() {
        let cfg = SlotConfig { capacity: 2, ..Default::default() };
        let mut bank = SlotBank::new(2);
        assert_eq!(bank.write(w([1.0, 0.0], 0.5, false, 0), &cfg), WriteOutcome::Created(0));
        let s = bank.slots[0].as_ref().unwrap();
        assert!(s.prototype.is_none(), "single-observation writes make anchor-only slots");
        // A compatible persistent write with higher utility: new anchor and a prototype.
        assert_eq!(bank.write(w([0.99, 0.141], 0.9, true, 1), &cfg), WriteOutcome::Updated(0));
        let s = bank.slots[0].as_ref().unwrap();
        assert_eq!((s.anchor_utility, s.source_step, s.prototype.as_ref().unwrap().1), (0.9, 1, 1));
        assert_eq!(bank.write(w([0.0, 1.0], 0.4, false, 2), &cfg), WriteOutcome::Created(1));
        // Full: a weak newcomer is dropped, a strong one replaces the lowest retention (slot 1).
        assert_eq!(bank.write(w([-1.0, 0.0], 0.1, false, 3), &cfg), WriteOutcome::Dropped);
        assert_eq!(bank.write(w([-1.0, 0.0], 0.8, false, 3), &cfg), WriteOutcome::Replaced(1));
        assert_eq!(bank.slots[0].as_ref().unwrap().age(4), 2);
    }
}
