//! Typing slips: the 0–3 % of characters a person gets wrong when typing fast.
//!
//! Only letters inside words of four or more letters slip (digits keep their meaning, short
//! words stay readable); a slip swaps two neighbours, drops a letter, doubles it, or hits the
//! key next to it on a QWERTY keyboard.

use rand::Rng;

const ROWS: [&str; 3] = ["qwertyuiop", "asdfghjkl", "zxcvbnm"];

/// A key next to `c` on its keyboard row.
fn neighbour<R: Rng>(c: char, rng: &mut R) -> char {
    for row in ROWS {
        let keys: Vec<char> = row.chars().collect();
        if let Some(i) = keys.iter().position(|&k| k == c.to_ascii_lowercase()) {
            let j = match i {
                0 => 1,
                i if i + 1 == keys.len() => i - 1,
                i if rng.random_bool(0.5) => i - 1,
                i => i + 1,
            };
            return keys[j];
        }
    }
    c
}

/// `text` with slips at about `rate` of its letters (0.03 = 3 %).
pub fn slip<R: Rng>(text: &str, rate: f64, rng: &mut R) -> String {
    let chars: Vec<char> = text.chars().collect();
    // Which characters sit inside a word of four or more letters.
    let mut in_long_word = vec![false; chars.len()];
    let mut start = 0;
    for i in 0..=chars.len() {
        if i == chars.len() || !chars[i].is_ascii_alphabetic() {
            if i - start >= 4 {
                in_long_word[start..i].iter_mut().for_each(|b| *b = true);
            }
            start = i + 1;
        }
    }
    let mut out = String::with_capacity(text.len() + 4);
    let mut i = 0;
    while i < chars.len() {
        let c = chars[i];
        if !in_long_word[i] || !rng.random_bool(rate.clamp(0.0, 1.0)) {
            out.push(c);
            i += 1;
            continue;
        }
        match rng.random_range(0..4) {
            0 if i + 1 < chars.len() && in_long_word[i + 1] => {
                out.push(chars[i + 1]);
                out.push(c);
                i += 2;
                continue;
            }
            1 => {}
            2 => {
                out.push(c);
                out.push(c);
            }
            _ => out.push(if c.is_uppercase() { neighbour(c, rng).to_ascii_uppercase() } else { neighbour(c, rng) }),
        }
        i += 1;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::slip;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn slips_touch_long_words_at_about_the_rate_and_never_digits() {
        let text = "Fly forward about 45 metres past the yellow water tower, then turn left at the glass block.";
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        assert_eq!(slip(text, 0.0, &mut rng), text);
        let mut changed = 0;
        for _ in 0..200 {
            let s = slip(text, 0.03, &mut rng);
            assert!(s.contains("45"), "digits never slip: {s}");
            assert!(s.starts_with("Fly") && s.contains(" at "), "short words keep: {s}");
            changed += (s != text) as usize;
        }
        // 3 % of ~60 letters in long words: most texts get a slip or two, not all.
        assert!((100..200).contains(&changed), "{changed} of 200 changed");
    }
}
