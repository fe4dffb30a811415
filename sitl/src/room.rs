//! Rooms: the user-writable spec format, seeded resolution into concrete geometry, and the
//! paper's two room sets (Room Crossing One and Two).
//!
//! A [`RoomSpec`] (TOML or JSON) says what a room may look like — obstacle kinds, sizes as
//! fixed values, ranges or choices, whether their order is shuffled and whether lighting and
//! textures vary. [`Room::from_spec`] turns a spec plus a seed into one concrete room. The
//! seed drives a ChaCha8 stream, so the same spec and seed give the same room on every
//! machine.
//!
//! World frame: x across the room, y along it, z up; the room is centred on x = 0, y = 0 and
//! its floor is z = 0.

use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Errors building or loading a room.
#[derive(Debug, thiserror::Error)]
pub enum RoomError {
    /// A room id such as `rc1:3` did not name a room.
    #[error(
        "unknown room `{0}`: expected rc1:0..=17, rc2:N (0..=14 the paper's rooms, 15 and up more draws) or a path to a .toml/.json spec, optionally with +lookK (K an integer)"
    )]
    UnknownRoom(String),
    /// The spec file could not be read.
    #[error("cannot read room spec {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// The spec file is not valid TOML/JSON for a room spec.
    #[error("invalid room spec {path}: {message}")]
    Parse {
        /// The file.
        path: String,
        /// The parser's message (names the field and line).
        message: String,
    },
    /// A spec value is out of its valid domain.
    #[error("invalid room spec: {field}: {message}")]
    Invalid {
        /// Dotted path of the offending field, e.g. `obstacle[1].opening`.
        field: String,
        /// What is wrong.
        message: String,
    },
}

fn invalid(field: impl Into<String>, message: impl Into<String>) -> RoomError {
    RoomError::Invalid { field: field.into(), message: message.into() }
}

/// A number in a spec: a fixed value, a uniform range or a choice among values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Param {
    /// Always this value.
    Value(f32),
    /// Uniform in `[min, max]`.
    Range {
        /// Lower bound.
        min: f32,
        /// Upper bound.
        max: f32,
    },
    /// One of these values, uniformly.
    OneOf {
        /// The candidates.
        one_of: Vec<f32>,
    },
}

impl Param {
    fn check(&self, field: &str) -> Result<(), RoomError> {
        match self {
            Param::Value(v) if !v.is_finite() => Err(invalid(field, "not a finite number")),
            Param::Range { min, max } if !(min.is_finite() && max.is_finite() && min <= max) => {
                Err(invalid(field, format!("range min {min} > max {max} or not finite")))
            }
            Param::OneOf { one_of } if one_of.is_empty() || one_of.iter().any(|v| !v.is_finite()) => {
                Err(invalid(field, "one_of needs at least one finite value"))
            }
            _ => Ok(()),
        }
    }

    /// The smallest value this parameter can take.
    pub fn min(&self) -> f32 {
        match self {
            Param::Value(v) => *v,
            Param::Range { min, .. } => *min,
            Param::OneOf { one_of } => one_of.iter().copied().fold(f32::INFINITY, f32::min),
        }
    }

    /// The largest value this parameter can take.
    pub fn max(&self) -> f32 {
        match self {
            Param::Value(v) => *v,
            Param::Range { max, .. } => *max,
            Param::OneOf { one_of } => one_of.iter().copied().fold(f32::NEG_INFINITY, f32::max),
        }
    }

    fn sample(&self, rng: &mut ChaCha8Rng) -> f32 {
        match self {
            Param::Value(v) => *v,
            // Draw even for degenerate ranges so the stream position does not depend on values.
            Param::Range { min, max } => {
                let u: f32 = rng.random();
                min + (max - min) * u
            }
            Param::OneOf { one_of } => one_of[rng.random_range(0..one_of.len())],
        }
    }
}

impl From<f32> for Param {
    fn from(v: f32) -> Self {
        Param::Value(v)
    }
}

/// Which side of the room a wall is anchored to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    /// Anchored at x = -width/2 (the opening is on the right, +x).
    Left,
    /// Anchored at x = +width/2 (the opening is on the left, -x).
    Right,
    /// Chosen by the seed.
    Random,
}

/// One obstacle in a spec.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum ObstacleSpec {
    /// A block on the floor spanning the room's width: the drone must climb over it.
    Block {
        /// Centre of the block along y.
        y: Param,
        /// Height above the floor.
        height: Param,
        /// Extent along y.
        #[serde(default = "default_block_depth")]
        depth: Param,
    },
    /// A floor-to-ceiling wall from one side, leaving an opening on the other.
    Wall {
        /// Centre of the wall along y.
        y: Param,
        /// Width of the free opening between the wall's end and the far side wall.
        opening: Param,
        /// Which side the wall is anchored to.
        #[serde(default = "default_side")]
        side: Side,
        /// Extent along y.
        #[serde(default = "default_wall_thickness")]
        thickness: Param,
    },
    /// A slab hanging from the ceiling across the room's width. `clearance` is the free
    /// height left under it (the paper's "height of 1.25 or 1.5"), so the drone must descend.
    Overhang {
        /// Centre of the overhang along y.
        y: Param,
        /// Free height between the floor and the overhang's underside.
        clearance: Param,
        /// Extent along y.
        #[serde(default = "default_overhang_depth")]
        depth: Param,
    },
}

fn default_block_depth() -> Param {
    Param::Value(1.0)
}
fn default_wall_thickness() -> Param {
    Param::Value(0.4)
}
fn default_overhang_depth() -> Param {
    Param::Value(2.0)
}
fn default_side() -> Side {
    Side::Random
}

impl ObstacleSpec {
    fn y(&self) -> &Param {
        match self {
            ObstacleSpec::Block { y, .. } | ObstacleSpec::Wall { y, .. } | ObstacleSpec::Overhang { y, .. } => y,
        }
    }
}

