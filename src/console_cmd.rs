//! `dreamfly console`: the operator console on Zenoh and HTTP, until Ctrl-C.

use crate::config;
use anyhow::{Context, Result, anyhow};
use clap::Args;
use dreamfly_console::config::{ConsoleConfig, random_token};
use std::path::PathBuf;

pub const CONSOLE_DEFAULT: &str = include_str!("../config/console.toml");

#[derive(Args)]
pub struct ConsoleArgs {
    /// Defaults to the embedded config/console.toml (whose token must be replaced to be useful).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print a fresh random operator token for the config file, and exit.
    #[arg(long)]
    new_token: bool,
}

pub fn run(a: ConsoleArgs) -> Result<()> {
    if a.new_token {
        println!("{}", random_token().map_err(|e| anyhow!("no randomness: {e}"))?);
        return Ok(());
    }
    let cfg: ConsoleConfig = config::load(a.config.as_deref(), CONSOLE_DEFAULT, "config/console.toml (embedded)")?;
    let zcfg = crate::config::zenoh_config("console", &cfg.zenoh)?;
    let runtime = tokio::runtime::Runtime::new().context("cannot start the async runtime")?;
    runtime.block_on(async {
        let session = zenoh::open(zcfg).await.map_err(|e| anyhow!("zenoh: {e}"))?;
        let app = dreamfly_console::App::new(&cfg, session.clone())?;
        let listener = tokio::net::TcpListener::bind(&cfg.http)
            .await
            .with_context(|| format!("console cannot listen on {}", cfg.http))?;
        if listener.local_addr().is_ok_and(|a| !a.ip().is_loopback()) {
            tracing::warn!("console: HTTP on {}, reachable from other hosts (set by `http` in the config)", cfg.http);
        }
        println!("console for fleet {} on http://{}/ , Ctrl-C to stop", cfg.fleet, cfg.http);
        dreamfly_console::serve(app, listener, async {
            let _ = tokio::signal::ctrl_c().await;
        })
        .await?;
        session.close().await.map_err(|e| anyhow!("zenoh close: {e}"))
    })
}
