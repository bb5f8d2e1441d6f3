//! The human-written test split: instructions people wrote, by hand, for routes of the
//! generated test splits — the one split no generator produced.
//!
//! `sim/data/test_human.json` lists, per instruction, the split and route it describes
//! (`image_path`), the style it was written in, and the text. [`split`] joins them with the
//! routes as generated, so the episodes are the generator's routes with people's words.

use crate::dataset::Episode;
use crate::language::{Family, InstructionStyle, split_name};
use crate::splits::SplitData;
use serde::{Deserialize, Serialize};

/// The instructions, as shipped.
pub const TEST_HUMAN: &str = include_str!("../data/test_human.json");

/// The split's name.
pub const NAME: &str = "test_human";

/// One instruction a person wrote for one route.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Written {
    /// The generated split holding the route (`test_unseen`, `test_seen`).
    pub split: String,
    /// The route's `image_path` in that split.
    pub image_path: String,
    /// How the person said it.
    pub style: InstructionStyle,
    /// What they wrote.
    pub instruction: String,
}

/// The shipped instructions.
pub fn written() -> Result<Vec<Written>, String> {
    serde_json::from_str(TEST_HUMAN).map_err(|e| format!("sim/data/test_human.json: {e}"))
}

/// The splits `written` needs.
pub fn needs(written: &[Written]) -> Vec<String> {
    let mut names: Vec<String> = written.iter().map(|w| w.split.clone()).collect();
    names.sort();
    names.dedup();
    names
}

/// The human split: each written instruction on its route from `generated`. An instruction
/// whose route is not there (another config, a changed generator) is an error naming it.
pub fn split(written: &[Written], generated: &[SplitData]) -> Result<SplitData, String> {
    let episodes = written
        .iter()
        .enumerate()
        .map(|(i, w)| {
            let split = generated
                .iter()
                .find(|s| s.name == w.split)
                .ok_or_else(|| format!("test_human.json entry {i}: split {} was not generated", w.split))?;
            let route = split
                .episodes
                .iter()
                .find(|e| e.image_path == w.image_path)
                .ok_or_else(|| format!("test_human.json entry {i}: {} has no route {}", w.split, w.image_path))?;
            if w.instruction.trim().is_empty() {
                return Err(format!("test_human.json entry {i}: empty instruction"));
            }
            Ok(Episode { instruction: w.instruction.clone(), ..route.clone() })
        })
        .collect::<Result<Vec<_>, String>>()?;
    Ok(SplitData { name: NAME.to_string(), episodes, failures: 0, attempts: 0 })
}

/// The name of [`generated_twin`]'s split.
pub const TWIN_NAME: &str = "test_human_generated";

/// The same episodes as [`split`], in the same order, each with the generator's instruction
/// for its route in the style the person wrote in (the training phrasing family): what a
/// person's words are compared against, route for route.
pub fn generated_twin(written: &[Written], generated: &[SplitData]) -> Result<SplitData, String> {
    let episodes = written
        .iter()
        .enumerate()
        .map(|(i, w)| {
            let name = split_name(&w.split, w.style, Family::Train);
            let split = generated
                .iter()
                .find(|s| s.name == name)
                .ok_or_else(|| format!("test_human.json entry {i}: split {name} was not generated"))?;
            split
                .episodes
                .iter()
                .find(|e| e.image_path == w.image_path)
                .cloned()
                .ok_or_else(|| format!("test_human.json entry {i}: {name} has no route {}", w.image_path))
        })
        .collect::<Result<Vec<_>, String>>()?;
    Ok(SplitData { name: TWIN_NAME.to_string(), episodes, failures: 0, attempts: 0 })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::splits::{DatagenConfig, generate};
    use std::collections::BTreeSet;

    #[test]
    fn every_written_instruction_finds_its_route_in_the_default_splits() {
        let people = written().unwrap();
        assert!(people.len() >= 150, "{} instructions", people.len());
        for style in InstructionStyle::ALL {
            let n = people.iter().filter(|w| w.style == style).count();
            assert!(n >= 50, "{n} in the {} style", style.name());
        }
        let pairs: BTreeSet<(&str, InstructionStyle)> =
            people.iter().map(|w| (w.image_path.as_str(), w.style)).collect();
        assert_eq!(pairs.len(), people.len(), "one instruction per route and style");
        let cfg: DatagenConfig = toml::from_str(include_str!("../../config/datagen.toml")).unwrap();
        let generated: Vec<SplitData> = cfg
            .split
            .iter()
            .filter(|s| needs(&people).contains(&s.name))
            .flat_map(|s| {
                generate(
                    &crate::splits::SplitSpec {
                        styles: vec![InstructionStyle::Route],
                        held_out_language: false,
                        ..s.clone()
                    },
                    &|| {},
                )
            })
            .collect();
        let human = split(&people, &generated).unwrap();
        assert_eq!(human.episodes.len(), people.len());
        assert!(human.episodes.iter().zip(&people).all(|(e, w)| e.instruction == w.instruction));
        // A route that is not there is named.
        let wrong = Written { image_path: "env_sim_smallcity_100/astar_data/x/route_9999".into(), ..people[0].clone() };
        let e = split(&[wrong], &generated).unwrap_err();
        assert!(e.contains("route_9999"), "{e}");
        // The twin needs every style's split; with the route style alone it names what is missing.
        let e = generated_twin(&people, &generated).unwrap_err();
        assert!(e.contains("_landmark") || e.contains("_goal"), "{e}");
    }

    #[test]
    fn the_generated_twin_flies_the_same_episodes_in_the_generators_words() {
        let people = written().unwrap();
        let cfg: DatagenConfig = toml::from_str(include_str!("../../config/datagen.toml")).unwrap();
        let generated: Vec<SplitData> = cfg
            .split
            .iter()
            .filter(|s| needs(&people).contains(&s.name))
            .flat_map(|s| generate(&crate::splits::SplitSpec { held_out_language: false, ..s.clone() }, &|| {}))
            .collect();
        let human = split(&people, &generated).unwrap();
        let twin = generated_twin(&people, &generated).unwrap();
        assert_eq!(twin.episodes.len(), human.episodes.len());
        for ((t, h), w) in twin.episodes.iter().zip(&human.episodes).zip(&people) {
            assert_eq!((&t.image_path, &t.actions), (&h.image_path, &h.actions), "same route, same expert");
            assert_ne!(t.instruction, h.instruction);
            let own = &generated.iter().find(|s| s.name == split_name(&w.split, w.style, Family::Train)).unwrap();
            assert!(own.episodes.iter().any(|e| e.instruction == t.instruction), "the {} style's text", w.style.name());
        }
    }
}
