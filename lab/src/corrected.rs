//! Corrected sets: the states a policy flew into, each labelled with the expert's actions from
//! there (what `dreamfly lab dagger` writes and `lab train policy|litestop --dagger` learns from).

use anyhow::{Context, Result, anyhow, bail};
use dreamfly_proto::Action;
use dreamfly_sim::dataset::Episode;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// One flown episode: `episode.poses` are the states the policy decided in (then the goal),
/// `episode.actions` what it executed there (a final Stop where it ended), `labels[t]` the
/// expert's first actions from state t.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Corrected {
    pub episode: Episode,
    pub labels: Vec<Vec<Action>>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
/// A whole corrected set, as written to its JSON file.
pub struct CorrectedSet {
    /// The policy spec that flew.
    pub policy: String,
    pub split: String,
    pub episodes: Vec<Corrected>,
}

impl CorrectedSet {
    /// Reads a set and checks that every episode has one label per executed action.
    pub fn load(file: &Path) -> Result<CorrectedSet> {
        let text = std::fs::read_to_string(file).with_context(|| format!("reading {}", file.display()))?;
        let set: CorrectedSet = serde_json::from_str(&text)
            .map_err(|e| anyhow!("{}: not a corrected set from `dreamfly lab dagger`: {e}", file.display()))?;
        for (i, c) in set.episodes.iter().enumerate() {
            let e = &c.episode;
            if c.labels.is_empty() || c.labels.len() != e.actions.len() || e.poses.len() != e.actions.len() + 1 {
                bail!(
                    "{}: episode {i} ({}): {} labels, {} actions, {} poses (expected n, n, n + 1 with n ≥ 1)",
                    file.display(),
                    e.image_path,
                    c.labels.len(),
                    e.actions.len(),
                    e.poses.len()
                );
            }
        }
        Ok(set)
    }
}
