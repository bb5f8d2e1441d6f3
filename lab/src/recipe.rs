//! Recipes: a shipped checkpoint's whole training as a file.
//!
//! A recipe (`config/recipes/<name>.toml`) lists the stages that built a checkpoint — the
//! reader, the policy's fine-tune and its resumes, the sampler's temperature, LiteStop, DAgger
//! — with every setting each stage was run with. `dreamfly lab train --recipe FILE` runs them
//! in order. Each stage is run as the `dreamfly lab …` command line it stands for, parsed by
//! the same argument parser and run by the same function, so a recipe and its commands typed
//! by hand train the same bits (tests/recipe.rs checks it); the runner prints each command
//! before it runs it. The finished checkpoint's JSON names the recipe it was built from.

use crate::cli::LabCommand;
use crate::seq2seq::train::Seq2SeqMeta;
use anyhow::{Context, Result, anyhow, bail};
use clap::{Args, Parser};
use dreamfly_cloud::memory::router::RouterMeta;
use dreamfly_cloud::policy::checkpoint::{LiteStopMeta, PolicyMeta, write_json};
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// `lab train --recipe FILE`, and what makes a short run of it.
#[derive(Args)]
pub struct RecipeArgs {
    /// The recipe file, e.g. config/recipes/shipped.toml.
    #[arg(long)]
    recipe: Option<PathBuf>,
    /// Build into this directory instead of the recipe's `out` (e.g. to keep models/ as it is).
    #[arg(long, requires = "recipe")]
    out: Option<PathBuf>,
    /// The model sizes and optimiser defaults every stage starts from: `default` (the shipped
    /// sizes) or `tiny` (seconds; with --shorten, for tests).
    #[arg(long, default_value = "default", requires = "recipe")]
    preset: String,
    /// Divide every stage's optimisation steps and flown episodes by this (rounded up): a
    /// short run of the same stages, for tests.
    #[arg(long, default_value_t = 1, requires = "recipe")]
    shorten: usize,
}

/// A recipe file.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Recipe {
    /// What the recipe builds, in a sentence (printed when it starts).
    pub about: String,
    /// The checkpoint directory the policy stages write and the later stages read.
    pub out: PathBuf,
    /// The dataset folder, from `dreamfly datagen`.
    pub data: PathBuf,
    /// The router checkpoint whose vocabulary and cells the stages read.
    pub router: PathBuf,
    /// The pretrained text encoder the reader and policy stages read instructions through;
    /// without it they read the router's word vocabulary.
    #[serde(default)]
    pub text_encoder: Option<PathBuf>,
    /// The stages, in order.
    pub stage: Vec<Stage>,
}

/// One stage of a recipe.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Stage {
    /// `lab train router`: the memory's dual-encoder router, into the recipe's `out`.
    Router {
        /// Optimisation steps (absent: the preset's).
        steps: Option<usize>,
    },
    /// `lab train reader`: the policy's text path on whole expert routes, written to `out`.
    Reader {
        /// Where the reader checkpoint is written (a later stage's `init`).
        out: PathBuf,
        /// Further expert splits of the dataset learned from beside train.
        #[serde(default)]
        splits: Vec<String>,
        /// Route files of other datasets.
        #[serde(default)]
        routes: Vec<PathBuf>,
        /// Optimisation steps.
        steps: usize,
    },
    /// `lab train policy`: the policy with L_act into the recipe's `out`.
    Policy {
        /// Start from this checkpoint's weights (a new schedule from step 0).
        init: Option<PathBuf>,
        /// Continue the checkpoint in `out` to `steps`.
        #[serde(default)]
        resume: bool,
        /// Further expert splits learned from beside train.
        #[serde(default)]
        splits: Vec<String>,
        /// Corrected sets from a DAgger stage learned from beside train.
        #[serde(default)]
        dagger: Vec<PathBuf>,
        /// Whole routes per step whose reader loss is added to L_act.
        #[serde(default)]
        rehearse: usize,
        /// The route files rehearsal draws from beside the train split.
        #[serde(default)]
        routes: Vec<PathBuf>,
        /// Optimisation steps (the schedule's length; a resume continues to it).
        steps: usize,
        /// Peak learning rate.
        lr: Option<f64>,
        /// Action-chunk length K (absent: 4).
        k: Option<usize>,
        /// Without the memory adapter (the "w/o memory" ablation).
        #[serde(default)]
        no_memory: bool,
    },
    /// The temperature the checkpoint's sampler draws at, written into its policy.json.
    Sampler {
        /// Softmax temperature of the revealed tokens (0: the most likely action).
        temperature: f64,
    },
    /// `lab train litestop`: LiteStop on the frozen policy in `out`, η on calibration.
    Litestop {
        /// Corrected sets it also learns from.
        #[serde(default)]
        dagger: Vec<PathBuf>,
        /// The head's seed (absent: the preset's).
        seed: Option<u64>,
    },
    /// `lab dagger`: the policy in `out` flies training episodes; the expert labels its states.
    Dagger {
        /// Where the corrected set is written (a later stage's `dagger`).
        out: PathBuf,
        /// Episodes flown, evenly across the train split.
        episodes: usize,
    },
    /// `lab train seq2seq`: the Seq2Seq baseline into the recipe's `out`.
    Seq2seq {
        /// Optimisation steps (absent: the preset's).
        steps: Option<usize>,
    },
}

