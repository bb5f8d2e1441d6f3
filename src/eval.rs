//! `dreamfly eval` and the LiteStop stage of training: closed-loop episodes in the simulator
//! through the same edge loop the drones run, with the plan service in-process (batched
//! across the episodes in flight, exactly as the cloud batches UAVs).

use crate::policy_data;
use anyhow::{Context, Result, anyhow, bail};
use clap::Args;
use dreamfly_cloud::memory::DualEncoderRouter;
use dreamfly_cloud::policy::DreamFlyPlanner;
use dreamfly_cloud::policy::checkpoint::{load_policy, write_json};
use dreamfly_cloud::policy::train::{LiteStopTrainConfig, train_litestop};
use dreamfly_cloud::seq2seq::Seq2SeqPlanner;
use dreamfly_cloud::serve::baseline::SamplingBaseline;
use dreamfly_cloud::serve::batcher::{BatchConfig, Batcher};
use dreamfly_cloud::serve::service::{DecisionPolicy, PlanService};
use dreamfly_cloud::serve::text_follower::TextFollower;
use dreamfly_edge::flight::{Failsafe, FlightConfig, FlightReport, Mission, fly};
use dreamfly_edge::sim_vehicle::SimVehicle;
use dreamfly_sim::city::City;
use dreamfly_sim::dataset::{Episode, load_envs};
use dreamfly_sim::instruction_reading::Reading;
use dreamfly_sim::legs::{Difference, LegAgreement, agreement};
use dreamfly_sim::metrics::{EndReason, EpisodeMetrics, SUCCESS_RADIUS, Summary};
use dreamfly_sim::render::POLICY_RESOLUTION;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// How to build one evaluated method.
#[derive(Debug, Clone, PartialEq)]
pub enum MethodSpec {
    Random,
    ActionSampling,
    /// The blind reader of the benchmark's instruction grammar, its reading fitted on train.
    TextFollower,
    /// A checkpoint directory (DreamFly, or Seq2Seq if it holds `seq2seq.json`);
    /// `litestop = false` ignores a DreamFly LiteStop head, `cached_context` samples with
    /// the prefix-cached attention variant, `temperature` replaces the checkpoint's sampler
    /// temperature.
    Policy {
        dir: PathBuf,
        litestop: bool,
        cached_context: bool,
        temperature: Option<f64>,
    },
}

impl std::str::FromStr for MethodSpec {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "random" => Ok(MethodSpec::Random),
            "action-sampling" => Ok(MethodSpec::ActionSampling),
            "text-follower" => Ok(MethodSpec::TextFollower),
            _ => {
                let (dir, flags) = s.split_once(':').unwrap_or((s, ""));
                let (mut litestop, mut cached_context, mut temperature) = (true, false, None);
                for f in flags.split(',').filter(|f| !f.is_empty()) {
                    match f.split_once('=') {
                        None if f == "no-litestop" => litestop = false,
                        None if f == "cached-context" => cached_context = true,
                        Some(("temperature", t)) => match t.parse::<f64>() {
                            Ok(t) if t >= 0.0 => temperature = Some(t),
                            _ => return Err(format!("temperature {t:?} in {s:?}: expected a number ≥ 0")),
                        },
                        _ => {
                            return Err(format!(
                                "unknown method flag {f:?} in {s:?} (expected \
                                 DIR[:no-litestop][,cached-context][,temperature=T])"
                            ));
                        }
                    }
                }
                Ok(MethodSpec::Policy { dir: dir.into(), litestop, cached_context, temperature })
            }
        }
    }
}

