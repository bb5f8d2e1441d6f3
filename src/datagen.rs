//! `dreamfly datagen` writes the benchmark splits; `dreamfly check` validates one and
//! replays its expert actions through the dynamics.

use crate::config;
use anyhow::{Context, Result, anyhow, bail};
use clap::Args;
use dreamfly_proto::Action;
use dreamfly_sim::city::City;
use dreamfly_sim::dataset::{self, Envs};
use dreamfly_sim::dynamics::Limits;
use dreamfly_sim::human;
use dreamfly_sim::language::words;
use dreamfly_sim::metrics::Summary;
use dreamfly_sim::progress;
use dreamfly_sim::route;
use dreamfly_sim::splits::{self, DatagenConfig, SplitData};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Args)]
pub struct DatagenArgs {
    /// Output folder (created).
    #[arg(long, default_value = "data")]
    out: PathBuf,
    /// Split config; the embedded config/datagen.toml when absent.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Only these splits (comma-separated names).
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
    /// Also write every frame as PNG in OpenFly's folder layout.
    #[arg(long)]
    png: bool,
    #[arg(long, default_value_t = dreamfly_sim::render::POLICY_RESOLUTION)]
    resolution: u32,
}

#[derive(Args)]
pub struct CheckArgs {
    /// Dataset folder holding <split>.json (and envs.json for simulator data).
    #[arg(long, default_value = "data")]
    data: PathBuf,
    #[arg(long)]
    split: String,
}

fn write_json<T: serde::Serialize>(path: &Path, v: &T) -> Result<()> {
    let text = serde_json::to_vec_pretty(v)?;
    std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))
}

/// Replays every episode's expert actions and summarises the OpenFly metrics.
fn replay(cities: &BTreeMap<String, City>, episodes: &[dataset::Episode]) -> Result<Summary> {
    let limits = Limits::default();
    let mut ms = Vec::with_capacity(episodes.len());
    for e in episodes {
        let city = cities
            .get(&e.env)
            .with_context(|| format!("{}: environment {} is not in envs.json", e.image_path, e.env))?;
        ms.push(route::fly(city, &limits, e.start(), &e.actions, e.goal()).metrics());
    }
    Ok(Summary::of(&ms))
}

fn action_histogram(episodes: &[dataset::Episode]) -> String {
    let mut counts = [0usize; Action::COUNT];
    for e in episodes {
        for a in &e.actions {
            counts[a.id() as usize] += 1;
        }
    }
    let total: usize = counts.iter().sum();
    Action::ALL
        .iter()
        .map(|a| format!("{} {:.1}%", a.name(), 100.0 * counts[a.id() as usize] as f64 / total.max(1) as f64))
        .collect::<Vec<_>>()
        .join(", ")
}

