//! Layer normalisation over the last dimension as one fused CPU loop with a backward pass.
//!
//! candle-nn's fused layer norm is applied with `apply_op3_no_bwd`: its output is a constant to
//! autograd, which in a pre-LN transformer stops every gradient at the final norm (**every
//! policy checkpoint trained before this module existed learned only its LM head**,
//! docs/policy.md). It also hands every row to rayon, whatever the size: at batch 1 a decision's
//! norms are a few dozen rows of 128, where the hand-off and the idle worker's `sched_yield` cost
//! more than the arithmetic, and a second thread made the pass slower. This op runs on the
//! calling thread below [`PARALLEL_MIN`] elements and in blocks of rows above it, takes the
//! variance of the centred row (two passes, not E[x²] − mean²), and has the layer norm's
//! Jacobian as its backward, so serving and training run the same forward.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp3, D, Layout, Module, Result, Shape, Tensor, bail};
use candle_nn::{Init, VarBuilder};
use rayon::prelude::*;

use super::exp::{avx2_dispatch, lane_fold};

/// Below this many elements the whole norm runs on the calling thread; above it, each rayon
/// task gets rows of at least a quarter of this.
const PARALLEL_MIN: usize = 1 << 16;

/// Layer norm over the last dimension with a learned scale and shift (built by [`layer_norm`]).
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
        x.contiguous()?.apply_op3(&self.weight, &self.bias, FusedLayerNorm { eps: self.eps as f32 })
    }
}

struct FusedLayerNorm {
    eps: f32,
}

/// The contiguous elements of a tensor's storage, or an error naming which one is strided.
fn contiguous<'a>(all: &'a [f32], layout: &Layout, what: &str) -> Result<&'a [f32]> {
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&all[start..end]),
        None => bail!("layer norm: the {what} must be contiguous"),
    }
}

impl CustomOp3 for FusedLayerNorm {
    fn name(&self) -> &'static str {
        "dreamfly-layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(x), CpuStorage::F32(w), CpuStorage::F32(b)) = (s1, s2, s3) else {
            bail!("layer norm: f32 only, got {:?}, {:?}, {:?}", s1.dtype(), s2.dtype(), s3.dtype())
        };
        let (x, w, b) = (contiguous(x, l1, "input")?, contiguous(w, l2, "scale")?, contiguous(b, l3, "shift")?);
        let width = l1.dims().last().copied().unwrap_or(0);
        if l2.dims() != [width] || l3.dims() != [width] {
            bail!("layer norm: input width {width}, scale {:?}, shift {:?}", l2.dims(), l3.dims());
        }
        let mut y = vec![0f32; x.len()];
        if width > 0 {
            let eps = self.eps;
            let rows = |x: &[f32], y: &mut [f32]| {
                x.chunks_exact(width).zip(y.chunks_exact_mut(width)).for_each(|(x, y)| norm_row(x, w, b, eps, y))
            };
            if x.len() < PARALLEL_MIN {
                rows(x, &mut y);
            } else {
                let block = (PARALLEL_MIN / 4).div_ceil(width) * width;
                x.par_chunks(block).zip(y.par_chunks_mut(block)).for_each(|(x, y)| rows(x, y));
            }
        }
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    /// With x̂ = (x − μ)/σ and ĝ = g ⊙ w: dx = (ĝ − mean(ĝ) − x̂ · mean(ĝ ⊙ x̂)) / σ,
    /// dw = Σ_rows g ⊙ x̂, db = Σ_rows g.
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _y: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let centred = x.broadcast_sub(&x.mean_keepdim(D::Minus1)?)?;
        let inv_std = (centred.sqr()?.mean_keepdim(D::Minus1)? + self.eps as f64)?.sqrt()?.recip()?;
        let x_hat = centred.broadcast_mul(&inv_std)?;
        let g_hat = g.broadcast_mul(w)?;
        let dx = g_hat
            .broadcast_sub(&g_hat.mean_keepdim(D::Minus1)?)?
            .sub(&x_hat.broadcast_mul(&(&g_hat * &x_hat)?.mean_keepdim(D::Minus1)?)?)?
            .broadcast_mul(&inv_std)?;
        let over_rows = |t: &Tensor| t.reshape(((), w.dim(0)?))?.sum(0);
        Ok((Some(dx), Some(over_rows(&(g * &x_hat)?)?), Some(over_rows(g)?)))
    }
}

avx2_dispatch!(fn norm_row(x: &[f32], w: &[f32], b: &[f32], eps: f32, y: &mut [f32]) => norm_row_body);

