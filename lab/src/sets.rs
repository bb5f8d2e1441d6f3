//! Loading what the policy jobs share: the router, a dataset split, and the step caches of
//! splits and corrected (DAgger) sets.

use crate::train::data::{Sources, StepCache};
use crate::train::text::TrainingText;
use anyhow::{Context, Result, anyhow};
use dreamfly_cloud::memory::{DualEncoderRouter, MemoryConfig};
use dreamfly_cloud::policy::Config;
use dreamfly_sim::dataset::{Episode, FrameSource, load_envs, open_split};
use std::path::{Path, PathBuf};

pub fn router(dir: &Path) -> Result<DualEncoderRouter> {
    DualEncoderRouter::load(dir).map_err(|e| anyhow!("{e} (train it with `dreamfly lab train router`)"))
}

pub fn memory_config() -> Result<MemoryConfig> {
    MemoryConfig::shipped().map_err(|e| anyhow!(e))
}

/// A split of a dataset folder and where its frames come from.
pub fn split(data: &Path, name: &str) -> Result<(Vec<Episode>, FrameSource)> {
    open_split(data, name).map_err(|e| anyhow!("{e} (generate data with `dreamfly datagen --out {}`)", data.display()))
}

fn fnv(bytes: &[u8], h: u64) -> u64 {
    bytes.iter().fold(h, |h, &b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

/// A key over the bytes of `files`, in order (what a run on them learned from).
pub fn files_key(files: &[PathBuf]) -> Result<String> {
    let mut h = FNV_OFFSET;
    for f in files {
        h = fnv(&std::fs::read(f).with_context(|| format!("reading {}", f.display()))?, h);
    }
    Ok(format!("{h:016x}"))
}

/// The policy input sizes a cached row depends on: models that agree on them share a cache.
pub fn cache_sizes(cfg: &Config) -> (usize, usize, usize, usize, usize) {
    (cfg.image_size, cfg.patch, cfg.router_dim, cfg.slots, cfg.max_text)
}

/// The cache key: everything a cached row depends on (`source` is the split or corrected-set file).
fn cache_key(source: &Path, data: &Path, router_dir: &Path, memory: &MemoryConfig, cfg: &Config) -> Result<String> {
    let mut h = FNV_OFFSET;
    for f in [source.to_path_buf(), data.join("envs.json"), router_dir.join("router.safetensors")] {
        h = fnv(&std::fs::read(&f).with_context(|| format!("reading {}", f.display()))?, h);
    }
    h = fnv(serde_json::to_string(memory)?.as_bytes(), h);
    h = fnv(format!("{:?}", cache_sizes(cfg)).as_bytes(), h);
    Ok(format!("{h:016x}"))
}

/// The split's step cache under `<data>/cache/`, built (and saved) when missing or stale.
pub fn step_cache(data: &Path, split_name: &str, router_dir: &Path, cfg: &Config) -> Result<StepCache> {
    let file = data.join(format!("{split_name}.json"));
    cached(&file, &format!("policy-{split_name}"), data, router_dir, cfg, &|| {
        let (episodes, frames) = split(data, split_name)?;
        Ok((episodes, Vec::new(), frames))
    })
}

/// The step cache of a corrected (DAgger) set written by `dreamfly lab dagger`.
pub fn corrected_cache(file: &Path, data: &Path, router_dir: &Path, cfg: &Config) -> Result<StepCache> {
    let stem = file.file_stem().map_or("corrected".into(), |s| s.to_string_lossy().into_owned());
    cached(file, &format!("policy-dagger-{stem}"), data, router_dir, cfg, &|| {
        let set = crate::corrected::CorrectedSet::load(file)?;
        let envs = load_envs(&data.join("envs.json")).map_err(|e| anyhow!("{e}"))?;
        let (episodes, labels) = set.episodes.into_iter().map(|c| (c.episode, c.labels)).unzip();
        Ok((episodes, labels, FrameSource::render(&envs)))
    })
}

/// What a policy or LiteStop training job learns from beside the train split.
#[derive(clap::Args)]
pub struct TrainingSets {
    /// More expert splits of --data learned from beside train (repeatable), e.g. train_more;
    /// never a split that chooses (calibration, validation) or tests.
    #[arg(long = "split")]
    pub splits: Vec<String>,
    /// Corrected sets from `dreamfly lab dagger` learned from beside the train split (repeatable):
    /// the policy's own states, labelled by the expert.
    #[arg(long)]
    pub dagger: Vec<PathBuf>,
}

/// A split the benchmark tests on (test_seen, test_unseen): reported, never chosen by.
pub fn is_test_split(name: &str) -> bool {
    name.starts_with("test")
}

/// Refuses a split as training data where it chooses checkpoints or thresholds, or tests.
pub fn ensure_training_split(name: &str) -> Result<()> {
    if is_test_split(name) || name == "calibration" || name == "validation" {
        return Err(anyhow!("split {name}: training data never comes from a split that tests or chooses"));
    }
    Ok(())
}

/// The first item that an earlier one already named.
pub fn first_repeat<T: PartialEq>(items: &[T]) -> Option<&T> {
    items.iter().enumerate().find(|(i, x)| items[..*i].contains(x)).map(|(_, x)| x)
}

/// The train split's cache with every further split, then every corrected set, appended (in
/// the order given), its instructions read as `text` reads them.
pub fn training_cache(
    data: &Path,
    router_dir: &Path,
    cfg: &Config,
    sets: &TrainingSets,
    text: &TrainingText,
) -> Result<StepCache> {
    if let Some(name) = first_repeat(&sets.splits) {
        return Err(anyhow!("--split {name} is given twice: each set is learned from once"));
    }
    if let Some(file) = first_repeat(&sets.dagger) {
        return Err(anyhow!("--dagger {} is given twice: each set is learned from once", file.display()));
    }
    let mut cache = step_cache(data, "train", router_dir, cfg)?;
    let mut add = |more: StepCache, what: String| -> Result<()> {
        eprintln!("  + {} {what}", more.len());
        let key = format!("{:016x}", fnv(more.key().as_bytes(), fnv(cache.key().as_bytes(), FNV_OFFSET)));
        Ok(cache.append(more, key)?)
    };
    for name in &sets.splits {
        ensure_training_split(name)?;
        if name == "train" {
            return Err(anyhow!("--split train: the train split is always learned from; name further splits"));
        }
        add(step_cache(data, name, router_dir, cfg)?, format!("expert steps from split {name}"))?;
    }
    for file in &sets.dagger {
        add(corrected_cache(file, data, router_dir, cfg)?, format!("corrected steps from {}", file.display()))?;
    }
    cache.read_text(text)?;
    Ok(cache)
}

type Loaded = (Vec<Episode>, Vec<Vec<Vec<dreamfly_proto::Action>>>, FrameSource);

/// The cache `<data>/cache/<name>` of `source`, loaded, or built from `load` and saved.
fn cached(
    source: &Path,
    name: &str,
    data: &Path,
    router_dir: &Path,
    cfg: &Config,
    load: &dyn Fn() -> Result<Loaded>,
) -> Result<StepCache> {
    let memory = memory_config()?;
    let key = cache_key(source, data, router_dir, &memory, cfg)?;
    let stem = data.join("cache").join(name);
    if let Some(mut c) = StepCache::load(&stem, &key)? {
        eprintln!("step cache {} ({} steps)", stem.display(), c.len());
        if c.lacks_clauses() {
            // Built before the words' clauses were kept: they come from the source's text, once.
            c.fill_clauses(&load()?.0)?;
            c.save_index(&stem)?;
        }
        return Ok(c);
    }
    let router = router(router_dir)?;
    let (episodes, labels, frames) = load()?;
    let bar = dreamfly_sim::progress::bar(episodes.len() as u64, "prefix memories");
    let t = std::time::Instant::now();
    let src = Sources {
        episodes: &episodes,
        labels: &labels,
        frames: &frames,
        router: &router,
        vocab: router.vocab(),
        memory: &memory,
    };
    let cache = StepCache::build(&key, &src, cfg, &|| bar.inc(1))?;
    bar.finish();
    eprintln!("built {} steps of {} in {:.0} s", cache.len(), source.display(), t.elapsed().as_secs_f64());
    cache.save(&stem)?;
    Ok(cache)
}
