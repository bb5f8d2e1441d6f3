//! Reading a benchmark instruction back into legs: the inverse of [`crate::instructions`].
//!
//! This exists to measure the benchmark, not to fly real instructions. It knows the
//! generator's phrasings, so what it cannot recover is exactly what the text does not say:
//! distances rounded to 5 m ("about 5 metres" is a 3 m or a 6 m run), vague distances ("a
//! short distance", "a long way"), "turn left" for both 60° and 90°, "turn around" for any
//! turn of 180° or more. A [`Reading`] resolves each such phrase to the amount most often
//! meant in a training split, and [`Reading::actions`] turns the legs into the action
//! sequence a perfect, blind reader of the text would fly.

use crate::instructions::phrases;
use crate::legs::{Leg, legs};
use dreamfly_proto::Action;
use dreamfly_proto::action::STEP_M;
use std::collections::BTreeMap;

/// What one clause says about a leg's size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Said {
    /// "about N metres": a multiple of 5, the leg's length rounded.
    Metres(u32),
    /// "a short distance", "a few metres", "a little way": under 15 m.
    Short,
    /// "a long way", "quite a distance", "for a good while": over 90 m.
    Long,
    /// A turn whose angle the text gives: "bear slightly" (30°), "bear"/"swing" (60°),
    /// "make a left turn" (90°), "turn sharply left, about 120 degrees".
    Degrees(u32),
    /// Plain "turn left": 60° or 90°.
    PlainTurn,
    /// "turn around", "make a U-turn": 180° or more, direction unsaid.
    Around,
}

/// The kind and direction of a leg, without its size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Heading {
    Straight,
    Turn { left: bool },
    Vertical { up: bool },
    Shift { left: bool },
}

/// One clause read from an instruction.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReadLeg {
    pub heading: Heading,
    pub said: Said,
}

impl Heading {
    /// The leg's kind and direction, with its size in its units.
    fn of(leg: &Leg) -> (Heading, u32) {
        let heading = match *leg {
            Leg::Straight { .. } => Heading::Straight,
            Leg::Turn { left, .. } => Heading::Turn { left },
            Leg::Vertical { up, .. } => Heading::Vertical { up },
            Leg::Shift { left, .. } => Heading::Shift { left },
        };
        (heading, leg.units())
    }

    /// The size-free class a reading is fitted per (direction does not change what a phrase means).
    fn class(self) -> u8 {
        match self {
            Heading::Straight => 0,
            Heading::Turn { .. } => 1,
            Heading::Vertical { .. } => 2,
            Heading::Shift { .. } => 3,
        }
    }
}

/// `s` without the leading phrase `p` and the space after it; None unless `p` is whole words.
fn after<'a>(s: &'a str, p: &str) -> Option<&'a str> {
    let rest = s.strip_prefix(p)?;
    if rest.is_empty() { Some(rest) } else { rest.strip_prefix(' ') }
}

/// `s` after whichever of `options` it starts with, compared in lower case (the text is
/// lower-cased) and without an opener's trailing comma.
fn after_any<'a>(s: &'a str, options: &[&str]) -> Option<&'a str> {
    options
        .iter()
        .map(|p| p.trim_end_matches([',', ' ']).to_lowercase())
        .filter(|p| !p.is_empty())
        .find_map(|p| after(s, &p))
}

/// Everything that may stand before a clause without saying a leg.
fn lead_in() -> impl Iterator<Item = &'static str> {
    phrases::CONNECTORS.into_iter().chain(phrases::OPENERS).chain(phrases::FINALLY)
}

/// "left …" or "right …": the direction and what follows it.
fn direction(s: &str) -> Option<(bool, &str)> {
    after(s, "left").map(|r| (true, r)).or_else(|| after(s, "right").map(|r| (false, r)))
}

fn distance(s: &str) -> Option<Said> {
    if let Some(rest) = after_any(s, &["about", "roughly", "around"]) {
        let n = rest.split(' ').next()?;
        return n.parse().ok().map(Said::Metres);
    }
    if after_any(s, &phrases::SHORT).is_some() {
        return Some(Said::Short);
    }
    after_any(s, &phrases::LONG).map(|_| Said::Long)
}

/// "about 120 degrees", the clause after "turn sharply left,".
fn degrees(s: &str) -> Option<u32> {
    after(s, "about")?.strip_suffix(" degrees")?.parse().ok()
}

