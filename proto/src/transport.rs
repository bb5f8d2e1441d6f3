//! Zenoh session settings, as every process's config file spells them.
//!
//! Multicast scouting is off by default: a fleet should connect where it is told to, not to
//! whatever answers on the LAN.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ZenohSettings {
    /// "peer", "client", or "router" (a process that others connect to and that routes for
    /// them, as zenohd does).
    #[serde(default = "peer")]
    pub mode: String,
    /// Endpoints to listen on, e.g. "tcp/127.0.0.1:7447".
    #[serde(default)]
    pub listen: Vec<String>,
    /// Endpoints to connect to (a router, or a peer).
    #[serde(default)]
    pub connect: Vec<String>,
    #[serde(default)]
    pub multicast_scouting: bool,
    /// A zenoh JSON5 config file applied first (auth, ACL, TLS); the fields above override it.
    #[serde(default)]
    pub config_file: Option<String>,
}

fn peer() -> String {
    "peer".into()
}

impl Default for ZenohSettings {
    fn default() -> Self {
        ZenohSettings {
            mode: peer(),
            listen: Vec::new(),
            connect: Vec::new(),
            multicast_scouting: false,
            config_file: None,
        }
    }
}

#[derive(Debug, thiserror::Error)]
#[error("zenoh config {what}: {reason}")]
pub struct SettingsError {
    pub what: String,
    pub reason: String,
}

impl ZenohSettings {
    pub fn to_config(&self) -> Result<zenoh::Config, SettingsError> {
        let err = |what: &str, e: &dyn std::fmt::Display| SettingsError { what: what.into(), reason: e.to_string() };
        if !["peer", "client", "router"].contains(&self.mode.as_str()) {
            return Err(err("mode", &format!("{:?} is not \"peer\", \"client\" or \"router\"", self.mode)));
        }
        let mut c = match &self.config_file {
            Some(f) => zenoh::Config::from_file(f).map_err(|e| err(f, &e))?,
            None => zenoh::Config::default(),
        };
        c.insert_json5("mode", &json(&self.mode)).map_err(|e| err("mode", &e))?;
        if !self.listen.is_empty() {
            c.insert_json5("listen/endpoints", &json(&self.listen)).map_err(|e| err("listen", &e))?;
        }
        if !self.connect.is_empty() {
            c.insert_json5("connect/endpoints", &json(&self.connect)).map_err(|e| err("connect", &e))?;
        }
        c.insert_json5("scouting/multicast/enabled", &json(&self.multicast_scouting))
            .map_err(|e| err("multicast_scouting", &e))?;
        Ok(c)
    }
}

/// JSON text of a value (strings quoted, lists bracketed), as `insert_json5` wants it.
fn json<T: Serialize>(v: &T) -> String {
    serde_json::to_string(v).unwrap_or_default()
}
