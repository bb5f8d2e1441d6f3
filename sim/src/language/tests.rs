use super::*;
use crate::city::{CitySpec, Style as CityStyle};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeSet;

/// A route with what is seen from each of its poses.
type Seen = (Route, Vec<BTreeMap<u32, f64>>);

/// Routes in a seen-style and an unseen-style city, with their visibility.
fn routes() -> Vec<(City, Vec<Seen>)> {
    [(1, CityStyle::BigCity), (100, CityStyle::SmallCity)]
        .into_iter()
        .map(|(seed, style)| {
            let city = City::generate(CitySpec::new(seed, style));
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let routes = (0..18)
                .filter_map(|i| crate::route::cycled(&city, i, &mut rng))
                .map(|r| {
                    let vis = instructions::visibility(&city, &r);
                    (r, vis)
                })
                .collect();
            (city, routes)
        })
        .collect()
}

fn texts(style: InstructionStyle, family: Family) -> Vec<(String, usize)> {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut out = Vec::new();
    for (city, routes) in routes() {
        for (r, vis) in &routes {
            out.push((write(&city, r, vis, style, family, &mut rng), crate::legs::legs(&r.actions).len()));
        }
    }
    out
}

#[test]
fn the_route_style_in_the_training_family_is_the_generators_own_text() {
    for (city, routes) in routes().into_iter().take(1) {
        for (r, vis) in routes.iter().take(4) {
            let (mut a, mut b) = (ChaCha8Rng::seed_from_u64(3), ChaCha8Rng::seed_from_u64(3));
            let ours = write(&city, r, vis, InstructionStyle::Route, Family::Train, &mut a);
            assert_eq!(ours, instructions::generate(&city, r, &mut b));
        }
    }
}

#[test]
fn landmark_style_puts_numbers_on_at_most_a_fifth_of_the_legs() {
    let all = texts(InstructionStyle::Landmark, Family::Train);
    assert!(all.len() >= 30, "{} routes", all.len());
    let mut marked = 0;
    for (t, legs) in &all {
        let numbers = t.split(|c: char| !c.is_ascii_digit()).filter(|s| !s.is_empty()).count();
        assert!(numbers <= legs / 5, "{numbers} numbers for {legs} legs: {t}");
        marked += ["until", "till", "up to where"].iter().any(|u| t.contains(u)) as usize;
    }
    // Most routes end some leg by what is seen.
    assert!(marked * 2 >= all.len(), "{marked} of {} say a leg by what is seen", all.len());
    println!("landmark: {}", all[0].0);
}

#[test]
fn goal_style_says_no_leg_and_no_number() {
    for family in [Family::Train, Family::HeldOut] {
        for (t, _) in texts(InstructionStyle::Goal, family) {
            // Digits only as a numbered list's "1)".
            let numbers = t.split_whitespace().filter(|w| w.chars().any(|c| c.is_ascii_digit()) && !w.ends_with(')'));
            assert_eq!(numbers.count(), 0, "{t}");
            assert!(!t.to_lowercase().contains("metre") && !t.contains("degree"), "{t}");
            assert!(t.split_whitespace().count() < 40, "{t}");
        }
    }
}

#[test]
fn the_held_out_family_shares_no_phrasing_and_brings_new_words() {
    let (a, b) = (&TRAIN, &HELD_OUT);
    let lists = |p: &Phrasebook| -> Vec<&'static [&'static str]> {
        let mut v = vec![
            p.forward,
            p.follow,
            p.past,
            p.until,
            p.climb,
            p.descend,
            p.shift,
            p.turn,
            p.slight,
            p.sharp,
            p.around,
            p.metres,
            p.degrees,
            p.is_on,
            p.level_with,
            p.above_roofs,
            p.then,
            p.finally,
            p.stop_over,
            p.stop_beside,
            p.goal_first,
        ];
        v.extend(p.far);
        v.extend(p.high);
        v.extend(p.side);
        v.extend(p.bearing);
        v.extend(p.goal_far);
        v
    };
    for (x, y) in lists(a).into_iter().zip(lists(b)) {
        for phrase in y {
            assert!(!x.contains(phrase), "{phrase:?} is in both families");
        }
    }
    assert!(a.plans.iter().all(|p| !b.plans.contains(p)), "sentence plans are held out too");
    let seen: BTreeSet<String> = InstructionStyle::ALL
        .iter()
        .flat_map(|&s| texts(s, Family::Train))
        .flat_map(|(t, _)| words(&t).collect::<Vec<_>>())
        .collect();
    let held: BTreeSet<String> = InstructionStyle::ALL
        .iter()
        .flat_map(|&s| texts(s, Family::HeldOut))
        .flat_map(|(t, _)| words(&t).collect::<Vec<_>>())
        .collect();
    let new: Vec<&String> = held.iter().filter(|w| !seen.contains(*w)).collect();
    assert!(new.len() >= 60, "{} words only the held-out family uses: {new:?}", new.len());
    assert!(held.len() >= 150 && seen.len() >= 200, "{} held-out words, {} training words", held.len(), seen.len());
}

#[test]
fn split_names_say_style_and_family() {
    assert_eq!(split_name("test_unseen", InstructionStyle::Route, Family::Train), "test_unseen");
    assert_eq!(split_name("test_unseen", InstructionStyle::Goal, Family::Train), "test_unseen_goal");
    assert_eq!(split_name("test_unseen", InstructionStyle::Landmark, Family::HeldOut), "test_unseen_language_landmark");
}
