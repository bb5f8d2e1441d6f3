//! One decision's inputs as plain rows, and batches of them as tensors.
//!
//! The training cache stores exactly these rows and the planner builds them from a request,
//! so what the network sees in training and in flight is produced by the same code.

use super::model::{Config, ContextTokens, Inputs, Marks, Tokens, downsample_rgb, pixel_tensor};
use super::tokens::{Layout, attends, pad_rows};
use crate::memory::{RouterOutput, SlotTensor};
use crate::text::reader::Instruction;
use candle_core::{Device, Result, Tensor};
use dreamfly_proto::Action;
use std::sync::Arc;

/// Borrowed rows of one decision.
#[derive(Debug, Clone, Copy)]
pub struct Rows<'a> {
    /// side × side × 3 RGB8.
    pub pixels: &'a [u8],
    /// P × (router_dim + 1): cell feature then relevance.
    pub cells: &'a [f32],
    /// slots × slot_width, and μ.
    pub slots: &'a [f32],
    /// μ per slot: 1 for a valid one.
    pub valid: &'a [f32],
}

/// Owned rows, as the planner builds them.
#[derive(Debug, Clone, PartialEq)]
pub struct OwnedRows {
    /// The frame downsampled to the policy's `image_size`, RGB8.
    pub pixels: Vec<u8>,
    /// P × (router_dim + 1): cell feature then relevance.
    pub cells: Vec<f32>,
    /// slots × slot_width, the memory's rows.
    pub slots: Vec<f32>,
    /// μ per slot: 1 for a valid one.
    pub valid: Vec<f32>,
}

impl OwnedRows {
    /// One decision's rows from its observation, the router's output and M_<t; the error says
    /// which size does not match the policy's config.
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

