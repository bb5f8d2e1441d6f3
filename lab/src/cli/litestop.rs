//! `dreamfly lab train litestop`: LiteStop alone on the frozen policy (paper §3.5), then η
//! chosen on the calibration split by closed-loop flights, best SR, then SPL, then the smaller
//! OSR − SR gap.

use super::preset::Preset;
use crate::flying::{Envelope, cities, fly_episodes, scored, summary};
use crate::sets;
use crate::train::policy::{LiteStopTrainConfig, train_litestop};
use crate::train::text::TrainingText;
use anyhow::{Result, anyhow, bail};
use clap::Args;
use dreamfly_cloud::policy::DreamFlyPlanner;
use dreamfly_cloud::policy::checkpoint::{load_policy, write_json};
use dreamfly_sim::metrics::EndReason;
use dreamfly_sim::progress;
use serde::Serialize;
use std::path::PathBuf;
use std::sync::Arc;

/// The frozen policy, what the head learns from and the thresholds it is calibrated on.
#[derive(Args)]
pub struct LiteStopArgs {
    #[arg(long, value_enum, default_value_t = Preset::Default)]
    preset: Preset,
    /// The frozen policy; LiteStop is written next to it.
    #[arg(long, default_value = "models/policy")]
    model: PathBuf,
    #[arg(long, default_value = "data")]
    data: PathBuf,
    #[arg(long, default_value = "models/router")]
    router: PathBuf,
    /// Where a policy that reads the text encoder finds it.
    #[arg(long, default_value = dreamfly_cloud::text::encoder::DEFAULT_DIR)]
    text_encoder: PathBuf,
    /// Thresholds η tried on the calibration split.
    #[arg(long, value_delimiter = ',', default_value = "0.5,0.65,0.8")]
    thresholds: Vec<f32>,
    #[arg(long, default_value_t = 16)]
    parallel: usize,
    /// Seed of the head's init and of the steps it draws (default: the preset's, 11).
    #[arg(long)]
    seed: Option<u64>,
    /// What LiteStop also learns from; corrected sets hold the states where the policy, not
    /// the expert, would stop.
    #[command(flatten)]
    sets: sets::TrainingSets,
}

#[derive(Debug, Clone, Serialize)]
struct CalibrationRow {
    eta: f32,
    sr: f64,
    spl: f64,
    osr_minus_sr: f64,
    ne: f64,
    litestop_terminations: usize,
    episodes: usize,
}

/// Trains the head next to the policy, then writes the η calibration chose.
pub fn run(a: LiteStopArgs) -> Result<()> {
    let router = Arc::new(sets::router(&a.router)?);
    let vocab = router.vocab().clone();
    let (policy, meta) = load_policy(&a.model, vocab.fingerprint()).map_err(|e| anyhow!("{e}"))?;
    let mut tc = match a.preset {
        Preset::Default => LiteStopTrainConfig::default_preset(),
        Preset::Tiny => LiteStopTrainConfig::tiny_preset(),
    };
    if let Some(seed) = a.seed {
        tc.seed = seed;
    }
    let text = TrainingText::new(&meta.model, &vocab, &a.text_encoder, &a.data)?;
    let cache = sets::training_cache(&a.data, &a.router, &meta.model, &a.sets, &text)?;
    let bar = progress::bar(tc.steps as u64, "litestop");
    let (varmap, _head, mut ls_meta) = train_litestop(&policy, &cache, &tc, &mut |p| {
        bar.set_position(p.step as u64);
        bar.set_message(format!("BCE {:.3}", p.loss));
    })
    .map_err(|e| anyhow!("training LiteStop: {e}"))?;
    bar.finish();
    drop((cache, policy, text));
    varmap.save(a.model.join("litestop.safetensors")).map_err(|e| anyhow!("saving LiteStop: {e}"))?;
    write_json(&a.model.join("litestop.json"), &ls_meta).map_err(|e| anyhow!("{e}"))?;
    // η on the calibration split: closed-loop episodes per candidate threshold.
    let (cal, _) = sets::split(&a.data, "calibration")?;
    let cities = cities(&a.data)?;
    let mut rows = Vec::new();
    for &eta in &a.thresholds {
        if !(0.0..=1.0).contains(&eta) {
            bail!("threshold {eta} is not in [0, 1]");
        }
        let mut p = DreamFlyPlanner::load(&a.model, vocab.clone(), &a.text_encoder).map_err(|e| anyhow!("{e}"))?;
        if let Some((_, t)) = p.litestop.as_mut() {
            *t = eta;
        }
        let res = scored(fly_episodes(
            Arc::new(p),
            router.clone(),
            &cities,
            &cal,
            a.parallel,
            Envelope::On,
            &format!("η = {eta}"),
        )?);
        let s = summary(&res);
        let row = CalibrationRow {
            eta,
            sr: s.sr,
            spl: s.spl,
            osr_minus_sr: s.osr - s.sr,
            ne: s.ne,
            litestop_terminations: res.iter().filter(|r| r.metrics.end == EndReason::LiteStop).count(),
            episodes: res.len(),
        };
        println!(
            "η {:.2}: SR {:.3}  SPL {:.3}  OSR−SR {:.3}  NE {:.2}  N_LS {}/{}",
            row.eta, row.sr, row.spl, row.osr_minus_sr, row.ne, row.litestop_terminations, row.episodes
        );
        rows.push(row);
    }
    // Best SR, then SPL, then the smaller OSR−SR gap (the paper's reading of its table).
    let best = rows
        .iter()
        .max_by(|x, y| {
            x.sr.total_cmp(&y.sr).then(x.spl.total_cmp(&y.spl)).then(y.osr_minus_sr.total_cmp(&x.osr_minus_sr))
        })
        .ok_or_else(|| anyhow!("no threshold given"))?;
    ls_meta.threshold = best.eta;
    ls_meta.calibration = serde_json::to_value(&rows)?;
    write_json(&a.model.join("litestop.json"), &ls_meta).map_err(|e| anyhow!("{e}"))?;
    println!("chose η = {} -> {}", best.eta, a.model.join("litestop.json").display());
    Ok(())
}
