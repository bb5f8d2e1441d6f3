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
//!
//! The reader's layout (`Config::actions_after_assist`) puts the executed actions e_j between
//! [ASSIST] and the slots, in sequence order, and reads them causally:
//!
//! ```text
//!   img…  [BOS] w_0 … w_{n−1}  [ASSIST]  e_0 … e_{t−1}  a_0 … a_{K−1}
//! ```
//!
//! so slot 0 is read at e_{t−1}, where a whole-route language model reads a_t ([`attends`]).
//! With `Config::run_marks` each e_j also carries where it sits in the route ([`run_marks`]),
//! with `Config::clause_marks` each word its clause (`text::clauses`).

use crate::text::{PAD, Vocab};
use dreamfly_proto::Action;
use dreamfly_sim::legs::legs;

/// The last place in a leg and the last leg index [`run_marks`] tells apart.
pub const MAX_PLACE: usize = 15;
/// The last leg index [`run_marks`] tells apart; later legs share it.
pub const MAX_LEG: usize = 31;

/// The policy's vocabulary V: the word ids, then χ(A), then `[MASK]`, `[BOS]` and `[ASSIST]`.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyVocab {
    words: usize,
}

impl PolicyVocab {
    /// V over the word vocabulary `words`.
    pub fn new(words: &Vocab) -> Self {
        PolicyVocab { words: words.len() }
    }

    /// V over a word vocabulary of `words` ids (the model config keeps only the count).
    pub fn from_word_count(words: usize) -> Self {
        PolicyVocab { words }
    }

    /// Word ids, specials `[PAD]` and `[UNK]` included: the first action token's id.
    pub fn word_count(&self) -> usize {
        self.words
    }

    /// χ(a): the action's dedicated token; χ(A) is contiguous and in action-id order.
    pub fn action(&self, a: Action) -> u32 {
        (self.words + a.id() as usize) as u32
    }

    /// The ids of χ(A), in action-id order.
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

    /// `[MASK]`: an action slot not yet revealed.
    pub fn mask(&self) -> u32 {
        (self.words + Action::COUNT) as u32
    }

    /// `[BOS]`: the start of the text.
    pub fn bos(&self) -> u32 {
        self.mask() + 1
    }

    /// `[ASSIST]`: the end of the text; its logits predict slot 0 when no action was executed.
    pub fn assist(&self) -> u32 {
        self.mask() + 2
    }

    /// |V|: the LM head's width.
    pub fn len(&self) -> usize {
        self.words + Action::COUNT + 3
    }

    /// Never: V always holds the action tokens and specials.
    pub fn is_empty(&self) -> bool {
        false
    }
}

/// Where things sit in one sample's sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    /// P, the image tokens before `[BOS]`.
    pub image_tokens: usize,
    /// Words between `[BOS]` and `[ASSIST]`.
    pub text_tokens: usize,
    /// Executed actions between [ASSIST] and the slots (the reader's layout; 0 otherwise).
    pub executed: usize,
    /// Action slots K at the end.
    pub k: usize,
}

impl Layout {
    /// Index of [ASSIST].
    pub fn assist(&self) -> usize {
        self.image_tokens + 1 + self.text_tokens
    }

    /// Index of action slot 0; slot h sits at `first_slot() + h`.
    pub fn first_slot(&self) -> usize {
        self.assist() + 1 + self.executed
    }

    /// Valid length (everything but batch padding).
    pub fn len(&self) -> usize {
        self.first_slot() + self.k
    }

    /// Never: a layout has at least `[BOS]` and `[ASSIST]`.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// q_h: the shifted position whose logits predict action slot h.
    pub fn query(&self, h: usize) -> usize {
        self.first_slot() - 1 + h
    }

    /// The token part's marks (place, leg, clause), one each per token of `row` (from
    /// [`Layout::tokens`]): [`run_marks`] of the executed actions, the words' `clauses` (one per
    /// word, or none), 0 everywhere else.
    pub fn marks(&self, vocab: &PolicyVocab, row: &[u32], clauses: &[u32]) -> (Vec<u32>, Vec<u32>, Vec<u32>) {
        let (mut place, mut leg, mut clause) = (vec![0; row.len()], vec![0; row.len()], vec![0; row.len()]);
        for (i, &c) in clauses.iter().take(self.text_tokens).enumerate() {
            clause[1 + i] = c;
        }
        let first = self.assist() + 1 - self.image_tokens;
        let executed: Vec<Action> =
            row[first..first + self.executed].iter().filter_map(|&t| vocab.decode_action(t)).collect();
        debug_assert_eq!(executed.len(), self.executed, "the executed block holds only action tokens");
        for (i, (p, l)) in run_marks(&executed).into_iter().enumerate() {
            (place[first + i], leg[first + i]) = (p, l);
        }
        (place, leg, clause)
    }

    /// The token part of the sequence (after the image tokens): [BOS] words [ASSIST], the
    /// executed actions (the tail of `context`), the slots.
    pub fn tokens(&self, vocab: &PolicyVocab, context: &[u32], slots: &[Option<Action>]) -> Vec<u32> {
        debug_assert_eq!(context.len(), self.text_tokens + self.executed);
        let (words, executed) = context.split_at(self.text_tokens);
        let mut t = Vec::with_capacity(self.len() - self.image_tokens);
        t.push(vocab.bos());
        t.extend_from_slice(words);
        t.push(vocab.assist());
        t.extend_from_slice(executed);
        t.extend(slots.iter().map(|&s| vocab.slot(s)));
        t
    }
}

