//! Per-episode variation of corpus episodes beyond the task's own seeded layout: what makes a
//! corpus teach more than the tasks' files spell out (docs/CORPUS.md, "Variation").
//!
//! - **Distractors**: every scene gets one more free object (a block or a cylinder) where it
//!   fits, and every distractor's colour is drawn from the colours the corpus's instructions
//!   name, never one the scene's own instruction names. So every colour is a target in some
//!   task and a distractor in others, and "the red block" has to be read, not assumed.
//! - **Instructions**: the task's own sentences plus paraphrases from per-skill templates,
//!   never one of the evaluation tasks' sentences.
//! - **Start pose**: the arm starts from the home pose with each joint offset uniformly.
//! - **DART noise** ("DART: Noise Injection for Robust Imitation Learning"): the executed
//!   target's position is offset by a smooth random walk (an Ornstein-Uhlenbeck process,
//!   horizontal) while the recorded target is the expert's own. The expert is closed-loop
//!   (every target is planned from the measured state), so the recorded labels say how to
//!   come back from where the noise pushed the arm: recoveries.
//!
//! Everything is drawn from the episode's seed, so an episode is as reproducible as before.
//! Evaluation tasks are never varied: their episodes (demonstrations, held-out references)
//! look like their evaluation scenes.

use std::collections::BTreeSet;

use fiveshot_tasks::{Color, ExpertSpec, Layout, ObjectKind, ObjectSpec, PALETTE, Task};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// How much variation corpus episodes get.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Variation {
    /// Add one distractor object to each scene and recolour every distractor.
    pub distractors: bool,
    /// Paraphrase instructions from the skill's templates.
    pub paraphrases: bool,
    /// Uniform offset of each joint of the start pose, +- rad (0: the home pose).
    pub start_jitter_rad: f64,
    /// Stationary standard deviation of the DART offset, m, drawn per episode uniformly in
    /// 0..this (0: none), so some episodes are nearly clean and some well perturbed.
    pub dart_noise_m: f64,
    /// Correlation time of the DART offset, s.
    pub dart_tau_s: f64,
}

impl Variation {
    /// The default corpus's.
    pub const DEFAULT: Self = Self {
        distractors: true,
        paraphrases: true,
        start_jitter_rad: 0.15,
        dart_noise_m: 0.01,
        dart_tau_s: 0.5,
    };

    /// None: each task's file and seed alone, as corpora before variation were.
    pub const NONE: Self = Self {
        distractors: false,
        paraphrases: false,
        start_jitter_rad: 0.0,
        dart_noise_m: 0.0,
        dart_tau_s: 0.5,
    };
}

/// One episode's draws.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeVariation {
    pub layout: Layout,
    pub initial_joints: [f64; 6],
    /// The DART offset's standard deviation for this episode, m (0: none).
    pub dart_sigma_m: f64,
    /// Seed of the DART process.
    pub dart_seed: u64,
}

/// What every episode of a corpus draws from.
#[derive(Clone, Debug)]
pub struct VariationPool {
    pub variation: Variation,
    /// Colour names the corpus's instructions use (targets of some task).
    pub colours: Vec<String>,
    /// Sentences no corpus episode may carry: the evaluation tasks'.
    pub forbidden: BTreeSet<String>,
}

/// Name of the object variation adds to a scene.
pub const EXTRA_DISTRACTOR: &str = "extra_distractor";

/// Free gap of the added distractor, m.
const EXTRA_GAP_M: f64 = 0.04;

impl VariationPool {
    /// The pool of `tasks` (the corpus's), keeping clear of `forbidden` sentences.
    pub fn new(variation: Variation, tasks: &[&Task], forbidden: BTreeSet<String>) -> Self {
        let mut colours = BTreeSet::new();
        for task in tasks {
            for (o, kind) in task.file.objects.iter().zip(&task.kinds) {
                if let Color::Name(name) = &o.color
                    && !o.distractor
                    && !matches!(kind, ObjectKind::Bowl { .. })
                {
                    colours.insert(name.clone());
                }
            }
        }
        Self {
            variation,
            colours: colours.into_iter().collect(),
            forbidden,
        }
    }