/// How lighting and textures are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AppearanceMode {
    /// The Room Crossing One look: fixed lighting and materials.
    #[default]
    Fixed,
    /// Lighting and wall/obstacle textures drawn from the seed (Room Crossing Two).
    Varied,
}

/// A room spec: the file format users write (TOML or JSON).
///
/// ```toml
/// name = "my-room"
/// shuffle_order = false
/// appearance = "fixed"
/// [[obstacle]]
/// kind = "block"
/// y = -9.0
/// height = { min = 0.75, max = 1.5 }
/// [[obstacle]]
/// kind = "wall"
/// y = 0.0
/// opening = 6.0
/// side = "left"
/// [[obstacle]]
/// kind = "overhang"
/// y = 9.0
/// clearance = { one_of = [1.25, 1.5] }
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoomSpec {
    /// Human-readable name.
    #[serde(default)]
    pub name: String,
    /// Room width along x (default 20).
    #[serde(default = "default_width")]
    pub width: f32,
    /// Room length along y (default 40).
    #[serde(default = "default_length")]
    pub length: f32,
    /// Room height along z (default 4).
    #[serde(default = "default_height")]
    pub height: f32,
    /// Where flights start along y (default -16).
    #[serde(default = "default_start_y")]
    pub start_y: f32,
    /// The goal line along y (default +16).
    #[serde(default = "default_goal_y")]
    pub goal_y: f32,
    /// If true, the obstacles' y positions are permuted by the seed (RC2).
    #[serde(default)]
    pub shuffle_order: bool,
    /// Fixed or seed-varied lighting and textures.
    #[serde(default)]
    pub appearance: AppearanceMode,
    /// The obstacles.
    #[serde(rename = "obstacle", default)]
    pub obstacles: Vec<ObstacleSpec>,
}

fn default_width() -> f32 {
    20.0
}
fn default_length() -> f32 {
    40.0
}
fn default_height() -> f32 {
    4.0
}
fn default_start_y() -> f32 {
    -16.0
}
fn default_goal_y() -> f32 {
    16.0
}

/// Half of the free zone kept around the start line along y: no obstacle may reach into
/// `start_y ± START_ZONE`.
pub const START_ZONE: f32 = 1.5;
/// The drone needs this much free height above/below an obstacle to pass (hull + margin).
pub const MIN_PASSAGE: f32 = 0.6;

/// Most obstacles a room spec may list (RC1 and RC2 have three; validation compares every
/// pair, so a spec of 100 000 would take hours).
pub const MAX_OBSTACLES: usize = 64;

/// Largest room-spec file read (a spec is a few hundred bytes).
pub const MAX_SPEC_BYTES: u64 = 1 << 20;

impl RoomSpec {
    /// Parse a spec from TOML text.
    pub fn from_toml(text: &str, path: &str) -> Result<Self, RoomError> {
        if text.trim().is_empty() {
            return Err(RoomError::Parse {
                path: path.into(),
                message: "the spec is empty: list at least the room's obstacles (`crossroom-sitl spec` prints one)"
                    .into(),
            });
        }
        let spec: RoomSpec =
            toml::from_str(text).map_err(|e| RoomError::Parse { path: path.into(), message: e.to_string() })?;
        spec.validate()?;
        Ok(spec)
    }

    /// Parse a spec from JSON text.
    pub fn from_json(text: &str, path: &str) -> Result<Self, RoomError> {
        if text.trim().is_empty() {
            return Err(RoomError::Parse { path: path.into(), message: "the spec is empty".into() });
        }
        let spec: RoomSpec =
            serde_json::from_str(text).map_err(|e| RoomError::Parse { path: path.into(), message: e.to_string() })?;
        spec.validate()?;
        Ok(spec)
    }

    /// Load a spec file; `.json` is JSON, anything else TOML.
    pub fn load(path: &Path) -> Result<Self, RoomError> {
        let shown = path.display().to_string();
        let io = |source| RoomError::Io { path: shown.clone(), source };
        let mut text = String::new();
        use std::io::Read;
        std::fs::File::open(path).map_err(io)?.take(MAX_SPEC_BYTES + 1).read_to_string(&mut text).map_err(io)?;
        if text.len() as u64 > MAX_SPEC_BYTES {
            return Err(RoomError::Parse { path: shown, message: format!("larger than {MAX_SPEC_BYTES} bytes") });
        }
        if path.extension().is_some_and(|e| e.eq_ignore_ascii_case("json")) {
            Self::from_json(&text, &shown)
        } else {
            Self::from_toml(&text, &shown)
        }
    }

