//! What stands on the table: objects as the simulator builds them, and their ground-truth state.
//!
//! Positions are in `base_link` (the robot base on the table top, z = 0 is the table surface).

use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::spec::{Task, Tier};

/// Wall thickness of a bowl, m.
pub const BOWL_WALL_M: f64 = 0.006;
/// Height of a button's housing (the cap sits on top of it), m.
pub const BUTTON_HOUSING_M: f64 = 0.02;
/// Height of a button's cap above the housing when released, m.
pub const BUTTON_CAP_M: f64 = 0.015;

/// The shape of an object, with its full dimensions in metres.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ObjectKind {
    /// A free box, `size_m` = [x, y, z].
    Block { size_m: [f64; 3] },
    /// A free upright cylinder.
    Cylinder { diameter_m: f64, height_m: f64 },
    /// A free sphere.
    Ball { diameter_m: f64 },
    /// A free round open container (floor + wall ring).
    Bowl { diameter_m: f64, height_m: f64 },
    /// A flat coloured region on the table (visual only, objects slide over it).
    Zone { size_m: [f64; 2] },
    /// A fixed push button: a cap on a spring-loaded slide joint (`<name>_press`).
    Button { diameter_m: f64, travel_m: f64 },
}

impl ObjectKind {
    /// The name used in task files.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Block { .. } => "block",
            Self::Cylinder { .. } => "cylinder",
            Self::Ball { .. } => "ball",
            Self::Bowl { .. } => "bowl",
            Self::Zone { .. } => "zone",
            Self::Button { .. } => "button",
        }
    }

    /// Height of the body origin above the table when resting on it, m.
    pub fn rest_height_m(&self) -> f64 {
        match *self {
            Self::Block { size_m } => size_m[2] / 2.0,
            Self::Cylinder { height_m, .. } => height_m / 2.0,
            Self::Ball { diameter_m } => diameter_m / 2.0,
            // Origins on the table surface.
            Self::Bowl { .. } | Self::Zone { .. } | Self::Button { .. } => 0.0,
        }
    }

    /// Height of the top above the body origin, m (a button: its released cap).
    pub fn top_above_origin_m(&self) -> f64 {
        match *self {
            Self::Block { size_m } => size_m[2] / 2.0,
            Self::Cylinder { height_m, .. } => height_m / 2.0,
            Self::Ball { diameter_m } => diameter_m / 2.0,
            Self::Bowl { height_m, .. } => height_m,
            Self::Zone { .. } => 0.0,
            Self::Button { .. } => BUTTON_HOUSING_M + BUTTON_CAP_M,
        }
    }

    /// Full height, m.
    pub fn height_m(&self) -> f64 {
        match *self {
            Self::Block { size_m } => size_m[2],
            Self::Cylinder { height_m, .. } => height_m,
            Self::Ball { diameter_m } => diameter_m,
            Self::Bowl { height_m, .. } => height_m,
            Self::Zone { .. } => 0.0,
            Self::Button { .. } => BUTTON_HOUSING_M + BUTTON_CAP_M,
        }
    }

    /// Radius of the circle around the origin that holds the footprint, m.
    pub fn footprint_radius_m(&self) -> f64 {
        match *self {
            Self::Block { size_m } => size_m[0].hypot(size_m[1]) / 2.0,
            Self::Cylinder { diameter_m, .. } | Self::Ball { diameter_m } => diameter_m / 2.0,
            Self::Bowl { diameter_m, .. } => diameter_m / 2.0,
            Self::Zone { size_m } => size_m[0].hypot(size_m[1]) / 2.0,
            Self::Button { diameter_m, .. } => diameter_m * 0.65,
        }
    }

    /// Whether it moves freely (has a free joint).
    pub fn is_free(&self) -> bool {
        matches!(
            self,
            Self::Block { .. } | Self::Cylinder { .. } | Self::Ball { .. } | Self::Bowl { .. }
        )
    }

    /// Whether a parallel gripper can pick it up: its width across the pads (the narrower
    /// horizontal extent), m.
    pub fn grasp_width_m(&self) -> Option<f64> {
        match *self {
            Self::Block { size_m } => Some(size_m[0].min(size_m[1])),
            Self::Cylinder { diameter_m, .. } | Self::Ball { diameter_m } => Some(diameter_m),
            _ => None,
        }
    }

    /// Checks the dimensions; `field` names the object in messages.
    pub fn validate(&self, field: &str) -> Result<(), String> {
        let dims: Vec<f64> = match *self {
            Self::Block { size_m } => size_m.to_vec(),
            Self::Cylinder {
                diameter_m,
                height_m,
            } => vec![diameter_m, height_m],
            Self::Ball { diameter_m } => vec![diameter_m],
            Self::Bowl {
                diameter_m,
                height_m,
            } => vec![diameter_m, height_m],
            Self::Zone { size_m } => size_m.to_vec(),
            Self::Button {
                diameter_m,
                travel_m,
            } => vec![diameter_m, travel_m],
        };
        if let Some(bad) = dims
            .iter()
            .find(|d| !d.is_finite() || **d <= 0.0 || **d > 0.4)
        {
            return Err(format!("{field}: dimension {bad} m is outside (0, 0.4] m"));
        }
        if let Self::Bowl { diameter_m, .. } = *self
            && diameter_m < 4.0 * BOWL_WALL_M
        {
            return Err(format!(
                "{field}: bowl diameter {diameter_m} m is too small"
            ));
        }
        if let Self::Button { travel_m, .. } = *self
            && travel_m >= BUTTON_CAP_M
        {
            return Err(format!(
                "{field}: button travel {travel_m} m must be below the cap height {BUTTON_CAP_M} m"
            ));
        }
        Ok(())
    }
}

