//! L_act (paper §3.4): all K slots masked, valid-prefix mask v, CAR context coefficient c,
//! horizon weight γ^h, cross-entropy over the full vocabulary, normalised by Σ v·c·γ^h.

use candle_core::{D, Result, Tensor};
use dreamfly_cloud::policy::tokens::{Layout, PolicyVocab};
use dreamfly_proto::Action;

/// v_{t,h} = 1[h < min(K, T − t)].
pub fn valid_prefix(t: usize, trajectory_len: usize, k: usize) -> Vec<bool> {
    let l = k.min(trajectory_len.saturating_sub(t));
    (0..k).map(|h| h < l).collect()
}

/// ā*_{t,h}: the stored actions from t, padded with Stop past the end.
pub fn padded_targets(actions: &[Action], t: usize, k: usize) -> Vec<Action> {
    (0..k).map(|h| actions.get(t + h).copied().unwrap_or(Action::Stop)).collect()
}

/// κ_ij = β/2 (1 − β)^{|i−j|−1} for i ≠ j, 0 on the diagonal.
pub fn kernel(i: usize, j: usize, beta: f64) -> f64 {
    if i == j { 0.0 } else { beta / 2.0 * (1.0 - beta).powi((i.abs_diff(j) - 1) as i32) }
}

/// c_{t,h} = max(1e-6, Σ_{i∈U_t} κ_{i,q_h}); U_t = valid non-action positions (image
/// tokens, [BOS], words, [ASSIST], and in the reader's layout the executed actions after it),
/// i.e. everything before slot 0. Action slots, including unsupervised tail slots, and padding
/// are not in U_t.
pub fn context_coefficient(layout: &Layout, h: usize, beta: f64) -> f64 {
    let q = layout.query(h);
    (0..layout.first_slot()).map(|i| kernel(i, q, beta)).sum::<f64>().max(1e-6)
}

/// Per-slot weights v·c·γ^h for one decision step and its targets χ(ā*).
pub fn slot_weights(
    layout: &Layout,
    vocab: &PolicyVocab,
    actions: &[Action],
    t: usize,
    beta: f64,
    gamma: f64,
) -> (Vec<u32>, Vec<f32>) {
    let v = valid_prefix(t, actions.len(), layout.k);
    let targets = padded_targets(actions, t, layout.k).into_iter().map(|a| vocab.action(a)).collect();
    let weights = (0..layout.k)
        .map(|h| if v[h] { (context_coefficient(layout, h, beta) * gamma.powi(h as i32)) as f32 } else { 0.0 })
        .collect();
    (targets, weights)
}

/// The weighted mean CE: `logits` (b, K, |V|), `targets` (b·K) u32, `weights` (b·K) f32.
pub fn l_act(logits: &Tensor, targets: &Tensor, weights: &Tensor) -> Result<Tensor> {
    let (b, k, v) = logits.dims3()?;
    let logp = candle_nn::ops::log_softmax(&logits.reshape((b * k, v))?, D::Minus1)?;
    let nll = logp.gather(&targets.unsqueeze(1)?, 1)?.squeeze(1)?.neg()?; // (b·K)
    let total = weights.sum_all()?.to_scalar::<f32>()?;
    if total <= 0.0 {
        candle_core::bail!("L_act: the batch has no supervised slot");
    }
    (nll * weights)?.sum_all()? / total as f64
}

