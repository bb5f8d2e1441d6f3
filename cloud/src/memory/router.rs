//! The router: what in an observation is relevant to the instruction, and where.
//!
//! [`Router`] is the seam where a real CLIPSeg/OWLv2 pair could be plugged in; the default
//! [`DualEncoderRouter`] runs the project's own frozen dual encoder. For each observation it
//! gives (a) an L2-normalised feature per grid cell v_g, (b) a dense relevance per cell, and
//! (c) region proposals. The instruction is cut into fixed overlapping token windows (none is
//! truncated); a cell's relevance is the **maximum over windows** of σ(s·cos(v_g, t_w) + b):
//! an instruction mentions several things, and a cell is relevant if any part of it names
//! what the cell shows. Regions are the 4-connected components of cells whose relevance
//! passes `region_threshold`, boxed in normalised image coordinates and scored by their
//! peak relevance (the role OWLv2's boxes play; they are then pooled back into the grid
//! feature space by the paper's area formula in `candidates`).

use super::dual_encoder::{Config, DualEncoder};
use crate::text::cache::{EncodingCache, get_or_encode};
use crate::text::{self, Vocab};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::Mutex;

/// The router's output for one observation.
#[derive(Debug, Clone, PartialEq)]
pub struct RouterOutput {
    /// Cells per side; cell (r, c) covers rows r/grid..(r+1)/grid of the image.
    pub grid: usize,
    /// Feature dimension of a cell.
    pub dim: usize,
    /// (grid², dim), row-major by cell, each cell unit-norm.
    pub features: Vec<f32>,
    /// (grid²) relevance in 0..1.
    pub relevance: Vec<f32>,
    /// Region proposals, highest score first.
    pub regions: Vec<Region>,
}

impl RouterOutput {
    /// The unit-norm feature of cell `cell` (row-major index).
    pub fn cell_feature(&self, cell: usize) -> &[f32] {
        &self.features[cell * self.dim..(cell + 1) * self.dim]
    }

    /// Normalised box `[x0, y0, x1, y1]` of a cell.
    pub fn cell_box(&self, cell: usize) -> [f32; 4] {
        let g = self.grid as f32;
        let (r, c) = ((cell / self.grid) as f32, (cell % self.grid) as f32);
        [c / g, r / g, (c + 1.0) / g, (r + 1.0) / g]
    }
}

/// A proposed region: normalised box and score.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Region {
    /// Normalised `[x0, y0, x1, y1]`.
    pub bbox: [f32; 4],
    /// Peak relevance of the region's cells.
    pub score: f32,
}

/// The instruction as the router needs it: one unit embedding per token window.
#[derive(Debug, Clone, PartialEq)]
pub struct EncodedInstruction {
    /// Number of token windows the instruction was cut into.
    pub windows: usize,
    /// Embedding dimension, the router's feature dimension.
    pub dim: usize,
    /// (windows, dim).
    pub embeddings: Vec<f32>,
}

/// Why the router could not load or route.
#[derive(Debug, thiserror::Error)]
pub enum RouterError {
    /// The instruction has no words (an unknown word still counts: it encodes as `UNK`).
    #[error("instruction is empty")]
    EmptyInstruction,
    /// The observation is not the router's square size.
    #[error(
        "observation is {got:?} but the router takes {want}x{want} RGB (resize it at the edge: the policy was trained at this size)"
    )]
    WrongSize {
        /// (width, height) of the observation given.
        got: (u32, u32),
        /// The side of the square image the router takes.
        want: u32,
    },
    /// A router file is missing, unreadable or does not match the others.
    #[error("router checkpoint {file}: {reason}")]
    Checkpoint {
        /// The file at fault.
        file: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A tensor operation failed.
    #[error("router tensor op: {0}")]
    Tensor(#[from] candle_core::Error),
}

/// Finds what is relevant to the instruction in an observation.
pub trait Router: Send + Sync {
    /// The instruction as one unit embedding per token window; encoded once, it serves every
    /// observation routed against it.
    fn encode_instruction(&self, instruction: &str) -> Result<EncodedInstruction, RouterError>;
    /// `rgb`: row-major RGB8 of `width`×`height`.
    fn route(
        &self,
        rgb: &[u8],
        width: u32,
        height: u32,
        instruction: &EncodedInstruction,
    ) -> Result<RouterOutput, RouterError>;
    /// Side of the square observation the router takes.
    fn image_size(&self) -> u32;
}

/// What is saved beside the router's safetensors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RouterMeta {
    /// Always `ROUTER_FORMAT` for files this build reads.
    pub format: u32,
    /// The dual encoder's sizes.
    pub model: Config,
    /// Fingerprint of the `vocab.json` it was trained with; checked on load.
    pub vocab_fingerprint: u64,
    /// Relevance a cell needs to join a region proposal.
    pub region_threshold: f32,
    /// Retrieval quality measured on held-out cities when it was trained.
    pub eval: serde_json::Value,
    /// The recipe file that built this router (`dreamfly lab train --recipe`), if one did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recipe: Option<String>,
}