    /// The same rows, borrowed.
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

/// A batch of rows as the network's tensors.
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
/// [`context_words`], each word's clause (`text::clauses`; empty when not given) and, on the
/// text encoder's path, each piece's features.
#[derive(Debug, Clone, PartialEq)]
pub struct Context {
    /// The instruction's word ids, then the χ tokens of the executed actions.
    pub tokens: Vec<u32>,
    /// One clause per word (none for the actions).
    pub clauses: Vec<u32>,
    /// The text encoder's features, one row per word (shared by an episode's decisions).
    pub text: Option<Arc<[f32]>>,
}

impl Context {
    /// The same context with the text encoder's features of its words.
    pub fn with_text(self, text: Option<Arc<[f32]>>) -> Self {
        Context { text, ..self }
    }
}

/// The context of `instruction` (as a `TextReader` read it) after `executed`.
pub fn context_of(
    cfg: &Config,
    instruction: &Instruction,
    executed: &[Action],
) -> std::result::Result<Context, String> {
    let c = context_words(cfg, &instruction.ids, &instruction.clauses, executed)?;
    if instruction.features.is_some() == cfg.text.is_vocabulary() {
        return Err(match cfg.text.is_vocabulary() {
            true => "this policy reads word ids, and the instruction was read by the text encoder".into(),
            false => "this policy reads the text encoder, and the instruction was read as word ids".into(),
        });
    }
    Ok(c.with_text(instruction.features.clone()))
}

/// The text the policy reads at step t: the instruction's words, then the latest
/// `cfg.history` actions executed before t as their χ tokens (oldest first; [`tokens`] puts
/// them after [ASSIST]). `clauses` holds one clause per word (`text::clauses`).
pub fn context_words(
    cfg: &Config,
    words: &[u32],
    clauses: &[u32],
    executed: &[Action],
) -> std::result::Result<Context, String> {
    if words.len() > cfg.max_text {
        return Err(format!("instruction of {} tokens is longer than max_text {}", words.len(), cfg.max_text));
    }
    if clauses.len() != words.len() {
        return Err(format!("{} clause marks for {} words", clauses.len(), words.len()));
    }
    let vocab = cfg.vocab();
    let recent = &executed[executed.len().saturating_sub(cfg.history)..];
    let tokens = words.iter().copied().chain(recent.iter().map(|&a| vocab.action(a))).collect();
    Ok(Context { tokens, clauses: clauses.to_vec(), text: None })
}

/// How many tokens at the end of a context from [`context_words`] are executed actions that
/// go after [ASSIST]: its trailing χ tokens (no word is one).
fn executed_tail(cfg: &Config, context: &[u32]) -> usize {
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

/// Position ids (b, P + width) of the padded rows: each position's own index; batch padding
/// gets 0 (masked as a key, never read as a query).
fn position_ids(cfg: &Config, layouts: &[Layout], rows: &[Vec<u32>], width: usize, device: &Device) -> Result<Tensor> {
    let total = cfg.image_tokens() + width;
    let ids: Vec<u32> = layouts
        .iter()
        .zip(rows)
        .flat_map(|(l, r)| {
            let valid = l.image_tokens + r.len();
            (0..total).map(move |i| if i < valid { i as u32 } else { 0 })
        })
        .collect();
    Tensor::from_vec(ids, (layouts.len(), total), device)
}

/// The additive bias (b, 1, T, T) of who may attend to whom beyond the key mask, as the
/// reader's layout says ([`attends`]). `rows` are the token rows (with or without their
/// slots); padding rows see all (never read).
fn structure(layouts: &[Layout], rows: &[Vec<u32>], total: usize, device: &Device) -> Result<Tensor> {
    let mut bias = vec![0f32; layouts.len() * total * total];
    for (i, (l, r)) in layouts.iter().zip(rows).enumerate() {
        let valid = l.image_tokens + r.len();
        for q in 0..valid.min(l.first_slot()) {
            let row = &mut bias[(i * total + q) * total..][..valid];
            for (k, b) in row.iter_mut().enumerate() {
                if !attends(l, q, k) {
                    *b = -1e9;
                }
            }
        }
    }
    Tensor::from_vec(bias, (layouts.len(), 1, total, total), device)
}

/// The marks (b, width) of the padded token rows; padding gets 0. `clauses` holds each row's
/// word clauses.
pub fn mark_tensors(
    cfg: &Config,
    layouts: &[Layout],
    rows: &[Vec<u32>],
    clauses: &[&[u32]],
    width: usize,
    device: &Device,
) -> Result<Marks> {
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
    Ok(Marks {
        place: Tensor::from_vec(place, shape, device)?,
        leg: Tensor::from_vec(leg, shape, device)?,
        clause: Tensor::from_vec(clause, shape, device)?,
    })
}

/// The text encoder's features of padded token rows (b, width, text width): each row's
/// pieces at their places after [BOS] (token-part index 1 onwards), 0 elsewhere. `None` on
/// the vocabulary path; an error where a context's features do not fit its words.
pub fn text_tensor(
    cfg: &Config,
    layouts: &[Layout],
    texts: &[Option<&[f32]>],
    width: usize,
    device: &Device,
) -> Result<Option<Tensor>> {
    let w = cfg.text.width();
    if w == 0 {
        if texts.iter().any(Option::is_some) {
            candle_core::bail!("this policy reads word ids; text encoder features were given");
        }
        return Ok(None);
    }
    let mut out = vec![0f32; layouts.len() * width * w];
    for (i, (l, t)) in layouts.iter().zip(texts).enumerate() {
        let Some(t) = t else { candle_core::bail!("this policy reads the text encoder's features; row {i} has none") };
        if t.len() != l.text_tokens * w {
            candle_core::bail!("row {i}: {} features for {} pieces of width {w}", t.len(), l.text_tokens);
        }
        let at = (i * width + 1) * w;
        out[at..at + t.len()].copy_from_slice(t);
    }
    Ok(Some(Tensor::from_vec(out, (layouts.len(), width, w), device)?))
}

/// The token part for a batch: each sample's context and current slot state.
pub fn tokens(cfg: &Config, contexts: &[&Context], slots: &[Vec<Option<Action>>], device: &Device) -> Result<Tokens> {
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
    let clauses: Vec<&[u32]> = contexts.iter().map(|c| c.clauses.as_slice()).collect();
    Ok(Tokens {
        ids: Tensor::from_vec(ids, (b, width), device)?,
        key_mask: Tensor::from_vec(mask, (b, total), device)?,
        queries: Tensor::from_vec(queries, b * cfg.k, device)?,
        structure: structure(&layouts, &rows, total, device)?,
        positions: position_ids(cfg, &layouts, &rows, width, device)?,
        marks: mark_tensors(cfg, &layouts, &rows, &clauses, width, device)?,
        text: text_tensor(cfg, &layouts, &texts(contexts), width, device)?,
    })
}

/// The context part for the prefix cache: [BOS] words [ASSIST] executed actions per sample,
/// padded.
pub fn context_tokens(cfg: &Config, contexts: &[&Context], device: &Device) -> Result<ContextTokens> {
    let p = cfg.image_tokens();
    let none = vec![Vec::new(); contexts.len()];
    let (layouts, rows) = layouts(cfg, contexts, &none)?;
    let (ids, mask, width) = pad_rows(&rows, p);
    let total = p + width;
    let b = contexts.len();
    let clauses: Vec<&[u32]> = contexts.iter().map(|c| c.clauses.as_slice()).collect();
    // Slot 0 is read at the last executed action ([ASSIST] before the first).
    let assist_index: Vec<u32> = layouts.iter().enumerate().map(|(i, l)| (i * total + l.query(0)) as u32).collect();
    let slot_positions: Vec<u32> =
        layouts.iter().flat_map(|l| (0..cfg.k).map(move |h| (l.first_slot() + h) as u32)).collect();
    Ok(ContextTokens {
        ids: Tensor::from_vec(ids, (b, width), device)?,
        key_mask: Tensor::from_vec(mask, (b, total), device)?,
        assist_index: Tensor::from_vec(assist_index, b, device)?,
        structure: structure(&layouts, &rows, total, device)?,
        slot_positions: Tensor::from_vec(slot_positions, (b, cfg.k), device)?,
        positions: position_ids(cfg, &layouts, &rows, width, device)?,
        marks: mark_tensors(cfg, &layouts, &rows, &clauses, width, device)?,
        text: text_tensor(cfg, &layouts, &texts(contexts), width, device)?,
    })
}

fn texts<'a>(contexts: &[&'a Context]) -> Vec<Option<&'a [f32]>> {
    contexts.iter().map(|c| c.text.as_deref()).collect()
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
        assert_eq!(context_words(&cfg, &[4, 5], &[1, 1], &[]).unwrap().tokens, vec![4, 5]);
        assert_eq!(
            context_words(&cfg, &[4, 5], &[1, 1], &[Action::Up]).unwrap().tokens,
            vec![4, 5, v.action(Action::Up)]
        );
        let acted = [Action::TurnLeft, Action::Forward9, Action::Up];
        let c = context_words(&cfg, &[4, 5], &[1, 2], &acted).unwrap();
        assert_eq!(c.tokens, vec![4, 5, v.action(Action::Forward9), v.action(Action::Up)]);
        assert_eq!(c.clauses, vec![1, 2]);
        assert_eq!(layout(&cfg, &c.tokens).executed, 2, "the actions go after [ASSIST]");
        assert_eq!(context_words(&cfg, &[4, 5], &[1], &acted).unwrap_err(), "1 clause marks for 2 words");
        let err = context_words(&cfg, &[4, 5, 6, 7], &[1, 1, 1, 1], &acted).unwrap_err();
        assert_eq!(err, "instruction of 4 tokens is longer than max_text 3");
        // The longest instruction plus a full history fits the positions.
        let full = context_words(&cfg, &[4, 5, 6], &[1, 1, 1], &acted).unwrap();
        let (_, rows) = layouts(&cfg, &[&full], &[vec![None; cfg.k]]).unwrap();
        assert!(cfg.image_tokens() + rows[0].len() <= cfg.max_len());
    }

    #[test]
    fn positions_are_in_order_and_padding_is_zero() {
        let cfg = Config { history: 2, max_text: 6, k: 2, ..Config::default_for_vocab(20) };
        let p = cfg.image_tokens();
        let short = context_words(&cfg, &[4, 5], &[1, 1], &[Action::Up]).unwrap();
        let long = context_words(&cfg, &[4, 5, 6, 7, 8], &[1, 1, 1, 2, 2], &[Action::Up]).unwrap();
        let t = tokens(&cfg, &[&short, &long], &[vec![None; 2], vec![None; 2]], &Device::Cpu).unwrap();
        let ids = t.positions.to_vec2::<u32>().unwrap();
        // [BOS] 2 words [ASSIST] 1 action 2 slots = 7 tokens; the long row has 10.
        assert_eq!(ids[0][..p + 7], (0..(p + 7) as u32).collect::<Vec<_>>()[..]);
        assert_eq!(ids[0][p + 7..], [0, 0, 0], "the short row's padding");
        assert!(ids.iter().flatten().all(|&i| (i as usize) < cfg.max_len()));
        let c = context_tokens(&cfg, &[&short, &long], &Device::Cpu).unwrap();
        let first = |n: usize| (p + n + 3) as u32; // [BOS], n words, [ASSIST], one action
        assert_eq!(
            c.slot_positions.to_vec2::<u32>().unwrap(),
            vec![vec![first(2), first(2) + 1], vec![first(5), first(5) + 1]]
        );
    }

    #[test]
    fn the_ablations_start_from_the_full_model_and_not_the_other_way_round() {
        use crate::policy::model::MemoryReading;
        let cfg = Config::default_for_vocab(20);
        assert!(!cfg.can_start_from(&Config { history: 3, ..cfg.clone() }));
        let ablation = Config { k: 1, memory: MemoryReading::None, ..cfg.clone() };
        assert!(ablation.can_start_from(&cfg));
        assert!(!cfg.can_start_from(&ablation));
        assert!(cfg.can_start_from(&Config { k: 1, ..cfg.clone() }));
    }
}
