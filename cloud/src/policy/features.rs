//! One decision's inputs as plain rows, and batches of them as tensors.
//!
//! The training cache stores exactly these rows and the planner builds them from a request,
//! so what the network sees in training and in flight is produced by the same code.

use super::model::{Config, ContextTokens, Inputs, Marks, Tokens, downsample_rgb, pixel_tensor};
use super::tokens::{Layout, attends, pad_rows};
use crate::memory::{RouterOutput, SlotTensor};
use crate::text::PAD;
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
        Ok(OwnedRows {
            pixels: downsample_rgb(rgb, width, height, cfg.image_size)?,
            cells: cell_rows(routed),
            slots: memory.rows.clone(),
            valid: memory.valid.clone(),
        })
    }

    pub fn as_rows(&self) -> Rows<'_> {
        Rows { pixels: &self.pixels, cells: &self.cells, slots: &self.slots, valid: &self.valid }
    }
}

/// The router's output as P rows of (cell feature, relevance).
pub fn cell_rows(routed: &RouterOutput) -> Vec<f32> {
    let mut cells = Vec::with_capacity(routed.grid * routed.grid * (routed.dim + 1));
    for c in 0..routed.grid * routed.grid {
        cells.extend_from_slice(routed.cell_feature(c));
        cells.push(routed.relevance[c]);
    }
    cells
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

/// What the policy reads at step t beside the frame and the memory: the token ids of
/// [`context_words`] and each word's clause (`text::clauses`; empty when not given).
#[derive(Debug, Clone, PartialEq)]
pub struct Context {
    pub tokens: Vec<u32>,
    pub clauses: Vec<u32>,
}

/// The text the policy reads at step t: the instruction's words, then a block of
/// `cfg.history` tokens holding the latest actions executed before t as their χ tokens (oldest
/// first, right-aligned so the last one is just before [ASSIST], [PAD] where there was none
/// yet). With `slot_anchored_positions` the block's position ids never change. In the reader's
/// layout (`actions_after_assist`) the same latest actions follow unpadded; [`tokens`] puts
/// them after [ASSIST]. `clauses` holds one clause per word, or nothing.
pub fn context_words(
    cfg: &Config,
    words: &[u32],
    clauses: &[u32],
    executed: &[Action],
) -> std::result::Result<Context, String> {
    if words.len() > cfg.max_text {
        return Err(format!("instruction of {} tokens is longer than max_text {}", words.len(), cfg.max_text));
    }
    if !clauses.is_empty() && clauses.len() != words.len() {
        return Err(format!("{} clause marks for {} words", clauses.len(), words.len()));
    }
    if cfg.clause_marks && clauses.is_empty() && !words.is_empty() {
        return Err("the model reads clause marks and none were given with the words".into());
    }
    let vocab = cfg.vocab();
    let recent = &executed[executed.len().saturating_sub(cfg.history)..];
    let padding = if cfg.actions_after_assist { 0 } else { cfg.history - recent.len() };
    let none = std::iter::repeat_n(PAD, padding);
    let tokens = words.iter().copied().chain(none).chain(recent.iter().map(|&a| vocab.action(a))).collect();
    Ok(Context { tokens, clauses: clauses.to_vec() })
}

/// How many tokens at the end of a context from [`context_words`] are executed actions that
/// go after [ASSIST]: in the reader's layout its trailing χ tokens (no word is one), else none.
fn executed_tail(cfg: &Config, context: &[u32]) -> usize {
    if !cfg.actions_after_assist {
        return 0;
    }
    let actions = cfg.vocab().action_range();
    context.iter().rev().take_while(|&&t| actions.contains(&(t as usize))).count()
}

/// Where things sit for a context from [`context_words`].
pub fn layout(cfg: &Config, context: &[u32]) -> Layout {
    let executed = executed_tail(cfg, context);
    Layout { image_tokens: cfg.image_tokens(), text_tokens: context.len() - executed, executed, k: cfg.k }
}

/// Each sample's layout and token row (context and current slots).
fn layouts(cfg: &Config, contexts: &[&Context], slots: &[Vec<Option<Action>>]) -> Result<(Vec<Layout>, Vec<Vec<u32>>)> {
    let vocab = cfg.vocab();
    let mut rows = Vec::with_capacity(contexts.len());
    let mut layouts = Vec::with_capacity(contexts.len());
    for (c, s) in contexts.iter().zip(slots) {
        let w = &c.tokens;
        if w.len() > cfg.max_text + cfg.history {
            candle_core::bail!(
                "context of {} tokens is longer than max_text {} + history {}",
                w.len(),
                cfg.max_text,
                cfg.history
            );
        }
        let l = layout(cfg, w);
        rows.push(l.tokens(&vocab, w, s));
        layouts.push(l);
    }
    Ok((layouts, rows))
}

/// The position id of sequence index `i` of a sample laid out as `l`: the index itself, or
/// with `slot_anchored_positions` the token part counted back from [ASSIST], which then always
/// has id P + 1 + max_text + history (with `words_from_bos`, [BOS] and the words keep their
/// indices and only the history block onwards is counted back).
fn position_of(cfg: &Config, l: &Layout, i: usize) -> u32 {
    if !cfg.slot_anchored_positions {
        return i as u32;
    }
    // [BOS] at P, the n words, then the history block (context_words pads it to `history`).
    let history_starts = l.image_tokens + 1 + l.text_tokens - cfg.history;
    if i < l.image_tokens || (cfg.words_from_bos && i < history_starts) {
        return i as u32;
    }
    (i + cfg.max_text + cfg.history - l.text_tokens) as u32
}

/// Position ids (b, P + width) of the padded rows; batch padding gets 0 (masked as a key,
/// never read as a query).
fn position_ids(cfg: &Config, layouts: &[Layout], rows: &[Vec<u32>], width: usize, device: &Device) -> Result<Tensor> {
    let total = cfg.image_tokens() + width;
    let ids: Vec<u32> = layouts
        .iter()
        .zip(rows)
        .flat_map(|(l, r)| {
            let valid = l.image_tokens + r.len();
            (0..total).map(move |i| if i < valid { position_of(cfg, l, i) } else { 0 })
        })
        .collect();
    Tensor::from_vec(ids, (layouts.len(), total), device)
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

/// The additive bias (b, 1, T, T) of who may attend to whom beyond the key mask, or None
/// where everyone may: the reader's layout ([`attends`]), or, with `context_attends_slots =
/// false`, context queries kept off the slot keys. `rows` are the token rows (with or without
/// their slots); padding rows see all (never read).
fn structure(
    cfg: &Config,
    layouts: &[Layout],
    rows: &[Vec<u32>],
    total: usize,
    device: &Device,
) -> Result<Option<Tensor>> {
    let slots_present = layouts.iter().zip(rows).any(|(l, r)| l.image_tokens + r.len() > l.first_slot());
    if !cfg.actions_after_assist && (cfg.context_attends_slots || !slots_present) {
        return Ok(None);
    }
    let mut bias = vec![0f32; layouts.len() * total * total];
    for (i, (l, r)) in layouts.iter().zip(rows).enumerate() {
        let valid = l.image_tokens + r.len();
        for q in 0..valid.min(l.first_slot()) {
            let row = &mut bias[(i * total + q) * total..][..valid];
            for (k, b) in row.iter_mut().enumerate() {
                let seen = if cfg.actions_after_assist { attends(l, q, k) } else { k < l.first_slot() };
                if !seen {
                    *b = -1e9;
                }
            }
        }
    }
    Ok(Some(Tensor::from_vec(bias, (layouts.len(), 1, total, total), device)?))
}

/// The marks (b, width) of the padded token rows, if the model reads any; padding gets 0.
/// `clauses` holds each row's word clauses.
pub(super) fn mark_tensors(
    cfg: &Config,
    layouts: &[Layout],
    rows: &[Vec<u32>],
    clauses: &[&[u32]],
    width: usize,
    device: &Device,
) -> Result<Option<Marks>> {
    if !cfg.run_marks && !cfg.clause_marks {
        return Ok(None);
    }
    let vocab = cfg.vocab();
    let n = rows.len() * width;
    let (mut place, mut leg, mut clause) = (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
    for ((l, r), c) in layouts.iter().zip(rows).zip(clauses) {
        let (p, g, w) = l.marks(&vocab, r, c);
        let pad = || std::iter::repeat_n(0, width - r.len());
        place.extend(p.into_iter().chain(pad()));
        leg.extend(g.into_iter().chain(pad()));
        clause.extend(w.into_iter().chain(pad()));
    }
    let shape = (rows.len(), width);
    Ok(Some(Marks {
        place: Tensor::from_vec(place, shape, device)?,
        leg: Tensor::from_vec(leg, shape, device)?,
        clause: Tensor::from_vec(clause, shape, device)?,
    }))
}

/// The token part for a batch: each sample's words, decision step and current slot state.
pub fn tokens(
    cfg: &Config,
    contexts: &[&Context],
    steps: &[usize],
    slots: &[Vec<Option<Action>>],
    device: &Device,
) -> Result<Tokens> {
    let p = cfg.image_tokens();
    let (layouts, rows) = layouts(cfg, contexts, slots)?;
    let (ids, mask, width) = pad_rows(&rows, p);
    let total = p + width;
    let queries: Vec<u32> = layouts
        .iter()
        .enumerate()
        .flat_map(|(i, l)| (0..cfg.k).map(move |h| (i * total + l.query(h)) as u32))
        .collect();
    let b = contexts.len();
    let (steps, assist) = steps_and_assist(cfg, &layouts, steps, width, device)?;
    let clauses: Vec<&[u32]> = contexts.iter().map(|c| c.clauses.as_slice()).collect();
    Ok(Tokens {
        ids: Tensor::from_vec(ids, (b, width), device)?,
        key_mask: Tensor::from_vec(mask, (b, total), device)?,
        queries: Tensor::from_vec(queries, b * cfg.k, device)?,
        steps,
        assist,
        structure: structure(cfg, &layouts, &rows, total, device)?,
        positions: position_ids(cfg, &layouts, &rows, width, device)?,
        marks: mark_tensors(cfg, &layouts, &rows, &clauses, width, device)?,
    })
}

/// The context part for the prefix cache: [BOS] words [ASSIST] per sample, padded.
pub fn context_tokens(cfg: &Config, contexts: &[&Context], steps: &[usize], device: &Device) -> Result<ContextTokens> {
    let p = cfg.image_tokens();
    let none = vec![Vec::new(); contexts.len()];
    let (layouts, rows) = layouts(cfg, contexts, &none)?;
    let (ids, mask, width) = pad_rows(&rows, p);
    let total = p + width;
    let b = contexts.len();
    let clauses: Vec<&[u32]> = contexts.iter().map(|c| c.clauses.as_slice()).collect();
    let (steps, assist) = steps_and_assist(cfg, &layouts, steps, width, device)?;
    // Slot 0 is read at [ASSIST], or at the last executed action in the reader's layout.
    let assist_index: Vec<u32> = layouts.iter().enumerate().map(|(i, l)| (i * total + l.query(0)) as u32).collect();
    let slot_positions: Vec<u32> =
        layouts.iter().flat_map(|l| (0..cfg.k).map(move |h| position_of(cfg, l, l.first_slot() + h))).collect();
    Ok(ContextTokens {
        ids: Tensor::from_vec(ids, (b, width), device)?,
        key_mask: Tensor::from_vec(mask, (b, total), device)?,
        steps,
        assist,
        assist_index: Tensor::from_vec(assist_index, b, device)?,
        structure: structure(cfg, &layouts, &rows, total, device)?,
        slot_positions: Tensor::from_vec(slot_positions, (b, cfg.k), device)?,
        positions: position_ids(cfg, &layouts, &rows, width, device)?,
        marks: mark_tensors(cfg, &layouts, &rows, &clauses, width, device)?,
    })
}

/// The slots' current tokens (b, K): an action's token, or [MASK].
pub fn slot_ids(cfg: &Config, slots: &[Vec<Option<Action>>], device: &Device) -> Result<Tensor> {
    let vocab = &cfg.vocab();
    let ids: Vec<u32> =
        slots.iter().flat_map(|s| (0..cfg.k).map(move |h| vocab.slot(s.get(h).copied().flatten()))).collect();
    Tensor::from_vec(ids, (slots.len(), cfg.k), device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_context_is_the_words_then_the_latest_actions() {
        let cfg = Config { history: 2, max_text: 3, ..Config::default_for_vocab(20) };
        let v = cfg.vocab();
        assert_eq!(context_words(&cfg, &[4, 5], &[], &[]).unwrap().tokens, vec![4, 5, PAD, PAD]);
        assert_eq!(
            context_words(&cfg, &[4, 5], &[], &[Action::Up]).unwrap().tokens,
            vec![4, 5, PAD, v.action(Action::Up)]
        );
        let acted = [Action::TurnLeft, Action::Forward9, Action::Up];
        assert_eq!(
            context_words(&cfg, &[4, 5], &[], &acted).unwrap().tokens,
            vec![4, 5, v.action(Action::Forward9), v.action(Action::Up)]
        );
        let none = Config { history: 0, ..cfg.clone() };
        assert_eq!(context_words(&none, &[4, 5], &[], &acted).unwrap().tokens, vec![4, 5]);
        assert_eq!(context_words(&none, &[4, 5], &[1], &acted).unwrap_err(), "1 clause marks for 2 words");
        let marked = Config { actions_after_assist: true, clause_marks: true, step_buckets: 0, ..cfg.clone() };
        assert!(context_words(&marked, &[4, 5], &[], &acted).unwrap_err().contains("clause marks"));
        assert_eq!(context_words(&marked, &[4, 5], &[1, 2], &acted).unwrap().clauses, vec![1, 2]);
        let err = context_words(&cfg, &[4, 5, 6, 7], &[], &acted).unwrap_err();
        assert_eq!(err, "instruction of 4 tokens is longer than max_text 3");
        // The longest instruction plus a full history fits the positions.
        let full = context_words(&cfg, &[4, 5, 6], &[], &acted).unwrap();
        let (_, rows) = layouts(&cfg, &[&full], &[vec![None; cfg.k]]).unwrap();
        assert!(cfg.image_tokens() + rows[0].len() <= cfg.max_len());
    }

    #[test]
    fn anchored_positions_keep_assist_slots_and_history_in_place() {
        let cfg =
            Config { history: 2, max_text: 6, k: 2, slot_anchored_positions: true, ..Config::default_for_vocab(20) };
        let p = cfg.image_tokens();
        let short = context_words(&cfg, &[4, 5], &[], &[Action::Up]).unwrap();
        let long = context_words(&cfg, &[4, 5, 6, 7, 8], &[], &[Action::Up]).unwrap();
        let t = tokens(&cfg, &[&short, &long], &[1, 1], &[vec![None; 2], vec![None; 2]], &Device::Cpu).unwrap();
        let ids = t.positions.to_vec2::<u32>().unwrap();
        let assist = (p + 1 + cfg.max_text + cfg.history) as u32;
        for (row, n) in ids.iter().zip([2usize, 5]) {
            assert_eq!(&row[..p], &(0..p as u32).collect::<Vec<_>>()[..], "image tokens in order");
            let a = p + 1 + n + cfg.history; // [ASSIST]'s index in this row
            assert_eq!(row[a], assist);
            assert_eq!((row[a - 1], row[a + 1], row[a + 2]), (assist - 1, assist + 1, assist + 2), "history, slots");
            assert_eq!(row[p], assist - (1 + n + cfg.history) as u32, "[BOS]");
        }
        assert_eq!(ids[0][p + 1 + 2 + 2 + 1 + 2..], [0, 0, 0], "the short row's padding");
        assert!(ids.iter().flatten().all(|&i| (i as usize) < cfg.max_len()));
        let c = context_tokens(&cfg, &[&short, &long], &[1, 1], &Device::Cpu).unwrap();
        assert_eq!(c.slot_positions.to_vec2::<u32>().unwrap(), vec![vec![assist + 1, assist + 2]; 2]);
    }

    #[test]
    fn words_from_bos_keep_the_instruction_start_in_place_and_the_read_out_anchored() {
        let cfg = Config {
            history: 2,
            max_text: 6,
            k: 2,
            slot_anchored_positions: true,
            words_from_bos: true,
            ..Config::default_for_vocab(20)
        };
        let p = cfg.image_tokens();
        let assist = (p + 1 + cfg.max_text + cfg.history) as u32;
        for n in [2usize, 5, 6] {
            let words: Vec<u32> = (4..4 + n as u32).collect();
            let context = context_words(&cfg, &words, &[], &[Action::Up]).unwrap();
            let t = tokens(&cfg, &[&context], &[1], &[vec![None; 2]], &Device::Cpu).unwrap();
            let row = &t.positions.to_vec2::<u32>().unwrap()[0];
            let words_end = p + 1 + n;
            assert_eq!(&row[..words_end], &(0..words_end as u32).collect::<Vec<_>>()[..], "[BOS], words in order");
            let rest: Vec<u32> = (assist - cfg.history as u32..=assist + 2).collect();
            assert_eq!(&row[words_end..], &rest[..], "history, [ASSIST], slots anchored");
            assert!(row.iter().all(|&i| (i as usize) < cfg.max_len()));
        }
        // The layout changes no weight, so a checkpoint of the other layout fits it.
        assert!(cfg.can_start_from(&Config { words_from_bos: false, ..cfg.clone() }));
        assert!(!cfg.can_start_from(&Config { history: 3, ..cfg.clone() }));
        // The ablations start from the full model's weights, and not the other way round.
        let ablation = Config { k: 1, memory: false, ..cfg.clone() };
        assert!(ablation.can_start_from(&cfg));
        assert!(!cfg.can_start_from(&ablation));
        assert!(cfg.can_start_from(&Config { k: 1, ..cfg.clone() }));
    }
}
