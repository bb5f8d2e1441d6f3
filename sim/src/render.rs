//! Software ray caster: pinhole camera → RGB, depth and instance id per pixel.
//!
//! One primary ray per pixel, walked through the [`Grid`](crate::grid::Grid); Lambert plus
//! hemispheric ambient shading under one sun, procedural façade patterns, distance haze and
//! a sky gradient. No shadows: they would double the ray count for little the policy needs.
//! Depth is the distance along the ray in metres (`f32::INFINITY` for sky).

use crate::city::{City, GROUND_ID, Pattern, Primitive, SKY_ID, Surface};
use crate::geometry::{Ray, Vec3, dot, normalize};
use dreamfly_proto::Pose;

/// The policy's default resolution: 128×128 (square, so the 90° FOV is 90° both ways).
pub const POLICY_RESOLUTION: u32 = 128;
/// OpenFly's horizontal field of view.
pub const HFOV_DEG: f64 = 90.0;
/// Camera pitch OpenFly uses on 'high' routes.
pub const HIGH_PITCH_DEG: f64 = -45.0;
/// Beyond this the world is haze.
const MAX_DIST: f32 = 2000.0;
const HAZE: Vec3 = [0.78, 0.84, 0.91];
const ZENITH: Vec3 = [0.30, 0.50, 0.84];

/// A pinhole camera on the UAV, looking along its yaw, tilted by `pitch_deg` (negative: down).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub pose: Pose,
    pub pitch_deg: f64,
    pub width: u32,
    pub height: u32,
    pub hfov_deg: f64,
}

impl Camera {
    pub fn new(pose: Pose, pitch_deg: f64, width: u32, height: u32) -> Self {
        Camera { pose, pitch_deg, width, height, hfov_deg: HFOV_DEG }
    }
}

/// The camera's ray through each pixel centre, with the basis computed once per frame.
pub struct PixelRays {
    origin: Vec3,
    fwd: Vec3,
    right: Vec3,
    up: Vec3,
    /// tan(hfov/2) across, scaled by the aspect ratio down.
    half_w: f32,
    half_h: f32,
    width: f32,
    height: f32,
}

impl PixelRays {
    pub fn new(camera: &Camera) -> Self {
        let yaw = camera.pose.yaw as f32;
        let pitch = camera.pitch_deg.to_radians() as f32;
        let fwd = [yaw.cos() * pitch.cos(), yaw.sin() * pitch.cos(), pitch.sin()];
        let right = [yaw.sin(), -yaw.cos(), 0.0];
        let up = [
            right[1] * fwd[2] - right[2] * fwd[1],
            right[2] * fwd[0] - right[0] * fwd[2],
            right[0] * fwd[1] - right[1] * fwd[0],
        ];
        let tan = (camera.hfov_deg.to_radians() as f32 * 0.5).tan();
        let (width, height) = (camera.width as f32, camera.height as f32);
        PixelRays {
            origin: [camera.pose.x as f32, camera.pose.y as f32, camera.pose.z as f32],
            fwd,
            right,
            up,
            half_w: tan,
            half_h: tan * height / width,
            width,
            height,
        }
    }

    /// The ray through the centre of pixel (column `i`, row `j`), row 0 at the top.
    #[inline]
    pub fn ray(&self, i: usize, j: usize) -> Ray {
        let sx = (2.0 * (i as f32 + 0.5) / self.width - 1.0) * self.half_w;
        let sy = (1.0 - 2.0 * (j as f32 + 0.5) / self.height) * self.half_h;
        let (f, r, u) = (self.fwd, self.right, self.up);
        let d = normalize([f[0] + sx * r[0] + sy * u[0], f[1] + sx * r[1] + sy * u[1], f[2] + sx * r[2] + sy * u[2]]);
        Ray::new(self.origin, d)
    }
}

/// A rendered frame; all buffers row-major, top row first.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
    pub depth: Vec<f32>,
    pub instance: Vec<u32>,
}

impl Frame {
    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }
}

/// What a ray hit first.
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    pub t: f32,
    pub normal: Vec3,
    /// Index into `city.primitives`, or `None` for the ground.
    pub primitive: Option<u32>,
}

/// Renders a frame.
pub fn render(city: &City, camera: &Camera) -> Frame {
    let mut frame = Frame::default();
    render_into(city, camera, &mut frame);
    frame
}

/// Renders into an existing frame, reusing its buffers (the benchmark's and datagen's path).
pub fn render_into(city: &City, camera: &Camera, frame: &mut Frame) {
    let (w, h) = (camera.width as usize, camera.height as usize);
    frame.width = camera.width;
    frame.height = camera.height;
    frame.rgb.resize(w * h * 3, 0);
    frame.depth.resize(w * h, 0.0);
    frame.instance.resize(w * h, 0);
    let rays = PixelRays::new(camera);
    for j in 0..h {
        for i in 0..w {
            let ray = rays.ray(i, j);
            let k = j * w + i;
            let (color, depth, id) = shade(city, &ray, trace(city, &ray));
            frame.rgb[3 * k] = to_u8(color[0]);
            frame.rgb[3 * k + 1] = to_u8(color[1]);
            frame.rgb[3 * k + 2] = to_u8(color[2]);
            frame.depth[k] = depth;
            frame.instance[k] = id;
        }
    }
}

