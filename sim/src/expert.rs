//! The expert: hybrid A* over OpenFly's action lattice, then forward runs merged into 6 m
//! and 9 m actions as OpenFly's labels are.
//!
//! States are continuous poses; the closed set buckets them into 1.5 m × 30° cells (hybrid
//! A*). Successors use the same swept [`dynamics::step`] the agent is judged by, so the
//! expert's route replays without a collision by construction. The cost counts decisions
//! after merging (a new move or turn is 1, a 3 m step continuing a forward run 0.4, a
//! sideways move 1.5 so the expert faces where it flies); the heuristic is the straight-line
//! distance at the continued-forward rate, inflated by `weight` for speed.

use crate::city::City;
use crate::dynamics::{self, Limits};
use dreamfly_proto::{Action, Pose, action::TURN_RAD};
use std::cmp::Ordering;
use std::collections::{BinaryHeap, HashMap};

#[derive(Debug, Clone, Copy)]
pub struct ExpertConfig {
    pub max_expansions: usize,
    /// Heuristic inflation (1 = optimal A*).
    pub weight: f64,
    /// The search ends within this distance of the target, in metres.
    pub tolerance: f64,
    /// The sphere the UAV is checked as while planning ([`dynamics::EXPERT_CLEARANCE`]; a
    /// start closer than this to an obstacle has no route).
    pub clearance: f64,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        ExpertConfig { max_expansions: 80_000, weight: 2.5, tolerance: 3.0, clearance: dynamics::EXPERT_CLEARANCE }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ExpertError {
    #[error("no route found within {0} expansions")]
    NoRoute(usize),
    #[error("start pose is inside an obstacle")]
    BlockedStart,
}

const MOVES: [(Action, f64); 7] = [
    (Action::Forward3, 1.0),
    (Action::TurnLeft, 1.0),
    (Action::TurnRight, 1.0),
    (Action::Up, 1.0),
    (Action::Down, 1.0),
    (Action::Left, 1.5),
    (Action::Right, 1.5),
];

/// A 3 m move that continues a forward run merges into the previous decision (up to 9 m),
/// so it costs a fraction of a new decision; this is what makes the expert fly straight.
const CONTINUED_FORWARD_COST: f64 = 0.4;

struct Node {
    pose: Pose,
    g: f64,
    parent: usize,
    action: Action,
}

#[derive(PartialEq)]
struct Open {
    f: f64,
    node: usize,
}

impl Eq for Open {}
impl PartialOrd for Open {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Open {
    fn cmp(&self, other: &Self) -> Ordering {
        // Min-heap on f, ties broken by insertion order so the search is deterministic.
        other.f.total_cmp(&self.f).then_with(|| other.node.cmp(&self.node))
    }
}

fn bucket(p: &Pose, start_yaw: f64) -> (i64, i64, i64, i64) {
    let yaw_idx = (((p.yaw - start_yaw) / TURN_RAD).round() as i64).rem_euclid(12);
    ((p.x / 1.5).round() as i64, (p.y / 1.5).round() as i64, (p.z / 1.5).round() as i64, yaw_idx)
}

/// Atomic actions (3 m moves and 30° turns) from `start` to within `tolerance` of `target`,
/// without the final Stop.
pub fn search(
    city: &City,
    limits: &Limits,
    start: Pose,
    target: [f64; 3],
    cfg: &ExpertConfig,
) -> Result<Vec<Action>, ExpertError> {
    if city.occupied(start.position(), cfg.clearance) {
        return Err(ExpertError::BlockedStart);
    }
    let h = |p: &Pose| dreamfly_proto::pose::distance(p.position(), target) / 3.0 * CONTINUED_FORWARD_COST;
    let mut nodes = vec![Node { pose: start, g: 0.0, parent: usize::MAX, action: Action::Stop }];
    let mut best_g: HashMap<(i64, i64, i64, i64), f64> = HashMap::new();
    best_g.insert(bucket(&start, start.yaw), 0.0);
    let mut open = BinaryHeap::new();
    open.push(Open { f: cfg.weight * h(&start), node: 0 });
    let mut expansions = 0;
    while let Some(Open { node, .. }) = open.pop() {
        let (pose, g) = (nodes[node].pose, nodes[node].g);
        if best_g.get(&bucket(&pose, start.yaw)).is_some_and(|&b| b < g) {
            continue; // a cheaper path reached this cell after this entry was queued
        }
        if dreamfly_proto::pose::distance(pose.position(), target) <= cfg.tolerance {
            let mut actions = Vec::new();
            let mut i = node;
            while nodes[i].parent != usize::MAX {
                actions.push(nodes[i].action);
                i = nodes[i].parent;
            }
            actions.reverse();
            return Ok(actions);
        }
        expansions += 1;
        if expansions > cfg.max_expansions {
            break;
        }
        for (action, cost) in MOVES {
            let out = dynamics::step_with_clearance(city, limits, &pose, action, cfg.clearance);
            if out.blocked.is_some() {
                continue;
            }
            let continues = action == Action::Forward3 && nodes[node].action == Action::Forward3;
            let ng = g + if continues { CONTINUED_FORWARD_COST } else { cost };
            let key = bucket(&out.pose, start.yaw);
            if best_g.get(&key).is_some_and(|&b| b <= ng) {
                continue;
            }
            best_g.insert(key, ng);
            nodes.push(Node { pose: out.pose, g: ng, parent: node, action });
            open.push(Open { f: ng + cfg.weight * h(&out.pose), node: nodes.len() - 1 });
        }
    }
    Err(ExpertError::NoRoute(cfg.max_expansions))
}

/// Merges runs of 3 m forward moves into 9 m, then 6 m, then 3 m actions, as OpenFly's
/// labels do, and appends the final Stop.
pub fn merge_forward(atomic: &[Action]) -> Vec<Action> {
    let mut out = Vec::with_capacity(atomic.len() / 2 + 1);
    let mut run = 0usize;
    let flush = |run: &mut usize, out: &mut Vec<Action>| {
        while *run > 0 {
            let take = (*run).min(3);
            out.extend(Action::forward_of_steps(take));
            *run -= take;
        }
    };
    for &a in atomic {
        if a == Action::Forward3 {
            run += 1;
        } else {
            flush(&mut run, &mut out);
            out.push(a);
        }
    }
    flush(&mut run, &mut out);
    out.push(Action::Stop);
    out
}

/// Expert route as OpenFly-style decisions ending in Stop.
pub fn plan(
    city: &City,
    limits: &Limits,
    start: Pose,
    target: [f64; 3],
    cfg: &ExpertConfig,
) -> Result<Vec<Action>, ExpertError> {
    search(city, limits, start, target, cfg).map(|a| merge_forward(&a))
}

#[cfg(test)]
mod tests {
    use super::*;
    use Action::*;

    #[test]
    fn merges_runs_like_openfly() {
        let atomic = [Forward3, Forward3, Forward3, Forward3, TurnLeft, Forward3, Forward3, Up, Forward3];
        assert_eq!(merge_forward(&atomic), vec![Forward9, Forward3, TurnLeft, Forward6, Up, Forward3, Stop]);
        assert_eq!(merge_forward(&[Forward3; 5]), vec![Forward9, Forward6, Stop]);
        assert_eq!(merge_forward(&[]), vec![Stop]);
    }

    #[test]
    fn merged_route_ends_where_atomic_does() {
        let atomic = [Forward3, Forward3, TurnRight, Forward3, Forward3, Forward3, Forward3];
        let mut a = Pose::new(1.0, 2.0, 30.0, 0.3);
        for x in atomic {
            a = x.apply(&a);
        }
        let mut b = Pose::new(1.0, 2.0, 30.0, 0.3);
        for x in merge_forward(&atomic) {
            b = x.apply(&b);
        }
        assert!(a.distance(&b) < 1e-9);
    }
}
