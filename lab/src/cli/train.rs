//! `dreamfly lab train ...`: the project's own training jobs, one stage at a time or a whole
//! recipe (`--recipe FILE`, [`crate::recipe`]), each reproducing a checkpoint in models/.

use super::preset::Preset;
use crate::seq2seq::Seq2SeqConfig;
use crate::seq2seq::train::{Seq2SeqTrainConfig, train_seq2seq};
use crate::train::policy::{PolicyTrainConfig, Progress, Start, train_policy};
use crate::train::reader::train_reader;
use crate::train::router::{self as router_train, TrainConfig};
use crate::train::routes::{Route, reader_fit};
use crate::train::text::{TrainingText, with_encoder};
use anyhow::{Result, anyhow};
use clap::{Args, Subcommand};
use dreamfly_cloud::policy::Config;
use dreamfly_cloud::policy::checkpoint::load_policy;
use dreamfly_cloud::policy::model::MemoryReading;
use dreamfly_cloud::text::Vocab;
use dreamfly_cloud::text::encoder::TextEncoder;
use dreamfly_sim::progress;
use indicatif::ProgressBar;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// `lab train`: one stage (a subcommand) or every stage of a recipe file.
#[derive(Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct TrainArgs {
    #[command(subcommand)]
    stage: Option<TrainCommand>,
    #[command(flatten)]
    recipe: crate::recipe::RecipeArgs,
}

/// The training stages, each its own command.
#[derive(Subcommand)]
pub enum TrainCommand {
    /// The memory's router (dual encoder), trained on simulator renders.
    Router(RouterArgs),
    /// The DreamFly policy with L_act on prefix memories of the train split.
    Policy(PolicyArgs),
    /// The policy's text path on whole expert routes, for `policy --init`.
    Reader(ReaderArgs),
    /// LiteStop on the frozen policy, then η on the calibration split.
    Litestop(super::litestop::LiteStopArgs),
    /// The Seq2Seq baseline (GRUs over the instruction and the executed actions).
    Seq2seq(Seq2SeqArgs),
}

/// What every training job on the train split reads.
#[derive(Args)]
pub struct StepArgs {
    #[arg(long, value_enum, default_value_t = Preset::Default)]
    preset: Preset,
    /// Override the preset's optimisation steps.
    #[arg(long)]
    steps: Option<usize>,
    /// Override the preset's seed: the fresh weights' init and the order of the batches.
    #[arg(long)]
    seed: Option<u64>,
    /// Dataset folder (from `dreamfly datagen`).
    #[arg(long, default_value = "data")]
    data: PathBuf,
    #[arg(long, default_value = "models/router")]
    router: PathBuf,
    /// Read instructions through the pretrained text encoder in this directory (frozen; its
    /// outputs are computed once per instruction into `<data>/cache/`) instead of the router's
    /// word vocabulary.
    #[arg(long)]
    text_encoder: Option<PathBuf>,
}

impl StepArgs {
    /// The preset's model config with this command line's text path, and that text path.
    fn text(&self, cfg: Config, vocab: &Vocab) -> Result<(Config, TrainingText)> {
        let Some(dir) = &self.text_encoder else { return Ok((cfg, TrainingText::Vocabulary(vocab.clone()))) };
        let encoder = TextEncoder::load(dir).map_err(|e| anyhow!("{e}"))?;
        Ok((with_encoder(cfg, &encoder), TrainingText::encoder(encoder, &self.data)?))
    }

    /// The command line's --steps and --seed over a preset's.
    fn apply(&self, steps: &mut usize, seed: &mut u64) {
        if let Some(s) = self.steps {
            *steps = s;
        }
        if let Some(s) = self.seed {
            *seed = s;
        }
    }
}

#[derive(Args)]
pub struct Seq2SeqArgs {
    #[command(flatten)]
    on: StepArgs,
    #[arg(long, default_value = "models/seq2seq")]
    out: PathBuf,
}

#[derive(Args)]
pub struct RouterArgs {
    #[arg(long, value_enum, default_value_t = Preset::Default)]
    preset: Preset,
    /// Override the preset's optimisation steps.
    #[arg(long)]
    steps: Option<usize>,
    #[arg(long, default_value = "models/router")]
    out: PathBuf,
}