impl Recipe {
    /// Reads and checks a recipe; errors name the file, the key and the reason.
    pub fn load(file: &Path) -> Result<Recipe> {
        let text = std::fs::read_to_string(file).with_context(|| format!("cannot read recipe {}", file.display()))?;
        let recipe: Recipe = toml::from_str(&text).map_err(|e| anyhow!("{}: {e}", file.display()))?;
        if recipe.stage.is_empty() {
            bail!("{}: no [[stage]]", file.display());
        }
        Ok(recipe)
    }

    /// Every stage as the `dreamfly lab …` arguments it stands for (after `dreamfly lab`).
    pub fn commands(&self, preset: &str, shorten: usize) -> Result<Vec<Vec<String>>> {
        if shorten == 0 {
            bail!("--shorten 0: expected at least 1");
        }
        let short = |n: usize| n.div_ceil(shorten).to_string();
        let path = |p: &Path| p.display().to_string();
        let (out, data, router) = (path(&self.out), path(&self.data), path(&self.router));
        let on = |cmd: &[&str]| -> Vec<String> {
            let mut v: Vec<String> = cmd.iter().map(|s| s.to_string()).collect();
            v.extend(["--preset", preset, "--data", &data, "--router", &router].map(String::from));
            v
        };
        let text: Vec<String> = match &self.text_encoder {
            Some(dir) => vec!["--text-encoder".into(), path(dir)],
            None => Vec::new(),
        };
        let mut all = Vec::with_capacity(self.stage.len());
        for stage in &self.stage {
            let args = match stage {
                Stage::Router { steps } => {
                    // The router trains on renders of its own cities: no dataset, no router.
                    let mut v: Vec<String> =
                        ["train", "router", "--preset", preset, "--out", &out].into_iter().map(String::from).collect();
                    if let Some(s) = steps {
                        v.extend(["--steps".into(), short(*s)]);
                    }
                    v
                }
                Stage::Reader { out, splits, routes, steps } => {
                    let mut v = on(&["train", "reader"]);
                    v.extend(["--out".into(), path(out), "--steps".into(), short(*steps)]);
                    repeat(&mut v, "--split", splits.iter().cloned());
                    repeat(&mut v, "--routes", routes.iter().map(|r| path(r)));
                    v.extend(text.iter().cloned());
                    v
                }
                Stage::Policy { init, resume, splits, dagger, rehearse, routes, steps, lr, k, no_memory } => {
                    let mut v = on(&["train", "policy"]);
                    v.extend(["--out".into(), out.clone(), "--steps".into(), short(*steps)]);
                    if let Some(init) = init {
                        v.extend(["--init".into(), path(init)]);
                    }
                    if *resume {
                        v.push("--resume".into());
                    }
                    repeat(&mut v, "--split", splits.iter().cloned());
                    repeat(&mut v, "--dagger", dagger.iter().map(|d| path(d)));
                    if *rehearse > 0 {
                        v.extend(["--rehearse".into(), rehearse.to_string()]);
                    }
                    repeat(&mut v, "--routes", routes.iter().map(|r| path(r)));
                    if let Some(lr) = lr {
                        v.extend(["--lr".into(), lr.to_string()]);
                    }
                    if let Some(k) = k {
                        v.extend(["--k".into(), k.to_string()]);
                    }
                    if *no_memory {
                        v.push("--no-memory".into());
                    }
                    v.extend(text.iter().cloned());
                    v
                }
                Stage::Sampler { temperature } => {
                    vec![
                        "sampler".into(),
                        "--model".into(),
                        out.clone(),
                        "--temperature".into(),
                        temperature.to_string(),
                    ]
                }
                Stage::Litestop { dagger, seed } => {
                    let mut v = on(&["train", "litestop"]);
                    v.extend(["--model".into(), out.clone()]);
                    repeat(&mut v, "--dagger", dagger.iter().map(|d| path(d)));
                    if let Some(seed) = seed {
                        v.extend(["--seed".into(), seed.to_string()]);
                    }
                    v.extend(text.iter().cloned());
                    v
                }
                Stage::Dagger { out: file, episodes } => {
                    // The dagger job has no preset: it flies the checkpoint as it is.
                    let mut v: Vec<String> = ["dagger", "--data", &data, "--router", &router, "--policy", &out]
                        .into_iter()
                        .map(String::from)
                        .collect();
                    v.extend(["--episodes".into(), short(*episodes), "--out".into(), path(file)]);
                    v.extend(text.iter().cloned());
                    v
                }
                Stage::Seq2seq { steps } => {
                    let mut v = on(&["train", "seq2seq"]);
                    v.extend(["--out".into(), out.clone()]);
                    if let Some(s) = steps {
                        v.extend(["--steps".into(), short(*s)]);
                    }
                    v
                }
            };
            all.push(args);
        }
        Ok(all)
    }
}