/// y = (x − mean) / √(var + eps) · w + b for one row.
#[inline(always)]
fn norm_row_body(x: &[f32], w: &[f32], b: &[f32], eps: f32, y: &mut [f32]) {
    let n = x.len() as f32;
    let mean = lane_fold(x, 0.0, |a, v| a + v) / n;
    y.iter_mut().zip(x).for_each(|(y, x)| *y = (x - mean) * (x - mean));
    let inv_std = 1.0 / (lane_fold(y, 0.0, |a, v| a + v) / n + eps).sqrt();
    for (((y, x), w), b) in y.iter_mut().zip(x).zip(w).zip(b) {
        *y = (x - mean) * inv_std * w + b;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::max_diff;
    use candle_core::{DType, Device, Var};
    use candle_nn::VarMap;

    /// The same function in candle's differentiable ops, for reference.
    fn plain(x: &Tensor, w: &Tensor, b: &Tensor) -> Tensor {
        let centred = x.broadcast_sub(&x.mean_keepdim(D::Minus1).unwrap()).unwrap();
        let var = centred.sqr().unwrap().mean_keepdim(D::Minus1).unwrap();
        let x_hat = centred.broadcast_div(&(var + 1e-5).unwrap().sqrt().unwrap()).unwrap();
        x_hat.broadcast_mul(w).unwrap().broadcast_add(b).unwrap()
    }

    #[test]
    fn forward_matches_candle_and_every_gradient_matches_autograd() {
        let dev = Device::Cpu;
        // Below and above the size at which rows go to rayon.
        for (rows, width) in [(2 * 3, 6), (3, 128), (700, 128), (33, 1000)] {
            let varmap = VarMap::new();
            let ln = layer_norm(width, 1e-5, VarBuilder::from_varmap(&varmap, DType::F32, &dev)).unwrap();
            for var in varmap.all_vars() {
                var.set(&Tensor::randn(0.5f32, 0.5, width, &dev).unwrap()).unwrap();
            }
            let x = Var::from_tensor(&Tensor::randn(1f32, 2.0, (rows, 1, width), &dev).unwrap()).unwrap();
            let ours = ln.forward(x.as_tensor()).unwrap();
            let fused = candle_nn::ops::layer_norm(x.as_tensor(), &ln.weight, &ln.bias, 1e-5).unwrap();
            assert!(max_diff(&ours, &fused) < 1e-5, "forward differs by {}", max_diff(&ours, &fused));
            let g = Tensor::randn(0f32, 1.0, (rows, 1, width), &dev).unwrap();
            let grads = |y: &Tensor| y.mul(&g).unwrap().sum_all().unwrap().backward().unwrap();
            let (g_ours, g_plain) = (grads(&ours), grads(&plain(x.as_tensor(), &ln.weight, &ln.bias)));
            for (t, what) in [(x.as_tensor(), "input"), (&ln.weight, "scale"), (&ln.bias, "shift")] {
                let (a, b) = (g_ours.get(t).unwrap(), g_plain.get(t).unwrap());
                let size = b.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
                assert!(size > 1e-3 && max_diff(a, b) < 1e-4 * size.max(1.0), "{what} gradient ({rows}×{width})");
            }
        }
    }

    #[test]
    fn the_avx2_loop_gives_the_same_bits_as_the_baseline_one() {
        let x: Vec<f32> = (0..203).map(|i| ((i * 37 % 101) as f32 - 50.0) / 7.0).collect();
        let w: Vec<f32> = (0..203).map(|i| 1.0 + (i % 5) as f32 / 10.0).collect();
        let b: Vec<f32> = (0..203).map(|i| (i % 3) as f32 - 1.0).collect();
        let (mut wide, mut base) = (vec![0f32; 203], vec![0f32; 203]);
        norm_row(&x, &w, &b, 1e-5, &mut wide);
        norm_row_body(&x, &w, &b, 1e-5, &mut base);
        assert_eq!(wide, base);
    }

    #[test]
    fn a_constant_row_gives_the_shift_and_odd_inputs_are_refused() {
        let dev = Device::Cpu;
        let ln = LayerNorm {
            weight: Tensor::new(&[2f32, 2., 2.], &dev).unwrap(),
            bias: Tensor::new(&[0.5f32, -1., 0.], &dev).unwrap(),
            eps: 1e-5,
        };
        let y = ln.forward(&Tensor::new(&[[3f32, 3., 3.]], &dev).unwrap()).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(y, [[0.5, -1., 0.]]);
        let strided = Tensor::randn(0f32, 1.0, (3, 5), &dev).unwrap().t().unwrap();
        let y = ln.forward(&strided).unwrap();
        assert_eq!(max_diff(&y, &ln.forward(&strided.contiguous().unwrap()).unwrap()), 0.0, "a transposed input");
        let wrong_width = Tensor::zeros((2, 4), DType::F32, &dev).unwrap();
        assert!(ln.forward(&wrong_width).unwrap_err().to_string().contains("input width 4"));
        let ints = Tensor::new(&[[1u32, 2, 3]], &dev).unwrap();
        assert!(ln.forward(&ints).is_err());
    }
}
