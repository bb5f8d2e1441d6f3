//! One plan request in, one reply (and one console event) out.
//!
//! The cloud keeps no per-episode state that matters: the memory M_<t arrives in the
//! request's `memory_snapshot` (absent at step 0) and M_<t+1 leaves in the reply's, so any
//! instance can answer any step. Snapshots are sealed ([`super::seal`]) for the one request
//! that may carry them back: another UAV's, episode's or step's, or an altered one, is refused
//! (`snapshot_rejected`) rather than planned from, and step 0 always starts a new memory.

use crate::memory::causal::{CausalMemory, MemoryConfig, Observation, SnapshotError};
use crate::memory::{MemoryView, Router, RouterOutput};
use crate::serve::seal::{Binding, SnapshotSeal};
use dreamfly_proto::Validate;
use dreamfly_proto::image::Rgb8;
use dreamfly_proto::now_us;
use dreamfly_proto::{
    Action, DecisionEvent, ErrorCode, ErrorReply, PROTOCOL_VERSION, PlanReply, PlanRequest, Termination, Timing, decode,
};
use serde_bytes::ByteBuf;
use std::sync::Arc;
use std::time::Instant;

/// What a policy decides at step t from M_<t (and the request's observation and instruction).
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    /// The planned K actions; the first is executed unless the episode ends here.
    pub chunk: Vec<Action>,
    /// LiteStop's stop probability; 0 for policies without it.
    pub p_stop: f32,
    /// LiteStop's η; 1 for policies without it.
    pub threshold: f32,
    /// Why the episode ends at this decision, or `Termination::None`.
    pub termination: Termination,
    /// Time in LiteStop, ms (0 for policies without it).
    pub litestop_ms: f32,
}

impl Decision {
    /// A decision of a policy with no stop head: the episode ends only when the chunk starts
    /// with Stop. An empty chunk stays empty (the service refuses it).
    pub fn without_stop_head(chunk: Vec<Action>) -> Decision {
        let termination =
            if chunk.first() == Some(&Action::Stop) { Termination::ActionStop } else { Termination::None };
        Decision { chunk, p_stop: 0.0, threshold: 1.0, termination, litestop_ms: 0.0 }
    }
}

/// One decision's inputs: M_<t, the router's view of O_t, and the request.
pub struct PolicyInput<'a> {
    /// M_<t, read-only.
    pub memory: MemoryView<'a>,
    /// The router's output for O_t.
    pub routed: &'a RouterOutput,
    /// O_t's decoded pixels.
    pub image: &'a Rgb8,
    /// The request: instruction, UAV, episode, step.
    pub request: &'a PlanRequest,
}

/// The seam between serving and the model. A batch holds different UAVs' decisions; a
/// policy must answer each from its own input only.
pub trait DecisionPolicy: Send + Sync {
    /// The id replies and events carry, e.g. `dreamfly@<step>`.
    fn model_id(&self) -> String;
    /// One decision per input, in order; an error fails the whole batch with `internal`.
    fn decide_batch(&self, inputs: &[PolicyInput<'_>]) -> Result<Vec<Decision>, String>;
}

/// Answers plan requests: router, memory config and policy, shared by every batch worker.
pub struct PlanService {
    /// Routes each observation against the request's instruction.
    pub router: Arc<dyn Router>,
    /// The memory's thresholds; a snapshot made under others is refused.
    pub memory: MemoryConfig,
    /// Decides each batch.
    pub policy: Arc<dyn DecisionPolicy>,
    /// Router feature size (the memory's slot width).
    pub dim: usize,
    /// Decisions per episode; a request at or past this step is answered with `step_limit`.
    pub max_steps: u32,
    /// Seals the snapshots this service hands out and opens the ones it is handed.
    pub seal: SnapshotSeal,
}

fn refuse(code: ErrorCode, message: impl Into<String>) -> ErrorReply {
    let mut message: String = message.into();
    message.truncate(dreamfly_proto::messages::MAX_TEXT_BYTES);
    ErrorReply { version: PROTOCOL_VERSION, code, message }
}

/// A request's outcome: the reply and its console event, or the error reply to send.
pub type Answer = Result<(PlanReply, DecisionEvent), ErrorReply>;

/// Every slot answered; one left empty (a bug) becomes an `internal` error, not a panic.
fn settled(answers: Vec<Option<Answer>>) -> Vec<Answer> {
    answers.into_iter().map(|a| a.unwrap_or_else(|| Err(refuse(ErrorCode::Internal, "no answer")))).collect()
}

/// A request that passed decoding, memory restore and routing.
struct Prepared<'a> {
    req: &'a PlanRequest,
    img: Rgb8,
    memory: CausalMemory,
    routed: RouterOutput,
    router_ms: f32,
    arrived: Instant,
}

impl PlanService {
    /// Decodes and answers one request payload.
    pub fn handle_bytes(&self, payload: &[u8]) -> Answer {
        let req: PlanRequest = decode(payload).map_err(|e| refuse(ErrorCode::BadRequest, e.to_string()))?;
        self.handle(&req)
    }

