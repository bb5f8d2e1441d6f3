//! `dreamfly bench-policy`: what one DreamFly decision costs on this machine.
//!
//! Replays held-out expert routes as a flying UAV would send them (JPEG observations, the
//! memory snapshot of the previous reply), through the plan service with the shipped
//! checkpoint: router + memory + origin sampler + LiteStop per decision at batch 1, the
//! network forwards actually run, the ratio to one full forward, and full forwards and
//! decisions when 1, 4, 16 or 64 UAVs share each call. `--export-passes` also times the
//! network's passes on fixed inputs and writes them out for a side-by-side run ([`passes`]).

mod passes;

use crate::models::ModelArgs;
use crate::stats::quantile;
use anyhow::{Result, anyhow, bail};
use clap::Args;
use dreamfly_cloud::memory::{CausalMemory, Observation, Router};
use dreamfly_cloud::policy::SamplerConfig;
use dreamfly_cloud::policy::features::{OwnedRows, context_of, context_tokens, inputs, slot_ids, tokens};
use dreamfly_cloud::serve::seal::SnapshotSeal;
use dreamfly_cloud::serve::service::PlanService;
use dreamfly_cloud::text::reader::TextReader;
use dreamfly_proto::{ImageEncoding, ImagePayload, PROTOCOL_VERSION, PlanRequest, Pose};
use dreamfly_sim::dataset::Episode;
use dreamfly_sim::render::POLICY_RESOLUTION;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

/// The batch sizes timed: one UAV, a few, a busy instance's usual batch, a large one.
const BATCHES: [usize; 4] = [1, 4, 16, 64];

#[derive(Args)]
pub struct BenchPolicyArgs {
    #[command(flatten)]
    models: ModelArgs,
    #[arg(long, default_value = "data")]
    data: PathBuf,
    /// The split whose routes are replayed.
    #[arg(long, default_value = "test_unseen")]
    split: String,
    /// Decisions measured at batch 1.
    #[arg(long, default_value_t = 300)]
    decisions: usize,
    /// Run all S forwards instead of reusing unchanged logits.
    #[arg(long)]
    every_step: bool,
    /// Also time each network pass on fixed inputs and write the inputs, candle's outputs and
    /// times to this folder (`lab/tools/torch_policy.py` reruns them in PyTorch).
    #[arg(long)]
    export_passes: Option<PathBuf>,
}

/// Each step of the episodes as the request a UAV would send (snapshots filled in later).
fn requests(episodes: &[Episode], frames: &dreamfly_sim::dataset::FrameSource, n: usize) -> Result<Vec<PlanRequest>> {
    let mut out = Vec::new();
    for (i, e) in episodes.iter().enumerate() {
        for t in 0..e.actions.len() {
            let rgb = frames.frame(e, t, POLICY_RESOLUTION, POLICY_RESOLUTION).map_err(|x| anyhow!("{x}"))?;
            out.push(PlanRequest {
                version: PROTOCOL_VERSION,
                uav: format!("bench{i}"),
                episode: e.image_path.replace('/', "_"),
                step: t as u32,
                instruction: e.instruction.clone(),
                image: ImagePayload::encode(ImageEncoding::Jpeg, POLICY_RESOLUTION, POLICY_RESOLUTION, &rgb)?,
                pose: Pose::default(),
                deadline_ms: 500,
                sent_at_us: 0,
                memory_snapshot: None,
                vetoed: Vec::new(),
            });
            if out.len() >= n {
                return Ok(out);
            }
        }
    }
    Ok(out)
}

