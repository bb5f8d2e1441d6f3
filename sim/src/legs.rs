//! A route as legs: runs of same-kind, same-direction actions, each what one instruction
//! clause says, and how far a flight followed an expert's legs.

use dreamfly_proto::Action;
use dreamfly_proto::action::STEP_M;
use serde::Serialize;
use std::ops::Range;

/// One run of same-kind, same-direction actions of a route: what one instruction clause says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Leg {
    /// Forward, in 3 m steps.
    Straight { steps: u32 },
    /// In 30° turns.
    Turn { left: bool, turns: u32 },
    /// In 3 m steps.
    Vertical { up: bool, steps: u32 },
    /// Sideways, in 3 m steps.
    Shift { left: bool, steps: u32 },
}

/// The legs of an action sequence, each with the indices of its actions (Stop says nothing).
pub fn legs(actions: &[Action]) -> Vec<(Range<usize>, Leg)> {
    let mut out: Vec<(Range<usize>, Leg)> = Vec::new();
    for (i, &a) in actions.iter().enumerate() {
        let leg = match a {
            Action::Forward3 | Action::Forward6 | Action::Forward9 => {
                Leg::Straight { steps: (a.forward_m() / STEP_M).round() as u32 }
            }
            Action::TurnLeft | Action::TurnRight => Leg::Turn { left: a == Action::TurnLeft, turns: 1 },
            Action::Up | Action::Down => Leg::Vertical { up: a == Action::Up, steps: 1 },
            Action::Left | Action::Right => Leg::Shift { left: a == Action::Left, steps: 1 },
            Action::Stop => continue,
        };
        let merged = match (out.last_mut(), leg) {
            (Some((r, Leg::Straight { steps })), Leg::Straight { steps: s }) => {
                *steps += s;
                r.end = i + 1;
                true
            }
            (Some((r, Leg::Turn { left, turns })), Leg::Turn { left: l, .. }) if *left == l => {
                *turns += 1;
                r.end = i + 1;
                true
            }
            (Some((r, Leg::Vertical { up, steps })), Leg::Vertical { up: u, .. }) if *up == u => {
                *steps += 1;
                r.end = i + 1;
                true
            }
            (Some((r, Leg::Shift { left, steps })), Leg::Shift { left: l, .. }) if *left == l => {
                *steps += 1;
                r.end = i + 1;
                true
            }
            _ => false,
        };
        if !merged {
            out.push((i..i + 1, leg));
        }
    }
    out
}

impl Leg {
    /// The leg's size in its units (3 m steps or 30° turns).
    pub fn units(self) -> u32 {
        match self {
            Leg::Straight { steps } | Leg::Vertical { steps, .. } | Leg::Shift { steps, .. } => steps,
            Leg::Turn { turns, .. } => turns,
        }
    }

    fn same_kind(self, other: Leg) -> bool {
        match (self, other) {
            (Leg::Straight { .. }, Leg::Straight { .. }) => true,
            (Leg::Turn { left: a, .. }, Leg::Turn { left: b, .. }) => a == b,
            (Leg::Vertical { up: a, .. }, Leg::Vertical { up: b, .. }) => a == b,
            (Leg::Shift { left: a, .. }, Leg::Shift { left: b, .. }) => a == b,
            _ => false,
        }
    }
}

/// How the first leg a flight did not copy from the expert differed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Difference {
    /// Every expert leg was flown as the expert flew it.
    None,
    /// Right kind and direction, cut short.
    Shorter,
    /// Right kind and direction, too long.
    Longer,
    /// Another kind of move, or the other direction.
    OtherMove,
    /// The flight ended before the leg began.
    Ended,
}

/// How far a flight followed the expert's legs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct LegAgreement {
    /// Expert legs flown exactly, in order, before the first difference.
    pub matched: usize,
    /// The expert's legs.
    pub expert: usize,
    pub first_difference: Difference,
}

/// Compares the actions a flight executed with the expert's for the same episode.
pub fn agreement(flown: &[Action], expert: &[Action]) -> LegAgreement {
    let (flown, expert) = (legs(flown), legs(expert));
    let matched = flown.iter().zip(&expert).take_while(|(f, e)| f.1 == e.1).count();
    let first_difference = match (flown.get(matched), expert.get(matched)) {
        (_, None) => Difference::None,
        (None, Some(_)) => Difference::Ended,
        (Some((_, f)), Some((_, e))) if f.same_kind(*e) => {
            if f.units() < e.units() {
                Difference::Shorter
            } else {
                Difference::Longer
            }
        }
        (Some(_), Some(_)) => Difference::OtherMove,
    };
    LegAgreement { matched, expert: expert.len(), first_difference }
}

#[cfg(test)]
mod tests {
    use super::*;
    use Action::*;

    #[test]
    fn legs_merge_runs_of_one_kind_and_direction() {
        let l: Vec<Leg> = legs(&[Forward9, Forward3, TurnLeft, TurnLeft, TurnRight, Up, Left, Left, Stop])
            .into_iter()
            .map(|(_, l)| l)
            .collect();
        assert_eq!(
            l,
            vec![
                Leg::Straight { steps: 4 },
                Leg::Turn { left: true, turns: 2 },
                Leg::Turn { left: false, turns: 1 },
                Leg::Vertical { up: true, steps: 1 },
                Leg::Shift { left: true, steps: 2 },
            ]
        );
        assert_eq!(legs(&[Forward3, Forward6, TurnLeft])[1].0, 2..3);
    }

    #[test]
    fn agreement_names_the_first_difference() {
        let expert = [Forward9, Forward9, TurnLeft, TurnLeft, Up, Stop];
        let at = |flown: &[Action]| {
            let a = agreement(flown, &expert);
            (a.matched, a.expert, a.first_difference)
        };
        assert_eq!(at(&expert), (3, 3, Difference::None));
        assert_eq!(at(&[Forward6, Forward6, Forward6, TurnLeft, TurnLeft, Up, Down]), (3, 3, Difference::None));
        assert_eq!(at(&[Forward9, Forward6, TurnLeft]), (0, 3, Difference::Shorter));
        assert_eq!(at(&[Forward9, Forward9, TurnLeft, TurnLeft, TurnLeft]), (1, 3, Difference::Longer));
        assert_eq!(at(&[Forward9, Forward9, TurnRight]), (1, 3, Difference::OtherMove));
        assert_eq!(at(&[Forward9, Forward9, Stop]), (1, 3, Difference::Ended));
        assert_eq!(at(&[Stop]), (0, 3, Difference::Ended));
    }
}
