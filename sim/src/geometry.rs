//! Solid primitives the city is built of, with ray intersection and point containment.
//!
//! Everything is axis-aligned or vertical (boxes, vertical cylinders and cones, spheres): the
//! intersections stay analytic and cheap, which is what lets the renderer reach its frame rate
//! in software. Rendering uses f32; poses and dynamics use f64 and convert at the call.

use serde::{Deserialize, Serialize};

pub type Vec3 = [f32; 3];

#[inline]
pub fn dot(a: Vec3, b: Vec3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline]
pub fn normalize(a: Vec3) -> Vec3 {
    let l = dot(a, a).sqrt();
    [a[0] / l, a[1] / l, a[2] / l]
}

#[inline]
pub fn add_scaled(a: Vec3, b: Vec3, s: f32) -> Vec3 {
    [a[0] + b[0] * s, a[1] + b[1] * s, a[2] + b[2] * s]
}

/// A ray with its direction's reciprocal cached for slab tests.
#[derive(Debug, Clone, Copy)]
pub struct Ray {
    pub origin: Vec3,
    pub dir: Vec3,
    pub inv: Vec3,
}

impl Ray {
    pub fn new(origin: Vec3, dir: Vec3) -> Self {
        Ray { origin, dir, inv: [1.0 / dir[0], 1.0 / dir[1], 1.0 / dir[2]] }
    }

    #[inline]
    pub fn at(&self, t: f32) -> Vec3 {
        add_scaled(self.origin, self.dir, t)
    }
}

/// A solid. Cylinders and cones are vertical; a cone's apex is at `z1`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "shape", rename_all = "snake_case")]
pub enum Shape {
    Box { min: Vec3, max: Vec3 },
    Cylinder { cx: f32, cy: f32, r: f32, z0: f32, z1: f32 },
    Cone { cx: f32, cy: f32, r: f32, z0: f32, z1: f32 },
    Sphere { c: Vec3, r: f32 },
}

/// Where a ray enters a solid.
#[derive(Debug, Clone, Copy)]
pub struct Intersection {
    pub t: f32,
    pub normal: Vec3,
}

impl Shape {
    /// Footprint bounds `[xmin, ymin, xmax, ymax]` and top height.
    pub fn bounds(&self) -> ([f32; 4], f32) {
        match *self {
            Shape::Box { min, max } => ([min[0], min[1], max[0], max[1]], max[2]),
            Shape::Cylinder { cx, cy, r, z1, .. } | Shape::Cone { cx, cy, r, z1, .. } => {
                ([cx - r, cy - r, cx + r, cy + r], z1)
            }
            Shape::Sphere { c, r } => ([c[0] - r, c[1] - r, c[0] + r, c[1] + r], c[2] + r),
        }
    }

    /// First entry of the ray into the solid with t in (tmin, tmax).
    #[inline]
    pub fn intersect(&self, ray: &Ray, tmin: f32, tmax: f32) -> Option<Intersection> {
        match *self {
            Shape::Box { min, max } => intersect_box(ray, min, max, tmin, tmax),
            Shape::Cylinder { cx, cy, r, z0, z1 } => intersect_cylinder(ray, cx, cy, r, z0, z1, tmin, tmax),
            Shape::Cone { cx, cy, r, z0, z1 } => intersect_cone(ray, cx, cy, r, z0, z1, tmin, tmax),
            Shape::Sphere { c, r } => intersect_sphere(ray, c, r, tmin, tmax),
        }
    }

    /// True when `p` is inside the solid grown by `margin` (cones count as their cylinder,
    /// which errs on the side of a collision).
    pub fn contains(&self, p: [f64; 3], margin: f64) -> bool {
        let m = margin as f32;
        let p = [p[0] as f32, p[1] as f32, p[2] as f32];
        match *self {
            Shape::Box { min, max } => (0..3).all(|i| p[i] >= min[i] - m && p[i] <= max[i] + m),
            Shape::Cylinder { cx, cy, r, z0, z1 } | Shape::Cone { cx, cy, r, z0, z1 } => {
                let (dx, dy) = (p[0] - cx, p[1] - cy);
                dx * dx + dy * dy <= (r + m) * (r + m) && p[2] >= z0 - m && p[2] <= z1 + m
            }
            Shape::Sphere { c, r } => {
                let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
                dot(d, d) <= (r + m) * (r + m)
            }
        }
    }
}