/// One object of a laid-out scene (also the JSON of a `sim/reset` request's objects). Unknown
/// fields are refused by the flattened [`ObjectKind`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObjectSpec {
    /// Unique within the scene; the MuJoCo body name.
    pub name: String,
    #[serde(flatten)]
    pub kind: ObjectKind,
    pub rgba: [f64; 4],
    /// Mass of free objects, kg.
    pub mass_kg: f64,
    /// Position of the body origin in base_link, m.
    pub position_m: [f64; 3],
    /// Rotation about z, rad.
    pub yaw_rad: f64,
}

/// Ground truth of one object (simulator only): success checks and experts read it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObjectState {
    pub name: String,
    pub position_m: [f64; 3],
    /// Orientation as a unit quaternion x, y, z, w.
    pub orientation_xyzw: [f64; 4],
    /// Position of the object's joint, where it has one (a button's press depth is `-value`), m.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub joint_m: Option<f64>,
}

impl ObjectState {
    pub fn position(&self) -> Vector3<f64> {
        Vector3::from(self.position_m)
    }

    pub fn orientation(&self) -> UnitQuaternion<f64> {
        let [x, y, z, w] = self.orientation_xyzw;
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z))
    }

    /// Rotation about the world z of the object's x axis, rad.
    pub fn yaw_rad(&self) -> f64 {
        let x = self.orientation() * Vector3::x();
        x.y.atan2(x.x)
    }
}

/// What the simulator answers on `sim/objects`: the time and every object's state.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct WorldState {
    pub time_s: f64,
    pub objects: Vec<ObjectState>,
}

impl WorldState {
    pub fn object(&self, name: &str) -> Option<&ObjectState> {
        self.objects.iter().find(|o| o.name == name)
    }
}

/// A `sim/reset` request (JSON), the one type both the simulator and its clients use: either a
/// task and seed (the task's layout for that seed), or explicit objects (replacing the current
/// ones), or nothing (the same scene again); optionally the arm's joints. The scene is rebuilt
/// and time restarts at 0. Unknown fields are refused.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResetRequest {
    /// A task id (`fiveshot tasks list`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub task: Option<String>,
    /// The scene seed: lays out `task`; echoed back with explicit objects.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// The layout tier of `task` (the simulator's `--tier` when absent).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tier: Option<Tier>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub objects: Option<Vec<ObjectSpec>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub joints: Option<[f64; 6]>,
}

impl ResetRequest {
    /// The layout of `task` for `seed`, in the task's tier.
    pub fn task(task: &Task, seed: u64) -> Self {
        Self {
            task: Some(task.id().to_owned()),
            seed: Some(seed),
            tier: Some(task.tier),
            ..Self::default()
        }
    }

    pub fn to_json(&self) -> Vec<u8> {
        serde_json::to_vec(self).unwrap_or_default()
    }

    /// Parses a request; an empty payload is the default (the same scene again).
    pub fn from_json(payload: &[u8]) -> Result<Self, String> {
        if payload.is_empty() {
            return Ok(Self::default());
        }
        serde_json::from_slice(payload).map_err(|e| format!("reset request: {e}"))
    }
}

/// The simulator's reply to a `sim/reset`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ResetReply {
    /// Simulated time after the reset (0).
    pub time_s: f64,
    pub task: Option<String>,
    pub seed: Option<u64>,
    /// The tier the task was laid out in, when the request named a task.
    #[serde(default)]
    pub tier: Option<Tier>,
    /// The instruction of the task's layout, when the request named a task.
    pub instruction: Option<String>,
    /// Objects in the rebuilt scene.
    pub objects: usize,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The `sim/reset` contract: what the clients send is what the simulator parses, unknown
    /// fields are refused, an empty payload is the same scene again, and the simulator's reply
    /// reads back as the clients' type.
    #[test]
    fn reset_request_and_reply_round_trip() {
        let registry = crate::Registry::embedded().unwrap();
        let task = registry.task("bowl_red_block").unwrap();
        let request = ResetRequest::task(&task.in_tier(Tier::Paper), 7);
        assert_eq!(
            String::from_utf8(request.to_json()).unwrap(),
            r#"{"task":"bowl_red_block","seed":7,"tier":"paper"}"#
        );
        assert_eq!(
            ResetRequest::from_json(&request.to_json()).unwrap(),
            request
        );
        assert_eq!(
            ResetRequest::from_json(b"").unwrap(),
            ResetRequest::default()
        );
        let err = ResetRequest::from_json(br#"{"task":"x","layout":"paper"}"#).unwrap_err();
        assert!(err.contains("unknown field `layout`"), "{err}");
        let reply: ResetReply = serde_json::from_str(
            r#"{"time_s":0.0,"task":"bowl_red_block","seed":7,"instruction":"put the red block in the bowl","objects":3}"#,
        )
        .unwrap();
        assert_eq!(reply.objects, 3);
        assert_eq!(
            reply.instruction.as_deref(),
            Some("put the red block in the bowl")
        );
    }
}
