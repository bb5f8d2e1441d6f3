//! The origin sampler (paper §3.4, Dream's `origin` algorithm) over the K action slots.
//!
//! ξ_0..ξ_S = linspace(1, ε); at step s every unresolved slot is revealed independently with
//! probability ω_s = 1 − ξ_{s+1}/ξ_s (1 on the last step) by a token drawn from the model's
//! distribution restricted to χ(A); revealed slots are never remasked. H^(0) is the χ(A)
//! slice of the all-mask forward. The forward is a pure function of the slot state, so a step
//! in which no slot changed reuses the previous logits instead of running the network again:
//! the result is the same chunk as running every step, with at most K + 1 forwards per UAV
//! (in a batch, only the rows that changed are re-run).

use dreamfly_proto::Action;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// The origin sampler's settings, saved in `policy.json`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamplerConfig {
    /// S, the number of denoising steps.
    pub steps: usize,
    /// ε, the last of the ξ schedule 1 … ε; in (0, 1).
    pub eps: f64,
    /// Softmax temperature for the revealed token; 0 takes the most likely action.
    pub temperature: f64,
    /// Skip forwards for steps that changed nothing (exact; false runs all S forwards).
    pub reuse_unchanged: bool,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        SamplerConfig { steps: 12, eps: 1e-3, temperature: 1.0, reuse_unchanged: true }
    }
}

impl SamplerConfig {
    /// Checks S ≥ 1, ε in (0, 1) and a non-negative temperature.
    pub fn validate(&self) -> Result<(), String> {
        if self.steps == 0 {
            return Err("sampler steps must be at least 1".into());
        }
        if !(self.eps > 0.0 && self.eps < 1.0) || self.temperature.is_nan() || self.temperature < 0.0 {
            return Err(format!("sampler eps {} must be in (0, 1), temperature {} ≥ 0", self.eps, self.temperature));
        }
        Ok(())
    }

    /// ω_s for s = 0..S.
    pub fn transfer_probabilities(&self) -> Vec<f64> {
        let s = self.steps;
        let xi: Vec<f64> = (0..=s).map(|i| 1.0 + (self.eps - 1.0) * i as f64 / s as f64).collect();
        (0..s).map(|i| if i + 1 == s { 1.0 } else { 1.0 - xi[i + 1] / xi[i] }).collect()
    }
}

/// Action logits χ(A)-slices, per sample and slot: `[b][h][a]`.
pub type ActionLogits = Vec<Vec<[f32; Action::COUNT]>>;

/// The sampler's output for a batch.
#[derive(Debug, Clone, PartialEq)]
pub struct Sampled {
    /// The K-action chunk of each sample.
    pub chunks: Vec<Vec<Action>>,
    /// H^(0) per sample, (K × |A|) row-major.
    pub h0: Vec<Vec<f32>>,
    /// Network forwards actually run for the whole batch.
    pub forwards: usize,
}

/// One action from `logits` at `temperature`, never one of `forbidden` (the edge's vetoed
/// moves; Stop and the turns are never among them, so something is always allowed).
fn draw(logits: &[f32; Action::COUNT], temperature: f64, forbidden: &[Action], rng: &mut ChaCha8Rng) -> Action {
    let allowed = |a: usize| !forbidden.contains(&Action::ALL[a]);
    let best = (0..Action::COUNT).filter(|&a| allowed(a)).max_by(|&a, &b| logits[a].total_cmp(&logits[b])).unwrap_or(0);
    if temperature == 0.0 {
        return Action::ALL[best];
    }
    let m = logits[best] as f64;
    let w: Vec<f64> = (0..Action::COUNT)
        .map(|a| if allowed(a) { ((logits[a] as f64 - m) / temperature).exp() } else { 0.0 })
        .collect();
    let mut u = rng.random::<f64>() * w.iter().sum::<f64>();
    for (a, wa) in w.iter().enumerate() {
        u -= wa;
        if u <= 0.0 {
            return Action::ALL[a];
        }
    }
    Action::ALL[best]
}

