//! Seeds per decision: the same (seed, UAV, episode, step) always draws the same numbers,
//! whichever instance answers and whatever else shares its batch.

use dreamfly_proto::PlanRequest;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn fnv(s: &str, h: u64) -> u64 {
    s.bytes().fold(h, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

/// The generator of one decision: keyed by `seed` and the request's UAV and episode, with its
/// step as the stream, so a retried or re-batched request draws the same numbers.
pub fn decision_rng(seed: u64, req: &PlanRequest) -> ChaCha8Rng {
    let key = fnv(&req.episode, fnv(&req.uav, 0xcbf2_9ce4_8422_2325 ^ seed));
    let mut rng = ChaCha8Rng::seed_from_u64(key);
    rng.set_stream(req.step as u64);
    rng
}
