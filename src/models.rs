//! The shipped models the product commands load: the memory's router and its thresholds.

use anyhow::{Result, anyhow};
use dreamfly_cloud::memory::{DualEncoderRouter, MemoryConfig};
use std::path::Path;

/// The router checkpoint in `dir` (`models/router` ships one).
pub fn router(dir: &Path) -> Result<DualEncoderRouter> {
    DualEncoderRouter::load(dir).map_err(|e| anyhow!("{e} (train it with `dreamfly lab train router`)"))
}

/// The shipped memory thresholds, `config/memory.toml`.
pub fn memory_config() -> Result<MemoryConfig> {
    MemoryConfig::shipped().map_err(|e| anyhow!(e))
}