    /// `task` at `seed`, varied.
    pub fn episode(
        &self,
        task: &Task,
        seed: u64,
        home: [f64; 6],
    ) -> Result<EpisodeVariation, fiveshot_tasks::TaskError> {
        let mut layout = task.layout(seed)?;
        // Episodes of an evaluation task are demonstrations or held-out references for it:
        // they look like its evaluation scenes.
        if task.split() == fiveshot_tasks::Split::Eval {
            return Ok(EpisodeVariation {
                layout,
                initial_joints: home,
                dart_sigma_m: 0.0,
                dart_seed: 0,
            });
        }
        // Its own stream, so the task's layout (and the expert's style) stay what the seed
        // gave before variation.
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ task.id_hash() ^ 0x7a61_7269_6174_696f);
        let v = &self.variation;
        if v.paraphrases {
            let mut options: Vec<String> = task.file.instructions.clone();
            for s in paraphrases(task) {
                if !options.contains(&s) {
                    options.push(s);
                }
            }
            options.retain(|s| !self.forbidden.contains(s));
            if !options.is_empty() {
                layout.instruction = options[rng.random_range(0..options.len())].clone();
            }
        }
        if v.distractors {
            self.vary_distractors(task, &mut layout, &mut rng);
        }
        let mut initial_joints = home;
        if v.start_jitter_rad > 0.0 {
            for q in &mut initial_joints {
                *q += rng.random_range(-v.start_jitter_rad..=v.start_jitter_rad);
            }
        }
        let dart_sigma_m = if v.dart_noise_m > 0.0 {
            rng.random_range(0.0..=v.dart_noise_m)
        } else {
            0.0
        };
        Ok(EpisodeVariation {
            layout,
            initial_joints,
            dart_sigma_m,
            dart_seed: rng.random(),
        })
    }

    fn vary_distractors(&self, task: &Task, layout: &mut Layout, rng: &mut ChaCha8Rng) {
        let named: BTreeSet<&str> = task
            .file
            .objects
            .iter()
            .filter(|o| !o.distractor)
            .filter_map(|o| match &o.color {
                Color::Name(n) => Some(n.as_str()),
                Color::Rgba(_) => None,
            })
            .collect();
        let free: Vec<&str> = self
            .colours
            .iter()
            .map(String::as_str)
            .filter(|c| !named.contains(c))
            .collect();
        if free.is_empty() {
            return;
        }
        let pick = |rng: &mut ChaCha8Rng| rgba_of(free[rng.random_range(0..free.len())]);
        for (o, spec) in task.file.objects.iter().zip(layout.objects.iter_mut()) {
            if o.distractor {
                spec.rgba = pick(rng);
            }
        }
        let kind = if rng.random_bool(0.5) {
            ObjectKind::Block {
                size_m: [0.04, 0.04, 0.04],
            }
        } else {
            ObjectKind::Cylinder {
                diameter_m: 0.04,
                height_m: 0.05,
            }
        };
        let r = kind.footprint_radius_m();
        let rgba = pick(rng);
        for _ in 0..50 {
            let x = rng.random_range(0.22..=0.38);
            let y = rng.random_range(-0.2..=0.2);
            let clear = layout.objects.iter().all(|other| {
                let d = (x - other.position_m[0]).hypot(y - other.position_m[1]);
                d >= r + other.kind.footprint_radius_m() + EXTRA_GAP_M
            });
            if clear {
                layout.objects.push(ObjectSpec {
                    name: EXTRA_DISTRACTOR.into(),
                    kind,
                    rgba,
                    mass_kg: 0.05,
                    position_m: [x, y, kind.rest_height_m()],
                    yaw_rad: rng.random_range(-0.8..=0.8),
                });
                return;
            }
        }
    }
}

fn rgba_of(name: &str) -> [f64; 4] {
    PALETTE
        .iter()
        .find(|(n, _)| *n == name)
        .map_or([0.5, 0.5, 0.5, 1.0], |(_, rgba)| *rgba)
}

/// How an instruction names object `name` of `task`: its palette colour and kind ("red
/// block"), or the bare kind for an unnamed colour.
fn phrase(task: &Task, name: &str) -> Vec<String> {
    let Some(i) = task.file.objects.iter().position(|o| o.name == name) else {
        return vec![name.replace('_', " ")];
    };
    let o = &task.file.objects[i];
    let colour = match &o.color {
        Color::Name(n) => Some(n.as_str()),
        Color::Rgba(_) => None,
    };
    let nouns: &[&str] = match task.kinds[i] {
        ObjectKind::Block { size_m } if (size_m[0] - size_m[1]).abs() < 1e-9 => &["block", "cube"],
        ObjectKind::Block { .. } => &["block"],
        ObjectKind::Cylinder { .. } => &["cylinder"],
        ObjectKind::Ball { .. } => &["ball"],
        // The bowl is the only one in its scene: no colour needed.
        ObjectKind::Bowl { .. } => return vec!["bowl".into()],
        ObjectKind::Zone { .. } => &["zone", "area", "square"],
        ObjectKind::Button { .. } => &["button"],
    };
    nouns
        .iter()
        .map(|n| match colour {
            Some(c) => format!("{c} {n}"),
            None => (*n).to_string(),
        })
        .collect()
}

