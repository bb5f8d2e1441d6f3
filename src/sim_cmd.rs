//! `dreamfly sim ...`: render a view, draw a map, fly the expert, benchmark the renderer.

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use dreamfly_proto::Pose;
use dreamfly_sim::city::{City, CitySpec, Style};
use dreamfly_sim::dynamics::Limits;
use dreamfly_sim::expert::ExpertConfig;
use dreamfly_sim::instructions;
use dreamfly_sim::map::MapImage;
use dreamfly_sim::render::{Camera, Frame, POLICY_RESOLUTION, render, render_into};
use dreamfly_sim::route::{self, AltitudeClass, DistanceClass, Route};
use rand::{Rng, SeedableRng};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Subcommand)]
pub enum SimCommand {
    /// Render one egocentric frame (RGB, optionally depth and instance ids) to PNG.
    Render(RenderArgs),
    /// Draw a top-down map of a city, with an expert route if asked.
    Map(MapArgs),
    /// Sample a route, fly the expert through the dynamics, write frames, print metrics.
    Fly(FlyArgs),
    /// Renderer frames per second at the policy resolution on one core.
    BenchRender(BenchArgs),
}

#[derive(Args, Clone)]
struct CityArgs {
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// bigcity or smallcity.
    #[arg(long, default_value = "bigcity")]
    style: String,
}

impl CityArgs {
    pub fn city(&self) -> Result<City> {
        let style: Style = self.style.parse()?;
        Ok(City::generate(CitySpec::new(self.seed, style)))
    }
}

#[derive(Args)]
pub struct RenderArgs {
    #[command(flatten)]
    city: CityArgs,
    /// Camera position; defaults to a street crossing near the centre at 30 m.
    #[arg(long)]
    x: Option<f64>,
    #[arg(long)]
    y: Option<f64>,
    #[arg(long, default_value_t = 30.0)]
    z: f64,
    /// Heading in degrees, counter-clockwise from +x.
    #[arg(long, default_value_t = 30.0)]
    yaw: f64,
    /// Camera pitch in degrees (OpenFly: 0, or −45 on high routes).
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pitch: f64,
    #[arg(long, default_value_t = 512)]
    width: u32,
    #[arg(long, default_value_t = 512)]
    height: u32,
    #[arg(long, default_value = "frame.png")]
    out: PathBuf,
    /// Also write depth (grey, near = bright, 0–300 m).
    #[arg(long)]
    depth: Option<PathBuf>,
    /// Also write instance ids (false colour).
    #[arg(long)]
    instances: Option<PathBuf>,
}

#[derive(Args)]
pub struct MapArgs {
    #[command(flatten)]
    city: CityArgs,
    #[arg(long, default_value_t = 768)]
    size: u32,
    #[arg(long, default_value = "map.png")]
    out: PathBuf,
    /// Draw an expert route sampled with this seed.
    #[arg(long)]
    route_seed: Option<u64>,
    /// Instead of --out, write the console's map of this city into DIR (`<world>.png` and
    /// `<world>.json`, its bounds; docs/console.md), with no route drawn.
    #[arg(long, conflicts_with_all = ["out", "route_seed"])]
    console_dir: Option<PathBuf>,
}

#[derive(Args)]
pub struct FlyArgs {
    #[command(flatten)]
    city: CityArgs,
    #[arg(long, default_value_t = 1)]
    route_seed: u64,
    /// short, average or long.
    #[arg(long, default_value = "average")]
    distance: String,
    /// low, medium or high (high flies with the −45° camera).
    #[arg(long, default_value = "medium")]
    altitude: String,
    /// Where frames and the map go.
    #[arg(long, default_value = "out/fly")]
    out_dir: PathBuf,
    #[arg(long, default_value_t = POLICY_RESOLUTION)]
    resolution: u32,
}

#[derive(Args)]
pub struct BenchArgs {
    /// Frames per timed run.
    #[arg(long, default_value_t = 400)]
    frames: usize,
    /// Timed runs; the median is reported.
    #[arg(long, default_value_t = 7)]
    repeats: usize,
    #[arg(long, default_value_t = POLICY_RESOLUTION)]
    resolution: u32,
}