#[derive(Args)]
pub struct EvalArgs {
    /// NAME=SPEC, repeatable; SPEC is `random`, `action-sampling`, `text-follower` (the
    /// benchmark's text-only ceiling), a checkpoint DIR (DreamFly or Seq2Seq), or a DreamFly DIR
    /// with comma-separated flags after a colon: no-litestop, cached-context, temperature=T
    /// (0: the most likely action), e.g. DIR:no-litestop,temperature=0.
    #[arg(long = "method", required = true)]
    methods: Vec<String>,
    #[arg(long, default_value = "data")]
    data: PathBuf,
    #[arg(long, default_value = "models/router")]
    router: PathBuf,
    #[arg(long, value_delimiter = ',', default_value = "test_seen,test_unseen")]
    splits: Vec<String>,
    /// Episodes per split (0 = all), taken evenly across the split.
    #[arg(long, default_value_t = 0)]
    episodes: usize,
    /// Episodes in flight at once (and so the largest policy batch).
    #[arg(long, default_value_t = 16)]
    parallel: usize,
    /// Write per-episode results as JSON here.
    #[arg(long, default_value = "out/eval")]
    out: PathBuf,
    /// Draw the paper's Fig. 4–5 style charts (PNG) into this folder.
    #[arg(long)]
    figures: Option<PathBuf>,
    /// A diagnostic: every episode is flown with the instruction of the episode half the
    /// (subset of the) split away, so a method that reads the text loses what it read.
    #[arg(long)]
    swap_instructions: bool,
}

/// Each episode with the instruction of the one `len / 2` places further on (wrapping).
fn swapped_instructions(episodes: &[Episode]) -> Vec<Episode> {
    let n = episodes.len();
    (0..n)
        .map(|i| Episode { instruction: episodes[(i + n / 2) % n].instruction.clone(), ..episodes[i].clone() })
        .collect()
}

#[derive(Debug, Clone, Serialize)]
pub struct EpisodeResult {
    pub episode: String,
    pub distance_class: String,
    pub start_distance: f64,
    pub metrics: EpisodeMetrics,
    /// How far the flight followed the expert's legs for this episode.
    pub legs: LegAgreement,
    /// The executed actions, as OpenFly's ids.
    pub actions: Vec<dreamfly_proto::Action>,
}

pub fn build_policy(
    spec: &MethodSpec,
    router: &DualEncoderRouter,
    train: &[Episode],
) -> Result<Arc<dyn DecisionPolicy>> {
    Ok(match spec {
        MethodSpec::Random => Arc::new(SamplingBaseline::random(1, 0)),
        MethodSpec::ActionSampling => {
            Arc::new(SamplingBaseline::action_sampling(1, 0, train.iter().flat_map(|e| e.actions.iter())))
        }
        MethodSpec::TextFollower => {
            let reading = Reading::fit(train.iter().map(|e| (e.instruction.as_str(), e.actions.as_slice())));
            eprintln!(
                "text-follower: {} of {} train instructions read into one clause per leg; \
                 the fitted reading sizes {} of {} legs exactly",
                reading.aligned_routes, reading.routes, reading.exact_legs, reading.fitted_legs
            );
            Arc::new(TextFollower { reading, k: 4 })
        }
        MethodSpec::Policy { dir, .. } if Seq2SeqPlanner::is_checkpoint(dir) => Arc::new(
            Seq2SeqPlanner::load(dir, router.vocab().clone())
                .map_err(|e| anyhow!("{e} (train it with `dreamfly train seq2seq`)"))?,
        ),
        MethodSpec::Policy { dir, litestop, cached_context, temperature } => {
            let mut p = DreamFlyPlanner::load(dir, router.vocab().clone())
                .map_err(|e| anyhow!("{e} (train it with `dreamfly train policy`)"))?;
            if !litestop {
                p.litestop = None;
            }
            p.sampler.cached_context |= *cached_context;
            if let Some(t) = temperature {
                p.sampler.temperature = *t;
            }
            Arc::new(p)
        }
    })
}

/// `n` episodes spread evenly over the split (all when n is 0 or at least its length), so a
/// subset still covers every city and class.
pub fn subset<T: Clone>(episodes: Vec<T>, n: usize) -> Vec<T> {
    if n == 0 || n >= episodes.len() {
        return episodes;
    }
    let stride = episodes.len() as f64 / n as f64;
    (0..n).map(|i| episodes[(i as f64 * stride) as usize].clone()).collect()
}

