//! The policy's vocabulary V and sequence layout.
//!
//! V = the shared word vocabulary ∪ one dedicated token per action χ(A) ∪ the specials
//! ([MASK], [BOS], [ASSIST]). Word ids keep their values, so the router's and the policy's
//! tokenizers are the same file. A sequence is laid out as
//!
//! ```text
//!   img_0 … img_{P−1}  [BOS] w_0 … w_{n−1}  [ASSIST]  a_0 … a_{K−1}  [PAD]…
//! ```
//!
//! with every valid position before the batch padding, so positions never depend on what
//! else is in a batch. Dream's shifted convention: the logits at position i − 1 predict the
//! token at i, so action slot h is read at q_h = pos(a_h) − 1 ([ASSIST] for h = 0).

use crate::text::{PAD, Vocab};
use dreamfly_proto::Action;

#[derive(Debug, Clone, PartialEq)]
pub struct PolicyVocab {
    words: usize,
}

impl PolicyVocab {
    pub fn new(words: &Vocab) -> Self {
        PolicyVocab { words: words.len() }
    }

    pub fn from_word_count(words: usize) -> Self {
        PolicyVocab { words }
    }

    pub fn word_count(&self) -> usize {
        self.words
    }

    /// χ(a): the action's dedicated token; χ(A) is contiguous and in action-id order.
    pub fn action(&self, a: Action) -> u32 {
        (self.words + a.id() as usize) as u32
    }

    pub fn action_range(&self) -> std::ops::Range<usize> {
        self.words..self.words + Action::COUNT
    }

    /// χ⁻¹, for sampled ids inside χ(A).
    pub fn decode_action(&self, token: u32) -> Option<Action> {
        (token as usize)
            .checked_sub(self.words)
            .filter(|&i| i < Action::COUNT)
            .and_then(|i| Action::from_id(i as i64).ok())
    }

    /// An action slot's token: the action's, or [MASK] while unresolved.
    pub fn slot(&self, a: Option<Action>) -> u32 {
        a.map_or(self.mask(), |a| self.action(a))
    }

    pub fn mask(&self) -> u32 {
        (self.words + Action::COUNT) as u32
    }

    pub fn bos(&self) -> u32 {
        self.mask() + 1
    }

    pub fn assist(&self) -> u32 {
        self.mask() + 2
    }

    pub fn len(&self) -> usize {
        self.words + Action::COUNT + 3
    }

    pub fn is_empty(&self) -> bool {
        false
    }
}

/// Where things sit in one sample's sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    pub image_tokens: usize,
    pub text_tokens: usize,
    pub k: usize,
}

impl Layout {
    /// Index of [ASSIST]; action slot h sits at `assist() + 1 + h`.
    pub fn assist(&self) -> usize {
        self.image_tokens + 1 + self.text_tokens
    }

    /// Valid length (everything but batch padding).
    pub fn len(&self) -> usize {
        self.assist() + 1 + self.k
    }

    pub fn is_empty(&self) -> bool {
        false
    }

    /// q_h: the shifted position whose logits predict action slot h.
    pub fn query(&self, h: usize) -> usize {
        self.assist() + h
    }

    /// The token part of the sequence (after the image tokens): [BOS] words [ASSIST] slots.
    pub fn tokens(&self, vocab: &PolicyVocab, words: &[u32], slots: &[Option<Action>]) -> Vec<u32> {
        debug_assert_eq!(words.len(), self.text_tokens);
        let mut t = Vec::with_capacity(self.len() - self.image_tokens);
        t.push(vocab.bos());
        t.extend_from_slice(words);
        t.push(vocab.assist());
        t.extend(slots.iter().map(|&s| vocab.slot(s)));
        t
    }
}

/// Pads token rows to one length with [PAD]; returns (ids, key mask) row-major.
pub fn pad_rows(rows: &[Vec<u32>], image_tokens: usize) -> (Vec<u32>, Vec<f32>, usize) {
    let width = rows.iter().map(Vec::len).max().unwrap_or(0);
    let mut ids = Vec::with_capacity(rows.len() * width);
    let mut mask = Vec::with_capacity(rows.len() * (image_tokens + width));
    for r in rows {
        ids.extend_from_slice(r);
        ids.extend(std::iter::repeat_n(PAD, width - r.len()));
        mask.extend(std::iter::repeat_n(1.0, image_tokens + r.len()));
        mask.extend(std::iter::repeat_n(0.0, width - r.len()));
    }
    (ids, mask, width)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_puts_queries_one_before_their_slots() {
        let v = PolicyVocab::from_word_count(10);
        let l = Layout { image_tokens: 4, text_tokens: 3, k: 2 };
        let toks = l.tokens(&v, &[5, 6, 7], &[None, Some(Action::Forward9)]);
        assert_eq!(toks, vec![v.bos(), 5, 6, 7, v.assist(), v.mask(), v.action(Action::Forward9)]);
        assert_eq!(l.len(), 4 + toks.len());
        // Position 8 (= 4 image + BOS + 3 words) is [ASSIST] and predicts slot 0 at 9.
        assert_eq!(l.query(0), 8);
        assert_eq!(l.query(1), 9);
        assert_eq!(v.decode_action(v.action(Action::TurnLeft)), Some(Action::TurnLeft));
        assert_eq!(v.decode_action(v.mask()), None);
        assert_eq!(v.decode_action(3), None);
        assert_eq!(v.len(), 23);
    }
}