#[inline]
fn to_u8(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8
}

/// Nearest hit along the ray, or `None` for sky.
pub fn trace(city: &City, ray: &Ray) -> Option<Hit> {
    let g = &city.grid;
    let [ox, oy, oz] = ray.origin;
    let [dx, dy, dz] = ray.dir;
    let t_ground = if dz < 0.0 { -oz / dz } else { f32::INFINITY };
    let mut best_t = t_ground.min(MAX_DIST);
    let mut best: Option<Hit> =
        (t_ground <= MAX_DIST).then_some(Hit { t: t_ground, normal: [0.0, 0.0, 1.0], primitive: None });

    // Clip to the grid's box [origin, end]² × [0, max_top].
    let (lo, hi) = (g.origin, g.end());
    let mut t0 = 0.0f32;
    let mut t1 = best_t;
    for (o, inv) in [(ox, ray.inv[0]), (oy, ray.inv[1])] {
        let (a, b) = ((lo - o) * inv, (hi - o) * inv);
        let (a, b) = if a < b { (a, b) } else { (b, a) };
        if a > t0 {
            t0 = a;
        }
        if b < t1 {
            t1 = b;
        }
    }
    if dz > 0.0 {
        t1 = t1.min((g.max_top - oz) / dz);
    } else if oz > g.max_top {
        if dz == 0.0 {
            return best;
        }
        t0 = t0.max((g.max_top - oz) / dz);
    }
    if t0 >= t1 {
        return best;
    }

    // `as usize` saturates negatives to 0 and truncates, which is floor for the rest.
    let inv_cell = 1.0 / g.cell;
    let cell_of = |v: f32| (((v - g.origin) * inv_cell) as usize).min(g.n - 1);
    let p = ray.at(t0);
    let (mut cx, mut cy) = (cell_of(p[0]), cell_of(p[1]));
    let step = |d: f32| if d > 0.0 { 1isize } else { -1 };
    let (sx, sy) = (step(dx), step(dy));
    let next = |c: usize, o: f32, d: f32| {
        let edge = g.origin + (c as f32 + if d > 0.0 { 1.0 } else { 0.0 }) * g.cell;
        if d == 0.0 { f32::INFINITY } else { (edge - o) / d }
    };
    let mut tmx = next(cx, ox, dx);
    let mut tmy = next(cy, oy, dy);
    let (tdx, tdy) = (g.cell / dx.abs(), g.cell / dy.abs());
    let mut t_enter = t0;
    loop {
        let t_exit = tmx.min(tmy).min(t1);
        let idx = cy * g.n + cx;
        let z_low = (oz + dz * t_enter).min(oz + dz * t_exit);
        if z_low <= g.top[idx] {
            let (ids, shapes) = g.cell_shapes(idx);
            for (&pi, shape) in ids.iter().zip(shapes) {
                if let Some(hit) = shape.intersect(ray, 1e-3, best_t) {
                    best_t = hit.t;
                    best = Some(Hit { t: hit.t, normal: hit.normal, primitive: Some(pi) });
                }
            }
        }
        if best_t <= t_exit || t_exit >= t1 {
            break;
        }
        t_enter = t_exit;
        if tmx < tmy {
            let n = cx as isize + sx;
            if n < 0 || n >= g.n as isize {
                break;
            }
            cx = n as usize;
            tmx += tdx;
        } else {
            let n = cy as isize + sy;
            if n < 0 || n >= g.n as isize {
                break;
            }
            cy = n as usize;
            tmy += tdy;
        }
    }
    best
}

/// Colour, depth and instance id of a traced ray.
pub fn shade(city: &City, ray: &Ray, hit: Option<Hit>) -> (Vec3, f32, u32) {
    let Some(hit) = hit else {
        let k = ray.dir[2].max(0.0).sqrt();
        let sky = [
            HAZE[0] + (ZENITH[0] - HAZE[0]) * k,
            HAZE[1] + (ZENITH[1] - HAZE[1]) * k,
            HAZE[2] + (ZENITH[2] - HAZE[2]) * k,
        ];
        return (sky, f32::INFINITY, SKY_ID);
    };
    let p = ray.at(hit.t);
    let (albedo, id) = match hit.primitive {
        None => (city.ground_color(p[0], p[1]), GROUND_ID),
        Some(i) => {
            let prim = &city.primitives[i as usize];
            (paint(prim, p, hit.normal), prim.instance)
        }
    };
    let n = hit.normal;
    let light = 0.36 + 0.10 * n[2] + 0.62 * dot(n, city.sun).max(0.0);
    let fog = 1.0 - (-hit.t / 900.0).exp();
    let c = |k: usize| albedo[k] * light * (1.0 - fog) + HAZE[k] * fog;
    ([c(0), c(1), c(2)], hit.t, id)
}

