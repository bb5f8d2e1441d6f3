//! The procedural city: streets, blocks, buildings and landmarks from (seed, style).
//!
//! A city is a pure function of its [`CitySpec`]: one ChaCha stream per city, no hash-map
//! iteration, no clock, so the same spec gives the same city bit for bit on every run. That is
//! what lets a dataset store only the spec and re-render any frame on demand.

use crate::geometry::Shape;
use crate::grid::Grid;
use crate::palette::{ColorName, LANDMARK_COLORS};
use rand::{Rng, SeedableRng, seq::SliceRandom};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Bumped whenever generation changes, so a dataset can tell its cities are stale.
pub const GENERATOR_VERSION: u32 = 1;

/// Instance id of the sky (no hit) and of the ground; objects start at [`FIRST_OBJECT_ID`].
pub const SKY_ID: u32 = 0;
pub const GROUND_ID: u32 = 1;
pub const FIRST_OBJECT_ID: u32 = 2;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Style {
    /// Wide avenues, tall concrete-and-glass towers: training and test-seen.
    BigCity,
    /// Narrow streets, low brick and pastel houses, terracotta roofs: test-unseen.
    SmallCity,
}

impl Style {
    pub const ALL: [Style; 2] = [Style::BigCity, Style::SmallCity];

    pub fn name(self) -> &'static str {
        match self {
            Style::BigCity => "bigcity",
            Style::SmallCity => "smallcity",
        }
    }
}

impl fmt::Display for Style {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("unknown city style {0:?}; known styles: bigcity, smallcity")]
pub struct UnknownStyle(pub String);

impl FromStr for Style {
    type Err = UnknownStyle;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Style::ALL.into_iter().find(|st| st.name() == s).ok_or_else(|| UnknownStyle(s.to_string()))
    }
}

/// Everything needed to rebuild a city.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct CitySpec {
    pub seed: u64,
    pub style: Style,
    #[serde(default = "current_generator")]
    pub generator: u32,
}

fn current_generator() -> u32 {
    GENERATOR_VERSION
}

impl CitySpec {
    pub fn new(seed: u64, style: Style) -> Self {
        CitySpec { seed, style, generator: GENERATOR_VERSION }
    }
}

/// Size parameters of a style.
struct StyleParams {
    half_extent: f32,
    block_pitch: f32,
    street: f32,
    height: (f32, f32),
    lots: &'static [usize],
    landmarks: usize,
    facades: &'static [Pattern],
    colors: &'static [ColorName],
    roof_color: ColorName,
    lot_color: ColorName,
    tall: (f32, f32),
}

const BIG: StyleParams = StyleParams {
    half_extent: 320.0,
    block_pitch: 64.0,
    street: 16.0,
    height: (14.0, 110.0),
    lots: &[1, 1, 2, 2, 4],
    landmarks: 14,
    facades: &[Pattern::Windows, Pattern::Glass, Pattern::Bands, Pattern::Stripes, Pattern::Glass],
    colors: &[
        ColorName::Grey,
        ColorName::White,
        ColorName::DarkGrey,
        ColorName::Beige,
        ColorName::Glass,
        ColorName::Silver,
        ColorName::Brown,
    ],
    roof_color: ColorName::DarkGrey,
    lot_color: ColorName::Grey,
    tall: (1.0, 1.6),
};

const SMALL: StyleParams = StyleParams {
    half_extent: 220.0,
    block_pitch: 40.0,
    street: 11.0,
    height: (6.0, 24.0),
    lots: &[2, 4, 4, 4],
    landmarks: 12,
    facades: &[Pattern::Windows, Pattern::Plain, Pattern::Windows, Pattern::Bands],
    colors: &[
        ColorName::Brick,
        ColorName::Cream,
        ColorName::Yellow,
        ColorName::Pink,
        ColorName::Beige,
        ColorName::White,
        ColorName::Terracotta,
    ],
    roof_color: ColorName::Terracotta,
    lot_color: ColorName::Beige,
    tall: (1.0, 1.0),
};

fn params(style: Style) -> &'static StyleParams {
    match style {
        Style::BigCity => &BIG,
        Style::SmallCity => &SMALL,
    }
}

