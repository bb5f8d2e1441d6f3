//! The Seq2Seq network, candle-transformers style.
//!
//! A GRU reads the instruction's words (encoder states E, (b, n, h)). A second GRU reads the
//! episode's executed actions, oldest first: the classic Seq2Seq carries its decoder state
//! from step to step, but the plan service keeps no per-UAV state, so the recurrence is re-run
//! over the memory's action record (the latest `history` actions) at every decision. The
//! current frame enters as the router's cells pooled four ways (mean feature, relevance-weighted
//! feature, mean and max relevance). The fused state q = tanh(W[h_act; f]) attends over E,
//! and a linear layer on [q; context] gives the logits over the 10 actions. One action per
//! decision (K = 1); no memory slots, no diffusion, no LiteStop.

use candle_core::{D, Result, Tensor};
use candle_nn::rnn::{GRU, GRUConfig, RNN, gru};
use candle_nn::{Embedding, Linear, Module, VarBuilder, embedding, linear};
use dreamfly_proto::Action;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Seq2SeqConfig {
    /// Words in the shared (router's) vocabulary.
    pub word_vocab: usize,
    pub max_text: usize,
    pub embed: usize,
    pub hidden: usize,
    /// Executed actions the action GRU reads (at most the memory's record).
    pub history: usize,
    pub router_dim: usize,
}

/// Action-token ids for the action GRU: nothing yet, episode start, then one per action.
const NONE: u32 = 0;
const START: u32 = 1;

impl Seq2SeqConfig {
    pub fn default_for_vocab(word_vocab: usize) -> Self {
        Seq2SeqConfig { word_vocab, max_text: 384, embed: 64, hidden: 128, history: 48, router_dim: 64 }
    }

    pub fn tiny(word_vocab: usize) -> Self {
        Seq2SeqConfig { embed: 8, hidden: 16, history: 4, ..Self::default_for_vocab(word_vocab) }
    }

    /// Pooled frame features: mean cell feature, relevance-weighted feature, mean and max relevance.
    pub fn frame_width(&self) -> usize {
        2 * self.router_dim + 2
    }

    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.embed == 0 || self.hidden == 0 || self.max_text == 0 || self.router_dim == 0 {
            return Err("embed, hidden, max_text and router_dim must be positive".into());
        }
        if self.history > dreamfly_cloud::memory::EXECUTED_KEPT {
            return Err(format!(
                "history {} is longer than the {} actions a memory keeps",
                self.history,
                dreamfly_cloud::memory::EXECUTED_KEPT
            ));
        }
        if self.word_vocab < 2 {
            return Err("word_vocab must hold at least [PAD] and [UNK]".into());
        }
        Ok(())
    }

    /// The action GRU's input ids for a decision after `executed` (history + 1 ids,
    /// right-aligned): [START] then the actions while the whole episode fits, else the latest
    /// `history` actions after a [NONE].
    pub fn action_ids(&self, executed: &[Action]) -> Vec<u32> {
        let recent = &executed[executed.len().saturating_sub(self.history)..];
        let first = if recent.len() == executed.len() { START } else { NONE };
        let mut ids = vec![NONE; self.history - recent.len()];
        ids.push(first);
        ids.extend(recent.iter().map(|a| 2 + a.id() as u32));
        ids
    }

    /// The frame features from a P × (router_dim + 1) block of cell feature + relevance rows.
    pub fn frame_features(&self, cells: &[f32]) -> std::result::Result<Vec<f32>, String> {
        let w = self.router_dim + 1;
        if cells.is_empty() || !cells.len().is_multiple_of(w) {
            return Err(format!("{} cell numbers are not rows of {w}", cells.len()));
        }
        let n = (cells.len() / w) as f32;
        let mut out = vec![0f32; self.frame_width()];
        let (mut rel_sum, mut rel_max) = (0f32, f32::MIN);
        for row in cells.chunks(w) {
            let r = row[self.router_dim];
            rel_sum += r;
            rel_max = rel_max.max(r);
            for (d, &x) in row[..self.router_dim].iter().enumerate() {
                out[d] += x / n;
                out[self.router_dim + d] += r * x;
            }
        }
        out[self.router_dim..2 * self.router_dim].iter_mut().for_each(|x| *x /= rel_sum.max(1e-6));
        out[2 * self.router_dim] = rel_sum / n;
        out[2 * self.router_dim + 1] = rel_max;
        Ok(out)
    }
}

/// One batch: word ids (b, n) with their mask (b, n), action ids (b, history + 1) and frame
/// features (b, frame_width).
pub struct Seq2SeqInputs {
    pub words: Tensor,
    pub word_mask: Tensor,
    pub actions: Tensor,
    pub frame: Tensor,
}

