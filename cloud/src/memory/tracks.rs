//! Active tracks over recent observations: the short-term side of the memory.
//!
//! Each observation's candidates are associated with live tracks, greedily by similarity,
//! when they are visually similar *and* spatially consistent (box centres close, allowing for
//! the UAV's own motion between observations). A track keeps its support — one entry per
//! observation it was seen in — inside a FIFO window of recent steps; a track unseen for the
//! whole window expires. Evidence for the same thing accumulates here before it is promoted
//! into the long-term slots.

use super::candidates::{Candidate, dot, normalize};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// Association and expiry of tracks (`[tracks]` in `config/memory.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrackConfig {
    /// Steps of history a track's support is counted over (the candidate FIFO's length).
    pub fifo: u32,
    /// Minimum cosine similarity between a candidate and a track's mean feature.
    pub associate_similarity: f32,
    /// Maximum distance between box centres, in image widths.
    pub associate_distance: f32,
}

impl Default for TrackConfig {
    fn default() -> Self {
        TrackConfig { fifo: 4, associate_similarity: 0.8, associate_distance: 0.45 }
    }
}

/// One observation of a track.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Support {
    /// Step of the observation.
    pub step: u32,
    /// The associated candidate's score.
    pub score: f32,
    /// Similarity to the track's mean when it was associated (1 for the first).
    pub similarity: f32,
}

/// One thing seen over recent observations, with its evidence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Track {
    /// Unique within its tracker, in order of creation.
    pub id: u64,
    /// Unit-norm running mean of the associated features.
    pub mean: Vec<f32>,
    /// The latest candidate.
    pub last: Candidate,
    /// One entry per observation the track was seen in within the FIFO window, oldest first.
    pub support: VecDeque<Support>,
    /// Written to memory by single-observation promotion already: later writes must come
    /// from persistent promotion.
    pub promoted_once: bool,
}

impl Track {
    /// Mean association similarity over the support (stability of the evidence).
    pub fn stability(&self) -> f32 {
        self.support.iter().map(|s| s.similarity).sum::<f32>() / self.support.len().max(1) as f32
    }
}

/// The live tracks of one episode, and the next id to give.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Tracker {
    /// Live tracks, oldest first; indices change when `expire` drops one.
    pub tracks: Vec<Track>,
    next_id: u64,
}

fn centre(b: &[f32; 4]) -> (f32, f32) {
    ((b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0)
}

impl Tracker {
    /// Associates one observation's candidates; returns, per candidate, the index of the track
    /// it now belongs to.
    pub fn observe(&mut self, step: u32, candidates: &[Candidate], cfg: &TrackConfig) -> Vec<usize> {
        let mut pairs: Vec<(f32, usize, usize)> = Vec::new();
        for (ci, c) in candidates.iter().enumerate() {
            for (ti, t) in self.tracks.iter().enumerate() {
                let sim = dot(&c.feature, &t.mean);
                let (a, b) = (centre(&c.bbox), centre(&t.last.bbox));
                let dist = ((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt();
                if sim >= cfg.associate_similarity && dist <= cfg.associate_distance {
                    pairs.push((sim, ci, ti));
                }
            }
        }
        pairs.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
        let mut of_candidate = vec![usize::MAX; candidates.len()];
        let mut track_used = vec![false; self.tracks.len()];
        for (sim, ci, ti) in pairs {
            if of_candidate[ci] != usize::MAX || track_used[ti] {
                continue;
            }
            of_candidate[ci] = ti;
            track_used[ti] = true;
            let t = &mut self.tracks[ti];
            let n = t.support.len() as f32;
            for (m, v) in t.mean.iter_mut().zip(&candidates[ci].feature) {
                *m = *m * n + v;
            }
            normalize(&mut t.mean);
            t.last = candidates[ci].clone();
            t.support.push_back(Support { step, score: candidates[ci].score, similarity: sim });
        }
        for (ci, c) in candidates.iter().enumerate() {
            if of_candidate[ci] == usize::MAX {
                self.tracks.push(Track {
                    id: self.next_id,
                    mean: c.feature.clone(),
                    last: c.clone(),
                    support: VecDeque::from([Support { step, score: c.score, similarity: 1.0 }]),
                    promoted_once: false,
                });
                self.next_id += 1;
                of_candidate[ci] = self.tracks.len() - 1;
            }
        }
        of_candidate
    }

    /// Drops support older than the FIFO window and tracks left with none. Call after the
    /// step's promotions, with the same step.
    pub fn expire(&mut self, step: u32, cfg: &TrackConfig) {
        for t in &mut self.tracks {
            while t.support.front().is_some_and(|s| s.step + cfg.fifo <= step) {
                t.support.pop_front();
            }
        }
        self.tracks.retain(|t| !t.support.is_empty());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::memory::candidates::Source;

    fn cand(f: [f32; 2], x: f32) -> Candidate {
        Candidate { feature: f.to_vec(), bbox: [x, 0.4, x + 0.1, 0.5], score: 0.8, source: Source::Dense }
    }

    #[test]
    fn associates_similar_nearby_and_expires_old() {
        let cfg = TrackConfig::default();
        let mut t = Tracker::default();
        assert_eq!(t.observe(0, &[cand([1.0, 0.0], 0.1)], &cfg), vec![0]);
        // Same thing moved a little, plus something different: one joins, one starts a track.
        assert_eq!(t.observe(1, &[cand([0.99, 0.14], 0.2), cand([0.0, 1.0], 0.2)], &cfg), vec![0, 1]);
        assert_eq!(t.tracks[0].support.len(), 2);
        // Similar but across the image: not the same track.
        assert_eq!(t.observe(2, &[cand([1.0, 0.0], 0.9)], &cfg), vec![2]);
        t.expire(4, &cfg);
        assert_eq!(t.tracks.len(), 3, "support at steps 1–2 is inside the 4-step window");
        t.expire(6, &cfg);
        assert!(t.tracks.is_empty());
    }
}