/// Runs the sampler for a batch; `forward(rows, states)` returns the χ(A) logits of the
/// listed rows (indices into the batch) for their states. Only rows whose slots changed since
/// their last forward are re-run, so a batch costs what its UAVs would cost one by one.
/// `rngs[i]` drives sample i only, so a sample's chunk does not depend on its batch mates.
/// Sample i's first action is none of `forbid_first[i]` (absent: no restriction).
pub fn sample<E>(
    cfg: &SamplerConfig,
    k: usize,
    rngs: &mut [ChaCha8Rng],
    forbid_first: &[&[Action]],
    mut forward: impl FnMut(&[usize], &[Vec<Option<Action>>]) -> Result<ActionLogits, E>,
) -> Result<Sampled, E> {
    let b = rngs.len();
    let mut state: Vec<Vec<Option<Action>>> = vec![vec![None; k]; b];
    let all: Vec<usize> = (0..b).collect();
    let mut logits = forward(&all, &state)?;
    let h0 = logits.iter().map(|slots| slots.iter().flat_map(|a| a.iter().copied()).collect()).collect();
    let mut forwards = 1;
    let omega = cfg.transfer_probabilities();
    let mut dirty = vec![false; b];
    for (s, &w) in omega.iter().enumerate() {
        let rows: Vec<usize> = if s == 0 {
            Vec::new()
        } else if cfg.reuse_unchanged {
            (0..b).filter(|&i| dirty[i]).collect()
        } else {
            all.clone()
        };
        if !rows.is_empty() {
            let states: Vec<Vec<Option<Action>>> = rows.iter().map(|&i| state[i].clone()).collect();
            for (&i, l) in rows.iter().zip(forward(&rows, &states)?) {
                logits[i] = l;
                dirty[i] = false;
            }
            forwards += 1;
        }
        for (i, rng) in rngs.iter_mut().enumerate() {
            for h in 0..k {
                if state[i][h].is_none() && (w >= 1.0 || rng.random::<f64>() < w) {
                    let forbidden = if h == 0 { forbid_first.get(i).copied().unwrap_or_default() } else { &[] };
                    state[i][h] = Some(draw(&logits[i][h], cfg.temperature, forbidden, rng));
                    dirty[i] = true;
                }
            }
        }
    }
    let chunks = state.into_iter().map(|s| s.into_iter().map(|a| a.unwrap_or(Action::Stop)).collect()).collect();
    Ok(Sampled { chunks, h0, forwards })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn transfer_schedule_is_dreams() {
        let cfg = SamplerConfig::default();
        let w = cfg.transfer_probabilities();
        assert_eq!(w.len(), 12);
        let xi = |i: f64| 1.0 + (1e-3 - 1.0) * i / 12.0;
        assert!((w[0] - (1.0 - xi(1.0) / xi(0.0))).abs() < 1e-12);
        assert!((w[10] - (1.0 - xi(11.0) / xi(10.0))).abs() < 1e-12);
        assert_eq!(w[11], 1.0);
        assert!(w.windows(2).all(|p| p[1] > p[0]), "later steps reveal more");
    }

    /// A toy "model" whose logits depend on the state: slot h prefers the action after the
    /// one in slot h − 1.
    fn toy(_rows: &[usize], states: &[Vec<Option<Action>>]) -> Result<ActionLogits, ()> {
        Ok(states
            .iter()
            .map(|s| {
                (0..s.len())
                    .map(|h| {
                        let mut l = [0f32; Action::COUNT];
                        let prev = if h == 0 { 0 } else { s[h - 1].map_or(0, |a| a.id() as usize) };
                        l[(prev + 1) % Action::COUNT] = 3.0;
                        l
                    })
                    .collect()
            })
            .collect())
    }

    #[test]
    fn reusing_unchanged_logits_gives_the_same_chunks_with_fewer_forwards() {
        let mut reused = 0;
        for seed in 0..20 {
            let rngs = || (0..3).map(|i| ChaCha8Rng::seed_from_u64(seed * 10 + i)).collect::<Vec<_>>();
            let exact = SamplerConfig { reuse_unchanged: false, ..Default::default() };
            let a = sample(&exact, 4, &mut rngs(), &[], toy).unwrap();
            let b = sample(&SamplerConfig::default(), 4, &mut rngs(), &[], toy).unwrap();
            assert_eq!(a.chunks, b.chunks);
            assert_eq!(a.h0, b.h0);
            assert_eq!(a.forwards, 12);
            reused += b.forwards;
            let one = sample(&SamplerConfig::default(), 4, &mut [ChaCha8Rng::seed_from_u64(seed)], &[], toy).unwrap();
            assert!(one.forwards <= 5, "{} forwards for one UAV", one.forwards);
        }
        assert!(reused < 20 * 12, "a batch of 3 skipped no forward in 20 runs");
    }

    #[test]
    fn every_slot_is_resolved_and_h0_is_the_all_mask_response() {
        let mut rngs = vec![ChaCha8Rng::seed_from_u64(1)];
        let greedy = SamplerConfig { temperature: 0.0, ..Default::default() };
        let out = sample(&greedy, 4, &mut rngs, &[], toy).unwrap();
        assert_eq!(out.chunks[0].len(), 4);
        // All-mask: every slot sees "no previous action" and prefers id 1.
        for h in 0..4 {
            assert_eq!(out.h0[0][h * Action::COUNT + 1], 3.0);
        }
        assert_eq!(out.chunks[0][0], Action::Forward3);
        // Vetoed moves are never the first action, greedy or not; the other slots are free.
        let vetoed = [Action::Forward3];
        let out = sample(&greedy, 4, &mut [ChaCha8Rng::seed_from_u64(1)], &[&vetoed], toy).unwrap();
        assert_ne!(out.chunks[0][0], Action::Forward3);
        for seed in 0..50 {
            let warm = SamplerConfig { temperature: 1.0, ..Default::default() };
            let vetoed = [Action::Forward3, Action::Forward6, Action::Forward9];
            let out = sample(&warm, 4, &mut [ChaCha8Rng::seed_from_u64(seed)], &[&vetoed], toy).unwrap();
            assert!(!vetoed.contains(&out.chunks[0][0]), "seed {seed}: {:?}", out.chunks[0]);
        }
    }
}