    /// Check sizes, ranges and placement for every value the spec can produce.
    pub fn validate(&self) -> Result<(), RoomError> {
        if self.obstacles.len() > MAX_OBSTACLES {
            return Err(invalid("obstacles", format!("{} obstacles: at most {MAX_OBSTACLES}", self.obstacles.len())));
        }
        for (name, v) in [("width", self.width), ("length", self.length), ("height", self.height)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(invalid(name, format!("must be a positive size, got {v}")));
            }
        }
        let half_len = self.length / 2.0;
        if !(self.start_y > -half_len && self.goal_y < half_len && self.start_y < self.goal_y) {
            return Err(invalid(
                "start_y/goal_y",
                format!("need -length/2 < start_y < goal_y < length/2, got {} and {}", self.start_y, self.goal_y),
            ));
        }
        for (i, ob) in self.obstacles.iter().enumerate() {
            let f = |name: &str| format!("obstacle[{i}].{name}");
            let positive = |p: &Param, name: &str| -> Result<(), RoomError> {
                p.check(&f(name))?;
                if p.min() <= 0.0 {
                    return Err(invalid(f(name), format!("must be positive, got {}", p.min())));
                }
                Ok(())
            };
            ob.y().check(&f("y"))?;
            let extent = match ob {
                ObstacleSpec::Block { height, depth, .. } => {
                    positive(height, "height")?;
                    positive(depth, "depth")?;
                    if height.max() > self.height - MIN_PASSAGE {
                        return Err(invalid(
                            f("height"),
                            format!("a block of {} leaves less than {MIN_PASSAGE} to the ceiling", height.max()),
                        ));
                    }
                    depth.max()
                }
                ObstacleSpec::Wall { opening, thickness, .. } => {
                    positive(opening, "opening")?;
                    positive(thickness, "thickness")?;
                    if opening.max() > self.width {
                        return Err(invalid(f("opening"), format!("{} is wider than the room", opening.max())));
                    }
                    if opening.min() < 2.0 * MIN_PASSAGE {
                        return Err(invalid(f("opening"), "an opening under 1.2 cannot be flown through"));
                    }
                    thickness.max()
                }
                ObstacleSpec::Overhang { clearance, depth, .. } => {
                    positive(clearance, "clearance")?;
                    positive(depth, "depth")?;
                    if clearance.min() < MIN_PASSAGE || clearance.max() >= self.height {
                        return Err(invalid(
                            f("clearance"),
                            format!(
                                "must lie in [{MIN_PASSAGE}, room height), got {}..{}",
                                clearance.min(),
                                clearance.max()
                            ),
                        ));
                    }
                    depth.max()
                }
            };
            // With shuffling, any obstacle may land on any listed y position.
            let ys: Vec<&Param> =
                if self.shuffle_order { self.obstacles.iter().map(|o| o.y()).collect() } else { vec![ob.y()] };
            for y in ys {
                let (lo, hi) = (y.min() - extent / 2.0, y.max() + extent / 2.0);
                if lo < -half_len || hi > half_len {
                    return Err(invalid(f("y"), format!("obstacle reaches outside the room (y {lo}..{hi})")));
                }
                if lo < self.start_y + START_ZONE && hi > self.start_y - START_ZONE {
                    return Err(invalid(
                        f("y"),
                        format!("obstacle (y {lo}..{hi}) overlaps the start zone {}±{START_ZONE}", self.start_y),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// What an obstacle is, for the expert's waypoints and for plots.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ObstacleKind {
    /// Floor block.
    Block,
    /// Side wall with an opening.
    Wall,
    /// Ceiling overhang.
    Overhang,
}

/// An axis-aligned box in world coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Aabb {
    /// Minimum corner.
    pub min: [f32; 3],
    /// Maximum corner.
    pub max: [f32; 3],
}

impl Aabb {
    /// Centre of the box.
    pub fn center(&self) -> [f32; 3] {
        [0, 1, 2].map(|i| (self.min[i] + self.max[i]) / 2.0)
    }
    /// Half extents of the box.
    pub fn half_extents(&self) -> [f32; 3] {
        [0, 1, 2].map(|i| (self.max[i] - self.min[i]) / 2.0)
    }
    /// Whether `p` lies inside the box.
    pub fn contains(&self, p: [f32; 3]) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] && p[i] <= self.max[i])
    }
}

/// A concrete obstacle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Obstacle {
    /// What it is.
    pub kind: ObstacleKind,
    /// Its box.
    pub aabb: Aabb,
    /// Index into [`Room::materials`].
    pub material: usize,
}

/// Procedural surface pattern, evaluated in the renderer's fragment shader.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Pattern {
    /// One colour.
    Solid = 0,
    /// Checkerboard of the two colours.
    Checker = 1,
    /// Stripes.
    Stripes = 2,
    /// Brick courses.
    Bricks = 3,
    /// Smooth value noise blending the two colours.
    Noise = 4,
}

/// A surface material.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Material {
    /// Pattern.
    pub pattern: Pattern,
    /// First colour, linear RGB in [0, 1].
    pub color_a: [f32; 3],
    /// Second colour.
    pub color_b: [f32; 3],
    /// Pattern cell size in metres.
    pub scale: f32,
}

/// Scene lighting: ambient plus a directional "sun" plus a point lamp.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Lighting {
    /// Ambient RGB.
    pub ambient: [f32; 3],
    /// Direction the sunlight travels (normalised).
    pub sun_direction: [f32; 3],
    /// Sun RGB intensity.
    pub sun_color: [f32; 3],
    /// Point lamp position.
    pub lamp_position: [f32; 3],
    /// Lamp RGB intensity.
    pub lamp_color: [f32; 3],
}

/// Index of the materials every room has.
pub mod material_slot {
    /// Floor.
    pub const FLOOR: usize = 0;
    /// Ceiling.
    pub const CEILING: usize = 1;
    /// The room's outer walls.
    pub const WALLS: usize = 2;
    /// The first obstacle; obstacle i uses `OBSTACLE0 + i`.
    pub const OBSTACLE0: usize = 3;
}

/// A waypoint of the expert's heading behaviour.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Waypoint {
    /// Target x.
    pub x: f32,
    /// Target y; the waypoint is passed once the drone's y exceeds it.
    pub y: f32,
    /// Height to be at when passing, if the obstacle constrains it.
    pub z: Option<f32>,
}

/// A concrete room: the spec resolved by a seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Room {
    /// Name (set name and index for built-in rooms).
    pub name: String,
    /// The seed it was resolved with.
    pub seed: u64,
    /// Width (x).
    pub width: f32,
    /// Length (y).
    pub length: f32,
    /// Height (z).
    pub height: f32,
    /// Start line.
    pub start_y: f32,
    /// Goal line.
    pub goal_y: f32,
    /// Obstacles, sorted by y.
    pub obstacles: Vec<Obstacle>,
    /// Materials: floor, ceiling, walls, then one per obstacle.
    pub materials: Vec<Material>,
    /// Lighting.
    pub lighting: Lighting,
}

/// Thickness of the floor, ceiling and wall slabs that enclose the room.
pub const SHELL: f32 = 0.5;

