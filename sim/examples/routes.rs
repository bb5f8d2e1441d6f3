use dreamfly_sim::{city::*, route::*, dynamics::Limits, expert::ExpertConfig};
use rand::{Rng, SeedableRng};
fn main() {
    for style in Style::ALL {
        let c = City::generate(CitySpec::new(5, style));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let t = std::time::Instant::now();
        let (mut ok, mut fail, mut steps) = (0, 0, 0);
        let mut errs = std::collections::BTreeMap::new();
        for i in 0..60 {
            let l = &c.landmarks[rng.random_range(0..c.landmarks.len())];
            let d = DistanceClass::ALL[i % 3];
            let a = AltitudeClass::ALL[(i / 3) % 3];
            match sample(&c, &Limits::default(), l, d, a, &mut rng, &ExpertConfig::default()) {
                Ok(r) => { ok += 1; steps += r.actions.len(); }
                Err(e) => { fail += 1; *errs.entry(format!("{e}")).or_insert(0) += 1; }
            }
        }
        println!("{style}: ok {ok} fail {fail} mean steps {:.1} time {:?} {:?}", steps as f64 / ok as f64, t.elapsed(), errs);
    }
}
