//! One plan request in, one reply (and one console event) out.
//!
//! The cloud keeps no per-episode state that matters: the memory M_<t arrives in the
//! request's `memory_snapshot` (absent at step 0) and M_<t+1 leaves in the reply's, so any
//! instance can answer any step. A snapshot whose step does not match the request is
//! refused (`out_of_order`) rather than silently re-based.

use crate::memory::causal::{CausalMemory, MemoryConfig, Observation, SnapshotError};
use crate::memory::{MemoryView, Router};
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
    pub chunk: Vec<Action>,
    pub p_stop: f32,
    pub threshold: f32,
    pub termination: Termination,
}

/// The seam between serving and the model.
pub trait DecisionPolicy: Send + Sync {
    fn model_id(&self) -> String;
    fn decide(&self, memory: MemoryView<'_>, req: &PlanRequest) -> Decision;
}

pub struct PlanService {
    pub router: Arc<dyn Router>,
    pub memory: MemoryConfig,
    pub policy: Arc<dyn DecisionPolicy>,
    /// Router feature size (the memory's slot width).
    pub dim: usize,
    /// Decisions per episode; a request at or past this step is answered with `step_limit`.
    pub max_steps: u32,
}

fn refuse(code: ErrorCode, message: impl Into<String>) -> ErrorReply {
    let mut message: String = message.into();
    message.truncate(dreamfly_proto::messages::MAX_TEXT_BYTES);
    ErrorReply { version: PROTOCOL_VERSION, code, message }
}

impl PlanService {
    /// Decodes and answers one request payload.
    pub fn handle_bytes(&self, payload: &[u8]) -> Result<(PlanReply, DecisionEvent), ErrorReply> {
        let req: PlanRequest = decode(payload).map_err(|e| refuse(ErrorCode::BadRequest, e.to_string()))?;
        self.handle(&req)
    }

    pub fn handle(&self, req: &PlanRequest) -> Result<(PlanReply, DecisionEvent), ErrorReply> {
        let t0 = Instant::now();
        let img = req.image.decode().map_err(|e| refuse(ErrorCode::BadRequest, format!("image: {e}")))?;
        let memory = match &req.memory_snapshot {
            None if req.step == 0 => CausalMemory::new(self.memory.clone(), self.dim),
            None => return Err(refuse(ErrorCode::OutOfOrder, format!("step {} without a memory snapshot", req.step))),
            Some(b) => CausalMemory::restore(b, &self.memory, self.dim)
                .map_err(|e: SnapshotError| refuse(ErrorCode::OutOfOrder, e.to_string()))?,
        };
        if memory.step() != req.step {
            return Err(refuse(
                ErrorCode::OutOfOrder,
                format!("snapshot is at step {}, request at {}", memory.step(), req.step),
            ));
        }
        let instr = self
            .router
            .encode_instruction(&req.instruction)
            .map_err(|e| refuse(ErrorCode::BadRequest, e.to_string()))?;
        let t1 = Instant::now();
        let routed = self
            .router
            .route(&img.pixels, img.width, img.height, &instr)
            .map_err(|e| refuse(ErrorCode::BadRequest, e.to_string()))?;
        let t2 = Instant::now();
        let obs = Observation { routed: &routed, rgb: &img.pixels, width: img.width, height: img.height };
        let mut sampler_s = 0.0;
        let ((decision, summaries), next) = memory.decide(&obs, |view| {
            let s = Instant::now();
            let d = self.policy.decide(view, req);
            sampler_s = s.elapsed().as_secs_f32();
            (d, view.summaries())
        });
        let t3 = Instant::now();
        let mut decision = decision;
        let Some(&first) = decision.chunk.first() else {
            return Err(refuse(
                ErrorCode::Internal,
                format!("policy {} returned an empty chunk", self.policy.model_id()),
            ));
        };
        // OpenFly's limit counts executed decisions: steps 0..max_steps execute, later ones stop.
        if req.step >= self.max_steps && decision.termination == Termination::None {
            decision.termination = Termination::StepLimit;
        }
        let action = if decision.termination == Termination::None { first } else { Action::Stop };
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f32() * 1e3;
        let timing = Timing {
            queue_ms: 0.0,
            router_ms: ms(t1, t2),
            memory_ms: ms(t2, t3) - sampler_s * 1e3,
            sampler_ms: sampler_s * 1e3,
            litestop_ms: 0.0,
            total_ms: ms(t0, Instant::now()),
            batch_size: 1,
        };
        let model_id = self.policy.model_id();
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
            memory_snapshot: Some(ByteBuf::from(next.snapshot())),
            model_id: model_id.clone(),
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
            model_id,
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
mod tests {
    use super::*;
    use crate::memory::test_router::PixelRouter;
    use crate::serve::baseline::RandomBaseline;
    use dreamfly_proto::{ImageEncoding, ImagePayload, Pose, encode};

    struct Empty;
    impl DecisionPolicy for Empty {
        fn model_id(&self) -> String {
            "empty".into()
        }
        fn decide(&self, _: MemoryView<'_>, _: &PlanRequest) -> Decision {
            Decision { chunk: vec![], p_stop: 0.0, threshold: 1.0, termination: Termination::None }
        }
    }

    fn service(policy: Arc<dyn DecisionPolicy>) -> PlanService {
        PlanService { router: Arc::new(PixelRouter), memory: MemoryConfig::default(), policy, dim: 2, max_steps: 3 }
    }

    fn request(step: u32, snapshot: Option<ByteBuf>) -> PlanRequest {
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
        }
    }

    #[test]
    fn snapshots_chain_and_out_of_order_is_refused() {
        let svc = service(Arc::new(RandomBaseline { k: 4, seed: 1 }));
        let (r0, ev) = svc.handle(&request(0, None)).unwrap();
        assert_eq!((r0.chunk.len(), ev.step, r0.timing.batch_size), (4, 0, 1));
        let (r1, _) = svc.handle(&request(1, r0.memory_snapshot.clone())).unwrap();
        assert_eq!(r1.step, 1);
        // Replaying step 0's snapshot at step 2, or skipping the snapshot, is out of order.
        assert_eq!(svc.handle(&request(2, r0.memory_snapshot.clone())).unwrap_err().code, ErrorCode::OutOfOrder);
        assert_eq!(svc.handle(&request(1, None)).unwrap_err().code, ErrorCode::OutOfOrder);
        assert_eq!(
            svc.handle(&request(1, Some(ByteBuf::from(vec![1, 2, 3])))).unwrap_err().code,
            ErrorCode::OutOfOrder
        );
    }

    #[test]
    fn bad_payloads_and_empty_chunks_are_error_replies() {
        let svc = service(Arc::new(RandomBaseline { k: 4, seed: 1 }));
        assert_eq!(svc.handle_bytes(b"\x00garbage").unwrap_err().code, ErrorCode::BadRequest);
        let mut wrong = request(0, None);
        wrong.image = ImagePayload::encode(ImageEncoding::Png, 8, 8, &[0u8; 8 * 8 * 3]).unwrap();
        assert_eq!(svc.handle_bytes(&encode(&wrong).unwrap()).unwrap_err().code, ErrorCode::BadRequest);
        let empty = service(Arc::new(Empty));
        assert_eq!(empty.handle(&request(0, None)).unwrap_err().code, ErrorCode::Internal);
    }

    #[test]
    fn requests_past_the_step_limit_stop() {
        let svc = service(Arc::new(RandomBaseline { k: 4, seed: 1 }));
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
}