#[inline]
fn intersect_box(ray: &Ray, min: Vec3, max: Vec3, tmin: f32, tmax: f32) -> Option<Intersection> {
    let mut t0 = tmin;
    let mut t1 = tmax;
    let mut axis = 3;
    for i in 0..3 {
        let mut a = (min[i] - ray.origin[i]) * ray.inv[i];
        let mut b = (max[i] - ray.origin[i]) * ray.inv[i];
        if a > b {
            std::mem::swap(&mut a, &mut b);
        }
        // NaN (ray parallel to and on a slab face) compares false and leaves t0/t1 alone.
        if a > t0 {
            t0 = a;
            axis = i;
        }
        if b < t1 {
            t1 = b;
        }
        if t0 > t1 {
            return None;
        }
    }
    if axis == 3 {
        return None; // origin inside: the camera never sees a solid from within
    }
    let mut normal = [0.0; 3];
    normal[axis] = if ray.dir[axis] > 0.0 { -1.0 } else { 1.0 };
    Some(Intersection { t: t0, normal })
}

#[allow(clippy::too_many_arguments)]
#[inline]
fn intersect_disc_cap(
    ray: &Ray,
    cx: f32,
    cy: f32,
    r: f32,
    z: f32,
    up: bool,
    tmin: f32,
    tmax: f32,
) -> Option<Intersection> {
    if ray.dir[2] == 0.0 || (ray.dir[2] < 0.0) != up {
        return None;
    }
    let t = (z - ray.origin[2]) * ray.inv[2];
    if t <= tmin || t >= tmax {
        return None;
    }
    let p = ray.at(t);
    let (dx, dy) = (p[0] - cx, p[1] - cy);
    (dx * dx + dy * dy <= r * r).then_some(Intersection { t, normal: [0.0, 0.0, if up { 1.0 } else { -1.0 }] })
}

#[allow(clippy::too_many_arguments)]
#[inline]
fn intersect_cylinder(
    ray: &Ray,
    cx: f32,
    cy: f32,
    r: f32,
    z0: f32,
    z1: f32,
    tmin: f32,
    tmax: f32,
) -> Option<Intersection> {
    let (ox, oy) = (ray.origin[0] - cx, ray.origin[1] - cy);
    let (dx, dy) = (ray.dir[0], ray.dir[1]);
    let a = dx * dx + dy * dy;
    let mut best: Option<Intersection> = None;
    if a > 1e-12 {
        let b = ox * dx + oy * dy;
        let c = ox * ox + oy * oy - r * r;
        let disc = b * b - a * c;
        if disc >= 0.0 {
            let t = (-b - disc.sqrt()) / a;
            if t > tmin && t < tmax {
                let z = ray.origin[2] + t * ray.dir[2];
                if z >= z0 && z <= z1 {
                    let inv_r = 1.0 / r;
                    best = Some(Intersection { t, normal: [(ox + t * dx) * inv_r, (oy + t * dy) * inv_r, 0.0] });
                }
            }
        }
    }
    let limit = best.map_or(tmax, |b| b.t);
    intersect_disc_cap(ray, cx, cy, r, z1, true, tmin, limit)
        .or_else(|| intersect_disc_cap(ray, cx, cy, r, z0, false, tmin, limit))
        .or(best)
}

#[allow(clippy::too_many_arguments)]
#[inline]
fn intersect_cone(ray: &Ray, cx: f32, cy: f32, r: f32, z0: f32, z1: f32, tmin: f32, tmax: f32) -> Option<Intersection> {
    let k = r / (z1 - z0);
    let k2 = k * k;
    let (ox, oy) = (ray.origin[0] - cx, ray.origin[1] - cy);
    let h = z1 - ray.origin[2];
    let [dx, dy, dz] = ray.dir;
    let a = dx * dx + dy * dy - k2 * dz * dz;
    let b = ox * dx + oy * dy + k2 * h * dz;
    let c = ox * ox + oy * oy - k2 * h * h;
    let mut best: Option<Intersection> = None;
    if a.abs() > 1e-9 {
        let disc = b * b - a * c;
        if disc >= 0.0 {
            let s = disc.sqrt();
            let (mut t_a, mut t_b) = ((-b - s) / a, (-b + s) / a);
            if t_a > t_b {
                std::mem::swap(&mut t_a, &mut t_b);
            }
            for t in [t_a, t_b] {
                if t > tmin && t < tmax {
                    let p = ray.at(t);
                    if p[2] >= z0 && p[2] <= z1 {
                        let (px, py) = (p[0] - cx, p[1] - cy);
                        let rho = (px * px + py * py).sqrt();
                        best = Some(Intersection { t, normal: normalize([px, py, k * rho]) });
                        break;
                    }
                }
            }
        }
    }
    let limit = best.map_or(tmax, |b| b.t);
    intersect_disc_cap(ray, cx, cy, r, z0, false, tmin, limit).or(best)
}

