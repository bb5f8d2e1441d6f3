//! Instructions as training reads them: through the router's vocabulary, or through the frozen
//! text encoder, whose outputs are computed once per instruction and kept on disk beside the
//! step caches (keyed by the encoder's checksum), so that a training step never runs BERT.

use anyhow::{Context as _, Result, anyhow};
use candle_core::{DType, Device, Tensor};
use dreamfly_cloud::policy::checkpoint::text_encoder_for;
use dreamfly_cloud::policy::model::{Config, TextInput};
use dreamfly_cloud::text::Vocab;
use dreamfly_cloud::text::encoder::TextEncoder;
use dreamfly_cloud::text::reader::{Instruction, PIECE};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// Instructions per BERT pass when precomputing.
const BATCH: usize = 32;

/// How a training job reads instructions.
pub enum TrainingText {
    /// Word ids of the router's vocabulary.
    Vocabulary(Vocab),
    /// The frozen encoder and every instruction it has read, stored under `store`.
    Encoder {
        /// The encoder.
        encoder: Arc<TextEncoder>,
        /// What it has read, by text.
        read: Mutex<HashMap<String, Arc<Instruction>>>,
        /// `<stem>.json` + `<stem>.safetensors` on disk.
        store: PathBuf,
    },
}

/// The store's index: each text and its pieces' count, in the order of the rows.
#[derive(Serialize, Deserialize)]
struct StoreIndex {
    encoder_sha256: String,
    /// Features per piece (a store of another layout is not read: it is rebuilt).
    #[serde(default)]
    width: usize,
    texts: Vec<(String, usize)>,
}

/// The policy config with the encoder of `dir` as its text path: the word table shrinks to
/// [PAD] and the piece mark, the text may be as long as the encoder reads, and the encoder's
/// name, checksum and width are recorded.
pub fn with_encoder(cfg: Config, encoder: &TextEncoder) -> Config {
    let meta = encoder.meta();
    Config {
        word_vocab: 2,
        max_text: encoder.max_pieces(),
        text: TextInput::Encoder {
            name: meta.name.clone(),
            sha256: meta.sha256.clone(),
            width: encoder.feature_width(),
        },
        ..cfg
    }
}

impl TrainingText {
    /// The text path `cfg` names, with the encoder loaded from `encoder_dir` and its outputs
    /// stored under `<data>/cache/`.
    pub fn new(cfg: &Config, vocab: &Vocab, encoder_dir: &Path, data: &Path) -> Result<Self> {
        match text_encoder_for(&cfg.text, encoder_dir).map_err(|e| anyhow!("{e}"))? {
            Some(encoder) => TrainingText::encoder(encoder, data),
            None => Ok(TrainingText::Vocabulary(vocab.clone())),
        }
    }

    /// The encoder path over `encoder`, its outputs stored under `<data>/cache/`.
    pub fn encoder(encoder: TextEncoder, data: &Path) -> Result<Self> {
        let sha256 = encoder.meta().sha256.clone();
        let store = data.join("cache").join(format!("text-{}", &sha256[..sha256.len().min(12)]));
        let read = load_store(&store, &sha256, encoder.feature_width())
            .with_context(|| format!("reading {}", store.display()))?;
        if !read.is_empty() {
            eprintln!("text features of {} instructions from {}", read.len(), store.display());
        }
        Ok(TrainingText::Encoder { encoder: Arc::new(encoder), read: Mutex::new(read), store })
    }

    /// Encodes every text not read before, in batches, and saves the store when it grew.
    pub fn prepare<'a>(&self, texts: impl IntoIterator<Item = &'a str>) -> Result<()> {
        let TrainingText::Encoder { encoder, read, store } = self else { return Ok(()) };
        let mut map = read.lock().map_err(|_| anyhow!("text store lock poisoned"))?;
        let mut missing: Vec<&str> = texts.into_iter().filter(|t| !map.contains_key(*t)).collect();
        missing.sort_unstable();
        missing.dedup();
        // Batches of like lengths: a batch is padded to its longest text.
        missing.sort_by_key(|t| t.len());
        if missing.is_empty() {
            return Ok(());
        }
        let bar = dreamfly_sim::progress::bar(missing.len() as u64, "text encoder");
        let t = std::time::Instant::now();
        for chunk in missing.chunks(BATCH) {
            for (text, e) in chunk.iter().zip(encoder.encode_batch(chunk).map_err(|e| anyhow!("{e}"))?) {
                let e = e.map_err(|e| anyhow!("instruction {text:?}: {e}"))?;
                map.insert(text.to_string(), Arc::new(Instruction::from_encoded(e)));
            }
            bar.inc(chunk.len() as u64);
        }
        bar.finish();
        eprintln!("encoded {} instructions in {:.0} s", missing.len(), t.elapsed().as_secs_f64());
        save_store(store, &encoder.meta().sha256, &map).with_context(|| format!("writing {}", store.display()))
    }

    /// `text` as the policy reads it (an encoder-path text not prepared is encoded now).
    pub fn read(&self, text: &str) -> Result<Arc<Instruction>, String> {
        match self {
            TrainingText::Vocabulary(vocab) => Ok(Arc::new(Instruction::from_words(vocab, text))),
            TrainingText::Encoder { encoder, read, .. } => {
                if let Some(hit) = read.lock().map_err(|_| "text store lock poisoned")?.get(text) {
                    return Ok(hit.clone());
                }
                let e = encoder.encode(text).map_err(|e| format!("instruction {text:?}: {e}"))?;
                Ok(Arc::new(Instruction::from_encoded(e)))
            }
        }
    }
}