#[derive(Args)]
pub struct ReaderArgs {
    /// --data's train split is always read; --router gives the vocabulary.
    #[command(flatten)]
    on: StepArgs,
    /// Where the reader is written (a policy's `--init`).
    #[arg(long, default_value = "out/reader")]
    out: PathBuf,
    /// More expert splits of --data (repeatable), e.g. train_more; never one that chooses or tests.
    #[arg(long = "split")]
    splits: Vec<String>,
    /// Route files of other datasets (repeatable), e.g. data-reader/train_big.json from
    /// `dreamfly datagen --config config/datagen-reader.toml --out data-reader`.
    #[arg(long)]
    routes: Vec<PathBuf>,
    /// Continue from the checkpoint in --out (a finished run only reports its fit).
    #[arg(long)]
    resume: bool,
    /// Override the preset's peak learning rate.
    #[arg(long)]
    lr: Option<f64>,
    /// The split of --data whose routes the trained reader is scored on (reported, not chosen by).
    #[arg(long, default_value = "validation")]
    held_out: String,
}

/// The command line's --steps, --seed and --lr over a preset, the rate checked.
fn overrides(tc: &mut PolicyTrainConfig, on: &StepArgs, lr: Option<f64>) -> Result<()> {
    on.apply(&mut tc.steps, &mut tc.seed);
    if let Some(lr) = lr {
        if !(lr > 0.0 && lr.is_finite()) {
            return Err(anyhow!("--lr {lr}: expected a positive number"));
        }
        tc.lr = lr;
    }
    Ok(())
}

#[derive(Args)]
pub struct PolicyArgs {
    #[command(flatten)]
    on: StepArgs,
    #[arg(long, default_value = "models/policy")]
    out: PathBuf,
    /// Action-chunk length K (1 = the "w/o chunk" ablation).
    #[arg(long, default_value_t = 4)]
    k: usize,
    /// Train without the memory adapter (the "w/o memory" ablation).
    #[arg(long)]
    no_memory: bool,
    /// Whole routes per step whose reader loss is added to L_act, drawn from train, the
    /// --split splits and --routes, so the reading from --init is kept.
    #[arg(long, default_value_t = 0)]
    rehearse: usize,
    /// Route files of other datasets that --rehearse also draws from.
    #[arg(long, requires = "rehearse")]
    routes: Vec<PathBuf>,
    /// Continue from the checkpoint in --out.
    #[arg(long, conflicts_with = "init")]
    resume: bool,
    /// Start from this checkpoint's weights (same model config) with a new schedule:
    /// fine-tuning, e.g. with --dagger.
    #[arg(long)]
    init: Option<PathBuf>,
    #[command(flatten)]
    sets: crate::sets::TrainingSets,
    /// Override the preset's peak learning rate.
    #[arg(long)]
    lr: Option<f64>,
}

/// Runs one stage, or the recipe.
pub fn run(a: TrainArgs) -> Result<()> {
    match a.stage {
        Some(stage) => run_stage(stage),
        None => crate::recipe::run(&a.recipe),
    }
}

/// Runs one training stage.
pub fn run_stage(cmd: TrainCommand) -> Result<()> {
    match cmd {
        TrainCommand::Router(a) => router(a),
        TrainCommand::Policy(a) => policy(a),
        TrainCommand::Reader(a) => reader(a),
        TrainCommand::Litestop(a) => super::litestop::run(a),
        TrainCommand::Seq2seq(a) => seq2seq(a),
    }
}

