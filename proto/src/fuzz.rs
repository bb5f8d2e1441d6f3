//! Byte mutations for the decoders' fuzz tests (feature `fuzz`, for tests only): a valid
//! payload cut short, with bytes flipped, inserted or removed, or a span repeated — what a bad
//! link or a hostile client sends. Every decoder's `fuzz_*` test runs its input through these;
//! the campaign's size is proptest's `PROPTEST_CASES` (256 per test in `cargo test`; the
//! campaign in docs/benchmarks.md runs `PROPTEST_CASES=20000 cargo test --release -- fuzz_`).

use proptest::prelude::*;
use proptest::sample::Index;

/// One change to a byte string.
#[derive(Debug, Clone)]
pub enum Mutation {
    /// Keep only the bytes before this point.
    Truncate(Index),
    /// XOR one byte with a non-zero mask.
    Flip(Index, u8),
    /// Insert a byte.
    Insert(Index, u8),
    /// Remove a byte.
    Remove(Index),
    /// Repeat the span between two points right after it.
    Repeat(Index, Index),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        any::<Index>().prop_map(Mutation::Truncate),
        (any::<Index>(), 1u8..).prop_map(|(i, m)| Mutation::Flip(i, m)),
        (any::<Index>(), any::<u8>()).prop_map(|(i, b)| Mutation::Insert(i, b)),
        any::<Index>().prop_map(Mutation::Remove),
        (any::<Index>(), any::<Index>()).prop_map(|(a, b)| Mutation::Repeat(a, b)),
    ]
}

/// One to eight mutations, applied in order by [`apply`].
pub fn mutations() -> impl Strategy<Value = Vec<Mutation>> {
    prop::collection::vec(mutation(), 1..8)
}

/// `bytes` with `changes` applied in order.
pub fn apply(bytes: &[u8], changes: &[Mutation]) -> Vec<u8> {
    let mut b = bytes.to_vec();
    for m in changes {
        match m {
            Mutation::Truncate(i) => b.truncate(i.index(b.len() + 1)),
            Mutation::Flip(i, mask) if !b.is_empty() => {
                let i = i.index(b.len());
                b[i] ^= mask;
            }
            Mutation::Insert(i, byte) => b.insert(i.index(b.len() + 1), *byte),
            Mutation::Remove(i) if !b.is_empty() => {
                b.remove(i.index(b.len()));
            }
            Mutation::Repeat(x, y) if !b.is_empty() => {
                let (x, y) = (x.index(b.len()), y.index(b.len()));
                let (from, to) = (x.min(y), x.max(y) + 1);
                let span = b[from..to].to_vec();
                b.splice(to..to, span);
            }
            _ => {}
        }
    }
    b
}

#[cfg(test)]
mod tests {
    use super::*;

    proptest! {
        #[test]
        fn mutations_change_lengths_within_bounds(bytes in prop::collection::vec(any::<u8>(), 0..64), m in mutations()) {
            let out = apply(&bytes, &m);
            // Each step at most doubles the string or adds one byte.
            prop_assert!(out.len() <= (bytes.len() + 1) << m.len());
        }
    }
}
