//! Zenoh sessions for the single-machine jobs (demo, benchmarks): the default settings
//! (multicast scouting off) with explicit listen / connect endpoints.

use anyhow::{Result, anyhow};
use dreamfly_proto::transport::ZenohSettings;

pub async fn session(listen: Vec<String>, connect: Vec<String>) -> Result<zenoh::Session> {
    let s = ZenohSettings { listen, connect, ..ZenohSettings::default() };
    zenoh::open(s.to_config()?).await.map_err(|e| anyhow!("zenoh: {e}"))
}
