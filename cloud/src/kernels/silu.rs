//! SiLU, x · σ(x), as one fused CPU loop with a backward pass.
//!
//! candle's `silu` maps libm's `expf` over the tensor one call per element; in the policy's
//! FFNs that was ~5 % of a served decision. This loop uses the vectorisable exp of
//! `super::exp`, and keeps candle's gradient, so training and serving share it.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor, bail};

use super::exp::{avx2_dispatch, exp};

/// silu(x) = x / (1 + e^−x), element-wise; f32, CPU.
pub fn silu(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Silu)
}

struct Silu;

impl CustomOp1 for Silu {
    fn name(&self) -> &'static str {
        "dreamfly-silu"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let CpuStorage::F32(all) = storage else { bail!("silu: f32 only, got {:?}", storage.dtype()) };
        let Some((start, end)) = layout.contiguous_offsets() else { bail!("silu: the input must be contiguous") };
        let src = &all[start..end];
        let mut dst = vec![0f32; src.len()];
        silu_into(src, &mut dst);
        Ok((CpuStorage::F32(dst), layout.shape().clone()))
    }

    /// d silu / dx = σ(x) · (1 + x · (1 − σ(x))).
    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let sig = (arg.neg()?.exp()? + 1.0)?.recip()?;
        let d = (&sig * ((arg * (1.0 - &sig)?)? + 1.0)?)?;
        Ok(Some((grad_res * d)?))
    }
}

avx2_dispatch!(fn silu_into(src: &[f32], dst: &mut [f32]) => silu_body);

#[inline(always)]
fn silu_body(src: &[f32], dst: &mut [f32]) {
    for (x, y) in src.iter().zip(dst.iter_mut()) {
        // Below −88 the exp saturates at e^88, and x / e^88 would grow with |x| again; the
        // true value there is below f32's resolution of 0.
        *y = if *x < -88.0 { -0.0 } else { x / (1.0 + exp(-x)) };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::max_diff;
    use candle_core::{Device, Var};

    #[test]
    fn forward_and_gradient_match_candle() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&(Tensor::randn(0f32, 4.0, (3, 5, 7), &dev).unwrap())).unwrap();
        let w = Tensor::randn(0f32, 1.0, (3, 5, 7), &dev).unwrap();
        let (ours, theirs) = (silu(x.as_tensor()).unwrap(), x.as_tensor().silu().unwrap());
        assert!(max_diff(&ours, &theirs) < 1e-5, "forward differs by {}", max_diff(&ours, &theirs));
        let grad = |y: &Tensor| (y * &w).unwrap().sum_all().unwrap().backward().unwrap().get(&x).unwrap().clone();
        let (g_ours, g_theirs) = (grad(&ours), grad(&theirs));
        assert!(max_diff(&g_ours, &g_theirs) < 1e-5, "gradient differs by {}", max_diff(&g_ours, &g_theirs));
        let extremes = silu(&Tensor::new(&[-1e38f32, -100.0, 0.0, 100.0, 1e4], &dev).unwrap()).unwrap();
        assert_eq!(extremes.to_vec1::<f32>().unwrap(), [-0.0, -0.0, 0.0, 100.0, 1e4]);
        let strided = Tensor::randn(0f32, 1.0, (4, 6), &dev).unwrap().t().unwrap();
        assert!(max_diff(&silu(&strided).unwrap(), &strided.silu().unwrap()) < 1e-5, "a transposed input");
        let ints = Tensor::new(&[1u32, 2], &dev).unwrap();
        assert!(silu(&ints).unwrap_err().to_string().contains("f32 only"));
    }
}
