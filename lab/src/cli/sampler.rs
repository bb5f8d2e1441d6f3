//! `dreamfly lab sampler`: the temperature a checkpoint's origin sampler draws at.
//!
//! A trained policy's sampler starts at temperature 1; the shipped one draws at the
//! temperature chosen on validation. This writes that choice into the checkpoint, so that the
//! cloud, `lab eval` and `lab dagger` all draw at it.

use crate::recipe::read;
use anyhow::{Result, anyhow};
use clap::Args;
use dreamfly_cloud::policy::checkpoint::{PolicyMeta, write_json};
use std::path::PathBuf;

/// The checkpoint and its new temperature.
#[derive(Args)]
pub struct SamplerArgs {
    /// The checkpoint directory (its policy.json is rewritten).
    #[arg(long, default_value = "models/policy")]
    model: PathBuf,
    /// Softmax temperature of the revealed tokens (0: the most likely action).
    #[arg(long)]
    temperature: f64,
}

/// Rewrites the checkpoint's sampler temperature.
pub fn run(a: SamplerArgs) -> Result<()> {
    let file = a.model.join("policy.json");
    let mut meta: PolicyMeta = read(&file)?;
    meta.sampler.temperature = a.temperature;
    meta.sampler.validate().map_err(|e| anyhow!("--temperature {}: {e}", a.temperature))?;
    write_json(&file, &meta).map_err(|e| anyhow!("{e}"))?;
    println!("{}: the sampler draws at temperature {}", file.display(), a.temperature);
    Ok(())
}
