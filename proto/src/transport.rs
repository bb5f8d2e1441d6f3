//! Zenoh session settings, as every process's config file spells them.
//!
//! Multicast scouting is off by default: a fleet should connect where it is told to, not to
//! whatever answers on the LAN.

use serde::{Deserialize, Serialize};

/// The `[zenoh]` table of a process's config file. Unknown keys are refused so that a typo
/// fails at start rather than silently falling back to a default.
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
    /// Discover peers by UDP multicast. Off by default (see the module comment).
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

/// Settings that do not make a Zenoh config, naming what was wrong.
#[derive(Debug, thiserror::Error)]
#[error("zenoh config {what}: {reason}")]
pub struct SettingsError {
    /// The setting (`mode`, `listen`, ...) or the config file's path.
    pub what: String,
    /// Why it was refused.
    pub reason: String,
}

impl ZenohSettings {
    /// The Zenoh config these settings describe: `config_file` first, then each field set here
    /// over it. Errors on an unknown mode, an unreadable config file, or a value Zenoh refuses.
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