impl Room {
    /// Resolve `spec` with `seed`.
    pub fn from_spec(spec: &RoomSpec, seed: u64) -> Result<Room, RoomError> {
        spec.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut ys: Vec<f32> = spec.obstacles.iter().map(|o| o.y().sample(&mut rng)).collect();
        if spec.shuffle_order {
            // Fisher-Yates with our own stream, so the permutation is stable across rand versions.
            for i in (1..ys.len()).rev() {
                let j = rng.random_range(0..=i);
                ys.swap(i, j);
            }
        }
        let (hw, h) = (spec.width / 2.0, spec.height);
        let mut obstacles = Vec::with_capacity(spec.obstacles.len());
        for (ob, &y) in spec.obstacles.iter().zip(&ys) {
            let o = match ob {
                ObstacleSpec::Block { height, depth, .. } => {
                    let (bh, d) = (height.sample(&mut rng), depth.sample(&mut rng));
                    (ObstacleKind::Block, Aabb { min: [-hw, y - d / 2.0, 0.0], max: [hw, y + d / 2.0, bh] })
                }
                ObstacleSpec::Wall { opening, side, thickness, .. } => {
                    let (w, t) = (opening.sample(&mut rng), thickness.sample(&mut rng));
                    let side = match side {
                        Side::Random => {
                            if rng.random::<bool>() {
                                Side::Left
                            } else {
                                Side::Right
                            }
                        }
                        s => *s,
                    };
                    let (x0, x1) = if side == Side::Left { (-hw, hw - w) } else { (-hw + w, hw) };
                    (ObstacleKind::Wall, Aabb { min: [x0, y - t / 2.0, 0.0], max: [x1, y + t / 2.0, h] })
                }
                ObstacleSpec::Overhang { clearance, depth, .. } => {
                    let (c, d) = (clearance.sample(&mut rng), depth.sample(&mut rng));
                    (ObstacleKind::Overhang, Aabb { min: [-hw, y - d / 2.0, c], max: [hw, y + d / 2.0, h] })
                }
            };
            obstacles.push(o);
        }
        obstacles.sort_by(|a, b| a.1.min[1].total_cmp(&b.1.min[1]));
        for w in obstacles.windows(2) {
            if w[0].1.max[1] > w[1].1.min[1] {
                return Err(invalid("obstacle", format!("with seed {seed} two obstacles overlap along y")));
            }
        }
        let (materials, lighting) = match spec.appearance {
            AppearanceMode::Fixed => fixed_appearance(obstacles.len()),
            AppearanceMode::Varied => varied_appearance(obstacles.len(), &mut rng),
        };
        let obstacles = obstacles
            .into_iter()
            .enumerate()
            .map(|(i, (kind, aabb))| Obstacle { kind, aabb, material: material_slot::OBSTACLE0 + i })
            .collect();
        Ok(Room {
            name: if spec.name.is_empty() { format!("room-{seed}") } else { spec.name.clone() },
            seed,
            width: spec.width,
            length: spec.length,
            height: spec.height,
            start_y: spec.start_y,
            goal_y: spec.goal_y,
            obstacles,
            materials,
            lighting,
        })
    }

    /// The static boxes that make up the room: floor, ceiling, four walls, then the obstacles,
    /// each with its material index.
    pub fn boxes(&self) -> Vec<(Aabb, usize)> {
        let (hw, hl, h, s) = (self.width / 2.0, self.length / 2.0, self.height, SHELL);
        let mut v = vec![
            (Aabb { min: [-hw - s, -hl - s, -s], max: [hw + s, hl + s, 0.0] }, material_slot::FLOOR),
            (Aabb { min: [-hw - s, -hl - s, h], max: [hw + s, hl + s, h + s] }, material_slot::CEILING),
            (Aabb { min: [-hw - s, -hl - s, 0.0], max: [-hw, hl + s, h] }, material_slot::WALLS),
            (Aabb { min: [hw, -hl - s, 0.0], max: [hw + s, hl + s, h] }, material_slot::WALLS),
            (Aabb { min: [-hw, -hl - s, 0.0], max: [hw, -hl, h] }, material_slot::WALLS),
            (Aabb { min: [-hw, hl, 0.0], max: [hw, hl + s, h] }, material_slot::WALLS),
        ];
        v.extend(self.obstacles.iter().map(|o| (o.aabb, o.material)));
        v
    }

    /// The expert's waypoints, in order along y: one per obstacle (the middle of the wall's
    /// opening; a height above the block or under the overhang), then the goal.
    pub fn waypoints(&self) -> Vec<Waypoint> {
        let mut v: Vec<Waypoint> = self
            .obstacles
            .iter()
            .map(|o| {
                let b = o.aabb;
                match o.kind {
                    ObstacleKind::Block => {
                        let top = b.max[2];
                        // Fly well over the block but keep under the ceiling.
                        Waypoint { x: 0.0, y: b.max[1], z: Some((top + 0.8).min(self.height - 0.5)) }
                    }
                    ObstacleKind::Overhang => Waypoint { x: 0.0, y: b.max[1], z: Some((b.min[2] * 0.55).max(0.35)) },
                    ObstacleKind::Wall => {
                        let hw = self.width / 2.0;
                        let x = if b.min[0] <= -hw + 1e-3 { (b.max[0] + hw) / 2.0 } else { (b.min[0] - hw) / 2.0 };
                        Waypoint { x, y: b.max[1] + 0.5, z: None }
                    }
                }
            })
            .collect();
        v.push(Waypoint { x: 0.0, y: self.goal_y + 2.0, z: None });
        v
    }
}

fn fixed_appearance(n: usize) -> (Vec<Material>, Lighting) {
    let mut m = vec![
        Material { pattern: Pattern::Checker, color_a: [0.45, 0.42, 0.38], color_b: [0.30, 0.28, 0.25], scale: 1.0 },
        Material { pattern: Pattern::Solid, color_a: [0.85, 0.85, 0.88], color_b: [0.85, 0.85, 0.88], scale: 1.0 },
        Material { pattern: Pattern::Stripes, color_a: [0.70, 0.72, 0.78], color_b: [0.58, 0.60, 0.68], scale: 1.0 },
    ];
    let palette = [[0.80, 0.25, 0.15], [0.20, 0.45, 0.80], [0.25, 0.65, 0.30], [0.75, 0.65, 0.20]];
    for i in 0..n {
        let c = palette[i % palette.len()];
        m.push(Material { pattern: Pattern::Solid, color_a: c, color_b: c, scale: 1.0 });
    }
    let l = Lighting {
        ambient: [0.35, 0.35, 0.35],
        sun_direction: normalize([0.3, 0.5, -1.0]),
        sun_color: [0.6, 0.6, 0.58],
        lamp_position: [0.0, 0.0, 3.8],
        lamp_color: [0.5, 0.5, 0.5],
    };
    (m, l)
}

