//! `dreamfly lab memory ...`: benchmark, evaluate and draw the causal memory with the shipped router.

use anyhow::{Context, Result, anyhow, bail};
use clap::{Args, Subcommand};
use dreamfly_cloud::memory::router::Router;
use dreamfly_cloud::memory::slots::CROP;
use dreamfly_cloud::memory::{CausalMemory, DualEncoderRouter, EncodedInstruction, MemoryConfig, Observation};
use dreamfly_sim::city::{City, Style};
use dreamfly_sim::dataset::Episode;
use dreamfly_sim::render::{Camera, Frame, POLICY_RESOLUTION, render};
use dreamfly_sim::splits::{self, EnvGroup, SplitSpec};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Subcommand)]
pub enum MemoryCommand {
    /// Router + memory update per observation: median and p99 (run with RAYON_NUM_THREADS=1).
    Bench(MemoryArgs),
    /// On held-out routes: is the goal landmark in a valid slot once it has left the view?
    Eval(MemoryArgs),
    /// Draw the slots over one episode as a PNG.
    Figure(FigureArgs),
}

#[derive(Args)]
pub struct MemoryArgs {
    #[arg(long, default_value = "models/router")]
    router: PathBuf,
    /// Routes per held-out city.
    #[arg(long, default_value_t = 12)]
    routes_per_env: usize,
    /// Memory thresholds; the embedded config/memory.toml when absent.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Tune on training cities (bigcity 1, 2) instead of the held-out ones.
    #[arg(long)]
    tuning: bool,
}

fn memory_config(path: Option<&std::path::Path>) -> Result<MemoryConfig> {
    match path {
        Some(p) => MemoryConfig::load(p),
        None => MemoryConfig::shipped(),
    }
    .map_err(|e| anyhow::anyhow!(e))
}

#[derive(Args)]
pub struct FigureArgs {
    #[arg(long, default_value = "models/router")]
    router: PathBuf,
    #[arg(long, default_value = "docs/img/memory_slots.png")]
    out: PathBuf,
}

pub fn run(cmd: MemoryCommand) -> Result<()> {
    match cmd {
        MemoryCommand::Bench(a) => bench(a),
        MemoryCommand::Eval(a) => eval(a),
        MemoryCommand::Figure(a) => figure(a),
    }
}

/// Held-out routes: new routes in seen cities (test-seen's) and in unseen-style cities; or,
/// for tuning thresholds, routes in two other training cities, so the held-out number stays
/// held out.
fn held_out(routes_per_env: usize, tuning: bool) -> (BTreeMap<String, City>, Vec<Episode>) {
    let envs = if tuning {
        vec![EnvGroup { style: Style::BigCity, seeds: vec![1, 2] }]
    } else {
        vec![
            EnvGroup { style: Style::BigCity, seeds: vec![0, 9] },
            EnvGroup { style: Style::SmallCity, seeds: vec![100, 101] },
        ]
    };
    let spec = SplitSpec {
        name: "memory-eval".into(),
        routes_per_env,
        route_seed: if tuning { 404 } else { 303 },
        envs,
        ..Default::default()
    };
    let cities = spec.cities().into_iter().map(|c| (splits::env_name(&c), City::generate(c))).collect();
    (cities, splits::generate(&spec, &|| {}).remove(0).episodes)
}

fn load_router(path: &std::path::Path) -> Result<DualEncoderRouter> {
    DualEncoderRouter::load(path).map_err(|e| anyhow!("{e} (train it with `dreamfly lab train router`)"))
}

/// Routes one frame and writes it into the memory (no decision reads it here).
fn write(mem: CausalMemory, router: &DualEncoderRouter, instr: &EncodedInstruction, f: &Frame) -> Result<CausalMemory> {
    let routed = router.route(&f.rgb, f.width, f.height, instr)?;
    Ok(mem.decide(&Observation { routed: &routed, rgb: &f.rgb, width: f.width, height: f.height }, |_| ()).1)
}

fn frames(city: &City, e: &Episode) -> Vec<Frame> {
    e.poses
        .iter()
        .map(|p| render(city, &Camera::new(*p, e.pitch_deg(), POLICY_RESOLUTION, POLICY_RESOLUTION)))
        .collect()
}