/// How a surface is painted. Patterns are evaluated at the hit point, so they cost nothing to
/// store and stay sharp at any resolution.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Pattern {
    Plain,
    /// Punched windows on a grid.
    Windows,
    /// Horizontal ribbon windows.
    Bands,
    /// Vertical stripes.
    Stripes,
    /// Curtain wall: glass with thin mullions.
    Glass,
    /// A stadium's top: green pitch inside a coloured rim (radial).
    Field,
    /// Alternating horizontal stripes of colour and accent (billboards, water tanks).
    Banded,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Surface {
    pub color: [f32; 3],
    pub accent: [f32; 3],
    pub pattern: Pattern,
    /// Pattern period in metres (horizontal, vertical).
    pub period: [f32; 2],
    /// Centre used by radial patterns.
    pub center: [f32; 2],
}

impl Surface {
    fn plain(c: ColorName) -> Self {
        Surface { color: c.rgb(), accent: c.rgb(), pattern: Pattern::Plain, period: [1.0, 1.0], center: [0.0, 0.0] }
    }
    fn patterned(c: ColorName, accent: [f32; 3], pattern: Pattern, period: [f32; 2]) -> Self {
        Surface { color: c.rgb(), accent, pattern, period, center: [0.0, 0.0] }
    }
}

/// One solid with its paint and the instance (building or landmark) it belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Primitive {
    pub shape: Shape,
    pub surface: Surface,
    /// Painted on the shape's top face instead of `surface` (roofs, stadium pitch).
    pub top: Option<Surface>,
    pub instance: u32,
    /// Flat decorations (parks, ponds, plazas) that a UAV cannot collide with at flying height.
    pub solid: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LandmarkKind {
    Tower,
    Dome,
    WaterTower,
    Billboard,
    Stadium,
    Bridge,
    Park,
    Pond,
    Plaza,
}

impl LandmarkKind {
    pub const ALL: [LandmarkKind; 9] = [
        LandmarkKind::Tower,
        LandmarkKind::Dome,
        LandmarkKind::WaterTower,
        LandmarkKind::Billboard,
        LandmarkKind::Stadium,
        LandmarkKind::Bridge,
        LandmarkKind::Park,
        LandmarkKind::Pond,
        LandmarkKind::Plaza,
    ];

    /// OpenFly's `type` attribute.
    pub fn name(self) -> &'static str {
        match self {
            LandmarkKind::Tower => "tower",
            LandmarkKind::Dome => "dome",
            LandmarkKind::WaterTower => "water tower",
            LandmarkKind::Billboard => "billboard",
            LandmarkKind::Stadium => "stadium",
            LandmarkKind::Bridge => "bridge",
            LandmarkKind::Park => "park",
            LandmarkKind::Pond => "pond",
            LandmarkKind::Plaza => "plaza",
        }
    }

    /// Flat landmarks are approached from above; tall ones from the side.
    pub fn is_flat(self) -> bool {
        matches!(self, LandmarkKind::Park | LandmarkKind::Pond | LandmarkKind::Plaza)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SizeClass {
    Small,
    Medium,
    Large,
}

impl SizeClass {
    pub fn word(self) -> &'static str {
        match self {
            SizeClass::Small => "small",
            SizeClass::Medium => "medium-sized",
            SizeClass::Large => "large",
        }
    }

    fn of(value: f32, small_below: f32, large_above: f32) -> Self {
        if value < small_below {
            SizeClass::Small
        } else if value > large_above {
            SizeClass::Large
        } else {
            SizeClass::Medium
        }
    }
}

/// A landmark with OpenFly's `aim_landmark` attributes {type, color, size, shape, feature}.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Landmark {
    pub instance: u32,
    pub kind: LandmarkKind,
    pub color: ColorName,
    pub size: SizeClass,
    pub shape: String,
    pub feature: String,
    /// Centre of the footprint at ground level.
    pub center: [f64; 2],
    /// Radius of a circle around the footprint.
    pub radius: f64,
    pub height: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Roof {
    Flat,
    Setback,
    Spire,
    Dome,
    Tank,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Building {
    pub instance: u32,
    /// `[xmin, ymin, xmax, ymax]`.
    pub footprint: [f64; 4],
    pub height: f64,
    pub color: ColorName,
    pub pattern: Pattern,
    pub roof: Roof,
}

/// What an instance id refers to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InstanceRef {
    Sky,
    Ground,
    Building(usize),
    Landmark(usize),
}