/// Template sentences for `task`'s skill, with every way of naming its objects.
pub fn paraphrases(task: &Task) -> Vec<String> {
    let (templates, object, target): (&[&str], &str, Option<&str>) = match &task.file.expert {
        ExpertSpec::PickPlace { object, target } => {
            let templates: &[&str] = match task.kind_of(target) {
                Some(ObjectKind::Bowl { .. }) => &[
                    "put the {o} in the {t}",
                    "place the {o} into the {t}",
                    "drop the {o} into the {t}",
                    "move the {o} into the {t}",
                    "pick up the {o} and put it in the {t}",
                    "the {o} goes in the {t}",
                ],
                Some(ObjectKind::Zone { .. }) => &[
                    "put the {o} on the {t}",
                    "place the {o} in the {t}",
                    "carry the {o} to the {t}",
                    "pick up the {o} and set it down on the {t}",
                    "move the {o} onto the {t}",
                ],
                _ => &[
                    "stack the {o} on the {t}",
                    "put the {o} on top of the {t}",
                    "place the {o} onto the {t}",
                    "set the {o} down on the {t}",
                    "pick up the {o} and stack it on the {t}",
                ],
            };
            (templates, object.as_str(), Some(target.as_str()))
        }
        ExpertSpec::Push { object, zone } => (
            &[
                "push the {o} into the {t}",
                "push the {o} to the {t}",
                "slide the {o} onto the {t}",
                "shove the {o} over to the {t}",
                "nudge the {o} into the {t}",
            ],
            object.as_str(),
            Some(zone.as_str()),
        ),
        ExpertSpec::Press { button } => (
            &[
                "press the {o}",
                "push the {o}",
                "push down the {o}",
                "press down on the {o}",
                "hit the {o}",
            ],
            button.as_str(),
            None,
        ),
        ExpertSpec::PickLift { object, .. } => (
            &[
                "lift the {o}",
                "pick up the {o}",
                "raise the {o}",
                "lift the {o} off the table",
                "pick the {o} up",
            ],
            object.as_str(),
            None,
        ),
    };
    let objects = phrase(task, object);
    let targets = target.map_or_else(|| vec![String::new()], |t| phrase(task, t));
    let mut out = Vec::new();
    for tpl in templates {
        for o in &objects {
            for t in &targets {
                let s = tpl.replace("{o}", o).replace("{t}", t);
                if !out.contains(&s) {
                    out.push(s);
                }
            }
        }
    }
    out
}

/// The DART offset: a horizontal Ornstein-Uhlenbeck process with stationary standard
/// deviation `sigma_m` per axis and correlation time `tau_s`, started at 0.
#[derive(Clone, Debug)]
pub struct DartNoise {
    sigma_m: f64,
    tau_s: f64,
    offset: [f64; 2],
    last_s: Option<f64>,
    rng: ChaCha8Rng,
}

impl DartNoise {
    pub fn new(sigma_m: f64, tau_s: f64, seed: u64) -> Self {
        Self {
            sigma_m,
            tau_s: tau_s.max(1e-3),
            offset: [0.0; 2],
            last_s: None,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// The offset (x, y in the base frame, m) at `now_s`, advanced from the last call.
    pub fn offset_at(&mut self, now_s: f64) -> [f64; 2] {
        let dt = self.last_s.map_or(0.0, |t| (now_s - t).max(0.0));
        self.last_s = Some(now_s);
        if dt > 0.0 && self.sigma_m > 0.0 {
            // Exact discretisation: x' = a x + sigma sqrt(1 - a^2) n.
            let a = (-dt / self.tau_s).exp();
            let s = self.sigma_m * (1.0 - a * a).sqrt();
            for o in &mut self.offset {
                *o = a * *o + s * standard_normal(&mut self.rng);
            }
        }
        self.offset
    }
}

/// Box-Muller.
fn standard_normal(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dart_offset_has_the_stationary_spread_and_is_smooth() {
        let mut noise = DartNoise::new(0.01, 0.5, 7);
        let (mut sq, mut n, mut step_sq) = (0.0, 0.0, 0.0);
        let mut prev = noise.offset_at(0.0);
        for i in 1..200_000 {
            let o = noise.offset_at(f64::from(i) * 0.02);
            if i > 1000 {
                sq += o[0] * o[0] + o[1] * o[1];
                n += 2.0;
            }
            step_sq += (o[0] - prev[0]).powi(2);
            prev = o;
        }
        let std = (sq / n).sqrt();
        assert!((std - 0.01).abs() < 0.001, "{std}");
        // 20 ms apart the offset moves by a fraction of its spread: sqrt(2 (1 - a)) sigma,
        // a = exp(-0.02 / 0.5), 0.28 of it.
        let step_rms = (step_sq / 199_999.0).sqrt();
        assert!((step_rms / 0.01 - 0.28).abs() < 0.02, "{step_rms}");
        assert_eq!(DartNoise::new(0.0, 0.5, 1).offset_at(3.0), [0.0, 0.0]);
    }
}