fn bench(a: MemoryArgs) -> Result<()> {
    let router = load_router(&a.router)?;
    let cfg = memory_config(a.config.as_deref())?;
    let (cities, eps) = held_out(a.routes_per_env.min(4), false);
    let mut times = Vec::new();
    for e in &eps {
        let city = cities.get(&e.env).context("episode city")?;
        let fs = frames(city, e);
        let instr = router.encode_instruction(&e.instruction)?;
        let mut mem = CausalMemory::new(cfg.clone(), router.model().cfg.dim);
        for f in &fs {
            let t = Instant::now();
            mem = write(mem, &router, &instr, f)?;
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    if times.is_empty() {
        bail!("no observations to time");
    }
    times.sort_by(f64::total_cmp);
    let q = |p: f64| times[((times.len() - 1) as f64 * p).round() as usize];
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "all cores".into());
    println!(
        "router + memory update per observation at {res}x{res}, threads {threads}: median {:.3} ms, p99 {:.3} ms, mean {:.3} ms over {} observations ({} routes)",
        q(0.5),
        q(0.99),
        times.iter().sum::<f64>() / times.len() as f64,
        times.len(),
        eps.len(),
        res = POLICY_RESOLUTION
    );
    Ok(())
}

/// Share of the goal landmark's pixels inside a normalised box of a frame.
fn box_share(f: &Frame, bbox: &[f32; 4], instance: u32) -> f64 {
    let (w, h) = (f.width as usize, f.height as usize);
    let (x0, x1) = ((bbox[0] * w as f32) as usize, ((bbox[2] * w as f32) as usize).min(w));
    let (y0, y1) = ((bbox[1] * h as f32) as usize, ((bbox[3] * h as f32) as usize).min(h));
    let total = (x1.saturating_sub(x0) * y1.saturating_sub(y0)).max(1);
    let hits = (y0..y1).flat_map(|y| (x0..x1).map(move |x| y * w + x)).filter(|&k| f.instance[k] == instance).count();
    hits as f64 / total as f64
}

fn visible_share(f: &Frame, instance: u32) -> f64 {
    f.instance.iter().filter(|&&i| i == instance).count() as f64 / f.instance.len() as f64
}

fn eval(a: MemoryArgs) -> Result<()> {
    let router = load_router(&a.router)?;
    let cfg = memory_config(a.config.as_deref())?;
    let (cities, eps) = held_out(a.routes_per_env, a.tuning);
    let (mut eligible, mut kept, mut slots_total, mut slots_on_landmarks) = (0usize, 0usize, 0usize, 0usize);
    for e in &eps {
        let city = cities.get(&e.env).context("episode city")?;
        let fs = frames(city, e);
        let goal = city.nearest_landmark(e.goal()).map(|l| l.instance);
        let instr = router.encode_instruction(&e.instruction)?;
        let mut mem = CausalMemory::new(cfg.clone(), router.model().cfg.dim);
        let mut seen = false;
        let mut judged = false;
        for f in &fs {
            let vis = goal.map_or(0.0, |g| visible_share(f, g));
            if let (Some(g), true, false) = (goal, seen, judged)
                && vis < 0.002
            {
                // The goal has left the view: does M_<t hold it?
                judged = true;
                eligible += 1;
                let held = mem.view().slots().any(|(_, s)| box_share(&fs[s.source_step as usize], &s.bbox, g) >= 0.25);
                kept += held as usize;
            }
            seen |= vis >= 0.01;
            mem = write(mem, &router, &instr, f)?;
        }
        for (_, s) in mem.view().slots() {
            slots_total += 1;
            let src = &fs[s.source_step as usize];
            let on_landmark = city.landmarks.iter().any(|l| box_share(src, &s.bbox, l.instance) >= 0.25);
            slots_on_landmarks += on_landmark as usize;
        }
    }
    println!(
        "{} routes ({}); goal seen then out of view on {eligible}; goal landmark in a valid slot at that moment: {kept}/{eligible} = {:.3}",
        eps.len(),
        if a.tuning { "tuning: bigcity 1, 2" } else { "held out: bigcity 0, 9 new routes; smallcity 100, 101" },
        kept as f64 / eligible.max(1) as f64
    );
    println!(
        "slots at episode end: {slots_total} valid, {:.3} of them anchored on a landmark (≥ 25 % of the anchor box)",
        slots_on_landmarks as f64 / slots_total.max(1) as f64
    );
    Ok(())
}

fn figure(a: FigureArgs) -> Result<()> {
    let router = load_router(&a.router)?;
    let cfg = memory_config(None)?;
    let (cities, eps) = held_out(3, false);
    let e =
        eps.iter().find(|e| e.env.contains("bigcity") && e.actions.len() >= 24).context("no long enough episode")?;
    let city = cities.get(&e.env).context("episode city")?;
    let fs = frames(city, e);
    let instr = router.encode_instruction(&e.instruction)?;
    let mut mem = CausalMemory::new(cfg.clone(), router.model().cfg.dim);
    // Columns: the frame, then 16 slots; one row per decision (M_<t as decision t reads it).
    let cell = 2 * CROP + 4;
    let thumb = cell;
    let (cols, rows) = (16usize, fs.len());
    let (w, h) = (thumb + 8 + cols * cell, rows * cell);
    let mut img = image::RgbImage::from_pixel(w as u32, h as u32, image::Rgb([245, 245, 245]));
    for (t, f) in fs.iter().enumerate() {
        let y0 = t * cell;
        for y in 0..thumb - 4 {
            for x in 0..thumb - 4 {
                let (sx, sy) = (x * f.width as usize / (thumb - 4), y * f.height as usize / (thumb - 4));
                let k = (sy * f.width as usize + sx) * 3;
                img.put_pixel((x + 2) as u32, (y0 + y + 2) as u32, image::Rgb([f.rgb[k], f.rgb[k + 1], f.rgb[k + 2]]));
            }
        }
        for j in 0..cols {
            let x0 = thumb + 8 + j * cell;
            let slot = mem.view().slots().find(|(i, _)| *i == j).map(|(_, s)| s.clone());
            let border = match &slot {
                None => image::Rgb([210, 210, 210]),
                Some(s) if s.prototype.is_some() => image::Rgb([30, 160, 60]),
                Some(_) => image::Rgb([230, 170, 20]),
            };
            for y in 0..cell - 2 {
                for x in 0..cell - 2 {
                    img.put_pixel((x0 + x) as u32, (y0 + y) as u32, border);
                }
            }
            if let Some(s) = slot {
                for y in 0..2 * CROP {
                    for x in 0..2 * CROP {
                        let k = ((y / 2) * CROP + x / 2) * 3;
                        img.put_pixel(
                            (x0 + 1 + x) as u32,
                            (y0 + 1 + y) as u32,
                            image::Rgb([s.crop[k], s.crop[k + 1], s.crop[k + 2]]),
                        );
                    }
                }
            }
        }
        mem = write(mem, &router, &instr, f)?;
    }
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    img.save(&a.out).with_context(|| format!("cannot write {}", a.out.display()))?;
    println!("wrote {} ({} decisions of {}; instruction: {})", a.out.display(), fs.len(), e.image_path, e.instruction);
    Ok(())
}
