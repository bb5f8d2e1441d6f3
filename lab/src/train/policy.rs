//! Training: the policy with L_act on cached prefix memories, then LiteStop alone on the
//! frozen policy's H^(0).

use super::data::StepCache;
use super::loss::stop_loss;
use super::loss::{l_act, slot_weights};
use super::routes::{Route, check_routes, route_loss};
use crate::train::init::SeededVarMap;
use candle_core::{DType, Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarMap};
use dreamfly_cloud::policy::checkpoint::{
    CheckpointError, LITESTOP_FORMAT, LiteStopMeta, POLICY_FORMAT, Parent, PolicyMeta, write_json,
};
use dreamfly_cloud::policy::features::{Context, Rows, context_words, inputs, layout, tokens};
use dreamfly_cloud::policy::litestop::{LiteStop, LiteStopConfig};
use dreamfly_cloud::policy::model::{Config, DreamFlyPolicy};
use dreamfly_cloud::policy::sampler::SamplerConfig;
use dreamfly_proto::Action;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyTrainConfig {
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub weight_decay: f64,
    /// Linear warm-up steps, then cosine decay to 10 % of `lr`.
    pub warmup: usize,
    pub seed: u64,
    /// β_car of the CAR kernel and γ of the horizon decay.
    pub beta_car: f64,
    pub gamma: f64,
    pub checkpoint_every: usize,
    /// Each batch is drawn from a window of this many decision steps of similar instruction
    /// length (0: uniformly from all), so it pads to little more than its own length.
    #[serde(default)]
    pub length_window: usize,
    /// Whole routes per step whose reader loss (`lab train reader`'s) is added to L_act, so a
    /// policy started from the reader keeps reading while it learns to see; 0 = none.
    #[serde(default)]
    pub rehearse: usize,
}

impl PolicyTrainConfig {
    /// The shipped checkpoint (sized for two CPU cores; see docs/results.md for its time).
    pub fn default_preset() -> Self {
        PolicyTrainConfig {
            steps: 2500,
            batch: 32,
            lr: 1e-3,
            weight_decay: 0.01,
            warmup: 100,
            seed: 7,
            beta_car: 0.1,
            gamma: 0.7,
            checkpoint_every: 250,
            length_window: 4096,
            rehearse: 0,
        }
    }

    /// `lab train reader`: 32 whole routes (about 1160 decisions) per step, from windows of similar
    /// length; β_car and γ are unused (every action is supervised alike).
    pub fn reader_preset() -> Self {
        PolicyTrainConfig { steps: 4000, length_window: 512, ..Self::default_preset() }
    }

    /// Seconds; for tests.
    pub fn tiny_preset() -> Self {
        PolicyTrainConfig { steps: 20, batch: 4, warmup: 2, checkpoint_every: 10, ..Self::default_preset() }
    }

    fn lr_at(&self, step: usize) -> f64 {
        if step < self.warmup {
            return self.lr * (step + 1) as f64 / self.warmup as f64;
        }
        let p = (step - self.warmup) as f64 / (self.steps.saturating_sub(self.warmup)).max(1) as f64;
        self.lr * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * p.min(1.0)).cos()))
    }
}

#[derive(Debug, Clone, Copy)]
pub struct Progress {
    pub step: usize,
    pub steps: usize,
    pub loss: f32,
    pub samples_per_s: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error("{0}")]
    Invalid(String),
}

