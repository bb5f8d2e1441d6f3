//! The CPU kernels the networks share where candle's are slow or do not train: a fused masked
//! softmax and SiLU (with backward passes), a layer norm that passes gradients, and the
//! vectorisable exp and AVX2 dispatch the fused loops use. The policy and the router's dual
//! encoder both run on them, so serving, training and the memory see the same numbers.

mod exp;
mod norm;
mod silu;
mod softmax;

pub use norm::{LayerNorm, layer_norm};
pub use silu::silu;
pub use softmax::masked_softmax;

/// The largest absolute difference between two tensors of one shape (the kernels' tests).
#[cfg(test)]
pub(crate) fn max_diff(a: &candle_core::Tensor, b: &candle_core::Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
}