fn load_store(stem: &Path, sha256: &str, width: usize) -> Result<HashMap<String, Arc<Instruction>>> {
    let (index_file, rows_file) = (stem.with_extension("json"), stem.with_extension("safetensors"));
    if !index_file.exists() || !rows_file.exists() {
        return Ok(HashMap::new());
    }
    let index: StoreIndex = serde_json::from_slice(&std::fs::read(&index_file)?)?;
    if index.encoder_sha256 != sha256 || index.width != width {
        return Ok(HashMap::new());
    }
    let tensors = candle_core::safetensors::load(&rows_file, &Device::Cpu)?;
    let get = |name: &str| tensors.get(name).ok_or_else(|| anyhow!("{}: no tensor {name}", rows_file.display()));
    let features = get("features")?.to_dtype(DType::F32)?;
    if features.dim(1)? != width {
        return Err(anyhow!("{}: features {} wide, its index says {width}", rows_file.display(), features.dim(1)?));
    }
    let features = features.flatten_all()?.to_vec1::<f32>()?;
    let piece_clauses = get("clauses")?.to_vec1::<u32>()?;
    let total: usize = index.texts.iter().map(|t| t.1).sum();
    if total != piece_clauses.len() || total * width != features.len() {
        return Err(anyhow!("{} rows for {total} pieces", piece_clauses.len()));
    }
    let mut map = HashMap::with_capacity(index.texts.len());
    let mut at = 0;
    for (text, n) in index.texts {
        let read = Instruction {
            ids: vec![PIECE; n],
            clauses: piece_clauses[at..at + n].to_vec(),
            features: Some(features[at * width..(at + n) * width].into()),
        };
        map.insert(text, Arc::new(read));
        at += n;
    }
    Ok(map)
}

fn save_store(stem: &Path, sha256: &str, map: &HashMap<String, Arc<Instruction>>) -> Result<()> {
    if let Some(dir) = stem.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let mut texts: Vec<(&String, &Arc<Instruction>)> = map.iter().collect();
    texts.sort_by(|a, b| a.0.cmp(b.0));
    let total: usize = texts.iter().map(|t| t.1.ids.len()).sum();
    let width = texts.first().and_then(|(_, r)| r.features.as_ref().map(|f| f.len() / r.ids.len().max(1))).unwrap_or(0);
    let mut features = Vec::with_capacity(total * width);
    let mut piece_clauses = Vec::with_capacity(total);
    for (_, r) in &texts {
        features.extend_from_slice(r.features.as_deref().unwrap_or(&[]));
        piece_clauses.extend_from_slice(&r.clauses);
    }
    // f32, as the cloud computes them: training sees exactly what flight sees.
    let tensors = HashMap::from([
        ("features".to_string(), Tensor::from_vec(features, (total, width), &Device::Cpu)?),
        ("clauses".to_string(), Tensor::from_vec(piece_clauses, total, &Device::Cpu)?),
    ]);
    candle_core::safetensors::save(&tensors, stem.with_extension("safetensors"))?;
    let index = StoreIndex {
        encoder_sha256: sha256.to_string(),
        width,
        texts: texts.iter().map(|(t, r)| ((*t).clone(), r.ids.len())).collect(),
    };
    std::fs::write(stem.with_extension("json"), serde_json::to_vec(&index)?)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_store_gives_back_what_was_saved_and_ignores_another_encoders() {
        let dir = tempfile::tempdir().unwrap();
        let stem = dir.path().join("cache").join("text-abc");
        let read = |n: usize, at: f32| {
            Arc::new(Instruction {
                ids: vec![PIECE; n],
                clauses: (1..=n as u32).collect(),
                features: Some((0..n * 3).map(|i| at + i as f32 / 7.0).collect::<Vec<f32>>().into()),
            })
        };
        let map = HashMap::from([("fly up".to_string(), read(2, 0.5)), ("land now.".to_string(), read(3, -1.0))]);
        save_store(&stem, "abc", &map).unwrap();
        let back = load_store(&stem, "abc", 3).unwrap();
        assert_eq!(back, map);
        assert!(load_store(&stem, "another", 3).unwrap().is_empty(), "another encoder's store is not read");
        assert!(load_store(&stem, "abc", 6).unwrap().is_empty(), "a store of another feature layout is not read");
        assert!(load_store(&dir.path().join("none"), "abc", 3).unwrap().is_empty());
    }

    #[test]
    fn the_vocabulary_path_reads_words() {
        let text = TrainingText::Vocabulary(Vocab::build(["fly up"], 1));
        text.prepare(["fly up"]).unwrap();
        let read = text.read("Fly up, now").unwrap();
        assert_eq!((read.ids.len(), read.clauses.clone(), read.features.is_none()), (3, vec![1, 1, 2], true));
    }
}
