//! Success predicates over the simulator's ground truth.

use nalgebra::Vector3;

use crate::scene::{ObjectKind, WorldState};
use crate::spec::{Predicate, Task};

/// How long every predicate must hold together before the episode counts as a success, s
/// (a block dropped on the rim of a bowl is inside for an instant while it bounces out).
pub const HOLD_S: f64 = 0.3;

/// The robot's side of what a predicate may need: where the TCP is and how wide the gripper is
/// open (a placement only counts once the object has been let go).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Gripper {
    pub tcp_m: Vector3<f64>,
    pub opening_m: f64,
}

/// One predicate's verdict, with the measured values behind it for logs.
#[derive(Clone, Debug, PartialEq)]
pub struct Verdict {
    pub holds: bool,
    pub detail: String,
}

/// Evaluates every predicate of `task` now.
pub fn evaluate(task: &Task, world: &WorldState, gripper: &Gripper) -> Vec<Verdict> {
    task.file
        .success
        .iter()
        .map(|p| evaluate_one(task, p, world, gripper))
        .collect()
}

fn missing(name: &str) -> Verdict {
    Verdict {
        holds: false,
        detail: format!("no state for {name:?}"),
    }
}

fn released(kind: &ObjectKind, position: &Vector3<f64>, gripper: &Gripper) -> bool {
    let far = (gripper.tcp_m - position).norm() > kind.footprint_radius_m() + 0.03;
    let open = kind
        .grasp_width_m()
        .is_none_or(|w| gripper.opening_m > w + 0.008);
    far || open
}

fn evaluate_one(task: &Task, p: &Predicate, world: &WorldState, gripper: &Gripper) -> Verdict {
    let state = |name: &str| world.object(name).zip(task.kind_of(name));
    match p {
        Predicate::Inside { object, container } => {
            let (Some((o, ok)), Some((c, ck))) = (state(object), state(container)) else {
                return missing(object);
            };
            let ObjectKind::Bowl {
                diameter_m,
                height_m,
            } = *ck
            else {
                return missing(container);
            };
            let (po, pc) = (o.position(), c.position());
            let dxy = (po.xy() - pc.xy()).norm();
            let inner = diameter_m / 2.0 - crate::scene::BOWL_WALL_M;
            let dz = po.z - pc.z;
            let holds = dxy < inner
                && dz > 0.0
                && dz < height_m + ok.height_m() / 2.0
                && released(ok, &po, gripper);
            Verdict {
                holds,
                detail: format!(
                    "{object} {:.0} mm from the centre of {container} (inner radius {:.0} mm), {:.0} mm above its floor",
                    dxy * 1e3,
                    inner * 1e3,
                    dz * 1e3
                ),
            }
        }
        Predicate::OnTop { object, base } => {
            let (Some((o, ok)), Some((b, bk))) = (state(object), state(base)) else {
                return missing(object);
            };
            let (po, pb) = (o.position(), b.position());
            let dxy = (po.xy() - pb.xy()).norm();
            let reach = bk.grasp_width_m().unwrap_or(0.04) / 2.0;
            let want_dz = bk.height_m() / 2.0 + ok.height_m() / 2.0;
            let dz = po.z - pb.z;
            let base_on_table = (pb.z - bk.rest_height_m()).abs() < 0.01;
            let holds = dxy < reach
                && (dz - want_dz).abs() < 0.012
                && base_on_table
                && released(ok, &po, gripper);
            Verdict {
                holds,
                detail: format!(
                    "{object} {:.0} mm off the axis of {base} (allowed {:.0}), {:.0} mm above it (resting: {:.0})",
                    dxy * 1e3,
                    reach * 1e3,
                    dz * 1e3,
                    want_dz * 1e3
                ),
            }
        }
        Predicate::InZone { object, zone } => {
            let (Some((o, ok)), Some((z, zk))) = (state(object), state(zone)) else {
                return missing(object);
            };
            let ObjectKind::Zone { size_m } = *zk else {
                return missing(zone);
            };
            // The object's centre in the zone's frame.
            let local = z.orientation().inverse() * (o.position() - z.position());
            let inside = local.x.abs() <= size_m[0] / 2.0 && local.y.abs() <= size_m[1] / 2.0;
            let on_table = (o.position_m[2] - ok.rest_height_m()).abs() < 0.01;
            Verdict {
                holds: inside && on_table && released(ok, &o.position(), gripper),
                detail: format!(
                    "{object} at ({:.0}, {:.0}) mm in {zone}'s frame (half size {:.0} x {:.0} mm), {} the table",
                    local.x * 1e3,
                    local.y * 1e3,
                    size_m[0] * 500.0,
                    size_m[1] * 500.0,
                    if on_table { "on" } else { "off" }
                ),
            }
        }
        Predicate::Pressed { button } => {
            let Some((b, ObjectKind::Button { travel_m, .. })) = state(button) else {
                return missing(button);
            };
            let depth = -b.joint_m.unwrap_or(0.0);
            Verdict {
                holds: depth >= 0.6 * travel_m,
                detail: format!(
                    "{button} pressed {:.1} of {:.1} mm",
                    depth * 1e3,
                    travel_m * 1e3
                ),
            }
        }
        Predicate::Lifted { object, height_m } => {
            let Some((o, ok)) = state(object) else {
                return missing(object);
            };
            let lift = o.position_m[2] - ok.rest_height_m();
            Verdict {
                holds: lift >= *height_m,
                detail: format!(
                    "{object} {:.0} mm above the table (needed {:.0})",
                    lift * 1e3,
                    height_m * 1e3
                ),
            }
        }
    }
}

/// Tracks an episode's success: every predicate holding together for [`HOLD_S`] latches it.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SuccessTracker {
    holding_since_s: Option<f64>,
    succeeded_at_s: Option<f64>,
    last: Vec<Verdict>,
}

impl SuccessTracker {
    pub fn new() -> Self {
        Self::default()
    }

    /// Feeds one observation; returns whether the episode has succeeded (latched).
    pub fn update(&mut self, task: &Task, world: &WorldState, gripper: &Gripper) -> bool {
        self.last = evaluate(task, world, gripper);
        if self.succeeded_at_s.is_some() {
            return true;
        }
        if self.last.iter().all(|v| v.holds) {
            let since = *self.holding_since_s.get_or_insert(world.time_s);
            if world.time_s - since >= HOLD_S - 1e-9 {
                self.succeeded_at_s = Some(world.time_s);
            }
        } else {
            self.holding_since_s = None;
        }
        self.succeeded_at_s.is_some()
    }

    /// When the episode succeeded (simulation time), if it has.
    pub fn succeeded_at_s(&self) -> Option<f64> {
        self.succeeded_at_s
    }

    /// The verdicts of the last update.
    pub fn verdicts(&self) -> &[Verdict] {
        &self.last
    }
}
