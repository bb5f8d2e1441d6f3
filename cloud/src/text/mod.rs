//! Reading instructions: the word vocabulary of the router (and of policies trained before the
//! text encoder), the pretrained text encoder ([`encoder`]) and the reader that picks one per
//! policy and caches what the encoder read ([`reader`]).
//!
//! The vocabulary is lower-cased words with an unknown token, built from the generator's
//! texts: hyphenated words ("red-brick", "U-turn") stay one token and numbers are tokens of
//! their own. Any word it was not built from is `[UNK]`, which is why policies read through
//! the encoder.

pub mod cache;
pub mod encoder;
pub mod reader;

use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// Id of `[PAD]`, the padding of token rows and windows.
pub const PAD: u32 = 0;
/// Id of `[UNK]`, every word the vocabulary does not hold.
pub const UNK: u32 = 1;
const SPECIALS: [&str; 2] = ["[PAD]", "[UNK]"];

/// Why a vocabulary file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum VocabError {
    /// The file could not be read, written or parsed.
    #[error("{file}: {reason}")]
    File {
        /// The file.
        file: String,
        /// What went wrong.
        reason: String,
    },
    /// The list does not begin with `[PAD]` and `[UNK]`.
    #[error("vocabulary does not start with the special tokens {SPECIALS:?}")]
    BadSpecials,
}

/// The last clause index [`clauses`] tells apart.
pub const MAX_CLAUSE: usize = 31;

/// Each word's clause, from 1 and capped at [`MAX_CLAUSE`]: the pieces of the text between
/// , . ; and :, one mark per word of [`words`]. A segment id from punctuation, so that which
/// clause a word is in need not be counted by attention (docs/results.md, "Where a leg ends").
pub fn clauses(text: &str) -> Vec<u32> {
    text.split([',', '.', ';', ':'])
        .enumerate()
        .flat_map(|(i, piece)| std::iter::repeat_n((i + 1).min(MAX_CLAUSE) as u32, words(piece).count()))
        .collect()
}

/// Splits text into lower-case word tokens.
pub fn words(text: &str) -> impl Iterator<Item = String> + '_ {
    text.split(|c: char| !(c.is_alphanumeric() || c == '-'))
        .filter(|w| !w.is_empty() && *w != "-")
        .map(|w| w.to_lowercase())
}

/// The word vocabulary: `[PAD]`, `[UNK]`, then words; a word's id is its index, saved as
/// `vocab.json` (a JSON list).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Vocab {
    words: Vec<String>,
    #[serde(skip)]
    index: HashMap<String, u32>,
}

impl Vocab {
    /// Builds a vocabulary of every word seen at least `min_count` times, most frequent first
    /// (ties alphabetical, so the same texts give the same ids).
    pub fn build<'a>(texts: impl IntoIterator<Item = &'a str>, min_count: usize) -> Vocab {
        let mut counts: BTreeMap<String, usize> = BTreeMap::new();
        for t in texts {
            for w in words(t) {
                *counts.entry(w).or_insert(0) += 1;
            }
        }
        let mut by_freq: Vec<(String, usize)> = counts.into_iter().filter(|(_, c)| *c >= min_count).collect();
        by_freq.sort_by(|a, b| b.1.cmp(&a.1).then_with(|| a.0.cmp(&b.0)));
        let words = SPECIALS.iter().map(|s| s.to_string()).chain(by_freq.into_iter().map(|(w, _)| w)).collect();
        Vocab::from_words(words)
    }

    fn from_words(words: Vec<String>) -> Vocab {
        let index = words.iter().enumerate().map(|(i, w)| (w.clone(), i as u32)).collect();
        Vocab { words, index }
    }

    /// Ids, the specials included.
    pub fn len(&self) -> usize {
        self.words.len()
    }

    /// Whether it holds no word beyond the specials.
    pub fn is_empty(&self) -> bool {
        self.words.len() <= SPECIALS.len()
    }

    /// The ids of `text`'s [`words`], `[UNK]` for a word it does not hold.
    pub fn encode(&self, text: &str) -> Vec<u32> {
        words(text).map(|w| self.index.get(&w).copied().unwrap_or(UNK)).collect()
    }

    /// The word (or special) of `id`, if it is in range.
    pub fn word(&self, id: u32) -> Option<&str> {
        self.words.get(id as usize).map(String::as_str)
    }

    /// A stable fingerprint, stored beside checkpoints to catch a vocabulary mismatch.
    pub fn fingerprint(&self) -> u64 {
        // FNV-1a: stable across Rust versions, unlike `DefaultHasher`.
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for w in &self.words {
            for b in w.bytes().chain(std::iter::once(0)) {
                h ^= b as u64;
                h = h.wrapping_mul(0x0100_0000_01b3);
            }
        }
        h
    }

    /// Writes the word list as pretty-printed JSON.
    pub fn save(&self, file: &Path) -> Result<(), VocabError> {
        let err = |reason: String| VocabError::File { file: file.display().to_string(), reason };
        let text = serde_json::to_string_pretty(&self.words).map_err(|e| err(e.to_string()))?;
        std::fs::write(file, text).map_err(|e| err(e.to_string()))
    }

    /// Reads a word list written by `save`; it must start with the specials.
    pub fn load(file: &Path) -> Result<Vocab, VocabError> {
        let err = |reason: String| VocabError::File { file: file.display().to_string(), reason };
        let text = std::fs::read_to_string(file).map_err(|e| err(e.to_string()))?;
        let words: Vec<String> =
            serde_json::from_str(&text).map_err(|e| err(format!("not a JSON list of words: {e}")))?;
        if words.len() < SPECIALS.len() || words[..SPECIALS.len()] != SPECIALS {
            return Err(VocabError::BadSpecials);
        }
        Ok(Vocab::from_words(words))
    }
}