fn seq2seq(a: Seq2SeqArgs) -> Result<()> {
    let router = crate::sets::router(&a.on.router)?;
    let words = router.vocab().len();
    let (cfg, mut tc) = match a.on.preset {
        Preset::Default => (Seq2SeqConfig::default_for_vocab(words), Seq2SeqTrainConfig::default_preset()),
        Preset::Tiny => (Seq2SeqConfig::tiny(words), Seq2SeqTrainConfig::tiny_preset()),
    };
    a.on.apply(&mut tc.steps, &mut tc.seed);
    // The same decision steps as the policy's (frames, router cells, memory rows cached once).
    let sizes = match a.on.preset {
        Preset::Default => Config::default_for_vocab(words),
        Preset::Tiny => Config::tiny(words),
    };
    let cache = crate::sets::step_cache(&a.on.data, "train", &a.on.router, &sizes)?;
    let bar = progress::bar(tc.steps as u64, "seq2seq");
    let meta = train_seq2seq(&cache, &cfg, &tc, router.vocab().fingerprint(), &a.out, &mut smoothed_loss(&bar, "CE"))
        .map_err(|e| anyhow!("training seq2seq: {e}"))?;
    bar.finish();
    crate::plots::loss_curve(&meta.losses, "cross-entropy", &a.out.join("seq2seq_loss.png"))?;
    println!(
        "seq2seq trained to step {} in {:.0} s -> {}\nfinal cross-entropy {:.4}",
        meta.step,
        meta.seconds,
        a.out.display(),
        meta.losses.last().map_or(f32::NAN, |l| l.1)
    );
    Ok(())
}

fn policy(a: PolicyArgs) -> Result<()> {
    let router = crate::sets::router(&a.on.router)?;
    let words = router.vocab().len();
    let (mut model, mut tc) = match a.on.preset {
        Preset::Default => (Config::default_for_vocab(words), PolicyTrainConfig::default_preset()),
        Preset::Tiny => (Config::tiny(words), PolicyTrainConfig::tiny_preset()),
    };
    model.k = a.k;
    if a.no_memory {
        model.memory = MemoryReading::None;
    }
    let (model, text) = a.on.text(model, router.vocab())?;
    overrides(&mut tc, &a.on, a.lr)?;
    model.validate().map_err(|e| anyhow!("policy config: {e}"))?;
    tc.rehearse = a.rehearse;
    let cache = crate::sets::training_cache(&a.on.data, &a.on.router, &model, &a.sets, &text)?;
    let routes = if a.rehearse > 0 {
        load_routes(&route_files(&a.on.data, &a.sets.splits, &a.routes)?, &text, &model)?
    } else {
        Vec::new()
    };
    let start = match (a.resume, a.init) {
        (_, Some(dir)) => Start::From(dir),
        (true, None) => Start::Resume,
        (false, None) => Start::Fresh,
    };
    let objective = if a.rehearse > 0 { "L_act + reader CE" } else { "L_act" };
    let bar = progress::bar(tc.steps as u64, "policy");
    let t = Instant::now();
    let meta = train_policy(
        &cache,
        &routes,
        &model,
        &tc,
        router.vocab().fingerprint(),
        &a.out,
        &start,
        &mut smoothed_loss(&bar, objective),
    )
    .map_err(|e| anyhow!("training the policy: {e}"))?;
    bar.finish();
    crate::plots::loss_curve(&meta.losses, objective, &a.out.join("policy_loss.png"))?;
    println!(
        "policy trained to step {} in {:.0} s ({:.0} s in total) -> {}\nfinal {objective} {:.4}",
        meta.step,
        t.elapsed().as_secs_f64(),
        meta.seconds,
        a.out.display(),
        meta.losses.last().map_or(f32::NAN, |l| l.1)
    );
    Ok(())
}

