//! What stands on the table: objects as the simulator builds them, and their ground-truth state.
//!
//! Positions are in `base_link` (the robot base on the table top, z = 0 is the table surface).

use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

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
