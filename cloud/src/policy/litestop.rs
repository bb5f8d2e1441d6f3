//! LiteStop (paper §3.5): ℓ = W₂ SiLU(W₁ LN(vec H^(0)) + b₁) + b₂ on the frozen policy's
//! all-mask action logits (the lab trains it alone with a λ₊-weighted BCE).

use crate::kernels::{LayerNorm, layer_norm, silu};
use candle_core::{Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder, linear};
use serde::{Deserialize, Serialize};

/// LiteStop's sizes, saved in `litestop.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LiteStopConfig {
    /// K · |A|.
    pub input: usize,
    /// Width of the hidden layer.
    pub hidden: usize,
}

/// The termination head: all-mask action logits H^(0) → one stop logit per decision.
pub struct LiteStop {
    ln: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    /// The sizes it was built with.
    pub cfg: LiteStopConfig,
}

impl LiteStop {
    /// The head's layers (`ln`, `fc1`, `fc2`) under `vb`; zero sizes are refused.
    pub fn new(vb: VarBuilder, cfg: &LiteStopConfig) -> Result<Self> {
        if cfg.input == 0 || cfg.hidden == 0 {
            candle_core::bail!("LiteStop input and hidden must be positive");
        }
        Ok(LiteStop {
            ln: layer_norm(cfg.input, 1e-5, vb.pp("ln"))?,
            fc1: linear(cfg.input, cfg.hidden, vb.pp("fc1"))?,
            fc2: linear(cfg.hidden, 1, vb.pp("fc2"))?,
            cfg: cfg.clone(),
        })
    }

    /// (b, K·|A|) → stop logits (b).
    pub fn forward(&self, h0: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&silu(&self.fc1.forward(&self.ln.forward(h0)?)?)?)?.squeeze(1)
    }
}

/// σ(x) = 1 / (1 + e^−x): a stop logit to the stop probability compared with η.
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sigmoid_is_the_logistic() {
        assert!((sigmoid(0.0) - 0.5).abs() < 1e-7);
        assert!((sigmoid(4.0) + sigmoid(-4.0) - 1.0).abs() < 1e-6);
    }
}
