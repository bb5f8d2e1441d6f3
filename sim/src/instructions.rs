//! Natural-language instructions from an expert route and what the UAV sees along it.
//!
//! The route is cut into manoeuvres (straight runs, turns, climbs, sideways shifts); each is
//! said with one of many phrasings, landmarks that are actually visible in the rendered frames
//! along a run are mentioned with their side, and the goal landmark is described by its
//! attributes {size, colour, type, feature} in a varying subset and order. Sentence plans vary
//! too (goal first or last, joined or separate), so no fixed pattern is a shortcut.

use crate::city::{City, InstanceRef, Landmark, LandmarkKind};
use crate::legs::{Leg, legs};
use crate::render::{Camera, Frame, render_into};
use crate::route::Route;
use dreamfly_proto::action::STEP_M;
use dreamfly_proto::{Pose, pose::wrap_yaw};
use rand::Rng;
use rand::seq::IndexedRandom;
use std::collections::BTreeMap;

/// Resolution of the visibility renders.
const VIS_RES: u32 = 40;
/// A landmark is "seen" from a pose when it covers this share of the frame.
const SEEN_SHARE: f64 = 0.01;

#[derive(Debug, Clone, PartialEq)]
enum Manoeuvre {
    Straight { metres: f64, seen: Vec<(u32, Side)> },
    Turn { left: bool, degrees: u32, at_building: Option<u32> },
    Vertical { up: bool, metres: f64 },
    Shift { left: bool, metres: f64 },
}

/// Where something is from the UAV: within 20° of its heading is ahead.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// More than 20° to the left.
    Left,
    /// More than 20° to the right.
    Right,
    /// Within 20° of the heading.
    Ahead,
}

/// Per-decision visible instances and their share of the frame (`[i]` from `route.poses[i]`).
pub fn visibility(city: &City, route: &Route) -> Vec<BTreeMap<u32, f64>> {
    let mut frame = Frame::default();
    route
        .poses
        .iter()
        .map(|p| {
            render_into(city, &Camera::new(*p, route.pitch_deg, VIS_RES, VIS_RES), &mut frame);
            let mut counts = BTreeMap::new();
            for &id in &frame.instance {
                *counts.entry(id).or_insert(0.0) += 1.0 / frame.instance.len() as f64;
            }
            counts
        })
        .collect()
}

/// Which side of `pose` the point `target` (x, y) is on.
pub fn side_of(pose: &Pose, target: [f64; 2]) -> Side {
    let bearing = wrap_yaw((target[1] - pose.y).atan2(target[0] - pose.x) - pose.yaw);
    if bearing.abs() < 20f64.to_radians() {
        Side::Ahead
    } else if bearing > 0.0 {
        Side::Left
    } else {
        Side::Right
    }
}

/// The landmarks seen from the poses in `range` (each ≥ 1 % of the frame) that are not yet
/// `mentioned`, with their side from where they were seen; each is added to `mentioned`.
pub fn passed(
    city: &City,
    route: &Route,
    vis: &[BTreeMap<u32, f64>],
    range: std::ops::Range<usize>,
    mentioned: &mut Vec<u32>,
) -> Vec<(u32, Side)> {
    let mut seen = Vec::new();
    for i in range {
        for (&id, &share) in &vis[i] {
            if share >= SEEN_SHARE
                && !mentioned.contains(&id)
                && let Some(l) = city.landmark_by_instance(id)
            {
                seen.push((id, side_of(&route.poses[i], l.center)));
                mentioned.push(id);
            }
        }
    }
    seen
}

/// The route's legs with what the UAV sees along them: landmarks passed on a straight run
/// (each mentioned once, the goal never), the building a turn starts at.
fn manoeuvres(city: &City, route: &Route, vis: &[BTreeMap<u32, f64>]) -> Vec<Manoeuvre> {
    let mut mentioned: Vec<u32> = vec![route.landmark];
    legs(&route.actions)
        .into_iter()
        .map(|(range, leg)| match leg {
            Leg::Straight { steps } => {
                let seen = passed(city, route, vis, range, &mut mentioned);
                Manoeuvre::Straight { metres: f64::from(steps) * STEP_M, seen }
            }
            Leg::Turn { left, turns } => {
                let at_building = vis[range.start]
                    .iter()
                    .filter(|(id, share)| **share > 0.2 && matches!(city.instance(**id), InstanceRef::Building(_)))
                    .max_by(|a, b| a.1.total_cmp(b.1))
                    .map(|(id, _)| *id);
                Manoeuvre::Turn { left, degrees: 30 * turns, at_building }
            }
            Leg::Vertical { up, steps } => Manoeuvre::Vertical { up, metres: f64::from(steps) * STEP_M },
            Leg::Shift { left, steps } => Manoeuvre::Shift { left, metres: f64::from(steps) * STEP_M },
        })
        .collect()
}

