//! `dreamfly lab fit`: how well policy checkpoints fit the expert on the expert's own states.
//!
//! The open-loop half of "what limits it": a policy that already errs on the expert's states
//! needs more data or fitting (routes, steps, capacity); one that is right there but fails
//! closed-loop needs its own states (DAgger). The numbers come from
//! `crate::fit`.

use crate::fit::{Fit, expert_state_fit};
use crate::flying::subset;
use crate::sets;
use crate::train::data::StepCache;
use crate::train::text::TrainingText;
use anyhow::{Result, anyhow};
use clap::Args;
use dreamfly_cloud::policy::checkpoint::load_policy;
use dreamfly_proto::Action;
use std::path::PathBuf;

#[derive(Args)]
pub struct FitArgs {
    /// Policy checkpoint folders (repeatable).
    #[arg(long = "policy", required = true)]
    policies: Vec<PathBuf>,
    #[arg(long, default_value = "data")]
    data: PathBuf,
    #[arg(long, default_value = "models/router")]
    router: PathBuf,
    /// Where a policy that reads the text encoder finds it.
    #[arg(long, default_value = dreamfly_cloud::text::encoder::DEFAULT_DIR)]
    text_encoder: PathBuf,
    /// Expert splits scored (their step caches are built under <data>/cache when missing).
    #[arg(long, value_delimiter = ',', default_value = "train,calibration")]
    splits: Vec<String>,
    /// Episodes per split (0 = all), taken evenly across the split.
    #[arg(long, default_value_t = 64)]
    episodes: usize,
}

fn print_fit(name: &str, split: &str, f: &Fit) {
    println!(
        "| {name} | {split} | {} | {} | {:.1}% | {:.1}% | {:.3} | {:.1}% | {:.1}% | {:.2}% |",
        f.episodes,
        f.steps,
        100.0 * f.accuracy(),
        100.0 * f.mean_p(),
        f.mean_nll(),
        100.0 * f.all_correct_rate(),
        100.0 * f.mean_prefix_fraction(),
        100.0 * f.mean_replay_p(),
    );
}

fn print_recall(name: &str, split: &str, f: &Fit) {
    let cells: Vec<String> = Action::ALL
        .iter()
        .filter_map(|&a| {
            let (n, r) = f.recall(a);
            (n > 0).then(|| format!("{} {:.0}% ({n})", a.name(), 100.0 * r))
        })
        .collect();
    println!("  {name} / {split}, arg-max recall by expert action: {}", cells.join(", "));
}

pub fn run(a: FitArgs) -> Result<()> {
    if a.splits.iter().any(|s| sets::is_test_split(s)) {
        eprintln!("note: scoring a test split is for reporting only; choose nothing by it");
    }
    let router = sets::router(&a.router)?;
    let fingerprint = router.vocab().fingerprint();
    let models = a
        .policies
        .iter()
        .map(|dir| load_policy(dir, fingerprint).map_err(|e| anyhow!("{e}")))
        .collect::<Result<Vec<_>>>()?;
    let mut rows = Vec::new();
    for split in &a.splits {
        // The train split's cache is gigabytes: load it once for every model that fits it.
        let mut cache: Option<(_, StepCache)> = None;
        for (i, (dir, (model, meta))) in a.policies.iter().zip(&models).enumerate() {
            let sizes = (sets::cache_sizes(&meta.model), meta.model.text.clone());
            let (_, steps) = match cache.take() {
                Some((s, c)) if s == sizes => cache.insert((s, c)),
                _ => {
                    let mut steps = sets::step_cache(&a.data, split, &a.router, &meta.model)?;
                    steps.read_text(&TrainingText::new(&meta.model, router.vocab(), &a.text_encoder, &a.data)?)?;
                    cache.insert((sizes, steps))
                }
            };
            let picked = subset((0..steps.episodes().len()).collect(), a.episodes);
            let fit = expert_state_fit(model, steps, &picked)
                .map_err(|e| anyhow!("scoring {} on {split}: {e}", dir.display()))?;
            rows.push((i, split, fit));
        }
    }
    // Policy by policy, splits in the order given (the sort is stable).
    rows.sort_by_key(|r| r.0);
    println!(
        "| policy | split | episodes | steps | arg-max acc. | mean p(a*) | NLL | routes all right | route before 1st error | P(replay at T=1) |"
    );
    println!("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|");
    let name = |i: usize| a.policies[i].display().to_string();
    for (i, split, f) in &rows {
        print_fit(&name(*i), split, f);
    }
    for (i, split, f) in &rows {
        print_recall(&name(*i), split, f);
    }
    Ok(())
}
