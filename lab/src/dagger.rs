//! DAgger (Ross et al. 2011): corrected training data from the policy's own states.
//!
//! A policy trained on expert trajectories only has never seen the states its own mistakes
//! lead to, so a small early error compounds. `dreamfly lab dagger` flies a policy on a
//! training split closed-loop through the same edge loop as `lab eval`, and [`correct`] labels
//! every state it reached with what the expert would do from there: hybrid A* from that pose
//! to the episode's goal. `lab train policy --dagger FILE` then learns from these steps beside
//! the expert data. Each step's memory is built from the frames the policy saw and its context
//! holds the actions it executed, exactly what it will be given when it flies.

use crate::corrected::Corrected;
use dreamfly_edge::flight::FlightReport;
use dreamfly_proto::{Action, Pose};
use dreamfly_sim::city::City;
use dreamfly_sim::dataset::Episode;
use dreamfly_sim::dynamics::{self, Limits};
use dreamfly_sim::expert::{self, ExpertConfig};

/// The states `report` decided in, labelled by the expert; the episode ends before the first
/// state the expert finds no route from (within its search budget),
/// so every kept step has a label and every memory its true prefix. `None` if not even the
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

/// How far the flown policy is from the expert on its own states.
pub struct Stats {
    /// Labelled steps in the set.
    pub steps: usize,
    /// Share of steps whose executed action is the expert's first.
    pub agreement: f64,
    /// Share of steps the expert labels Stop.
    pub stops: f64,
}

impl Stats {
    /// The statistics of `set`.
    pub fn of(set: &[Corrected]) -> Stats {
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
            vetoes: vec![],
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