pub fn run(cmd: SimCommand) -> Result<()> {
    match cmd {
        SimCommand::Render(a) => render_cmd(a),
        SimCommand::Map(a) => map_cmd(a),
        SimCommand::Fly(a) => fly_cmd(a),
        SimCommand::BenchRender(a) => bench_render(a),
    }
}

fn save_rgb(path: &Path, rgb: &[u8], w: u32, h: u32) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    image::save_buffer(path, rgb, w, h, image::ExtendedColorType::Rgb8)
        .with_context(|| format!("cannot write {}", path.display()))
}

fn render_cmd(a: RenderArgs) -> Result<()> {
    if a.width == 0 || a.height == 0 || a.width > 4096 || a.height > 4096 {
        bail!("--width/--height must be 1..=4096, got {}x{}", a.width, a.height);
    }
    let city = a.city.city()?;
    let crossing = -city.half_extent + city.block_pitch * ((city.half_extent / city.block_pitch).round());
    let pose = Pose::new(a.x.unwrap_or(crossing), a.y.unwrap_or(crossing), a.z, a.yaw.to_radians());
    if city.occupied(pose.position(), 0.5) {
        bail!("camera at ({:.1}, {:.1}, {:.1}) is inside a building or the ground", pose.x, pose.y, pose.z);
    }
    let f = render(&city, &Camera::new(pose, a.pitch, a.width, a.height));
    save_rgb(&a.out, &f.rgb, a.width, a.height)?;
    if let Some(p) = &a.depth {
        let grey: Vec<u8> = f
            .depth
            .iter()
            .flat_map(|d| {
                let v = (255.0 * (1.0 - (d / 300.0).min(1.0))) as u8;
                [v, v, v]
            })
            .collect();
        save_rgb(p, &grey, a.width, a.height)?;
    }
    if let Some(p) = &a.instances {
        let colours: Vec<u8> = f
            .instance
            .iter()
            .flat_map(|&id| {
                let h = id.wrapping_mul(2_654_435_761);
                [(h >> 24) as u8, (h >> 16) as u8, (h >> 8) as u8]
            })
            .collect();
        save_rgb(p, &colours, a.width, a.height)?;
    }
    println!(
        "wrote {} ({}x{}, {} at ({:.1}, {:.1}, {:.1}), yaw {}°, pitch {}°)",
        a.out.display(),
        a.width,
        a.height,
        city.spec.style,
        pose.x,
        pose.y,
        pose.z,
        a.yaw,
        a.pitch
    );
    Ok(())
}

fn sample_route(
    city: &City,
    route_seed: u64,
    distance: DistanceClass,
    altitude: AltitudeClass,
) -> Result<(Route, rand_chacha::ChaCha8Rng)> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(route_seed);
    for _ in 0..16 {
        let l = &city.landmarks[rng.random_range(0..city.landmarks.len())];
        if let Ok(r) =
            route::sample(city, &Limits::default(), l, distance, altitude, &mut rng, &ExpertConfig::default())
        {
            return Ok((r, rng));
        }
    }
    bail!("no expert route found for seed {route_seed} in 16 tries")
}

fn map_cmd(a: MapArgs) -> Result<()> {
    let city = a.city.city()?;
    let mut map = MapImage::of_city(&city, a.size);
    if let Some(dir) = &a.console_dir {
        let world = dreamfly_sim::splits::env_name(&city.spec);
        map.save_for_console(dir, &world).with_context(|| format!("cannot write the map into {}", dir.display()))?;
        println!("wrote {world}.png and {world}.json into {}", dir.display());
        return Ok(());
    }
    if let Some(seed) = a.route_seed {
        let (r, _) = sample_route(&city, seed, DistanceClass::Long, AltitudeClass::Medium)?;
        map.path(&r.poses.iter().map(|p| p.position()).collect::<Vec<_>>(), [255, 220, 0]);
        map.start_and_goal(r.start().position(), r.goal());
    }
    map.save(&a.out).with_context(|| format!("cannot write {}", a.out.display()))?;
    println!("wrote {}", a.out.display());
    Ok(())
}

