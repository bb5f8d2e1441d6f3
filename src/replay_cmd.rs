//! `dreamfly replay FILE`: re-plans a recorded flight's requests through the plan service (in
//! this process, from the checkpoint given) and reports every decision that differs from the
//! recorded one. With the model that flew, it checks that the cloud is deterministic; with
//! another, it shows where that model would have decided otherwise on the same observations.
//!
//! Each answered request is re-planned in order with the memory the replay's own reply for the
//! step before made (none at step 0), not the recorded snapshot, which is sealed with the
//! recording cloud's key; the memory therefore evolves as it did for as long as the decisions
//! agree. Requests that got no plan (a missed deadline) are skipped: the next try at that step
//! carries the same memory.

use crate::models::ModelArgs;
use anyhow::{Result, anyhow, bail};
use clap::Args;
use dreamfly_cloud::serve::seal::SnapshotSeal;
use dreamfly_cloud::serve::service::{DecisionPolicy, PlanService};
use dreamfly_edge::recording::{Exchange, read_exchanges};
use dreamfly_proto::{PlanReply, PlanRequest};
use serde_bytes::ByteBuf;
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;

#[derive(Args)]
pub struct ReplayArgs {
    /// The recording (`<uav>-<episode>.mcap`, written by the edge or the demo).
    file: PathBuf,
    #[command(flatten)]
    models: ModelArgs,
    /// The plan service's step limit (the cloud config's `max_steps`).
    #[arg(long, default_value_t = 100)]
    max_steps: u32,
}

/// Each request that got a plan, with that plan, in flight order.
pub fn answered(exchanges: Vec<Exchange>) -> Vec<(PlanRequest, PlanReply)> {
    let mut pending: Option<PlanRequest> = None;
    let mut out = Vec::new();
    for x in exchanges {
        match x {
            Exchange::Request(r) => pending = Some(r),
            Exchange::Reply(p) => {
                if let Some(r) = pending.take_if(|r| r.uav == p.uav && r.episode == p.episode && r.step == p.step) {
                    out.push((r, p));
                }
            }
        }
    }
    out
}

pub fn run(a: ReplayArgs) -> Result<()> {
    let flown = answered(read_exchanges(&a.file)?);
    let Some((first, _)) = flown.first() else { bail!("{}: no answered plan requests", a.file.display()) };
    let (router, planner) = a.models.load()?;
    let recorded_model = &flown[0].1.model_id;
    let model = planner.model_id();
    println!("{}: {} on {}, {} decisions", a.file.display(), first.uav, first.episode, flown.len());
    println!("recorded with {recorded_model}; replayed with {model}");
    let dim = router.model().cfg.dim;
    let service = PlanService {
        router,
        memory: crate::models::memory_config()?,
        policy: Arc::new(planner),
        dim,
        max_steps: a.max_steps,
        seal: SnapshotSeal::ephemeral("replay")?,
    };
    // The replay's own snapshot for the step it was made for; a step asked again (after an
    // envelope veto) reuses the same one, as the edge did.
    let mut memories: HashMap<u32, ByteBuf> = HashMap::new();
    let mut differ = 0;
    for (req, recorded) in &flown {
        let mut req = req.clone();
        req.memory_snapshot = memories.get(&req.step).cloned();
        let (reply, _) = service
            .handle(&req)
            .map_err(|e| anyhow!("step {}: the plan service refused it ({:?}): {}", req.step, e.code, e.message))?;
        let same = reply.chunk == recorded.chunk && reply.termination == recorded.termination;
        if !same {
            differ += 1;
            println!(
                "step {:>3}: recorded {} {:?} (p_stop {:.3}), replayed {} {:?} (p_stop {:.3})",
                req.step,
                names(&recorded.chunk),
                recorded.termination,
                recorded.p_stop,
                names(&reply.chunk),
                reply.termination,
                reply.p_stop
            );
        }
        if let Some(m) = reply.memory_snapshot {
            memories.insert(reply.step + 1, m);
        }
    }
    if differ == 0 {
        println!("all {} decisions identical", flown.len());
        Ok(())
    } else {
        bail!("{differ} of {} decisions differ", flown.len())
    }
}

fn names(chunk: &[dreamfly_proto::Action]) -> String {
    chunk.iter().map(|a| a.name()).collect::<Vec<_>>().join(",")
}