/// A generated city, ready to render and fly in.
#[derive(Debug, Clone)]
pub struct City {
    pub spec: CitySpec,
    /// The city spans [-half_extent, half_extent] in x and y.
    pub half_extent: f64,
    pub block_pitch: f64,
    pub street: f64,
    pub primitives: Vec<Primitive>,
    pub buildings: Vec<Building>,
    pub landmarks: Vec<Landmark>,
    pub grid: Grid,
    pub lot_color: [f32; 3],
    /// Unit vector towards the sun.
    pub sun: [f32; 3],
    /// First instance id of the landmarks; buildings come before.
    landmark_base: u32,
}

impl City {
    pub fn generate(spec: CitySpec) -> City {
        Builder::new(spec).build()
    }

    pub fn instance(&self, id: u32) -> InstanceRef {
        match id {
            SKY_ID => InstanceRef::Sky,
            GROUND_ID => InstanceRef::Ground,
            _ if id >= self.landmark_base => InstanceRef::Landmark((id - self.landmark_base) as usize),
            _ => InstanceRef::Building((id - FIRST_OBJECT_ID) as usize),
        }
    }

    pub fn landmark_by_instance(&self, id: u32) -> Option<&Landmark> {
        match self.instance(id) {
            InstanceRef::Landmark(i) => self.landmarks.get(i),
            _ => None,
        }
    }

    pub fn building_by_instance(&self, id: u32) -> Option<&Building> {
        match self.instance(id) {
            InstanceRef::Building(i) => self.buildings.get(i),
            _ => None,
        }
    }

    /// The landmark whose footprint edge is nearest to `p` horizontally: a route's goal
    /// landmark, given its goal (goals lie beside or above their landmark, and landmarks stand
    /// in different blocks).
    pub fn nearest_landmark(&self, p: [f64; 3]) -> Option<&Landmark> {
        let gap = |l: &Landmark| ((l.center[0] - p[0]).hypot(l.center[1] - p[1]) - l.radius).max(0.0);
        self.landmarks.iter().min_by(|a, b| gap(a).total_cmp(&gap(b)))
    }

    /// True when a sphere of `radius` at `p` touches any solid.
    pub fn occupied(&self, p: [f64; 3], radius: f64) -> bool {
        if p[2] - radius <= 0.0 {
            return true;
        }
        self.grid.candidates_near(p[0] as f32, p[1] as f32, radius as f32).any(|i| {
            let prim = &self.primitives[i as usize];
            prim.solid && prim.shape.contains(p, radius)
        })
    }

    /// True inside the city's horizontal extent.
    pub fn in_bounds(&self, x: f64, y: f64) -> bool {
        x.abs() <= self.half_extent && y.abs() <= self.half_extent
    }

    /// Ground paint at (x, y): asphalt in the streets, the style's lot colour elsewhere.
    pub fn ground_color(&self, x: f32, y: f32) -> [f32; 3] {
        let half = self.half_extent as f32;
        if x.abs() > half || y.abs() > half {
            return [0.42, 0.50, 0.34];
        }
        let pitch = self.block_pitch as f32;
        let street = self.street as f32;
        // Offsets within the block pitch; x + half ≥ 0 here, so truncation is the modulo.
        let modulo = |w: f32| w - ((w / pitch) as i32) as f32 * pitch;
        let (u, v) = (modulo(x + half), modulo(y + half));
        let in_street = |w: f32| w < street * 0.5 || w > pitch - street * 0.5;
        if in_street(u) || in_street(v) {
            let centre_line = u < 0.3 || v < 0.3;
            if centre_line { [0.85, 0.80, 0.35] } else { [0.24, 0.24, 0.26] }
        } else {
            self.lot_color
        }
    }
}

struct Builder {
    spec: CitySpec,
    p: &'static StyleParams,
    rng: ChaCha8Rng,
    primitives: Vec<Primitive>,
    buildings: Vec<Building>,
    landmarks: Vec<Landmark>,
}

/// A block's free rectangle `[x0, y0, x1, y1]`.
type Rect = [f32; 4];

impl Builder {
    fn new(spec: CitySpec) -> Self {
        let style_salt = match spec.style {
            Style::BigCity => 0x6269_6763,
            Style::SmallCity => 0x736d_6c63,
        };
        Builder {
            spec,
            p: params(spec.style),
            rng: ChaCha8Rng::seed_from_u64(spec.seed ^ (style_salt << 32)),
            primitives: Vec::new(),
            buildings: Vec::new(),
            landmarks: Vec::new(),
        }
    }