/// The format of `router.json` this build reads and writes.
pub const ROUTER_FORMAT: u32 = 1;

/// The default router: the frozen dual encoder.
pub struct DualEncoderRouter {
    model: DualEncoder,
    vocab: Vocab,
    scale: f32,
    bias: f32,
    region_threshold: f32,
    device: Device,
    /// Instructions already encoded: a decision asks for its episode's instruction again at
    /// every step.
    instructions: Mutex<EncodingCache<EncodedInstruction>>,
}

/// Instructions the router keeps encoded (a few KB each): the episodes of 256 UAVs.
const INSTRUCTION_CACHE: usize = 256;

impl DualEncoderRouter {
    /// A router over a loaded model and its vocabulary; fails only if the logit scale and bias
    /// cannot be read.
    pub fn new(model: DualEncoder, vocab: Vocab, region_threshold: f32) -> Result<Self, RouterError> {
        let (scale, bias) = model.scale_and_bias()?;
        Ok(DualEncoderRouter {
            model,
            vocab,
            scale,
            bias,
            region_threshold,
            device: Device::Cpu,
            instructions: Mutex::new(EncodingCache::new(INSTRUCTION_CACHE)),
        })
    }

    /// Loads `<dir>/router.safetensors`, `router.json` and `vocab.json`.
    pub fn load(dir: &Path) -> Result<Self, RouterError> {
        let ck = |file: &Path, reason: String| RouterError::Checkpoint { file: file.display().to_string(), reason };
        let meta_file = dir.join("router.json");
        let meta_text = std::fs::read_to_string(&meta_file).map_err(|e| ck(&meta_file, e.to_string()))?;
        let meta: RouterMeta = serde_json::from_str(&meta_text).map_err(|e| ck(&meta_file, e.to_string()))?;
        if meta.format != ROUTER_FORMAT {
            return Err(ck(&meta_file, format!("format {} but this build reads {ROUTER_FORMAT}", meta.format)));
        }
        meta.model.validate().map_err(|e| ck(&meta_file, e))?;
        let vocab_file = dir.join("vocab.json");
        let vocab = Vocab::load(&vocab_file).map_err(|e| ck(&vocab_file, e.to_string()))?;
        if vocab.fingerprint() != meta.vocab_fingerprint || vocab.len() != meta.model.vocab_size {
            return Err(ck(
                &vocab_file,
                format!(
                    "vocabulary ({} words) does not match the one the router was trained with ({})",
                    vocab.len(),
                    meta.model.vocab_size
                ),
            ));
        }
        let weights = dir.join("router.safetensors");
        let tensors =
            candle_core::safetensors::load(&weights, &Device::Cpu).map_err(|e| ck(&weights, e.to_string()))?;
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
        let model = DualEncoder::new(vb, &meta.model).map_err(|e| ck(&weights, e.to_string()))?;
        DualEncoderRouter::new(model, vocab, meta.region_threshold)
    }

    /// The vocabulary instructions are tokenized with.
    pub fn vocab(&self) -> &Vocab {
        &self.vocab
    }

    /// The dual encoder behind it.
    pub fn model(&self) -> &DualEncoder {
        &self.model
    }
}

/// Pixels to the model's input: (1, 3, H, W), centred on 0.
pub fn image_tensor(rgb: &[u8], width: usize, height: usize, device: &Device) -> candle_core::Result<Tensor> {
    let data: Vec<f32> = rgb.iter().map(|&v| v as f32 / 255.0 - 0.5).collect();
    Tensor::from_vec(data, (height, width, 3), device)?.permute((2, 0, 1))?.unsqueeze(0)
}

/// Token windows as model inputs: ids (n, window) and mask (n, window).
pub fn window_tensors(windows: &[&[u32]], size: usize, device: &Device) -> candle_core::Result<(Tensor, Tensor)> {
    let mut ids = vec![0u32; windows.len() * size];
    let mut mask = vec![0f32; windows.len() * size];
    for (i, w) in windows.iter().enumerate() {
        for (j, &t) in w.iter().take(size).enumerate() {
            ids[i * size + j] = t;
            mask[i * size + j] = 1.0;
        }
    }
    Ok((Tensor::from_vec(ids, (windows.len(), size), device)?, Tensor::from_vec(mask, (windows.len(), size), device)?))
}

impl Router for DualEncoderRouter {
    fn encode_instruction(&self, instruction: &str) -> Result<EncodedInstruction, RouterError> {
        let encoded = get_or_encode(&self.instructions, instruction, |instruction| {
            let ids = self.vocab.encode(instruction);
            if ids.is_empty() {
                return Err(RouterError::EmptyInstruction);
            }
            let cfg = &self.model.cfg;
            let wins = text::windows(&ids, cfg.window, cfg.stride);
            let (t, m) = window_tensors(&wins, cfg.window, &self.device)?;
            let e = self.model.text.forward(&t, &m)?; // (windows, dim)
            Ok(EncodedInstruction { windows: wins.len(), dim: cfg.dim, embeddings: e.flatten_all()?.to_vec1()? })
        })?;
        Ok(EncodedInstruction::clone(&encoded))
    }

