//! Configuration files: TOML, unknown keys rejected, every error naming the file, the key
//! and the reason. Each process has an embedded default so that it runs with no file at all.

use anyhow::{Context, Result};
use serde::de::DeserializeOwned;
use std::path::Path;

/// The default datagen config, as shipped in `config/datagen.toml`.
pub const DATAGEN_DEFAULT: &str = include_str!("../config/datagen.toml");

/// Parses TOML text; `origin` names where it came from in errors.
pub fn parse<T: DeserializeOwned>(text: &str, origin: &str) -> Result<T> {
    // toml's message carries the line, column and key path of the offending entry.
    toml::from_str(text).map_err(|e| anyhow::anyhow!("{origin}: {e}"))
}

/// The Zenoh config of a process's `[zenoh]` table, with where it listens logged: at `warn`
/// for every endpoint other hosts can reach, so that exposing a process is never silent.
pub fn zenoh_config(process: &str, s: &dreamfly_proto::transport::ZenohSettings) -> Result<zenoh::Config> {
    let config = s.to_config()?;
    match (s.listen_endpoints(), &s.config_file) {
        (l, Some(file)) if l.is_empty() => tracing::info!("{process}: zenoh listens where {file} says"),
        (l, _) if l.is_empty() => tracing::info!("{process}: zenoh {} opens no listener", s.mode),
        (l, _) => tracing::info!("{process}: zenoh listens on {}", l.join(", ")),
    }
    for e in s.exposed_endpoints() {
        tracing::warn!(
            "{process}: zenoh listens on {e}, reachable from other hosts (set in the config's [zenoh] listen)"
        );
    }
    Ok(config)
}

/// Reads a config file, or the embedded default when `path` is `None`.
pub fn load<T: DeserializeOwned>(path: Option<&Path>, default: &str, default_name: &str) -> Result<T> {
    match path {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("cannot read config {}", p.display()))?;
            parse(&text, &p.display().to_string())
        }
        None => parse(default, default_name),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dreamfly_sim::splits::DatagenConfig;

    #[test]
    fn embedded_default_parses() {
        let c: DatagenConfig = parse(DATAGEN_DEFAULT, "datagen.toml").unwrap();
        assert_eq!(c.split.len(), 6);
        let cal = c.split.iter().find(|s| s.name == "calibration").unwrap();
        assert_eq!(cal.cities().len() * cal.routes_per_env, 64);
        let val = c.split.iter().find(|s| s.name == "validation").unwrap();
        assert_eq!(val.cities().len() * val.routes_per_env, 256);
        let more = c.split.iter().find(|s| s.name == "train_more").unwrap();
        assert_eq!(more.cities().len() * more.routes_per_env, 4000);
    }

    #[test]
    fn reader_routes_use_a_seed_and_name_of_their_own() {
        let reader: DatagenConfig =
            parse(include_str!("../config/datagen-reader.toml"), "datagen-reader.toml").unwrap();
        let default: DatagenConfig = parse(DATAGEN_DEFAULT, "datagen.toml").unwrap();
        for extra in &reader.split {
            for split in &default.split {
                assert_ne!(extra.route_seed, split.route_seed, "{} shares {}'s seed", extra.name, split.name);
                assert_ne!(extra.name, split.name);
            }
        }
    }

    #[test]
    fn memory_default_matches_the_code_defaults() {
        let c: dreamfly_cloud::memory::MemoryConfig =
            parse(dreamfly_cloud::memory::causal::MEMORY_TOML, "memory.toml").unwrap();
        assert_eq!(c, dreamfly_cloud::memory::MemoryConfig::default());
    }

    #[test]
    fn errors_name_file_key_and_reason() {
        let bad = "[[split]]\nname = \"x\"\nroutes_per_env = 1\nroute_seed = 1\ncolour = 3\nenvs = []\n";
        let e = parse::<DatagenConfig>(bad, "my.toml").unwrap_err().to_string();
        assert!(e.contains("my.toml") && e.contains("colour"), "{e}");
        let bad_style = "[[split]]\nname = \"x\"\nroutes_per_env = 1\nroute_seed = 1\nenvs = [{ style = \"megacity\", seeds = [1] }]\n";
        let e = parse::<DatagenConfig>(bad_style, "my.toml").unwrap_err().to_string();
        assert!(e.contains("megacity") && e.contains("bigcity"), "{e}");
    }
}
