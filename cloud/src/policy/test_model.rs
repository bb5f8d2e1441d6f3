//! Test support: a tiny policy with weights drawn from a seeded RNG (VarMap's own init is
//! not seedable), saved as a checkpoint directory the real loaders read.

use super::checkpoint::{POLICY_FORMAT, PolicyMeta, write_json};
use super::model::{Config, DreamFlyPolicy};
use super::sampler::SamplerConfig;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::Path;

pub fn seeded(varmap: &VarMap, seed: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let data = varmap.data().lock().unwrap_or_else(|p| p.into_inner());
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for n in names {
        let var = &data[n];
        let shape = var.shape().clone();
        let v: Vec<f32> = (0..shape.elem_count()).map(|_| rng.random_range(-0.3f32..0.3)).collect();
        var.set(&Tensor::from_vec(v, shape, &Device::Cpu).unwrap()).unwrap();
    }
}

pub fn config(words: usize) -> Config {
    Config { max_text: 64, ..Config::tiny(words) }
}

/// Writes `policy.safetensors` + `policy.json` for a seeded tiny model into `dir`.
pub fn write_checkpoint(dir: &Path, cfg: &Config, vocab_fingerprint: u64, seed: u64) {
    let varmap = VarMap::new();
    DreamFlyPolicy::new(VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu), cfg).unwrap();
    seeded(&varmap, seed);
    std::fs::create_dir_all(dir).unwrap();
    varmap.save(dir.join("policy.safetensors")).unwrap();
    let meta = PolicyMeta {
        format: POLICY_FORMAT,
        model: cfg.clone(),
        sampler: SamplerConfig::default(),
        vocab_fingerprint,
        data_key: "test".into(),
        step: 0,
        train: serde_json::Value::Null,
        losses: vec![],
        seconds: 0.0,
        parent: None,
        recipe: None,
    };
    write_json(&dir.join("policy.json"), &meta).unwrap();
}
