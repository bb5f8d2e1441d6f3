//! The paper's Random baseline: a uniformly random K-step chunk, seeded per decision.

use super::service::{Decision, DecisionPolicy};
use crate::memory::MemoryView;
use dreamfly_proto::{Action, PlanRequest, Termination};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub struct RandomBaseline {
    pub k: usize,
    pub seed: u64,
}

fn fnv(s: &str, h: u64) -> u64 {
    s.bytes().fold(h, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

impl DecisionPolicy for RandomBaseline {
    fn model_id(&self) -> String {
        "baseline-random".into()
    }

    fn decide(&self, _memory: MemoryView<'_>, req: &PlanRequest) -> Decision {
        // Same (uav, episode, step) → same chunk: replays and takeovers stay reproducible.
        let key = fnv(&req.episode, fnv(&req.uav, 0xcbf2_9ce4_8422_2325 ^ self.seed));
        let mut rng = ChaCha8Rng::seed_from_u64(key);
        rng.set_stream(req.step as u64);
        let chunk: Vec<Action> = (0..self.k.max(1)).map(|_| Action::ALL[rng.random_range(0..Action::COUNT)]).collect();
        let termination = if chunk[0] == Action::Stop { Termination::ActionStop } else { Termination::None };
        Decision { chunk, p_stop: 0.0, threshold: 1.0, termination }
    }
}
