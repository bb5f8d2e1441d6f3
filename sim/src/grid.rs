//! Uniform 2-D acceleration grid over the city's footprint.
//!
//! The city is close to a height field (nothing floats above anything else much), so a 2-D
//! grid of columns with each column's top height is enough: a ray walks the columns it
//! crosses (Amanatides–Woo) and skips every column whose top it passes above. Cells store
//! primitive indices in one flat array (CSR), which keeps the walk cache-friendly.

use crate::geometry::Shape;

#[derive(Debug, Clone)]
pub struct Grid {
    /// Lower corner of cell (0, 0); the grid is square.
    pub origin: f32,
    pub cell: f32,
    pub n: usize,
    offsets: Vec<u32>,
    items: Vec<u32>,
    /// `shapes[k]` is the shape of primitive `items[k]`, copied so the ray walk reads one
    /// contiguous run per cell instead of chasing indices into the primitive array.
    shapes: Vec<Shape>,
    /// Highest point of anything in each cell (0 for empty cells).
    pub top: Vec<f32>,
    /// Highest point in the whole city.
    pub max_top: f32,
}

impl Grid {
    /// Builds a grid covering [-half, half]² with square cells of `cell` metres over the
    /// primitives' shapes (`shapes[i]` is primitive `i`'s).
    pub fn build(shapes: &[Shape], half: f32, cell: f32) -> Grid {
        let n = (2.0 * half / cell).ceil() as usize;
        let origin = -half;
        let mut buckets: Vec<Vec<u32>> = vec![Vec::new(); n * n];
        let mut top = vec![0.0f32; n * n];
        let clamp = |v: f32| (((v - origin) / cell).floor().max(0.0) as usize).min(n - 1);
        for (i, shape) in shapes.iter().enumerate() {
            let (b, h) = shape.bounds();
            for cy in clamp(b[1])..=clamp(b[3]) {
                for cx in clamp(b[0])..=clamp(b[2]) {
                    buckets[cy * n + cx].push(i as u32);
                    top[cy * n + cx] = top[cy * n + cx].max(h);
                }
            }
        }
        let mut offsets = Vec::with_capacity(n * n + 1);
        let mut items = Vec::new();
        offsets.push(0);
        for b in &buckets {
            items.extend_from_slice(b);
            offsets.push(items.len() as u32);
        }
        let shapes = items.iter().map(|&i| shapes[i as usize]).collect();
        let max_top = top.iter().copied().fold(0.0, f32::max);
        Grid { origin, cell, n, offsets, items, shapes, top, max_top }
    }

    #[inline]
    pub fn cell_items(&self, index: usize) -> &[u32] {
        &self.items[self.offsets[index] as usize..self.offsets[index + 1] as usize]
    }

    /// Primitive indices of a cell with their shapes.
    #[inline]
    pub fn cell_shapes(&self, index: usize) -> (&[u32], &[Shape]) {
        let (a, b) = (self.offsets[index] as usize, self.offsets[index + 1] as usize);
        (&self.items[a..b], &self.shapes[a..b])
    }

    /// Upper bound of the grid in x and y.
    pub fn end(&self) -> f32 {
        self.origin + self.cell * self.n as f32
    }

    /// Primitive indices in every cell touched by the square of half-side `r` around (x, y).
    /// An index can repeat when a primitive spans several cells.
    pub fn candidates_near(&self, x: f32, y: f32, r: f32) -> impl Iterator<Item = u32> + '_ {
        let lo = |v: f32| ((v - r - self.origin) / self.cell).floor();
        let hi = |v: f32| ((v + r - self.origin) / self.cell).floor();
        let last = self.n as f32 - 1.0;
        let (x0, x1) = (lo(x).clamp(0.0, last) as usize, hi(x).clamp(0.0, last) as usize);
        let (y0, y1) = (lo(y).clamp(0.0, last) as usize, hi(y).clamp(0.0, last) as usize);
        let outside = hi(x) < 0.0 || lo(x) > last || hi(y) < 0.0 || lo(y) > last;
        let (y1, x1) = if outside { (0, 0) } else { (y1, x1) };
        let rows = if outside { 1..1 } else { y0..y1 + 1 };
        rows.flat_map(move |cy| (x0..=x1).flat_map(move |cx| self.cell_items(cy * self.n + cx).iter().copied()))
    }
}