fn varied_appearance(n: usize, rng: &mut ChaCha8Rng) -> (Vec<Material>, Lighting) {
    let patterns = [Pattern::Solid, Pattern::Checker, Pattern::Stripes, Pattern::Bricks, Pattern::Noise];
    let color =
        |rng: &mut ChaCha8Rng, lo: f32, hi: f32| -> [f32; 3] { [0; 3].map(|_| lo + (hi - lo) * rng.random::<f32>()) };
    let mat = |rng: &mut ChaCha8Rng| {
        let a = color(rng, 0.15, 0.9);
        let b = a.map(|c| c * (0.4 + 0.4 * rng.random::<f32>()));
        Material {
            pattern: patterns[rng.random_range(0..patterns.len())],
            color_a: a,
            color_b: b,
            scale: 0.4 + 1.2 * rng.random::<f32>(),
        }
    };
    let mut m: Vec<Material> = (0..3 + n).map(|_| mat(rng)).collect();
    m[material_slot::CEILING].pattern = Pattern::Solid;
    let warm = rng.random::<f32>();
    let tint = [1.0, 0.85 + 0.15 * (1.0 - warm), 0.75 + 0.25 * (1.0 - warm)];
    let amb = 0.15 + 0.3 * rng.random::<f32>();
    let sun = 0.2 + 0.6 * rng.random::<f32>();
    let lamp = 0.2 + 0.6 * rng.random::<f32>();
    let l = Lighting {
        ambient: tint.map(|t| t * amb),
        sun_direction: normalize([
            rng.random::<f32>() * 2.0 - 1.0,
            rng.random::<f32>() * 2.0 - 1.0,
            -0.5 - rng.random::<f32>(),
        ]),
        sun_color: tint.map(|t| t * sun),
        lamp_position: [rng.random::<f32>() * 16.0 - 8.0, rng.random::<f32>() * 30.0 - 15.0, 3.7],
        lamp_color: tint.map(|t| t * lamp),
    };
    (m, l)
}

fn normalize(v: [f32; 3]) -> [f32; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    v.map(|c| c / n)
}

/// A start pose: position on the start line and initial yaw offset from facing +y.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Start {
    /// x on the start line.
    pub x: f32,
    /// Height.
    pub z: f32,
    /// Yaw offset (radians) from facing +y.
    pub yaw_offset: f32,
}

impl Start {
    /// The paper's test start: x = 0, z = 1.5, facing +y.
    pub const TEST: Start = Start { x: 0.0, z: 1.5, yaw_offset: 0.0 };

    /// The six RC1 training starts: z ∈ {1, 2} × x ∈ {-0.5, 0, 0.5}.
    pub fn rc1_training() -> [Start; 6] {
        let mut s = [Start::TEST; 6];
        for (i, st) in s.iter_mut().enumerate() {
            st.z = if i < 3 { 1.0 } else { 2.0 };
            st.x = [-0.5, 0.0, 0.5][i % 3];
        }
        s
    }
}

/// The built-in room sets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RoomSet {
    /// Room Crossing One: 18 rooms, fixed order, fixed appearance.
    Rc1,
    /// Room Crossing Two: 15 rooms, shuffled order, varied appearance.
    Rc2,
}

/// Groups of RC2 rooms, by index: 0–4 training, 5–10 DAgger (2 per iteration), 11–14 unknown.
pub mod rc2_group {
    use std::ops::Range;
    /// The five initial training rooms.
    pub const TRAINING: Range<usize> = 0..5;
    /// The six DAgger rooms, two per iteration.
    pub const DAGGER: Range<usize> = 5..11;
    /// The four unknown test rooms.
    pub const UNKNOWN: Range<usize> = 11..15;
    /// `rc2-val`: fifty rooms kept for every choice (epochs, iterations, settings, which
    /// checkpoint ships). Nothing trains on them (not in the paper).
    pub const VALIDATION: Range<usize> = 2000..2050;
    /// `rc2-val2`: a hundred more rooms for choices, since session 37 (first flown as fresh
    /// rooms, then used to choose between two policies that `rc2-val` could not tell
    /// apart). Nothing trains on them either (not in the paper).
    pub const VALIDATION2: Range<usize> = 9000..9100;
    /// `rc2-test100`: a hundred rooms flown once per shipped policy and never used to
    /// choose (not in the paper).
    pub const TEST: Range<usize> = 3000..3100;

    /// The reserved set an RC2 room id (`rc2:2003`, `rc2:3012+look4`, `rc2:2001+mirror`)
    /// falls in: `rc2-val`, `rc2-val2` or `rc2-test100`; `None` for any other room.
    pub fn held_out(id: &str) -> Option<&'static str> {
        let index = rc2_index(id)?;
        if VALIDATION.contains(&index) {
            Some("rc2-val")
        } else if VALIDATION2.contains(&index) {
            Some("rc2-val2")
        } else if TEST.contains(&index) {
            Some("rc2-test100")
        } else {
            None
        }
    }

    /// The RC2 index of a room id, through its look and mirror suffixes (as
    /// [`super::resolve_room`] reads them).
    pub fn rc2_index(id: &str) -> Option<usize> {
        let base = super::base_room_id(id);
        let (set, idx) = base.split_once(':')?;
        (super::RoomSet::parse(set)? == super::RoomSet::Rc2).then_some(())?;
        idx.parse().ok()
    }
}