/// Each executed action's place in its leg and its leg's index, both from 1 and capped at
/// [`MAX_PLACE`] and [`MAX_LEG`] (legs as sim/src/legs.rs cuts a route: the forward moves are
/// one kind). Counted over the actions given, so a policy whose history window has dropped the
/// route's start counts from the window's, at training and in flight alike. Reading these off
/// the action tokens is counting, which a small transformer does badly (docs/results.md, "Where
/// a leg ends").
pub fn run_marks(executed: &[Action]) -> Vec<(u32, u32)> {
    let mut marks = vec![(0, 0); executed.len()];
    for (n, (range, _)) in legs(executed).into_iter().enumerate() {
        for (i, at) in range.enumerate() {
            marks[at] = ((i + 1).min(MAX_PLACE) as u32, (n + 1).min(MAX_LEG) as u32);
        }
    }
    marks
}

/// Whether query `q` attends to key `k` in the reader's layout (both valid positions of `l`).
/// [BOS], the words and [ASSIST] see each other and nothing else, so the instruction is read as
/// the text-only reader read it; the frame's tokens see the frame and the text; an executed
/// action sees the frame, the text and the actions up to itself; a slot sees everything.
pub fn attends(l: &Layout, q: usize, k: usize) -> bool {
    let text = l.image_tokens..=l.assist();
    if q >= l.first_slot() {
        true
    } else if text.contains(&q) {
        text.contains(&k)
    } else if q < l.image_tokens {
        k <= l.assist()
    } else {
        k <= q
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
        let l = Layout { image_tokens: 4, text_tokens: 3, executed: 0, k: 2 };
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

    #[test]
    fn run_marks_count_places_in_legs_and_legs_in_the_route() {
        use Action::*;
        let marks = run_marks(&[Forward9, Forward9, Forward3, TurnLeft, TurnLeft, TurnRight, Up, Forward6]);
        assert_eq!(marks, vec![(1, 1), (2, 1), (3, 1), (1, 2), (2, 2), (1, 3), (1, 4), (1, 5)]);
        let long = run_marks(&[Forward9; 20]);
        assert_eq!((long[14], long[19]), ((15, 1), (15, 1)), "places capped");
        let zigzag: Vec<Action> = (0..40).map(|i| if i % 2 == 0 { Up } else { Down }).collect();
        assert_eq!(run_marks(&zigzag)[39], (1, MAX_LEG as u32), "legs capped");
        // In a row: 0 for [BOS], the words, [ASSIST] and the slots.
        let v = PolicyVocab::from_word_count(10);
        let l = Layout { image_tokens: 2, text_tokens: 2, executed: 3, k: 2 };
        let context = [5, 6, v.action(Up), v.action(Forward9), v.action(Forward9)];
        let row = l.tokens(&v, &context, &[None, None]);
        let (place, leg, clause) = l.marks(&v, &row, &[1, 2]);
        assert_eq!(place, vec![0, 0, 0, 0, 1, 1, 2, 0, 0]);
        assert_eq!(leg, vec![0, 0, 0, 0, 1, 2, 2, 0, 0]);
        assert_eq!(clause, vec![0, 1, 2, 0, 0, 0, 0, 0, 0], "[BOS] w_0 w_1 [ASSIST] …");
        assert_eq!(l.marks(&v, &row, &[]).2, vec![0; row.len()]);
    }

    #[test]
    fn the_reader_layout_reads_slot_zero_at_the_last_executed_action() {
        let v = PolicyVocab::from_word_count(10);
        let l = Layout { image_tokens: 2, text_tokens: 2, executed: 2, k: 2 };
        let (up, left) = (v.action(Action::Up), v.action(Action::TurnLeft));
        let toks = l.tokens(&v, &[5, 6, up, left], &[None, None]);
        assert_eq!(toks, vec![v.bos(), 5, 6, v.assist(), up, left, v.mask(), v.mask()]);
        // 2 image, [BOS] 2, words 3–4, [ASSIST] 5, executed 6–7, slots 8–9.
        assert_eq!((l.assist(), l.first_slot(), l.len()), (5, 8, 10));
        assert_eq!((l.query(0), l.query(1)), (7, 8));
        let sees = |q: usize| (0..l.len()).filter(|&k| attends(&l, q, k)).collect::<Vec<_>>();
        assert_eq!(sees(0), vec![0, 1, 2, 3, 4, 5], "a frame token: the frame and the text");
        assert_eq!(sees(3), vec![2, 3, 4, 5], "a word: the text only");
        assert_eq!(sees(6), vec![0, 1, 2, 3, 4, 5, 6], "e_0: all before it and itself");
        assert_eq!(sees(7), vec![0, 1, 2, 3, 4, 5, 6, 7]);
        assert_eq!(sees(8), (0..10).collect::<Vec<_>>(), "a slot: everything");
    }
}