/// Fractional part in [0, 1). Truncation, not `floor`: on baseline x86-64 `floorf` is a
/// library call, and this runs several times per pixel.
#[inline]
fn fract(v: f32) -> f32 {
    let f = v - (v as i32) as f32;
    if f < 0.0 { f + 1.0 } else { f }
}

fn paint(prim: &Primitive, p: Vec3, n: Vec3) -> Vec3 {
    let s: &Surface = match prim.top {
        Some(ref top) if n[2] > 0.9 => top,
        _ => &prim.surface,
    };
    let vertical = n[2].abs() < 0.5;
    let u = if n[0].abs() > n[1].abs() { p[1] } else { p[0] };
    let fu = fract(u / s.period[0]);
    let fv = fract(p[2] / s.period[1]);
    let mix = |a: Vec3, b: Vec3, k: f32| [a[0] + (b[0] - a[0]) * k, a[1] + (b[1] - a[1]) * k, a[2] + (b[2] - a[2]) * k];
    match s.pattern {
        Pattern::Plain => s.color,
        Pattern::Windows if vertical && (0.25..0.75).contains(&fu) && (0.35..0.8).contains(&fv) => s.accent,
        Pattern::Bands if vertical && (0.45..0.85).contains(&fv) => s.accent,
        Pattern::Stripes if vertical && fu < 0.5 => mix(s.color, s.accent, 0.5),
        Pattern::Glass if vertical => {
            if fu < 0.08 || fv < 0.08 {
                s.color
            } else {
                mix(s.accent, HAZE, 0.25 * fv)
            }
        }
        Pattern::Banded if fv < 0.5 => s.accent,
        Pattern::Field => {
            let (dx, dy) = (p[0] - s.center[0], p[1] - s.center[1]);
            if dx * dx + dy * dy < s.period[0] * s.period[0] { s.color } else { s.accent }
        }
        _ => s.color,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::city::{CitySpec, Style};

    fn city() -> City {
        City::generate(CitySpec::new(11, Style::BigCity))
    }

    #[test]
    fn looking_up_sees_sky_and_down_sees_ground() {
        let c = city();
        let up = Camera::new(Pose::new(0.0, 0.0, 400.0, 0.0), 60.0, 16, 16);
        let f = render(&c, &up);
        assert!(f.instance.iter().all(|&i| i == SKY_ID));
        assert!(f.depth.iter().all(|d| d.is_infinite()));
        let down = Camera::new(Pose::new(0.0, 0.0, 400.0, 0.0), -89.0, 16, 16);
        let f = render(&c, &down);
        assert!(f.instance.iter().all(|&i| i != SKY_ID));
        assert!(f.depth.iter().all(|d| *d > 150.0 && *d < 700.0), "{:?}", &f.depth[..4]);
    }

    #[test]
    fn depth_matches_a_known_wall() {
        let c = city();
        let b = c.buildings.iter().find(|b| b.height > 30.0).expect("a tall building");
        let [x0, y0, _, y1] = b.footprint;
        let cam = Camera::new(Pose::new(x0 - 5.0, (y0 + y1) / 2.0, 10.0, 0.0), 0.0, 9, 9);
        let f = render(&c, &cam);
        let centre = 4 * 9 + 4;
        assert!((f.depth[centre] - 5.0).abs() < 0.05, "{}", f.depth[centre]);
        assert_eq!(f.instance[centre], b.instance);
    }

    #[test]
    fn grid_walk_agrees_with_brute_force() {
        let c = city();
        let cam = Camera::new(Pose::new(-40.0, 25.0, 30.0, 0.7), -20.0, 24, 24);
        let f = render(&c, &cam);
        let rays = PixelRays::new(&cam);
        // Re-trace a few pixels against every primitive, with no grid.
        for (k, (i, j)) in [(3usize, 5usize), (12, 12), (20, 18), (0, 23)].into_iter().enumerate() {
            let ray = rays.ray(i, j);
            let d = ray.dir;
            let mut best = if d[2] < 0.0 { -30.0 / d[2] } else { f32::INFINITY };
            for p in &c.primitives {
                if let Some(h) = p.shape.intersect(&ray, 1e-3, best) {
                    best = h.t;
                }
            }
            let got = f.depth[j * 24 + i];
            assert!((got - best).abs() < 1e-2 || (got.is_infinite() && best > MAX_DIST), "pixel {k}: {got} vs {best}");
        }
    }
}
