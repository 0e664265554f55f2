//! Task files: the TOML a person writes, validated into a [`Task`], and laid out per seed.

use std::collections::HashSet;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::scene::{ObjectKind, ObjectSpec};

/// Nearest an object may stand to the robot base's axis, m (the base is 64 mm in radius and
/// the wrist cannot fold in tighter over the table).
pub const MIN_REACH_M: f64 = 0.18;
/// Farthest an object may stand from the base's axis, m (UR3 reach 0.5 m, with the gripper
/// pointing down at table height).
pub const MAX_REACH_M: f64 = 0.45;
/// The simulated table top in base_link, m (x, then y): `drivers/sim`'s table geom, checked
/// against its scene by a test there. Every footprint must lie on it.
pub const TABLE_X_M: [f64; 2] = [-0.3, 0.9];
pub const TABLE_Y_M: [f64; 2] = [-0.6, 0.6];
/// No footprint may come nearer the base's axis than this, m (the base is 64 mm in radius).
pub const BASE_CLEARANCE_M: f64 = 0.1;
/// Lightest free object, kg: below it MuJoCo's contacts fail (the solver needs mass to push).
pub const MIN_MASS_KG: f64 = 0.005;

/// Seeds `first .. first + count`, or an error naming `flag` when the range overflows.
pub fn seed_range(first: u64, count: u64, flag: &str) -> Result<std::ops::Range<u64>, String> {
    first
        .checked_add(count)
        .map(|end| first..end)
        .ok_or_else(|| {
            format!(
                "{flag} {first} + {count} episodes passes the largest seed ({})",
                u64::MAX
            )
        })
}

/// How widely a task's seeds place its objects (docs/TASKS.md, "Layout tiers"). One task file
/// serves both: the tier narrows the file's ranges when the task is laid out.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    PartialOrd,
    Ord,
    Hash,
    Serialize,
    Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Tier {
    /// The regime of the paper's benchmarks (LIBERO's initial regions are 5 x 5 cm boxes with a
    /// fixed yaw): each object within a [`PAPER_BOX_M`] square at the middle of its range, yaw
    /// within [`PAPER_YAW_DEG`] of the middle of its range. A distractor whose middle square
    /// would crowd a named object's moves to the nearest square that cannot (see
    /// [`Task::placements`]).
    Paper,
    /// The task file's ranges as written.
    #[default]
    Wide,
}

impl Tier {
    pub const ALL: [Self; 2] = [Self::Paper, Self::Wide];

    pub fn name(self) -> &'static str {
        match self {
            Self::Paper => "paper",
            Self::Wide => "wide",
        }
    }
}

impl std::fmt::Display for Tier {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Tier {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| format!("unknown layout tier {s:?} (paper, wide)"))
    }
}

/// Side of an object's square of positions in the `paper` tier, m.
pub const PAPER_BOX_M: f64 = 0.05;
/// Half-width of an object's yaw range in the `paper` tier, degrees.
pub const PAPER_YAW_DEG: f64 = 10.0;

/// Where a tier lets one object be placed: ranges in base_link.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Placement {
    pub x_m: [f64; 2],
    pub y_m: [f64; 2],
    pub yaw_deg: [f64; 2],
}

impl Placement {
    fn of(t: &ObjectTemplate) -> Self {
        Self {
            x_m: t.x_m,
            y_m: t.y_m,
            yaw_deg: t.yaw_deg,
        }
    }

    /// Distance between the two rectangles of positions, m (0 when they overlap).
    fn gap_m(&self, other: &Self) -> f64 {
        let gap = |a: [f64; 2], b: [f64; 2]| (a[0] - b[1]).max(b[0] - a[1]).max(0.0);
        gap(self.x_m, other.x_m).hypot(gap(self.y_m, other.y_m))
    }
}

fn middle([lo, hi]: [f64; 2]) -> f64 {
    (lo + hi) / 2.0
}

/// `[centre - half, centre + half]` within `range`.
fn around(range: [f64; 2], centre: f64, half: f64) -> [f64; 2] {
    [(centre - half).max(range[0]), (centre + half).min(range[1])]
}