/// One batch of decision steps: inputs, all-mask tokens, targets and slot weights.
fn batch_tensors(
    cfg: &Config,
    cache: &StepCache,
    idx: &[usize],
    beta: f64,
    gamma: f64,
    dev: &Device,
) -> candle_core::Result<(dreamfly_cloud::policy::model::Inputs, dreamfly_cloud::policy::model::Tokens, Tensor, Tensor)>
{
    let vocab = cfg.vocab();
    let mut rows: Vec<Rows> = Vec::with_capacity(idx.len());
    let mut words = Vec::with_capacity(idx.len());
    let mut targets = Vec::with_capacity(idx.len() * cfg.k);
    let mut weights = Vec::with_capacity(idx.len() * cfg.k);
    for &i in idx {
        let (ep, t, r) = cache.step(i);
        // The executed actions before t (the expert's own on an expert episode).
        let w = context_words(cfg, &ep.words, &ep.clauses, &ep.actions[..t])
            .map_err(candle_core::Error::msg)?
            .with_text(ep.text.clone());
        let layout = layout(cfg, &w.tokens);
        let (labels, at) = ep.labels_at(t);
        let (tg, wt) = slot_weights(&layout, &vocab, labels, at, beta, gamma);
        targets.extend(tg);
        weights.extend(wt);
        rows.push(r);
        words.push(w);
    }
    let masked = vec![vec![None; cfg.k]; idx.len()];
    let x = inputs(cfg, &rows, dev)?;
    let word_refs: Vec<&Context> = words.iter().collect();
    let tk = tokens(cfg, &word_refs, &masked, dev)?;
    let n = targets.len();
    Ok((x, tk, Tensor::from_vec(targets, n, dev)?, Tensor::from_vec(weights, n, dev)?))
}

/// A batch of step indices: uniform over all steps, or from a random window of `window`
/// consecutive steps of `by_length` (steps sorted by instruction length).
fn batch_indices(by_length: &[usize], window: usize, batch: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
    let n = by_length.len();
    let (start, span) = if window == 0 || window >= n { (0, n) } else { (rng.random_range(0..=n - window), window) };
    (0..batch).map(|_| by_length[start + rng.random_range(0..span)]).collect()
}

/// Where a training run's weights start.
#[derive(Debug, Clone, PartialEq)]
pub enum Start {
    /// Freshly initialised.
    Fresh,
    /// The checkpoint in `out`, trained on the same data, continued to `steps`.
    Resume,
    /// Another checkpoint's weights (same model config), a new schedule from step 0 on this
    /// data: fine-tuning, e.g. on corrected (DAgger) data.
    From(PathBuf),
}

fn read_meta(dir: &Path) -> Result<PolicyMeta, TrainError> {
    let file = dir.join("policy.json");
    let text = std::fs::read_to_string(&file).map_err(|e| TrainError::Invalid(format!("{}: {e}", file.display())))?;
    serde_json::from_str(&text).map_err(|e| TrainError::Invalid(format!("{}: {e}", file.display())))
}

