//! Seq2Seq training: cross-entropy on the expert's action at each cached decision step, the
//! expert's earlier actions standing for the executed ones; checkpoints as safetensors + JSON.

use super::model::{Seq2Seq, Seq2SeqConfig, Seq2SeqInputs};
use crate::train::data::StepCache;
use crate::train::init::SeededVarMap;
use crate::train::policy::{Progress, TrainError};
use candle_core::{DType, Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarMap};
use dreamfly_cloud::policy::checkpoint::{CheckpointError, write_json};
use dreamfly_cloud::text::PAD;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Seq2SeqTrainConfig {
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub weight_decay: f64,
    pub seed: u64,
}

impl Seq2SeqTrainConfig {
    pub fn default_preset() -> Self {
        Seq2SeqTrainConfig { steps: 1500, batch: 64, lr: 1e-3, weight_decay: 0.01, seed: 5 }
    }

    pub fn tiny_preset() -> Self {
        Seq2SeqTrainConfig { steps: 10, batch: 4, ..Self::default_preset() }
    }
}

/// The format of `seq2seq.json` this build reads and writes.
pub const SEQ2SEQ_FORMAT: u32 = 1;

/// A Seq2Seq checkpoint's metadata, beside its weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Seq2SeqMeta {
    pub format: u32,
    pub model: Seq2SeqConfig,
    pub vocab_fingerprint: u64,
    pub data_key: String,
    pub step: usize,
    pub train: Seq2SeqTrainConfig,
    /// (step, mean cross-entropy over the logging window).
    pub losses: Vec<(usize, f32)>,
    pub seconds: f64,
    /// The recipe file that built this checkpoint (`dreamfly lab train --recipe`), if one did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recipe: Option<String>,
}

/// A batch from (words, executed actions, cells) per decision.
pub fn inputs(
    cfg: &Seq2SeqConfig,
    batch: &[(&[u32], &[dreamfly_proto::Action], &[f32])],
    dev: &Device,
) -> candle_core::Result<Seq2SeqInputs> {
    let b = batch.len();
    let n = batch.iter().map(|(w, _, _)| w.len()).max().unwrap_or(0).max(1);
    let (mut words, mut mask, mut actions, mut frame) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (w, executed, cells) in batch {
        if w.len() > cfg.max_text {
            candle_core::bail!("instruction of {} tokens is longer than max_text {}", w.len(), cfg.max_text);
        }
        words.extend_from_slice(w);
        words.extend(std::iter::repeat_n(PAD, n - w.len()));
        mask.extend((0..n).map(|i| if i < w.len() { 1f32 } else { 0.0 }));
        actions.extend(cfg.action_ids(executed));
        frame.extend(cfg.frame_features(cells).map_err(candle_core::Error::msg)?);
    }
    Ok(Seq2SeqInputs {
        words: Tensor::from_vec(words, (b, n), dev)?,
        word_mask: Tensor::from_vec(mask, (b, n), dev)?,
        actions: Tensor::from_vec(actions, (b, cfg.history + 1), dev)?,
        frame: Tensor::from_vec(frame, (b, cfg.frame_width()), dev)?,
    })
}

/// Trains Seq2Seq into `out` (`seq2seq.safetensors` + `seq2seq.json`).
pub fn train_seq2seq(
    cache: &StepCache,
    cfg: &Seq2SeqConfig,
    tc: &Seq2SeqTrainConfig,
    vocab_fingerprint: u64,
    out: &Path,
    progress: &mut dyn FnMut(Progress),
) -> Result<Seq2SeqMeta, TrainError> {
    cfg.validate().map_err(TrainError::Invalid)?;
    if cache.is_empty() || tc.batch == 0 {
        return Err(TrainError::Invalid("no training steps (empty cache or batch 0)".into()));
    }
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let model = Seq2Seq::new(SeededVarMap::builder(&varmap, tc.seed, DType::F32, &dev), cfg)?;
    let mut opt =
        AdamW::new(varmap.all_vars(), ParamsAdamW { lr: tc.lr, weight_decay: tc.weight_decay, ..Default::default() })?;
    std::fs::create_dir_all(out).map_err(|e| TrainError::Invalid(format!("{}: {e}", out.display())))?;
    let mut meta = Seq2SeqMeta {
        format: SEQ2SEQ_FORMAT,
        model: cfg.clone(),
        vocab_fingerprint,
        data_key: cache.key().to_string(),
        step: 0,
        train: tc.clone(),
        losses: Vec::new(),
        seconds: 0.0,
        recipe: None,
    };
    let started = Instant::now();
    let mut rng = ChaCha8Rng::seed_from_u64(tc.seed);
    let mut window = (0.0f64, 0usize);
    while meta.step < tc.steps {
        let t0 = Instant::now();
        let idx: Vec<usize> = (0..tc.batch).map(|_| rng.random_range(0..cache.len())).collect();
        let steps: Vec<_> = idx.iter().map(|&i| cache.step(i)).collect();
        let rows: Vec<(&[u32], &[dreamfly_proto::Action], &[f32])> =
            steps.iter().map(|(ep, t, r)| (ep.words.as_slice(), &ep.actions[..*t], r.cells)).collect();
        let targets: Vec<u32> = steps.iter().map(|(ep, t, _)| ep.expert_action(*t).id() as u32).collect();
        let logits = model.forward(&inputs(cfg, &rows, &dev)?)?;
        let loss = candle_nn::loss::cross_entropy(&logits, &Tensor::from_vec(targets, tc.batch, &dev)?)?;
        opt.backward_step(&loss)?;
        let l = loss.to_scalar::<f32>()?;
        window = (window.0 + l as f64, window.1 + 1);
        meta.step += 1;
        let sps = tc.batch as f64 / t0.elapsed().as_secs_f64().max(1e-9);
        progress(Progress { step: meta.step, steps: tc.steps, loss: l, samples_per_s: sps });
        if meta.step.is_multiple_of(25) || meta.step == tc.steps {
            meta.losses.push((meta.step, (window.0 / window.1.max(1) as f64) as f32));
            window = (0.0, 0);
        }
    }
    meta.seconds = started.elapsed().as_secs_f64();
    varmap.save(out.join("seq2seq.safetensors")).map_err(TrainError::Candle)?;
    write_json(&out.join("seq2seq.json"), &meta).map_err(|e: CheckpointError| TrainError::Checkpoint(e))?;
    Ok(meta)
}
