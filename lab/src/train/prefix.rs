//! Prefix memories for training: M_<t at every step of a recorded trajectory.
//!
//! Training and deployment share the operator and the temporal boundary; only the history
//! differs (expert frames here, the agent's own frames in flight). This runs exactly the
//! deployment path — [`CausalMemory::decide`] — recording what each decision would read.

use dreamfly_cloud::memory::causal::{CausalMemory, MemoryConfig, Observation, SlotTensor};
use dreamfly_cloud::memory::router::{Router, RouterError, RouterOutput};

/// One recorded RGB8 frame.
pub struct RecordedFrame<'a> {
    pub rgb: &'a [u8],
    pub width: u32,
    pub height: u32,
}

/// Decision t's inputs from the memory side: the router's view of O_t and M_<t.
pub struct PrefixStep {
    pub routed: RouterOutput,
    pub memory: SlotTensor,
}

/// `out[t]` is what decision t reads, for t = 0..frames.len().
pub fn prefix_memories(
    router: &dyn Router,
    cfg: &MemoryConfig,
    instruction: &str,
    frames: &[RecordedFrame<'_>],
    dim: usize,
) -> Result<Vec<PrefixStep>, RouterError> {
    let instr = router.encode_instruction(instruction)?;
    let mut mem = CausalMemory::new(cfg.clone(), dim);
    let mut out = Vec::with_capacity(frames.len());
    for f in frames {
        let routed = router.route(f.rgb, f.width, f.height, &instr)?;
        let (memory, next) = mem
            .decide(&Observation { routed: &routed, rgb: f.rgb, width: f.width, height: f.height }, |view| {
                view.tensor()
            });
        out.push(PrefixStep { routed, memory });
        mem = next;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use dreamfly_cloud::memory::test_router::PixelRouter;

    #[test]
    fn prefix_memories_equal_the_online_run() {
        let mut frames_px = Vec::new();
        for t in 0..6u8 {
            let mut px = vec![10u8; 16 * 3];
            let k = (t as usize % 3) + 5;
            px[k * 3] = 240;
            px[k * 3 + 1] = if t % 2 == 0 { 200 } else { 10 };
            frames_px.push(px);
        }
        let frames: Vec<RecordedFrame> =
            frames_px.iter().map(|p| RecordedFrame { rgb: p, width: 4, height: 4 }).collect();
        let cfg = MemoryConfig::default();
        let prefix = prefix_memories(&PixelRouter, &cfg, "go", &frames, 2).unwrap();
        assert_eq!(prefix.len(), 6);
        assert!(prefix[0].memory.valid.iter().all(|v| *v == 0.0), "M_<0 is empty");
        assert!(prefix[5].memory.valid.contains(&1.0), "the bright patches were written");
        // Online, one decision at a time, through the same operator.
        let instr = PixelRouter.encode_instruction("go").unwrap();
        let mut mem = CausalMemory::new(cfg, 2);
        for (t, f) in frames.iter().enumerate() {
            assert_eq!(mem.view().tensor(), prefix[t].memory, "step {t}");
            let routed = PixelRouter.route(f.rgb, 4, 4, &instr).unwrap();
            assert_eq!(routed, prefix[t].routed);
            mem = mem.decide(&Observation { routed: &routed, rgb: f.rgb, width: 4, height: 4 }, |_| ()).1;
        }
        assert!(prefix_memories(&PixelRouter, &MemoryConfig::default(), " ", &frames, 2).is_err());
    }
}