/// The phrasings of each clause, shared with [`crate::instruction_reading`], which reads them
/// back: one list, so the reader follows the generator when a phrasing changes.
pub mod phrases {
    pub const STRAIGHT: [&str; 7] = [
        "fly forward",
        "go straight",
        "head forward",
        "continue ahead",
        "move forward",
        "keep flying straight",
        "proceed forward",
    ];
    pub const CLIMB: [&str; 5] = ["climb", "ascend", "rise", "go up", "gain altitude by"];
    pub const DESCEND: [&str; 5] = ["descend", "go down", "drop", "lower yourself", "lose altitude by"];
    pub const SHIFT: [&str; 4] = ["shift", "slide", "sidestep", "move sideways to the"];
    /// A 30° turn, before its direction.
    pub const SLIGHT_TURN: [&str; 4] = ["bear slightly", "veer a little to the", "turn slightly", "angle gently"];
    /// A 60° turn, before its direction ("turn left" also says 90°).
    pub const TURN_60: [&str; 3] = ["turn", "bear", "swing"];
    pub const AROUND: [&str; 3] = ["turn around", "make a U-turn", "turn back the way you came"];
    /// Under 15 m, said without a number.
    pub const SHORT: [&str; 3] = ["a short distance", "a few metres", "a little way"];
    /// Over 90 m, said without a number.
    pub const LONG: [&str; 3] = ["a long way", "quite a distance", "for a good while"];
    /// Before a clause: joining it to the last, opening the instruction, or the goal sentence.
    pub const CONNECTORS: [&str; 7] =
        ["then", "after that", "next", "afterwards", "once done", "from there", "and then"];
    pub const OPENERS: [&str; 7] =
        ["", "", "From your current position, ", "Starting here, ", "First, ", "To begin, ", "Okay, "];
    pub const FINALLY: [&str; 4] = ["Finally,", "At last,", "In the end,", "Lastly,"];
}

fn pick<'a, R: Rng>(rng: &mut R, options: &[&'a str]) -> &'a str {
    options.choose(rng).copied().unwrap_or("")
}

/// The nouns an instruction may use for a landmark type (the router's trainer reads them too).
pub fn type_words(kind: LandmarkKind) -> &'static [&'static str] {
    match kind {
        LandmarkKind::Tower => &["tower", "TV tower", "tall tower", "radio tower"],
        LandmarkKind::Dome => &["dome", "domed building", "rotunda"],
        LandmarkKind::WaterTower => &["water tower", "elevated water tank", "water tank on a stem"],
        LandmarkKind::Billboard => &["billboard", "advertising board", "big sign"],
        LandmarkKind::Stadium => &["stadium", "arena", "sports ground"],
        LandmarkKind::Bridge => &["bridge", "footbridge", "little bridge"],
        LandmarkKind::Park => &["park", "green space", "patch of greenery"],
        LandmarkKind::Pond => &["pond", "small lake", "round pool of water"],
        LandmarkKind::Plaza => &["plaza", "square", "paved square"],
    }
}

fn type_word<R: Rng>(kind: LandmarkKind, rng: &mut R) -> &'static str {
    type_words(kind).choose(rng).copied().unwrap_or(kind.name())
}

/// "the large red dome with a small lantern on top", with a random subset of attributes.
pub fn describe_landmark<R: Rng>(l: &Landmark, rng: &mut R) -> String {
    let mut words = vec!["the".to_string()];
    if rng.random_bool(0.5) {
        words.push(l.size.word().to_string());
    }
    if rng.random_bool(0.85) {
        words.push(l.color.word().to_string());
    }
    if rng.random_bool(0.25) {
        words.push(l.shape.clone());
    }
    words.push(type_word(l.kind, rng).to_string());
    if rng.random_bool(0.45) {
        words.push(l.feature.clone());
    }
    words.join(" ")
}

/// "the tall grey block": a building by its height and colour.
pub fn describe_building(city: &City, id: u32, rng: &mut impl Rng) -> Option<String> {
    let b = city.building_by_instance(id)?;
    let tall = if b.height > 60.0 {
        pick(rng, &["tall ", "towering ", "high-rise "])
    } else if b.height < 15.0 {
        pick(rng, &["low ", "small ", ""])
    } else {
        ""
    };
    let noun = pick(rng, &["building", "block", "tower block", "structure"]);
    Some(format!("the {tall}{} {noun}", b.color.word()))
}