/// The placements of `tier` for a task's objects (file order).
fn placements(file: &TaskFile, kinds: &[ObjectKind], tier: Tier) -> Vec<Placement> {
    let as_written = file.objects.iter().map(Placement::of);
    if tier == Tier::Wide {
        return as_written.collect();
    }
    let half = PAPER_BOX_M / 2.0;
    let square = |t: &ObjectTemplate, cx: f64, cy: f64| Placement {
        x_m: around(t.x_m, cx, half),
        y_m: around(t.y_m, cy, half),
        yaw_deg: around(t.yaw_deg, middle(t.yaw_deg), PAPER_YAW_DEG),
    };
    // Named objects at their middles first: the distractors make way for them.
    let mut placed: Vec<Option<Placement>> = file
        .objects
        .iter()
        .map(|t| (!t.distractor).then(|| square(t, middle(t.x_m), middle(t.y_m))))
        .collect();
    // The square centres a distractor may take: its range's, on a 1 cm-or-finer grid.
    let centres = |[lo, hi]: [f64; 2]| -> Vec<f64> {
        let (a, b) = (lo + half, hi - half);
        if b <= a {
            return vec![middle([lo, hi])];
        }
        let steps = ((b - a) / 0.01).ceil().max(1.0) as usize;
        (0..=steps)
            .map(|k| a + (b - a) * k as f64 / steps as f64)
            .collect()
    };
    for (i, t) in file.objects.iter().enumerate() {
        if !t.distractor {
            continue;
        }
        let r = kinds[i].footprint_radius_m();
        let (mx, my) = (middle(t.x_m), middle(t.y_m));
        // Nearest the middle among the squares from which no layout crowds another object
        // (clearance >= 0); when there is none, the square with the most clearance.
        let mut best: Option<((u8, f64), Placement)> = None;
        for &cx in &centres(t.x_m) {
            for &cy in &centres(t.y_m) {
                let p = square(t, cx, cy);
                let clearance = placed
                    .iter()
                    .zip(kinds)
                    .filter_map(|(o, kind)| o.map(|o| (o, kind)))
                    .map(|(o, kind)| {
                        p.gap_m(&o) - r - kind.footprint_radius_m() - file.min_separation_m
                    })
                    .fold(f64::INFINITY, f64::min);
                let key = if clearance >= 0.0 {
                    (0, (cx - mx).hypot(cy - my))
                } else {
                    (1, -clearance)
                };
                if best.is_none_or(|(k, _)| key < k) {
                    best = Some((key, p));
                }
            }
        }
        placed[i] = best.map(|(_, p)| p);
    }
    placed
        .into_iter()
        .zip(as_written)
        .map(|(p, w)| p.unwrap_or(w))
        .collect()
}

/// Which part of the family a task belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// Adapted from five demonstrations and evaluated; never in the pretraining corpus.
    Eval,
    /// Stage I pretraining corpus.
    Pretrain,
}

impl std::fmt::Display for Split {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Eval => "eval",
            Self::Pretrain => "pretrain",
        })
    }
}

/// A colour: a palette name or `[r, g, b, a]` in 0..1.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Color {
    Name(String),
    Rgba([f64; 4]),
}

/// The named colours task files may use.
pub const PALETTE: [(&str, [f64; 4]); 12] = [
    ("red", [0.85, 0.12, 0.1, 1.0]),
    ("green", [0.15, 0.65, 0.2, 1.0]),
    ("blue", [0.12, 0.3, 0.85, 1.0]),
    ("yellow", [0.95, 0.85, 0.1, 1.0]),
    ("orange", [0.98, 0.5, 0.05, 1.0]),
    ("purple", [0.55, 0.2, 0.7, 1.0]),
    ("pink", [0.95, 0.5, 0.7, 1.0]),
    ("cyan", [0.1, 0.75, 0.8, 1.0]),
    ("white", [0.92, 0.92, 0.9, 1.0]),
    ("black", [0.08, 0.08, 0.08, 1.0]),
    ("gray", [0.5, 0.5, 0.5, 1.0]),
    ("brown", [0.45, 0.28, 0.12, 1.0]),
];

impl Color {
    fn rgba(&self, field: &str) -> Result<[f64; 4], String> {
        match self {
            Self::Name(name) => PALETTE
                .iter()
                .find(|(n, _)| n == name)
                .map(|(_, rgba)| *rgba)
                .ok_or_else(|| {
                    let names: Vec<_> = PALETTE.iter().map(|(n, _)| *n).collect();
                    format!(
                        "{field}: unknown colour {name:?} (one of {})",
                        names.join(", ")
                    )
                }),
            Self::Rgba(rgba) => {
                if rgba.iter().all(|c| (0.0..=1.0).contains(c)) {
                    Ok(*rgba)
                } else {
                    Err(format!(
                        "{field}: rgba values must be in 0..1, got {rgba:?}"
                    ))
                }
            }
        }
    }
}

