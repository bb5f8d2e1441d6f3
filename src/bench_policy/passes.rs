//! `bench-policy --export-passes DIR`: the policy's network passes on fixed inputs, timed in
//! candle and written out, so that another implementation can run the same passes on the same
//! tensors and compare (`lab/tools/torch_policy.py` does it in PyTorch).
//!
//! The inputs are real decisions: for a batch of b, episode i of the split at step 7·i (mod its
//! length), its memory walked through the steps before, its executed actions in the context.
//! Every pass is timed on tensors built beforehand, so both sides time the network alone:
//!
//! - `forward`: context encoding and the full backbone (the training pass), b rows;
//! - `context`: context encoding and the prefix pass (once per decision);
//! - `slots`: one slot pass over the prefix cache (a denoising step);
//! - `litestop`: the termination head on the all-mask logits;
//! - `decision`: `context`, then as many slot passes as a decision at batch 1 ran on average
//!   (rounded), then `litestop` — the network work of one decision call.
//!
//! `DIR/passes.safetensors` holds the inputs and candle's outputs, `DIR/candle.json` the
//! times (medians), the repetitions and the paths of the checkpoints.

use anyhow::{Context as _, Result, anyhow};
use candle_core::{DType, Device, Tensor};
use dreamfly_cloud::memory::{CausalMemory, DualEncoderRouter, Observation, Router};
use dreamfly_cloud::policy::DreamFlyPlanner;
use dreamfly_cloud::policy::features::{OwnedRows, Rows, context_of, context_tokens, inputs, slot_ids, tokens};
use dreamfly_proto::Action;
use dreamfly_sim::dataset::{Episode, FrameSource};
use dreamfly_sim::render::POLICY_RESOLUTION;
use serde::Serialize;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::time::Instant;

use crate::stats::quantile;

/// What `candle.json` holds.
#[derive(Serialize)]
struct Times {
    /// The policy and LiteStop checkpoints the passes ran.
    model: String,
    /// Candle's kernel threads (`RAYON_NUM_THREADS`).
    threads: String,
    /// Slot passes in the `decision` row.
    slot_passes_per_decision: usize,
    /// Where the action tokens start in the vocabulary, and how many there are (H^(0) is
    /// the slot logits' slice of them).
    action_tokens: [usize; 2],
    /// Per batch size, per pass: the median milliseconds and the repetitions.
    batches: BTreeMap<usize, BTreeMap<&'static str, Timed>>,
}

#[derive(Serialize)]
struct Timed {
    median_ms: f64,
    reps: usize,
}

/// One batch's decisions as plain rows and contexts.
struct Batch {
    rows: Vec<OwnedRows>,
    contexts: Vec<dreamfly_cloud::policy::features::Context>,
}

/// Row i: episode i at step 7·i (mod its length), its memory walked through the steps before.
fn batch(
    b: usize,
    episodes: &[Episode],
    frames: &FrameSource,
    router: &DualEncoderRouter,
    planner: &DreamFlyPlanner,
) -> Result<Batch> {
    let cfg = &planner.model.cfg;
    let dim = router.model().cfg.dim;
    let (mut rows, mut contexts) = (Vec::with_capacity(b), Vec::with_capacity(b));
    for (i, e) in episodes.iter().take(b).enumerate() {
        let at = (7 * i) % e.actions.len().max(1);
        let instr = router.encode_instruction(&e.instruction).map_err(|x| anyhow!("{x}"))?;
        let mut memory = CausalMemory::new(crate::models::memory_config()?, dim);
        for t in 0..=at {
            let rgb = frames.frame(e, t, POLICY_RESOLUTION, POLICY_RESOLUTION).map_err(|x| anyhow!("{x}"))?;
            let routed =
                router.route(&rgb, POLICY_RESOLUTION, POLICY_RESOLUTION, &instr).map_err(|x| anyhow!("{x}"))?;
            let obs = Observation { routed: &routed, rgb: &rgb, width: POLICY_RESOLUTION, height: POLICY_RESOLUTION };
            let (built, next) = memory.decide(&obs, |v| {
                OwnedRows::build(cfg, &rgb, POLICY_RESOLUTION, POLICY_RESOLUTION, &routed, &v.tensor())
            });
            memory = next;
            if t == at {
                rows.push(built.map_err(|x| anyhow!(x))?);
            }
        }
        let read = planner.text.read(&e.instruction).map_err(|x| anyhow!("{x}"))?;
        contexts.push(context_of(cfg, &read, &e.actions[..at]).map_err(|x| anyhow!(x))?);
    }
    Ok(Batch { rows, contexts })
}

/// The median milliseconds of `reps` runs of `f`.
fn median_ms(reps: usize, mut f: impl FnMut() -> candle_core::Result<()>) -> Result<Timed> {
    f()?; // warm: the first run pays for allocations the others reuse
    let mut ms = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t = Instant::now();
        f()?;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    ms.sort_by(f64::total_cmp);
    Ok(Timed { median_ms: quantile(&ms, 0.5), reps })
}

/// Integer tensors go out as i64 (what PyTorch indexes with).
fn long(t: &Tensor) -> candle_core::Result<Tensor> {
    t.to_dtype(DType::I64)
}

