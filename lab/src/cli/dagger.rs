//! `dreamfly lab dagger`: fly a policy on a training split and label its states (see
//! [`crate::dagger`]).

use crate::corrected::{Corrected, CorrectedSet};
use crate::dagger::{Stats, correct};
use crate::flying::{Envelope, MethodSpec, build_policy, cities, fly_episodes, subset};
use crate::sets;
use anyhow::{Context, Result, anyhow, bail};
use clap::Args;
use dreamfly_sim::expert::ExpertConfig;
use dreamfly_sim::metrics::Summary;
use dreamfly_sim::progress;
use rayon::prelude::*;
use std::path::PathBuf;
use std::sync::Arc;

/// What `lab dagger` flies and where it writes the corrected set.
#[derive(Args)]
pub struct DaggerArgs {
    /// The policy that flies: a checkpoint DIR with eval's flags (DIR[:no-litestop][,...]).
    #[arg(long, default_value = "models/policy")]
    policy: String,
    #[arg(long, default_value = "data")]
    data: PathBuf,
    #[arg(long, default_value = "models/router")]
    router: PathBuf,
    /// Where a policy that reads the text encoder finds it.
    #[arg(long, default_value = dreamfly_cloud::text::encoder::DEFAULT_DIR)]
    text_encoder: PathBuf,
    /// The split whose episodes are flown (a training split: this is training data).
    #[arg(long, default_value = "train")]
    split: String,
    /// Episodes flown, taken evenly across the split (0 = all).
    #[arg(long, default_value_t = 500)]
    episodes: usize,
    /// Start the even spread this many episodes in (a later round flies other routes).
    #[arg(long, default_value_t = 0)]
    offset: usize,
    #[arg(long, default_value_t = 16)]
    parallel: usize,
    /// Expert actions kept per labelled step (the policy's chunk K or more).
    #[arg(long, default_value_t = 8)]
    label_len: usize,
    #[arg(long, default_value = "data/dagger.json")]
    out: PathBuf,
}

/// Flies, labels and writes the set.
pub fn run(a: DaggerArgs) -> Result<()> {
    sets::ensure_training_split(&a.split)?;
    let spec: MethodSpec = a.policy.parse().map_err(|e: String| anyhow!("--policy {:?}: {e}", a.policy))?;
    if !matches!(spec, MethodSpec::Policy { .. }) {
        bail!("--policy {:?}: expected a checkpoint directory", a.policy);
    }
    let router = Arc::new(sets::router(&a.router)?);
    let (train, _) = sets::split(&a.data, "train")?;
    let policy = build_policy(&spec, &router, &a.text_encoder, &train)?;
    drop(train);
    let cities = cities(&a.data)?;
    let (mut eps, _) = sets::split(&a.data, &a.split)?;
    if !eps.is_empty() {
        let n = eps.len();
        eps.rotate_left(a.offset % n);
    }
    let eps = subset(eps, a.episodes);
    let t = std::time::Instant::now();
    let flown = fly_episodes(policy, router, &cities, &eps, a.parallel, Envelope::On, &format!("fly {}", a.split))?;
    let metrics: Vec<_> = flown.iter().map(|(e, r)| r.trajectory(e.goal()).metrics()).collect();
    eprintln!("flown {} episodes in {:.0} s: {}", flown.len(), t.elapsed().as_secs_f64(), Summary::of(&metrics).row());
    let t = std::time::Instant::now();
    let bar = progress::bar(flown.len() as u64, "expert labels");
    let cfg = ExpertConfig::default();
    let corrected: Vec<Option<Corrected>> = flown
        .par_iter()
        .map(|(e, r)| {
            let city = cities.get(&e.env).map(|c| correct(c, e, r, a.label_len, &cfg));
            bar.inc(1);
            city.flatten()
        })
        .collect();
    bar.finish_and_clear();
    let decided: usize = flown.iter().map(|(_, r)| r.actions.len() + 1).sum();
    let episodes: Vec<Corrected> = corrected.into_iter().flatten().collect();
    let stats = Stats::of(&episodes);
    eprintln!(
        "labelled {} of {decided} states in {:.0} s ({} episodes); the policy's action was the expert's in \
         {:.1} %; the expert says Stop in {:.1} %",
        stats.steps,
        t.elapsed().as_secs_f64(),
        episodes.len(),
        100.0 * stats.agreement,
        100.0 * stats.stops
    );
    let set = CorrectedSet { policy: a.policy.clone(), split: a.split.clone(), episodes };
    if let Some(dir) = a.out.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    std::fs::write(&a.out, serde_json::to_vec(&set)?).with_context(|| format!("writing {}", a.out.display()))?;
    println!("{} corrected steps -> {}", stats.steps, a.out.display());
    Ok(())
}