pub struct Seq2Seq {
    words: Embedding,
    encoder: GRU,
    actions: Embedding,
    decoder: GRU,
    frame: Linear,
    fuse: Linear,
    attend: Linear,
    head: Linear,
    pub cfg: Seq2SeqConfig,
}

impl Seq2Seq {
    pub fn new(vb: VarBuilder, cfg: &Seq2SeqConfig) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::msg)?;
        let (e, h) = (cfg.embed, cfg.hidden);
        Ok(Seq2Seq {
            words: embedding(cfg.word_vocab, e, vb.pp("words"))?,
            encoder: gru(e, h, GRUConfig::default(), vb.pp("encoder"))?,
            actions: embedding(Action::COUNT + 2, e, vb.pp("actions"))?,
            decoder: gru(e, h, GRUConfig::default(), vb.pp("decoder"))?,
            frame: linear(cfg.frame_width(), h, vb.pp("frame"))?,
            fuse: linear(2 * h, h, vb.pp("fuse"))?,
            attend: linear(h, h, vb.pp("attend"))?,
            head: linear(2 * h, Action::COUNT, vb.pp("head"))?,
            cfg: cfg.clone(),
        })
    }

    /// Action logits (b, |A|).
    pub fn forward(&self, x: &Seq2SeqInputs) -> Result<Tensor> {
        // (candle's `states_to_tensor` concatenates into (b, n·h); stacked here instead.)
        let states = self.encoder.seq(&self.words.forward(&x.words)?)?;
        let enc = Tensor::stack(&states.iter().map(|s| s.h()).collect::<Vec<_>>(), 1)?; // (b, n, h)
        let dec = self.decoder.seq(&self.actions.forward(&x.actions)?)?;
        let last = dec.last().ok_or_else(|| candle_core::Error::msg("empty action sequence"))?.h().clone(); // (b, h)
        let f = self.frame.forward(&x.frame)?.tanh()?; // (b, h)
        let q = self.fuse.forward(&Tensor::cat(&[&last, &f], 1)?)?.tanh()?; // (b, h)
        let scores = enc.matmul(&self.attend.forward(&q)?.unsqueeze(2)?)?.squeeze(2)?; // (b, n)
        let scores = (scores + ((&x.word_mask - 1.0)? * 1e9)?)?;
        let w = candle_nn::ops::softmax(&scores, D::Minus1)?.unsqueeze(1)?; // (b, 1, n)
        let context = w.matmul(&enc)?.squeeze(1)?; // (b, h)
        self.head.forward(&Tensor::cat(&[&q, &context], 1)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn action_ids_start_then_actions_or_the_latest_after_none() {
        let cfg = Seq2SeqConfig { history: 3, ..Seq2SeqConfig::tiny(10) };
        assert_eq!(cfg.action_ids(&[]), vec![NONE, NONE, NONE, START]);
        assert_eq!(cfg.action_ids(&[Action::Up]), vec![NONE, NONE, START, 2 + 4]);
        let long = [Action::Stop, Action::Forward3, Action::TurnLeft, Action::TurnRight];
        assert_eq!(cfg.action_ids(&long), vec![NONE, 3, 4, 5]);
    }

    #[test]
    fn frame_features_pool_the_cells() {
        let cfg = Seq2SeqConfig { router_dim: 2, ..Seq2SeqConfig::tiny(10) };
        // Two cells: features (1, 0) with relevance 1, (0, 1) with relevance 0.
        let f = cfg.frame_features(&[1.0, 0.0, 1.0, 0.0, 1.0, 0.0]).unwrap();
        assert_eq!(f, vec![0.5, 0.5, 1.0, 0.0, 0.5, 1.0]);
        assert!(cfg.frame_features(&[1.0, 2.0]).is_err());
    }

    #[test]
    fn padding_words_do_not_change_the_logits() {
        let cfg = Seq2SeqConfig::tiny(12);
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let model = Seq2Seq::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), &cfg).unwrap();
        let frame = Tensor::ones((1, cfg.frame_width()), DType::F32, &dev).unwrap();
        let ids = cfg.action_ids(&[Action::Up]);
        let actions = Tensor::from_vec(ids.clone(), (1, ids.len()), &dev).unwrap();
        let run = |ids: &[u32], mask: &[f32]| {
            let x = Seq2SeqInputs {
                words: Tensor::from_slice(ids, (1, ids.len()), &dev).unwrap(),
                word_mask: Tensor::from_slice(mask, (1, mask.len()), &dev).unwrap(),
                actions: actions.clone(),
                frame: frame.clone(),
            };
            model.forward(&x).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
        };
        let short = run(&[4, 5, 6], &[1.0, 1.0, 1.0]);
        let padded = run(&[4, 5, 6, 0, 0], &[1.0, 1.0, 1.0, 0.0, 0.0]);
        assert_eq!(short.len(), Action::COUNT);
        for (a, b) in short.iter().zip(&padded) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
    }
}
