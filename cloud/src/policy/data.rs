//! The policy's training data: every decision step of a split with its prefix memory.
//!
//! Built once from a dataset by running the frozen router and memory operator along the
//! expert trajectories (`memory::prefix`, the deployment code path), then saved as one
//! safetensors file plus a JSON index, keyed by a hash of everything it was built from, so
//! every ablation and LiteStop trains on identical inputs.

use super::features::{OwnedRows, Rows};
use super::model::Config;
use crate::memory::prefix::{RecordedFrame, prefix_memories};
use crate::memory::{MemoryConfig, Router};
use crate::text::Vocab;
use candle_core::{Device, Tensor};
use dreamfly_proto::Action;
use dreamfly_sim::dataset::{Episode, FrameSource};
use dreamfly_sim::render::POLICY_RESOLUTION;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CachedEpisode {
    pub name: String,
    pub words: Vec<u32>,
    pub actions: Vec<Action>,
    /// Index of its first step in the cache.
    pub first: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Index {
    key: String,
    side: usize,
    cell_width: usize,
    slots: usize,
    slot_width: usize,
    episodes: Vec<CachedEpisode>,
}

/// What a cache is built from.
#[derive(Clone, Copy)]
pub struct Sources<'a> {
    pub episodes: &'a [Episode],
    pub frames: &'a FrameSource,
    pub router: &'a dyn Router,
    pub vocab: &'a Vocab,
    pub memory: &'a MemoryConfig,
}

pub struct StepCache {
    index: Index,
    pixels: Vec<u8>,
    cells: Vec<f32>,
    slots: Vec<f32>,
    valid: Vec<f32>,
    /// (episode, t) of each step.
    steps: Vec<(u32, u32)>,
}

#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    #[error("episode {episode}: {reason}")]
    Episode { episode: String, reason: String },
    #[error("{file}: {reason}")]
    File { file: PathBuf, reason: String },
}

fn file_err(file: &Path, e: impl std::fmt::Display) -> CacheError {
    CacheError::File { file: file.to_path_buf(), reason: e.to_string() }
}

impl StepCache {
    /// Renders (or reads) every frame, runs router + memory, and keeps the rows.
    pub fn build(
        key: &str,
        src: &Sources<'_>,
        cfg: &Config,
        tick: &(dyn Fn() + Sync),
    ) -> Result<StepCache, CacheError> {
        let Sources { episodes, frames, router, vocab, memory } = *src;
        let res = POLICY_RESOLUTION;
        let per: Vec<Result<Vec<OwnedRows>, CacheError>> = episodes
            .par_iter()
            .map(|e| {
                let err = |reason: String| CacheError::Episode { episode: e.image_path.clone(), reason };
                let rgb: Vec<Vec<u8>> = (0..e.actions.len())
                    .map(|i| frames.frame(e, i, res, res))
                    .collect::<Result<_, _>>()
                    .map_err(|x| err(x.to_string()))?;
                let recorded: Vec<RecordedFrame> =
                    rgb.iter().map(|p| RecordedFrame { rgb: p, width: res, height: res }).collect();
                let steps = prefix_memories(router, memory, &e.instruction, &recorded, cfg.router_dim)
                    .map_err(|x| err(x.to_string()))?;
                let rows = steps
                    .iter()
                    .zip(&rgb)
                    .map(|(s, px)| OwnedRows::build(cfg, px, res, res, &s.routed, &s.memory).map_err(&err))
                    .collect();
                tick();
                rows
            })
            .collect();
        let mut cache = StepCache {
            index: Index {
                key: key.to_string(),
                side: cfg.image_size,
                cell_width: cfg.image_tokens() * (cfg.router_dim + 1),
                slots: cfg.slots,
                slot_width: cfg.slot_width(),
                episodes: Vec::new(),
            },
            pixels: Vec::new(),
            cells: Vec::new(),
            slots: Vec::new(),
            valid: Vec::new(),
            steps: Vec::new(),
        };
        for (e, rows) in episodes.iter().zip(per) {
            let rows = rows?;
            let words = vocab.encode(&e.instruction);
            if words.len() > cfg.max_text {
                return Err(CacheError::Episode {
                    episode: e.image_path.clone(),
                    reason: format!("instruction of {} tokens exceeds max_text {}", words.len(), cfg.max_text),
                });
            }
            let ei = cache.index.episodes.len() as u32;
            cache.index.episodes.push(CachedEpisode {
                name: e.image_path.clone(),
                words,
                actions: e.actions.clone(),
                first: cache.steps.len(),
            });
            for (t, r) in rows.into_iter().enumerate() {
                cache.pixels.extend_from_slice(&r.pixels);
                cache.cells.extend_from_slice(&r.cells);
                cache.slots.extend_from_slice(&r.slots);
                cache.valid.extend_from_slice(&r.valid);
                cache.steps.push((ei, t as u32));
            }
        }
        Ok(cache)
    }

    pub fn key(&self) -> &str {
        &self.index.key
    }