impl RoomSet {
    /// Number of rooms in the set (for RC2, the paper's 15; see [`RoomSet::spec`]).
    pub fn len(self) -> usize {
        match self {
            RoomSet::Rc1 => 18,
            RoomSet::Rc2 => 15,
        }
    }

    /// Never empty; present for clippy's `len_without_is_empty`.
    pub fn is_empty(self) -> bool {
        false
    }

    /// Short name: `rc1` or `rc2`.
    pub fn name(self) -> &'static str {
        match self {
            RoomSet::Rc1 => "rc1",
            RoomSet::Rc2 => "rc2",
        }
    }

    /// Parse `rc1` / `rc2`.
    pub fn parse(s: &str) -> Option<RoomSet> {
        match s.to_ascii_lowercase().as_str() {
            "rc1" => Some(RoomSet::Rc1),
            "rc2" => Some(RoomSet::Rc2),
            _ => None,
        }
    }

    /// Spec and seed of room `index`. RC1 has exactly its 18 rooms. RC2 is a generator:
    /// `rc2:0`–`rc2:14` are the paper's groups ([`rc2_group`]), and any higher index is one
    /// more room drawn from the same distribution (beyond the paper; for studying how many
    /// training rooms generalise to the unknown ones).
    pub fn spec(self, index: usize) -> Result<(RoomSpec, u64), RoomError> {
        if self == RoomSet::Rc1 && index >= self.len() {
            return Err(RoomError::UnknownRoom(format!("{}:{index}", self.name())));
        }
        Ok(match self {
            RoomSet::Rc1 => (rc1_spec(index), index as u64),
            // Wrapping: any index is a room, and none overflows the seed.
            RoomSet::Rc2 => (rc2_spec(index), 0x5EED_0000u64.wrapping_add(index as u64)),
        })
    }

    /// Room `index`, resolved.
    pub fn room(self, index: usize) -> Result<Room, RoomError> {
        let (spec, seed) = self.spec(index)?;
        Room::from_spec(&spec, seed)
    }

    /// All rooms of the set.
    pub fn rooms(self) -> Result<Vec<Room>, RoomError> {
        (0..self.len()).map(|i| self.room(i)).collect()
    }
}

/// RC1 difficulty grid: block height × wall opening × overhang clearance, 3 × 3 × 2 = 18,
/// ordered by a difficulty score (higher block, narrower opening, lower overhang = harder).
fn rc1_grid() -> Vec<(f32, f32, f32)> {
    let mut grid = Vec::with_capacity(18);
    for &b in &[0.75f32, 1.125, 1.5] {
        for &o in &[10.0f32, 7.5, 5.0] {
            for &c in &[1.5f32, 1.25] {
                grid.push((b, o, c));
            }
        }
    }
    let score = |&(b, o, c): &(f32, f32, f32)| (b - 0.75) / 0.75 + (10.0 - o) / 5.0 + (1.5 - c) / 0.25;
    // Stable sort: ties keep grid order, so numbering never depends on float noise.
    grid.sort_by(|a, b| score(a).total_cmp(&score(b)));
    grid
}

fn rc1_spec(index: usize) -> RoomSpec {
    let (block, opening, clearance) = rc1_grid()[index];
    RoomSpec {
        name: format!("rc1:{index}"),
        width: 20.0,
        length: 40.0,
        height: 4.0,
        start_y: -16.0,
        goal_y: 16.0,
        shuffle_order: false,
        appearance: AppearanceMode::Fixed,
        obstacles: vec![
            ObstacleSpec::Block { y: Param::Value(-9.0), height: block.into(), depth: default_block_depth() },
            ObstacleSpec::Wall {
                y: Param::Value(0.0),
                opening: opening.into(),
                // Alternate sides so both turns are in the data.
                side: if index.is_multiple_of(2) { Side::Left } else { Side::Right },
                thickness: default_wall_thickness(),
            },
            ObstacleSpec::Overhang {
                y: Param::Value(9.0),
                clearance: clearance.into(),
                depth: default_overhang_depth(),
            },
        ],
    }
}

fn rc2_spec(index: usize) -> RoomSpec {
    RoomSpec {
        name: format!("rc2:{index}"),
        width: 20.0,
        length: 40.0,
        height: 4.0,
        start_y: -16.0,
        goal_y: 16.0,
        shuffle_order: true,
        appearance: AppearanceMode::Varied,
        obstacles: vec![
            ObstacleSpec::Block {
                y: Param::Range { min: -9.5, max: -8.5 },
                height: Param::Range { min: 0.75, max: 1.5 },
                depth: Param::Range { min: 0.8, max: 1.5 },
            },
            ObstacleSpec::Wall {
                y: Param::Range { min: -0.5, max: 0.5 },
                opening: Param::Range { min: 5.0, max: 10.0 },
                side: Side::Random,
                thickness: default_wall_thickness(),
            },
            ObstacleSpec::Overhang {
                y: Param::Range { min: 8.5, max: 9.5 },
                clearance: Param::OneOf { one_of: vec![1.25, 1.5] },
                depth: Param::Range { min: 1.5, max: 2.5 },
            },
        ],
    }
}

/// Separator of a room id's appearance suffix: `rc2:3+look7` is room `rc2:3` with its
/// textures and lighting redrawn from look 7 (see [`Room::relook`]).
pub const LOOK_SUFFIX: &str = "+look";

/// Suffix of a mirrored room id: `rc2:3+mirror` is room `rc2:3` reflected across x = 0
/// (see [`Room::mirror`]); it combines with a look (`rc2:3+mirror+look7`).
pub const MIRROR_SUFFIX: &str = "+mirror";

/// Salt of the look seeds, so a look never repeats the appearance stream of a set's room.
const LOOK_SALT: u64 = 0x100C_A11E_5EED;

