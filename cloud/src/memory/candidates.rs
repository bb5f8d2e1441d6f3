//! Instruction-conditioned candidates from one router output.
//!
//! Dense candidates are the most relevant cells with their cell features (CLIPSeg's role);
//! region candidates are the router's boxes, represented in the same grid feature space by
//! the paper's formula f(b) = Norm(Σ_g area(G_g ∩ b) v_g). Two candidates are consolidated
//! only when both their spatial overlap (intersection over the smaller area, so a cell inside
//! a region counts as overlapping it) and their visual similarity pass thresholds.

use super::router::RouterOutput;
use serde::{Deserialize, Serialize};

/// What becomes a candidate and when two are consolidated (`[candidates]` in `config/memory.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CandidateConfig {
    /// Cells at or above this relevance become dense candidates.
    pub dense_threshold: f32,
    /// At most this many dense candidates per observation (the most relevant).
    pub max_dense: usize,
    /// Consolidate when overlap (∩ / smaller area) ≥ this …
    pub consolidate_overlap: f32,
    /// … and cosine similarity ≥ this.
    pub consolidate_similarity: f32,
}

impl Default for CandidateConfig {
    fn default() -> Self {
        CandidateConfig { dense_threshold: 0.2, max_dense: 6, consolidate_overlap: 0.5, consolidate_similarity: 0.75 }
    }
}

/// Where a candidate came from; at equal score a region is consolidated before a cell.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Source {
    /// One grid cell whose relevance passed `dense_threshold`.
    Dense,
    /// One of the router's region proposals, pooled into the grid feature space.
    Region,
}

/// Something in one observation that may be relevant to the instruction: the input to track
/// association and promotion.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Candidate {
    /// Unit-norm feature in the router's grid space.
    pub feature: Vec<f32>,
    /// Normalised `[x0, y0, x1, y1]`.
    pub bbox: [f32; 4],
    /// Relevance in 0..1: the cell's, or the region's peak; the highest of those consolidated.
    pub score: f32,
    /// Dense cell or region (the first one kept, when several were consolidated).
    pub source: Source,
}

/// The dot product of two equal-length vectors (the cosine, for unit-norm ones).
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Scales `v` to unit L2 norm in place; a (near-)zero vector is left as it is.
pub fn normalize(v: &mut [f32]) {
    let n = dot(v, v).sqrt();
    if n > 1e-12 {
        v.iter_mut().for_each(|x| *x /= n);
    }
}

/// Area of a normalised `[x0, y0, x1, y1]` box; 0 for an empty or inverted one.
pub fn area(b: &[f32; 4]) -> f32 {
    (b[2] - b[0]).max(0.0) * (b[3] - b[1]).max(0.0)
}

/// Area of the intersection of two boxes (0 when they do not meet).
pub fn intersection(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    area(&[a[0].max(b[0]), a[1].max(b[1]), a[2].min(b[2]), a[3].min(b[3])])
}

/// Intersection over the smaller box's area.
pub fn overlap(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    let m = area(a).min(area(b));
    if m <= 0.0 { 0.0 } else { intersection(a, b) / m }
}

/// f(b) = Norm(Σ_g area(G_g ∩ b) v_g).
pub fn pool_region(out: &RouterOutput, bbox: &[f32; 4]) -> Vec<f32> {
    let mut f = vec![0.0f32; out.dim];
    for cell in 0..out.grid * out.grid {
        let w = intersection(&out.cell_box(cell), bbox);
        if w > 0.0 {
            for (acc, v) in f.iter_mut().zip(out.cell_feature(cell)) {
                *acc += w * v;
            }
        }
    }
    normalize(&mut f);
    f
}

