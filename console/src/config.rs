//! `config/console.toml`: where the console listens, which fleet it watches, who may log in,
//! and the bounds that keep it responsive (history, per-browser queue).

use dreamfly_proto::keys::validate_name;
use dreamfly_proto::transport::ZenohSettings;
use serde::{Deserialize, Serialize};

/// The shortest operator token accepted: guessing 24 random characters is not a practical attack.
pub const MIN_TOKEN_LEN: usize = 24;

/// One `[[operator]]` entry: who may log in, and with what.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OperatorConfig {
    /// Shown in the UI and sent with every command this operator publishes.
    pub name: String,
    /// The secret the operator logs in with.
    pub token: String,
}

/// The whole file. Unknown keys are refused, so a misspelt bound fails at start instead of
/// silently keeping its default; [`ConsoleConfig::validate`] checks the rest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConsoleConfig {
    /// The fleet watched (`dreamfly/<fleet>/**`) and commanded; a valid key chunk.
    pub fleet: String,
    /// HTTP address, e.g. "127.0.0.1:8080".
    #[serde(default = "default_http")]
    pub http: String,
    /// Decision events kept per UAV (the stop-probability timeline, the UAV page on load).
    #[serde(default = "default_history")]
    pub history: usize,
    /// Poses kept per UAV for the map.
    #[serde(default = "default_path_points")]
    pub path_points: usize,
    /// Frames queued per browser before the oldest are dropped.
    #[serde(default = "default_client_queue")]
    pub client_queue: usize,
    /// A UAV with no telemetry for this long shows as OFFLINE.
    #[serde(default = "default_offline_after_s")]
    pub offline_after_s: f64,
    /// How long a login lasts, in hours.
    #[serde(default = "default_session_hours")]
    pub session_hours: f64,
    /// The `[[operator]]` entries; at least one, each token unique.
    #[serde(rename = "operator", default)]
    pub operators: Vec<OperatorConfig>,
    /// The Zenoh session the console opens.
    #[serde(default)]
    pub zenoh: ZenohSettings,
    /// Where the edges' flight recordings (`*.mcap`) are, for the past-flights page; `None`:
    /// no past flights. Relative to the working directory.
    #[serde(default)]
    pub recordings: Option<std::path::PathBuf>,
    /// Where the top-down maps are ([`crate::maps`]); `None`: every UAV on a grid.
    #[serde(default)]
    pub maps: Option<std::path::PathBuf>,
}

fn default_http() -> String {
    "127.0.0.1:8080".into()
}
fn default_history() -> usize {
    300
}
fn default_path_points() -> usize {
    2000
}
fn default_client_queue() -> usize {
    256
}
fn default_offline_after_s() -> f64 {
    5.0
}
fn default_session_hours() -> f64 {
    12.0
}

/// A config the console refuses to start with, naming the key.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("console config: {field}: {reason}")]
pub struct ConfigError {
    /// The key as the file spells it, e.g. `operator[0].token`.
    pub field: String,
    /// What is wrong with its value.
    pub reason: String,
}

impl ConsoleConfig {
    /// A config for `fleet` with the defaults above and one operator.
    pub fn new(fleet: &str, operator: OperatorConfig) -> Self {
        ConsoleConfig {
            fleet: fleet.into(),
            http: default_http(),
            history: default_history(),
            path_points: default_path_points(),
            client_queue: default_client_queue(),
            offline_after_s: default_offline_after_s(),
            session_hours: default_session_hours(),
            operators: vec![operator],
            zenoh: ZenohSettings::default(),
            recordings: None,
            maps: None,
        }
    }

    /// Checks what serde cannot: names, token strength, positive bounds.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let err = |field: &str, reason: String| Err(ConfigError { field: field.into(), reason });
        if let Err(e) = validate_name(&self.fleet) {
            return err("fleet", e.to_string());
        }
        if self.operators.is_empty() {
            return err("operator", "no [[operator]] entry: nobody could log in".into());
        }
        for (i, o) in self.operators.iter().enumerate() {
            if o.name.trim().is_empty() || o.name.len() > 64 {
                return err(&format!("operator[{i}].name"), "must be 1..=64 bytes".into());
            }
            if o.token.len() < MIN_TOKEN_LEN {
                return err(&format!("operator[{i}].token"), format!("shorter than {MIN_TOKEN_LEN} characters"));
            }
            if self.operators[..i].iter().any(|p| p.token == o.token) {
                return err(&format!("operator[{i}].token"), "used by another operator".into());
            }
        }
        for (field, v) in
            [("history", self.history), ("path_points", self.path_points), ("client_queue", self.client_queue)]
        {
            if v == 0 {
                return err(field, "must be at least 1".into());
            }
        }
        for (field, v) in [("offline_after_s", self.offline_after_s), ("session_hours", self.session_hours)] {
            if !(v.is_finite() && v > 0.0) {
                return err(field, format!("{v} is not a positive number of seconds/hours"));
            }
        }
        Ok(())
    }
}

/// A fresh random token (hex of 16 random bytes), for `dreamfly demo` and first setups.
pub fn random_token() -> Result<String, getrandom::Error> {
    let mut b = [0u8; 16];
    getrandom::fill(&mut b)?;
    Ok(b.iter().map(|x| format!("{x:02x}")).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn op(token: &str) -> OperatorConfig {
        OperatorConfig { name: "alice".into(), token: token.into() }
    }

    #[test]
    fn parses_the_shipped_file() {
        let c: ConsoleConfig = toml::from_str(include_str!("../../config/console.toml")).unwrap();
        c.validate().unwrap();
        assert_eq!(c.operators.len(), 1);
    }

    #[test]
    fn refuses_weak_or_missing_operators_and_zero_bounds() {
        let good = ConsoleConfig::new("f", op(&"x".repeat(MIN_TOKEN_LEN)));
        good.validate().unwrap();
        let mut c = good.clone();
        c.operators.clear();
        assert_eq!(c.validate().unwrap_err().field, "operator");
        let c = ConsoleConfig::new("f", op("short"));
        assert_eq!(c.validate().unwrap_err().field, "operator[0].token");
        let mut c = good.clone();
        c.client_queue = 0;
        assert_eq!(c.validate().unwrap_err().field, "client_queue");
        let mut c = good.clone();
        c.offline_after_s = f64::NAN;
        assert_eq!(c.validate().unwrap_err().field, "offline_after_s");
        let mut c = good;
        c.fleet = "a/b".into();
        assert_eq!(c.validate().unwrap_err().field, "fleet");
        assert!(toml::from_str::<ConsoleConfig>("fleet = \"f\"\ncolour = 1\n").is_err());
    }

    #[test]
    fn random_tokens_are_long_and_differ() {
        let (a, b) = (random_token().unwrap(), random_token().unwrap());
        assert!(a.len() >= MIN_TOKEN_LEN && a != b);
    }
}
