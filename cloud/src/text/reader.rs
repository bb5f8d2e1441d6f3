//! How a policy reads an instruction: through the word vocabulary, or through the pretrained
//! text encoder with a bounded cache, so that an episode's instruction is encoded once and not
//! at every decision.
//!
//! The cache is only a cache: a miss recomputes the same features, so the cloud stays
//! stateless for correctness and any cloud instance can serve any decision.

use super::cache::{CacheCounters, EncodingCache, get_or_encode};
use super::encoder::{EncoderError, TextEncoder};
use super::{Vocab, clauses};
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
        cache: Mutex<EncodingCache<Instruction>>,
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
        TextReader::Encoder { encoder, cache: Mutex::new(EncodingCache::new(capacity)) }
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
            TextReader::Encoder { encoder, cache } => get_or_encode(cache, text, |text| {
                Ok(Instruction::from_encoded(encoder.encode(text).map_err(|e| match e {
                    EncoderError::Empty => ReadError::Empty,
                    e => ReadError::Encoder(e),
                })?))
            }),
        }
    }

    /// The cache's counts (zero on the vocabulary path).
    pub fn counters(&self) -> CacheCounters {
        match self {
            TextReader::Vocabulary(_) => CacheCounters::default(),
            TextReader::Encoder { cache, .. } => cache.lock().unwrap_or_else(|p| p.into_inner()).counters(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