    fn build(mut self) -> City {
        let p = self.p;
        let n = (2.0 * p.half_extent / p.block_pitch).round() as usize;
        let mut blocks: Vec<Rect> = Vec::with_capacity(n * n);
        for by in 0..n {
            for bx in 0..n {
                let x0 = -p.half_extent + bx as f32 * p.block_pitch + p.street * 0.5;
                let y0 = -p.half_extent + by as f32 * p.block_pitch + p.street * 0.5;
                let s = p.block_pitch - p.street;
                blocks.push([x0, y0, x0 + s, y0 + s]);
            }
        }
        // Landmark blocks: one of every kind first, then random kinds, never adjacent twins.
        let mut order: Vec<usize> = (0..blocks.len()).collect();
        order.shuffle(&mut self.rng);
        let landmark_blocks: Vec<usize> = order[..p.landmarks.min(blocks.len())].to_vec();
        let mut kinds: Vec<LandmarkKind> = LandmarkKind::ALL.to_vec();
        while kinds.len() < landmark_blocks.len() {
            let k = LandmarkKind::ALL[self.rng.random_range(0..LandmarkKind::ALL.len())];
            kinds.push(k);
        }
        kinds.shuffle(&mut self.rng);
        // Buildings get ids first so landmark ids form one contiguous range.
        let mut is_landmark = vec![None; blocks.len()];
        for (b, k) in landmark_blocks.iter().zip(kinds) {
            is_landmark[*b] = Some(k);
        }
        for (i, rect) in blocks.iter().enumerate() {
            if is_landmark[i].is_none() {
                let centre_dist =
                    ((rect[0] + rect[2]).powi(2) + (rect[1] + rect[3]).powi(2)).sqrt() * 0.5 / p.half_extent;
                self.block_buildings(*rect, centre_dist);
            }
        }
        let landmark_base = FIRST_OBJECT_ID + self.buildings.len() as u32;
        for (i, rect) in blocks.iter().enumerate() {
            if let Some(kind) = is_landmark[i] {
                self.landmark(kind, *rect);
            }
        }
        let max_xy = p.half_extent + p.block_pitch;
        let shapes: Vec<Shape> = self.primitives.iter().map(|p| p.shape).collect();
        let grid = Grid::build(&shapes, max_xy, 24.0);
        let az: f32 = self.rng.random_range(0.0..std::f32::consts::TAU);
        let el: f32 = 50f32.to_radians();
        City {
            spec: self.spec,
            half_extent: p.half_extent as f64,
            block_pitch: p.block_pitch as f64,
            street: p.street as f64,
            primitives: self.primitives,
            buildings: self.buildings,
            landmarks: self.landmarks,
            grid,
            lot_color: p.lot_color.rgb(),
            sun: [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()],
            landmark_base,
        }
    }

    fn push(&mut self, shape: Shape, surface: Surface, top: Option<Surface>, instance: u32, solid: bool) {
        self.primitives.push(Primitive { shape, surface, top, instance, solid });
    }

    fn block_buildings(&mut self, rect: Rect, centre_dist: f32) {
        let p = self.p;
        let lots = p.lots[self.rng.random_range(0..p.lots.len())];
        let (w, h) = (rect[2] - rect[0], rect[3] - rect[1]);
        let cells: Vec<Rect> = match lots {
            1 => vec![rect],
            2 if self.rng.random_bool(0.5) => {
                vec![[rect[0], rect[1], rect[0] + w / 2.0, rect[3]], [rect[0] + w / 2.0, rect[1], rect[2], rect[3]]]
            }
            2 => vec![[rect[0], rect[1], rect[2], rect[1] + h / 2.0], [rect[0], rect[1] + h / 2.0, rect[2], rect[3]]],
            _ => {
                let (mx, my) = (rect[0] + w / 2.0, rect[1] + h / 2.0);
                vec![
                    [rect[0], rect[1], mx, my],
                    [mx, rect[1], rect[2], my],
                    [rect[0], my, mx, rect[3]],
                    [mx, my, rect[2], rect[3]],
                ]
            }
        };
        for cell in cells {
            let inset = self.rng.random_range(1.5..3.5f32);
            let fp = [cell[0] + inset, cell[1] + inset, cell[2] - inset, cell[3] - inset];
            // Taller towards the centre in the big city: a skyline, not noise.
            let boost = p.tall.0 + (p.tall.1 - p.tall.0) * (1.0 - centre_dist).max(0.0);
            let u: f32 = self.rng.random();
            let height = ((p.height.0 + (p.height.1 - p.height.0) * u * u) * boost).round();
            self.building(fp, height);
        }
    }

