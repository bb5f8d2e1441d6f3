//! Policy and LiteStop checkpoints: safetensors weights + JSON metadata, validated on load.
//!
//! A directory holds `policy.safetensors` + `policy.json` (model config, sampler, vocabulary
//! fingerprint, data key, step, loss curve, the parent checkpoint of a fine-tune) and, once
//! trained, `litestop.safetensors` + `litestop.json` (its config, the chosen η and the
//! calibration table).

use super::litestop::{LiteStop, LiteStopConfig};
use super::model::{Config, DreamFlyPolicy, TextInput};
use super::sampler::SamplerConfig;
use crate::text::Vocab;
use crate::text::encoder::{META_FILE, TextEncoder};
use crate::text::reader::{CACHE_CAPACITY, TextReader};
use candle_core::{DType, Device};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The format of `policy.json` this build reads and writes; another is refused on load.
pub const POLICY_FORMAT: u32 = 2;
/// The format of `litestop.json` this build reads and writes.
pub const LITESTOP_FORMAT: u32 = 1;

/// `policy.json`: what a policy checkpoint was built from and how its training went.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyMeta {
    /// `POLICY_FORMAT` when written by this build.
    pub format: u32,
    /// The network's sizes; the weights are built from it.
    pub model: Config,
    /// The origin sampler the planner runs with.
    pub sampler: SamplerConfig,
    /// `Vocab::fingerprint` of the word vocabulary it was trained with; checked against the router's.
    pub vocab_fingerprint: u64,
    /// Key of the training cache (hash of dataset, router and memory config).
    pub data_key: String,
    /// Optimiser steps taken.
    pub step: usize,
    /// The lab's training config, as it wrote it.
    pub train: serde_json::Value,
    /// (step, mean L_act over the logging window).
    pub losses: Vec<(usize, f32)>,
    /// Wall-clock training time, in seconds (resumed runs add up).
    pub seconds: f64,
    /// The checkpoint whose weights this one started from (`lab train policy --init`); `step`,
    /// `losses` and `seconds` above count this run only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parent: Option<Parent>,
    /// The recipe file that built this checkpoint (`dreamfly lab train --recipe`), if one did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recipe: Option<String>,
}

/// A fine-tuned checkpoint's lineage: what its starting weights had been trained with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Parent {
    /// The folder it was read from, as given.
    pub dir: String,
    /// Its `PolicyMeta::data_key`.
    pub data_key: String,
    /// Its `PolicyMeta::step`.
    pub step: usize,
    /// Its `PolicyMeta::seconds`.
    pub seconds: f64,
    /// Its `PolicyMeta::train`.
    pub train: serde_json::Value,
    /// Its own parent, when it was fine-tuned too.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parent: Option<Box<Parent>>,
}

/// `litestop.json`: the head's config, its threshold η and how it was trained and calibrated.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LiteStopMeta {
    /// `LITESTOP_FORMAT` when written by this build.
    pub format: u32,
    /// The head's sizes; its input must be the policy's K·|A|.
    pub config: LiteStopConfig,
    /// η, chosen on the calibration split.
    pub threshold: f32,
    /// Optimiser steps taken.
    pub step: usize,
    /// λ₊, the weight of the positive (Stop) term of its BCE.
    pub lambda_pos: f64,
    /// The seed of the head's init and its draws; heads written before it was recorded lack it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// The calibration table η was chosen from (one row per η tried); null until calibrated.
    pub calibration: serde_json::Value,
    /// The recipe file that built this head (`dreamfly lab train --recipe`), if one did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recipe: Option<String>,
}

/// Why a checkpoint could not be read or written; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// The file could not be read or written.
    #[error("{file}: {reason}")]
    File {
        /// The file.
        file: PathBuf,
        /// The error.
        reason: String,
    },
    /// The file was read but its contents are wrong: not JSON or safetensors, another format,
    /// sizes that do not fit, a missing tensor.
    #[error("{file}: {reason}")]
    Invalid {
        /// The file.
        file: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// The policy was trained with another word vocabulary than the router's.
    #[error(
        "{file}: trained with vocabulary {trained:#x}, the router ships {given:#x}; retrain the policy or use the matching router"
    )]
    VocabMismatch {
        /// The policy's `policy.json`.
        file: PathBuf,
        /// The fingerprint it was trained with.
        trained: u64,
        /// The router's vocabulary fingerprint.
        given: u64,
    },
    /// The policy reads a text encoder that is missing, unreadable or another one.
    #[error("the policy reads text encoder {name} (sha256 {sha256}): {reason}")]
    TextEncoder {
        /// The encoder the policy names.
        name: String,
        /// Its checksum.
        sha256: String,
        /// What is wrong.
        reason: String,
    },
}

