//! Numbers as people write them: "forty-five", "one hundred and twenty".

const ONES: [&str; 20] = [
    "zero",
    "one",
    "two",
    "three",
    "four",
    "five",
    "six",
    "seven",
    "eight",
    "nine",
    "ten",
    "eleven",
    "twelve",
    "thirteen",
    "fourteen",
    "fifteen",
    "sixteen",
    "seventeen",
    "eighteen",
    "nineteen",
];
const TENS: [&str; 10] = ["", "", "twenty", "thirty", "forty", "fifty", "sixty", "seventy", "eighty", "ninety"];

/// `n` (below 1000) in English words, British style ("one hundred and five").
pub fn in_words(n: u32) -> String {
    match n {
        0..=19 => ONES[n as usize].to_string(),
        20..=99 if n.is_multiple_of(10) => TENS[(n / 10) as usize].to_string(),
        20..=99 => format!("{}-{}", TENS[(n / 10) as usize], ONES[(n % 10) as usize]),
        100..=999 => {
            let hundreds = format!("{} hundred", ONES[(n / 100) as usize]);
            if n.is_multiple_of(100) { hundreds } else { format!("{hundreds} and {}", in_words(n % 100)) }
        }
        _ => n.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::in_words;

    #[test]
    fn numbers_read_as_written() {
        assert_eq!(in_words(7), "seven");
        assert_eq!(in_words(40), "forty");
        assert_eq!(in_words(45), "forty-five");
        assert_eq!(in_words(100), "one hundred");
        assert_eq!(in_words(120), "one hundred and twenty");
        assert_eq!(in_words(315), "three hundred and fifteen");
    }
}