/// Flies the expert on one sampled route, open loop through the dynamics.
fn fly_cmd(a: FlyArgs) -> Result<()> {
    let city = a.city.city()?;
    let distance = DistanceClass::from_name(&a.distance)
        .with_context(|| format!("unknown distance class {:?} (short, average, long)", a.distance))?;
    let altitude = AltitudeClass::from_name(&a.altitude)
        .with_context(|| format!("unknown altitude class {:?} (low, medium, high)", a.altitude))?;
    let (route, mut rng) = sample_route(&city, a.route_seed, distance, altitude)?;
    let instruction = instructions::generate(&city, &route, &mut rng);
    let traj = route::fly(&city, &Limits::default(), route.start(), &route.actions, route.goal());
    std::fs::create_dir_all(&a.out_dir).with_context(|| format!("cannot create {}", a.out_dir.display()))?;
    let mut frame = Frame::default();
    for (i, pose) in route.poses.iter().enumerate() {
        render_into(&city, &Camera::new(*pose, route.pitch_deg, a.resolution, a.resolution), &mut frame);
        save_rgb(&a.out_dir.join(format!("{i:03}.png")), &frame.rgb, a.resolution, a.resolution)?;
    }
    let mut map = MapImage::of_city(&city, 768);
    map.path(&route.poses.iter().map(|p| p.position()).collect::<Vec<_>>(), [255, 220, 0]);
    map.start_and_goal(route.start().position(), route.goal());
    map.save(&a.out_dir.join("map.png")).context("cannot write map.png")?;
    let m = traj.metrics();
    let landmark = city
        .landmark_by_instance(route.landmark)
        .map(|l| format!("{} {}", l.color.word(), l.kind.name()))
        .unwrap_or_default();
    println!(
        "city {} seed {}  route {}/{}  goal: {landmark}  {} decisions",
        city.spec.style,
        city.spec.seed,
        altitude.name(),
        distance.name(),
        route.actions.len()
    );
    println!("instruction: {instruction}");
    println!("actions: {}", route.actions.iter().map(|a| a.name()).collect::<Vec<_>>().join(" "));
    println!(
        "expert: NE {:.2} m  success {}  oracle {}  SPL {:.3}  collisions {}",
        m.ne, m.success, m.oracle_success, m.spl, m.collisions
    );
    println!("wrote {} frames and map.png to {}", route.poses.len(), a.out_dir.display());
    Ok(())
}

fn bench_render(a: BenchArgs) -> Result<()> {
    if a.repeats == 0 || a.frames == 0 {
        bail!("--frames and --repeats must be positive");
    }
    // The views the policy sees: poses along expert routes of both styles, level and −45°.
    let mut views: Vec<(City, Vec<Camera>)> = Vec::new();
    for (seed, style) in [(0, Style::BigCity), (100, Style::SmallCity)] {
        let city = City::generate(CitySpec::new(seed, style));
        let mut cams = Vec::new();
        for (k, alt) in AltitudeClass::ALL.into_iter().enumerate() {
            let (r, _) = sample_route(&city, 7 + k as u64, DistanceClass::Average, alt)?;
            cams.extend(r.poses.iter().map(|p| Camera::new(*p, r.pitch_deg, a.resolution, a.resolution)));
        }
        views.push((city, cams));
    }
    let total_views: usize = views.iter().map(|v| v.1.len()).sum();
    let mut frame = Frame::default();
    let mut fps = Vec::with_capacity(a.repeats);
    for _ in 0..a.repeats {
        let t = Instant::now();
        let mut n = 0;
        'outer: loop {
            for (city, cams) in &views {
                for cam in cams {
                    render_into(city, cam, &mut frame);
                    n += 1;
                    if n == a.frames {
                        break 'outer;
                    }
                }
            }
        }
        fps.push(n as f64 / t.elapsed().as_secs_f64());
    }
    fps.sort_by(f64::total_cmp);
    println!(
        "renderer {res}x{res}, one thread, {total_views} route views (bigcity + smallcity, pitch 0 and -45): median {:.0} frames/s (min {:.0}, max {:.0}) over {} runs of {} frames",
        fps[fps.len() / 2],
        fps[0],
        fps[fps.len() - 1],
        a.repeats,
        a.frames,
        res = a.resolution
    );
    Ok(())
}