    fn route(
        &self,
        rgb: &[u8],
        width: u32,
        height: u32,
        instruction: &EncodedInstruction,
    ) -> Result<RouterOutput, RouterError> {
        let want = self.image_size();
        if width != want || height != want || rgb.len() != (want * want * 3) as usize {
            return Err(RouterError::WrongSize { got: (width, height), want });
        }
        let x = image_tensor(rgb, want as usize, want as usize, &self.device)?;
        let features: Vec<f32> = self.model.image.forward(&x)?.flatten_all()?.to_vec1()?; // (cells·dim)
        let cfg = &self.model.cfg;
        let relevance = relevance(&features, cfg.dim, instruction, self.scale, self.bias);
        let regions = propose_regions(&relevance, cfg.grid, self.region_threshold);
        Ok(RouterOutput { grid: cfg.grid, dim: cfg.dim, features, relevance, regions })
    }

    fn image_size(&self) -> u32 {
        self.model.cfg.image_size as u32
    }
}

/// Per cell: max over windows of σ(scale · cos + bias).
pub fn relevance(features: &[f32], dim: usize, instruction: &EncodedInstruction, scale: f32, bias: f32) -> Vec<f32> {
    features
        .chunks_exact(dim)
        .map(|v| {
            let best = instruction
                .embeddings
                .chunks_exact(dim)
                .map(|t| v.iter().zip(t).map(|(a, b)| a * b).sum::<f32>())
                .fold(f32::NEG_INFINITY, f32::max);
            1.0 / (1.0 + (-(scale * best + bias)).exp())
        })
        .collect()
}

/// 4-connected components of cells at or above `threshold`, as boxes scored by peak relevance.
pub fn propose_regions(relevance: &[f32], grid: usize, threshold: f32) -> Vec<Region> {
    let mut seen = vec![false; relevance.len()];
    let mut regions = Vec::new();
    for start in 0..relevance.len() {
        if seen[start] || relevance[start] < threshold {
            continue;
        }
        let (mut r0, mut c0, mut r1, mut c1, mut peak) = (grid, grid, 0, 0, 0.0f32);
        let mut stack = vec![start];
        seen[start] = true;
        while let Some(cell) = stack.pop() {
            let (r, c) = (cell / grid, cell % grid);
            (r0, c0, r1, c1) = (r0.min(r), c0.min(c), r1.max(r), c1.max(c));
            peak = peak.max(relevance[cell]);
            let mut push = |n: usize| {
                if !seen[n] && relevance[n] >= threshold {
                    seen[n] = true;
                    stack.push(n);
                }
            };
            if r > 0 {
                push(cell - grid);
            }
            if r + 1 < grid {
                push(cell + grid);
            }
            if c > 0 {
                push(cell - 1);
            }
            if c + 1 < grid {
                push(cell + 1);
            }
        }
        let g = grid as f32;
        regions.push(Region {
            bbox: [c0 as f32 / g, r0 as f32 / g, (c1 + 1) as f32 / g, (r1 + 1) as f32 / g],
            score: peak,
        });
    }
    regions.sort_by(|a, b| b.score.total_cmp(&a.score));
    regions
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn regions_are_connected_components() {
        // 4×4 grid: a 2×2 blob top-left and a single cell bottom-right.
        let mut rel = vec![0.0f32; 16];
        for i in [0, 1, 4, 5] {
            rel[i] = 0.6;
        }
        rel[5] = 0.9;
        rel[15] = 0.7;
        let regions = propose_regions(&rel, 4, 0.5);
        assert_eq!(regions.len(), 2);
        assert_eq!(regions[0], Region { bbox: [0.0, 0.0, 0.5, 0.5], score: 0.9 });
        assert_eq!(regions[1], Region { bbox: [0.75, 0.75, 1.0, 1.0], score: 0.7 });
        assert!(propose_regions(&rel, 4, 0.95).is_empty());
    }

    #[test]
    fn relevance_takes_the_best_window() {
        let feats = [1.0, 0.0, 0.0, 1.0]; // two cells, dim 2
        let instr = EncodedInstruction { windows: 2, dim: 2, embeddings: vec![1.0, 0.0, -1.0, 0.0] };
        let r = relevance(&feats, 2, &instr, 10.0, -5.0);
        assert!((r[0] - 1.0 / (1.0 + (-5.0f32).exp())).abs() < 1e-6, "cell 0 matches window 0");
        assert!((r[1] - 1.0 / (1.0 + 5.0f32.exp())).abs() < 1e-6, "cell 1 is orthogonal to both");
    }
}