/// The text path `text` names: the vocabulary, or the encoder in `encoder_dir`, which must be
/// the one the policy was trained with (same SHA-256).
pub fn text_reader(text: &TextInput, vocab: Vocab, encoder_dir: &Path) -> Result<TextReader, CheckpointError> {
    Ok(match text_encoder_for(text, encoder_dir)? {
        Some(encoder) => TextReader::encoder(Arc::new(encoder), CACHE_CAPACITY),
        None => TextReader::Vocabulary(vocab),
    })
}

/// The encoder in `encoder_dir` if `text` names one; it must be that one (same SHA-256 and
/// width).
pub fn text_encoder_for(text: &TextInput, encoder_dir: &Path) -> Result<Option<TextEncoder>, CheckpointError> {
    let TextInput::Encoder { name, sha256, width } = text else {
        return Ok(None);
    };
    let err = |reason: String| CheckpointError::TextEncoder { name: name.clone(), sha256: sha256.clone(), reason };
    let encoder = TextEncoder::load(encoder_dir).map_err(|e| {
        err(format!("{e} (models/README.md says how to build {})", encoder_dir.join(META_FILE).display()))
    })?;
    let meta = encoder.meta();
    if meta.sha256 != *sha256 || encoder.feature_width() != *width {
        return Err(err(format!(
            "{} holds {} (sha256 {}, {} features a piece, this policy reads {width}); give the encoder the policy was trained with",
            encoder_dir.display(),
            meta.name,
            meta.sha256,
            encoder.feature_width()
        )));
    }
    Ok(Some(encoder))
}

/// Reads and parses a JSON file (an unreadable file is `File`, bad JSON `Invalid`).
pub fn read_json<T: for<'de> Deserialize<'de>>(file: &Path) -> Result<T, CheckpointError> {
    let text = std::fs::read_to_string(file)
        .map_err(|e| CheckpointError::File { file: file.to_path_buf(), reason: e.to_string() })?;
    serde_json::from_str(&text)
        .map_err(|e| CheckpointError::Invalid { file: file.to_path_buf(), reason: e.to_string() })
}

/// Writes `value` as pretty-printed JSON.
pub fn write_json<T: Serialize>(file: &Path, value: &T) -> Result<(), CheckpointError> {
    let err = |e: &dyn std::fmt::Display| CheckpointError::File { file: file.to_path_buf(), reason: e.to_string() };
    let text = serde_json::to_string_pretty(value).map_err(|e| err(&e))?;
    std::fs::write(file, text).map_err(|e| err(&e))
}

/// Weights for `build` from a safetensors file, with a missing tensor or a wrong shape named.
pub fn load_weights<T>(
    file: &Path,
    build: impl FnOnce(VarBuilder) -> candle_core::Result<T>,
) -> Result<T, CheckpointError> {
    let bytes =
        std::fs::read(file).map_err(|e| CheckpointError::File { file: file.to_path_buf(), reason: e.to_string() })?;
    let vb = VarBuilder::from_buffered_safetensors(bytes, DType::F32, &Device::Cpu)
        .map_err(|e| CheckpointError::Invalid { file: file.to_path_buf(), reason: format!("not safetensors: {e}") })?;
    build(vb).map_err(|e| CheckpointError::Invalid { file: file.to_path_buf(), reason: e.to_string() })
}

/// Just the format field of a checkpoint's JSON.
#[derive(Deserialize)]
struct FormatOnly {
    format: u32,
}

/// The policy in `dir` (`policy.json` + `policy.safetensors`), checked against the router's
/// vocabulary.
pub fn load_policy(dir: &Path, vocab_fingerprint: u64) -> Result<(DreamFlyPolicy, PolicyMeta), CheckpointError> {
    let js = dir.join("policy.json");
    // The format first: another format's fields would only be reported as unknown keys.
    let format: FormatOnly = read_json(&js)?;
    if format.format != POLICY_FORMAT {
        return Err(CheckpointError::Invalid {
            file: js,
            reason: format!(
                "format {} (this build reads {POLICY_FORMAT}; retrain it with `dreamfly lab train --recipe`)",
                format.format
            ),
        });
    }
    let meta: PolicyMeta = read_json(&js)?;
    meta.model.validate().map_err(|reason| CheckpointError::Invalid { file: js.clone(), reason })?;
    meta.sampler.validate().map_err(|reason| CheckpointError::Invalid { file: js.clone(), reason })?;
    if meta.vocab_fingerprint != vocab_fingerprint {
        return Err(CheckpointError::VocabMismatch {
            file: js,
            trained: meta.vocab_fingerprint,
            given: vocab_fingerprint,
        });
    }
    let model = load_weights(&dir.join("policy.safetensors"), |vb| DreamFlyPolicy::new(vb, &meta.model))?;
    Ok((model, meta))
}