/// An object as written in a task file: its shape and where the seed may place it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectTemplate {
    pub name: String,
    /// block, cylinder, ball, bowl, zone or button.
    pub kind: String,
    /// Dimensions, m: block [x, y, z]; cylinder [diameter, height]; ball [diameter];
    /// bowl [diameter, height]; zone [x, y]; button [diameter, travel].
    pub size_m: Vec<f64>,
    pub color: Color,
    /// Mass of free objects, kg (default 0.05; bowls 0.2).
    #[serde(default)]
    pub mass_kg: Option<f64>,
    /// Range of the x position in base_link, m.
    pub x_m: [f64; 2],
    /// Range of the y position in base_link, m.
    pub y_m: [f64; 2],
    /// Range of the rotation about z, degrees.
    #[serde(default)]
    pub yaw_deg: [f64; 2],
    /// Not mentioned by the instruction: there to be ignored.
    #[serde(default)]
    pub distractor: bool,
}

/// A success condition over the simulator's ground truth (all of a task's must hold).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Predicate {
    /// `object` rests inside the bowl `container`, released.
    Inside { object: String, container: String },
    /// `object` rests on top of `base`, released.
    OnTop { object: String, base: String },
    /// `object`'s centre is inside the zone `zone`, on the table, released.
    InZone { object: String, zone: String },
    /// The button `button` is pressed past 60% of its travel.
    Pressed { button: String },
    /// `object` is held at least `height_m` above the table.
    Lifted { object: String, height_m: f64 },
}

/// Which scripted expert solves the task, and on what.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "skill", rename_all = "snake_case", deny_unknown_fields)]
pub enum ExpertSpec {
    /// Grasp `object` and put it into / onto `target` (a bowl, a block or a zone).
    PickPlace { object: String, target: String },
    /// Push `object` along the table into `zone` with the fingers.
    Push { object: String, zone: String },
    /// Press `button` down with the closed fingers.
    Press { button: String },
    /// Grasp `object` and lift it by `height_m`.
    PickLift { object: String, height_m: f64 },
}

/// A task file as written (see `tasks/README.md`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskFile {
    pub id: String,
    pub split: Split,
    /// Instruction variants; a seed picks one.
    pub instructions: Vec<String>,
    /// Simulated seconds an episode may take.
    pub time_limit_s: f64,
    /// Free gap between any two objects' footprints, m.
    #[serde(default = "default_separation")]
    pub min_separation_m: f64,
    pub objects: Vec<ObjectTemplate>,
    pub success: Vec<Predicate>,
    pub expert: ExpertSpec,
}

fn default_separation() -> f64 {
    0.03
}

/// A validated task.
#[derive(Clone, Debug, PartialEq)]
pub struct Task {
    pub file: TaskFile,
    /// Object kinds in file order (parsed from `kind` + `size_m`).
    pub kinds: Vec<ObjectKind>,
    pub rgba: Vec<[f64; 4]>,
    /// Where the task was loaded from (a path, or `embedded:<name>`).
    pub source: String,
    /// The layout tier its seeds are laid out in ([`Task::in_tier`]).
    pub tier: Tier,
    /// Where the tier lets each object stand, in file order.
    placements: Vec<Placement>,
}

/// A task laid out for one seed: what the simulator builds and the episode's instruction.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Layout {
    pub task_id: String,
    pub seed: u64,
    pub instruction: String,
    pub objects: Vec<ObjectSpec>,
    /// The tier it was laid out in.
    #[serde(default)]
    pub tier: Tier,
}

/// A task file that cannot be used; says which file and which field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TaskError {
    #[error("{file}: {message}")]
    Invalid { file: String, message: String },
    #[error("unknown task {id:?}; known: {known}")]
    Unknown { id: String, known: String },
    #[error(
        "task {id}: no layout found for seed {seed} after {tries} tries (objects do not fit with min_separation_m)"
    )]
    NoLayout { id: String, seed: u64, tries: u32 },
}

impl Task {
    /// Parses and validates one task file's text; `source` names it in errors.
    pub fn from_toml(text: &str, source: &str) -> Result<Self, TaskError> {
        let invalid = |message: String| TaskError::Invalid {
            file: source.to_owned(),
            message,
        };
        let file: TaskFile = toml::from_str(text).map_err(|e| invalid(e.to_string()))?;
        let (kinds, rgba) = validate(&file).map_err(invalid)?;
        let placements = placements(&file, &kinds, Tier::Wide);
        Ok(Self {
            file,
            kinds,
            rgba,
            source: source.to_owned(),
            tier: Tier::Wide,
            placements,
        })
    }

