//! Layer normalisation that trains.
//!
//! candle-nn's `LayerNorm::forward` runs a fused kernel, applied with `apply_op3_no_bwd`,
//! whenever its input is contiguous: the output is a constant to autograd. In a pre-LN
//! transformer that stops every gradient at the final norm, so **every policy checkpoint
//! trained before this module existed learned only its LM head** (and LiteStop only its
//! layers after the norm), on top of a randomly initialised network (docs/policy.md). This
//! norm computes the same function: the fused kernel when nothing upstream needs a gradient
//! (serving, evaluation), candle's differentiable ops when something does (training).

use candle_core::{D, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

/// Layer norm over the last dimension with a learned scale and shift (built by [`layer_norm`]):
/// the fused kernel when no gradient is needed, differentiable ops when one is.
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

/// A layer norm over the last dimension of width `size`; tensors named like candle-nn's
/// (`weight`, `bias`), so existing checkpoints load unchanged.
pub fn layer_norm(size: usize, eps: f64, vb: VarBuilder) -> Result<LayerNorm> {
    Ok(LayerNorm {
        weight: vb.get_with_hints(size, "weight", Init::Const(1.0))?,
        bias: vb.get_with_hints(size, "bias", Init::Const(0.0))?,
        eps,
    })
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if !(x.track_op() || self.weight.track_op() || self.bias.track_op()) {
            return candle_nn::ops::layer_norm(&x.contiguous()?, &self.weight, &self.bias, self.eps as f32);
        }
        let centred = x.broadcast_sub(&x.mean_keepdim(D::Minus1)?)?;
        let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
        centred.broadcast_div(&(var + self.eps)?.sqrt()?)?.broadcast_mul(&self.weight)?.broadcast_add(&self.bias)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};
    use candle_nn::VarMap;

    #[test]
    fn the_training_path_computes_the_fused_function_and_passes_gradients() {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let ln = layer_norm(6, 1e-5, VarBuilder::from_varmap(&varmap, DType::F32, &dev)).unwrap();
        for var in varmap.all_vars() {
            var.set(&Tensor::randn(0.5f32, 0.5, 6, &dev).unwrap()).unwrap();
        }
        let x = Var::from_tensor(&Tensor::randn(1f32, 2.0, (2, 3, 6), &dev).unwrap()).unwrap();
        let trained = ln.forward(x.as_tensor()).unwrap();
        let fused = candle_nn::ops::layer_norm(x.as_tensor(), &ln.weight, &ln.bias, 1e-5).unwrap();
        let diff = (&trained - &fused).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(diff < 1e-5, "{diff}");
        let w = Tensor::randn(0f32, 1.0, (2, 3, 6), &dev).unwrap();
        let grads = (&trained * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let norm = |t: &Tensor| grads.get(t).map(|g| g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap());
        assert!(norm(x.as_tensor()).is_some_and(|g| g > 0.0), "no gradient to the input");
        assert!(norm(&ln.weight).is_some_and(|g| g > 0.0), "no gradient to the scale");
        // Serving: plain tensors take the fused kernel, with the same result.
        let plain = LayerNorm { weight: ln.weight.detach(), bias: ln.bias.detach(), eps: 1e-5 };
        let served = plain.forward(&x.as_tensor().detach()).unwrap();
        let diff = (&served - &fused).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(diff, 0.0);
    }
}