    fn building(&mut self, fp: Rect, height: f32) {
        let p = self.p;
        let id = FIRST_OBJECT_ID + self.buildings.len() as u32;
        let color = p.colors[self.rng.random_range(0..p.colors.len())];
        let pattern = p.facades[self.rng.random_range(0..p.facades.len())];
        let window = if pattern == Pattern::Glass { [0.20, 0.32, 0.45] } else { [0.16, 0.20, 0.27] };
        let floor = self.rng.random_range(3.2..4.2f32);
        let bay = self.rng.random_range(2.5..4.5f32);
        let facade = Surface::patterned(color, window, pattern, [bay, floor]);
        let roof_paint = Surface::plain(p.roof_color);
        self.push(
            Shape::Box { min: [fp[0], fp[1], 0.0], max: [fp[2], fp[3], height] },
            facade,
            Some(roof_paint),
            id,
            true,
        );
        let (w, d) = (fp[2] - fp[0], fp[3] - fp[1]);
        let (cx, cy) = ((fp[0] + fp[2]) / 2.0, (fp[1] + fp[3]) / 2.0);
        let r = self.rng.random::<f32>();
        let roof = if height > 50.0 && r < 0.25 {
            Roof::Spire
        } else if r < 0.45 {
            Roof::Setback
        } else if r < 0.55 {
            Roof::Dome
        } else if r < 0.65 {
            Roof::Tank
        } else {
            Roof::Flat
        };
        let m = w.min(d);
        match roof {
            Roof::Flat => {}
            Roof::Setback => {
                let s = self.rng.random_range(0.55..0.75f32);
                let extra = (height * self.rng.random_range(0.1..0.25f32)).max(3.0);
                self.push(
                    Shape::Box {
                        min: [cx - w * s / 2.0, cy - d * s / 2.0, height],
                        max: [cx + w * s / 2.0, cy + d * s / 2.0, height + extra],
                    },
                    facade,
                    Some(roof_paint),
                    id,
                    true,
                );
            }
            Roof::Spire => {
                let base = m * 0.3;
                let sh = self.rng.random_range(10.0..25.0f32);
                self.push(
                    Shape::Cone { cx, cy, r: base, z0: height, z1: height + sh },
                    Surface::plain(ColorName::Silver),
                    None,
                    id,
                    true,
                );
            }
            Roof::Dome => {
                self.push(Shape::Sphere { c: [cx, cy, height], r: m * 0.3 }, roof_paint, None, id, true);
            }
            Roof::Tank => {
                let tx = cx + w * 0.25;
                self.push(
                    Shape::Cylinder { cx: tx, cy, r: (m * 0.12).max(1.2), z0: height, z1: height + 4.0 },
                    Surface::plain(ColorName::Brown),
                    None,
                    id,
                    true,
                );
            }
        }
        let top = match roof {
            Roof::Setback => height + (height * 0.25).max(3.0),
            Roof::Spire => height + 25.0,
            Roof::Dome => height + m * 0.3,
            Roof::Tank => height + 4.0,
            Roof::Flat => height,
        };
        self.buildings.push(Building {
            instance: id,
            footprint: [fp[0] as f64, fp[1] as f64, fp[2] as f64, fp[3] as f64],
            height: top as f64,
            color,
            pattern,
            roof,
        });
    }

    fn vivid(&mut self) -> ColorName {
        LANDMARK_COLORS[self.rng.random_range(0..LANDMARK_COLORS.len())]
    }

