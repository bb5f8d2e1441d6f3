//! Fresh weights drawn from a seed. candle's CPU device draws a `VarBuilder`'s init hints from
//! an unseeded thread RNG (and refuses `Device::set_seed`), so two trainings with the same
//! seed started from different weights and no checkpoint could be rebuilt bit for bit.
//! [`SeededVarMap`] backs a `VarBuilder` in place of a bare `VarMap`: every variable it creates
//! is drawn from one ChaCha8 stream in creation order, which a model's `new` fixes.

use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::init::{Init, NormalOrUniform};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use std::sync::Mutex;

/// A `VarMap` whose new variables are drawn from `seed`; the map itself is shared with the
/// caller, who hands its variables to the optimiser and saves them.
pub struct SeededVarMap {
    map: VarMap,
    rng: Mutex<ChaCha8Rng>,
}

impl SeededVarMap {
    /// The builder of a model whose fresh weights go into `map`, drawn from `seed`.
    pub fn builder(map: &VarMap, seed: u64, dtype: DType, dev: &Device) -> VarBuilder<'static> {
        let backend = SeededVarMap { map: map.clone(), rng: Mutex::new(ChaCha8Rng::seed_from_u64(seed)) };
        VarBuilder::from_backend(Box::new(backend), dtype, dev.clone())
    }

    fn draw(&self, shape: &Shape, init: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let n = shape.elem_count();
        let mut rng = self.rng.lock().map_err(|_| candle_core::Error::Msg("init RNG poisoned".into()))?;
        let uniform = |rng: &mut ChaCha8Rng, lo: f64, up: f64| -> Vec<f64> {
            (0..n).map(|_| if lo < up { rng.random_range(lo..up) } else { lo }).collect()
        };
        let normal = |rng: &mut ChaCha8Rng, mean: f64, std: f64| -> Result<Vec<f64>> {
            let d =
                Normal::new(mean, std).map_err(|e| candle_core::Error::Msg(format!("init N({mean}, {std}): {e}")))?;
            Ok((0..n).map(|_| d.sample(rng)).collect())
        };
        let values = match init {
            Init::Const(c) => vec![c; n],
            Init::Uniform { lo, up } => uniform(&mut rng, lo, up),
            Init::Randn { mean, stdev } => normal(&mut rng, mean, stdev)?,
            Init::Kaiming { dist, fan, non_linearity } => {
                // The same draw as candle's `Init::var`, from our stream.
                let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
                match dist {
                    NormalOrUniform::Uniform => uniform(&mut rng, -(3f64.sqrt() * std), 3f64.sqrt() * std),
                    NormalOrUniform::Normal => normal(&mut rng, 0.0, std)?,
                }
            }
        };
        Tensor::from_vec(values, shape.clone(), dev)?.to_dtype(dtype)
    }
}

impl SimpleBackend for SeededVarMap {
    fn get(&self, shape: Shape, name: &str, init: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        // One lock across lookup, draw and insert: a name is drawn once even if two builders race.
        let data = self.map.data();
        let mut vars = data.lock().map_err(|_| candle_core::Error::Msg("VarMap poisoned".into()))?;
        if let Some(var) = vars.get(name) {
            let t = var.as_tensor();
            if t.shape() != &shape {
                candle_core::bail!("shape mismatch on {name}: {shape:?} <> {:?}", t.shape());
            }
            return Ok(t.clone());
        }
        let var = Var::from_tensor(&self.draw(&shape, init, dtype, dev)?)?;
        let t = var.as_tensor().clone();
        vars.insert(name.to_string(), var);
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle_core::bail!("{name}: a seeded VarMap creates variables from their shape and hint, use `get`")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.map.data().lock().map(|d| d.contains_key(name)).unwrap_or(false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::init::DEFAULT_KAIMING_NORMAL;

    fn weights(seed: u64) -> Vec<f32> {
        let map = VarMap::new();
        let vb = SeededVarMap::builder(&map, seed, DType::F32, &Device::Cpu);
        let a = vb.get_with_hints((64, 32), "a", DEFAULT_KAIMING_NORMAL).expect("a");
        let b = vb.get_with_hints(16, "b", Init::Uniform { lo: -0.5, up: 0.5 }).expect("b");
        let mut v = a.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("a values");
        v.extend(b.to_vec1::<f32>().expect("b values"));
        v
    }

    #[test]
    fn the_same_seed_draws_the_same_weights_and_another_seed_others() {
        assert_eq!(weights(7), weights(7));
        assert_ne!(weights(7), weights(8));
    }

    #[test]
    fn draws_follow_the_hint() {
        let v = weights(3);
        let (a, b) = v.split_at(64 * 32);
        // Kaiming normal over fan-in 32 with candle's default gain (ReLU, √2): std = √(2/32) = 0.25.
        let var = a.iter().map(|x| (*x as f64).powi(2)).sum::<f64>() / a.len() as f64;
        assert!((var.sqrt() - 0.25).abs() < 0.02, "std {}", var.sqrt());
        assert!(b.iter().all(|x| (-0.5..0.5).contains(x)));
        let map = VarMap::new();
        let vb = SeededVarMap::builder(&map, 0, DType::F32, &Device::Cpu);
        let ones = vb.get_with_hints(5, "g", Init::Const(1.0)).and_then(|t| t.to_vec1::<f32>()).expect("g");
        assert_eq!(ones, vec![1.0; 5]);
    }

    #[test]
    fn a_known_name_is_shared_not_redrawn_and_its_shape_checked() {
        let map = VarMap::new();
        let vb = SeededVarMap::builder(&map, 1, DType::F32, &Device::Cpu);
        let first =
            vb.get_with_hints((4, 4), "w", DEFAULT_KAIMING_NORMAL).and_then(|t| t.flatten_all()?.to_vec1::<f32>());
        let again =
            vb.get_with_hints((4, 4), "w", DEFAULT_KAIMING_NORMAL).and_then(|t| t.flatten_all()?.to_vec1::<f32>());
        assert_eq!(first.expect("first"), again.expect("again"));
        assert_eq!(map.all_vars().len(), 1, "the optimiser sees the variable once");
        let err = vb.get_with_hints((2, 8), "w", DEFAULT_KAIMING_NORMAL).expect_err("another shape");
        assert!(err.to_string().contains("shape mismatch on w"), "{err}");
    }
}
