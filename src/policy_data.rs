//! Loading what the policy jobs share: the router, a dataset split, and its step cache.

use anyhow::{Context, Result, anyhow};
use dreamfly_cloud::memory::{DualEncoderRouter, MemoryConfig};
use dreamfly_cloud::policy::Config;
use dreamfly_cloud::policy::data::{Sources, StepCache};
use dreamfly_sim::dataset::{Episode, FrameSource, load_envs, load_split};
use std::path::Path;

pub fn router(dir: &Path) -> Result<DualEncoderRouter> {
    DualEncoderRouter::load(dir).map_err(|e| anyhow!("{e} (train it with `dreamfly train router`)"))
}

pub fn memory_config() -> Result<MemoryConfig> {
    crate::config::load(None, crate::config::MEMORY_DEFAULT, "config/memory.toml (embedded)")
}

/// A split of a dataset folder and where its frames come from.
pub fn split(data: &Path, name: &str) -> Result<(Vec<Episode>, FrameSource)> {
    let file = data.join(format!("{name}.json"));
    let episodes = load_split(&file)
        .map_err(|e| anyhow!("{e} (generate data with `dreamfly datagen --out {}`)", data.display()))?;
    let envs = load_envs(&data.join("envs.json")).map_err(|e| anyhow!("{e}"))?;
    Ok((episodes, FrameSource::render(&envs)))
}

fn fnv(bytes: &[u8], h: u64) -> u64 {
    bytes.iter().fold(h, |h, &b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

/// The cache key: everything a cached row depends on.
fn cache_key(data: &Path, split: &str, router_dir: &Path, memory: &MemoryConfig, cfg: &Config) -> Result<String> {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for f in [data.join(format!("{split}.json")), data.join("envs.json"), router_dir.join("router.safetensors")] {
        h = fnv(&std::fs::read(&f).with_context(|| format!("reading {}", f.display()))?, h);
    }
    h = fnv(serde_json::to_string(memory)?.as_bytes(), h);
    let sizes = (cfg.image_size, cfg.patch, cfg.router_dim, cfg.slots, cfg.max_text);
    h = fnv(format!("{sizes:?}").as_bytes(), h);
    Ok(format!("{h:016x}"))
}

/// The split's step cache under `<data>/cache/`, built (and saved) when missing or stale.
pub fn step_cache(data: &Path, split_name: &str, router_dir: &Path, cfg: &Config) -> Result<StepCache> {
    let memory = memory_config()?;
    let key = cache_key(data, split_name, router_dir, &memory, cfg)?;
    let stem = data.join("cache").join(format!("policy-{split_name}"));
    if let Some(c) = StepCache::load(&stem, &key)? {
        eprintln!("step cache {} ({} steps)", stem.display(), c.len());
        return Ok(c);
    }
    let router = router(router_dir)?;
    let (episodes, frames) = split(data, split_name)?;
    let bar = crate::progress::bar(episodes.len() as u64, "prefix memories");
    let t = std::time::Instant::now();
    let src = Sources { episodes: &episodes, frames: &frames, router: &router, vocab: router.vocab(), memory: &memory };
    let cache = StepCache::build(&key, &src, cfg, &|| bar.inc(1))?;
    bar.finish();
    eprintln!("built {} steps of {split_name} in {:.0} s", cache.len(), t.elapsed().as_secs_f64());
    cache.save(&stem)?;
    Ok(cache)
}
