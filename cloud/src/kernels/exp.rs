//! What the fused CPU loops (softmax, SiLU, layer norm) share: a branch-free f32 exp that the
//! compiler vectorises (libm's `expf` is a call per element and was a fifth of a decision's
//! time), a reduction in eight lanes, and `avx2_dispatch!`, which runs a loop compiled for
//! 8-wide vectors where the CPU has them.

/// `avx2_dispatch!(fn name(args) => body)` defines `name`, which runs `body` (an
/// `#[inline(always)]` fn) compiled for AVX2 when the CPU has it. The binary's baseline is
/// x86-64's SSE2, so without this every loop is 4 lanes wide; the result is the same bit for
/// bit, since the loops' order of operations does not depend on the vector width.
macro_rules! avx2_dispatch {
    ($vis:vis fn $name:ident($($arg:ident: $ty:ty),*) => $body:path) => {
        $vis fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2")]
                fn wide($($arg: $ty),*) {
                    $body($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU was just found to support AVX2.
                    return unsafe { wide($($arg),*) };
                }
            }
            $body($($arg),*)
        }
    };
}
pub(crate) use avx2_dispatch;

/// Folds `xs` with `f` in eight independent lanes, then folds the lanes. A plain fold is one
/// dependency chain (float addition is not reassociated by the compiler), which made the row
/// maximum and sum cost more than the exps: about 8 cycles per element.
#[inline(always)]
pub(crate) fn lane_fold(xs: &[f32], init: f32, f: impl Fn(f32, f32) -> f32) -> f32 {
    const LANES: usize = 8;
    let mut acc = [init; LANES];
    let chunks = xs.chunks_exact(LANES);
    let rest = chunks.remainder();
    for c in chunks {
        for (a, &x) in acc.iter_mut().zip(c) {
            *a = f(*a, x);
        }
    }
    rest.iter().fold(acc.into_iter().fold(init, &f), |a, &x| f(a, x))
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
pub fn exp(x_in: f32) -> f32 {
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
}
