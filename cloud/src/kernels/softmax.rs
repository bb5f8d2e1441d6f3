//! Attention weights softmax(scale · scores + bias) over the last dimension, as one fused CPU
//! loop with a backward pass.
//!
//! candle-nn's fused `softmax_last_dim` is applied with `apply_op1_no_bwd`: its output is a
//! constant to autograd, so attention built on it passes **no gradient to the query and key
//! projections** — every policy checkpoint trained before this op existed learned its values,
//! FFNs and embeddings, but attended with the random (and weight-decayed) projections of its
//! initialisation (docs/policy.md). This op has the softmax Jacobian as its backward, uses the
//! vectorisable exp of `super::exp`, and folds the 1/√d scale and the mask bias into the same
//! pass: as separate tensor ops they read and wrote the (b, heads, n, m) scores twice more.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp2, D, Layout, Result, Shape, Tensor, bail};

use super::exp::{avx2_dispatch, exp, lane_fold};

/// softmax(scale · scores + bias) along the last dimension; `bias` broadcasts to `scores`
/// (a key mask (b, 1, 1, m) or a full (1, 1, n, m) one) and gets no gradient. f32, CPU.
pub fn masked_softmax(scores: &Tensor, bias: &Tensor, scale: f32) -> Result<Tensor> {
    let bias = bias.broadcast_as(scores.shape())?;
    scores.contiguous()?.apply_op2(&bias, MaskedSoftmax { scale })
}

struct MaskedSoftmax {
    scale: f32,
}

impl CustomOp2 for MaskedSoftmax {
    fn name(&self) -> &'static str {
        "dreamfly-masked-softmax"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(scores), CpuStorage::F32(bias)) = (s1, s2) else {
            bail!("masked softmax: f32 only, got {:?} and {:?}", s1.dtype(), s2.dtype())
        };
        let Some((start, end)) = l1.contiguous_offsets() else { bail!("masked softmax: scores must be contiguous") };
        if l2.dims() != l1.dims() {
            bail!("masked softmax: bias {:?} does not match scores {:?}", l2.dims(), l1.dims());
        }
        let src = &scores[start..end];
        let mut dst = vec![0f32; src.len()];
        let dims = l1.dims();
        let row = dims.last().copied().unwrap_or(1);
        if row > 0 {
            let (strides, col_stride) = (l2.stride(), l2.stride().last().copied().unwrap_or(1));
            let mut gathered = vec![0f32; row];
            for (r, (s, d)) in src.chunks_exact(row).zip(dst.chunks_exact_mut(row)).enumerate() {
                let offset = row_offset(r, &dims[..dims.len() - 1], strides, l2.start_offset());
                // A broadcast bias row is usually a plain slice (its last stride is 1).
                let b = if col_stride == 1 {
                    &bias[offset..offset + row]
                } else {
                    gathered.iter_mut().enumerate().for_each(|(j, g)| *g = bias[offset + j * col_stride]);
                    &gathered[..]
                };
                softmax_row(s, b, self.scale, d);
            }
        }
        Ok((CpuStorage::F32(dst), l1.shape().clone()))
    }

    /// dL/dscores = scale · y ⊙ (g − Σ_j g_j y_j), row by row; the bias is a mask, not learnt.
    fn bwd(
        &self,
        _scores: &Tensor,
        _bias: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dot = (grad_res * res)?.sum_keepdim(D::Minus1)?;
        Ok((Some(((res * grad_res.broadcast_sub(&dot)?)? * self.scale as f64)?), None))
    }
}

/// Where row `r` (row-major over `dims`, the shape without its last dimension) starts in a
/// strided tensor.
fn row_offset(mut r: usize, dims: &[usize], strides: &[usize], start: usize) -> usize {
    let mut offset = start;
    for (&n, &s) in dims.iter().zip(strides).rev() {
        offset += (r % n) * s;
        r /= n;
    }
    offset
}

avx2_dispatch!(fn softmax_row(s: &[f32], bias: &[f32], scale: f32, d: &mut [f32]) => softmax_row_body);

