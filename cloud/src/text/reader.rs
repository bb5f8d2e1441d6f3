//! How a policy reads an instruction: through the word vocabulary, or through the pretrained
//! text encoder with a bounded cache, so that an episode's instruction is encoded once and not
//! at every decision.
//!
//! The cache is only a cache: a miss recomputes the same features, so the cloud stays
//! stateless for correctness and any cloud instance can serve any decision.

use super::encoder::{EncoderError, TextEncoder};
use super::{Vocab, clauses};
use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};

/// The id every encoder-read piece carries in the policy's token row: the vocabulary path's
/// `[UNK]` slot, which the encoder path never otherwise uses; its embedding marks "a piece of
/// the instruction" and the piece's own features are added to it.
pub const PIECE: u32 = super::UNK;

/// An instruction as the policy reads it: token ids and clauses, and with an encoder the
/// features of each piece (pieces × width).
#[derive(Debug, Clone, PartialEq)]
pub struct Instruction {
    /// One id per word (vocabulary) or piece (encoder).
    pub ids: Vec<u32>,
    /// One clause per id.
    pub clauses: Vec<u32>,
    /// The encoder's features, one row per id; `None` on the vocabulary path.
    pub features: Option<Arc<[f32]>>,
}

impl Instruction {
    /// The instruction as `vocab`'s word ids, with their clauses.
    pub fn from_words(vocab: &Vocab, text: &str) -> Self {
        Instruction { ids: vocab.encode(text), clauses: clauses(text), features: None }
    }

    /// The instruction from an encoder's output.
    pub fn from_encoded(encoded: super::encoder::EncodedText) -> Self {
        Instruction {
            ids: vec![PIECE; encoded.pieces()],
            clauses: encoded.clauses,
            features: Some(encoded.features.into()),
        }
    }
}

/// Counts of the cache's work since start.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CacheCounters {
    /// Instructions found in the cache.
    pub hits: u64,
    /// Instructions encoded.
    pub misses: u64,
}

/// Instructions read through the encoder, the newest `capacity` kept. Keyed by a hash of the
/// text, with the text kept beside it so that two texts of one hash are told apart.
pub struct EncodingCache {
    capacity: usize,
    entries: HashMap<u64, (String, Arc<Instruction>)>,
    order: VecDeque<u64>,
    counters: CacheCounters,
}

/// FNV-1a over the text's bytes: stable across runs and Rust versions.
fn text_hash(text: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in text.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

impl EncodingCache {
    fn get(&mut self, text: &str) -> Option<Arc<Instruction>> {
        let found = self.entries.get(&text_hash(text)).filter(|(t, _)| t == text).map(|(_, i)| i.clone());
        if found.is_some() {
            self.counters.hits += 1;
        }
        found
    }

    fn put(&mut self, text: &str, read: Arc<Instruction>) {
        let key = text_hash(text);
        if self.entries.insert(key, (text.to_string(), read)).is_none() {
            self.order.push_back(key);
        }
        while self.entries.len() > self.capacity {
            match self.order.pop_front() {
                Some(old) => {
                    self.entries.remove(&old);
                }
                None => break,
            }
        }
    }
}

/// Instructions a cloud keeps encoded: 40-step episodes of 256 UAVs at about 60 KB each.
pub const CACHE_CAPACITY: usize = 256;

/// The text path of a policy.
pub enum TextReader {
    /// Words of a fixed vocabulary; any other word is `[UNK]`.
    Vocabulary(Vocab),
    /// The pretrained encoder, with its cache.
    Encoder {
        /// The encoder.
        encoder: Arc<TextEncoder>,
        /// Instructions already read.
        cache: Mutex<EncodingCache>,
    },
}

/// Why an instruction could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// The text has no words.
    #[error("the instruction has no words")]
    Empty,
    /// The encoder refused the text.
    #[error(transparent)]
    Encoder(#[from] EncoderError),
}

impl TextReader {
    /// The encoder path over `encoder`, keeping the newest `capacity` instructions.
    pub fn encoder(encoder: Arc<TextEncoder>, capacity: usize) -> Self {
        let cache = EncodingCache {
            capacity: capacity.max(1),
            entries: HashMap::new(),
            order: VecDeque::new(),
            counters: CacheCounters::default(),
        };
        TextReader::Encoder { encoder, cache: Mutex::new(cache) }
    }

    /// Reads `text`; the encoder path encodes it only if the cache does not hold it.
    pub fn read(&self, text: &str) -> Result<Arc<Instruction>, ReadError> {
        match self {
            TextReader::Vocabulary(vocab) => {
                let read = Instruction::from_words(vocab, text);
                if read.ids.is_empty() {
                    return Err(ReadError::Empty);
                }
                Ok(Arc::new(read))
            }
            TextReader::Encoder { encoder, cache } => {
                // A poisoned lock only means another decision panicked mid-insert; the map is
                // still a valid cache.
                if let Some(hit) = cache.lock().unwrap_or_else(|p| p.into_inner()).get(text) {
                    return Ok(hit);
                }
                let read = Arc::new(Instruction::from_encoded(encoder.encode(text).map_err(|e| match e {
                    EncoderError::Empty => ReadError::Empty,
                    e => ReadError::Encoder(e),
                })?));
                let mut c = cache.lock().unwrap_or_else(|p| p.into_inner());
                c.counters.misses += 1;
                c.put(text, read.clone());
                Ok(read)
            }
        }
    }

    /// The cache's counts (zero on the vocabulary path).
    pub fn counters(&self) -> CacheCounters {
        match self {
            TextReader::Vocabulary(_) => CacheCounters::default(),
            TextReader::Encoder { cache, .. } => cache.lock().unwrap_or_else(|p| p.into_inner()).counters,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn instruction(n: usize) -> Arc<Instruction> {
        Arc::new(Instruction { ids: vec![PIECE; n], clauses: vec![1; n], features: Some(vec![0.5; n].into()) })
    }

    #[test]
    fn the_cache_keeps_the_newest_and_tells_texts_apart() {
        let mut c = EncodingCache {
            capacity: 2,
            entries: HashMap::new(),
            order: VecDeque::new(),
            counters: Default::default(),
        };
        c.put("a", instruction(1));
        c.put("b", instruction(2));
        c.put("c", instruction(3));
        assert!(c.get("a").is_none(), "the oldest is dropped");
        assert_eq!(c.get("c").map(|i| i.ids.len()), Some(3));
        assert_eq!(c.entries.len(), 2);
        // The same hash with another text is a miss, never another instruction's features.
        let key = text_hash("b");
        c.entries.insert(key, ("not b".into(), instruction(9)));
        assert!(c.get("b").is_none());
        assert_eq!(c.counters.hits, 1);
    }

    #[test]
    fn the_vocabulary_path_reads_words_and_refuses_none() {
        let reader = TextReader::Vocabulary(Vocab::build(["fly to the dome"], 1));
        let read = reader.read("Fly to the red dome.").unwrap();
        assert_eq!(read.ids.len(), 5);
        assert!(read.features.is_none());
        assert!(matches!(reader.read("  ... "), Err(ReadError::Empty)));
        assert_eq!(reader.counters(), CacheCounters::default());
    }
}