fn reader(a: ReaderArgs) -> Result<()> {
    let router = crate::sets::router(&a.on.router)?;
    let vocab = router.vocab();
    let (model, mut tc) = match a.on.preset {
        Preset::Default => (Config::default_for_vocab(vocab.len()), PolicyTrainConfig::reader_preset()),
        Preset::Tiny => (Config::tiny(vocab.len()), PolicyTrainConfig::tiny_preset()),
    };
    let (model, text) = a.on.text(model, vocab)?;
    overrides(&mut tc, &a.on, a.lr)?;
    model.validate().map_err(|e| anyhow!("policy config: {e}"))?;
    let files = route_files(&a.on.data, &a.splits, &a.routes)?;
    let routes = load_routes(&files, &text, &model)?;
    let key = crate::sets::files_key(&files)?;
    let start = if a.resume { Start::Resume } else { Start::Fresh };
    let bar = progress::bar(tc.steps as u64, "reader");
    let t = Instant::now();
    let meta =
        train_reader(&model, &tc, &routes, vocab.fingerprint(), &key, &a.out, &start, &mut smoothed_loss(&bar, "CE"))
            .map_err(|e| anyhow!("training the reader: {e}"))?;
    bar.finish();
    crate::plots::loss_curve(&meta.losses, "cross-entropy", &a.out.join("reader_loss.png"))?;
    println!(
        "reader trained to step {} on {} routes in {:.0} s -> {}\nfinal cross-entropy {:.4}",
        meta.step,
        routes.len(),
        t.elapsed().as_secs_f64(),
        a.out.display(),
        meta.losses.last().map_or(f32::NAN, |l| l.1)
    );
    let (trained, _) = load_policy(&a.out, vocab.fingerprint())?;
    let held_out = a.on.data.join(format!("{}.json", a.held_out));
    let episodes = dreamfly_sim::dataset::load_split(&held_out).map_err(|e| anyhow!("{e}"))?;
    let routes =
        Route::from_episodes(&episodes, &text, &model, &held_out.display().to_string()).map_err(|e| anyhow!(e))?;
    let fit = reader_fit(&trained, &routes)?;
    println!(
        "{} ({} routes, {} decisions, teacher-forced): next action right {:.1} %, first action right {:.1} %, NLL {:.3}",
        a.held_out,
        routes.len(),
        fit.decisions,
        100.0 * fit.accuracy,
        100.0 * fit.first_accuracy,
        fit.nll
    );
    Ok(())
}

/// The route files a reader learns from: --data's train split, its further --split splits
/// (never one that chooses or tests), then other datasets' route files; none twice.
fn route_files(data: &Path, splits: &[String], more: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut files = vec![data.join("train.json")];
    for name in splits {
        crate::sets::ensure_training_split(name)?;
        files.push(data.join(format!("{name}.json")));
    }
    files.extend(more.iter().cloned());
    if let Some(f) = crate::sets::first_repeat(&files) {
        return Err(anyhow!("{} is given twice: each set is learned from once", f.display()));
    }
    Ok(files)
}

fn load_routes(files: &[PathBuf], text: &TrainingText, model: &Config) -> Result<Vec<Route>> {
    let mut routes = Vec::new();
    for f in files {
        let episodes = dreamfly_sim::dataset::load_split(f).map_err(|e| anyhow!("{e}"))?;
        let more = Route::from_episodes(&episodes, text, model, &f.display().to_string()).map_err(|e| anyhow!(e))?;
        eprintln!("  {} routes from {}", more.len(), f.display());
        routes.extend(more);
    }
    Ok(routes)
}

/// A training callback that shows the loss (smoothed, it is one noisy batch per step) and the
/// throughput on `bar`.
fn smoothed_loss<'a>(bar: &'a ProgressBar, name: &'a str) -> impl FnMut(Progress) + 'a {
    let mut ema = None::<f32>;
    move |p| {
        let e = ema.map_or(p.loss, |e| 0.98 * e + 0.02 * p.loss);
        ema = Some(e);
        bar.set_position(p.step as u64);
        bar.set_message(format!("{name} {e:.3} {:.0}/s", p.samples_per_s));
    }
}

fn router(a: RouterArgs) -> Result<()> {
    let mut cfg = match a.preset {
        Preset::Default => TrainConfig::default_preset(),
        Preset::Tiny => TrainConfig::tiny_preset(),
    };
    if let Some(s) = a.steps {
        cfg.steps = s;
    }
    let t = Instant::now();
    let bar = progress::bar(cfg.steps as u64, "router");
    let eval = router_train::train(&cfg, &a.out, &mut |p| {
        bar.set_position(p.step as u64);
        bar.set_message(format!("loss {:.4}", p.loss));
    })
    .map_err(|e| anyhow!("training the router: {e}"))?;
    bar.finish();
    println!(
        "router trained in {:.0} s -> {}\nheld-out (smallcity 100, 101), {} frames:\n  landmark phrase -> cell: {} queries, AUC {:.3}, top-1 hit {:.3}\n  whole instruction -> goal cells: {} frames, AUC {:.3}, top-1 hit {:.3}",
        t.elapsed().as_secs_f64(),
        a.out.display(),
        eval.frames,
        eval.queries,
        eval.auc,
        eval.top1,
        eval.instruction_queries,
        eval.instruction_auc,
        eval.instruction_top1
    );
    Ok(())
}
