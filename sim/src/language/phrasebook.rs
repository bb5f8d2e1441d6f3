//! The phrasings of every part of an instruction, in two families that share no phrasing.
//!
//! [`TRAIN`] is what the training splits are written in; [`HELD_OUT`] is only ever used by the
//! `*_language` test splits, so a model that learned phrases rather than meaning meets verbs,
//! nouns, number words, registers and sentence plans it has never read (docs/benchmark.md lists
//! which). A `{}` in a phrase is where its object goes.

use crate::instructions::phrases::STRAIGHT;

/// Every phrasing one family uses.
#[derive(Debug)]
pub struct Phrasebook {
    /// Flying forward.
    pub forward: &'static [&'static str],
    /// Flying forward along the street, in the landmark style.
    pub follow: &'static [&'static str],
    /// "past {}": passing a landmark on the way.
    pub past: &'static [&'static str],
    /// "until {}": a leg ended by what is seen.
    pub until: &'static [&'static str],
    /// Going up.
    pub climb: &'static [&'static str],
    /// Going down.
    pub descend: &'static [&'static str],
    /// Moving sideways, before its direction.
    pub shift: &'static [&'static str],
    /// Turning, before its direction.
    pub turn: &'static [&'static str],
    /// A small turn's adverb (30°).
    pub slight: &'static [&'static str],
    /// A large turn's adverb (120° and more).
    pub sharp: &'static [&'static str],
    /// Turning back (180°).
    pub around: &'static [&'static str],
    /// A distance said without a number: short (< 15 m), medium, long (> 60 m).
    pub far: [&'static [&'static str]; 3],
    /// A climb or drop said without a number: small (≤ 6 m), medium, large (≥ 15 m).
    pub high: [&'static [&'static str]; 3],
    /// A distance with a number: `{}` is the number, written by [`Numerals`].
    pub metres: &'static [&'static str],
    /// An angle with a number.
    pub degrees: &'static [&'static str],
    /// How numbers are written.
    pub numerals: Numerals,
    /// Sides: left, right, ahead.
    pub side: [&'static [&'static str]; 3],
    /// "until {} is {side}".
    pub is_on: &'static [&'static str],
    /// "until you are level with the top of {}".
    pub level_with: &'static [&'static str],
    /// "until you are above the rooftops".
    pub above_roofs: &'static [&'static str],
    /// Joining a clause to the one before.
    pub then: &'static [&'static str],
    /// Before the first clause ("" included: no opener).
    pub openers: &'static [&'static str],
    /// Before the goal clause.
    pub finally: &'static [&'static str],
    /// Stopping over a flat goal (a park, a plaza).
    pub stop_over: &'static [&'static str],
    /// Stopping beside a standing goal (a tower, a billboard).
    pub stop_beside: &'static [&'static str],
    /// The goal named first ("your destination is {}").
    pub goal_first: &'static [&'static str],
    /// Where the goal lies from the start: ahead, ahead-left, left, behind-left, behind,
    /// behind-right, right, ahead-right.
    pub bearing: [&'static [&'static str]; 8],
    /// How far the goal is: near, middling, far.
    pub goal_far: [&'static [&'static str]; 3],
    /// How the whole instruction is put together.
    pub plans: &'static [Plan],
    /// Extra nouns for landmark kinds, beside the generator's own (`type_words`).
    pub extra_nouns: bool,
}

/// How numbers are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Numerals {
    /// "45"
    Digits,
    /// "forty-five"
    Words,
}

/// A sentence plan: how clauses are put together.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Plan {
    /// "X, then Y. Z, then W. Finally, stop …" — clauses joined or in separate sentences.
    Sentences,
    /// "Your destination is G. X, then Y …" — the goal named before the route.
    GoalFirst,
    /// "1) X 2) Y 3) stop …" — a numbered list.
    Numbered,
    /// "X; Y; Z; stop …" — terse, articles dropped, semicolons.
    Terse,
    /// "X. Once that's done, Y. …" — every clause its own sentence, joined by a phrase.
    Steps,
}