/// Times every pass at every batch size in `batches` and writes `dir`.
pub fn export(
    dir: &Path,
    batches: &[usize],
    slot_passes: usize,
    (episodes, frames): (&[Episode], &FrameSource),
    router: &DualEncoderRouter,
    planner: &DreamFlyPlanner,
    model_dir: &Path,
) -> Result<()> {
    let Some((head, _)) = &planner.litestop else {
        anyhow::bail!("--export-passes times LiteStop too; {} has none", model_dir.display())
    };
    let cfg = &planner.model.cfg;
    if !cfg.text.is_vocabulary() {
        anyhow::bail!(
            "--export-passes covers policies that read word ids; {} reads the text encoder",
            model_dir.display()
        );
    }
    let model = &planner.model;
    let dev = Device::Cpu;
    let mut out: HashMap<String, Tensor> = HashMap::new();
    let mut times = Times {
        model: model_dir.display().to_string(),
        threads: std::env::var("RAYON_NUM_THREADS").unwrap_or_default(),
        slot_passes_per_decision: slot_passes,
        action_tokens: [cfg.vocab().action_range().start, Action::COUNT],
        batches: BTreeMap::new(),
    };
    for &b in batches.iter().filter(|&&b| b <= episodes.len()) {
        let data = batch(b, episodes, frames, router, planner)?;
        let rows: Vec<Rows> = data.rows.iter().map(OwnedRows::as_rows).collect();
        let contexts: Vec<_> = data.contexts.iter().collect();
        let x = inputs(cfg, &rows, &dev)?;
        let all_mask = vec![vec![None::<Action>; cfg.k]; b];
        let t = tokens(cfg, &contexts, &all_mask, &dev)?;
        let c = context_tokens(cfg, &contexts, &dev)?;
        let ids = slot_ids(cfg, &all_mask, &dev)?;
        // The outputs the other side must reproduce.
        let ctx = model.encode_context(&x)?;
        let logits = model.forward(&ctx, &t)?;
        let cache = model.encode_prefix(&ctx, &c)?;
        let slot_logits = model.forward_slots(&cache, &ids)?;
        let actions = cfg.vocab().action_range();
        let h0 = slot_logits.narrow(2, actions.start, Action::COUNT)?.reshape((b, cfg.k * Action::COUNT))?;
        let stop = head.forward(&h0)?;

        let reps = (256 / b).clamp(8, 50);
        let mut timed = BTreeMap::new();
        timed.insert("forward", median_ms(reps, || model.forward(&model.encode_context(&x)?, &t).map(drop))?);
        timed.insert("context", median_ms(reps, || model.encode_prefix(&model.encode_context(&x)?, &c).map(drop))?);
        timed.insert("slots", median_ms(reps, || model.forward_slots(&cache, &ids).map(drop))?);
        timed.insert("litestop", median_ms(reps, || head.forward(&h0).map(drop))?);
        timed.insert(
            "decision",
            median_ms(reps, || {
                let cache = model.encode_prefix(&model.encode_context(&x)?, &c)?;
                let mut last = model.forward_slots(&cache, &ids)?;
                for _ in 1..slot_passes {
                    last = model.forward_slots(&cache, &ids)?;
                }
                let h0 = last.narrow(2, actions.start, Action::COUNT)?.reshape((b, cfg.k * Action::COUNT))?;
                head.forward(&h0).map(drop)
            })?,
        );
        times.batches.insert(b, timed);

        let mut put = |name: &str, tensor: Tensor| out.insert(format!("b{b}.{name}"), tensor);
        put("pixels", x.pixels.clone());
        put("cells", x.cells.clone());
        put("slots", x.slots.clone());
        put("slot_valid", x.slot_valid.clone());
        for (prefix, m) in [("full", &t.marks), ("context", &c.marks)] {
            put(&format!("{prefix}.place"), long(&m.place)?);
            put(&format!("{prefix}.leg"), long(&m.leg)?);
            put(&format!("{prefix}.clause"), long(&m.clause)?);
        }
        put("full.ids", long(&t.ids)?);
        put("full.key_mask", t.key_mask.clone());
        put("full.queries", long(&t.queries)?);
        put("full.structure", t.structure.clone());
        put("full.positions", long(&t.positions)?);
        put("context.ids", long(&c.ids)?);
        put("context.key_mask", c.key_mask.clone());
        put("context.assist_index", long(&c.assist_index)?);
        put("context.structure", c.structure.clone());
        put("context.slot_positions", long(&c.slot_positions)?);
        put("context.positions", long(&c.positions)?);
        put("slot_ids", long(&ids)?);
        put("out.forward", logits);
        put("out.slots", slot_logits);
        put("out.h0", h0);
        put("out.litestop", stop);
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let tensors = dir.join("passes.safetensors");
    candle_core::safetensors::save(&out, &tensors).with_context(|| format!("writing {}", tensors.display()))?;
    let json = dir.join("candle.json");
    std::fs::write(&json, serde_json::to_string_pretty(&times)?)
        .with_context(|| format!("writing {}", json.display()))?;
    println!("wrote {} and {}", tensors.display(), json.display());
    Ok(())
}
