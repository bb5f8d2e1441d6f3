//! Zenoh sessions for the single-machine jobs (demo, benchmarks): the default settings
//! (multicast scouting off) with explicit listen / connect endpoints.

use anyhow::{Result, anyhow};
use dreamfly_proto::transport::ZenohSettings;

/// A peer that listens on / connects to the given endpoints.
pub async fn session(listen: Vec<String>, connect: Vec<String>) -> Result<zenoh::Session> {
    open(ZenohSettings { listen, connect, ..ZenohSettings::default() }).await
}

/// A client of the peer (or router) at `connect`: it opens no listener of its own, so gossip
/// does not mesh it with every other client. Simulated fleets use this: N peers on one machine
/// would otherwise open N·(N−1)/2 links among themselves (2,016 for 64 UAVs) that carry nothing.
pub async fn client(connect: Vec<String>) -> Result<zenoh::Session> {
    open(ZenohSettings { mode: "client".into(), connect, ..ZenohSettings::default() }).await
}

async fn open(s: ZenohSettings) -> Result<zenoh::Session> {
    zenoh::open(s.to_config()?).await.map_err(|e| anyhow!("zenoh: {e}"))
}
