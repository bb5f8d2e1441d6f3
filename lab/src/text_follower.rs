//! The text follower: a blind, perfect reader of the benchmark's instructions, served behind
//! the same [`DecisionPolicy`] seam as the trained policy.
//!
//! It parses the instruction with the benchmark generator's own grammar
//! ([`dreamfly_sim::instruction_reading`]) and flies the legs it reads, ignoring the image and
//! the memory. It is a measurement of the benchmark, not a method: its success rate is what
//! the text alone decides, the share a policy can reach without looking (and what looking has
//! to add: the ambiguous sizes, the obstacles a slightly wrong leg runs into).

use dreamfly_cloud::serve::service::{Decision, DecisionPolicy, PolicyInput};
use dreamfly_proto::Action;
use dreamfly_sim::instruction_reading::{Reading, parse};

pub struct TextFollower {
    pub reading: Reading,
    /// Actions per reply chunk (the edge executes the first).
    pub k: usize,
}

impl TextFollower {
    /// The chunk at decision `step`: the read plan's next `k` actions, Stop once it is flown.
    fn chunk(&self, instruction: &str, step: usize) -> Vec<Action> {
        let plan = self.reading.actions(&parse(instruction));
        let chunk: Vec<Action> = plan.iter().skip(step).take(self.k.max(1)).copied().collect();
        if chunk.is_empty() { vec![Action::Stop] } else { chunk }
    }
}

impl DecisionPolicy for TextFollower {
    fn model_id(&self) -> String {
        "text-follower".into()
    }

    fn decide_batch(&self, inputs: &[PolicyInput<'_>]) -> Result<Vec<Decision>, String> {
        Ok(inputs
            .iter()
            .map(|input| {
                Decision::without_stop_head(self.chunk(&input.request.instruction, input.request.step as usize))
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn follows_the_read_plan_then_stops() {
        let f = TextFollower { reading: Reading::default(), k: 4 };
        let text = "Fly forward about 15 metres, then bear slightly left. Stop next to the red dome.";
        let plan = [Action::Forward9, Action::Forward6, Action::TurnLeft, Action::Stop];
        assert_eq!(f.chunk(text, 0), plan.to_vec());
        assert_eq!(f.chunk(text, 2), plan[2..].to_vec());
        assert_eq!(f.chunk(text, 3), vec![Action::Stop]);
        assert_eq!(f.chunk(text, 40), vec![Action::Stop]);
        assert_eq!(f.chunk("Hover over the plaza.", 0), vec![Action::Stop]);
    }
}