/// The family the training splits are written in.
pub const TRAIN: Phrasebook = Phrasebook {
    // The route style's own verbs: one list, so both styles' training text agrees.
    forward: &STRAIGHT,
    follow: &[
        "follow the street",
        "fly along the road",
        "stay on this street",
        "keep to the road",
        "go down the street",
    ],
    past: &["past {}", "going by {}", "passing {}"],
    until: &["until {}", "till {}", "up to where {}"],
    climb: &["climb", "ascend", "rise", "go up", "gain altitude"],
    descend: &["descend", "go down", "drop", "come down", "lower yourself"],
    shift: &["shift", "slide", "sidestep", "move sideways to the"],
    turn: &["turn", "bear", "swing", "veer"],
    slight: &["slightly", "a little", "a bit"],
    sharp: &["sharply", "hard"],
    around: &["turn around", "make a U-turn", "turn back the way you came"],
    far: [
        &["a short distance", "a few metres", "a little way"],
        &["a fair distance", "a while", "some way"],
        &["a long way", "quite a distance", "for a good while"],
    ],
    high: [
        &["a little", "slightly", "a few metres"],
        &["a fair bit", "some way"],
        &["a lot", "a good way", "a long way"],
    ],
    metres: &["about {} metres", "roughly {} m", "around {} meters", "{} metres or so"],
    degrees: &["about {} degrees", "{} degrees"],
    numerals: Numerals::Digits,
    side: [
        &["on your left", "to your left", "on the left-hand side"],
        &["on your right", "to your right", "on the right-hand side"],
        &["straight ahead", "in front of you", "ahead of you"],
    ],
    is_on: &["{} is {}", "you have {} {}", "{} appears {}"],
    level_with: &["you are level with the top of {}", "you reach the height of {}"],
    above_roofs: &["you are above the rooftops", "you clear the roofs"],
    then: &["then", "after that", "next", "afterwards", "and then", "from there"],
    openers: &["", "", "", "First, ", "To begin, ", "Okay, ", "Starting here, "],
    finally: &["Finally,", "At last,", "In the end,", "Lastly,"],
    stop_over: &["stop right above {}", "hover over {}", "come to a halt above {}", "finish directly over {}"],
    stop_beside: &[
        "stop next to {}",
        "stop beside {}",
        "halt close to {}",
        "end your flight near {}",
        "come to rest beside {}",
    ],
    goal_first: &["Your destination is {}", "You are heading for {}", "The goal is {}"],
    bearing: [
        &["straight ahead", "ahead of you", "in front of you"],
        &["ahead and to your left", "ahead on the left", "in front of you, to the left"],
        &["to your left", "on your left"],
        &["behind you on the left", "back to your left"],
        &["behind you", "back the way you are facing from"],
        &["behind you on the right", "back to your right"],
        &["to your right", "on your right"],
        &["ahead and to your right", "ahead on the right", "in front of you, to the right"],
    ],
    goal_far: [
        &["not far away", "nearby", "close by"],
        &["some way off", "a fair distance away"],
        &["far away", "a long way off", "quite far"],
    ],
    plans: &[Plan::Sentences, Plan::Sentences, Plan::GoalFirst],
    extra_nouns: false,
};

/// The family only the `*_language` test splits use: no phrasing of [`TRAIN`], and words,
/// number words, registers and sentence plans the training splits never contain.
pub const HELD_OUT: Phrasebook = Phrasebook {
    forward: &[
        "press on",
        "cruise ahead",
        "push on",
        "advance",
        "zip ahead",
        "make your way onward",
        "keep it moving",
        "scoot onward",
        "drift onward",
    ],
    follow: &[
        "trace the avenue",
        "track the boulevard",
        "hug the lane",
        "ride the road along",
        "stick with the avenue",
    ],
    past: &["beyond {}", "skirting {}", "clear of {}"],
    until: &["as far as where {}", "up to the point where {}", "till such time as {}"],
    climb: &["go higher", "soar", "gain height", "head skyward", "lift up"],
    descend: &["sink", "dip", "ease down", "bring it down", "settle lower"],
    shift: &["strafe", "crab", "scoot over to the", "nudge over to the", "side-slip to the"],
    turn: &["crank", "rotate", "pivot", "swivel", "hook"],
    slight: &["a touch", "gently", "just a hair", "a tad"],
    sharp: &["steeply", "way round", "big time"],
    around: &["spin round", "about-face", "double back", "flip round"],
    far: [
        &["a hop", "a stone's throw", "a smidge"],
        &["a decent stretch", "a bit of a way"],
        &["ages", "a good long stretch", "miles"],
    ],
    high: [
        &["a smidge", "a tad", "a touch"],
        &["a decent amount", "a fair old bit"],
        &["loads", "heaps", "a huge amount"],
    ],
    metres: &["some {} metres", "{} metres give or take", "close to {} metres", "a good {} metres"],
    degrees: &["some {} degrees", "a good {} degrees"],
    numerals: Numerals::Words,
    side: [
        &["at your port side", "off to the left of you", "left of you"],
        &["at your starboard side", "off to the right of you", "right of you"],
        &["dead ahead", "right before your nose", "smack in front"],
    ],
    is_on: &["{} sits {}", "{} shows up {}", "{} lands {}"],
    level_with: &["you're eye to eye with the roof of {}", "you match the roofline of {}"],
    above_roofs: &["you clear the skyline", "you're over the roofline"],
    then: &["once you've done that", "following that", "subsequently", "when that's done", "right after"],
    openers: &["", "Alright so ", "Here's the plan: ", "Right, ", "So, "],
    finally: &["To wrap up,", "Last of all,", "And to finish,", "Wrapping up,"],
    stop_over: &["park yourself above {}", "hang over {}", "wait above {}", "sit on top of {}"],
    stop_beside: &["pull up alongside {}", "settle by {}", "hold next to {}", "wait alongside {}"],
    goal_first: &["Target: {}", "We're after {}", "Where you're going: {}"],
    bearing: [
        &["at your twelve o'clock", "dead ahead"],
        &["at about eleven o'clock", "up ahead, leftish"],
        &["at your nine o'clock", "off your port side"],
        &["at about seven o'clock", "over your left shoulder"],
        &["at your six", "right behind your tail"],
        &["at about five o'clock", "over your right shoulder"],
        &["at your three o'clock", "off your starboard side"],
        &["at about one o'clock", "up ahead, rightish"],
    ],
    goal_far: [
        &["a hop away", "practically next door"],
        &["a decent stretch off", "a bit of a trek"],
        &["miles off", "a real trek away"],
    ],
    plans: &[Plan::Numbered, Plan::Terse, Plan::Steps],
    extra_nouns: true,
};