    /// The same task laid out in `tier` (the file's ranges stay as written).
    pub fn in_tier(&self, tier: Tier) -> Self {
        Self {
            tier,
            placements: placements(&self.file, &self.kinds, tier),
            ..self.clone()
        }
    }

    /// Where the task's tier lets each object stand, in file order: the file's ranges in the
    /// `wide` tier; in the `paper` tier a [`PAPER_BOX_M`] square at the middle of each range
    /// (cut to the range where it is narrower) and yaw within [`PAPER_YAW_DEG`] of its middle,
    /// except that a distractor takes, of the squares within its range from which no layout can
    /// crowd an object placed before it, the one nearest its middle (the one with the most room
    /// when none is clear).
    pub fn placements(&self) -> &[Placement] {
        &self.placements
    }

    /// A stable number for the task id, mixed into seeds so that tasks sharing a seed differ.
    pub fn id_hash(&self) -> u64 {
        fnv1a(self.id())
    }

    pub fn id(&self) -> &str {
        &self.file.id
    }

    pub fn split(&self) -> Split {
        self.file.split
    }

    /// The kind of the object `name`.
    pub fn kind_of(&self, name: &str) -> Option<&ObjectKind> {
        let i = self.file.objects.iter().position(|o| o.name == name)?;
        self.kinds.get(i)
    }

    /// Lays the scene out for `seed`: the same task and seed always give the same layout.
    pub fn layout(&self, seed: u64) -> Result<Layout, TaskError> {
        const TRIES: u32 = 200;
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ fnv1a(self.id()));
        let instruction =
            self.file.instructions[rng.random_range(0..self.file.instructions.len())].clone();
        'attempt: for _ in 0..TRIES {
            let mut objects: Vec<ObjectSpec> = Vec::with_capacity(self.kinds.len());
            for (((t, kind), rgba), place) in self
                .file
                .objects
                .iter()
                .zip(&self.kinds)
                .zip(&self.rgba)
                .zip(&self.placements)
            {
                let x = uniform(&mut rng, place.x_m);
                let y = uniform(&mut rng, place.y_m);
                let yaw = uniform(&mut rng, place.yaw_deg).to_radians();
                let r = kind.footprint_radius_m();
                for (other, other_kind) in objects.iter().zip(&self.kinds) {
                    let d = (x - other.position_m[0]).hypot(y - other.position_m[1]);
                    if d < r + other_kind.footprint_radius_m() + self.file.min_separation_m {
                        continue 'attempt;
                    }
                }
                objects.push(ObjectSpec {
                    name: t.name.clone(),
                    kind: *kind,
                    rgba: *rgba,
                    mass_kg: t.mass_kg.unwrap_or(match kind {
                        ObjectKind::Bowl { .. } => 0.2,
                        _ => 0.05,
                    }),
                    position_m: [x, y, kind.rest_height_m()],
                    yaw_rad: yaw,
                });
            }
            return Ok(Layout {
                task_id: self.id().to_owned(),
                seed,
                instruction,
                objects,
                tier: self.tier,
            });
        }
        Err(TaskError::NoLayout {
            id: self.id().to_owned(),
            seed,
            tries: TRIES,
        })
    }
}

fn uniform(rng: &mut ChaCha8Rng, [lo, hi]: [f64; 2]) -> f64 {
    if hi > lo {
        rng.random_range(lo..hi)
    } else {
        lo
    }
}