pub fn run(a: BenchPolicyArgs) -> Result<()> {
    if a.decisions < 20 {
        bail!("--decisions must be at least 20");
    }
    let (router, mut planner) = a.models.load()?;
    planner.sampler = SamplerConfig { reuse_unchanged: !a.every_step, ..planner.sampler };
    if planner.litestop.is_none() {
        eprintln!("note: {} has no LiteStop head; timing the policy alone", a.models.model.display());
    }
    let planner = Arc::new(planner);
    let (episodes, frames) = dreamfly_sim::dataset::open_split(&a.data, &a.split)
        .map_err(|e| anyhow!("{e} (generate data with `dreamfly datagen`)"))?;
    let reqs = requests(&episodes, &frames, a.decisions)?;
    let dim = router.model().cfg.dim;
    let service = PlanService {
        router: router.clone(),
        memory: crate::models::memory_config()?,
        policy: planner.clone(),
        dim,
        max_steps: 100,
        seal: SnapshotSeal::ephemeral("bench")?,
    };
    // The text encoder reads each episode's instruction once (the cloud caches it): timed on its
    // own, on a fresh read of every instruction the decisions below fly.
    if let TextReader::Encoder { encoder, .. } = &planner.text {
        let mut texts: Vec<&str> = reqs.iter().map(|r| r.instruction.as_str()).collect();
        texts.dedup();
        let mut encode_ms = Vec::with_capacity(texts.len());
        for t in &texts {
            let start = Instant::now();
            encoder.encode(t).map_err(|e| anyhow!("{e}"))?;
            encode_ms.push(start.elapsed().as_secs_f64() * 1e3);
        }
        encode_ms.sort_by(f64::total_cmp);
        let m = quantile(&encode_ms, 0.5);
        println!(
            "instruction encoding ({}, once per episode): median {m:.1} ms, max {:.1} ms over {} instructions; spread over a 40-step episode {:.2} ms per decision",
            encoder.meta().name,
            encode_ms.last().copied().unwrap_or(0.0),
            texts.len(),
            m / 40.0
        );
    }
    // Batch 1, episodes in order, each request carrying the previous reply's snapshot (the
    // first decision of an episode also encodes its instruction).
    let mut times = Vec::with_capacity(reqs.len());
    // Per decision, from the reply's timing: router, memory, sampler, LiteStop, and the rest
    // (decoding the JPEG, opening and sealing the snapshot, encoding the instruction for the
    // router, the reply).
    let mut parts: [Vec<f64>; 5] = Default::default();
    let mut snapshot = None;
    for r in &reqs {
        let mut r = r.clone();
        r.memory_snapshot = if r.step == 0 { None } else { snapshot.take() };
        let t = Instant::now();
        let (reply, _) = service.handle(&r).map_err(|e| anyhow!("{:?}: {}", e.code, e.message))?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        times.push(ms);
        let tm = &reply.timing;
        let timed = [tm.router_ms, tm.memory_ms, tm.sampler_ms, tm.litestop_ms].map(f64::from);
        for (part, v) in parts.iter_mut().zip(timed) {
            part.push(v);
        }
        parts[4].push(ms - timed.iter().sum::<f64>());
        snapshot = reply.memory_snapshot;
    }
    for part in &mut parts {
        part.sort_by(f64::total_cmp);
    }
    let c = planner.counters();
    let (forwards, decisions) = (c.forwards, c.decisions);
    // One full forward at batch 1 (context encoding + backbone), on the first observation.
    let cfg = &planner.model.cfg;
    let img = reqs[0].image.decode()?;
    let instr = router.encode_instruction(&reqs[0].instruction).map_err(|e| anyhow!("{e}"))?;
    let routed = router.route(&img.pixels, img.width, img.height, &instr).map_err(|e| anyhow!("{e}"))?;
    let mem = CausalMemory::new(crate::models::memory_config()?, dim);
    let obs = Observation { routed: &routed, rgb: &img.pixels, width: img.width, height: img.height };
    let rows = mem.decide(&obs, |v| OwnedRows::build(cfg, &img.pixels, img.width, img.height, &routed, &v.tensor())).0;
    let rows = rows.map_err(|e| anyhow!(e))?;
    let read = planner.text.read(&reqs[0].instruction).map_err(|e| anyhow!("{e}"))?;
    let words = context_of(cfg, &read, &[]).map_err(|e| anyhow!(e))?;
    let dev = candle_core::Device::Cpu;
    // The median of `reps` full forwards at batch `b`, on b copies of that observation.
    let full_forward_ms = |b: usize, reps: usize| -> Result<f64> {
        let (batch_rows, contexts, slots) = (vec![rows.as_rows(); b], vec![&words; b], vec![vec![None; cfg.k]; b]);
        let mut ms = Vec::with_capacity(reps);
        for _ in 0..reps {
            let t = Instant::now();
            let ctx = planner.model.encode_context(&inputs(cfg, &batch_rows, &dev)?)?;
            planner.model.forward(&ctx, &tokens(cfg, &contexts, &slots, &dev)?)?;
            ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
        ms.sort_by(f64::total_cmp);
        Ok(quantile(&ms, 0.5))
    };
    let forward = full_forward_ms(1, 50)?;
    times.sort_by(f64::total_cmp);
    {
        let (mut context_ms, mut slot_ms) = (Vec::new(), Vec::new());
        for _ in 0..50 {
            let t = Instant::now();
            let ctx = planner.model.encode_context(&inputs(cfg, &[rows.as_rows()], &dev)?)?;
            let cache = planner.model.encode_prefix(&ctx, &context_tokens(cfg, &[&words], &dev)?)?;
            context_ms.push(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            planner.model.forward_slots(&cache, &slot_ids(cfg, &[vec![None; cfg.k]], &dev)?)?;
            slot_ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
        context_ms.sort_by(f64::total_cmp);
        slot_ms.sort_by(f64::total_cmp);
        println!(
            "prefix-cached attention: context pass {:.2} ms, slot pass {:.2} ms (medians, batch 1); a \"forward\" below is a slot pass",
            quantile(&context_ms, 0.5),
            quantile(&slot_ms, 0.5)
        );
    }
    let median = quantile(&times, 0.5);
    println!(
        "one decision at batch 1 (router + memory + {}-step origin sampler + LiteStop), {} decisions:\n  median {:.2} ms  p99 {:.2} ms\n  forwards per decision {:.2} (of {} steps); one full forward {:.2} ms median; decision / forward = {:.2}",
        planner.sampler.steps,
        times.len(),
        median,
        quantile(&times, 0.99),
        forwards as f64 / decisions.max(1) as f64,
        planner.sampler.steps,
        forward,
        median / forward
    );
    let [router_ms, memory_ms, sampler_ms, litestop_ms, rest_ms] = parts.each_ref().map(|p| quantile(p, 0.5));
    println!(
        "  where it goes (medians): router {router_ms:.2} ms, memory {memory_ms:.2}, sampler {sampler_ms:.2}, LiteStop {litestop_ms:.2}, the rest {rest_ms:.2} (JPEG decode, snapshot open and seal, the router's instruction encoding, the reply)"
    );
    // Batches: B UAVs at the same step of different episodes share each call. The forward is
    // the full one (context + backbone) on B copies of one observation; the decision is the
    // plan service's on B episodes' first frames, then 7 more steps of the same frames, each
    // carrying the snapshot of the reply before.
    println!("| batch | one full forward (ms) | per row (ms) | one decision call (ms) | per UAV (ms) | decisions/s |");
    println!("|---:|---:|---:|---:|---:|---:|");
    for b in BATCHES {
        if b > episodes.len() {
            println!("| {b} | – | – | – | – | – |  (the split has {} episodes)", episodes.len());
            continue;
        }
        let f = full_forward_ms(b, (256 / b).clamp(8, 50))?;
        let mut batch = Vec::with_capacity(b);
        for e in episodes.chunks(1).take(b) {
            batch.extend(requests(e, &frames, 1)?);
        }
        let mut calls = Vec::new();
        for _ in 0..8 {
            let t = Instant::now();
            let answers = service.handle_batch(&batch, &vec![0.0; b]);
            calls.push(t.elapsed().as_secs_f64() * 1e3);
            for (r, a) in batch.iter_mut().zip(answers) {
                let (reply, _) = a.map_err(|e| anyhow!("{:?}: {}", e.code, e.message))?;
                r.step += 1;
                r.memory_snapshot = reply.memory_snapshot;
            }
        }
        calls.sort_by(f64::total_cmp);
        let c = quantile(&calls, 0.5);
        println!("| {b} | {f:.2} | {:.3} | {c:.2} | {:.2} | {:.1} |", f / b as f64, c / b as f64, 1e3 * b as f64 / c);
    }
    println!("(medians; a decision call includes the router, memory, sampler and LiteStop for every UAV of the batch)");
    if let Some(dir) = &a.export_passes {
        let slot_passes = (forwards as f64 / decisions.max(1) as f64).round().max(1.0) as usize;
        passes::export(dir, &BATCHES, slot_passes, (&episodes, &frames), &router, &planner, &a.models.model)?;
    }
    Ok(())
}