/// Flies `episodes` closed-loop with `policy`, `parallel` at a time: each episode with its
/// flight report, in the order given.
pub fn fly_episodes(
    policy: Arc<dyn DecisionPolicy>,
    router: Arc<DualEncoderRouter>,
    cities: &BTreeMap<String, Arc<City>>,
    episodes: &[Episode],
    parallel: usize,
    label: &str,
) -> Result<Vec<(Episode, FlightReport)>> {
    let dim = router.model().cfg.dim;
    let service = Arc::new(PlanService {
        router,
        memory: policy_data::memory_config()?,
        policy,
        dim,
        max_steps: FlightConfig::default().max_steps,
    });
    let batcher = Batcher::spawn(service, BatchConfig { max_batch: parallel.max(1), max_wait_ms: 1.0, workers: 1 });
    // Evaluation measures navigation, not the deadline: a slow CPU must not turn into hovers,
    // and a planner error ends the episode at once (and the run, below) instead of retrying.
    let flight =
        FlightConfig { deadline_ms: 120_000, max_misses: 1, failsafe: Failsafe::Land, ..FlightConfig::default() };
    let bar = crate::progress::bar(episodes.len() as u64, label);
    let runtime = tokio::runtime::Runtime::new().context("cannot start the async runtime")?;
    let results = runtime.block_on(async {
        let mut set = tokio::task::JoinSet::new();
        let mut out = Vec::with_capacity(episodes.len());
        for (i, e) in episodes.iter().enumerate() {
            let city = cities
                .get(&e.env)
                .cloned()
                .ok_or_else(|| anyhow!("{}: environment {} unknown", e.image_path, e.env))?;
            let (batcher, e, flight) = (batcher.clone(), e.clone(), flight.clone());
            set.spawn(async move {
                let mut vehicle = SimVehicle::new(city, e.start(), e.pitch_deg(), POLICY_RESOLUTION);
                let mission = Mission {
                    uav: format!("eval{i}"),
                    episode: e.image_path.replace('/', "_"),
                    instruction: e.instruction.clone(),
                    goal: None,
                };
                let report =
                    fly(&batcher, &mut vehicle, &mission, &flight, &mut |_: dreamfly_proto::Telemetry| {}).await;
                (i, e, report)
            });
            while set.len() >= parallel.max(1) {
                if let Some(r) = set.join_next().await {
                    out.push(r);
                    bar.inc(1);
                }
            }
        }
        while let Some(r) = set.join_next().await {
            out.push(r);
            bar.inc(1);
        }
        anyhow::Ok(out)
    })?;
    bar.finish_and_clear();
    let mut flown = Vec::with_capacity(results.len());
    for r in results {
        let (i, e, report) = r.context("an episode task failed")?;
        let report = report.with_context(|| e.image_path.clone())?;
        if let Some(f) = report.fallbacks.first() {
            bail!("{}: planner failed at step {}: {}", e.image_path, f.step, f.reason);
        }
        flown.push((i, e, report));
    }
    flown.sort_by_key(|f| f.0);
    Ok(flown.into_iter().map(|(_, e, r)| (e, r)).collect())
}

/// Each flown episode scored with OpenFly's metrics, sorted by episode.
pub fn scored(flown: Vec<(Episode, FlightReport)>) -> Vec<EpisodeResult> {
    let mut rows = Vec::with_capacity(flown.len());
    for (e, report) in flown {
        let m = report.trajectory(e.goal()).metrics();
        rows.push(EpisodeResult {
            episode: e.image_path.clone(),
            distance_class: e.distance.map_or("unknown".into(), |d| format!("{d:?}").to_lowercase()),
            start_distance: dreamfly_proto::pose::distance(e.start().position(), e.goal()),
            metrics: m,
            legs: agreement(&report.actions, &e.actions),
            actions: report.actions,
        });
    }
    rows.sort_by(|a, b| a.episode.cmp(&b.episode));
    rows
}

pub fn summary(rows: &[EpisodeResult]) -> Summary {
    Summary::of(&rows.iter().map(|r| r.metrics).collect::<Vec<_>>())
}

/// A rate as a percentage, "–" for an empty group.
fn pct(x: f64) -> String {
    if x.is_nan() { "–".into() } else { format!("{:.1}%", 100.0 * x) }
}

