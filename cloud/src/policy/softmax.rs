//! Softmax over the last dimension, with a backward pass, for the policy's attention.
//!
//! candle-nn's fused `softmax_last_dim` is applied with `apply_op1_no_bwd`: its output is a
//! constant to autograd, so attention built on it passes **no gradient to the query and key
//! projections** — every policy checkpoint trained before this op existed learned its values,
//! FFNs and embeddings, but attended with the random (and weight-decayed) projections of its
//! initialisation (docs/policy.md). This op is the same fused CPU loop, with the softmax
//! Jacobian as its backward and an exp that the compiler can vectorise (libm's `expf` was a
//! fifth of a decision's time).

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, D, Layout, Result, Shape, Tensor, bail};

/// softmax(x) along the last dimension; f32, CPU.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(SoftmaxLastDim)
}

struct SoftmaxLastDim;

impl CustomOp1 for SoftmaxLastDim {
    fn name(&self) -> &'static str {
        "dreamfly-softmax-last-dim"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let CpuStorage::F32(all) = storage else { bail!("softmax: f32 only, got {:?}", storage.dtype()) };
        let Some((start, end)) = layout.contiguous_offsets() else { bail!("softmax: the input must be contiguous") };
        let src = &all[start..end];
        let mut dst = vec![0f32; src.len()];
        let row = layout.shape().dims().last().copied().unwrap_or(1);
        if row > 0 {
            for (s, d) in src.chunks_exact(row).zip(dst.chunks_exact_mut(row)) {
                softmax_row(s, d);
            }
        }
        Ok((CpuStorage::F32(dst), layout.shape().clone()))
    }

    /// dL/dx = y ⊙ (g − Σ_j g_j y_j), row by row.
    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let dot = (grad_res * res)?.sum_keepdim(D::Minus1)?;
        Ok(Some((res * grad_res.broadcast_sub(&dot)?)?))
    }
}

fn softmax_row(s: &[f32], d: &mut [f32]) {
    let max = s.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    // Three separate loops: the exp loop vectorises only without the running sum in it.
    for (x, y) in s.iter().zip(d.iter_mut()) {
        *y = exp(*x - max);
    }
    let inv = 1.0 / d.iter().sum::<f32>();
    d.iter_mut().for_each(|y| *y *= inv);
}

/// Below this, e^x is taken as 0. A masked key's score (−1e9) must give exactly 0: a tiny
/// weight, once normalised, becomes a subnormal float, and matrix products over subnormals run
/// many times slower on x86 (the padded batch forward slowed 3× before this cut-off). At
/// e^−80 ≈ 1.8e−35 the weight is still a normal float after division by any row sum ≤ 1000.
const EXP_CUTOFF: f32 = -80.0;

/// e^x within about 1 ulp on [−80, 88] (0 below, clamped above), branch-free so that it
/// vectorises: Cephes' `expf` — x = n ln 2 + r with |r| ≤ ln 2 / 2, e^r by a degree-6
/// polynomial, 2^n put into the exponent bits.
#[inline(always)]
fn exp(x_in: f32) -> f32 {
    // Adding 1.5 · 2^23 rounds to an integer held in the low mantissa bits (no libm `roundf`).
    const SHIFT: f32 = 12_582_912.0;
    let x = x_in.clamp(EXP_CUTOFF, 88.0);
    let t = x * std::f32::consts::LOG2_E + SHIFT;
    let n = t - SHIFT;
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r + 1.666_666_5e-1)
        * r
        + 0.5;
    let y = p * r * r + r + 1.0;
    let two_n = ((t.to_bits() as i32 - SHIFT.to_bits() as i32 + 127) << 23) as u32;
    if x_in < EXP_CUTOFF { 0.0 } else { y * f32::from_bits(two_n) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn exp_is_within_a_few_ulp_of_libm() {
        let mut worst = 0f32;
        for i in -80_000..=88_000 {
            let x = i as f32 / 1000.0;
            let (ours, libm) = (exp(x), x.exp());
            worst = worst.max((ours - libm).abs() / libm);
        }
        assert!(worst < 4e-7, "relative error {worst}");
        assert_eq!((exp(-1e9), exp(-80.5)), (0.0, 0.0), "a masked score weighs exactly 0");
        assert!(exp(f32::NAN).is_nan());
    }

    #[test]
    fn forward_matches_candle_and_backward_matches_autograd() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&(Tensor::randn(0f32, 3.0, (2, 3, 7), &dev).unwrap())).unwrap();
        let w = Tensor::randn(0f32, 1.0, (2, 3, 7), &dev).unwrap();
        let ours = softmax_last_dim(x.as_tensor()).unwrap();
        let theirs = candle_nn::ops::softmax(x.as_tensor(), D::Minus1).unwrap();
        let diff = (&ours - &theirs).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(diff < 1e-6, "forward differs by {diff}");
        let grad = |y: &Tensor| (y * &w).unwrap().sum_all().unwrap().backward().unwrap().get(&x).unwrap().clone();
        let (g_ours, g_theirs) = (grad(&ours), grad(&theirs));
        let diff = (&g_ours - &g_theirs).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        let size = g_theirs.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(size > 1e-3 && diff < 1e-5, "gradient differs by {diff} (size {size})");
    }

    #[test]
    fn a_masked_key_gets_no_weight_and_odd_inputs_are_refused() {
        let dev = Device::Cpu;
        let x = Tensor::new(&[[0.5f32, -1e9, 2.0]], &dev).unwrap();
        let y = softmax_last_dim(&x).unwrap().to_vec2::<f32>().unwrap();
        assert!(y[0][1] == 0.0 && (y[0].iter().sum::<f32>() - 1.0).abs() < 1e-6, "{y:?}");
        let empty = Tensor::zeros((3, 0), candle_core::DType::F32, &dev).unwrap();
        assert_eq!(softmax_last_dim(&empty).unwrap().dims(), &[3, 0]);
        let ints = Tensor::new(&[1u32, 2], &dev).unwrap();
        assert!(softmax_last_dim(&ints).unwrap_err().to_string().contains("f32 only"));
    }
}
