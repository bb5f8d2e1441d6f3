//! How well a policy fits the expert on the expert's own states (teacher forcing).
//!
//! Closed-loop SR mixes two failures: deciding wrongly on states like the training data, and
//! drifting into states the data never had. This measures the first alone: every decision
//! step of an expert split, with the expert's history and memory, scored by the slot-0
//! distribution of the single all-mask forward (H^(0), what LiteStop reads). Arg-max accuracy
//! and p(a*) are what a temperature-0 and a temperature-1 draw of â⁰ would get right if slot 0
//! were revealed first; the episode figures say how far along a route that carries.

use crate::train::data::StepCache;
use crate::train::policy::all_mask_logits;
use dreamfly_cloud::policy::model::DreamFlyPolicy;
use dreamfly_proto::Action;

/// The fit over a set of expert episodes.
#[derive(Debug, Clone, PartialEq)]
pub struct Fit {
    pub episodes: usize,
    pub steps: usize,
    /// confusion[expert][arg-max] over the steps.
    pub confusion: [[usize; Action::COUNT]; Action::COUNT],
    /// Σ over steps of p(a*_t) and of −ln p(a*_t), slot 0, softmax over χ(A).
    pub sum_p: f64,
    pub sum_nll: f64,
    /// Episodes whose every step's arg-max is the expert's action.
    pub episodes_all_correct: usize,
    /// Σ over episodes of the fraction of its steps before the first arg-max error.
    pub sum_prefix_fraction: f64,
    /// Σ over episodes of Π_t p(a*_t): the chance that drawing â⁰ at temperature 1 replays
    /// the whole route.
    pub sum_replay_p: f64,
}

impl Fit {
    pub fn accuracy(&self) -> f64 {
        let right: usize = (0..Action::COUNT).map(|a| self.confusion[a][a]).sum();
        right as f64 / self.steps.max(1) as f64
    }

    pub fn mean_p(&self) -> f64 {
        self.sum_p / self.steps.max(1) as f64
    }

    pub fn mean_nll(&self) -> f64 {
        self.sum_nll / self.steps.max(1) as f64
    }

    /// Recall of one expert action: (steps where the expert chose it, arg-max accuracy there).
    pub fn recall(&self, a: Action) -> (usize, f64) {
        let row = &self.confusion[a.id() as usize];
        let n: usize = row.iter().sum();
        (n, row[a.id() as usize] as f64 / n.max(1) as f64)
    }

    pub fn all_correct_rate(&self) -> f64 {
        self.episodes_all_correct as f64 / self.episodes.max(1) as f64
    }

    pub fn mean_prefix_fraction(&self) -> f64 {
        self.sum_prefix_fraction / self.episodes.max(1) as f64
    }

    pub fn mean_replay_p(&self) -> f64 {
        self.sum_replay_p / self.episodes.max(1) as f64
    }
}

/// Softmax of one slot's action logits and the arg-max.
fn slot_distribution(logits: &[f32]) -> (Vec<f64>, usize) {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let e: Vec<f64> = logits.iter().map(|&l| ((l - max) as f64).exp()).collect();
    let z: f64 = e.iter().sum();
    let best = logits.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map_or(0, |(i, _)| i);
    (e.into_iter().map(|x| x / z).collect(), best)
}

/// The fit on the given episodes of `cache` (indices into `cache.episodes()`).
pub fn expert_state_fit(model: &DreamFlyPolicy, cache: &StepCache, episodes: &[usize]) -> candle_core::Result<Fit> {
    let mut fit = Fit {
        episodes: 0,
        steps: 0,
        confusion: [[0; Action::COUNT]; Action::COUNT],
        sum_p: 0.0,
        sum_nll: 0.0,
        episodes_all_correct: 0,
        sum_prefix_fraction: 0.0,
        sum_replay_p: 0.0,
    };
    for &e in episodes {
        let Some(ep) = cache.episodes().get(e) else {
            candle_core::bail!("episode {e} is not in the cache ({} episodes)", cache.episodes().len());
        };
        let n = ep.actions.len();
        let idx: Vec<usize> = (ep.first..ep.first + n).collect();
        let h0 = all_mask_logits(model, cache, &idx)?;
        let mut first_error = None;
        let mut log_replay = 0.0;
        for (t, row) in h0.iter().enumerate() {
            let (p, best) = slot_distribution(&row[..Action::COUNT]);
            let want = ep.expert_action(t).id() as usize;
            fit.confusion[want][best] += 1;
            let pw = p[want].max(1e-12);
            fit.sum_p += pw;
            fit.sum_nll -= pw.ln();
            log_replay += pw.ln();
            if best != want && first_error.is_none() {
                first_error = Some(t);
            }
        }
        fit.steps += n;
        fit.episodes += 1;
        fit.episodes_all_correct += usize::from(first_error.is_none());
        fit.sum_prefix_fraction += first_error.unwrap_or(n) as f64 / n.max(1) as f64;
        fit.sum_replay_p += log_replay.exp();
    }
    Ok(fit)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slot_distribution_is_a_softmax_with_its_arg_max() {
        let (p, best) = slot_distribution(&[0.0, 2f32.ln(), 0.0]);
        assert_eq!(best, 1);
        assert!((p[1] - 0.5).abs() < 1e-9 && (p[0] - 0.25).abs() < 1e-9, "{p:?}");
        // Large logits do not overflow.
        let (p, best) = slot_distribution(&[1000.0, 0.0]);
        assert_eq!(best, 0);
        assert!((p[0] - 1.0).abs() < 1e-9);
    }

    #[test]
    fn fit_ratios_follow_the_counts() {
        let mut confusion = [[0; Action::COUNT]; Action::COUNT];
        confusion[1][1] = 3;
        confusion[1][2] = 1;
        confusion[0][0] = 4;
        let fit = Fit {
            episodes: 2,
            steps: 8,
            confusion,
            sum_p: 4.0,
            sum_nll: 8.0,
            episodes_all_correct: 1,
            sum_prefix_fraction: 1.5,
            sum_replay_p: 0.5,
        };
        assert!((fit.accuracy() - 7.0 / 8.0).abs() < 1e-12);
        assert_eq!(fit.recall(Action::Forward3), (4, 0.75));
        assert_eq!(fit.recall(Action::Stop), (4, 1.0));
        assert_eq!(fit.recall(Action::TurnLeft).0, 0);
        assert_eq!((fit.mean_p(), fit.mean_nll(), fit.all_correct_rate()), (0.5, 1.0, 0.5));
        assert_eq!((fit.mean_prefix_fraction(), fit.mean_replay_p()), (0.75, 0.25));
    }
}