fn rate(rows: &[&EpisodeResult], f: impl Fn(&EpisodeResult) -> bool) -> f64 {
    if rows.is_empty() { f64::NAN } else { rows.iter().filter(|r| f(r)).count() as f64 / rows.len() as f64 }
}

pub fn cities(data: &Path) -> Result<BTreeMap<String, Arc<City>>> {
    let envs = load_envs(&data.join("envs.json")).map_err(|e| anyhow!("{e}"))?;
    Ok(dreamfly_sim::dataset::cities(&envs).into_iter().map(|(k, c)| (k, Arc::new(c))).collect())
}

pub fn eval(a: EvalArgs) -> Result<()> {
    let router = Arc::new(policy_data::router(&a.router)?);
    let (train, _) = policy_data::split(&a.data, "train")?;
    let cities = cities(&a.data)?;
    let mut methods = Vec::new();
    for m in &a.methods {
        let (name, spec) = m.split_once('=').ok_or_else(|| anyhow!("--method {m:?}: expected NAME=SPEC"))?;
        let spec: MethodSpec = spec.parse().map_err(|e: String| anyhow!("--method {m:?}: {e}"))?;
        methods.push((name.to_string(), spec));
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    let mut table = Vec::new();
    for (name, spec) in &methods {
        let policy = build_policy(spec, &router, &train)?;
        for split in &a.splits {
            let (eps, _) = policy_data::split(&a.data, split)?;
            let eps = subset(eps, a.episodes);
            let eps = if a.swap_instructions { swapped_instructions(&eps) } else { eps };
            let t = std::time::Instant::now();
            let rows = scored(fly_episodes(
                policy.clone(),
                router.clone(),
                &cities,
                &eps,
                a.parallel,
                &format!("{name}/{split}"),
            )?);
            let s = summary(&rows);
            eprintln!("{name:>16} {split:<12} {} ({:.0} s)", s.row(), t.elapsed().as_secs_f64());
            let file = a.out.join(format!("{name}-{split}.json"));
            std::fs::write(&file, serde_json::to_string_pretty(&rows)?)
                .with_context(|| format!("writing {}", file.display()))?;
            table.push((name.clone(), split.clone(), rows));
        }
    }
    print_tables(&table);
    if let Some(dir) = &a.figures {
        figures(&table, dir)?;
    }
    Ok(())
}

const CLASSES: [&str; 3] = ["short", "average", "long"];

fn class_rates(rows: &[EpisodeResult]) -> Vec<f64> {
    CLASSES
        .iter()
        .map(|c| {
            let r: Vec<&EpisodeResult> = rows.iter().filter(|r| r.distance_class == *c).collect();
            rate(&r, |r| r.metrics.success)
        })
        .collect()
}

fn start_split(rows: &[EpisodeResult]) -> Vec<f64> {
    let inside: Vec<&EpisodeResult> = rows.iter().filter(|r| r.start_distance <= SUCCESS_RADIUS).collect();
    let outside: Vec<&EpisodeResult> = rows.iter().filter(|r| r.start_distance > SUCCESS_RADIUS).collect();
    vec![rate(&inside, |r| r.metrics.success), rate(&outside, |r| r.metrics.success)]
}

/// SR by initial-distance class for every method (Fig. 5), and the success of the
/// stochastic baselines split by a start inside / outside the success radius (Fig. 4).
fn figures(table: &[(String, String, Vec<EpisodeResult>)], dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let splits: Vec<&String> = table.iter().map(|t| &t.1).fold(Vec::new(), |mut v, s| {
        if !v.contains(&s) {
            v.push(s);
        }
        v
    });
    for split in splits {
        let of_split: Vec<&(String, String, Vec<EpisodeResult>)> = table.iter().filter(|t| &t.1 == split).collect();
        let series: Vec<(String, Vec<f64>)> = of_split.iter().map(|t| (t.0.clone(), class_rates(&t.2))).collect();
        let groups: Vec<String> = CLASSES.iter().map(|c| format!("{c} routes")).collect();
        crate::plots::grouped_bars(
            &format!("SR by initial distance, {split}"),
            &groups,
            &series,
            &dir.join(format!("sr_by_distance_{split}.png")),
        )?;
        let stochastic: Vec<(String, Vec<f64>)> = of_split
            .iter()
            .filter(|t| t.0.contains("random") || t.0.contains("sampling"))
            .map(|t| (t.0.clone(), start_split(&t.2)))
            .collect();
        if !stochastic.is_empty() {
            let groups = vec!["start within 20 m".to_string(), "start beyond 20 m".to_string()];
            crate::plots::grouped_bars(
                &format!("stochastic baselines' SR by start, {split}"),
                &groups,
                &stochastic,
                &dir.join(format!("baselines_by_start_{split}.png")),
            )?;
        }
    }
    Ok(())
}

fn print_tables(table: &[(String, String, Vec<EpisodeResult>)]) {
    println!(
        "\n| method | split | episodes | NE (m) | SR | OSR | SPL | mean steps | collisions | ended LiteStop/Stop/limit |"
    );
    println!("|---|---|---:|---:|---:|---:|---:|---:|---:|---|");
    for (name, split, rows) in table {
        let s = summary(rows);
        println!(
            "| {name} | {split} | {} | {:.2} | {:.1}% | {:.1}% | {:.1}% | {:.1} | {} | {}/{}/{} |",
            s.episodes,
            s.ne,
            100.0 * s.sr,
            100.0 * s.osr,
            100.0 * s.spl,
            s.mean_steps,
            s.collisions,
            s.ended_by_litestop,
            s.ended_by_action_stop,
            s.ended_by_step_limit
        );
    }
    println!("\n| method | split | SR short | SR average | SR long | SR start ≤ 20 m | SR start > 20 m |");
    println!("|---|---|---:|---:|---:|---:|---:|");
    for (name, split_name, rows) in table {
        let by_class = class_rates(rows);
        let inside = rows.iter().filter(|r| r.start_distance <= SUCCESS_RADIUS).count();
        let split = start_split(rows);
        println!(
            "| {name} | {split_name} | {} | {} | {} | {} (n={inside}) | {} (n={}) |",
            pct(by_class[0]),
            pct(by_class[1]),
            pct(by_class[2]),
            pct(split[0]),
            pct(split[1]),
            rows.len() - inside,
        );
    }
    println!(
        "\n| method | split | first leg the expert's move | expert legs followed before the first \
         difference | first difference: cut short / too long / another move / ended / none |"
    );
    println!("|---|---|---:|---:|---|");
    for (name, split, rows) in table {
        let matched: usize = rows.iter().map(|r| r.legs.matched).sum();
        let expert: usize = rows.iter().map(|r| r.legs.expert).sum();
        let all: Vec<&EpisodeResult> = rows.iter().collect();
        let share = |d: Difference| pct(rate(&all, |r| r.legs.first_difference == d));
        let first_move = rate(&all, |r| {
            r.legs.matched > 0 || matches!(r.legs.first_difference, Difference::Shorter | Difference::Longer)
        });
        println!(
            "| {name} | {split} | {} | {} ({matched} of {expert}) | {} / {} / {} / {} / {} |",
            pct(first_move),
            pct(matched as f64 / expert.max(1) as f64),
            share(Difference::Shorter),
            share(Difference::Longer),
            share(Difference::OtherMove),
            share(Difference::Ended),
            share(Difference::None),
        );
    }
}

#[derive(Args)]
pub struct LiteStopArgs {
    #[arg(long, value_enum, default_value_t = crate::train::Preset::Default)]
    preset: crate::train::Preset,
    /// The frozen policy; LiteStop is written next to it.
    #[arg(long, default_value = "models/policy")]
    model: PathBuf,
    #[arg(long, default_value = "data")]
    data: PathBuf,
    #[arg(long, default_value = "models/router")]
    router: PathBuf,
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
    sets: policy_data::TrainingSets,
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

pub fn litestop(a: LiteStopArgs) -> Result<()> {
    let router = Arc::new(policy_data::router(&a.router)?);
    let vocab = router.vocab().clone();
    let (policy, meta) = load_policy(&a.model, vocab.fingerprint()).map_err(|e| anyhow!("{e}"))?;
    let mut tc = match a.preset {
        crate::train::Preset::Default => LiteStopTrainConfig::default_preset(),
        crate::train::Preset::Tiny => LiteStopTrainConfig::tiny_preset(),
    };
    if let Some(seed) = a.seed {
        tc.seed = seed;
    }
    let cache = policy_data::training_cache(&a.data, &a.router, &meta.model, &a.sets)?;
    let bar = crate::progress::bar(tc.steps as u64, "litestop");
    let (varmap, _head, mut ls_meta) = train_litestop(&policy, &cache, &tc, &mut |p| {
        bar.set_position(p.step as u64);
        bar.set_message(format!("BCE {:.3}", p.loss));
    })
    .map_err(|e| anyhow!("training LiteStop: {e}"))?;
    bar.finish();
    drop((cache, policy));
    varmap.save(a.model.join("litestop.safetensors")).map_err(|e| anyhow!("saving LiteStop: {e}"))?;
    write_json(&a.model.join("litestop.json"), &ls_meta).map_err(|e| anyhow!("{e}"))?;
    // η on the calibration split: closed-loop episodes per candidate threshold.
    let (cal, _) = policy_data::split(&a.data, "calibration")?;
    let cities = cities(&a.data)?;
    let mut rows = Vec::new();
    for &eta in &a.thresholds {
        if !(0.0..=1.0).contains(&eta) {
            bail!("threshold {eta} is not in [0, 1]");
        }
        let mut p = DreamFlyPlanner::load(&a.model, vocab.clone()).map_err(|e| anyhow!("{e}"))?;
        if let Some((_, t)) = p.litestop.as_mut() {
            *t = eta;
        }
        let res = scored(fly_episodes(Arc::new(p), router.clone(), &cities, &cal, a.parallel, &format!("η = {eta}"))?);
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

#[cfg(test)]
mod tests {
    use super::{Episode, MethodSpec, subset, swapped_instructions};

    #[test]
    fn swapped_instructions_move_every_text_half_the_split_on() {
        let episode = |i: usize| Episode {
            env: "e".into(),
            image_path: format!("e/{i}"),
            instruction: format!("text {i}"),
            altitude: None,
            distance: None,
            actions: Vec::new(),
            poses: Vec::new(),
            frames: Vec::new(),
        };
        let eps: Vec<Episode> = (0..5).map(episode).collect();
        let swapped = swapped_instructions(&eps);
        let texts: Vec<&str> = swapped.iter().map(|e| e.instruction.as_str()).collect();
        assert_eq!(texts, ["text 2", "text 3", "text 4", "text 0", "text 1"]);
        assert!(swapped.iter().zip(&eps).all(|(s, e)| s.image_path == e.image_path));
    }

    #[test]
    fn subset_takes_evenly_and_never_repeats() {
        let all: Vec<usize> = (0..10).collect();
        assert_eq!(subset(all.clone(), 0), all);
        assert_eq!(subset(all.clone(), 20), all);
        assert_eq!(subset(all, 5), vec![0, 2, 4, 6, 8]);
        let s = subset((0..2000).collect::<Vec<usize>>(), 64);
        assert_eq!(s.len(), 64);
        assert!(s.windows(2).all(|w| w[0] < w[1]) && *s.last().unwrap() < 2000);
    }

    #[test]
    fn method_flags_parse_and_bad_ones_are_named() {
        let spec: MethodSpec = "models/policy:no-litestop,temperature=0.5".parse().unwrap();
        assert_eq!(
            spec,
            MethodSpec::Policy {
                dir: "models/policy".into(),
                litestop: false,
                cached_context: false,
                temperature: Some(0.5)
            }
        );
        let plain: MethodSpec = "models/policy".parse().unwrap();
        assert!(matches!(plain, MethodSpec::Policy { litestop: true, temperature: None, .. }));
        for bad in ["m:temperature=-1", "m:temperature=hot", "m:fast"] {
            let err = bad.parse::<MethodSpec>().unwrap_err();
            assert!(err.contains(bad), "{err}");
        }
    }
}