/// One clause, and whether it also used the clause after it (a sharp turn's angle).
fn clause(s: &str, next: Option<&str>) -> Option<(ReadLeg, bool)> {
    let leg = |heading, said| Some((ReadLeg { heading, said }, false));
    if let Some(rest) = after_any(s, &phrases::STRAIGHT) {
        return leg(Heading::Straight, distance(rest)?);
    }
    if let Some(rest) = after_any(s, &phrases::CLIMB) {
        return leg(Heading::Vertical { up: true }, distance(rest)?);
    }
    if let Some(rest) = after_any(s, &phrases::DESCEND) {
        return leg(Heading::Vertical { up: false }, distance(rest)?);
    }
    if let Some((left, rest)) = after_any(s, &phrases::SHIFT).and_then(direction) {
        return leg(Heading::Shift { left }, distance(rest)?);
    }
    if after_any(s, &phrases::AROUND).is_some() {
        return leg(Heading::Turn { left: true }, Said::Around);
    }
    if let Some((left, _)) = after_any(s, &phrases::SLIGHT_TURN).and_then(direction) {
        return leg(Heading::Turn { left }, Said::Degrees(30));
    }
    if let Some((left, _)) = after(s, "turn sharply").and_then(direction) {
        let d = degrees(next?)?;
        return Some((ReadLeg { heading: Heading::Turn { left }, said: Said::Degrees(d) }, true));
    }
    if let Some((left, rest)) = after(s, "make a").and_then(direction) {
        return (rest == "turn")
            .then_some((ReadLeg { heading: Heading::Turn { left }, said: Said::Degrees(90) }, false));
    }
    if let Some((left, rest)) = after(s, "turn").and_then(direction) {
        return match rest {
            "" => leg(Heading::Turn { left }, Said::PlainTurn),
            "90 degrees" => leg(Heading::Turn { left }, Said::Degrees(90)),
            _ => None,
        };
    }
    // "turn left" (60° or 90°) was read above; the other 60° verbs say only 60°.
    let only_60: Vec<&str> = phrases::TURN_60.into_iter().filter(|p| *p != "turn").collect();
    let (left, rest) = after_any(s, &only_60).and_then(direction)?;
    rest.is_empty().then_some((ReadLeg { heading: Heading::Turn { left }, said: Said::Degrees(60) }, false))
}

/// The legs an instruction asks for, in order. Clauses that say no leg (landmarks passed, the
/// goal, "when you reach the red building") are skipped.
pub fn parse(instruction: &str) -> Vec<ReadLeg> {
    let lower = instruction.to_lowercase();
    let lead_in: Vec<&str> = lead_in().collect();
    let segments: Vec<&str> = lower
        .split(['.', ',', ';'])
        .map(|s| {
            let mut s = s.trim();
            while let Some(rest) = after_any(s, &lead_in) {
                s = rest.trim_start();
            }
            s
        })
        .collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < segments.len() {
        match clause(segments[i], segments.get(i + 1).copied()) {
            Some((leg, used_next)) => {
                out.push(leg);
                i += 1 + used_next as usize;
            }
            None => i += 1,
        }
    }
    out
}

/// The units a phrase is read as when the training split never used it.
fn default_units(said: Said) -> u32 {
    let metres = |m: f64| ((m / STEP_M).round() as u32).max(1);
    match said {
        Said::Metres(m) => metres(f64::from(m)),
        Said::Short => metres(9.0),
        Said::Long => metres(110.0),
        Said::Degrees(d) => (d / 30).max(1),
        Said::PlainTurn => 3,
        Said::Around => 6,
    }
}

/// How each ambiguous phrase is read: the size it most often meant in a training split.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Reading {
    /// (leg class, phrase) → units.
    table: BTreeMap<(u8, Said), u32>,
    /// Legs the fit read, and how many of them the reading sized exactly.
    pub fitted_legs: usize,
    pub exact_legs: usize,
    /// Routes whose instruction parsed into as many legs as the route has.
    pub aligned_routes: usize,
    pub routes: usize,
}