fn distance_phrase<R: Rng>(metres: f64, rng: &mut R) -> String {
    let rounded = ((metres / 5.0).round() * 5.0).max(5.0) as u32;
    match rng.random_range(0..4) {
        0 if metres < 15.0 => pick(rng, &phrases::SHORT).to_string(),
        0 if metres > 90.0 => pick(rng, &phrases::LONG).to_string(),
        1 => format!("about {rounded} metres"),
        2 => format!("roughly {rounded} m"),
        _ => format!("around {rounded} meters"),
    }
}

fn side_word<R: Rng>(side: Side, rng: &mut R) -> &'static str {
    match side {
        Side::Left => pick(rng, &["on your left", "to your left", "on the left-hand side"]),
        Side::Right => pick(rng, &["on your right", "to your right", "on the right-hand side"]),
        Side::Ahead => pick(rng, &["straight ahead", "in front of you", "ahead of you"]),
    }
}

fn say<R: Rng>(city: &City, m: &Manoeuvre, rng: &mut R) -> String {
    match m {
        Manoeuvre::Straight { metres, seen } => {
            let verb = pick(rng, &phrases::STRAIGHT);
            let mut s = format!("{verb} {}", distance_phrase(*metres, rng));
            for (id, side) in seen.iter().take(2) {
                if let Some(l) = city.landmark_by_instance(*id) {
                    let d = describe_landmark(l, rng);
                    let clause = match rng.random_range(0..3) {
                        0 => format!(", passing {d} {}", side_word(*side, rng)),
                        1 => format!(" with {d} {}", side_word(*side, rng)),
                        _ => format!("; you will see {d} {}", side_word(*side, rng)),
                    };
                    s.push_str(&clause);
                }
            }
            s
        }
        Manoeuvre::Turn { left, degrees, at_building } => {
            let dir = if *left { "left" } else { "right" };
            let core = match degrees {
                30 => format!("{} {dir}", pick(rng, &phrases::SLIGHT_TURN)),
                60 => format!("{} {dir}", pick(rng, &phrases::TURN_60)),
                90 => match rng.random_range(0..3) {
                    0 => format!("turn {dir} 90 degrees"),
                    1 => format!("make a {dir} turn"),
                    _ => format!("turn {dir}"),
                },
                d if *d >= 180 => pick(rng, &phrases::AROUND).to_string(),
                d => format!("turn sharply {dir}, about {d} degrees"),
            };
            match at_building.and_then(|b| describe_building(city, b, rng)) {
                Some(b) if rng.random_bool(0.6) => {
                    format!("{} {b}, {core}", pick(rng, &["when you reach", "at", "near"]))
                }
                _ => core,
            }
        }
        Manoeuvre::Vertical { up, metres } => {
            let verb = if *up { pick(rng, &phrases::CLIMB) } else { pick(rng, &phrases::DESCEND) };
            format!("{verb} {}", distance_phrase(*metres, rng))
        }
        Manoeuvre::Shift { left, metres } => {
            let dir = if *left { "left" } else { "right" };
            let verb = pick(rng, &phrases::SHIFT);
            format!("{verb} {dir} {}", distance_phrase(*metres, rng))
        }
    }
}

fn goal_sentence<R: Rng>(l: &Landmark, final_pose: &Pose, rng: &mut R) -> String {
    let d = describe_landmark(l, rng);
    if l.kind.is_flat() {
        let v = pick(
            rng,
            &[
                "stop right above",
                "hover over",
                "come to a halt above",
                "finish directly over",
                "stop once you are over",
            ],
        );
        format!("{v} {d}")
    } else {
        let v = pick(
            rng,
            &[
                "stop next to",
                "stop beside",
                "halt close to",
                "end your flight near",
                "stop when you are right by",
                "come to rest beside",
            ],
        );
        let side = side_of(final_pose, l.center);
        if rng.random_bool(0.4) {
            format!("{v} {d}, which should be {}", side_word(side, rng))
        } else {
            format!("{v} {d}")
        }
    }
}

/// `s` with its first letter upper-case.
pub(crate) fn capitalise(s: &str) -> String {
    let mut c = s.chars();
    c.next().map(|f| f.to_uppercase().collect::<String>() + c.as_str()).unwrap_or_default()
}

/// Sentences trimmed, capitalised, the empty ones dropped, joined by ". " and ended with ".".
pub(crate) fn join_sentences(sentences: &[String]) -> String {
    sentences.iter().map(|s| capitalise(s.trim())).filter(|s| !s.is_empty()).collect::<Vec<_>>().join(". ") + "."
}

/// Writes the instruction for a route. Deterministic given the RNG's state.
pub fn generate<R: Rng>(city: &City, route: &Route, rng: &mut R) -> String {
    generate_seen(city, route, &visibility(city, route), rng)
}