/// Dense and region candidates, consolidated, most relevant first.
pub fn build(out: &RouterOutput, cfg: &CandidateConfig) -> Vec<Candidate> {
    let mut cells: Vec<usize> = (0..out.relevance.len()).filter(|&c| out.relevance[c] >= cfg.dense_threshold).collect();
    cells.sort_by(|a, b| out.relevance[*b].total_cmp(&out.relevance[*a]).then(a.cmp(b)));
    cells.truncate(cfg.max_dense);
    let mut raw: Vec<Candidate> = out
        .regions
        .iter()
        .map(|r| Candidate { feature: pool_region(out, &r.bbox), bbox: r.bbox, score: r.score, source: Source::Region })
        .chain(cells.into_iter().map(|c| Candidate {
            feature: out.cell_feature(c).to_vec(),
            bbox: out.cell_box(c),
            score: out.relevance[c],
            source: Source::Dense,
        }))
        .collect();
    // Regions first at equal score: a region absorbs the cells inside it.
    raw.sort_by(|a, b| b.score.total_cmp(&a.score).then((a.source == Source::Dense).cmp(&(b.source == Source::Dense))));
    let mut merged: Vec<Candidate> = Vec::with_capacity(raw.len());
    for c in raw {
        let hit = merged.iter_mut().find(|m| {
            overlap(&m.bbox, &c.bbox) >= cfg.consolidate_overlap
                && dot(&m.feature, &c.feature) >= cfg.consolidate_similarity
        });
        match hit {
            Some(m) => {
                let (wm, wc) = (m.score, c.score);
                for (a, b) in m.feature.iter_mut().zip(&c.feature) {
                    *a = wm * *a + wc * b;
                }
                normalize(&mut m.feature);
                m.bbox = [
                    m.bbox[0].min(c.bbox[0]),
                    m.bbox[1].min(c.bbox[1]),
                    m.bbox[2].max(c.bbox[2]),
                    m.bbox[3].max(c.bbox[3]),
                ];
                m.score = m.score.max(c.score);
            }
            None => merged.push(c),
        }
    }
    merged
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::memory::router::Region;

    /// A 2×2 grid, dim 2: cells 0 and 1 point along x, cells 2 and 3 along y.
    fn output(regions: Vec<Region>, relevance: Vec<f32>) -> RouterOutput {
        RouterOutput { grid: 2, dim: 2, features: vec![1.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0], relevance, regions }
    }

    #[test]
    fn region_feature_is_the_area_weighted_normalised_sum() {
        let out = output(vec![], vec![0.0; 4]);
        // Covers all of cell 0 (area 0.25) and a quarter of cell 2 (0.0625).
        let f = pool_region(&out, &[0.0, 0.0, 0.5, 0.625]);
        let n = (0.25f32.powi(2) + 0.0625f32.powi(2)).sqrt();
        assert!((f[0] - 0.25 / n).abs() < 1e-6 && (f[1] - 0.0625 / n).abs() < 1e-6, "{f:?}");
    }

    #[test]
    fn consolidates_only_when_overlapping_and_similar() {
        // Region over the top row (x-features) plus dense cells 0 (inside, similar) and 2
        // (outside). Cell 3 is similar to nothing on top but does not overlap it either.
        let out = output(vec![Region { bbox: [0.0, 0.0, 1.0, 0.5], score: 0.9 }], vec![0.8, 0.2, 0.7, 0.6]);
        let c = build(&out, &CandidateConfig::default());
        assert_eq!(c.len(), 3, "{c:?}");
        assert_eq!((c[0].source, c[0].bbox, c[0].score), (Source::Region, [0.0, 0.0, 1.0, 0.5], 0.9));
        assert!(c[1..].iter().all(|x| x.source == Source::Dense));
        // Dissimilar features never merge even when the boxes coincide.
        let mut out2 = output(vec![Region { bbox: [0.0, 0.5, 0.5, 1.0], score: 0.9 }], vec![0.0; 4]);
        out2.features[4..6].copy_from_slice(&[0.0, 1.0]);
        let cfg = CandidateConfig { consolidate_similarity: 1.1, ..Default::default() };
        out2.relevance[2] = 0.9;
        assert_eq!(build(&out2, &cfg).len(), 2);
    }
}