pub fn run(a: DatagenArgs) -> Result<()> {
    let cfg: DatagenConfig =
        config::load(a.config.as_deref(), config::DATAGEN_DEFAULT, "config/datagen.toml (embedded)")?;
    for name in &a.only {
        if !cfg.split.iter().any(|s| &s.name == name) {
            bail!(
                "--only {name}: no such split; the config has {}",
                cfg.split.iter().map(|s| s.name.as_str()).collect::<Vec<_>>().join(", ")
            );
        }
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    let chosen: Vec<_> = cfg.split.iter().filter(|s| a.only.is_empty() || a.only.contains(&s.name)).collect();
    let mut envs: Envs =
        if a.out.join("envs.json").exists() { dataset::load_envs(&a.out.join("envs.json"))? } else { Envs::new() };
    // Every split written, and where in it each spec's route-style split is (the others share
    // its routes).
    let mut all: Vec<SplitData> = Vec::new();
    let mut route_splits: Vec<usize> = Vec::new();
    for spec in &chosen {
        let t = Instant::now();
        let bar = progress::bar((spec.cities().len() * spec.routes_per_env) as u64, &spec.name);
        let versions = splits::generate(spec, &|| bar.inc(1));
        bar.finish();
        for c in spec.cities() {
            envs.insert(splits::env_name(&c), c);
        }
        for data in &versions {
            let records: Vec<_> = data.episodes.iter().map(dataset::to_record).collect();
            write_json(&a.out.join(format!("{}.json", data.name)), &records)?;
        }
        let Some(data) = versions.first() else { continue };
        let cities: BTreeMap<String, City> =
            spec.cities().into_iter().map(|c| (splits::env_name(&c), City::generate(c))).collect();
        let summary = replay(&cities, &data.episodes)?;
        let decisions: usize = data.episodes.iter().map(|e| e.actions.len()).sum();
        println!(
            "{}: {} routes in {} envs ({} given up, {} sampling attempts), {} decisions (mean {:.1}), {:.1} s",
            spec.name,
            data.episodes.len(),
            spec.cities().len(),
            data.failures,
            data.attempts,
            decisions,
            decisions as f64 / data.episodes.len().max(1) as f64,
            t.elapsed().as_secs_f64()
        );
        println!("  expert replay: {}", summary.row());
        println!("  actions: {}", action_histogram(&data.episodes));
        if versions.len() > 1 {
            let names: Vec<&str> = versions.iter().map(|v| v.name.as_str()).collect();
            println!("  the same routes, worded as: {}", names.join(", "));
        }
        if a.png {
            let bar = progress::bar(data.episodes.len() as u64, "png");
            let mut frames = 0;
            for e in &data.episodes {
                frames += dataset::export_pngs(&cities, std::slice::from_ref(e), &a.out, a.resolution, a.resolution)?;
                bar.inc(1);
            }
            bar.finish();
            println!("  wrote {frames} PNG frames under {}", a.out.display());
        }
        route_splits.push(all.len());
        all.extend(versions);
    }
    write_json(&a.out.join("envs.json"), &envs)?;
    // No two specs share a route: what chooses (calibration, validation) never saw training or
    // test routes, tests are new routes, and a further training split adds only new ones.
    let done: Vec<&SplitData> = route_splits.iter().map(|&i| &all[i]).collect();
    for (i, x) in done.iter().enumerate() {
        for y in &done[i + 1..] {
            let n = splits::overlaps(&x.episodes, &y.episodes);
            if n > 0 {
                bail!("{} and {} share {n} routes; change a route_seed", x.name, y.name);
            }
            println!("{} ∩ {}: 0 shared routes", x.name, y.name);
        }
    }
    let people = human::written().map_err(|e| anyhow!(e))?;
    let needs = human::needs(&people);
    if !people.is_empty() && needs.iter().all(|n| all.iter().any(|s| &s.name == n)) {
        let split = human::split(&people, &all).map_err(|e| anyhow!(e))?;
        let records: Vec<_> = split.episodes.iter().map(dataset::to_record).collect();
        write_json(&a.out.join(format!("{}.json", split.name)), &records)?;
        println!("{}: {} instructions written by hand for routes of {}", split.name, records.len(), needs.join(", "));
        // The generator's own words for the same episodes, when every style's split is here.
        match human::generated_twin(&people, &all) {
            Ok(twin) => {
                let records: Vec<_> = twin.episodes.iter().map(dataset::to_record).collect();
                write_json(&a.out.join(format!("{}.json", twin.name)), &records)?;
                println!("{}: the same {} episodes in the generator's words", twin.name, records.len());
            }
            Err(e) => println!("no {}: {e}", human::TWIN_NAME),
        }
        all.push(split);
    }
    print_vocabulary(&all);
    println!("wrote {} ({} environments)", a.out.display(), envs.len());
    Ok(())
}

/// Per split: distinct words, and the words of it that no training split (`train*`) holds.
fn print_vocabulary(splits: &[SplitData]) {
    let training: BTreeSet<String> = splits
        .iter()
        .filter(|s| s.name.starts_with("train"))
        .flat_map(|s| s.episodes.iter().flat_map(|e| words(&e.instruction).collect::<Vec<_>>()))
        .collect();
    if training.is_empty() {
        return;
    }
    println!("vocabulary ({} distinct words in the training splits):", training.len());
    for s in splits {
        let mut tokens = 0usize;
        let mut unseen_tokens = 0usize;
        let mut distinct = BTreeSet::new();
        for w in s.episodes.iter().flat_map(|e| words(&e.instruction).collect::<Vec<_>>()) {
            tokens += 1;
            unseen_tokens += !training.contains(&w) as usize;
            distinct.insert(w);
        }
        let unseen: Vec<&String> = distinct.iter().filter(|w| !training.contains(*w)).collect();
        println!(
            "  {:<28} {:>5} distinct words, {:>4} not in training ({:.1} % of its words){}",
            s.name,
            distinct.len(),
            unseen.len(),
            100.0 * unseen_tokens as f64 / tokens.max(1) as f64,
            if unseen.is_empty() {
                String::new()
            } else {
                format!(": {}", unseen.iter().take(8).map(|w| w.as_str()).collect::<Vec<_>>().join(", "))
            }
        );
    }
}

pub fn check(a: CheckArgs) -> Result<()> {
    let file = a.data.join(format!("{}.json", a.split));
    let episodes = dataset::load_split(&file)?;
    println!("{}: {} episodes valid", file.display(), episodes.len());
    let envs_file = a.data.join("envs.json");
    if !envs_file.exists() {
        println!("no envs.json: frames come from files; nothing to replay");
        return Ok(());
    }
    let envs = dataset::load_envs(&envs_file)?;
    let cities = dataset::cities(&envs);
    println!("expert replay: {}", replay(&cities, &episodes)?.row());
    Ok(())
}