impl Room {
    /// Redraw this room's wall, floor and obstacle textures and its lighting as RC2 draws
    /// them, from `look`, keeping its geometry. The same geometry seen under other looks is
    /// what appearance augmentation trains on: the expert's labels depend on the geometry and
    /// the pose only, so they stay valid.
    pub fn relook(&mut self, look: u64) {
        let mut rng = ChaCha8Rng::seed_from_u64(look ^ LOOK_SALT);
        let (materials, lighting) = varied_appearance(self.obstacles.len(), &mut rng);
        self.materials = materials;
        self.lighting = lighting;
        self.name = format!("{}{LOOK_SUFFIX}{look}", self.name);
    }

    /// Reflect the room across the plane x = 0: the wall's opening changes side, heights and
    /// positions along y stay. A flight reflected the same way (x, roll, heading, lateral and
    /// roll/yaw rates negated) is a flight of this room, with the expert's labels reflected.
    pub fn mirror(&mut self) {
        for o in &mut self.obstacles {
            let b = o.aabb;
            o.aabb = Aabb { min: [-b.max[0], b.min[1], b.min[2]], max: [-b.min[0], b.max[1], b.max[2]] };
        }
        self.lighting.sun_direction[0] = -self.lighting.sun_direction[0];
        self.lighting.lamp_position[0] = -self.lighting.lamp_position[0];
        self.name = format!("{}{MIRROR_SUFFIX}", self.name);
    }
}

/// The room an id draws its geometry from: the id without its look (`+lookN`) and mirror
/// (`+mirror`) suffixes.
pub fn base_room_id(id: &str) -> &str {
    let mut id = id;
    loop {
        if let Some(base) = id.strip_suffix(MIRROR_SUFFIX) {
            id = base;
        } else if let Some((base, look)) = id.rsplit_once(LOOK_SUFFIX)
            && look.parse::<u64>().is_ok()
        {
            id = base;
        } else {
            return id;
        }
    }
}