/// [`generate`] with the route's [`visibility`] already rendered (the other styles share it).
pub fn generate_seen<R: Rng>(city: &City, route: &Route, vis: &[BTreeMap<u32, f64>], rng: &mut R) -> String {
    let steps = manoeuvres(city, route, vis);
    let goal = city.landmark_by_instance(route.landmark);
    let final_pose = route.poses[route.poses.len() - 1];
    let mut clauses: Vec<String> = steps.iter().map(|m| say(city, m, rng)).collect();
    let mut sentences: Vec<String> = Vec::new();
    let goal_first = rng.random_bool(0.3);
    if let (Some(l), true) = (goal, goal_first) {
        let d = describe_landmark(l, rng);
        sentences.push(match rng.random_range(0..3) {
            0 => format!("Your destination is {d}"),
            1 => format!("You are heading for {d}"),
            _ => format!("The goal is {d}"),
        });
    }
    let opener = pick(rng, &phrases::OPENERS);
    let mut current = String::new();
    for (i, c) in clauses.drain(..).enumerate() {
        if i == 0 {
            current = format!("{opener}{c}");
        } else if rng.random_bool(0.5) {
            current.push_str(&format!(", {} {c}", pick(rng, &phrases::CONNECTORS)));
        } else {
            sentences.push(std::mem::take(&mut current));
            current = if rng.random_bool(0.5) { format!("{} {c}", pick(rng, &phrases::CONNECTORS)) } else { c };
        }
    }
    if !current.is_empty() {
        sentences.push(current);
    }
    if let Some(l) = goal {
        let g = goal_sentence(l, &final_pose, rng);
        sentences.push(if rng.random_bool(0.5) { format!("{} {g}", pick(rng, &phrases::FINALLY)) } else { g });
    }
    join_sentences(&sentences)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::city::{CitySpec, Style};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use std::collections::BTreeSet;

    /// Vocabulary and template statistics over 90 routes in three cities of both styles.
    #[test]
    fn instructions_are_varied_and_name_the_goal() {
        let mut texts = Vec::new();
        let mut named = 0;
        for (seed, style) in [(1, Style::BigCity), (2, Style::BigCity), (3, Style::SmallCity)] {
            let city = City::generate(CitySpec::new(seed, style));
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            for i in 0..30 {
                let l = &city.landmarks[i % city.landmarks.len()];
                let Some(route) = crate::route::cycled(&city, i, &mut rng) else { continue };
                let t = generate(&city, &route, &mut rng);
                let lower = t.to_lowercase();
                let kind_words: &[&str] = match l.kind {
                    LandmarkKind::Tower => &["tower"],
                    LandmarkKind::Dome => &["dome", "rotunda"],
                    LandmarkKind::WaterTower => &["water"],
                    LandmarkKind::Billboard => &["billboard", "board", "sign"],
                    LandmarkKind::Stadium => &["stadium", "arena", "sports"],
                    LandmarkKind::Bridge => &["bridge"],
                    LandmarkKind::Park => &["park", "green"],
                    LandmarkKind::Pond => &["pond", "lake", "pool"],
                    LandmarkKind::Plaza => &["plaza", "square"],
                };
                named += kind_words.iter().any(|w| lower.contains(w)) as usize;
                texts.push(t);
            }
        }
        let n = texts.len();
        assert!(n >= 80, "{n} routes");
        let words: BTreeSet<String> = texts
            .iter()
            .flat_map(|t| t.split(|c: char| !c.is_alphanumeric() && c != '-').map(|w| w.to_lowercase()))
            .filter(|w| !w.is_empty())
            .collect();
        let lens: Vec<f64> = texts.iter().map(|t| t.split_whitespace().count() as f64).collect();
        let mean = lens.iter().sum::<f64>() / n as f64;
        let sd = (lens.iter().map(|l| (l - mean).powi(2)).sum::<f64>() / n as f64).sqrt();
        let openings: BTreeSet<String> =
            texts.iter().map(|t| t.split_whitespace().take(3).collect::<Vec<_>>().join(" ")).collect();
        let unique: BTreeSet<&String> = texts.iter().collect();
        println!(
            "{n} instructions, {} distinct words, length {mean:.1} ± {sd:.1} words, {} distinct openings",
            words.len(),
            openings.len()
        );
        println!("example: {}", texts[0]);
        assert_eq!(unique.len(), n, "every instruction is different");
        assert!(words.len() >= 150, "{} distinct words", words.len());
        assert!(openings.len() >= 25, "{} distinct openings", openings.len());
        assert!(mean > 20.0 && sd > 8.0, "length {mean} ± {sd}");
        assert!(named * 10 >= n * 9, "goal type named in {named}/{n}");
    }
}
