//! Top-down map of a city with flown paths, start and goal: for docs, datagen checks and the
//! console. The city is drawn by the same tracer as the camera, with vertical rays.

use crate::city::City;
use crate::geometry::Ray;
use crate::metrics::SUCCESS_RADIUS;
use crate::render::{shade, trace};

/// An RGB8 image, row-major, north (+y) up.
pub struct MapImage {
    pub size: u32,
    pub rgb: Vec<u8>,
    half: f64,
}

impl MapImage {
    /// Draws the city at `size`×`size` pixels.
    pub fn of_city(city: &City, size: u32) -> MapImage {
        let half = city.half_extent + 10.0;
        let mut rgb = vec![0u8; (size * size * 3) as usize];
        let top = city.grid.max_top + 50.0;
        for j in 0..size {
            for i in 0..size {
                let (x, y) = pixel_to_world(half, size, i, j);
                let ray = Ray::new([x as f32, y as f32, top], [0.0, 0.0, -1.0]);
                let (c, _, _) = shade(city, &ray, trace(city, &ray));
                // Haze is for the camera; the map shows true colours.
                let k = ((j * size + i) * 3) as usize;
                for (ch, v) in c.iter().enumerate() {
                    rgb[k + ch] = ((v.clamp(0.0, 1.0) * 1.15).min(1.0) * 255.0) as u8;
                }
            }
        }
        MapImage { size, rgb, half }
    }

    fn to_pixel(&self, x: f64, y: f64) -> (f64, f64) {
        let s = self.size as f64;
        ((x + self.half) / (2.0 * self.half) * s, (self.half - y) / (2.0 * self.half) * s)
    }

    fn dot(&mut self, px: f64, py: f64, r: f64, color: [u8; 3]) {
        let (x0, x1) = ((px - r).floor().max(0.0) as i64, (px + r).ceil() as i64);
        let (y0, y1) = ((py - r).floor().max(0.0) as i64, (py + r).ceil() as i64);
        for y in y0..=y1.min(self.size as i64 - 1) {
            for x in x0..=x1.min(self.size as i64 - 1) {
                if ((x as f64 - px).powi(2) + (y as f64 - py).powi(2)) <= r * r {
                    let k = ((y as u32 * self.size + x as u32) * 3) as usize;
                    self.rgb[k..k + 3].copy_from_slice(&color);
                }
            }
        }
    }

    /// A polyline through world positions.
    pub fn path(&mut self, points: &[[f64; 3]], color: [u8; 3]) {
        for w in points.windows(2) {
            let (a, b) = (self.to_pixel(w[0][0], w[0][1]), self.to_pixel(w[1][0], w[1][1]));
            let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
            for s in 0..=n {
                let t = s as f64 / n as f64;
                self.dot(a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t, 1.5, color);
            }
        }
    }

    /// The start as a filled dot, the goal with its 20 m success circle.
    pub fn start_and_goal(&mut self, start: [f64; 3], goal: [f64; 3]) {
        let (sx, sy) = self.to_pixel(start[0], start[1]);
        self.dot(sx, sy, 5.0, [20, 200, 60]);
        let (gx, gy) = self.to_pixel(goal[0], goal[1]);
        let r = SUCCESS_RADIUS / (2.0 * self.half) * self.size as f64;
        for k in 0..180 {
            let a = k as f64 / 180.0 * std::f64::consts::TAU;
            self.dot(gx + r * a.cos(), gy + r * a.sin(), 1.2, [230, 30, 30]);
        }
        self.dot(gx, gy, 4.0, [230, 30, 30]);
    }

    pub fn save(&self, path: &std::path::Path) -> Result<(), image::ImageError> {
        image::save_buffer(path, &self.rgb, self.size, self.size, image::ExtendedColorType::Rgb8)
    }

    /// The world rectangle the image covers, `[x_min, x_max, y_min, y_max]` metres.
    pub fn bounds(&self) -> [f64; 4] {
        [-self.half, self.half, -self.half, self.half]
    }

    /// Writes `<dir>/<world>.png` and, beside it, `<world>.json` with [`MapImage::bounds`]
    /// (`{"x_min": .., "x_max": .., "y_min": .., "y_max": ..}`): the console's map of `world`
    /// (docs/console.md, "Maps").
    pub fn save_for_console(&self, dir: &std::path::Path, world: &str) -> std::io::Result<()> {
        std::fs::create_dir_all(dir)?;
        self.save(&dir.join(format!("{world}.png"))).map_err(std::io::Error::other)?;
        let [x_min, x_max, y_min, y_max] = self.bounds();
        let json = serde_json::json!({ "x_min": x_min, "x_max": x_max, "y_min": y_min, "y_max": y_max });
        std::fs::write(dir.join(format!("{world}.json")), json.to_string())
    }
}

fn pixel_to_world(half: f64, size: u32, i: u32, j: u32) -> (f64, f64) {
    let s = size as f64;
    ((i as f64 + 0.5) / s * 2.0 * half - half, half - (j as f64 + 0.5) / s * 2.0 * half)
}
