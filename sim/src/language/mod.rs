//! Instructions in the language people write: three styles of saying the same route, two
//! families of phrasing that share no phrasing (one for training, one held out for testing),
//! and typing slips.
//!
//! - [`InstructionStyle::Route`]: leg by leg with distances and angles (the generator's original text in
//!   the training family, [`crate::instructions`]).
//! - [`InstructionStyle::Landmark`]: legs ended by what is seen ("follow the street past the red
//!   billboard until the glass tower is on your left"); numbers on at most 20 % of legs.
//! - [`InstructionStyle::Goal`]: the goal and a coarse bearing only ("the yellow water tower, ahead and to
//!   your left, some way off. Stop beside it.").
//!
//! Every style but the original route text gets 0–3 % typing slips ([`typos`]).

pub mod numbers;
pub mod phrasebook;
pub mod scene;
pub mod typos;

use crate::city::{City, InstanceRef, Landmark, LandmarkKind};
use crate::instructions::{self, Side, capitalise, describe_building, describe_landmark, join_sentences};
use crate::legs::Leg;
use crate::route::{DistanceClass, Route};
use dreamfly_proto::pose::wrap_yaw;
use phrasebook::{HELD_OUT, Numerals, Phrasebook, Plan, TRAIN};
use rand::Rng;
use rand::seq::IndexedRandom;
use scene::{LegView, Marker, Scene};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// How an instruction says the route.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InstructionStyle {
    /// Leg by leg, with distances and angles.
    Route,
    /// Legs ended by what is seen; numbers on at most 20 % of legs.
    Landmark,
    /// The goal's description and a coarse bearing only.
    Goal,
}

impl InstructionStyle {
    /// Every style.
    pub const ALL: [InstructionStyle; 3] =
        [InstructionStyle::Route, InstructionStyle::Landmark, InstructionStyle::Goal];

    /// The style's name in split names and tables.
    pub fn name(self) -> &'static str {
        match self {
            InstructionStyle::Route => "route",
            InstructionStyle::Landmark => "landmark",
            InstructionStyle::Goal => "goal",
        }
    }
}

/// Which phrasebook an instruction is written from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Family {
    /// The phrasings training splits use.
    Train,
    /// Phrasings no training split uses (the `*_language` test splits).
    HeldOut,
}

impl Family {
    /// The family's phrasebook.
    pub fn book(self) -> &'static Phrasebook {
        match self {
            Family::Train => &TRAIN,
            Family::HeldOut => &HELD_OUT,
        }
    }
}

/// The split name for `base` in `style` and `family`: `test_unseen`, `test_unseen_landmark`,
/// `test_unseen_language_goal`.
pub fn split_name(base: &str, style: InstructionStyle, family: Family) -> String {
    let language = if family == Family::HeldOut { "_language" } else { "" };
    let style = if style == InstructionStyle::Route { String::new() } else { format!("_{}", style.name()) };
    format!("{base}{language}{style}")
}

/// Writes the instruction for `route` in `style`, phrased from `family`, from the route's
/// visibility renders ([`instructions::visibility`]). Deterministic given the RNG's state.
pub fn write<R: Rng>(
    city: &City,
    route: &Route,
    vis: &[BTreeMap<u32, f64>],
    style: InstructionStyle,
    family: Family,
    rng: &mut R,
) -> String {
    if (style, family) == (InstructionStyle::Route, Family::Train) {
        return instructions::generate_seen(city, route, vis, rng);
    }
    let scene = Scene::of(city, route, vis);
    let goal = city.landmark_by_instance(route.landmark);
    let mut say = Say { city, book: family.book(), rng };
    let text = match style {
        InstructionStyle::Route | InstructionStyle::Landmark => say.route(&scene, goal, style),
        InstructionStyle::Goal => say.goal(&scene, goal, route.distance),
    };
    let rate = say.rng.random_range(0.0..0.03);
    typos::slip(&text, rate, say.rng)
}