/// LiteStop, if trained; its input must match the policy's K·|A|.
pub fn load_litestop(dir: &Path, k: usize) -> Result<Option<(LiteStop, LiteStopMeta)>, CheckpointError> {
    let js = dir.join("litestop.json");
    if !js.exists() {
        return Ok(None);
    }
    let meta: LiteStopMeta = read_json(&js)?;
    if meta.format != LITESTOP_FORMAT {
        return Err(CheckpointError::Invalid {
            file: js,
            reason: format!("format {} (this build reads {LITESTOP_FORMAT})", meta.format),
        });
    }
    let want = k * dreamfly_proto::Action::COUNT;
    if meta.config.input != want {
        return Err(CheckpointError::Invalid {
            file: js,
            reason: format!("LiteStop reads {} logits, the policy gives K·|A| = {want}", meta.config.input),
        });
    }
    if !(0.0..=1.0).contains(&meta.threshold) {
        return Err(CheckpointError::Invalid {
            file: js,
            reason: format!("threshold {} is not in [0, 1]", meta.threshold),
        });
    }
    let head = load_weights(&dir.join("litestop.safetensors"), |vb| LiteStop::new(vb, &meta.config))?;
    Ok(Some((head, meta)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::test_model::{config, write_checkpoint};
    use candle_core::Tensor;
    use std::collections::HashMap;

    #[test]
    fn a_good_checkpoint_loads() {
        let dir = tempfile::tempdir().unwrap();
        write_checkpoint(dir.path(), &config(20), 42, 1);
        let (model, meta) = load_policy(dir.path(), 42).unwrap();
        assert_eq!((model.cfg.k, meta.step), (4, 0));
        assert!(load_litestop(dir.path(), 4).unwrap().is_none());
    }

    #[test]
    fn a_text_encoder_that_is_missing_or_another_is_named() {
        let text = TextInput::Encoder { name: "all-MiniLM-L6-v2".into(), sha256: "ab12".into(), width: 384 };
        let missing = tempfile::tempdir().unwrap();
        let e = text_reader(&text, Vocab::build(["a"], 1), missing.path()).err().unwrap().to_string();
        assert!(e.contains("all-MiniLM-L6-v2") && e.contains("ab12") && e.contains("text-encoder.json"), "{e}");
        let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/text-encoder");
        let e = text_reader(&text, Vocab::build(["a"], 1), &shipped).err().unwrap().to_string();
        assert!(e.contains("ab12") && e.contains("give the encoder the policy was trained with"), "{e}");
        assert!(matches!(
            text_reader(&TextInput::Vocabulary, Vocab::build(["a"], 1), missing.path()),
            Ok(TextReader::Vocabulary(_))
        ));
    }

    #[test]
    fn vocabulary_mismatch_is_named() {
        let dir = tempfile::tempdir().unwrap();
        write_checkpoint(dir.path(), &config(20), 42, 1);
        let e = load_policy(dir.path(), 43).err().unwrap().to_string();
        assert!(e.contains("vocabulary") && e.contains("policy.json"), "{e}");
    }

    #[test]
    fn missing_tensor_and_wrong_shape_are_named() {
        let dir = tempfile::tempdir().unwrap();
        write_checkpoint(dir.path(), &config(20), 42, 1);
        let st = dir.path().join("policy.safetensors");
        let mut tensors = candle_core::safetensors::load(&st, &Device::Cpu).unwrap();
        tensors.remove("lm_head.weight");
        candle_core::safetensors::save(&tensors, &st).unwrap();
        let e = load_policy(dir.path(), 42).err().unwrap().to_string();
        assert!(e.contains("lm_head.weight"), "{e}");

        write_checkpoint(dir.path(), &config(20), 42, 1);
        let mut tensors: HashMap<String, Tensor> = candle_core::safetensors::load(&st, &Device::Cpu).unwrap();
        tensors.insert("ln_f.weight".into(), Tensor::zeros(7, DType::F32, &Device::Cpu).unwrap());
        candle_core::safetensors::save(&tensors, &st).unwrap();
        let e = load_policy(dir.path(), 42).err().unwrap().to_string();
        assert!(e.contains("ln_f.weight") || e.contains("shape"), "{e}");

        std::fs::write(&st, b"not a checkpoint").unwrap();
        let e = load_policy(dir.path(), 42).err().unwrap().to_string();
        assert!(e.contains("policy.safetensors"), "{e}");
    }

    #[test]
    fn k_zero_in_the_config_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        write_checkpoint(dir.path(), &config(20), 42, 1);
        let js = dir.path().join("policy.json");
        let text = std::fs::read_to_string(&js).unwrap().replace("\"k\": 4", "\"k\": 0");
        std::fs::write(&js, text).unwrap();
        let e = load_policy(dir.path(), 42).err().unwrap().to_string();
        assert!(e.contains("policy.json") && e.contains("k"), "{e}");
    }
}