/// Trains (or resumes) the policy into `out`; checkpoints every `checkpoint_every` steps.
/// `routes` are what `tc.rehearse` draws its whole routes from.
#[allow(clippy::too_many_arguments)]
pub fn train_policy(
    cache: &StepCache,
    routes: &[Route],
    model_cfg: &Config,
    tc: &PolicyTrainConfig,
    vocab_fingerprint: u64,
    out: &Path,
    start: &Start,
    progress: &mut dyn FnMut(Progress),
) -> Result<PolicyMeta, TrainError> {
    model_cfg.validate().map_err(TrainError::Invalid)?;
    cache.check(model_cfg).map_err(TrainError::Invalid)?;
    if cache.is_empty() || tc.batch == 0 {
        return Err(TrainError::Invalid("no training steps (empty cache or batch 0)".into()));
    }
    if tc.rehearse > 0 {
        check_routes(model_cfg, routes).map_err(TrainError::Invalid)?;
    }
    let (varmap, model, mut meta) = prepare(model_cfg, tc, vocab_fingerprint, cache.key(), out, start)?;
    let lengths: Vec<usize> = (0..cache.len()).map(|i| cache.step(i).0.words.len()).collect();
    let dev = Device::Cpu;
    optimise(&varmap, &mut meta, tc, &lengths, out, progress, &mut |step, idx| {
        let (x, tk, targets, w) = batch_tensors(model_cfg, cache, idx, tc.beta_car, tc.gamma, &dev)?;
        let ctx = model.encode_context(&x)?;
        let loss = l_act(&model.forward(&ctx, &tk)?, &targets, &w)?;
        if tc.rehearse == 0 {
            return Ok(loss);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(!tc.seed ^ (step as u64).wrapping_mul(0x2545_f491_4f6c_dd1d));
        let picked: Vec<&Route> = (0..tc.rehearse).map(|_| &routes[rng.random_range(0..routes.len())]).collect();
        loss + route_loss(&model, &picked)?
    })?;
    Ok(meta)
}

/// A run's model and metadata, its weights fresh, resumed from `out` or taken from another
/// checkpoint as `start` says.
pub(super) fn prepare(
    model_cfg: &Config,
    tc: &PolicyTrainConfig,
    vocab_fingerprint: u64,
    data_key: &str,
    out: &Path,
    start: &Start,
) -> Result<(VarMap, DreamFlyPolicy, PolicyMeta), TrainError> {
    let dev = Device::Cpu;
    let mut varmap = VarMap::new();
    let model = DreamFlyPolicy::new(SeededVarMap::builder(&varmap, tc.seed, DType::F32, &dev), model_cfg)?;
    let weights = out.join("policy.safetensors");
    let mut meta = PolicyMeta {
        format: POLICY_FORMAT,
        model: model_cfg.clone(),
        sampler: SamplerConfig::default(),
        vocab_fingerprint,
        data_key: data_key.to_string(),
        step: 0,
        train: serde_json::to_value(tc).map_err(|e| TrainError::Invalid(e.to_string()))?,
        losses: Vec::new(),
        seconds: 0.0,
        parent: None,
        recipe: None,
    };
    match start {
        Start::Resume if weights.exists() => {
            let old = read_meta(out)?;
            if old.model != *model_cfg || old.data_key != meta.data_key {
                return Err(TrainError::Invalid(
                    "cannot resume: the checkpoint has another model config or data".into(),
                ));
            }
            // The batches depend on (seed, step): another seed would not continue the same run.
            let old_seed = old.train.get("seed").and_then(serde_json::Value::as_u64);
            if let Some(seed) = old_seed.filter(|&s| s != tc.seed) {
                let now = tc.seed;
                return Err(TrainError::Invalid(format!(
                    "cannot resume: the checkpoint was trained with seed {seed}, this run has seed {now}; \
                     pass --seed {seed}"
                )));
            }
            varmap.load(&weights)?;
            meta.step = old.step;
            meta.losses = old.losses;
            meta.seconds = old.seconds;
            meta.parent = old.parent;
        }
        Start::From(dir) => {
            let old = read_meta(dir)?;
            if !model_cfg.can_start_from(&old.model) {
                return Err(TrainError::Invalid(format!(
                    "cannot start from {}: it has another model config",
                    dir.display()
                )));
            }
            if old.vocab_fingerprint != vocab_fingerprint {
                return Err(TrainError::Invalid(format!(
                    "cannot start from {}: trained on another vocabulary",
                    dir.display()
                )));
            }
            load_start(&varmap, &dir.join("policy.safetensors"))?;
            meta.parent = Some(Parent {
                dir: dir.display().to_string(),
                data_key: old.data_key,
                step: old.step,
                seconds: old.seconds,
                train: old.train,
                parent: old.parent.map(Box::new),
            });
        }
        Start::Fresh | Start::Resume => {}
    }
    Ok((varmap, model, meta))
}

/// Loads the weights of `path` into `varmap` by name, for a model that `can_start_from` the
/// checkpoint's: a position table of another length (another K) gives its common rows and the
/// rest keep their fresh values; tensors that the model does not have (the memory adapter of
/// the w/o-memory ablation) are not read.
fn load_start(varmap: &VarMap, path: &Path) -> Result<(), TrainError> {
    let saved = candle_core::safetensors::load(path, &Device::Cpu)?;
    let vars = varmap.data().lock().map_err(|_| TrainError::Invalid("the variable map is poisoned".into()))?;
    for (name, var) in vars.iter() {
        let Some(value) = saved.get(name) else {
            return Err(TrainError::Invalid(format!("{}: no tensor {name}", path.display())));
        };
        let (have, want) = (value.dims(), var.dims());
        if have == want {
            var.set(value)?;
        } else if name == "positions.weight" && have[1..] == want[1..] {
            let common = have[0].min(want[0]);
            let mut rows = vec![value.narrow(0, 0, common)?];
            if want[0] > common {
                rows.push(var.narrow(0, common, want[0] - common)?);
            }
            var.set(&Tensor::cat(&rows, 0)?)?;
        } else {
            return Err(TrainError::Invalid(format!(
                "{}: {name} has shape {have:?}, the model needs {want:?}",
                path.display()
            )));
        }
    }
    Ok(())
}

/// AdamW on `loss_of` (a step's loss from the indices of its items, drawn by `lengths` as
/// `length_window` says) from `meta.step` to `tc.steps`, with the logged losses and the
/// checkpoints (weights and metadata) in `out`.
pub(super) fn optimise(
    varmap: &VarMap,
    meta: &mut PolicyMeta,
    tc: &PolicyTrainConfig,
    lengths: &[usize],
    out: &Path,
    progress: &mut dyn FnMut(Progress),
    loss_of: &mut dyn FnMut(usize, &[usize]) -> candle_core::Result<Tensor>,
) -> Result<(), TrainError> {
    // AdamW's moments are not checkpointed (candle keeps them private): a resumed run
    // restarts them, which the warm-up-free late phase of the schedule tolerates.
    let mut opt =
        AdamW::new(varmap.all_vars(), ParamsAdamW { lr: tc.lr, weight_decay: tc.weight_decay, ..Default::default() })?;
    std::fs::create_dir_all(out).map_err(|e| TrainError::Invalid(format!("{}: {e}", out.display())))?;
    let weights = out.join("policy.safetensors");
    let started = Instant::now();
    let base_seconds = meta.seconds;
    let mut window = (0.0f64, 0usize);
    let mut t_window = Instant::now();
    let save = |meta: &mut PolicyMeta| -> Result<(), TrainError> {
        meta.seconds = base_seconds + started.elapsed().as_secs_f64();
        varmap.save(&weights)?;
        write_json(&out.join("policy.json"), meta)?;
        Ok(())
    };
    let mut by_length: Vec<usize> = (0..lengths.len()).collect();
    by_length.sort_by_key(|&i| (lengths[i], i));
    while meta.step < tc.steps {
        let step = meta.step;
        // The batch depends only on (seed, step): a resumed run sees the same data.
        let mut rng = ChaCha8Rng::seed_from_u64(tc.seed ^ (step as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15));
        let idx = batch_indices(&by_length, tc.length_window, tc.batch, &mut rng);
        let loss = loss_of(step, &idx)?;
        opt.set_learning_rate(tc.lr_at(step));
        opt.backward_step(&loss)?;
        let l = loss.to_scalar::<f32>()?;
        window.0 += l as f64;
        window.1 += 1;
        meta.step += 1;
        let sps = tc.batch as f64 / t_window.elapsed().as_secs_f64().max(1e-9);
        t_window = Instant::now();
        progress(Progress { step: meta.step, steps: tc.steps, loss: l, samples_per_s: sps });
        if meta.step.is_multiple_of(25) || meta.step == tc.steps {
            meta.losses.push((meta.step, (window.0 / window.1.max(1) as f64) as f32));
            window = (0.0, 0);
        }
        if meta.step.is_multiple_of(tc.checkpoint_every.max(1)) || meta.step == tc.steps {
            save(meta)?;
        }
    }
    Ok(())
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LiteStopTrainConfig {
    /// Decision steps drawn (uniformly, so the Stop rate stays the data's) for H^(0).
    pub samples: usize,
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub hidden: usize,
    pub lambda_pos: f64,
    pub seed: u64,
}

impl LiteStopTrainConfig {
    pub fn default_preset() -> Self {
        LiteStopTrainConfig {
            samples: 12_000,
            steps: 1500,
            batch: 256,
            lr: 1e-3,
            hidden: 64,
            lambda_pos: 4.0,
            seed: 11,
        }
    }

    pub fn tiny_preset() -> Self {
        LiteStopTrainConfig { samples: 32, steps: 20, batch: 16, ..Self::default_preset() }
    }
}

/// H^(0) (n, K·|A|) for the given steps, from single all-mask forwards of the frozen policy.
pub fn all_mask_logits(model: &DreamFlyPolicy, cache: &StepCache, idx: &[usize]) -> candle_core::Result<Vec<Vec<f32>>> {
    let cfg = &model.cfg;
    let dev = Device::Cpu;
    let range = cfg.vocab().action_range();
    let mut out = Vec::with_capacity(idx.len());
    for chunk in idx.chunks(64) {
        let (x, tk, _, _) = batch_tensors(cfg, cache, chunk, 0.1, 1.0, &dev)?;
        let logits = model.forward(&model.encode_context(&x)?, &tk)?; // (b, K, |V|)
        let h = logits.narrow(2, range.start, Action::COUNT)?.flatten_from(1)?; // (b, K·|A|)
        out.extend(h.to_vec2::<f32>()?);
    }
    Ok(out)
}

/// Trains LiteStop on the frozen policy; η is chosen afterwards on the calibration split.
pub fn train_litestop(
    model: &DreamFlyPolicy,
    cache: &StepCache,
    tc: &LiteStopTrainConfig,
    progress: &mut dyn FnMut(Progress),
) -> Result<(VarMap, LiteStop, LiteStopMeta), TrainError> {
    if cache.is_empty() {
        return Err(TrainError::Invalid("empty cache".into()));
    }
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(tc.seed);
    let idx: Vec<usize> = (0..tc.samples.min(cache.len()).max(1)).map(|_| rng.random_range(0..cache.len())).collect();
    let h0 = all_mask_logits(model, cache, &idx)?;
    let labels: Vec<f32> = idx
        .iter()
        .map(|&i| {
            let (ep, t, _) = cache.step(i);
            // y = 1[a*_t = Stop]: a Stop later in the chunk or in the padding does not count.
            if ep.expert_action(t) == Action::Stop { 1.0 } else { 0.0 }
        })
        .collect();
    let width = model.cfg.k * Action::COUNT;
    let cfg = LiteStopConfig { input: width, hidden: tc.hidden };
    let varmap = VarMap::new();
    let head = LiteStop::new(SeededVarMap::builder(&varmap, tc.seed, DType::F32, &dev), &cfg)?;
    let mut opt = AdamW::new(varmap.all_vars(), ParamsAdamW { lr: tc.lr, weight_decay: 1e-4, ..Default::default() })?;
    let t0 = Instant::now();
    for step in 0..tc.steps {
        let pick: Vec<usize> = (0..tc.batch).map(|_| rng.random_range(0..h0.len())).collect();
        let x: Vec<f32> = pick.iter().flat_map(|&i| h0[i].iter().copied()).collect();
        let y: Vec<f32> = pick.iter().map(|&i| labels[i]).collect();
        let x = Tensor::from_vec(x, (pick.len(), width), &dev)?;
        let y = Tensor::from_vec(y, pick.len(), &dev)?;
        let loss = stop_loss(&head.forward(&x)?, &y, tc.lambda_pos)?;
        opt.backward_step(&loss)?;
        let sps = ((step + 1) * tc.batch) as f64 / t0.elapsed().as_secs_f64().max(1e-9);
        progress(Progress { step: step + 1, steps: tc.steps, loss: loss.to_scalar::<f32>()?, samples_per_s: sps });
    }
    let meta = LiteStopMeta {
        format: LITESTOP_FORMAT,
        config: cfg,
        threshold: 0.5,
        step: tc.steps,
        lambda_pos: tc.lambda_pos,
        seed: Some(tc.seed),
        calibration: serde_json::Value::Null,
        recipe: None,
    };
    Ok((varmap, head, meta))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_length_window_keeps_a_batch_among_neighbours() {
        let by_length: Vec<usize> = (0..1000).rev().collect();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for _ in 0..50 {
            let idx = batch_indices(&by_length, 64, 32, &mut rng);
            let (lo, hi) = (idx.iter().min().unwrap(), idx.iter().max().unwrap());
            assert!(hi - lo < 64, "{lo}..{hi}");
        }
        let all = batch_indices(&by_length, 0, 2000, &mut rng);
        assert!(all.iter().max().unwrap() - all.iter().min().unwrap() > 900, "window 0 draws from everything");
        assert_eq!(batch_indices(&by_length, 5000, 3, &mut rng).len(), 3, "a window past the end is all steps");
    }
}