    /// Answers one request on its own, a batch of one.
    pub fn handle(&self, req: &PlanRequest) -> Answer {
        self.handle_batch(std::slice::from_ref(req), &[0.0])
            .pop()
            .unwrap_or_else(|| Err(refuse(ErrorCode::Internal, "no answer")))
    }

    fn prepare<'a>(&self, req: &'a PlanRequest) -> Result<Prepared<'a>, ErrorReply> {
        let arrived = Instant::now();
        // Decoding bytes validates; in-process callers hand over structs, checked here.
        req.validate().map_err(|e| refuse(ErrorCode::BadRequest, e))?;
        let img = req.image.decode().map_err(|e| refuse(ErrorCode::BadRequest, format!("image: {e}")))?;
        let memory = match &req.memory_snapshot {
            None if req.step == 0 => CausalMemory::new(self.memory.clone(), self.dim),
            None => return Err(refuse(ErrorCode::OutOfOrder, format!("step {} without a memory snapshot", req.step))),
            Some(_) if req.step == 0 => {
                let why = "a request at step 0 starts a new memory and carries no snapshot";
                return Err(refuse(ErrorCode::SnapshotRejected, why));
            }
            Some(sealed) => {
                let at = Binding { uav: &req.uav, episode: &req.episode, step: req.step };
                let body =
                    self.seal.open(at, sealed).map_err(|e| refuse(ErrorCode::SnapshotRejected, e.to_string()))?;
                CausalMemory::restore(body, &self.memory, self.dim)
                    .map_err(|e: SnapshotError| refuse(ErrorCode::SnapshotRejected, e.to_string()))?
            }
        };
        if memory.step() != req.step {
            // Only a cloud holding the key sealed it, for this step: a bug, not the request's fault.
            return Err(refuse(
                ErrorCode::Internal,
                format!("snapshot sealed for step {} holds a memory at step {}", req.step, memory.step()),
            ));
        }
        let instr = self
            .router
            .encode_instruction(&req.instruction)
            .map_err(|e| refuse(ErrorCode::BadRequest, e.to_string()))?;
        let t = Instant::now();
        let routed = self
            .router
            .route(&img.pixels, img.width, img.height, &instr)
            .map_err(|e| refuse(ErrorCode::BadRequest, e.to_string()))?;
        Ok(Prepared { req, img, memory, routed, router_ms: t.elapsed().as_secs_f32() * 1e3, arrived })
    }

    /// Answers requests of different UAVs with one policy call; `queued_ms[i]` is how long
    /// request i waited for its batch. Each request's memory is its own: the batch shares
    /// only the network forward.
    pub fn handle_batch(&self, reqs: &[PlanRequest], queued_ms: &[f32]) -> Vec<Answer> {
        let mut answers: Vec<Option<Answer>> = (0..reqs.len()).map(|_| None).collect();
        let mut ready = Vec::new();
        for (i, r) in reqs.iter().enumerate() {
            match self.prepare(r) {
                Ok(p) => ready.push((i, p)),
                Err(e) => answers[i] = Some(Err(e)),
            }
        }
        if ready.is_empty() {
            return settled(answers);
        }
        let t_mem = Instant::now();
        let (index, prepared): (Vec<usize>, Vec<Prepared>) = ready.into_iter().unzip();
        let mut rest = Vec::with_capacity(prepared.len());
        let mut mems = Vec::with_capacity(prepared.len());
        for p in prepared {
            let Prepared { req, img, memory, routed, router_ms, arrived } = p;
            mems.push(memory);
            rest.push((req, img, routed, router_ms, arrived));
        }
        let obs: Vec<Observation> = rest
            .iter()
            .map(|(_, img, routed, _, _)| Observation {
                routed,
                rgb: &img.pixels,
                width: img.width,
                height: img.height,
            })
            .collect();
        let mut sampler_ms = 0.0;
        let ((decided, summaries), next) = CausalMemory::decide_batch(mems, &obs, |views| {
            let inputs: Vec<PolicyInput> = views
                .iter()
                .zip(&rest)
                .map(|(v, (req, img, routed, _, _))| PolicyInput { memory: *v, routed, image: img, request: req })
                .collect();
            let s = Instant::now();
            let d = self.policy.decide_batch(&inputs);
            sampler_ms = s.elapsed().as_secs_f32() * 1e3;
            (d, views.iter().map(|v| v.summaries()).collect::<Vec<_>>())
        });
        let memory_ms = t_mem.elapsed().as_secs_f32() * 1e3 - sampler_ms;
        let decisions = match decided {
            Ok(d) if d.len() == rest.len() => d,
            Ok(d) => {
                let msg = format!("policy {} answered {} of {} requests", self.policy.model_id(), d.len(), rest.len());
                return self.fail_all(answers, &index, &msg);
            }
            Err(e) => return self.fail_all(answers, &index, &format!("policy {}: {e}", self.policy.model_id())),
        };
        let model_id = self.policy.model_id();
        let batch = rest.len() as u32;
        for ((((i, (req, _, _, router_ms, arrived)), decision), summaries), mut next) in
            index.into_iter().zip(rest).zip(decisions).zip(summaries).zip(next)
        {
            let timing = Timing {
                queue_ms: queued_ms.get(i).copied().unwrap_or(0.0),
                router_ms,
                memory_ms,
                sampler_ms: sampler_ms - decision.litestop_ms,
                litestop_ms: decision.litestop_ms,
                total_ms: arrived.elapsed().as_secs_f32() * 1e3 + queued_ms.get(i).copied().unwrap_or(0.0),
                batch_size: batch,
            };
            if let Some(&a) = decision.chunk.first() {
                next.record_executed(a);
            }
            let at = Binding { uav: &req.uav, episode: &req.episode, step: next.step() };
            let snapshot = self.seal.seal(at, &next.snapshot());
            answers[i] = Some(self.reply(req, decision, summaries, snapshot, timing, &model_id));
        }
        settled(answers)
    }

    fn fail_all(&self, mut answers: Vec<Option<Answer>>, index: &[usize], msg: &str) -> Vec<Answer> {
        tracing::error!("{msg}");
        for &i in index {
            answers[i] = Some(Err(refuse(ErrorCode::Internal, msg)));
        }
        settled(answers)
    }

    fn reply(
        &self,
        req: &PlanRequest,
        mut decision: Decision,
        summaries: Vec<dreamfly_proto::SlotSummary>,
        snapshot: Vec<u8>,
        timing: Timing,
        model_id: &str,
    ) -> Answer {
        let Some(&first) = decision.chunk.first() else {
            return Err(refuse(ErrorCode::Internal, format!("policy {model_id} returned an empty chunk")));
        };
        // OpenFly's limit counts executed decisions: steps 0..max_steps execute, later ones stop.
        if req.step >= self.max_steps && decision.termination == Termination::None {
            decision.termination = Termination::StepLimit;
        }
        let action = if decision.termination == Termination::None { first } else { Action::Stop };
        let reply = PlanReply {
            version: PROTOCOL_VERSION,
            uav: req.uav.clone(),
            episode: req.episode.clone(),
            step: req.step,
            chunk: decision.chunk.clone(),
            action,
            p_stop: decision.p_stop,
            threshold: decision.threshold,
            termination: decision.termination,
            timing,
            memory: summaries.clone(),
            memory_snapshot: Some(ByteBuf::from(snapshot)),
            model_id: model_id.to_string(),
            replied_at_us: now_us(),
        };
        let event = DecisionEvent {
            version: PROTOCOL_VERSION,
            uav: req.uav.clone(),
            episode: req.episode.clone(),
            step: req.step,
            time_us: reply.replied_at_us,
            instruction: req.instruction.clone(),
            pose: req.pose,
            chunk: decision.chunk,
            action,
            p_stop: decision.p_stop,
            threshold: decision.threshold,
            termination: decision.termination,
            memory: summaries,
            timing,
            model_id: model_id.to_string(),
        };
        Ok((reply, event))
    }
}