/// Resolve a room id: `rc1:N`, `rc2:N`, or a path to a spec file (resolved with `seed`),
/// optionally followed by an appearance suffix `+lookK` ([`Room::relook`]).
pub fn resolve_room(id: &str, seed: u64) -> Result<Room, RoomError> {
    if let Some(base) = id.strip_suffix(MIRROR_SUFFIX) {
        let mut room = resolve_room(base, seed)?;
        room.mirror();
        return Ok(room);
    }
    if let Some((base, look)) = id.rsplit_once(LOOK_SUFFIX) {
        let look: u64 = look.parse().map_err(|_| RoomError::UnknownRoom(id.into()))?;
        let mut room = resolve_room(base, seed)?;
        room.relook(look);
        return Ok(room);
    }
    if let Some((set, idx)) = id.split_once(':')
        && let Some(set) = RoomSet::parse(set)
    {
        let index: usize = idx.parse().map_err(|_| RoomError::UnknownRoom(id.into()))?;
        return set.room(index).map_err(|_| RoomError::UnknownRoom(id.into()));
    }
    let path = Path::new(id);
    if path.extension().is_some_and(|e| e == "toml" || e == "json") {
        let spec = RoomSpec::load(path)?;
        return Room::from_spec(&spec, seed);
    }
    Err(RoomError::UnknownRoom(id.into()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rc1_is_ordered_by_difficulty_and_in_the_papers_ranges() {
        let rooms = RoomSet::Rc1.rooms().expect("rc1");
        assert_eq!(rooms.len(), 18);
        let first = &rooms[0];
        let last = &rooms[17];
        let block_h = |r: &Room| r.obstacles[0].aabb.max[2];
        let opening = |r: &Room| r.width - (r.obstacles[1].aabb.max[0] - r.obstacles[1].aabb.min[0]);
        assert!(block_h(first) < block_h(last));
        assert!(opening(first) > opening(last));
        for r in &rooms {
            let kinds: Vec<_> = r.obstacles.iter().map(|o| o.kind).collect();
            assert_eq!(kinds, [ObstacleKind::Block, ObstacleKind::Wall, ObstacleKind::Overhang]);
            assert!((0.75..=1.5).contains(&block_h(r)));
            assert!((5.0 - 1e-4..=10.0 + 1e-4).contains(&opening(r)));
            let c = r.obstacles[2].aabb.min[2];
            assert!(c == 1.25 || c == 1.5);
        }
    }

    #[test]
    fn rc2_varies_order_and_appearance() {
        let rooms = RoomSet::Rc2.rooms().expect("rc2");
        let orders: std::collections::BTreeSet<Vec<u8>> =
            rooms.iter().map(|r| r.obstacles.iter().map(|o| o.kind as u8).collect()).collect();
        assert!(orders.len() >= 3, "only {} obstacle orders in rc2", orders.len());
        assert_ne!(rooms[0].lighting, rooms[1].lighting);
        assert_ne!(rooms[0].materials[material_slot::WALLS], rooms[1].materials[material_slot::WALLS]);
    }

    #[test]
    fn same_seed_same_room_and_different_seed_differs() {
        let (spec, _) = RoomSet::Rc2.spec(0).expect("spec");
        assert_eq!(Room::from_spec(&spec, 7).expect("a"), Room::from_spec(&spec, 7).expect("b"));
        assert_ne!(Room::from_spec(&spec, 7).expect("a"), Room::from_spec(&spec, 8).expect("b"));
    }

    #[test]
    fn spec_round_trips_through_toml_and_json() {
        let (spec, _) = RoomSet::Rc2.spec(3).expect("spec");
        let t = toml::to_string(&spec).expect("toml");
        assert_eq!(RoomSpec::from_toml(&t, "mem").expect("parse toml"), spec);
        let j = serde_json::to_string(&spec).expect("json");
        assert_eq!(RoomSpec::from_json(&j, "mem").expect("parse json"), spec);
    }

    fn err_of(text: &str) -> String {
        RoomSpec::from_toml(text, "bad.toml").expect_err("should be rejected").to_string()
    }

    #[test]
    fn bad_specs_are_rejected_naming_the_field() {
        let e = err_of("width = -3.0");
        assert!(e.contains("width") && e.contains("positive"), "{e}");
        let e = err_of("[[obstacle]]\nkind = \"block\"\ny = 30.0\nheight = 1.0\n");
        assert!(e.contains("obstacle[0].y") && e.contains("outside"), "{e}");
        let e = err_of("[[obstacle]]\nkind = \"block\"\ny = -16.0\nheight = 1.0\n");
        assert!(e.contains("start zone"), "{e}");
        let e = err_of("[[obstacle]]\nkind = \"wall\"\ny = 0.0\nopening = -1.0\n");
        assert!(e.contains("obstacle[0].opening"), "{e}");
        let e = err_of("[[obstacle]]\nkind = \"overhang\"\ny = 0.0\nclearance = { min = 2.0, max = 1.0 }\n");
        assert!(e.contains("obstacle[0].clearance"), "{e}");
        let e = err_of("[[obstacle]]\nkind = \"tree\"\ny = 0.0\n");
        assert!(e.contains("bad.toml") && e.contains("tree"), "{e}");
        let e = err_of("widht = 3.0");
        assert!(e.contains("widht"), "{e}");
        // An empty spec is refused, not read as a default room.
        let e = err_of("  \n");
        assert!(e.contains("empty"), "{e}");
        // A hundred thousand obstacles are refused at once, not compared pair by pair.
        let many = "[[obstacle]]\nkind = \"block\"\ny = 0.0\nheight = 1.0\n".repeat(100_000);
        let e = err_of(&many);
        assert!(e.contains("100000 obstacles") && e.contains("at most"), "{e}");
    }

    #[test]
    fn a_mirror_reflects_the_geometry_across_x() {
        let base = resolve_room("rc2:12", 0).expect("rc2:12");
        let m = resolve_room("rc2:12+mirror", 0).expect("mirror");
        assert_eq!(m.name, "rc2:12+mirror");
        for (a, b) in base.obstacles.iter().zip(&m.obstacles) {
            assert_eq!((a.kind, a.material), (b.kind, b.material));
            assert_eq!([a.aabb.min[0], a.aabb.max[0]], [-b.aabb.max[0], -b.aabb.min[0]]);
            assert_eq!((&a.aabb.min[1..], &a.aabb.max[1..]), (&b.aabb.min[1..], &b.aabb.max[1..]));
        }
        for (a, b) in base.waypoints().iter().zip(&m.waypoints()) {
            assert_eq!((a.x, a.y, a.z), (-b.x, b.y, b.z));
        }
        let wall = |r: &Room| r.waypoints().iter().map(|w| w.x).fold(0.0f32, |acc, x| acc + x.abs());
        assert!(wall(&base) > 1.0, "the wall's opening is off the centre line, so a mirror moves it");
        let both = resolve_room("rc2:12+mirror+look3", 0).expect("mirror and look");
        let boxes = |r: &Room| r.boxes().into_iter().map(|(b, _)| b).collect::<Vec<_>>();
        assert_eq!(boxes(&both), boxes(&m));
        assert_eq!(both.materials, resolve_room("rc2:12+look3", 0).expect("look").materials);
        assert_eq!(boxes(&resolve_room("rc2:12+mirror+mirror", 0).expect("twice")), boxes(&base));
    }

    #[test]
    fn a_look_keeps_the_geometry_and_redraws_the_appearance() {
        let base = resolve_room("rc2:3", 0).expect("rc2:3");
        let a = resolve_room("rc2:3+look7", 0).expect("look 7");
        let b = resolve_room("rc2:3+look8", 0).expect("look 8");
        assert_eq!(a.name, "rc2:3+look7");
        let boxes = |r: &Room| r.boxes().into_iter().map(|(b, _)| b).collect::<Vec<_>>();
        assert_eq!(boxes(&base), boxes(&a));
        assert_eq!(base.waypoints(), a.waypoints());
        assert_ne!(base.materials, a.materials);
        assert_ne!(a.materials, b.materials);
        assert_eq!(a.materials, resolve_room("rc2:3+look7", 0).expect("again").materials);
        for bad in ["rc2:3+look", "rc2:3+lookx", "rc2:3+look-1", "rc9:1+look2"] {
            assert!(matches!(resolve_room(bad, 0), Err(RoomError::UnknownRoom(_))), "{bad}");
        }
    }

    #[test]
    fn unknown_room_ids_are_errors() {
        for id in ["rc1:18", "rc3:0", "rc2:x", "kitchen"] {
            let e = resolve_room(id, 0).expect_err(id).to_string();
            assert!(e.contains(id), "{e}");
        }
        assert!(resolve_room("rc2:14", 0).is_ok());
        let e = resolve_room("/nonexistent/room.toml", 0).expect_err("missing file").to_string();
        assert!(e.contains("/nonexistent/room.toml"), "{e}");
    }

    #[test]
    fn rc2_draws_more_rooms_from_the_same_distribution() {
        let paper = RoomSet::Rc2.rooms().expect("rc2");
        let extra: Vec<Room> =
            (15..40).map(|i| resolve_room(&format!("rc2:{i}"), 0).expect("extra rc2 room")).collect();
        assert_eq!(paper.len(), 15, "the set itself stays the paper's 15 rooms");
        let boxes = |r: &Room| r.obstacles.iter().map(|o| o.aabb).collect::<Vec<_>>();
        for (i, r) in extra.iter().enumerate() {
            assert_eq!(r.name, format!("rc2:{}", i + 15));
            assert_eq!(boxes(r), boxes(&resolve_room(&r.name, 7).expect("again")), "{} is not stable", r.name);
            assert!(paper.iter().all(|p| boxes(p) != boxes(r)), "{} repeats a paper room", r.name);
            assert_eq!(r.obstacles.len(), 3);
        }
        let orders: std::collections::BTreeSet<Vec<u8>> =
            extra.iter().map(|r| r.obstacles.iter().map(|o| o.kind as u8).collect()).collect();
        assert!(orders.len() >= 3, "only {} obstacle orders", orders.len());
        let last = format!("rc2:{}", usize::MAX);
        assert_eq!(resolve_room(&last, 0).expect("the largest index").name, last);
    }
}