/// Nouns for landmark kinds that only the held-out family uses.
fn held_out_nouns(kind: LandmarkKind) -> &'static [&'static str] {
    match kind {
        LandmarkKind::Tower => &["mast", "spire", "lookout tower"],
        LandmarkKind::Dome => &["cupola", "domed hall"],
        LandmarkKind::WaterTower => &["water tank on legs", "tank tower"],
        LandmarkKind::Billboard => &["hoarding", "ad board"],
        LandmarkKind::Stadium => &["ballpark", "sports bowl"],
        LandmarkKind::Bridge => &["overpass", "walkway over the road"],
        LandmarkKind::Park => &["lawn", "bit of green"],
        LandmarkKind::Pond => &["reservoir", "duck pond"],
        LandmarkKind::Plaza => &["piazza", "forecourt"],
    }
}

/// One instruction being written: the phrasebook and the draws.
struct Say<'a, R: Rng> {
    city: &'a City,
    book: &'static Phrasebook,
    rng: &'a mut R,
}

impl<R: Rng> Say<'_, R> {
    fn pick(&mut self, options: &[&'static str]) -> &'static str {
        options.choose(self.rng).copied().unwrap_or("")
    }

    /// A phrase with its `{}`s filled in order.
    fn fill(&mut self, options: &[&'static str], objects: &[&str]) -> String {
        let mut out = self.pick(options).to_string();
        for o in objects {
            out = out.replacen("{}", o, 1);
        }
        out
    }

    fn number(&self, n: u32) -> String {
        match self.book.numerals {
            Numerals::Digits => n.to_string(),
            Numerals::Words => numbers::in_words(n),
        }
    }

    fn metres(&mut self, m: f64) -> String {
        let n = self.number(((m / 5.0).round() * 5.0).max(5.0) as u32);
        self.fill(self.book.metres, &[&n])
    }

    fn degrees(&mut self, d: f64) -> String {
        let n = self.number(d.round() as u32);
        self.fill(self.book.degrees, &[&n])
    }

    fn side(&mut self, side: Side) -> &'static str {
        let i = match side {
            Side::Left => 0,
            Side::Right => 1,
            Side::Ahead => 2,
        };
        self.pick(self.book.side[i])
    }

    fn landmark(&mut self, l: &Landmark) -> String {
        if self.book.extra_nouns && self.rng.random_bool(0.6) {
            let noun = self.pick(held_out_nouns(l.kind));
            let colour = if self.rng.random_bool(0.8) { format!("{} ", l.color.word()) } else { String::new() };
            format!("the {colour}{noun}")
        } else {
            describe_landmark(l, self.rng)
        }
    }

    /// A landmark or building by its description.
    fn thing(&mut self, id: u32) -> Option<String> {
        match self.city.instance(id) {
            InstanceRef::Landmark(_) => self.city.landmark_by_instance(id).map(|l| self.landmark(l)),
            InstanceRef::Building(_) => describe_building(self.city, id, self.rng),
            _ => None,
        }
    }

    /// A distance or height without a number: small, medium or large.
    fn coarse(&mut self, table: [&'static [&'static str]; 3], amount: f64, small: f64, large: f64) -> &'static str {
        let i = if amount <= small {
            0
        } else if amount >= large {
            2
        } else {
            1
        };
        self.pick(table[i])
    }

    /// One leg in the route style (numbers) or the landmark style (what is seen; a number
    /// only when `metric`).
    fn leg(&mut self, v: &LegView, style: InstructionStyle, metric: bool) -> String {
        let landmark = style == InstructionStyle::Landmark;
        let marker = if landmark { v.marker.and_then(|m| self.marker(m)) } else { None };
        let b = self.book;
        match v.leg {
            Leg::Straight { .. } => {
                let verb =
                    if landmark && self.rng.random_bool(0.6) { self.pick(b.follow) } else { self.pick(b.forward) };
                let mut s = verb.to_string();
                for &(id, side) in v.passed.iter().take(if landmark { 1 } else { 2 }) {
                    if let Some(d) = self.thing(id) {
                        let d = format!("{d} {}", self.side(side));
                        s = format!("{s} {}", self.fill(b.past, &[&d]));
                    }
                }
                match marker {
                    Some(m) => format!("{s} {m}"),
                    None if !landmark || metric => format!("{s} {}", self.metres(v.amount)),
                    None => format!("{s} {}", self.coarse(b.far, v.amount, 15.0, 60.0)),
                }
            }
            Leg::Turn { left, .. } => {
                if v.amount >= 180.0 {
                    return self.pick(b.around).to_string();
                }
                let dir = if left { "left" } else { "right" };
                let verb = self.pick(b.turn);
                match marker {
                    Some(m) => format!("{verb} {dir} {m}"),
                    None if !landmark || metric => format!("{verb} {dir} {}", self.degrees(v.amount)),
                    None if v.amount <= 30.0 => format!("{verb} {dir} {}", self.pick(b.slight)),
                    None if v.amount >= 120.0 => format!("{verb} {dir} {}", self.pick(b.sharp)),
                    None => format!("{verb} {dir}"),
                }
            }
            Leg::Vertical { up, .. } => {
                let verb = if up { self.pick(b.climb) } else { self.pick(b.descend) };
                match marker {
                    Some(m) => format!("{verb} {m}"),
                    None if !landmark || metric => format!("{verb} {}", self.metres(v.amount)),
                    None => format!("{verb} {}", self.coarse(b.high, v.amount, 6.0, 15.0)),
                }
            }
            Leg::Shift { left, .. } => {
                let dir = if left { "left" } else { "right" };
                let verb = self.pick(b.shift);
                match marker {
                    Some(m) => format!("{verb} {dir} {m}"),
                    None if !landmark || metric => format!("{verb} {dir} {}", self.metres(v.amount)),
                    None => format!("{verb} {dir} {}", self.coarse(b.far, v.amount, 6.0, 15.0)),
                }
            }
        }
    }

    /// "until the glass tower is on your left".
    fn marker(&mut self, m: Marker) -> Option<String> {
        let b = self.book;
        let what = match m {
            Marker::Beside { instance, side } => {
                let d = self.thing(instance)?;
                let side = self.side(side);
                self.fill(b.is_on, &[&d, side])
            }
            Marker::LevelWith { instance } => {
                let d = self.thing(instance)?;
                self.fill(b.level_with, &[&d])
            }
            Marker::AboveRoofs => self.pick(b.above_roofs).to_string(),
        };
        Some(self.fill(b.until, &[&what]))
    }

    fn stop(&mut self, goal: &Landmark, object: &str) -> String {
        let b = self.book;
        if goal.kind.is_flat() { self.fill(b.stop_over, &[object]) } else { self.fill(b.stop_beside, &[object]) }
    }

    /// The route and landmark styles: every leg, then the goal.
    fn route(&mut self, scene: &Scene, goal: Option<&Landmark>, style: InstructionStyle) -> String {
        let n = scene.legs.len();
        // At most 20 % of a landmark-style route's legs may carry a number.
        let mut numbers_left = n / 5;
        let mut clauses = Vec::with_capacity(n + 1);
        for v in &scene.legs {
            let metric = style == InstructionStyle::Landmark
                && numbers_left > 0
                && v.marker.is_none()
                && self.rng.random_bool(0.5);
            numbers_left -= metric as usize;
            clauses.push(self.leg(v, style, metric));
        }
        let named = goal.map(|g| (g, self.landmark(g)));
        let plan = *self.book.plans.choose(self.rng).unwrap_or(&Plan::Sentences);
        let stop = named.as_ref().map(|(g, d)| self.stop(g, d));
        let first = match (&named, plan) {
            (Some((_, d)), Plan::GoalFirst) => Some(self.fill(self.book.goal_first, &[d])),
            _ => None,
        };
        self.assemble(plan, first, clauses, stop)
    }

    /// The goal style: what the goal looks like, roughly where it is, and how to stop there.
    fn goal(&mut self, scene: &Scene, goal: Option<&Landmark>, distance: DistanceClass) -> String {
        let Some(g) = goal else { return String::new() };
        let b = self.book;
        let d = self.landmark(g);
        let bearing = wrap_yaw((g.center[1] - scene.start.y).atan2(g.center[0] - scene.start.x) - scene.start.yaw);
        let sector = ((bearing.to_degrees() / 45.0).round() as i64).rem_euclid(8) as usize;
        let toward = self.pick(b.bearing[sector]);
        let far = match distance {
            DistanceClass::Short => 0,
            DistanceClass::Average => 1,
            DistanceClass::Long => 2,
        };
        let far = self.pick(b.goal_far[far]);
        let plan = *b.plans.choose(self.rng).unwrap_or(&Plan::Sentences);
        let stop = self.stop(g, "it");
        let first = match plan {
            Plan::GoalFirst => self.fill(b.goal_first, &[&format!("{d}, {toward}, {far}")]),
            _ => format!("{d}, {toward}, {far}"),
        };
        self.assemble(plan, Some(first), Vec::new(), Some(stop))
    }

    /// Puts an instruction together: an optional first sentence, the clauses, the stop.
    fn assemble(&mut self, plan: Plan, first: Option<String>, clauses: Vec<String>, stop: Option<String>) -> String {
        let b = self.book;
        let mut sentences: Vec<String> = first.into_iter().collect();
        match plan {
            Plan::Sentences | Plan::GoalFirst => {
                let opener = self.pick(b.openers);
                let mut current = String::new();
                for (i, c) in clauses.into_iter().enumerate() {
                    if i == 0 {
                        current = format!("{opener}{c}");
                    } else if self.rng.random_bool(0.5) {
                        current = format!("{current}, {} {c}", self.pick(b.then));
                    } else {
                        sentences.push(std::mem::take(&mut current));
                        current = if self.rng.random_bool(0.5) { format!("{} {c}", self.pick(b.then)) } else { c };
                    }
                }
                sentences.push(current);
                if let Some(s) = stop {
                    sentences.push(if self.rng.random_bool(0.5) { format!("{} {s}", self.pick(b.finally)) } else { s });
                }
                join_sentences(&sentences)
            }
            Plan::Numbered => {
                let mut steps = sentences;
                steps.extend(clauses);
                steps.extend(stop);
                steps
                    .iter()
                    .enumerate()
                    .map(|(i, s)| format!("{}) {}", i + 1, capitalise(s)))
                    .collect::<Vec<_>>()
                    .join(" ")
            }
            Plan::Terse => {
                let mut parts = sentences;
                parts.extend(clauses);
                parts.extend(stop);
                let terse: Vec<String> = parts.iter().map(|p| without_articles(p)).collect();
                capitalise(&terse.join("; "))
            }
            Plan::Steps => {
                let opener = self.pick(b.openers);
                for (i, c) in clauses.into_iter().enumerate() {
                    sentences.push(if i == 0 { format!("{opener}{c}") } else { format!("{}, {c}", self.pick(b.then)) });
                }
                if let Some(s) = stop {
                    sentences.push(format!("{} {s}", self.pick(b.finally)));
                }
                join_sentences(&sentences)
            }
        }
    }
}

/// The words of an instruction as the vocabulary statistics count them: lower-cased runs of
/// letters, digits, `-` and `'`, trimmed of a leading or trailing `-` or `'`.
pub fn words(text: &str) -> impl Iterator<Item = String> + '_ {
    text.split(|c: char| !(c.is_alphanumeric() || c == '-' || c == '\''))
        .map(|w| w.trim_matches(|c| c == '-' || c == '\''))
        .filter(|w| !w.is_empty())
        .map(str::to_lowercase)
}

/// "fly past the red billboard" → "fly past red billboard": the terse register.
fn without_articles(s: &str) -> String {
    s.split(' ').filter(|w| !matches!(*w, "the" | "a" | "an")).collect::<Vec<_>>().join(" ")
}

#[cfg(test)]
mod tests;
