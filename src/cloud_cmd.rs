//! `dreamfly cloud`: the plan service on Zenoh, until Ctrl-C.

use crate::config;
use anyhow::{Context, Result, anyhow, bail};
use clap::Args;
use dreamfly_cloud::memory::{DualEncoderRouter, MemoryConfig};
use dreamfly_cloud::policy::DreamFlyPlanner;
use dreamfly_cloud::serve::baseline::SamplingBaseline;
use dreamfly_cloud::serve::batcher::{BatchConfig, Batcher};
use dreamfly_cloud::serve::metrics;
use dreamfly_cloud::serve::seal::SnapshotSeal;
use dreamfly_cloud::serve::service::{DecisionPolicy, PlanService};
use dreamfly_cloud::serve::zenoh_server;
use dreamfly_proto::transport::ZenohSettings;
use serde::Deserialize;
use std::path::PathBuf;
use std::sync::Arc;

pub const CLOUD_DEFAULT: &str = include_str!("../config/cloud.toml");

fn default_text_encoder() -> PathBuf {
    PathBuf::from(dreamfly_cloud::text::encoder::DEFAULT_DIR)
}

fn default_snapshot_keys() -> PathBuf {
    PathBuf::from(".dreamfly/snapshot-keys")
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CloudConfig {
    fleet: String,
    router: PathBuf,
    /// "dreamfly" (the checkpoint in `checkpoint`) or "random".
    policy: String,
    checkpoint: PathBuf,
    /// The text encoder a checkpoint that reads one finds here.
    #[serde(default = "default_text_encoder")]
    text_encoder: PathBuf,
    /// Chunk length of the random baseline (the DreamFly checkpoint has its own K).
    chunk: usize,
    max_steps: u32,
    #[serde(default)]
    batch: BatchConfig,
    #[serde(default)]
    memory: MemoryConfig,
    #[serde(default)]
    metrics: MetricsConfig,
    /// The memory snapshot keys (one per line, the first seals); created if missing.
    #[serde(default = "default_snapshot_keys")]
    snapshot_keys: PathBuf,
    zenoh: ZenohSettings,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct MetricsConfig {
    /// Address of the Prometheus endpoint (`GET /metrics`); absent: none.
    http: Option<String>,
}

#[derive(Args)]
pub struct CloudArgs {
    /// Defaults to the embedded config/cloud.toml.
    #[arg(long)]
    config: Option<PathBuf>,
}

pub fn run(a: CloudArgs) -> Result<()> {
    let cfg: CloudConfig = config::load(a.config.as_deref(), CLOUD_DEFAULT, "config/cloud.toml (embedded)")?;
    if cfg.batch.max_batch == 0 || cfg.batch.workers == 0 {
        bail!("config [batch]: max_batch and workers must be at least 1");
    }
    let router =
        DualEncoderRouter::load(&cfg.router).map_err(|e| anyhow!("{e} (train it with `dreamfly lab train router`)"))?;
    let dim = router.model().cfg.dim;
    let policy: Arc<dyn DecisionPolicy> = match cfg.policy.as_str() {
        "random" => Arc::new(SamplingBaseline::random(cfg.chunk, 0)),
        "dreamfly" => {
            let p = DreamFlyPlanner::load(&cfg.checkpoint, router.vocab().clone(), &cfg.text_encoder).map_err(|e| {
                anyhow!("{e} (train it with `dreamfly lab train --recipe config/recipes/shipped.toml`)")
            })?;
            Arc::new(p)
        }
        other => bail!("policy {other:?}: expected \"dreamfly\" or \"random\""),
    };
    let (seal, created) = SnapshotSeal::from_file(&cfg.fleet, &cfg.snapshot_keys)?;
    if created {
        tracing::info!(
            "made a memory snapshot key in {} (every cloud instance of fleet {} needs this file)",
            cfg.snapshot_keys.display(),
            cfg.fleet
        );
    }
    let service = Arc::new(PlanService {
        router: Arc::new(router),
        memory: cfg.memory,
        policy,
        dim,
        max_steps: cfg.max_steps,
        seal,
    });
    let batcher = Batcher::spawn(service.clone(), cfg.batch);
    let zcfg = crate::config::zenoh_config("cloud", &cfg.zenoh)?;
    let runtime = tokio::runtime::Runtime::new().context("cannot start the async runtime")?;
    runtime.block_on(async {
        let session = zenoh::open(zcfg).await.map_err(|e| anyhow!("zenoh: {e}"))?;
        let _exporter = match &cfg.metrics.http {
            Some(addr) => {
                let listener = tokio::net::TcpListener::bind(addr)
                    .await
                    .with_context(|| format!("metrics endpoint cannot listen on {addr}"))?;
                println!("metrics on http://{addr}/metrics");
                Some(AbortOnDrop(tokio::spawn(metrics::serve_http(listener, batcher.metrics()))))
            }
            None => None,
        };
        println!("cloud serving dreamfly/{}/*/plan ({}), Ctrl-C to stop", cfg.fleet, service.policy.model_id());
        tokio::select! {
            r = zenoh_server::serve(session.clone(), cfg.fleet.clone(), batcher) => r.map_err(|e| anyhow!("{e}"))?,
            _ = tokio::signal::ctrl_c() => println!("shutting down"),
        }
        session.close().await.map_err(|e| anyhow!("zenoh close: {e}"))
    })
}

/// Stops the exporter task when the cloud stops.
struct AbortOnDrop<T>(tokio::task::JoinHandle<T>);

impl<T> Drop for AbortOnDrop<T> {
    fn drop(&mut self) {
        self.0.abort();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_config_parses_and_bad_keys_are_named() {
        let c: CloudConfig = config::parse(CLOUD_DEFAULT, "cloud.toml").unwrap();
        assert_eq!((c.fleet.as_str(), c.policy.as_str(), c.chunk), ("fleet0", "dreamfly", 4));
        assert_eq!((c.batch.max_batch, c.batch.workers), (1, 2));
        assert!(c.zenoh.to_config().is_ok());
        let bad = CLOUD_DEFAULT.replace("mode = \"peer\"", "mode = \"router-ish\"");
        let c: CloudConfig = config::parse(&bad, "cloud.toml").unwrap();
        assert!(c.zenoh.to_config().unwrap_err().to_string().contains("mode"));
        let e = config::parse::<CloudConfig>(&format!("{CLOUD_DEFAULT}\nextra = 1\n"), "cloud.toml").unwrap_err();
        assert!(e.to_string().contains("extra"), "{e}");
    }
}
