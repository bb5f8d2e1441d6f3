//! `dreamfly lab eval`: closed-loop episodes of benchmark splits for each method, OpenFly's
//! metrics, the tables and the paper's Fig. 4–5 style charts.

use crate::flying::{Envelope, EpisodeResult, MethodSpec, build_policy, cities, fly_episodes, scored, subset, summary};
use crate::plots::grouped_bars;
use crate::sets;
use anyhow::{Context, Result, anyhow};
use clap::Args;
use dreamfly_sim::dataset::Episode;
use dreamfly_sim::legs::Difference;
use dreamfly_sim::metrics::SUCCESS_RADIUS;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// What `lab eval` flies, where, and what it writes.
#[derive(Args)]
pub struct EvalArgs {
    /// NAME=SPEC, repeatable; SPEC is `random`, `action-sampling`, `text-follower` (the
    /// benchmark's text-only ceiling), a checkpoint DIR (DreamFly or Seq2Seq), or a DreamFly DIR
    /// with comma-separated flags after a colon: no-litestop, temperature=T
    /// (0: the most likely action), e.g. DIR:no-litestop,temperature=0.
    #[arg(long = "method", required = true)]
    methods: Vec<String>,
    #[arg(long, default_value = "data")]
    data: PathBuf,
    #[arg(long, default_value = "models/router")]
    router: PathBuf,
    /// Where a policy that reads the text encoder finds it.
    #[arg(long, default_value = dreamfly_cloud::text::encoder::DEFAULT_DIR)]
    text_encoder: PathBuf,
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
    /// Fly without the edge's flight envelope (docs/edge-cloud.md), so that every planned move
    /// is flown and the simulator counts the collisions the policy alone would cause.
    #[arg(long)]
    without_envelope: bool,
}

/// Each episode with the instruction of the one `len / 2` places further on (wrapping).
fn swapped_instructions(episodes: &[Episode]) -> Vec<Episode> {
    let n = episodes.len();
    (0..n)
        .map(|i| Episode { instruction: episodes[(i + n / 2) % n].instruction.clone(), ..episodes[i].clone() })
        .collect()
}

fn pct(x: f64) -> String {
    if x.is_nan() { "–".into() } else { format!("{:.1}%", 100.0 * x) }
}

fn rate(rows: &[&EpisodeResult], f: impl Fn(&EpisodeResult) -> bool) -> f64 {
    if rows.is_empty() { f64::NAN } else { rows.iter().filter(|r| f(r)).count() as f64 / rows.len() as f64 }
}

/// Flies every method on every split and prints the tables.
pub fn run(a: EvalArgs) -> Result<()> {
    let router = Arc::new(sets::router(&a.router)?);
    let (train, _) = sets::split(&a.data, "train")?;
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
        let policy = build_policy(spec, &router, &a.text_encoder, &train)?;
        for split in &a.splits {
            let (eps, _) = sets::split(&a.data, split)?;
            let eps = subset(eps, a.episodes);
            let eps = if a.swap_instructions { swapped_instructions(&eps) } else { eps };
            let t = std::time::Instant::now();
            let rows = scored(fly_episodes(
                policy.clone(),
                router.clone(),
                &cities,
                &eps,
                a.parallel,
                if a.without_envelope { Envelope::Off } else { Envelope::On },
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
        grouped_bars(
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
            grouped_bars(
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
        "\n| method | split | episodes | NE (m) | SR | OSR | SPL | collision-free SR | collisions / episode | vetoed moves / episode | mean steps | ended LiteStop/Stop/limit/failsafe |"
    );
    println!("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|");
    for (name, split, rows) in table {
        let s = summary(rows);
        let vetoes = rows.iter().map(|r| r.vetoes as f64).sum::<f64>() / rows.len().max(1) as f64;
        println!(
            "| {name} | {split} | {} | {:.2} | {:.1}% | {:.1}% | {:.1}% | {:.1}% | {:.2} | {vetoes:.2} | {:.1} | {}/{}/{}/{} |",
            s.episodes,
            s.ne,
            100.0 * s.sr,
            100.0 * s.osr,
            100.0 * s.spl,
            100.0 * s.collision_free_sr,
            s.collisions_per_episode(),
            s.mean_steps,
            s.ended_by_litestop,
            s.ended_by_action_stop,
            s.ended_by_step_limit,
            s.ended_by_failsafe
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

#[cfg(test)]
mod tests {
    use super::{Episode, swapped_instructions};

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
}
