//! `dreamfly train ...`: the project's own training jobs, each reproducing a file in models/.

use crate::progress;
use anyhow::{Result, anyhow};
use clap::{Args, Subcommand, ValueEnum};
use dreamfly_cloud::memory::router_train::{self, TrainConfig};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Subcommand)]
pub enum TrainCommand {
    /// The memory's router (dual encoder), trained on simulator renders.
    Router(RouterArgs),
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

pub fn run(cmd: TrainCommand) -> Result<()> {
    match cmd {
        TrainCommand::Router(a) => router(a),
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
