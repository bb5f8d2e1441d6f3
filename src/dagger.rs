//! `dreamfly dagger`: corrected training data (DAgger, Ross et al. 2011).
//!
//! A policy trained on expert trajectories only has never seen the states its own mistakes
//! lead to, so a small early error compounds (docs/results.md, "What limits it"). Here the
//! policy flies episodes of a split closed-loop through the same edge loop as `eval`, and every
//! state it reaches is labelled with what the expert would do from there: hybrid A* from that
//! pose to the episode's goal. `train policy --dagger FILE` then learns from these steps beside
//! the expert data. Each step's memory is built from the frames the policy saw and its context
//! holds the actions it executed, exactly what it will be given when it flies.

use crate::eval::{MethodSpec, build_policy, cities, fly_episodes, subset};
use crate::policy_data;
use anyhow::{Context, Result, anyhow, bail};
use clap::Args;
use dreamfly_edge::flight::FlightReport;
use dreamfly_proto::{Action, Pose};
use dreamfly_sim::city::City;
use dreamfly_sim::dataset::Episode;
use dreamfly_sim::dynamics::{self, Limits};
use dreamfly_sim::expert::{self, ExpertConfig};
use dreamfly_sim::metrics::Summary;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Args)]
pub struct DaggerArgs {
    /// The policy that flies: a checkpoint DIR with eval's flags (DIR[:no-litestop][,...]).
    #[arg(long, default_value = "models/policy")]
    policy: String,
    #[arg(long, default_value = "data")]
    data: PathBuf,
    #[arg(long, default_value = "models/router")]
    router: PathBuf,
    /// The split whose episodes are flown (a training split: this is training data).
    #[arg(long, default_value = "train")]
    split: String,
    /// Episodes flown, taken evenly across the split (0 = all).
    #[arg(long, default_value_t = 500)]
    episodes: usize,
    /// Start the even spread this many episodes in (a later round flies other routes).
    #[arg(long, default_value_t = 0)]
    offset: usize,
    #[arg(long, default_value_t = 16)]
    parallel: usize,
    /// Expert actions kept per labelled step (the policy's chunk K or more).
    #[arg(long, default_value_t = 8)]
    label_len: usize,
    #[arg(long, default_value = "data/dagger.json")]
    out: PathBuf,
}

/// One flown episode: `episode.poses` are the states the policy decided in (then the goal),
/// `episode.actions` what it executed there (a final Stop where it ended), `labels[t]` the
/// expert's first actions from state t.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Corrected {
    pub episode: Episode,
    pub labels: Vec<Vec<Action>>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CorrectedSet {
    /// The policy spec that flew.
    pub policy: String,
    pub split: String,
    pub episodes: Vec<Corrected>,
}

