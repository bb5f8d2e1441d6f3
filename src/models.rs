//! The shipped models the product commands load: the memory's router and its thresholds, and
//! the `--model` / `--router` / `--text-encoder` arguments every command that plans takes.

use anyhow::{Result, anyhow};
use clap::Args;
use dreamfly_cloud::memory::{DualEncoderRouter, MemoryConfig};
use dreamfly_cloud::policy::DreamFlyPlanner;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The checkpoints a command plans with.
#[derive(Args, Clone, Debug)]
pub struct ModelArgs {
    #[arg(long, default_value = "models/policy")]
    pub model: PathBuf,
    #[arg(long, default_value = "models/router")]
    pub router: PathBuf,
    /// Where a policy that reads the text encoder finds it.
    #[arg(long, default_value = dreamfly_cloud::text::encoder::DEFAULT_DIR)]
    pub text_encoder: PathBuf,
}

impl ModelArgs {
    /// The router and the DreamFly planner reading through its vocabulary.
    pub fn load(&self) -> Result<(Arc<DualEncoderRouter>, DreamFlyPlanner)> {
        let router = Arc::new(router(&self.router)?);
        let planner = DreamFlyPlanner::load(&self.model, router.vocab().clone(), &self.text_encoder)
            .map_err(|e| anyhow!("{e} (train it with `dreamfly lab train --recipe config/recipes/shipped.toml`)"))?;
        Ok((router, planner))
    }
}

/// The router checkpoint in `dir` (`models/router` ships one).
pub fn router(dir: &Path) -> Result<DualEncoderRouter> {
    DualEncoderRouter::load(dir).map_err(|e| anyhow!("{e} (train it with `dreamfly lab train router`)"))
}

/// The shipped memory thresholds, `config/memory.toml`.
pub fn memory_config() -> Result<MemoryConfig> {
    MemoryConfig::shipped().map_err(|e| anyhow!(e))
}
