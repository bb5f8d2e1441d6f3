//! The DreamFly decision for a batch of UAVs: one context encoding, the origin sampler over
//! shared forwards, LiteStop on H^(0), termination = LiteStop ∨ â⁰ = Stop.

use super::checkpoint::{CheckpointError, load_litestop, load_policy, text_reader};
use super::features::{Context, OwnedRows, Rows, context_of, context_tokens, inputs, slot_ids};
use super::litestop::{LiteStop, sigmoid};
use super::model::{DreamFlyPolicy, PrefixCache};
use super::sampler::{ActionLogits, SamplerConfig, sample};
use crate::rng::decision_rng;
use crate::serve::service::{Decision, DecisionPolicy, PolicyInput};
use crate::text::Vocab;
use crate::text::reader::TextReader;
use candle_core::{Device, Tensor};
use dreamfly_proto::{Action, Termination};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

/// The trained policy behind `DecisionPolicy`: model, LiteStop, sampler and its text path
/// (vocabulary or text encoder), with counters of the work it has done.
pub struct DreamFlyPlanner {
    /// The policy network.
    pub model: DreamFlyPolicy,
    /// LiteStop and its η; `None` runs the policy's own Stop only ("w/o LiteStop").
    pub litestop: Option<(LiteStop, f32)>,
    /// The origin sampler's settings (from `policy.json` when loaded).
    pub sampler: SamplerConfig,
    /// How instructions are read (the encoder's cache inside).
    pub text: TextReader,
    /// Seed of every decision's generator (`decision_rng`); 0 unless set.
    pub seed: u64,
    /// The model id replies carry (`dreamfly@<step>` when loaded).
    pub name: String,
    forwards: AtomicU64,
    decisions: AtomicU64,
    calls: AtomicU64,
}

/// Work done since load: network forwards, decisions, and policy calls (batches).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Counters {
    /// Network forwards run (a batched forward counts once).
    pub forwards: u64,
    /// Decisions planned.
    pub decisions: u64,
    /// Policy calls, one per batch.
    pub calls: u64,
}

/// One decision's raw output.
#[derive(Debug, Clone, PartialEq)]
pub struct Planned {
    /// The K sampled actions.
    pub chunk: Vec<Action>,
    /// H^(0), K × |A|.
    pub h0: Vec<f32>,
    /// LiteStop's stop probability σ(ℓ); `None` without LiteStop.
    pub p_stop: Option<f32>,
}

impl DreamFlyPlanner {
    /// Loads `dir` (policy + LiteStop if present) for the router's vocabulary; a policy that
    /// reads the text encoder finds it in `text_encoder` (`text::encoder::DEFAULT_DIR`).
    pub fn load(dir: &Path, vocab: Vocab, text_encoder: &Path) -> Result<Self, CheckpointError> {
        let (model, meta) = load_policy(dir, vocab.fingerprint())?;
        let litestop = load_litestop(dir, meta.model.k)?.map(|(h, m)| (h, m.threshold));
        let text = text_reader(&meta.model.text, vocab, text_encoder)?;
        Ok(DreamFlyPlanner::new(model, litestop, meta.sampler, text, format!("dreamfly@{}", meta.step)))
    }

    /// A planner over a built model; seed 0 and zeroed counters.
    pub fn new(
        model: DreamFlyPolicy,
        litestop: Option<(LiteStop, f32)>,
        sampler: SamplerConfig,
        text: TextReader,
        name: String,
    ) -> Self {
        DreamFlyPlanner {
            model,
            litestop,
            sampler,
            text,
            seed: 0,
            name,
            forwards: AtomicU64::new(0),
            decisions: AtomicU64::new(0),
            calls: AtomicU64::new(0),
        }
    }

    /// The counters now.
    pub fn counters(&self) -> Counters {
        Counters {
            forwards: self.forwards.load(Ordering::Relaxed),
            decisions: self.decisions.load(Ordering::Relaxed),
            calls: self.calls.load(Ordering::Relaxed),
        }
    }

