//! The benchmark's splits and the data generator that writes them.
//!
//! Splits are declared in `config/datagen.toml` (environments by style and seed, routes per
//! environment, a route seed). Every route has its own ChaCha stream keyed by (split seed,
//! environment, index), so generation is parallel and still identical on every run.

use crate::city::{City, CitySpec, Style};
use crate::dataset::Episode;
use crate::dynamics::Limits;
use crate::expert::ExpertConfig;
use crate::instructions;
use crate::language::{self, Family, InstructionStyle};
use crate::route::{self, AltitudeClass, DistanceClass, Route};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Attempts per route before it counts as a failure.
const ATTEMPTS: usize = 8;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatagenConfig {
    pub split: Vec<SplitSpec>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SplitSpec {
    pub name: String,
    pub routes_per_env: usize,
    pub route_seed: u64,
    pub envs: Vec<EnvGroup>,
    /// The instruction styles written for these routes, each its own split
    /// ([`language::split_name`]); the route style alone when absent.
    #[serde(default = "route_style_only")]
    pub styles: Vec<InstructionStyle>,
    /// Also write every style in the held-out phrasing family (`<name>_language…`).
    #[serde(default)]
    pub held_out_language: bool,
}

fn route_style_only() -> Vec<InstructionStyle> {
    vec![InstructionStyle::Route]
}

/// No routes yet, written in the route style alone: fill in the rest.
impl Default for SplitSpec {
    fn default() -> Self {
        SplitSpec {
            name: String::new(),
            routes_per_env: 0,
            route_seed: 0,
            envs: Vec::new(),
            styles: route_style_only(),
            held_out_language: false,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvGroup {
    pub style: Style,
    pub seeds: Vec<u64>,
}

/// `env_sim_<style>_<seed>`: the first component of every `image_path`.
pub fn env_name(spec: &CitySpec) -> String {
    format!("env_sim_{}_{:02}", spec.style, spec.seed)
}

impl SplitSpec {
    pub fn cities(&self) -> Vec<CitySpec> {
        self.envs.iter().flat_map(|g| g.seeds.iter().map(|&s| CitySpec::new(s, g.style))).collect()
    }

    /// Every (style, family) this spec writes, the route style in the training family first.
    pub fn versions(&self) -> Vec<(InstructionStyle, Family)> {
        let families: &[Family] =
            if self.held_out_language { &[Family::Train, Family::HeldOut] } else { &[Family::Train] };
        families.iter().flat_map(|&f| self.styles.iter().map(move |&s| (s, f))).collect()
    }

    /// The names of the splits this spec writes, in [`SplitSpec::versions`] order.
    pub fn split_names(&self) -> Vec<String> {
        self.versions().into_iter().map(|(s, f)| language::split_name(&self.name, s, f)).collect()
    }
}

/// A generated split.
#[derive(Debug, Clone)]
pub struct SplitData {
    pub name: String,
    pub episodes: Vec<Episode>,
    /// Routes given up after [`ATTEMPTS`] tries (expert found no path within its budget).
    pub failures: usize,
    /// Sampling attempts, successful or not.
    pub attempts: usize,
}

fn route_rng(split_seed: u64, spec: &CitySpec, index: usize) -> ChaCha8Rng {
    let style = match spec.style {
        Style::BigCity => 1u64,
        Style::SmallCity => 2,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(
        split_seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ spec.seed.rotate_left(24) ^ (style << 60),
    );
    rng.set_stream(index as u64);
    rng
}

/// One route with an instruction per version (`versions[i]`'s in `[i]`), or `None` after
/// [`ATTEMPTS`] failed tries. The route style in the training family draws from the route's
/// own stream, as it always has; every other version from a stream of its own, so adding a
/// version changes no other.
fn make_episode(
    city: &City,
    split_seed: u64,
    index: usize,
    versions: &[(InstructionStyle, Family)],
    attempts: &mut usize,
) -> Option<Vec<Episode>> {
    let mut rng = route_rng(split_seed, &city.spec, index);
    let distance = DistanceClass::ALL[index % 3];
    let altitude = AltitudeClass::ALL[(index / 3) % 3];
    let limits = Limits::default();
    let cfg = ExpertConfig::default();
    let route: Route = (0..ATTEMPTS).find_map(|_| {
        *attempts += 1;
        let l = &city.landmarks[rng.random_range(0..city.landmarks.len())];
        route::sample(city, &limits, l, distance, altitude, &mut rng, &cfg).ok()
    })?;
    let vis = instructions::visibility(city, &route);
    let env = env_name(&city.spec);
    let episode = |instruction: String| Episode {
        image_path: format!("{env}/astar_data/{}_{}/route_{index:04}", altitude.name(), distance.name()),
        env: env.clone(),
        instruction,
        altitude: Some(altitude),
        distance: Some(distance),
        frames: (0..route.actions.len()).map(|i| format!("{i:03}")).collect(),
        actions: route.actions.clone(),
        poses: route.poses.clone(),
    };
    Some(
        versions
            .iter()
            .map(|&(style, family)| {
                let text = if (style, family) == (InstructionStyle::Route, Family::Train) {
                    language::write(city, &route, &vis, style, family, &mut rng)
                } else {
                    let code = 1 + style as u64 + 8 * family as u64;
                    let mut own =
                        route_rng(split_seed.wrapping_add(code.wrapping_mul(0xD1B5_4A32_D192_ED03)), &city.spec, index);
                    language::write(city, &route, &vis, style, family, &mut own)
                };
                episode(text)
            })
            .collect(),
    )
}

/// Generates a spec's splits, one per [`SplitSpec::versions`] entry (same routes, each with its
/// own instructions); `progress` is called once per route from worker threads.
pub fn generate(spec: &SplitSpec, progress: &(dyn Fn() + Sync)) -> Vec<SplitData> {
    let versions = spec.versions();
    let cities: Vec<City> = spec.cities().into_par_iter().map(City::generate).collect();
    let jobs: Vec<(usize, usize)> =
        (0..cities.len()).flat_map(|c| (0..spec.routes_per_env).map(move |i| (c, i))).collect();
    let results: Vec<(Option<Vec<Episode>>, usize)> = jobs
        .par_iter()
        .map(|&(c, i)| {
            let mut attempts = 0;
            let e = make_episode(&cities[c], spec.route_seed, i, &versions, &mut attempts);
            progress();
            (e, attempts)
        })
        .collect();
    let attempts = results.iter().map(|r| r.1).sum();
    let failures = results.iter().filter(|r| r.0.is_none()).count();
    let routes: Vec<Vec<Episode>> = results.into_iter().filter_map(|r| r.0).collect();
    spec.split_names()
        .into_iter()
        .enumerate()
        .map(|(v, name)| SplitData {
            name,
            episodes: routes.iter().map(|r| r[v].clone()).collect(),
            failures,
            attempts,
        })
        .collect()
}

/// Pairs of episodes (one from each list) in the same environment whose starts are within
/// 1 m and goals within 1 m: a split that should be disjoint from another must have none.
pub fn overlaps(a: &[Episode], b: &[Episode]) -> usize {
    let mut by_env: BTreeMap<&str, Vec<&Episode>> = BTreeMap::new();
    for e in b {
        by_env.entry(&e.env).or_default().push(e);
    }
    a.iter()
        .filter(|e| {
            by_env.get(e.env.as_str()).is_some_and(|others| {
                others.iter().any(|o| {
                    o.start().distance(&e.start()) < 1.0 && dreamfly_proto::pose::distance(o.goal(), e.goal()) < 1.0
                })
            })
        })
        .count()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny(name: &str, seed: u64, style: Style) -> SplitSpec {
        SplitSpec {
            name: name.into(),
            routes_per_env: 6,
            route_seed: seed,
            envs: vec![EnvGroup { style, seeds: vec![0, 1] }],
            styles: InstructionStyle::ALL.to_vec(),
            held_out_language: true,
        }
    }

    #[test]
    fn generation_is_deterministic_and_expert_routes_replay_clean() {
        let spec = tiny("t", 9, Style::BigCity);
        let a = generate(&spec, &|| {});
        let b = generate(&spec, &|| {});
        let names: Vec<&str> = a.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["t", "t_landmark", "t_goal", "t_language", "t_language_landmark", "t_language_goal"]);
        for (a, b) in a.iter().zip(&b) {
            assert_eq!(a.episodes, b.episodes);
        }
        let route = &a[0];
        assert_eq!(route.episodes.len() + route.failures, 12);
        for split in &a {
            // The same routes under every wording, each wording its own.
            assert_eq!(split.episodes.len(), route.episodes.len());
            for (e, r) in split.episodes.iter().zip(&route.episodes) {
                assert_eq!((&e.image_path, &e.actions, &e.poses), (&r.image_path, &r.actions, &r.poses));
                assert!(split.name == "t" || e.instruction != r.instruction, "{}: {}", split.name, e.instruction);
            }
        }
        for e in &route.episodes {
            let city = City::generate(CitySpec::new(if e.env.ends_with("00") { 0 } else { 1 }, Style::BigCity));
            let t = route::fly(&city, &Limits::default(), e.start(), &e.actions, e.goal());
            let m = t.metrics();
            assert!(m.success && m.ne < 1e-6 && m.collisions == 0, "{}: {m:?}", e.image_path);
            assert_eq!(*e.actions.last().unwrap(), dreamfly_proto::Action::Stop);
        }
    }

    #[test]
    fn the_route_text_is_the_same_with_or_without_other_styles() {
        let mut alone = tiny("t", 9, Style::BigCity);
        alone.styles = vec![InstructionStyle::Route];
        alone.held_out_language = false;
        let with_all = generate(&tiny("t", 9, Style::BigCity), &|| {});
        assert_eq!(generate(&alone, &|| {})[0].episodes, with_all[0].episodes);
    }

    #[test]
    fn different_route_seeds_do_not_overlap() {
        let a = generate(&tiny("a", 1, Style::SmallCity), &|| {}).remove(0);
        let b = generate(&tiny("b", 2, Style::SmallCity), &|| {}).remove(0);
        assert_eq!(overlaps(&a.episodes, &b.episodes), 0);
        assert_eq!(overlaps(&a.episodes, &a.episodes), a.episodes.len());
    }
}