/// The service as an in-process `Planner` (evaluation, and the Zenoh path's reference).
pub struct LocalPlanner(pub Arc<PlanService>);

impl dreamfly_proto::Planner for LocalPlanner {
    async fn plan(&self, req: PlanRequest) -> Result<PlanReply, dreamfly_proto::PlanError> {
        self.0
            .handle(&req)
            .map(|(reply, _)| reply)
            .map_err(|e| dreamfly_proto::PlanError::Rejected { code: e.code, message: e.message })
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::memory::test_router::PixelRouter;
    use crate::serve::baseline::SamplingBaseline;
    use dreamfly_proto::{ImageEncoding, ImagePayload, Pose, encode};

    struct Empty;
    impl DecisionPolicy for Empty {
        fn model_id(&self) -> String {
            "empty".into()
        }
        fn decide_batch(&self, inputs: &[PolicyInput<'_>]) -> Result<Vec<Decision>, String> {
            Ok(inputs
                .iter()
                .map(|_| Decision {
                    chunk: vec![],
                    p_stop: 0.0,
                    threshold: 1.0,
                    termination: Termination::None,
                    litestop_ms: 0.0,
                })
                .collect())
        }
    }

    pub(crate) fn service(policy: Arc<dyn DecisionPolicy>) -> PlanService {
        PlanService {
            router: Arc::new(PixelRouter),
            memory: MemoryConfig::default(),
            policy,
            dim: 2,
            max_steps: 3,
            seal: SnapshotSeal::ephemeral("f").unwrap(),
        }
    }

    pub(crate) fn request(step: u32, snapshot: Option<ByteBuf>) -> PlanRequest {
        let mut px = vec![10u8; 4 * 4 * 3];
        px[5 * 3] = 250;
        PlanRequest {
            version: PROTOCOL_VERSION,
            uav: "u".into(),
            episode: "e".into(),
            step,
            instruction: "go to the bright thing".into(),
            image: ImagePayload::encode(ImageEncoding::Png, 4, 4, &px).unwrap(),
            pose: Pose::default(),
            deadline_ms: 500,
            sent_at_us: 0,
            memory_snapshot: snapshot,
            vetoed: Vec::new(),
        }
    }

    #[test]
    fn snapshots_chain_and_out_of_order_is_refused() {
        let svc = service(Arc::new(SamplingBaseline::random(4, 1)));
        let (r0, ev) = svc.handle(&request(0, None)).unwrap();
        assert_eq!((r0.chunk.len(), ev.step, r0.timing.batch_size), (4, 0, 1));
        let (r1, _) = svc.handle(&request(1, r0.memory_snapshot.clone())).unwrap();
        assert_eq!(r1.step, 1);
        // The snapshot for step 2 records the two actions the edge was told to execute.
        let sealed = r1.memory_snapshot.as_deref().unwrap();
        let body = svc.seal.open(Binding { uav: "u", episode: "e", step: 2 }, sealed).unwrap();
        let m = CausalMemory::restore(body, &svc.memory, svc.dim).unwrap();
        assert_eq!(m.view().executed(), &[r0.action, r1.action]);
        // Skipping the snapshot is out of order; step 0's snapshot again at step 2 is stale.
        assert_eq!(svc.handle(&request(1, None)).unwrap_err().code, ErrorCode::OutOfOrder);
        assert_eq!(svc.handle(&request(2, r0.memory_snapshot.clone())).unwrap_err().code, ErrorCode::SnapshotRejected);
        let junk = Some(ByteBuf::from(vec![1, 2, 3]));
        assert_eq!(svc.handle(&request(1, junk)).unwrap_err().code, ErrorCode::SnapshotRejected);
        // The same request again (a retry after a lost reply) is answered again.
        assert!(svc.handle(&request(1, r0.memory_snapshot.clone())).is_ok());
    }

    #[test]
    fn a_snapshot_plans_only_its_own_uavs_next_step_and_no_altered_one() {
        let svc = service(Arc::new(SamplingBaseline::random(4, 1)));
        let (r0, _) = svc.handle(&request(0, None)).unwrap();
        let (r1, _) = svc.handle(&request(1, r0.memory_snapshot.clone())).unwrap();
        let snap = r1.memory_snapshot.clone().unwrap();
        let at2 = |f: &dyn Fn(&mut PlanRequest)| {
            let mut r = request(2, Some(snap.clone()));
            f(&mut r);
            svc.handle(&r).map(|_| ()).map_err(|e| e.code)
        };
        assert_eq!(at2(&|_| {}), Ok(()));
        let rejected = Err(ErrorCode::SnapshotRejected);
        assert_eq!(at2(&|r| r.uav = "v".into()), rejected, "another UAV's memory");
        assert_eq!(at2(&|r| r.episode = "new".into()), rejected, "a new episode id starts a new memory");
        assert_eq!(at2(&|r| r.step = 3), rejected, "a later step");
        let mut fresh = request(0, Some(snap.clone()));
        fresh.episode = "new".into();
        assert_eq!(svc.handle(&fresh).unwrap_err().code, ErrorCode::SnapshotRejected, "step 0 with a snapshot");
        let other_cloud = service(Arc::new(SamplingBaseline::random(4, 1)));
        assert_eq!(other_cloud.handle(&request(2, Some(snap.clone()))).unwrap_err().code, ErrorCode::SnapshotRejected);
        // Every single-bit flip over the whole snapshot (seal and body) is refused.
        let bits = snap.len() * 8;
        let stride = (bits / 300).max(1);
        let mut tried = 0;
        for bit in (0..bits).step_by(stride) {
            let mut flipped = snap.to_vec();
            flipped[bit / 8] ^= 1 << (bit % 8);
            let code = svc.handle(&request(2, Some(ByteBuf::from(flipped)))).unwrap_err().code;
            assert_eq!(code, ErrorCode::SnapshotRejected, "bit {bit}");
            tried += 1;
        }
        assert!(tried >= 300);
    }

    #[test]
    fn a_vetoed_move_is_never_the_first_action_and_only_moves_are_vetoed() {
        let svc = service(Arc::new(SamplingBaseline::random(4, 1)));
        let moves: Vec<Action> = Action::ALL.into_iter().filter(|a| a.translates()).collect();
        for uav in 0..30 {
            let mut r = request(0, None);
            r.uav = format!("u{uav}");
            r.vetoed = moves.clone();
            let (reply, _) = svc.handle(&r).unwrap();
            assert!(!reply.chunk[0].translates(), "{:?}", reply.chunk);
        }
        let mut r = request(0, None);
        r.vetoed = vec![Action::TurnLeft];
        assert_eq!(svc.handle(&r).unwrap_err().code, ErrorCode::BadRequest);
    }

    #[test]
    fn bad_payloads_and_empty_chunks_are_error_replies() {
        let svc = service(Arc::new(SamplingBaseline::random(4, 1)));
        assert_eq!(svc.handle_bytes(b"\x00garbage").unwrap_err().code, ErrorCode::BadRequest);
        let mut wrong = request(0, None);
        wrong.image = ImagePayload::encode(ImageEncoding::Png, 8, 8, &[0u8; 8 * 8 * 3]).unwrap();
        assert_eq!(svc.handle_bytes(&encode(&wrong).unwrap()).unwrap_err().code, ErrorCode::BadRequest);
        let empty = service(Arc::new(Empty));
        assert_eq!(empty.handle(&request(0, None)).unwrap_err().code, ErrorCode::Internal);
    }

    #[test]
    fn requests_past_the_step_limit_stop() {
        let svc = service(Arc::new(SamplingBaseline::random(4, 1)));
        let mut snap = None;
        let mut last = None;
        for step in 0..4 {
            let (r, _) = svc.handle(&request(step, snap.clone())).unwrap();
            snap = r.memory_snapshot.clone();
            last = Some(r);
        }
        let last = last.unwrap();
        assert_eq!((last.termination, last.action), (Termination::StepLimit, Action::Stop));
    }

    proptest::proptest! {
        /// Plan requests as they arrive off the wire — a first step, a later one with its sealed
        /// snapshot, one with vetoed moves — mutated: every answer is a reply that passes its
        /// own checks and re-encodes, or a refusal, never a panic.
        #[test]
        fn fuzz_plan_service(which in 0..3usize, changes in dreamfly_proto::fuzz::mutations()) {
            let svc = service(Arc::new(SamplingBaseline::random(4, 1)));
            let (r0, _) = svc.handle(&request(0, None)).unwrap();
            let valid = match which {
                0 => request(0, None),
                1 => request(1, r0.memory_snapshot.clone()),
                _ => PlanRequest { vetoed: vec![Action::Forward3, Action::Left], ..request(1, r0.memory_snapshot.clone()) },
            };
            let bytes = dreamfly_proto::fuzz::apply(&encode(&valid).unwrap(), &changes);
            match svc.handle_bytes(&bytes) {
                Ok((reply, event)) => {
                    proptest::prop_assert!(reply.validate().is_ok() && event.validate().is_ok());
                    proptest::prop_assert!(encode(&reply).is_ok() && encode(&event).is_ok());
                }
                Err(e) => proptest::prop_assert!(e.validate().is_ok(), "{e:?}"),
            }
        }
    }
}
