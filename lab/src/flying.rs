//! Closed-loop flying for the lab: episodes in the simulator through the same edge loop the
//! drones run, with the plan service in-process (batched across the episodes in flight,
//! exactly as the cloud batches UAVs). `lab eval`, `lab dagger` and LiteStop's calibration
//! all fly through [`fly_episodes`].

use crate::seq2seq::Seq2SeqPlanner;
use crate::sets;
use crate::text_follower::TextFollower;
use anyhow::{Context, Result, anyhow, bail};
use dreamfly_cloud::memory::DualEncoderRouter;
use dreamfly_cloud::policy::DreamFlyPlanner;
use dreamfly_cloud::serve::baseline::SamplingBaseline;
use dreamfly_cloud::serve::batcher::{BatchConfig, Batcher};
use dreamfly_cloud::serve::seal::SnapshotSeal;
use dreamfly_cloud::serve::service::{DecisionPolicy, PlanService};
use dreamfly_edge::flight::{Failsafe, FlightConfig, FlightReport, Mission, fly};
use dreamfly_edge::sim_vehicle::SimVehicle;
use dreamfly_sim::city::City;
use dreamfly_sim::dataset::{Episode, load_envs};
use dreamfly_sim::instruction_reading::Reading;
use dreamfly_sim::legs::{LegAgreement, agreement};
use dreamfly_sim::metrics::{EpisodeMetrics, Summary};
use dreamfly_sim::progress;
use dreamfly_sim::render::POLICY_RESOLUTION;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Debug, Clone, PartialEq)]
pub enum MethodSpec {
    Random,
    ActionSampling,
    /// The blind reader of the benchmark's instruction grammar, its reading fitted on train.
    TextFollower,
    /// A checkpoint directory (DreamFly, or Seq2Seq if it holds `seq2seq.json`);
    /// `litestop = false` ignores a DreamFly LiteStop head, `temperature` replaces the
    /// checkpoint's sampler temperature.
    Policy {
        dir: PathBuf,
        litestop: bool,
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
                let (mut litestop, mut temperature) = (true, None);
                for f in flags.split(',').filter(|f| !f.is_empty()) {
                    match f.split_once('=') {
                        None if f == "no-litestop" => litestop = false,
                        Some(("temperature", t)) => match t.parse::<f64>() {
                            Ok(t) if t >= 0.0 => temperature = Some(t),
                            _ => return Err(format!("temperature {t:?} in {s:?}: expected a number ≥ 0")),
                        },
                        _ => {
                            return Err(format!(
                                "unknown method flag {f:?} in {s:?} (expected \
                                 DIR[:no-litestop][,temperature=T])"
                            ));
                        }
                    }
                }
                Ok(MethodSpec::Policy { dir: dir.into(), litestop, temperature })
            }
        }
    }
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
    /// Moves the edge's flight envelope refused (not flown; 0 when flown without it).
    #[serde(default)]
    pub vetoes: u32,
}

/// The policy `spec` names; a DreamFly checkpoint that reads the text encoder finds it in
/// `text_encoder`.
pub fn build_policy(
    spec: &MethodSpec,
    router: &DualEncoderRouter,
    text_encoder: &std::path::Path,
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
                .map_err(|e| anyhow!("{e} (train it with `dreamfly lab train seq2seq`)"))?,
        ),
        MethodSpec::Policy { dir, litestop, temperature } => {
            let mut p = DreamFlyPlanner::load(dir, router.vocab().clone(), text_encoder).map_err(|e| {
                anyhow!("{e} (train it with `dreamfly lab train --recipe config/recipes/shipped.toml`)")
            })?;
            if !litestop {
                p.litestop = None;
            }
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

/// Whether evaluation flies with the edge's flight envelope, as the product does, or without
/// it, to measure what the policy alone would hit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Envelope {
    /// Every move checked before it is flown (the edge's default).
    On,
    /// Moves flown as planned; the simulator refuses the ones that collide.
    Off,
}

/// Flies `episodes` closed-loop with `policy`, `parallel` at a time: each episode with its
/// flight report, in the order given.
pub fn fly_episodes(
    policy: Arc<dyn DecisionPolicy>,
    router: Arc<DualEncoderRouter>,
    cities: &BTreeMap<String, Arc<City>>,
    episodes: &[Episode],
    parallel: usize,
    envelope: Envelope,
    label: &str,
) -> Result<Vec<(Episode, FlightReport)>> {
    let dim = router.model().cfg.dim;
    let service = Arc::new(PlanService {
        router,
        memory: sets::memory_config()?,
        policy,
        dim,
        max_steps: FlightConfig::default().max_steps,
        seal: SnapshotSeal::ephemeral("eval")?,
    });
    let batcher = Batcher::spawn(service, BatchConfig { max_batch: parallel.max(1), max_wait_ms: 1.0, workers: 1 });
    // Evaluation measures navigation, not the deadline: a slow CPU must not turn into hovers,
    // and a planner error ends the episode at once (and the run, below) instead of retrying.
    let mut flight =
        FlightConfig { deadline_ms: 120_000, max_misses: 1, failsafe: Failsafe::Land, ..FlightConfig::default() };
    if envelope == Envelope::Off {
        flight.envelope = None;
    }
    let bar = progress::bar(episodes.len() as u64, label);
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
            vetoes: report.vetoes.len() as u32,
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
pub fn cities(data: &Path) -> Result<BTreeMap<String, Arc<City>>> {
    let envs = load_envs(&data.join("envs.json")).map_err(|e| anyhow!("{e}"))?;
    Ok(dreamfly_sim::dataset::cities(&envs).into_iter().map(|(k, c)| (k, Arc::new(c))).collect())
}

#[cfg(test)]
mod tests {
    use super::{MethodSpec, subset};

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
        assert_eq!(spec, MethodSpec::Policy { dir: "models/policy".into(), litestop: false, temperature: Some(0.5) });
        let plain: MethodSpec = "models/policy".parse().unwrap();
        assert!(matches!(plain, MethodSpec::Policy { litestop: true, temperature: None, .. }));
        for bad in ["m:temperature=-1", "m:temperature=hot", "m:fast"] {
            let err = bad.parse::<MethodSpec>().unwrap_err();
            assert!(err.contains(bad), "{err}");
        }
    }
}