fn repeat(v: &mut Vec<String>, flag: &str, values: impl Iterator<Item = String>) {
    for value in values {
        v.push(flag.into());
        v.push(value);
    }
}

/// `dreamfly lab <args>` parsed as the command line would be.
#[derive(Parser)]
#[command(name = "dreamfly lab", no_binary_name = true)]
struct Lab {
    #[command(subcommand)]
    command: LabCommand,
}

/// Runs every stage of the recipe, then records the recipe in the checkpoint's JSON.
pub fn run(a: &RecipeArgs) -> Result<()> {
    let Some(file) = &a.recipe else {
        bail!("lab train: name a stage (router, reader, policy, litestop, seq2seq) or --recipe FILE");
    };
    let mut recipe = Recipe::load(file)?;
    if let Some(out) = &a.out {
        recipe.out = out.clone();
    }
    let commands = recipe.commands(&a.preset, a.shorten)?;
    println!("recipe {}: {}", file.display(), recipe.about);
    for (i, args) in commands.iter().enumerate() {
        println!("stage {}/{}: dreamfly lab {}", i + 1, commands.len(), args.join(" "));
        let lab = Lab::try_parse_from(args).map_err(|e| anyhow!("{}: stage {}: {e}", file.display(), i + 1))?;
        crate::cli::run(lab.command).with_context(|| format!("{}: stage {}", file.display(), i + 1))?;
    }
    record(&recipe.out, file)?;
    println!("recipe {} done -> {}", file.display(), recipe.out.display());
    Ok(())
}

/// Names the recipe in the JSON of every checkpoint file the recipe's `out` holds.
fn record(dir: &Path, recipe: &Path) -> Result<()> {
    let name = Some(recipe.display().to_string());
    stamp::<PolicyMeta>(&dir.join("policy.json"), |m| m.recipe = name.clone())?;
    stamp::<LiteStopMeta>(&dir.join("litestop.json"), |m| m.recipe = name.clone())?;
    stamp::<RouterMeta>(&dir.join("router.json"), |m| m.recipe = name.clone())?;
    stamp::<Seq2SeqMeta>(&dir.join("seq2seq.json"), |m| m.recipe = name.clone())
}

/// Rewrites the JSON `file`, if there is one, with `edit` applied.
fn stamp<T: serde::Serialize + serde::de::DeserializeOwned>(file: &Path, edit: impl FnOnce(&mut T)) -> Result<()> {
    if !file.exists() {
        return Ok(());
    }
    let mut meta: T = read(file)?;
    edit(&mut meta);
    write_json(file, &meta).map_err(|e| anyhow!("{e}"))
}

/// A checkpoint JSON file, its errors naming the file.
pub fn read<T: serde::de::DeserializeOwned>(file: &Path) -> Result<T> {
    let text = std::fs::read_to_string(file).with_context(|| format!("cannot read {}", file.display()))?;
    serde_json::from_str(&text).map_err(|e| anyhow!("{}: {e}", file.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_shipped_recipe_parses_and_expands_to_commands_the_lab_parses() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/recipes");
        let mut seen = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let file = entry.unwrap().path();
            let recipe = Recipe::load(&file).unwrap();
            for args in recipe.commands("default", 1).unwrap() {
                let parsed = Lab::try_parse_from(&args);
                assert!(parsed.is_ok(), "{}: {args:?}: {:?}", file.display(), parsed.err());
            }
            seen += 1;
        }
        assert!(seen >= 1, "no recipes in {}", dir.display());
    }

    #[test]
    fn a_short_run_divides_steps_and_episodes_and_bad_recipes_are_named() {
        let text = r#"
            about = "test"
            out = "o"
            data = "d"
            router = "r"
            [[stage]]
            kind = "policy"
            steps = 801
            lr = 5e-4
            [[stage]]
            kind = "dagger"
            out = "d/dg.json"
            episodes = 1000
        "#;
        let recipe: Recipe = toml::from_str(text).unwrap();
        let c = recipe.commands("tiny", 200).unwrap();
        let policy = c[0].join(" ");
        assert!(policy.starts_with("train policy --preset tiny --data d --router r --out o --steps 5"), "{policy}");
        assert!(policy.ends_with("--lr 0.0005"), "{policy}");
        assert_eq!(c[1].join(" "), "dagger --data d --router r --policy o --episodes 5 --out d/dg.json");
        assert!(recipe.commands("tiny", 0).is_err());
        let bad = text.replace("episodes = 1000", "episodes = 1000\nflown = 3");
        let err = toml::from_str::<Recipe>(&bad).unwrap_err().to_string();
        assert!(err.contains("flown"), "{err}");
    }
}