impl Reading {
    /// Fits on (instruction, expert actions) pairs. A route whose instruction does not parse
    /// into one clause per leg is counted and skipped.
    pub fn fit<'a>(examples: impl IntoIterator<Item = (&'a str, &'a [Action])>) -> Reading {
        let mut counts: BTreeMap<(u8, Said), BTreeMap<u32, usize>> = BTreeMap::new();
        let mut reading = Reading::default();
        for (text, actions) in examples {
            reading.routes += 1;
            let read = parse(text);
            let truth = legs(actions);
            if read.len() != truth.len() {
                continue;
            }
            reading.aligned_routes += 1;
            for (r, (_, leg)) in read.iter().zip(&truth) {
                let (_, units) = Heading::of(leg);
                *counts.entry((r.heading.class(), r.said)).or_default().entry(units).or_default() += 1;
            }
        }
        for (key, histogram) in counts {
            // The mode; ties go to the smaller size (the shorter mistake).
            let Some((&units, _)) = histogram.iter().max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0))) else {
                continue;
            };
            reading.fitted_legs += histogram.values().sum::<usize>();
            reading.exact_legs += histogram.get(&units).copied().unwrap_or(0);
            reading.table.insert(key, units);
        }
        reading
    }

    /// The size a clause is read as, in its leg's units.
    pub fn units(&self, leg: &ReadLeg) -> u32 {
        self.table.get(&(leg.heading.class(), leg.said)).copied().unwrap_or_else(|| default_units(leg.said))
    }

    /// The actions that fly `read` as read, ending with Stop. Straight runs use the longest
    /// moves first, as the expert does.
    pub fn actions(&self, read: &[ReadLeg]) -> Vec<Action> {
        let mut out = Vec::new();
        for leg in read {
            let n = self.units(leg) as usize;
            match leg.heading {
                Heading::Straight => {
                    out.extend(std::iter::repeat_n(Action::Forward9, n / 3));
                    out.extend(Action::forward_of_steps(n % 3));
                }
                Heading::Turn { left } => {
                    out.extend(std::iter::repeat_n(if left { Action::TurnLeft } else { Action::TurnRight }, n))
                }
                Heading::Vertical { up } => {
                    out.extend(std::iter::repeat_n(if up { Action::Up } else { Action::Down }, n))
                }
                Heading::Shift { left } => {
                    out.extend(std::iter::repeat_n(if left { Action::Left } else { Action::Right }, n))
                }
            }
        }
        out.push(Action::Stop);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::city::{City, CitySpec, Style};
    use crate::dynamics::Limits;
    use crate::expert::ExpertConfig;
    use crate::instructions::generate;
    use crate::route::{AltitudeClass, DistanceClass, Route, sample};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn routes() -> Vec<(String, Route)> {
        let mut out = Vec::new();
        for (seed, style) in [(11, Style::BigCity), (12, Style::SmallCity)] {
            let city = City::generate(CitySpec::new(seed, style));
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            for i in 0..40 {
                let l = &city.landmarks[i % city.landmarks.len()];
                let (d, a) = (DistanceClass::ALL[i % 3], AltitudeClass::ALL[i / 3 % 3]);
                if let Ok(route) = sample(&city, &Limits::default(), l, d, a, &mut rng, &ExpertConfig::default()) {
                    out.push((generate(&city, &route, &mut rng), route));
                }
            }
        }
        out
    }

    /// What a phrase allows for a leg of `units`, exactly as `instructions::say` words it.
    fn allows(heading: Heading, said: Said, units: u32) -> bool {
        let metres = units * 3;
        let rounded = (((f64::from(metres) / 5.0).round() * 5.0) as u32).max(5);
        match (heading, said) {
            (Heading::Turn { .. }, Said::Degrees(d)) => d == 30 * units,
            (Heading::Turn { .. }, Said::PlainTurn) => units == 2 || units == 3,
            (Heading::Turn { .. }, Said::Around) => units >= 6,
            (Heading::Turn { .. }, _) => false,
            (_, Said::Metres(m)) => m == rounded,
            (_, Said::Short) => metres < 15,
            (_, Said::Long) => metres > 90,
            _ => false,
        }
    }

    /// Every clause of every generated instruction reads back as its leg, in order.
    #[test]
    fn parse_recovers_every_leg_the_text_says() {
        let routes = routes();
        assert!(routes.len() >= 60, "{} routes", routes.len());
        for (text, route) in &routes {
            let read = parse(text);
            let truth = legs(&route.actions);
            assert_eq!(read.len(), truth.len(), "{text}\nread {read:?}\ntruth {truth:?}");
            for (r, (_, leg)) in read.iter().zip(&truth) {
                let (heading, units) = Heading::of(leg);
                let same_heading = heading == r.heading || r.said == Said::Around;
                assert!(same_heading && allows(heading, r.said, units), "{text}\n{r:?} read for {leg:?}");
            }
        }
    }

    /// The fitted reading flies the expert's exact actions whenever the text decides them.
    #[test]
    fn reading_replays_routes_the_text_decides() {
        let routes = routes();
        let reading = Reading::fit(routes.iter().map(|(t, r)| (t.as_str(), r.actions.as_slice())));
        assert_eq!(reading.aligned_routes, reading.routes);
        let mut decided = 0;
        for (text, route) in &routes {
            let read = parse(text);
            let truth = legs(&route.actions);
            let sizes_match =
                read.iter().zip(&truth).all(|(r, (_, leg))| (r.heading, reading.units(r)) == Heading::of(leg));
            let flown = reading.actions(&read);
            assert_eq!(flown.last(), Some(&Action::Stop));
            if sizes_match {
                decided += 1;
                let flown_legs: Vec<Leg> = legs(&flown).into_iter().map(|(_, l)| l).collect();
                let truth_legs: Vec<Leg> = truth.into_iter().map(|(_, l)| l).collect();
                assert_eq!(flown_legs, truth_legs, "{text}");
            }
        }
        println!(
            "{} routes; sized exactly by the fitted reading: {decided}; legs read exactly {}/{}",
            routes.len(),
            reading.exact_legs,
            reading.fitted_legs
        );
        assert!(decided > 0 && reading.exact_legs * 2 > reading.fitted_legs);
    }

    #[test]
    fn clauses_that_say_no_leg_are_skipped() {
        let read = parse(
            "Your destination is the red dome. When you reach the tall grey block, turn sharply left, \
             about 120 degrees. Then fly forward about 25 metres, passing the blue tower on your right. \
             Finally, stop next to the red dome, which should be on your left.",
        );
        assert_eq!(
            read,
            vec![
                ReadLeg { heading: Heading::Turn { left: true }, said: Said::Degrees(120) },
                ReadLeg { heading: Heading::Straight, said: Said::Metres(25) },
            ]
        );
        assert!(parse("").is_empty());
        assert!(parse("Hover over the plaza.").is_empty());
    }
}
