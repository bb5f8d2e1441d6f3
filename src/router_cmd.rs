//! `dreamfly router`: a Zenoh router from a zenohd-format JSON5 file (e.g.
//! config/zenoh/hub-secure.json5), until Ctrl-C — for sites without a `zenohd` binary. It is a
//! router session of the same zenoh library, with the same auth and access control.

use anyhow::{Context, Result, anyhow};
use clap::Args;
use std::path::PathBuf;

#[derive(Args)]
pub struct RouterArgs {
    /// A zenoh JSON5 config (zenohd's format).
    #[arg(long)]
    config: PathBuf,
    /// Override the listen endpoints, e.g. `tcp/0.0.0.0:7447` (repeatable).
    #[arg(long)]
    listen: Vec<String>,
    /// Override the endpoints to connect to (another site's router; repeatable).
    #[arg(long)]
    connect: Vec<String>,
}

pub fn run(a: RouterArgs) -> Result<()> {
    let mut cfg = zenoh::Config::from_file(&a.config).map_err(|e| anyhow!("{}: {e}", a.config.display()))?;
    cfg.insert_json5("mode", "\"router\"").map_err(|e| anyhow!("mode: {e}"))?;
    if !a.listen.is_empty() {
        let endpoints = serde_json::to_string(&a.listen).context("listen endpoints")?;
        cfg.insert_json5("listen/endpoints", &endpoints).map_err(|e| anyhow!("--listen: {e}"))?;
    }
    if !a.connect.is_empty() {
        let endpoints = serde_json::to_string(&a.connect).context("connect endpoints")?;
        cfg.insert_json5("connect/endpoints", &endpoints).map_err(|e| anyhow!("--connect: {e}"))?;
    }
    let runtime = tokio::runtime::Runtime::new().context("cannot start the async runtime")?;
    runtime.block_on(async {
        let session = zenoh::open(cfg).await.map_err(|e| anyhow!("zenoh router: {e}"))?;
        println!("router {} up ({}), Ctrl-C to stop", session.zid(), a.config.display());
        let _ = tokio::signal::ctrl_c().await;
        session.close().await.map_err(|e| anyhow!("zenoh close: {e}"))
    })
}
