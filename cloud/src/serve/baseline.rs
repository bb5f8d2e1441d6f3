//! The paper's stochastic baselines: Random (uniform actions) and Action Sampling (actions
//! drawn from the training set's empirical distribution), seeded per decision.

use super::service::{Decision, DecisionPolicy, PolicyInput};
use crate::rng::decision_rng;
use dreamfly_proto::Action;
use rand::Rng;

/// Draws each chunk slot from `weights` (uniform for Random).
pub struct SamplingBaseline {
    /// The model id its replies carry.
    pub name: String,
    /// Chunk length (at least 1 is drawn).
    pub k: usize,
    /// Seed of every decision's generator (`decision_rng`).
    pub seed: u64,
    /// Unnormalised probability of each action id.
    pub weights: [f64; Action::COUNT],
}

impl SamplingBaseline {
    /// Random: every action equally likely.
    pub fn random(k: usize, seed: u64) -> Self {
        SamplingBaseline { name: "baseline-random".into(), k, seed, weights: [1.0; Action::COUNT] }
    }

    /// Action Sampling: the empirical action distribution of `episodes`' labels.
    pub fn action_sampling<'a>(k: usize, seed: u64, labels: impl IntoIterator<Item = &'a Action>) -> Self {
        let mut weights = [0.0; Action::COUNT];
        for a in labels {
            weights[a.id() as usize] += 1.0;
        }
        SamplingBaseline { name: "baseline-action-sampling".into(), k, seed, weights }
    }

    fn draw(&self, rng: &mut impl Rng) -> Action {
        let total: f64 = self.weights.iter().sum();
        let mut u = rng.random::<f64>() * total;
        for (i, w) in self.weights.iter().enumerate() {
            u -= w;
            if u < 0.0 {
                return Action::ALL[i];
            }
        }
        Action::Stop
    }
}

impl DecisionPolicy for SamplingBaseline {
    fn model_id(&self) -> String {
        self.name.clone()
    }

    fn decide_batch(&self, inputs: &[PolicyInput<'_>]) -> Result<Vec<Decision>, String> {
        let total: f64 = self.weights.iter().sum();
        if total.is_nan() || total <= 0.0 {
            return Err(format!("{}: no action has positive weight", self.name));
        }
        Ok(inputs
            .iter()
            .map(|input| {
                // Same (uav, episode, step) → same chunk: replays and takeovers stay reproducible.
                let mut rng = decision_rng(self.seed, input.request);
                let mut chunk: Vec<Action> = (0..self.k.max(1)).map(|_| self.draw(&mut rng)).collect();
                // A vetoed first move is drawn again (a baseline that can draw nothing else stops).
                let vetoed = &input.request.vetoed;
                if vetoed.contains(&chunk[0]) {
                    chunk[0] =
                        (0..256).map(|_| self.draw(&mut rng)).find(|a| !vetoed.contains(a)).unwrap_or(Action::Stop);
                }
                Decision::without_stop_head(chunk)
            })
            .collect())
    }
}