    /// Plans a batch: `rngs[i]` drives decision i only; decision i's first action is none of
    /// `forbid_first[i]` (the moves the edge's envelope vetoed at this step).
    pub fn plan(
        &self,
        rows: &[Rows<'_>],
        words: &[&Context],
        rngs: &mut [rand_chacha::ChaCha8Rng],
        forbid_first: &[&[Action]],
    ) -> candle_core::Result<(Vec<Planned>, f32)> {
        let cfg = &self.model.cfg;
        let dev = Device::Cpu;
        let ctx = self.model.encode_context(&inputs(cfg, rows, &dev)?)?;
        let range = cfg.vocab().action_range();
        let all = rows.len();
        let subset = |which: &[usize]| {
            Tensor::from_vec(which.iter().map(|&i| i as u32).collect::<Vec<u32>>(), which.len(), &dev)
        };
        // Suppressing every logit outside χ(A) before sampling = sampling from this slice.
        let action_slice = |logits: Tensor| -> candle_core::Result<ActionLogits> {
            let acts = logits.narrow(2, range.start, Action::COUNT)?.to_vec3::<f32>()?;
            Ok(acts
                .into_iter()
                .map(|slots| {
                    slots.into_iter().map(|v| std::array::from_fn(|a| v.get(a).copied().unwrap_or(f32::MIN))).collect()
                })
                .collect())
        };
        // The context never attends to the slots, so its keys and values are computed once
        // (row by row, at each instruction's own length: padding every row to the longest
        // would cost more than the batch saves) and each denoising step runs only the slots.
        let caches = (0..all)
            .map(|i| {
                let t = context_tokens(cfg, &words[i..i + 1], &dev)?;
                self.model.encode_prefix(&ctx.narrow(0, i, 1)?, &t)
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        let cache = PrefixCache::stack(&caches)?;
        let sampled =
            sample(&self.sampler, cfg.k, rngs, forbid_first, |which, states| -> candle_core::Result<ActionLogits> {
                let ids = slot_ids(cfg, states, &dev)?;
                let logits = if which.len() == all {
                    self.model.forward_slots(&cache, &ids)?
                } else {
                    self.model.forward_slots(&cache.select(&subset(which)?)?, &ids)?
                };
                action_slice(logits)
            })?;
        self.forwards.fetch_add(sampled.forwards as u64, Ordering::Relaxed);
        self.decisions.fetch_add(rows.len() as u64, Ordering::Relaxed);
        self.calls.fetch_add(1, Ordering::Relaxed);
        // LiteStop runs after the whole chunk is generated, on the kept all-mask logits.
        let t = Instant::now();
        let p_stop = match &self.litestop {
            Some((head, _)) => {
                let n = sampled.h0.len();
                let flat: Vec<f32> = sampled.h0.iter().flatten().copied().collect();
                let x = Tensor::from_vec(flat, (n, cfg.k * Action::COUNT), &dev)?;
                head.forward(&x)?.to_vec1::<f32>()?.into_iter().map(|l| Some(sigmoid(l))).collect()
            }
            None => vec![None; sampled.h0.len()],
        };
        let litestop_ms = if self.litestop.is_some() { t.elapsed().as_secs_f32() * 1e3 } else { 0.0 };
        let planned = sampled
            .chunks
            .into_iter()
            .zip(sampled.h0)
            .zip(p_stop)
            .map(|((chunk, h0), p_stop)| Planned { chunk, h0, p_stop })
            .collect();
        Ok((planned, litestop_ms))
    }
}

impl DecisionPolicy for DreamFlyPlanner {
    fn model_id(&self) -> String {
        self.name.clone()
    }

    fn decide_batch(&self, batch: &[PolicyInput<'_>]) -> Result<Vec<Decision>, String> {
        let cfg = &self.model.cfg;
        let owned: Vec<OwnedRows> = batch
            .iter()
            .map(|b| {
                OwnedRows::build(cfg, &b.image.pixels, b.image.width, b.image.height, b.routed, &b.memory.tensor())
            })
            .collect::<Result<_, _>>()?;
        let words: Vec<Context> = batch
            .iter()
            .map(|b| {
                let read = self.text.read(&b.request.instruction).map_err(|e| e.to_string())?;
                context_of(cfg, &read, b.memory.executed())
            })
            .collect::<Result<_, _>>()?;
        let rows: Vec<Rows> = owned.iter().map(OwnedRows::as_rows).collect();
        let word_refs: Vec<&Context> = words.iter().collect();
        let mut rngs: Vec<_> = batch.iter().map(|b| decision_rng(self.seed, b.request)).collect();
        let vetoed: Vec<&[Action]> = batch.iter().map(|b| b.request.vetoed.as_slice()).collect();
        let (planned, litestop_ms) = self.plan(&rows, &word_refs, &mut rngs, &vetoed).map_err(|e| e.to_string())?;
        let threshold = self.litestop.as_ref().map_or(1.0, |(_, eta)| *eta);
        Ok(planned
            .into_iter()
            .map(|p| {
                let stop_by_litestop = p.p_stop.is_some_and(|ps| ps >= threshold);
                let termination = if stop_by_litestop {
                    Termination::LiteStop
                } else if p.chunk[0] == Action::Stop {
                    Termination::ActionStop
                } else {
                    Termination::None
                };
                Decision { chunk: p.chunk, p_stop: p.p_stop.unwrap_or(0.0), threshold, termination, litestop_ms }
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::memory::{RouterOutput, SlotTensor};
    use crate::policy::features::context_words;
    use crate::policy::test_model::{config, write_checkpoint};
    use crate::text::Vocab;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn observation(seed: u64, cfg: &crate::policy::Config) -> OwnedRows {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let grid = 8;
        let routed = RouterOutput {
            grid,
            dim: cfg.router_dim,
            features: (0..grid * grid * cfg.router_dim).map(|_| rng.random_range(-0.2f32..0.2)).collect(),
            relevance: (0..grid * grid).map(|_| rng.random::<f32>()).collect(),
            regions: vec![],
        };
        let mut valid = vec![0f32; cfg.slots];
        valid[2] = 1.0;
        let memory = SlotTensor {
            slots: cfg.slots,
            width: cfg.slot_width(),
            rows: (0..cfg.slots * cfg.slot_width()).map(|_| rng.random_range(-0.2f32..0.2)).collect(),
            valid,
        };
        let rgb: Vec<u8> = (0..128 * 128 * 3).map(|_| rng.random()).collect();
        OwnedRows::build(cfg, &rgb, 128, 128, &routed, &memory).unwrap()
    }

    fn planner() -> DreamFlyPlanner {
        let vocab = Vocab::build(["fly to the red tower and stop"], 1);
        let dir = tempfile::tempdir().unwrap();
        write_checkpoint(dir.path(), &config(vocab.len()), vocab.fingerprint(), 5);
        DreamFlyPlanner::load(dir.path(), vocab, Path::new("no-encoder")).unwrap()
    }

    #[test]
    fn a_fixed_seed_gives_the_same_chunk_every_run_and_in_any_batch() {
        let p = planner();
        let cfg = p.model.cfg.clone();
        let (a, b) = (observation(1, &cfg), observation(2, &cfg));
        let words_a = context_words(&cfg, &[4, 5, 6], &[1, 1, 2], &[Action::Up, Action::TurnRight]).unwrap();
        let words_b = context_words(&cfg, &[4, 7, 8, 9, 2, 3], &[1, 1, 1, 1, 1, 1], &[]).unwrap();
        let run = |rows: &[Rows], words: &[&Context], seeds: &[u64]| {
            let mut rngs: Vec<ChaCha8Rng> = seeds.iter().map(|&s| ChaCha8Rng::seed_from_u64(s)).collect();
            p.plan(rows, words, &mut rngs, &[]).unwrap().0
        };
        let alone = run(&[a.as_rows()], &[&words_a], &[9]);
        assert_eq!(alone, run(&[a.as_rows()], &[&words_a], &[9]), "same seed, same chunk");
        let together = run(&[b.as_rows(), a.as_rows()], &[&words_b, &words_a], &[3, 9]);
        assert_eq!(together[1].chunk, alone[0].chunk, "a batch mate changes nothing");
        for (x, y) in together[1].h0.iter().zip(&alone[0].h0) {
            assert!((x - y).abs() < 1e-4, "H0 {x} vs {y}");
        }
        assert_eq!(alone[0].h0.len(), cfg.k * Action::COUNT);
        let c = p.counters();
        assert_eq!((c.decisions, c.calls), (4, 3));
        assert!(c.forwards <= 2 * (cfg.k as u64 + 1) + 12, "{} forwards for 3 calls", c.forwards);
    }
}
