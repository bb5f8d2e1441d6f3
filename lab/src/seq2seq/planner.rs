//! Seq2Seq behind the plan service: the arg-max action of one forward per decision.

use super::model::{Seq2Seq, Seq2SeqConfig};
use super::train::SEQ2SEQ_FORMAT;
use super::train::{Seq2SeqMeta, inputs};
use candle_core::Device;
use dreamfly_cloud::policy::checkpoint::{CheckpointError, load_weights, read_json};
use dreamfly_cloud::policy::features::cell_rows;
use dreamfly_cloud::serve::service::{Decision, DecisionPolicy, PolicyInput};
use dreamfly_cloud::text::Vocab;
use dreamfly_proto::Action;
use std::path::Path;

pub struct Seq2SeqPlanner {
    pub model: Seq2Seq,
    vocab: Vocab,
    name: String,
}

impl Seq2SeqPlanner {
    /// Whether `dir` holds a Seq2Seq checkpoint (rather than a DreamFly one).
    pub fn is_checkpoint(dir: &Path) -> bool {
        dir.join("seq2seq.json").exists()
    }

    pub fn load(dir: &Path, vocab: Vocab) -> Result<Self, CheckpointError> {
        let js = dir.join("seq2seq.json");
        let meta: Seq2SeqMeta = read_json(&js)?;
        if meta.format != SEQ2SEQ_FORMAT {
            return Err(CheckpointError::Invalid {
                file: js,
                reason: format!("format {} (this build reads {SEQ2SEQ_FORMAT})", meta.format),
            });
        }
        meta.model.validate().map_err(|reason| CheckpointError::Invalid { file: js.clone(), reason })?;
        if meta.vocab_fingerprint != vocab.fingerprint() {
            return Err(CheckpointError::VocabMismatch {
                file: js,
                trained: meta.vocab_fingerprint,
                given: vocab.fingerprint(),
            });
        }
        let model = load_weights(&dir.join("seq2seq.safetensors"), |vb| Seq2Seq::new(vb, &meta.model))?;
        Ok(Seq2SeqPlanner { model, vocab, name: format!("seq2seq@{}", meta.step) })
    }

    fn cfg(&self) -> &Seq2SeqConfig {
        &self.model.cfg
    }
}

impl DecisionPolicy for Seq2SeqPlanner {
    fn model_id(&self) -> String {
        self.name.clone()
    }

    fn decide_batch(&self, batch: &[PolicyInput<'_>]) -> Result<Vec<Decision>, String> {
        let cfg = self.cfg();
        let words: Vec<Vec<u32>> = batch.iter().map(|b| self.vocab.encode(&b.request.instruction)).collect();
        let cells: Vec<Vec<f32>> = batch.iter().map(|b| cell_rows(b.routed)).collect();
        if let Some(b) = batch.iter().find(|b| b.routed.dim != cfg.router_dim) {
            return Err(format!("router gives {} features per cell; seq2seq expects {}", b.routed.dim, cfg.router_dim));
        }
        let rows: Vec<(&[u32], &[Action], &[f32])> = batch
            .iter()
            .zip(&words)
            .zip(&cells)
            .map(|((b, w), c)| (w.as_slice(), b.memory.executed(), c.as_slice()))
            .collect();
        let logits = inputs(cfg, &rows, &Device::Cpu)
            .and_then(|x| self.model.forward(&x))
            .and_then(|l| l.to_vec2::<f32>())
            .map_err(|e| format!("{}: {e}", self.name))?;
        Ok(logits
            .iter()
            .map(|l| {
                let best = (0..Action::COUNT).max_by(|&a, &b| l[a].total_cmp(&l[b])).unwrap_or(0);
                Decision::without_stop_head(vec![Action::ALL[best]])
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::seq2seq::train::Seq2SeqTrainConfig;
    use candle_core::DType;
    use candle_nn::{VarBuilder, VarMap};
    use dreamfly_cloud::policy::checkpoint::write_json;

    fn write_checkpoint(dir: &Path, cfg: &Seq2SeqConfig, fingerprint: u64) {
        let vm = VarMap::new();
        Seq2Seq::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu), cfg).unwrap();
        vm.save(dir.join("seq2seq.safetensors")).unwrap();
        let meta = Seq2SeqMeta {
            format: SEQ2SEQ_FORMAT,
            model: cfg.clone(),
            vocab_fingerprint: fingerprint,
            data_key: "test".into(),
            step: 3,
            train: Seq2SeqTrainConfig::tiny_preset(),
            losses: vec![],
            seconds: 0.0,
            recipe: None,
        };
        write_json(&dir.join("seq2seq.json"), &meta).unwrap();
    }

    #[test]
    fn a_checkpoint_loads_and_bad_ones_are_named() {
        let vocab = Vocab::build(["fly to the red tower and stop"], 1);
        let dir = tempfile::tempdir().unwrap();
        assert!(!Seq2SeqPlanner::is_checkpoint(dir.path()));
        write_checkpoint(dir.path(), &Seq2SeqConfig::tiny(vocab.len()), vocab.fingerprint());
        assert!(Seq2SeqPlanner::is_checkpoint(dir.path()));
        let p = Seq2SeqPlanner::load(dir.path(), vocab.clone()).unwrap();
        assert_eq!(p.model_id(), "seq2seq@3");

        write_checkpoint(dir.path(), &Seq2SeqConfig::tiny(vocab.len()), vocab.fingerprint() ^ 1);
        let e = Seq2SeqPlanner::load(dir.path(), vocab.clone()).err().unwrap().to_string();
        assert!(e.contains("vocabulary") && e.contains("seq2seq.json"), "{e}");

        // Weights of a wider model under this config: the shape mismatch is named.
        let wide = Seq2SeqConfig { hidden: 32, ..Seq2SeqConfig::tiny(vocab.len()) };
        write_checkpoint(dir.path(), &wide, vocab.fingerprint());
        let js = dir.path().join("seq2seq.json");
        let text = std::fs::read_to_string(&js).unwrap().replace("\"hidden\": 32", "\"hidden\": 16");
        std::fs::write(&js, text).unwrap();
        let e = Seq2SeqPlanner::load(dir.path(), vocab.clone()).err().unwrap().to_string();
        assert!(e.contains("seq2seq.safetensors") && e.contains("shape"), "{e}");

        let text = std::fs::read_to_string(&js).unwrap().replace("\"history\": 4", "\"history\": 400");
        std::fs::write(&js, text).unwrap();
        let e = Seq2SeqPlanner::load(dir.path(), vocab).err().unwrap().to_string();
        assert!(e.contains("history 400"), "{e}");
    }
}