/// −mean[λ₊ y log σ(ℓ) + (1 − y) log(1 − σ(ℓ))], computed with softplus for stability.
pub fn stop_loss(logits: &Tensor, labels: &Tensor, lambda_pos: f64) -> Result<Tensor> {
    // −log σ(ℓ) = softplus(−ℓ), −log(1 − σ(ℓ)) = softplus(ℓ).
    let softplus = |x: &Tensor| -> Result<Tensor> { x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()? };
    let pos = (softplus(&logits.neg()?)? * labels)?;
    let neg = (softplus(logits)? * (1.0 - labels)?)?;
    ((pos * lambda_pos)? + neg)?.mean_all()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn valid_prefix_covers_the_stored_sequence_only() {
        assert_eq!(valid_prefix(0, 10, 4), vec![true; 4]);
        assert_eq!(valid_prefix(8, 10, 4), vec![true, true, false, false]);
        // The last stored action (the expert's Stop) is supervised; the padding is not.
        assert_eq!(valid_prefix(9, 10, 4), vec![true, false, false, false]);
        let acts = [Action::Forward9, Action::Stop];
        assert_eq!(padded_targets(&acts, 1, 3), vec![Action::Stop; 3]);
        assert_eq!(padded_targets(&acts, 0, 2), vec![Action::Forward9, Action::Stop]);
    }

    #[test]
    fn car_coefficient_matches_a_hand_sum() {
        // 2 image tokens + BOS + 1 word: positions 0..=4, ASSIST at 4; K = 2.
        let l = Layout { image_tokens: 2, text_tokens: 1, executed: 0, k: 2 };
        let beta = 0.1;
        // h = 0: q = 4 (ASSIST itself, κ = 0); neighbours at distance 1..4.
        let c0 = 0.05 * (1.0 + 0.9 + 0.81 + 0.729);
        assert!((context_coefficient(&l, 0, beta) - c0).abs() < 1e-12);
        // h = 1: q = 5 (slot 0, not in U): context at distance 1..5.
        let c1 = 0.05 * (1.0 + 0.9 + 0.81 + 0.729 + 0.6561);
        assert!((context_coefficient(&l, 1, beta) - c1).abs() < 1e-12);
        assert_eq!(kernel(3, 3, beta), 0.0);
        // No context at all still gives a positive floor.
        let empty = Layout { image_tokens: 0, text_tokens: 0, executed: 0, k: 1 };
        assert!(context_coefficient(&empty, 0, 1.0) >= 1e-6);
    }

    #[test]
    fn l_act_is_normalised_by_the_weights() {
        let dev = Device::Cpu;
        // Two slots, |V| = 2; slot 0 uniform (CE ln 2), slot 1 certain of the target (CE ≈ 0).
        let logits = Tensor::new(&[[[0f32, 0.0], [0.0, 50.0]]], &dev).unwrap();
        let targets = Tensor::new(&[0u32, 1], &dev).unwrap();
        let w = Tensor::new(&[0.5f32, 0.25], &dev).unwrap();
        let l = l_act(&logits, &targets, &w).unwrap().to_scalar::<f32>().unwrap();
        let want = (0.5 * 2f32.ln()) / 0.75;
        assert!((l - want).abs() < 1e-5, "{l} vs {want}");
        // A weight of zero removes a slot entirely.
        let w = Tensor::new(&[0f32, 1.0], &dev).unwrap();
        assert!(l_act(&logits, &targets, &w).unwrap().to_scalar::<f32>().unwrap() < 1e-5);
        let none = Tensor::new(&[0f32, 0.0], &dev).unwrap();
        assert!(l_act(&logits, &targets, &none).is_err());
    }

    #[test]
    fn slot_weights_combine_v_c_and_gamma() {
        let l = Layout { image_tokens: 2, text_tokens: 1, executed: 0, k: 3 };
        let vocab = PolicyVocab::from_word_count(5);
        let acts = [Action::Forward3, Action::Stop];
        let (t, w) = slot_weights(&l, &vocab, &acts, 0, 0.1, 0.7);
        assert_eq!(t, vec![vocab.action(Action::Forward3), vocab.action(Action::Stop), vocab.action(Action::Stop)]);
        assert!((w[0] as f64 - context_coefficient(&l, 0, 0.1)).abs() < 1e-6);
        assert!((w[1] as f64 - 0.7 * context_coefficient(&l, 1, 0.1)).abs() < 1e-6);
        assert_eq!(w[2], 0.0);
    }

    #[test]
    fn stop_loss_weights_positives() {
        let dev = Device::Cpu;
        let l = Tensor::new(&[0f32, 0.0], &dev).unwrap();
        let y = Tensor::new(&[1f32, 0.0], &dev).unwrap();
        let got = stop_loss(&l, &y, 4.0).unwrap().to_scalar::<f32>().unwrap();
        let want = (4.0 * 2f32.ln() + 2f32.ln()) / 2.0;
        assert!((got - want).abs() < 1e-5);
    }
}