/// Fixed overlapping windows of `size` tokens, `stride` apart, covering every token: the last
/// window ends at the last token, so nothing is truncated. An empty input has no windows.
pub fn windows(tokens: &[u32], size: usize, stride: usize) -> Vec<&[u32]> {
    if tokens.is_empty() {
        return Vec::new();
    }
    if tokens.len() <= size {
        return vec![tokens];
    }
    let mut out = Vec::new();
    let mut start = 0;
    loop {
        if start + size >= tokens.len() {
            out.push(&tokens[tokens.len() - size..]);
            break;
        }
        out.push(&tokens[start..start + size]);
        start += stride.max(1);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn words_keep_hyphens_and_lower_case() {
        let w: Vec<String> = words("Turn LEFT at the red-brick block, then climb 15 m - done.").collect();
        assert_eq!(w, ["turn", "left", "at", "the", "red-brick", "block", "then", "climb", "15", "m", "done"]);
    }

    #[test]
    fn clauses_mark_every_word_with_its_piece_between_punctuation() {
        let text = "Turn LEFT at the red-brick block, then climb 15 m - done. Go; on: 2.5";
        assert_eq!(clauses(text), [1, 1, 1, 1, 1, 1, 2, 2, 2, 2, 2, 3, 4, 5, 6]);
        assert_eq!(clauses(text).len(), words(text).count());
        let many = "a, ".repeat(40);
        assert_eq!(clauses(&many).last(), Some(&(MAX_CLAUSE as u32)));
        assert!(clauses("").is_empty());
    }

    #[test]
    fn vocab_is_deterministic_and_round_trips() {
        let texts = ["the red dome", "the blue dome", "fly to the dome"];
        let v = Vocab::build(texts, 1);
        // "dome" and "the" both appear three times: ties go alphabetically.
        assert_eq!(v.word(2), Some("dome"));
        assert_eq!(v.word(3), Some("the"));
        assert_eq!(v.encode("The purple dome"), vec![3, UNK, 2]);
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("vocab.json");
        v.save(&f).unwrap();
        let back = Vocab::load(&f).unwrap();
        assert_eq!(back.encode("red dome"), v.encode("red dome"));
        assert_eq!(back.fingerprint(), v.fingerprint());
        std::fs::write(&f, "[\"a\", \"b\"]").unwrap();
        assert!(matches!(Vocab::load(&f), Err(VocabError::BadSpecials)));
    }

    #[test]
    fn windows_cover_everything() {
        let t: Vec<u32> = (0..23).collect();
        let w = windows(&t, 8, 4);
        assert_eq!(w.first().unwrap()[0], 0);
        assert_eq!(*w.last().unwrap().last().unwrap(), 22);
        for i in 0..23u32 {
            assert!(w.iter().any(|win| win.contains(&i)), "token {i} uncovered");
        }
        assert!(w.iter().all(|win| win.len() == 8));
        assert_eq!(windows(&t[..5], 8, 4), vec![&t[..5]]);
        assert!(windows(&[], 8, 4).is_empty());
    }
}