    pub fn len(&self) -> usize {
        self.steps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    pub fn episodes(&self) -> &[CachedEpisode] {
        &self.index.episodes
    }

    /// Step i: its episode, its t, and its rows.
    pub fn step(&self, i: usize) -> (&CachedEpisode, usize, Rows<'_>) {
        let (e, t) = self.steps[i];
        let ix = &self.index;
        let px = ix.side * ix.side * 3;
        let rows = Rows {
            pixels: &self.pixels[i * px..(i + 1) * px],
            cells: &self.cells[i * ix.cell_width..(i + 1) * ix.cell_width],
            slots: &self.slots[i * ix.slots * ix.slot_width..(i + 1) * ix.slots * ix.slot_width],
            valid: &self.valid[i * ix.slots..(i + 1) * ix.slots],
        };
        (&ix.episodes[e as usize], t as usize, rows)
    }

    /// Checks the cache was built for this model's input sizes.
    pub fn check(&self, cfg: &Config) -> Result<(), String> {
        let ix = &self.index;
        if ix.side != cfg.image_size
            || ix.cell_width != cfg.image_tokens() * (cfg.router_dim + 1)
            || ix.slots != cfg.slots
            || ix.slot_width != cfg.slot_width()
        {
            return Err(format!(
                "cache rows (frame {}, cells {}, {} slots × {}) do not fit the policy config",
                ix.side, ix.cell_width, ix.slots, ix.slot_width
            ));
        }
        Ok(())
    }

    /// `<stem>.safetensors` with the rows and `<stem>.json` with the index.
    pub fn save(&self, stem: &Path) -> Result<(), CacheError> {
        let dev = Device::Cpu;
        let n = self.steps.len();
        let flat_steps: Vec<u32> = self.steps.iter().flat_map(|&(e, t)| [e, t]).collect();
        let t = |r: candle_core::Result<Tensor>| r.map_err(|e| file_err(stem, e));
        let tensors: HashMap<String, Tensor> = [
            ("pixels", t(Tensor::from_slice(&self.pixels, self.pixels.len(), &dev))?),
            ("cells", t(Tensor::from_slice(&self.cells, self.cells.len(), &dev))?),
            ("slots", t(Tensor::from_slice(&self.slots, self.slots.len(), &dev))?),
            ("valid", t(Tensor::from_slice(&self.valid, self.valid.len(), &dev))?),
            ("steps", t(Tensor::from_slice(&flat_steps, 2 * n, &dev))?),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        if let Some(dir) = stem.parent() {
            std::fs::create_dir_all(dir).map_err(|e| file_err(dir, e))?;
        }
        let st = stem.with_extension("safetensors");
        candle_core::safetensors::save(&tensors, &st).map_err(|e| file_err(&st, e))?;
        let js = stem.with_extension("json");
        let text = serde_json::to_string(&self.index).map_err(|e| file_err(&js, e))?;
        std::fs::write(&js, text).map_err(|e| file_err(&js, e))
    }

    /// Loads a saved cache; `None` when absent or built from different inputs (`key`).
    pub fn load(stem: &Path, key: &str) -> Result<Option<StepCache>, CacheError> {
        let js = stem.with_extension("json");
        let st = stem.with_extension("safetensors");
        let Ok(text) = std::fs::read_to_string(&js) else { return Ok(None) };
        let index: Index = serde_json::from_str(&text).map_err(|e| file_err(&js, e))?;
        if index.key != key {
            return Ok(None);
        }
        let mut tensors = candle_core::safetensors::load(&st, &Device::Cpu).map_err(|e| file_err(&st, e))?;
        let mut take = |name: &str| tensors.remove(name).ok_or_else(|| file_err(&st, format!("no tensor {name}")));
        let (px, cells, slots, valid, steps) =
            (take("pixels")?, take("cells")?, take("slots")?, take("valid")?, take("steps")?);
        let v = |r: candle_core::Result<Vec<f32>>| r.map_err(|e| file_err(&st, e));
        let flat: Vec<u32> = steps.to_vec1().map_err(|e| file_err(&st, e))?;
        let cache = StepCache {
            pixels: px.to_vec1().map_err(|e| file_err(&st, e))?,
            cells: v(cells.to_vec1())?,
            slots: v(slots.to_vec1())?,
            valid: v(valid.to_vec1())?,
            steps: flat.chunks_exact(2).map(|c| (c[0], c[1])).collect(),
            index,
        };
        let n = cache.steps.len();
        let ix = &cache.index;
        let sizes_ok = cache.pixels.len() == n * ix.side * ix.side * 3
            && cache.cells.len() == n * ix.cell_width
            && cache.slots.len() == n * ix.slots * ix.slot_width
            && cache.valid.len() == n * ix.slots
            && cache
                .steps
                .iter()
                .all(|&(e, t)| ix.episodes.get(e as usize).is_some_and(|ep| (t as usize) < ep.actions.len()));
        if !sizes_ok {
            return Err(file_err(&st, "tensor sizes do not match the index (truncated or foreign file)"));
        }
        Ok(Some(cache))
    }
}