#[inline]
fn intersect_sphere(ray: &Ray, c: Vec3, r: f32, tmin: f32, tmax: f32) -> Option<Intersection> {
    let o = [ray.origin[0] - c[0], ray.origin[1] - c[1], ray.origin[2] - c[2]];
    let b = dot(o, ray.dir);
    let cc = dot(o, o) - r * r;
    let disc = b * b - cc;
    if disc < 0.0 {
        return None;
    }
    let t = -b - disc.sqrt();
    if t <= tmin || t >= tmax {
        return None;
    }
    let p = ray.at(t);
    let inv = 1.0 / r;
    Some(Intersection { t, normal: [(p[0] - c[0]) * inv, (p[1] - c[1]) * inv, (p[2] - c[2]) * inv] })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn down_from(x: f32, y: f32) -> Ray {
        Ray::new([x, y, 100.0], [0.0, 0.0, -1.0])
    }

    #[test]
    fn box_hit_from_above_and_side() {
        let b = Shape::Box { min: [0.0, 0.0, 0.0], max: [10.0, 10.0, 20.0] };
        let hit = b.intersect(&down_from(5.0, 5.0), 0.0, 1e9).unwrap();
        assert!((hit.t - 80.0).abs() < 1e-4);
        assert_eq!(hit.normal, [0.0, 0.0, 1.0]);
        let side = Ray::new([-10.0, 5.0, 5.0], [1.0, 0.0, 0.0]);
        let hit = b.intersect(&side, 0.0, 1e9).unwrap();
        assert!((hit.t - 10.0).abs() < 1e-4);
        assert_eq!(hit.normal, [-1.0, 0.0, 0.0]);
        assert!(b.intersect(&down_from(15.0, 5.0), 0.0, 1e9).is_none());
        assert!(b.intersect(&side, 0.0, 5.0).is_none(), "beyond tmax");
    }

    #[test]
    fn cylinder_side_and_cap() {
        let c = Shape::Cylinder { cx: 0.0, cy: 0.0, r: 2.0, z0: 0.0, z1: 10.0 };
        let hit = c.intersect(&down_from(1.0, 0.0), 0.0, 1e9).unwrap();
        assert!((hit.t - 90.0).abs() < 1e-4 && hit.normal[2] == 1.0);
        let side = Ray::new([-10.0, 0.0, 5.0], [1.0, 0.0, 0.0]);
        let hit = c.intersect(&side, 0.0, 1e9).unwrap();
        assert!((hit.t - 8.0).abs() < 1e-4 && (hit.normal[0] + 1.0).abs() < 1e-5);
    }

    #[test]
    fn cone_apex_and_base() {
        let c = Shape::Cone { cx: 0.0, cy: 0.0, r: 5.0, z0: 10.0, z1: 20.0 };
        // Straight down at radius 2.5: the surface there is halfway up, z = 15.
        let hit = c.intersect(&down_from(2.5, 0.0), 0.0, 1e9).unwrap();
        assert!((hit.t - 85.0).abs() < 1e-3, "{}", hit.t);
        assert!(hit.normal[0] > 0.0 && hit.normal[2] > 0.0);
        assert!(c.intersect(&down_from(5.5, 0.0), 0.0, 1e9).is_none());
        let up = Ray::new([1.0, 0.0, 0.0], [0.0, 0.0, 1.0]);
        let hit = c.intersect(&up, 0.0, 1e9).unwrap();
        assert!((hit.t - 10.0).abs() < 1e-4 && hit.normal[2] == -1.0);
    }

    #[test]
    fn sphere_and_containment() {
        let s = Shape::Sphere { c: [0.0, 0.0, 50.0], r: 10.0 };
        let hit = s.intersect(&down_from(0.0, 0.0), 0.0, 1e9).unwrap();
        assert!((hit.t - 40.0).abs() < 1e-4);
        assert!(s.contains([0.0, 0.0, 61.0], 1.5));
        assert!(!s.contains([0.0, 0.0, 62.0], 1.5));
        let b = Shape::Box { min: [0.0; 3], max: [1.0; 3] };
        assert!(b.contains([1.4, 0.5, 0.5], 0.5) && !b.contains([1.6, 0.5, 0.5], 0.5));
    }
}
