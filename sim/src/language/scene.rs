//! What the UAV sees along a route, leg by leg: what it passes and what ends each leg.
//!
//! The landmark style says a leg by what the camera shows when it ends ("until the glass tower
//! is on your left", "turn right until the red billboard is ahead"), so each leg gets a
//! [`Marker`]: the landmark (or, failing one, the building) that is visible at the leg's end
//! and stands where the leg's own change leaves it. Everything here comes from the same
//! visibility renders the route style uses.

use crate::city::{City, InstanceRef};
use crate::instructions::{self, Side, side_of};
use crate::legs::{Leg, legs};
use crate::route::Route;
use dreamfly_proto::Pose;
use dreamfly_proto::action::STEP_M;
use std::collections::BTreeMap;

/// A share of the frame below which a thing is not "seen".
const SEEN: f64 = 0.01;
/// A building must fill this much of the frame to end a leg: small ones are not named.
const BUILDING_SEEN: f64 = 0.04;

/// One leg of the route with what is seen along it.
#[derive(Debug, Clone, PartialEq)]
pub struct LegView {
    /// The leg, as the action model counts it.
    pub leg: Leg,
    /// Its length: metres for moves, degrees for turns.
    pub amount: f64,
    /// Where the leg starts and ends.
    pub start: Pose,
    /// Where the leg ends.
    pub end: Pose,
    /// Landmarks passed on a straight run (each named once on the route, the goal never).
    pub passed: Vec<(u32, Side)>,
    /// What the leg ends at, when something visible marks it.
    pub marker: Option<Marker>,
}

/// What marks the end of a leg.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Marker {
    /// This instance is on this side when the leg ends (and was not before).
    Beside {
        /// The landmark's or building's instance id.
        instance: u32,
        /// Where it is at the leg's end.
        side: Side,
    },
    /// The UAV is as high as this instance's top when the climb or drop ends.
    LevelWith {
        /// The landmark's or building's instance id.
        instance: u32,
    },
    /// The climb ends above everything in view.
    AboveRoofs,
}

/// The route's legs as seen, and where it starts and ends.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// Every leg in order (Stop says nothing).
    pub legs: Vec<LegView>,
    /// Where the route starts.
    pub start: Pose,
    /// Where it ends (beside the goal landmark).
    pub end: Pose,
}

/// The instance's centre and top height, for landmarks and buildings.
fn place(city: &City, id: u32) -> Option<([f64; 2], f64)> {
    match city.instance(id) {
        InstanceRef::Landmark(_) => city.landmark_by_instance(id).map(|l| (l.center, l.height)),
        InstanceRef::Building(_) => city.building_by_instance(id).map(|b| {
            let f = b.footprint;
            ([(f[0] + f[2]) / 2.0, (f[1] + f[3]) / 2.0], b.height)
        }),
        _ => None,
    }
}

/// What is in view from a pose, landmarks first, each by share of the frame (largest first).
fn in_view(city: &City, seen: &BTreeMap<u32, f64>, goal: u32) -> Vec<u32> {
    let mut things: Vec<(bool, f64, u32)> = seen
        .iter()
        .filter(|(id, _)| **id != goal)
        .filter_map(|(&id, &share)| match city.instance(id) {
            InstanceRef::Landmark(_) if share >= SEEN => Some((true, share, id)),
            InstanceRef::Building(_) if share >= BUILDING_SEEN => Some((false, share, id)),
            _ => None,
        })
        .collect();
    things.sort_by(|a, b| b.0.cmp(&a.0).then(b.1.total_cmp(&a.1)));
    things.into_iter().map(|t| t.2).collect()
}

impl Scene {
    /// The scene of `route`, from its per-pose visibility (`vis[i]` seen from `route.poses[i]`).
    pub fn of(city: &City, route: &Route, vis: &[BTreeMap<u32, f64>]) -> Scene {
        let mut mentioned = vec![route.landmark];
        let views = legs(&route.actions)
            .into_iter()
            .map(|(range, leg)| {
                let (start, end) = (route.poses[range.start], route.poses[range.end]);
                let ended_by = &vis[range.end];
                let at_start = &vis[range.start];
                let candidates = in_view(city, ended_by, route.landmark);
                let beside_now = |id: u32| place(city, id).map(|(c, _)| side_of(&end, c));
                let beside_before = |id: u32| place(city, id).map(|(c, _)| side_of(&start, c));
                let (amount, marker) = match leg {
                    Leg::Straight { steps } => {
                        // Something that is beside the UAV at the end, not where it was at the start.
                        let m = candidates.iter().find_map(|&id| {
                            let side = beside_now(id)?;
                            (at_start.get(&id).is_none_or(|_| beside_before(id) != Some(side)))
                                .then_some(Marker::Beside { instance: id, side })
                        });
                        (f64::from(steps) * STEP_M, m)
                    }
                    Leg::Turn { turns, .. } | Leg::Shift { steps: turns, .. } => {
                        // What the turn or shift brings straight ahead.
                        let m = candidates.iter().find_map(|&id| {
                            (beside_now(id) == Some(Side::Ahead) && beside_before(id) != Some(Side::Ahead))
                                .then_some(Marker::Beside { instance: id, side: Side::Ahead })
                        });
                        let amount = if matches!(leg, Leg::Turn { .. }) {
                            30.0 * f64::from(turns)
                        } else {
                            f64::from(turns) * STEP_M
                        };
                        (amount, m)
                    }
                    Leg::Vertical { up, steps } => {
                        let heights: Vec<(u32, f64)> =
                            candidates.iter().filter_map(|&id| place(city, id).map(|(_, h)| (id, h))).collect();
                        let level = heights.iter().find(|(_, h)| (h - end.z).abs() <= 2.0).map(|(id, _)| *id);
                        let m = match level {
                            Some(instance) => Some(Marker::LevelWith { instance }),
                            None if up && !heights.is_empty() && heights.iter().all(|(_, h)| *h + 2.0 < end.z) => {
                                Some(Marker::AboveRoofs)
                            }
                            None => None,
                        };
                        (f64::from(steps) * STEP_M, m)
                    }
                };
                let passed = match leg {
                    Leg::Straight { .. } => instructions::passed(city, route, vis, range.clone(), &mut mentioned),
                    _ => Vec::new(),
                };
                if let Some(Marker::Beside { instance, .. } | Marker::LevelWith { instance }) = marker {
                    mentioned.push(instance);
                }
                LegView { leg, amount, start, end, passed, marker }
            })
            .collect();
        Scene { legs: views, start: route.poses[0], end: route.poses[route.poses.len() - 1] }
    }
}
