//! `dreamfly train ...`: the project's own training jobs, each reproducing a file in models/.

use crate::progress;
use anyhow::{Result, anyhow};
use clap::{Args, Subcommand, ValueEnum};
use dreamfly_cloud::memory::router_train::{self, TrainConfig};
use dreamfly_cloud::policy::Config;
use dreamfly_cloud::policy::train::{PolicyTrainConfig, Progress, Start, tiny_model, train_policy};
use dreamfly_cloud::seq2seq::Seq2SeqConfig;
use dreamfly_cloud::seq2seq::train::{Seq2SeqTrainConfig, train_seq2seq};
use indicatif::ProgressBar;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Subcommand)]
pub enum TrainCommand {
    /// The memory's router (dual encoder), trained on simulator renders.
    Router(RouterArgs),
    /// The DreamFly policy with L_act on prefix memories of the train split.
    Policy(PolicyArgs),
    /// LiteStop on the frozen policy, then η on the calibration split.
    Litestop(crate::eval::LiteStopArgs),
    /// The Seq2Seq baseline (GRUs over the instruction and the executed actions).
    Seq2seq(Seq2SeqArgs),
}

/// What every training job on the train split's decision steps reads.
#[derive(Args)]
pub struct StepArgs {
    #[arg(long, value_enum, default_value_t = Preset::Default)]
    preset: Preset,
    /// Override the preset's optimisation steps.
    #[arg(long)]
    steps: Option<usize>,
    /// Dataset folder (from `dreamfly datagen`).
    #[arg(long, default_value = "data")]
    data: PathBuf,
    #[arg(long, default_value = "models/router")]
    router: PathBuf,
}

#[derive(Args)]
pub struct Seq2SeqArgs {
    #[command(flatten)]
    on: StepArgs,
    #[arg(long, default_value = "models/seq2seq")]
    out: PathBuf,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum Preset {
    /// The shipped checkpoint.
    Default,
    /// Seconds; for tests.
    Tiny,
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
    /// The context never attends to the action slots, so the prefix cache is exact for the
    /// model (the fast variant; the paper's model is fully bidirectional).
    #[arg(long)]
    context_blind: bool,
    /// Executed actions read after the instruction (0 = none, as in the paper and the shipped
    /// model); a history also anchors the position ids at [ASSIST] (docs/policy.md).
    #[arg(long, default_value_t = 0)]
    history: usize,
    /// Read the history only through the block, without the last action's embedding at [ASSIST].
    #[arg(long)]
    no_last_action: bool,
    /// With a history: keep the instruction's position ids counted from [BOS], so its first
    /// clause is always at the same ids; only the history, [ASSIST] and the slots are anchored.
    #[arg(long, requires = "history")]
    words_from_bos: bool,
    /// Continue from the checkpoint in --out.
    #[arg(long, conflicts_with = "init")]
    resume: bool,
    /// Start from this checkpoint's weights (same model config) with a new schedule:
    /// fine-tuning, e.g. with --dagger.
    #[arg(long)]
    init: Option<PathBuf>,
    #[command(flatten)]
    sets: crate::policy_data::TrainingSets,
    /// Override the preset's peak learning rate.
    #[arg(long)]
    lr: Option<f64>,
}

pub fn run(cmd: TrainCommand) -> Result<()> {
    match cmd {
        TrainCommand::Router(a) => router(a),
        TrainCommand::Policy(a) => policy(a),
        TrainCommand::Litestop(a) => crate::eval::litestop(a),
        TrainCommand::Seq2seq(a) => seq2seq(a),
    }
}

fn seq2seq(a: Seq2SeqArgs) -> Result<()> {
    let router = crate::policy_data::router(&a.on.router)?;
    let words = router.vocab().len();
    let (cfg, mut tc) = match a.on.preset {
        Preset::Default => (Seq2SeqConfig::default_for_vocab(words), Seq2SeqTrainConfig::default_preset()),
        Preset::Tiny => (Seq2SeqConfig::tiny(words), Seq2SeqTrainConfig::tiny_preset()),
    };
    if let Some(s) = a.on.steps {
        tc.steps = s;
    }
    // The same decision steps as the policy's (frames, router cells, memory rows cached once).
    let sizes = match a.on.preset {
        Preset::Default => Config::default_for_vocab(words),
        Preset::Tiny => tiny_model(words),
    };
    let cache = crate::policy_data::step_cache(&a.on.data, "train", &a.on.router, &sizes)?;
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
    let router = crate::policy_data::router(&a.on.router)?;
    let words = router.vocab().len();
    let (mut model, mut tc) = match a.on.preset {
        Preset::Default => (Config::default_for_vocab(words), PolicyTrainConfig::default_preset()),
        Preset::Tiny => (tiny_model(words), PolicyTrainConfig::tiny_preset()),
    };
    model.k = a.k;
    model.memory = !a.no_memory;
    model.context_attends_slots = !a.context_blind;
    model.history = a.history;
    model.slot_anchored_positions = a.history > 0;
    model.last_action_at_assist = a.history > 0 && !a.no_last_action;
    model.words_from_bos = a.history > 0 && a.words_from_bos;
    if let Some(s) = a.on.steps {
        tc.steps = s;
    }
    if let Some(lr) = a.lr {
        if !(lr > 0.0 && lr.is_finite()) {
            return Err(anyhow!("--lr {lr}: expected a positive number"));
        }
        tc.lr = lr;
    }
    model.validate().map_err(|e| anyhow!("policy config: {e}"))?;
    let cache = crate::policy_data::training_cache(&a.on.data, &a.on.router, &model, &a.sets)?;
    let start = match (a.resume, a.init) {
        (_, Some(dir)) => Start::From(dir),
        (true, None) => Start::Resume,
        (false, None) => Start::Fresh,
    };
    let bar = progress::bar(tc.steps as u64, "policy");
    let t = Instant::now();
    let meta = train_policy(
        &cache,
        &model,
        &tc,
        router.vocab().fingerprint(),
        &a.out,
        &start,
        &mut smoothed_loss(&bar, "L_act"),
    )
    .map_err(|e| anyhow!("training the policy: {e}"))?;
    bar.finish();
    crate::plots::loss_curve(&meta.losses, "L_act", &a.out.join("policy_loss.png"))?;
    println!(
        "policy trained to step {} in {:.0} s ({:.0} s in total) -> {}\nfinal L_act {:.4}",
        meta.step,
        t.elapsed().as_secs_f64(),
        meta.seconds,
        a.out.display(),
        meta.losses.last().map_or(f32::NAN, |l| l.1)
    );
    Ok(())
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
