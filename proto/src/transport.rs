//! Zenoh session settings, as every process's config file spells them.
//!
//! Multicast scouting is off by default: a fleet should connect where it is told to, not to
//! whatever answers on the LAN. And a peer or router listens on this host only
//! ([`DEFAULT_LISTEN`]) unless `listen` or a Zenoh config file says otherwise: Zenoh's own
//! default, every interface on a random port, would let anyone on the network join the fleet.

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

/// The largest Zenoh message a session reassembles: the codec's payload limit plus room for
/// Zenoh's own headers. A bigger one is dropped by the transport before it is buffered whole.
pub const MAX_MESSAGE_BYTES: usize = crate::codec::MAX_PAYLOAD_BYTES + 64 * 1024;

/// Where a peer or router listens when neither `listen` nor `config_file` says: loopback, on a
/// port the OS picks (peers on this host still find each other through it).
pub const DEFAULT_LISTEN: &str = "tcp/127.0.0.1:0";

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
        let listen = self.listen_endpoints();
        if !listen.is_empty() {
            c.insert_json5("listen/endpoints", &json(&listen)).map_err(|e| err("listen", &e))?;
        }
        if !self.connect.is_empty() {
            c.insert_json5("connect/endpoints", &json(&self.connect)).map_err(|e| err("connect", &e))?;
        }
        c.insert_json5("scouting/multicast/enabled", &json(&self.multicast_scouting))
            .map_err(|e| err("multicast_scouting", &e))?;
        // Zenoh reassembles a message of up to 1 GiB before anyone can look at it; nothing we
        // send is bigger than the codec's limit, so refuse more at the transport.
        let rx_limit = "transport/link/rx/max_message_size";
        let configured = c.get_json(rx_limit).ok().and_then(|v| v.parse::<usize>().ok());
        if configured.is_none_or(|n| n > MAX_MESSAGE_BYTES) {
            c.insert_json5(rx_limit, &MAX_MESSAGE_BYTES.to_string()).map_err(|e| err(rx_limit, &e))?;
        }
        Ok(c)
    }
}

impl ZenohSettings {
    /// The endpoints this session listens on: `listen`, or [`DEFAULT_LISTEN`] for a peer or
    /// router whose settings name neither listen endpoints nor a config file (which then
    /// decides); none for a client.
    pub fn listen_endpoints(&self) -> Vec<String> {
        match (&self.listen, &self.config_file, self.mode.as_str()) {
            (l, _, _) if !l.is_empty() => l.clone(),
            (_, None, "peer" | "router") => vec![DEFAULT_LISTEN.to_string()],
            _ => Vec::new(),
        }
    }

    /// The listen endpoints reachable from other hosts (not loopback, not a local socket
    /// file): what a process logs as a warning at start, so that exposure is always a choice.
    pub fn exposed_endpoints(&self) -> Vec<String> {
        self.listen_endpoints().into_iter().filter(|e| !is_local(e)).collect()
    }
}

/// Whether a Zenoh endpoint (`proto/address[?config]`) is reachable from this host only.
fn is_local(endpoint: &str) -> bool {
    let Some((proto, rest)) = endpoint.split_once('/') else { return false };
    if proto.starts_with("unixsock") || proto == "unixpipe" {
        return true;
    }
    let address = rest.split(['?', '#']).next().unwrap_or_default();
    let host = address.rsplit_once(':').map_or(address, |(h, _)| h);
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host.eq_ignore_ascii_case("localhost") || host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

/// JSON text of a value (strings quoted, lists bracketed), as `insert_json5` wants it.
fn json<T: Serialize>(v: &T) -> String {
    serde_json::to_string(v).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings(mode: &str, listen: &[&str]) -> ZenohSettings {
        ZenohSettings {
            mode: mode.into(),
            listen: listen.iter().map(|s| s.to_string()).collect(),
            ..Default::default()
        }
    }

    #[test]
    fn peers_and_routers_listen_on_loopback_unless_told() {
        assert_eq!(settings("peer", &[]).listen_endpoints(), [DEFAULT_LISTEN]);
        assert_eq!(settings("router", &[]).listen_endpoints(), [DEFAULT_LISTEN]);
        assert!(settings("client", &[]).listen_endpoints().is_empty());
        let with_file = ZenohSettings { config_file: Some("z.json5".into()), ..Default::default() };
        assert!(with_file.listen_endpoints().is_empty(), "the file decides");
        let c = settings("peer", &[]).to_config().unwrap();
        assert!(c.get_json("listen/endpoints").unwrap().contains("127.0.0.1:0"));
    }

    #[test]
    fn endpoints_reachable_from_elsewhere_are_named() {
        for local in [
            "tcp/127.0.0.1:7447",
            "tcp/[::1]:0",
            "tls/localhost:7447",
            "udp/127.0.0.2:1?iface=lo",
            "unixsock-stream/z.sock",
        ] {
            assert!(settings("peer", &[local]).exposed_endpoints().is_empty(), "{local}");
        }
        for open in ["tcp/0.0.0.0:7447", "tcp/[::]:0", "tcp/192.168.1.4:7447", "tls/fleet.example:7447", "nonsense"] {
            assert_eq!(settings("peer", &[open]).exposed_endpoints(), [open], "{open}");
        }
    }
}