impl CorrectedSet {
    pub fn load(file: &Path) -> Result<CorrectedSet> {
        let text = std::fs::read_to_string(file).with_context(|| format!("reading {}", file.display()))?;
        let set: CorrectedSet = serde_json::from_str(&text)
            .map_err(|e| anyhow!("{}: not a corrected set from `dreamfly dagger`: {e}", file.display()))?;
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

/// The states `report` decided in, labelled by the expert; the episode ends before the first
/// state the expert finds no route from (within its search budget),
/// so every kept step has a label and every memory its true prefix. `None` if not even the
/// start can be labelled.
pub fn correct(
    city: &City,
    e: &Episode,
    report: &FlightReport,
    label_len: usize,
    cfg: &ExpertConfig,
) -> Option<Corrected> {
    let limits = Limits::default();
    let goal = e.goal();
    let states: Vec<Pose> = std::iter::once(report.start).chain(report.poses.iter().copied()).collect();
    // A policy that flew into a wall stays closer to it than the expert's margin; from there
    // the expert plans with the UAV's own size (its first moves lead away from the wall).
    let tight = ExpertConfig { clearance: dynamics::UAV_RADIUS, ..*cfg };
    let labels: Vec<Vec<Action>> = states
        .iter()
        .map_while(|p| match expert::plan(city, &limits, *p, goal, cfg) {
            Err(expert::ExpertError::BlockedStart) => expert::plan(city, &limits, *p, goal, &tight).ok(),
            r => r.ok(),
        })
        .map(|mut plan| {
            plan.truncate(label_len.max(1));
            plan
        })
        .collect();
    if labels.is_empty() {
        return None;
    }
    let n = labels.len();
    // The state the flight ended in was decided in too: Stop (or the step limit) there.
    let actions: Vec<Action> = report.actions.iter().copied().chain([Action::Stop]).take(n).collect();
    let mut poses = states[..n].to_vec();
    poses.push(e.poses[e.poses.len() - 1]);
    let episode = Episode {
        image_path: format!("{}#dagger", e.image_path),
        frames: (0..n).map(|i| i.to_string()).collect(),
        actions,
        poses,
        ..e.clone()
    };
    Some(Corrected { episode, labels })
}

pub fn dagger(a: DaggerArgs) -> Result<()> {
    policy_data::ensure_training_split(&a.split)?;
    let spec: MethodSpec = a.policy.parse().map_err(|e: String| anyhow!("--policy {:?}: {e}", a.policy))?;
    if !matches!(spec, MethodSpec::Policy { .. }) {
        bail!("--policy {:?}: expected a checkpoint directory", a.policy);
    }
    let router = Arc::new(policy_data::router(&a.router)?);
    let (train, _) = policy_data::split(&a.data, "train")?;
    let policy = build_policy(&spec, &router, &train)?;
    drop(train);
    let cities = cities(&a.data)?;
    let (mut eps, _) = policy_data::split(&a.data, &a.split)?;
    if !eps.is_empty() {
        let n = eps.len();
        eps.rotate_left(a.offset % n);
    }
    let eps = subset(eps, a.episodes);
    let t = std::time::Instant::now();
    let flown = fly_episodes(policy, router, &cities, &eps, a.parallel, &format!("fly {}", a.split))?;
    let metrics: Vec<_> = flown.iter().map(|(e, r)| r.trajectory(e.goal()).metrics()).collect();
    eprintln!("flown {} episodes in {:.0} s: {}", flown.len(), t.elapsed().as_secs_f64(), Summary::of(&metrics).row());
    let t = std::time::Instant::now();
    let bar = crate::progress::bar(flown.len() as u64, "expert labels");
    let cfg = ExpertConfig::default();
    let corrected: Vec<Option<Corrected>> = flown
        .par_iter()
        .map(|(e, r)| {
            let city = cities.get(&e.env).map(|c| correct(c, e, r, a.label_len, &cfg));
            bar.inc(1);
            city.flatten()
        })
        .collect();
    bar.finish_and_clear();
    let decided: usize = flown.iter().map(|(_, r)| r.actions.len() + 1).sum();
    let episodes: Vec<Corrected> = corrected.into_iter().flatten().collect();
    let stats = Stats::of(&episodes);
    eprintln!(
        "labelled {} of {decided} states in {:.0} s ({} episodes); the policy's action was the expert's in \
         {:.1} %; the expert says Stop in {:.1} %",
        stats.steps,
        t.elapsed().as_secs_f64(),
        episodes.len(),
        100.0 * stats.agreement,
        100.0 * stats.stops
    );
    let set = CorrectedSet { policy: a.policy.clone(), split: a.split.clone(), episodes };
    if let Some(dir) = a.out.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    std::fs::write(&a.out, serde_json::to_vec(&set)?).with_context(|| format!("writing {}", a.out.display()))?;
    println!("{} corrected steps -> {}", stats.steps, a.out.display());
    Ok(())
}

/// How far the flown policy is from the expert on its own states.
struct Stats {
    steps: usize,
    /// Share of steps whose executed action is the expert's first.
    agreement: f64,
    /// Share of steps the expert labels Stop.
    stops: f64,
}

impl Stats {
    fn of(set: &[Corrected]) -> Stats {
        let steps: usize = set.iter().map(|c| c.labels.len()).sum();
        let count = |f: &dyn Fn(&Corrected, usize) -> bool| {
            set.iter().map(|c| (0..c.labels.len()).filter(|&t| f(c, t)).count()).sum::<usize>() as f64
                / steps.max(1) as f64
        };
        Stats {
            steps,
            agreement: count(&|c, t| c.labels[t].first() == Some(&c.episode.actions[t])),
            stops: count(&|c, t| c.labels[t].first() == Some(&Action::Stop)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dreamfly_sim::city::{CitySpec, Style};

    /// An open-air episode: the expert's labels lead to the goal from wherever the flown
    /// policy went, and the executed actions are kept as its context.
    #[test]
    fn labels_every_state_with_the_experts_route_from_it() {
        let city = City::generate(CitySpec::new(1, Style::SmallCity));
        let start = (0..200)
            .map(|i| Pose::new(-40.0 + i as f64 * 0.37, 10.0, 60.0, 0.0))
            .find(|p| !city.occupied(p.position(), 8.0))
            .expect("free air at 60 m");
        let goal = Pose::new(start.x + 30.0, start.y, start.z, 0.0);
        let e = Episode {
            env: "e".into(),
            image_path: "e/0".into(),
            instruction: "fly ahead".into(),
            altitude: None,
            distance: None,
            actions: vec![Action::Forward9, Action::Forward9, Action::Forward9, Action::Stop],
            poses: vec![start, start, start, start, goal],
            frames: vec![],
        };
        // The policy turned left and then climbed: off the expert's line.
        let mut report_poses = Vec::new();
        let mut p = start;
        for a in [Action::TurnLeft, Action::Up] {
            p = a.apply(&p);
            report_poses.push(p);
        }
        let report = FlightReport {
            start,
            poses: report_poses.clone(),
            actions: vec![Action::TurnLeft, Action::Up],
            path_length: 3.0,
            collisions: 0,
            end: dreamfly_sim::metrics::EndReason::StepLimit,
            requests: 3,
            fallbacks: vec![],
            latencies: vec![],
            last_reply: None,
        };
        let c = correct(&city, &e, &report, 4, &ExpertConfig::default()).expect("labelled");
        assert_eq!(c.labels.len(), 3, "start + two reached states");
        assert_eq!(c.episode.actions, vec![Action::TurnLeft, Action::Up, Action::Stop]);
        assert_eq!(c.episode.poses.len(), 4);
        assert_eq!(c.episode.poses[3], goal);
        assert!(c.labels.iter().all(|l| !l.is_empty() && l.len() <= 4));
        // At the start the expert flies straight at the goal.
        assert!(matches!(c.labels[0][0], Action::Forward3 | Action::Forward6 | Action::Forward9));
        // Each label is the start of the expert's route from that state, and the route reaches
        // the goal from wherever the policy had gone.
        for (s, label) in c.episode.poses[..3].iter().zip(&c.labels) {
            let route =
                expert::plan(&city, &Limits::default(), *s, goal.position(), &ExpertConfig::default()).expect("route");
            assert_eq!(label[..], route[..route.len().min(4)]);
            let end = route.iter().fold(*s, |p, a| a.apply(&p));
            assert!(end.distance(&goal) <= 3.0 + 1e-9);
        }
        let stats = Stats::of(std::slice::from_ref(&c));
        assert_eq!(stats.steps, 3);
        assert!(stats.agreement < 0.5, "the policy left the expert's line");
    }
}