/// FNV-1a: a stable hash of the task id (std's hasher may change between releases).
fn fnv1a(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

fn parse_kind(t: &ObjectTemplate, field: &str) -> Result<ObjectKind, String> {
    let want = |n: usize, what: &str| {
        if t.size_m.len() == n {
            Ok(())
        } else {
            Err(format!(
                "{field}.size_m: a {} takes {n} values ({what}), got {}",
                t.kind,
                t.size_m.len()
            ))
        }
    };
    let s = &t.size_m;
    let kind = match t.kind.as_str() {
        "block" => {
            want(3, "x, y, z")?;
            ObjectKind::Block {
                size_m: [s[0], s[1], s[2]],
            }
        }
        "cylinder" => {
            want(2, "diameter, height")?;
            ObjectKind::Cylinder {
                diameter_m: s[0],
                height_m: s[1],
            }
        }
        "ball" => {
            want(1, "diameter")?;
            ObjectKind::Ball { diameter_m: s[0] }
        }
        "bowl" => {
            want(2, "diameter, height")?;
            ObjectKind::Bowl {
                diameter_m: s[0],
                height_m: s[1],
            }
        }
        "zone" => {
            want(2, "x, y")?;
            ObjectKind::Zone {
                size_m: [s[0], s[1]],
            }
        }
        "button" => {
            want(2, "diameter, travel")?;
            ObjectKind::Button {
                diameter_m: s[0],
                travel_m: s[1],
            }
        }
        other => {
            return Err(format!(
                "{field}.kind: unknown kind {other:?} (block, cylinder, ball, bowl, zone, button)"
            ));
        }
    };
    kind.validate(&format!("{field}.size_m"))?;
    Ok(kind)
}

type Parsed = (Vec<ObjectKind>, Vec<[f64; 4]>);

fn validate(file: &TaskFile) -> Result<Parsed, String> {
    if file.id.is_empty()
        || !file
            .id
            .chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_')
    {
        return Err(format!(
            "id: {:?} must be non-empty lowercase letters, digits and '_'",
            file.id
        ));
    }
    if file.instructions.is_empty() || file.instructions.iter().any(|i| i.trim().is_empty()) {
        return Err("instructions: at least one non-empty instruction is needed".into());
    }
    if !(file.time_limit_s.is_finite() && file.time_limit_s > 0.0 && file.time_limit_s <= 600.0) {
        return Err(format!(
            "time_limit_s: {} must be in (0, 600] s",
            file.time_limit_s
        ));
    }
    if !(file.min_separation_m.is_finite() && (0.0..=0.2).contains(&file.min_separation_m)) {
        return Err(format!(
            "min_separation_m: {} must be in [0, 0.2] m",
            file.min_separation_m
        ));
    }
    let mut names = HashSet::new();
    let mut kinds = Vec::new();
    let mut rgba = Vec::new();
    for (i, t) in file.objects.iter().enumerate() {
        let field = format!("objects[{i}] ({})", t.name);
        if t.name.is_empty()
            || !t
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_')
        {
            return Err(format!(
                "{field}.name: must be non-empty letters, digits and '_'"
            ));
        }
        if !names.insert(t.name.as_str()) {
            return Err(format!("{field}.name: {:?} appears twice", t.name));
        }
        let kind = parse_kind(t, &field)?;
        for (axis, [lo, hi], bound) in [
            ("x_m", t.x_m, 1.0),
            ("y_m", t.y_m, 1.0),
            ("yaw_deg", t.yaw_deg, 360.0),
        ] {
            if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                return Err(format!("{field}.{axis}: [{lo}, {hi}] is not a range"));
            }
            if lo < -bound || hi > bound {
                return Err(format!(
                    "{field}.{axis}: [{lo}, {hi}] leaves -{bound}..{bound}"
                ));
            }
        }
        // The rectangle of positions must stay within the arm's reach over the table.
        let near = clamp_to(0.0, t.x_m).hypot(clamp_to(0.0, t.y_m));
        let far_x = t.x_m[0].abs().max(t.x_m[1].abs());
        let far_y = t.y_m[0].abs().max(t.y_m[1].abs());
        let far = far_x.hypot(far_y);
        if near < MIN_REACH_M || far > MAX_REACH_M {
            return Err(format!(
                "{field}: placement x_m {:?}, y_m {:?} leaves the reachable ring {MIN_REACH_M}..{MAX_REACH_M} m from the base",
                t.x_m, t.y_m
            ));
        }
        // The whole footprint on the table and clear of the robot's base.
        let r = kind.footprint_radius_m();
        if t.x_m[0] - r < TABLE_X_M[0]
            || t.x_m[1] + r > TABLE_X_M[1]
            || t.y_m[0] - r < TABLE_Y_M[0]
            || t.y_m[1] + r > TABLE_Y_M[1]
        {
            return Err(format!(
                "{field}: placement x_m {:?}, y_m {:?} with a {r:.3} m footprint leaves the table (x {TABLE_X_M:?}, y {TABLE_Y_M:?} m)",
                t.x_m, t.y_m
            ));
        }
        if near - r < BASE_CLEARANCE_M {
            return Err(format!(
                "{field}: placement x_m {:?}, y_m {:?} puts its {r:.3} m footprint within {BASE_CLEARANCE_M} m of the robot base's axis",
                t.x_m, t.y_m
            ));
        }
        if let Some(m) = t.mass_kg
            && !(m.is_finite() && (MIN_MASS_KG..=2.0).contains(&m))
        {
            return Err(format!(
                "{field}.mass_kg: {m} must be in [{MIN_MASS_KG}, 2] kg"
            ));
        }
        rgba.push(t.color.rgba(&format!("{field}.color"))?);
        kinds.push(kind);
    }
    let kind_of = |name: &str| {
        file.objects
            .iter()
            .position(|o| o.name == name)
            .map(|i| kinds[i])
    };
    let expect =
        |field: &str, name: &str, ok: &dyn Fn(&ObjectKind) -> bool, what: &str| match kind_of(name)
        {
            None => Err(format!("{field}: no object named {name:?}")),
            Some(k) if !ok(&k) => Err(format!(
                "{field}: {name:?} is a {}, expected {what}",
                k.name()
            )),
            Some(_) => Ok(()),
        };
    let graspable = |k: &ObjectKind| k.grasp_width_m().is_some_and(|w| w <= 0.07);
    let is = |want: &'static str| move |k: &ObjectKind| k.name() == want;
    let support =
        |k: &ObjectKind| matches!(k, ObjectKind::Block { .. } | ObjectKind::Cylinder { .. });
    if file.success.is_empty() {
        return Err("success: at least one predicate is needed".into());
    }
    for (i, p) in file.success.iter().enumerate() {
        let f = format!("success[{i}]");
        match p {
            Predicate::Inside { object, container } => {
                expect(
                    &format!("{f}.object"),
                    object,
                    &|k| k.is_free(),
                    "a free object",
                )?;
                expect(&format!("{f}.container"), container, &is("bowl"), "a bowl")?;
            }
            Predicate::OnTop { object, base } => {
                expect(
                    &format!("{f}.object"),
                    object,
                    &graspable,
                    "a graspable object",
                )?;
                expect(&format!("{f}.base"), base, &support, "a block or cylinder")?;
            }
            Predicate::InZone { object, zone } => {
                expect(
                    &format!("{f}.object"),
                    object,
                    &|k| k.is_free(),
                    "a free object",
                )?;
                expect(&format!("{f}.zone"), zone, &is("zone"), "a zone")?;
            }
            Predicate::Pressed { button } => {
                expect(&format!("{f}.button"), button, &is("button"), "a button")?;
            }
            Predicate::Lifted { object, height_m } => {
                expect(
                    &format!("{f}.object"),
                    object,
                    &|k| k.is_free(),
                    "a free object",
                )?;
                if !(height_m.is_finite() && *height_m > 0.0 && *height_m < 0.4) {
                    return Err(format!("{f}.height_m: {height_m} must be in (0, 0.4) m"));
                }
            }
        }
    }
    match &file.expert {
        ExpertSpec::PickPlace { object, target } => {
            expect(
                "expert.object",
                object,
                &graspable,
                "a graspable object (<= 70 mm wide)",
            )?;
            expect(
                "expert.target",
                target,
                &|k| matches!(k, ObjectKind::Bowl { .. } | ObjectKind::Zone { .. }) || support(k),
                "a bowl, zone, block or cylinder",
            )?;
            if object == target {
                return Err("expert: object and target are the same".into());
            }
        }
        ExpertSpec::Push { object, zone } => {
            expect(
                "expert.object",
                object,
                &|k| matches!(k, ObjectKind::Block { .. } | ObjectKind::Cylinder { .. }),
                "a block or cylinder",
            )?;
            expect("expert.zone", zone, &is("zone"), "a zone")?;
        }
        ExpertSpec::Press { button } => {
            expect("expert.button", button, &is("button"), "a button")?;
        }
        ExpertSpec::PickLift { object, height_m } => {
            expect(
                "expert.object",
                object,
                &graspable,
                "a graspable object (<= 70 mm wide)",
            )?;
            if !(height_m.is_finite() && *height_m > 0.0 && *height_m < 0.3) {
                return Err(format!("expert.height_m: {height_m} must be in (0, 0.3) m"));
            }
        }
    }
    Ok((kinds, rgba))
}

fn clamp_to(v: f64, [lo, hi]: [f64; 2]) -> f64 {
    v.clamp(lo, hi)
}