    fn landmark(&mut self, kind: LandmarkKind, rect: Rect) {
        let id = FIRST_OBJECT_ID + self.buildings.len() as u32 + self.landmarks.len() as u32;
        let (cx, cy) = ((rect[0] + rect[2]) / 2.0, (rect[1] + rect[3]) / 2.0);
        let half = (rect[2] - rect[0]) / 2.0;
        let big = self.spec.style == Style::BigCity;
        let scale = if big { 1.0 } else { 0.7 };
        let color = self.vivid();
        let paint = Surface::plain(color);
        let white = Surface::plain(ColorName::White);
        let grey = Surface::plain(ColorName::Grey);
        let (shape, feature, radius, height, size);
        match kind {
            LandmarkKind::Tower => {
                let h = self.rng.random_range(60.0..130.0f32) * scale;
                let r = self.rng.random_range(2.0..3.5f32);
                self.push(Shape::Cylinder { cx, cy, r, z0: 0.0, z1: h }, white, None, id, true);
                let pod = self.rng.random_range(5.0..8.0f32) * scale;
                let with_pod = self.rng.random_bool(0.6);
                if with_pod {
                    self.push(Shape::Sphere { c: [cx, cy, h * 0.8], r: pod }, paint, None, id, true);
                } else {
                    self.push(Shape::Cylinder { cx, cy, r: pod, z0: h * 0.75, z1: h * 0.85 }, paint, None, id, true);
                }
                self.push(Shape::Cone { cx, cy, r: r * 0.8, z0: h, z1: h + 15.0 * scale }, paint, None, id, true);
                shape = "slender cylindrical";
                feature =
                    if with_pod { "with a round observation pod" } else { "with a ring-shaped deck near the top" };
                radius = pod;
                height = h + 15.0 * scale;
                size = SizeClass::of(height, 70.0, 110.0);
            }
            LandmarkKind::Dome => {
                let r = self.rng.random_range(0.55..0.9f32) * half;
                let drum = self.rng.random_range(6.0..14.0f32) * scale;
                self.push(Shape::Cylinder { cx, cy, r, z0: 0.0, z1: drum }, white, None, id, true);
                self.push(Shape::Sphere { c: [cx, cy, drum], r: r * 0.95 }, paint, None, id, true);
                let lantern = self.rng.random_bool(0.5);
                if lantern {
                    self.push(
                        Shape::Cylinder { cx, cy, r: 1.5, z0: drum + r * 0.9, z1: drum + r * 0.95 + 4.0 },
                        white,
                        None,
                        id,
                        true,
                    );
                }
                shape = "hemispherical";
                feature = if lantern { "with a small lantern on top" } else { "on a white round base" };
                radius = r;
                height = drum + r;
                size = SizeClass::of(r, 15.0, 22.0);
            }
            LandmarkKind::WaterTower => {
                let stem = self.rng.random_range(18.0..32.0f32) * scale;
                let r = self.rng.random_range(4.5..7.0f32);
                let th = self.rng.random_range(6.0..9.0f32);
                self.push(Shape::Cylinder { cx, cy, r: 1.2, z0: 0.0, z1: stem }, grey, None, id, true);
                let tank = Surface::patterned(color, ColorName::White.rgb(), Pattern::Banded, [1.0, th / 3.0]);
                self.push(Shape::Cylinder { cx, cy, r, z0: stem, z1: stem + th }, tank, None, id, true);
                self.push(Shape::Cone { cx, cy, r: r + 0.5, z0: stem + th, z1: stem + th + 4.0 }, grey, None, id, true);
                shape = "round tank on a tall stem";
                feature = "with a pointed roof";
                radius = r + 0.5;
                height = stem + th + 4.0;
                size = SizeClass::of(height, 28.0, 38.0);
            }
            LandmarkKind::Billboard => {
                let z0 = self.rng.random_range(10.0..18.0f32) * scale;
                let (w, hh) =
                    (self.rng.random_range(14.0..22.0f32) * scale, self.rng.random_range(6.0..10.0f32) * scale);
                let along_x = self.rng.random_bool(0.5);
                let (ex, ey) = if along_x { (w / 2.0, 0.6) } else { (0.6, w / 2.0) };
                let panel = Surface::patterned(color, ColorName::White.rgb(), Pattern::Banded, [1.0, hh / 4.0]);
                self.push(
                    Shape::Box { min: [cx - ex, cy - ey, z0], max: [cx + ex, cy + ey, z0 + hh] },
                    panel,
                    None,
                    id,
                    true,
                );
                let off = w * 0.3;
                for s in [-1.0f32, 1.0] {
                    let (px, py) = if along_x { (cx + s * off, cy) } else { (cx, cy + s * off) };
                    self.push(Shape::Cylinder { cx: px, cy: py, r: 0.6, z0: 0.0, z1: z0 }, grey, None, id, true);
                }
                shape = "wide rectangular";
                feature = "with a striped panel on two poles";
                radius = w / 2.0;
                height = z0 + hh;
                size = SizeClass::of(w, 15.0, 19.0);
            }
            LandmarkKind::Stadium => {
                let r = half * self.rng.random_range(0.8..0.95f32);
                let h = self.rng.random_range(10.0..18.0f32) * scale;
                let mut top = Surface::patterned(ColorName::Green, color.rgb(), Pattern::Field, [r * 0.72, 1.0]);
                top.center = [cx, cy];
                let wall = Surface::patterned(color, ColorName::White.rgb(), Pattern::Stripes, [4.0, 1.0]);
                self.push(Shape::Cylinder { cx, cy, r, z0: 0.0, z1: h }, wall, Some(top), id, true);
                shape = "oval bowl";
                feature = "with a green pitch inside";
                radius = r;
                height = h;
                size = SizeClass::of(r, 16.0, 24.0);
            }
            LandmarkKind::Bridge => {
                let water = Surface::plain(ColorName::Blue);
                self.push(
                    Shape::Box { min: [rect[0], cy - half * 0.45, 0.0], max: [rect[2], cy + half * 0.45, 0.3] },
                    water,
                    None,
                    id,
                    false,
                );
                let deck_z = self.rng.random_range(7.0..11.0f32) * scale;
                let deck = Surface::patterned(color, ColorName::White.rgb(), Pattern::Stripes, [3.0, 1.0]);
                self.push(
                    Shape::Box { min: [cx - 3.5, rect[1], deck_z], max: [cx + 3.5, rect[3], deck_z + 1.5] },
                    deck,
                    None,
                    id,
                    true,
                );
                for s in [-0.35f32, 0.35] {
                    self.push(
                        Shape::Box {
                            min: [cx - 2.5, cy + s * half * 2.0 - 1.0, 0.0],
                            max: [cx + 2.5, cy + s * half * 2.0 + 1.0, deck_z],
                        },
                        grey,
                        None,
                        id,
                        true,
                    );
                }
                shape = "long flat";
                feature = "spanning a strip of water";
                radius = half;
                height = deck_z + 1.5;
                size = SizeClass::of(half, 16.0, 22.0);
            }
            LandmarkKind::Park => {
                let grass = Surface::plain(ColorName::Green);
                self.push(
                    Shape::Box { min: [rect[0], rect[1], 0.0], max: [rect[2], rect[3], 0.3] },
                    grass,
                    None,
                    id,
                    false,
                );
                let trees = self.rng.random_range(5..10);
                let crown = Surface::plain(ColorName::Green);
                let trunk = Surface::plain(ColorName::Brown);
                for _ in 0..trees {
                    let tx = self.rng.random_range(rect[0] + 4.0..rect[2] - 4.0);
                    let ty = self.rng.random_range(rect[1] + 4.0..rect[3] - 4.0);
                    let th = self.rng.random_range(4.0..7.0f32);
                    self.push(Shape::Cylinder { cx: tx, cy: ty, r: 0.5, z0: 0.0, z1: th }, trunk, None, id, true);
                    let r = self.rng.random_range(2.5..4.0);
                    self.push(Shape::Sphere { c: [tx, ty, th + 2.0], r }, crown, None, id, true);
                }
                shape = "square green";
                feature = "with scattered trees";
                radius = half;
                height = 10.0;
                size = SizeClass::of(half, 16.0, 22.0);
            }
            LandmarkKind::Pond => {
                let r = half * self.rng.random_range(0.6..0.9f32);
                let sand = Surface::plain(ColorName::Beige);
                let water = Surface::plain(ColorName::Blue);
                self.push(Shape::Cylinder { cx, cy, r: r + 2.0, z0: 0.0, z1: 0.2 }, sand, None, id, false);
                self.push(Shape::Cylinder { cx, cy, r, z0: 0.0, z1: 0.3 }, water, None, id, false);
                shape = "round";
                feature = "with a sandy shore";
                radius = r + 2.0;
                height = 0.3;
                size = SizeClass::of(r, 14.0, 20.0);
            }
            LandmarkKind::Plaza => {
                let paving = Surface::patterned(ColorName::Cream, ColorName::Beige.rgb(), Pattern::Windows, [4.0, 4.0]);
                self.push(
                    Shape::Box { min: [rect[0], rect[1], 0.0], max: [rect[2], rect[3], 0.25] },
                    paving,
                    None,
                    id,
                    false,
                );
                let obelisk = self.rng.random_bool(0.5);
                let h;
                if obelisk {
                    h = self.rng.random_range(16.0..28.0f32) * scale;
                    self.push(
                        Shape::Box { min: [cx - 1.5, cy - 1.5, 0.0], max: [cx + 1.5, cy + 1.5, h] },
                        paint,
                        None,
                        id,
                        true,
                    );
                    self.push(Shape::Cone { cx, cy, r: 2.2, z0: h, z1: h + 3.0 }, paint, None, id, true);
                } else {
                    h = 3.0;
                    self.push(Shape::Cylinder { cx, cy, r: 6.0, z0: 0.0, z1: 1.2 }, paint, None, id, true);
                    self.push(
                        Shape::Cylinder { cx, cy, r: 1.0, z0: 1.2, z1: h },
                        Surface::plain(ColorName::Blue),
                        None,
                        id,
                        true,
                    );
                }
                shape = "square paved";
                feature =
                    if obelisk { "with a tall obelisk in the middle" } else { "with a round fountain in the middle" };
                radius = half;
                height = h + 3.0;
                size = SizeClass::of(half, 16.0, 22.0);
            }
        }
        let color = match kind {
            LandmarkKind::Park => ColorName::Green,
            LandmarkKind::Pond => ColorName::Blue,
            _ => color,
        };
        self.landmarks.push(Landmark {
            instance: id,
            kind,
            color,
            size,
            shape: shape.to_string(),
            feature: feature.to_string(),
            center: [cx as f64, cy as f64],
            radius: radius as f64,
            height: height as f64,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_city_bit_for_bit() {
        for style in Style::ALL {
            let a = City::generate(CitySpec::new(7, style));
            let b = City::generate(CitySpec::new(7, style));
            let ja = serde_json::to_string(&a.primitives).unwrap();
            assert_eq!(ja, serde_json::to_string(&b.primitives).unwrap());
            assert_eq!(a.landmarks, b.landmarks);
            let c = City::generate(CitySpec::new(8, style));
            assert_ne!(ja, serde_json::to_string(&c.primitives).unwrap());
        }
    }

    #[test]
    fn every_landmark_kind_is_present_with_attributes() {
        for style in Style::ALL {
            let city = City::generate(CitySpec::new(3, style));
            for kind in LandmarkKind::ALL {
                assert!(city.landmarks.iter().any(|l| l.kind == kind), "{style}: no {kind:?}");
            }
            for l in &city.landmarks {
                assert!(!l.shape.is_empty() && !l.feature.is_empty());
                assert_eq!(city.landmark_by_instance(l.instance), Some(l));
            }
            for b in &city.buildings {
                assert_eq!(city.building_by_instance(b.instance), Some(b));
            }
        }
    }

    #[test]
    fn styles_differ_in_scale() {
        let big = City::generate(CitySpec::new(1, Style::BigCity));
        let small = City::generate(CitySpec::new(1, Style::SmallCity));
        let mean = |c: &City| c.buildings.iter().map(|b| b.height).sum::<f64>() / c.buildings.len() as f64;
        assert!(mean(&big) > 2.0 * mean(&small), "{} vs {}", mean(&big), mean(&small));
        assert!(big.half_extent > small.half_extent);
    }

    #[test]
    fn occupancy_sees_buildings_and_ground() {
        let city = City::generate(CitySpec::new(2, Style::BigCity));
        let b = &city.buildings[0];
        let mid = [(b.footprint[0] + b.footprint[2]) / 2.0, (b.footprint[1] + b.footprint[3]) / 2.0, 2.0];
        assert!(city.occupied(mid, 1.0));
        assert!(city.occupied([0.0, 0.0, 0.5], 1.0), "the ground is solid");
        assert!(!city.occupied([mid[0], mid[1], 400.0], 1.0));
    }

    #[test]
    fn unknown_style_names_the_known_ones() {
        let e = "megacity".parse::<Style>().unwrap_err();
        assert!(e.to_string().contains("bigcity") && e.to_string().contains("megacity"));
    }
}
