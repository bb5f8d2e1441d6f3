//! One decision's inputs as plain rows, and batches of them as tensors.
//!
//! The training cache stores exactly these rows and the planner builds them from a request,
//! so what the network sees in training and in flight is produced by the same code.

use super::model::{Config, ContextTokens, Inputs, Tokens, downsample_rgb, pixel_tensor};
use super::tokens::{Layout, pad_rows};
use crate::memory::{RouterOutput, SlotTensor};
use candle_core::{Device, Result, Tensor};
use dreamfly_proto::Action;

/// Borrowed rows of one decision.
#[derive(Debug, Clone, Copy)]
pub struct Rows<'a> {
    /// side × side × 3 RGB8.
    pub pixels: &'a [u8],
    /// P × (router_dim + 1): cell feature then relevance.
    pub cells: &'a [f32],
    /// slots × slot_width, and μ.
    pub slots: &'a [f32],
    pub valid: &'a [f32],
}

/// Owned rows, as the planner builds them.
#[derive(Debug, Clone, PartialEq)]
pub struct OwnedRows {
    pub pixels: Vec<u8>,
    pub cells: Vec<f32>,
    pub slots: Vec<f32>,
    pub valid: Vec<f32>,
}

impl OwnedRows {
    pub fn build(
        cfg: &Config,
        rgb: &[u8],
        width: u32,
        height: u32,
        routed: &RouterOutput,
        memory: &SlotTensor,
    ) -> std::result::Result<Self, String> {
        if routed.grid * routed.grid != cfg.image_tokens() || routed.dim != cfg.router_dim {
            return Err(format!(
                "router gives {}² cells of {} features; the policy expects {} cells of {}",
                routed.grid,
                routed.dim,
                cfg.image_tokens(),
                cfg.router_dim
            ));
        }
        if memory.slots != cfg.slots || memory.width != cfg.slot_width() {
            return Err(format!(
                "memory has {} slots of width {}; the policy expects {} of {}",
                memory.slots,
                memory.width,
                cfg.slots,
                cfg.slot_width()
            ));
        }
        let mut cells = Vec::with_capacity(cfg.image_tokens() * (cfg.router_dim + 1));
        for c in 0..routed.grid * routed.grid {
            cells.extend_from_slice(routed.cell_feature(c));
            cells.push(routed.relevance[c]);
        }
        Ok(OwnedRows {
            pixels: downsample_rgb(rgb, width, height, cfg.image_size)?,
            cells,
            slots: memory.rows.clone(),
            valid: memory.valid.clone(),
        })
    }

    pub fn as_rows(&self) -> Rows<'_> {
        Rows { pixels: &self.pixels, cells: &self.cells, slots: &self.slots, valid: &self.valid }
    }
}