/// d = softmax(scale · s + bias) for one row.
#[inline(always)]
fn softmax_row_body(s: &[f32], bias: &[f32], scale: f32, d: &mut [f32]) {
    for ((x, b), y) in s.iter().zip(bias).zip(d.iter_mut()) {
        *y = x * scale + b;
    }
    let max = lane_fold(d, f32::NEG_INFINITY, f32::max);
    // Separate loops: the exp loop vectorises only without the running sum in it.
    d.iter_mut().for_each(|y| *y = exp(*y - max));
    let inv = 1.0 / lane_fold(d, 0.0, |a, b| a + b);
    d.iter_mut().for_each(|y| *y *= inv);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::max_diff;
    use candle_core::{Device, Var};

    #[test]
    fn forward_matches_candle_and_backward_matches_autograd() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&(Tensor::randn(0f32, 3.0, (2, 3, 5, 7), &dev).unwrap())).unwrap();
        let w = Tensor::randn(0f32, 1.0, (2, 3, 5, 7), &dev).unwrap();
        let mask = Tensor::new(&[[1f32, 1., 0., 1., 1., 1., 0.], [1., 1., 1., 1., 1., 0., 1.]], &dev).unwrap();
        let key_bias = ((mask - 1.0).unwrap() * 1e9).unwrap().reshape((2, 1, 1, 7)).unwrap();
        let full_bias = Tensor::randn(0f32, 1.0, (1, 1, 5, 7), &dev).unwrap();
        for bias in [&key_bias, &full_bias, &full_bias.t().unwrap().contiguous().unwrap().t().unwrap()] {
            let ours = masked_softmax(x.as_tensor(), bias, 0.5).unwrap();
            let reference = (x.as_tensor() * 0.5).unwrap().broadcast_add(bias).unwrap();
            let theirs = candle_nn::ops::softmax(&reference, D::Minus1).unwrap();
            assert!(max_diff(&ours, &theirs) < 1e-6, "forward differs by {}", max_diff(&ours, &theirs));
            let grad = |y: &Tensor| (y * &w).unwrap().sum_all().unwrap().backward().unwrap().get(&x).unwrap().clone();
            let (g_ours, g_theirs) = (grad(&ours), grad(&theirs));
            let size = g_theirs.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(size > 1e-3 && max_diff(&g_ours, &g_theirs) < 1e-5, "gradient differs (size {size})");
        }
    }

    #[test]
    fn the_avx2_loop_gives_the_same_bits_as_the_baseline_one() {
        let s: Vec<f32> = (0..203).map(|i| ((i * 37 % 101) as f32 - 50.0) / 7.0).collect();
        let bias: Vec<f32> = (0..203).map(|i| if i % 9 == 0 { -1e9 } else { 0.0 }).collect();
        let (mut wide, mut base) = (vec![0f32; 203], vec![0f32; 203]);
        softmax_row(&s, &bias, 0.3, &mut wide);
        softmax_row_body(&s, &bias, 0.3, &mut base);
        assert_eq!(wide, base);
    }

    #[test]
    fn a_masked_key_gets_no_weight_and_odd_inputs_are_refused() {
        let dev = Device::Cpu;
        let x = Tensor::new(&[[0.5f32, 3.0, 2.0]], &dev).unwrap();
        let bias = Tensor::new(&[[0f32, -1e9, 0.0]], &dev).unwrap();
        let y = masked_softmax(&x, &bias, 1.0).unwrap().to_vec2::<f32>().unwrap();
        assert!(y[0][1] == 0.0 && (y[0].iter().sum::<f32>() - 1.0).abs() < 1e-6, "{y:?}");
        let empty = Tensor::zeros((3, 0), candle_core::DType::F32, &dev).unwrap();
        assert_eq!(masked_softmax(&empty, &empty, 1.0).unwrap().dims(), &[3, 0]);
        let ints = Tensor::new(&[1u32, 2], &dev).unwrap();
        assert!(masked_softmax(&ints, &ints, 1.0).unwrap_err().to_string().contains("f32 only"));
        assert!(masked_softmax(&x, &Tensor::zeros((2, 3), candle_core::DType::F32, &dev).unwrap(), 1.0).is_err());
    }
}