pub fn inputs(cfg: &Config, batch: &[Rows<'_>], device: &Device) -> Result<Inputs> {
    let b = batch.len();
    let pixels: Vec<u8> = batch.iter().flat_map(|r| r.pixels.iter().copied()).collect();
    let cells: Vec<f32> = batch.iter().flat_map(|r| r.cells.iter().copied()).collect();
    let slots: Vec<f32> = batch.iter().flat_map(|r| r.slots.iter().copied()).collect();
    let valid: Vec<f32> = batch.iter().flat_map(|r| r.valid.iter().copied()).collect();
    let p = cfg.image_tokens();
    Ok(Inputs {
        pixels: pixel_tensor(&pixels, cfg.image_size, device)?,
        cells: Tensor::from_vec(cells, (b, p, cfg.router_dim + 1), device)?,
        slots: Tensor::from_vec(slots, (b, cfg.slots, cfg.slot_width()), device)?,
        slot_valid: Tensor::from_vec(valid, (b, cfg.slots), device)?,
    })
}

/// Each sample's layout and token row (context and current slots).
fn layouts(cfg: &Config, words: &[&[u32]], slots: &[Vec<Option<Action>>]) -> Result<(Vec<Layout>, Vec<Vec<u32>>)> {
    let vocab = cfg.vocab();
    let mut rows = Vec::with_capacity(words.len());
    let mut layouts = Vec::with_capacity(words.len());
    for (w, s) in words.iter().zip(slots) {
        if w.len() > cfg.max_text {
            candle_core::bail!("instruction of {} tokens is longer than max_text {}", w.len(), cfg.max_text);
        }
        let l = Layout { image_tokens: cfg.image_tokens(), text_tokens: w.len(), k: cfg.k };
        rows.push(l.tokens(&vocab, w, s));
        layouts.push(l);
    }
    Ok((layouts, rows))
}

/// Decision steps, capped to the last step bucket, and the [ASSIST] one-hot (b, width, 1).
fn steps_and_assist(
    cfg: &Config,
    layouts: &[Layout],
    steps: &[usize],
    width: usize,
    device: &Device,
) -> Result<(Tensor, Tensor)> {
    let (b, p) = (layouts.len(), cfg.image_tokens());
    let mut assist = vec![0f32; b * width];
    for (i, l) in layouts.iter().enumerate() {
        assist[i * width + l.assist() - p] = 1.0;
    }
    let last = cfg.step_buckets.saturating_sub(1);
    let step_ids: Vec<u32> = (0..b).map(|i| steps.get(i).copied().unwrap_or(0).min(last) as u32).collect();
    Ok((Tensor::from_vec(step_ids, b, device)?, Tensor::from_vec(assist, (b, width, 1), device)?))
}

/// The token part for a batch: each sample's words, decision step and current slot state.
pub fn tokens(
    cfg: &Config,
    words: &[&[u32]],
    steps: &[usize],
    slots: &[Vec<Option<Action>>],
    device: &Device,
) -> Result<Tokens> {
    let p = cfg.image_tokens();
    let (layouts, rows) = layouts(cfg, words, slots)?;
    let (ids, mask, width) = pad_rows(&rows, p);
    let total = p + width;
    let queries: Vec<u32> = layouts
        .iter()
        .enumerate()
        .flat_map(|(i, l)| (0..cfg.k).map(move |h| (i * total + l.query(h)) as u32))
        .collect();
    let b = words.len();
    let (steps, assist) = steps_and_assist(cfg, &layouts, steps, width, device)?;
    // Context queries (before the slots) get −1e9 on slot keys; slots and padding see all.
    let context_blind = if cfg.context_attends_slots {
        None
    } else {
        let mut blind = vec![0f32; b * total * total];
        for (i, l) in layouts.iter().enumerate() {
            let first_slot = l.assist() + 1;
            for q in 0..first_slot {
                let row = (i * total + q) * total;
                blind[row + first_slot..row + first_slot + cfg.k].fill(-1e9);
            }
        }
        Some(Tensor::from_vec(blind, (b, 1, total, total), device)?)
    };
    Ok(Tokens {
        ids: Tensor::from_vec(ids, (b, width), device)?,
        key_mask: Tensor::from_vec(mask, (b, total), device)?,
        queries: Tensor::from_vec(queries, b * cfg.k, device)?,
        steps,
        assist,
        context_blind,
    })
}

/// The context part for the prefix cache: [BOS] words [ASSIST] per sample, padded.
pub fn context_tokens(cfg: &Config, words: &[&[u32]], steps: &[usize], device: &Device) -> Result<ContextTokens> {
    let p = cfg.image_tokens();
    let none = vec![Vec::new(); words.len()];
    let (layouts, rows) = layouts(cfg, words, &none)?;
    let (ids, mask, width) = pad_rows(&rows, p);
    let total = p + width;
    let b = words.len();
    let (steps, assist) = steps_and_assist(cfg, &layouts, steps, width, device)?;
    let assist_index: Vec<u32> = layouts.iter().enumerate().map(|(i, l)| (i * total + l.assist()) as u32).collect();
    let slot_positions: Vec<u32> =
        layouts.iter().flat_map(|l| (0..cfg.k).map(move |h| (l.assist() + 1 + h) as u32)).collect();
    Ok(ContextTokens {
        ids: Tensor::from_vec(ids, (b, width), device)?,
        key_mask: Tensor::from_vec(mask, (b, total), device)?,
        steps,
        assist,
        assist_index: Tensor::from_vec(assist_index, b, device)?,
        slot_positions: Tensor::from_vec(slot_positions, (b, cfg.k), device)?,
    })
}

/// The slots' current tokens (b, K): an action's token, or [MASK].
pub fn slot_ids(cfg: &Config, slots: &[Vec<Option<Action>>], device: &Device) -> Result<Tensor> {
    let vocab = &cfg.vocab();
    let ids: Vec<u32> =
        slots.iter().flat_map(|s| (0..cfg.k).map(move |h| vocab.slot(s.get(h).copied().flatten()))).collect();
    Tensor::from_vec(ids, (slots.len(), cfg.k), device)
}
