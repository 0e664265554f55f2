//! The kinematic tree and primitive geometry that both the URDF and the MJCF are written from.
//!
//! Shapes are rough (cylinders and boxes sized like a UR3 and a 2F-85); what is exact is the
//! kinematics: every joint origin comes from the DH table.

use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3};

use crate::{
    BASE_MASS_KG, GRIPPER_BASE_MASS_KG, GRIPPER_FINGER_MASS_KG, GRIPPER_MIMIC_JOINT, JOINT_NAMES,
    LINK_NAMES, RobotDescription, sin_cos_exact,
};

pub(crate) const BASE_LINK: &str = "base_link";
pub(crate) const BASE_LINK_INERTIA: &str = "base_link_inertia";
pub(crate) const UR_BASE: &str = "base";
pub(crate) const TOOL0: &str = "tool0";
pub(crate) const GRIPPER_BASE_LINK: &str = "gripper_base_link";
pub(crate) const FINGER_LINK: &str = "gripper_finger_link";
pub(crate) const MIMIC_FINGER_LINK: &str = "gripper_mimic_finger_link";
pub(crate) const TCP: &str = "tcp";

/// Pad size (half extents, m): 22 mm wide, 7 mm thick, 37 mm tall.
const PAD_HALF_M: [f64; 3] = [0.011, 0.0035, 0.0185];
/// Finger bar half thickness along y, m.
const FINGER_BAR_HALF_Y_M: f64 = 0.005;
/// Where the finger bars start (inside the gripper body), along tool0 z, m.
const FINGER_TOP_Z_M: f64 = 0.095;
/// Gripper coupling (cylinder) height and body (box) half extents, m.
const COUPLING_HEIGHT_M: f64 = 0.012;
const GRIPPER_BODY_HALF_M: [f64; 3] = [0.0275, 0.043, 0.045];
/// The wrist camera housing (visual only): centre and half extents in tool0, m.
pub(crate) const CAMERA_HOUSING_CENTRE_M: [f64; 3] = [-0.05, 0.0, 0.03];
const CAMERA_HOUSING_HALF_M: [f64; 3] = [0.012, 0.021, 0.012];

/// Offset of the upper arm tube along the shoulder-lift axis (UR3: 0.1198 m shoulder offset).
const UPPER_ARM_OFFSET_M: f64 = 0.12;
/// Offset of wrist 1 from the forearm tube along the elbow axis.
const WRIST_1_OFFSET_M: f64 = 0.085;

#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Shape {
    /// Axis along the primitive frame's z.
    Cylinder {
        radius_m: f64,
        half_length_m: f64,
    },
    Box {
        half_m: [f64; 3],
    },
}

impl Shape {
    fn volume_m3(self) -> f64 {
        match self {
            Shape::Cylinder {
                radius_m,
                half_length_m,
            } => std::f64::consts::PI * radius_m * radius_m * 2.0 * half_length_m,
            Shape::Box { half_m: [x, y, z] } => 8.0 * x * y * z,
        }
    }

    /// Inertia about the shape's centre, in its own frame, for a solid of `mass_kg`.
    fn inertia(self, mass_kg: f64) -> Matrix3<f64> {
        match self {
            Shape::Cylinder {
                radius_m: r,
                half_length_m,
            } => {
                let h = 2.0 * half_length_m;
                let side = mass_kg * (3.0 * r * r + h * h) / 12.0;
                Matrix3::from_diagonal(&Vector3::new(side, side, mass_kg * r * r / 2.0))
            }
            Shape::Box { half_m: [x, y, z] } => {
                let (x, y, z) = (2.0 * x, 2.0 * y, 2.0 * z);
                Matrix3::from_diagonal(&Vector3::new(
                    mass_kg * (y * y + z * z) / 12.0,
                    mass_kg * (x * x + z * z) / 12.0,
                    mass_kg * (x * x + y * y) / 12.0,
                ))
            }
        }
    }
}

/// Which MJCF collision class a primitive's collision geom gets (and whether it has one).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Role {
    /// Arm and gripper body: visual and collision geom.
    Body,
    /// Finger bar: visual and collision (finger class).
    Finger,
    /// Finger pad: visual and collision (pad class, high friction).
    Pad,
    /// Visual only, no collision, no mass.
    VisualOnly,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Material {
    Grey,
    Blue,
    Dark,
    Rubber,
}

impl Material {
    pub(crate) const ALL: [Material; 4] = [
        Material::Grey,
        Material::Blue,
        Material::Dark,
        Material::Rubber,
    ];

    pub(crate) fn name(self) -> &'static str {
        match self {
            Material::Grey => "robot_grey",
            Material::Blue => "robot_blue",
            Material::Dark => "robot_dark",
            Material::Rubber => "robot_rubber",
        }
    }

    pub(crate) fn rgba(self) -> [f64; 4] {
        match self {
            Material::Grey => [0.75, 0.76, 0.78, 1.0],
            Material::Blue => [0.16, 0.42, 0.66, 1.0],
            Material::Dark => [0.15, 0.15, 0.16, 1.0],
            Material::Rubber => [0.05, 0.05, 0.05, 1.0],
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Primitive {
    pub shape: Shape,
    pub link_from_shape: Isometry3<f64>,
    pub material: Material,
    pub role: Role,
}

impl Primitive {
    fn cylinder_between(p0: [f64; 3], p1: [f64; 3], radius_m: f64, material: Material) -> Self {
        let (p0, p1) = (Vector3::from(p0), Vector3::from(p1));
        let axis = p1 - p0;
        let rotation =
            UnitQuaternion::rotation_between(&Vector3::z(), &axis).unwrap_or_else(|| {
                // Antiparallel to z (or degenerate): a half turn about x.
                UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
            });
        Primitive {
            shape: Shape::Cylinder {
                radius_m,
                half_length_m: axis.norm() / 2.0,
            },
            link_from_shape: Isometry3::from_parts(Translation3::from((p0 + p1) / 2.0), rotation),
            material,
            role: Role::Body,
        }
    }

    fn cuboid(centre: [f64; 3], half_m: [f64; 3], material: Material, role: Role) -> Self {
        Primitive {
            shape: Shape::Box { half_m },
            link_from_shape: Isometry3::translation(centre[0], centre[1], centre[2]),
            material,
            role,
        }
    }
}

/// Mass properties of a link, in the link frame.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Inertial {
    pub mass_kg: f64,
    pub com_m: Vector3<f64>,
    /// About the centre of mass, axes of the link frame.
    pub inertia_kg_m2: Matrix3<f64>,
}

#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Link {
    pub name: &'static str,
    pub primitives: Vec<Primitive>,
    pub inertial: Option<Inertial>,
    /// In the URDF only (UR's controller base frame); MuJoCo does not need it.
    pub urdf_only: bool,
}

#[derive(Clone, Debug, PartialEq)]
pub(crate) enum JointKind {
    Fixed,
    /// An arm joint: index into [`RobotDescription::joints`].
    Revolute(usize),
    /// A gripper finger; `mimic` is true for the follower.
    Prismatic {
        mimic: bool,
    },
}

#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Joint {
    pub name: String,
    pub kind: JointKind,
    pub parent: &'static str,
    pub child: &'static str,
    pub parent_from_child: Isometry3<f64>,
    /// In the child frame (which coincides with the joint frame at zero position).
    pub axis: Vector3<f64>,
}

#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Tree {
    /// Root first, every parent before its children.
    pub links: Vec<Link>,
    pub joints: Vec<Joint>,
}

impl Tree {
    pub(crate) fn children<'a>(&'a self, link: &'a str) -> impl Iterator<Item = &'a Joint> + 'a {
        self.joints.iter().filter(move |j| j.parent == link)
    }

    pub(crate) fn link(&self, name: &str) -> Option<&Link> {
        self.links.iter().find(|l| l.name == name)
    }
}

/// `Tx(a) Rx(alpha) Tz(d)`: from link i-1's frame (on joint i-1's axis) to link i's frame (on
/// joint i's axis). Chained with `Rz(q)` in between, this is exactly the DH product.
fn joint_origin(a_prev: f64, alpha_prev: f64, d: f64) -> Isometry3<f64> {
    let (s, c) = sin_cos_exact(alpha_prev);
    let rotation = rotation_x_exact(alpha_prev);
    Isometry3::from_parts(Translation3::new(a_prev, -s * d, c * d), rotation)
}

/// Rotation about x with the quaternion built from exact half-angle values where possible.
pub(crate) fn rotation_x_exact(angle_rad: f64) -> UnitQuaternion<f64> {
    let (s, c) = sin_cos_exact(angle_rad / 2.0);
    UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(c, s, 0.0, 0.0))
}

/// `Rz(pi)`, exactly.
pub(crate) fn rotation_z_pi() -> UnitQuaternion<f64> {
    UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(0.0, 0.0, 0.0, 1.0))
}

fn inertial_of(mass_kg: f64, primitives: &[Primitive]) -> Option<Inertial> {
    let solids: Vec<&Primitive> = primitives
        .iter()
        .filter(|p| p.role != Role::VisualOnly)
        .collect();
    let volume: f64 = solids.iter().map(|p| p.shape.volume_m3()).sum();
    if solids.is_empty() || volume <= 0.0 {
        return None;
    }
    let masses: Vec<f64> = solids
        .iter()
        .map(|p| mass_kg * p.shape.volume_m3() / volume)
        .collect();
    let com = solids
        .iter()
        .zip(&masses)
        .map(|(p, m)| p.link_from_shape.translation.vector * *m)
        .sum::<Vector3<f64>>()
        / mass_kg;
    let inertia = solids
        .iter()
        .zip(&masses)
        .map(|(p, &m)| {
            let r = p.link_from_shape.rotation.to_rotation_matrix();
            let rotated = r.matrix() * p.shape.inertia(m) * r.matrix().transpose();
            let offset = p.link_from_shape.translation.vector - com;
            rotated
                + (Matrix3::identity() * offset.norm_squared() - offset * offset.transpose()) * m
        })
        .sum::<Matrix3<f64>>();
    Some(Inertial {
        mass_kg,
        com_m: com,
        inertia_kg_m2: (inertia + inertia.transpose()) / 2.0,
    })
}

impl RobotDescription {
    /// The tree from `base_link` to `tcp`, with geometry.
    pub(crate) fn tree(&self) -> Tree {
        let d = self.dh.d;
        let a = self.dh.a;
        let alpha = self.dh.alpha;
        let d1 = d[0];
        let d4 = d[3];
        let d5 = d[4];
        let d6 = d[5];
        let u = UPPER_ARM_OFFSET_M;
        let f = d4 - WRIST_1_OFFSET_M;
        let (grey, blue, dark) = (Material::Grey, Material::Blue, Material::Dark);
        let cyl = Primitive::cylinder_between;
        let base_height = 0.075;

        // Geometry per link, in the link frame (z on the joint axis).
        let arm_geometry: [Vec<Primitive>; 6] = [
            // shoulder: vertical housing down to the base, joint-2 housing along -y (= z of DH 1).
            vec![
                cyl([0.0, 0.0, base_height - d1], [0.0, 0.0, 0.03], 0.045, blue),
                cyl([0.0, 0.04, 0.0], [0.0, -(u + 0.045), 0.0], 0.045, blue),
            ],
            // upper arm: tube along x at offset u, elbow housing down to the forearm's level.
            vec![
                cyl([0.0, 0.0, u], [a[1], 0.0, u], 0.038, grey),
                cyl([a[1], 0.0, f - 0.035], [a[1], 0.0, u + 0.035], 0.038, blue),
            ],
            // forearm: tube along x at offset f, up to wrist 1.
            vec![
                cyl([0.0, 0.0, f], [a[2], 0.0, f], 0.032, grey),
                cyl([a[2], 0.0, f - 0.03], [a[2], 0.0, d4 - 0.032], 0.032, grey),
            ],
            // wrist 1: housing on its axis, tube along -y to wrist 2.
            vec![
                cyl([0.0, 0.0, -0.032], [0.0, 0.0, 0.032], 0.032, blue),
                cyl([0.0, 0.0, 0.0], [0.0, -(d5 - 0.032), 0.0], 0.032, grey),
            ],
            // wrist 2: housing on its axis, tube along +y to wrist 3.
            vec![
                cyl([0.0, 0.0, -0.032], [0.0, 0.0, 0.032], 0.032, blue),
                cyl([0.0, 0.0, 0.0], [0.0, d6 - 0.025, 0.0], 0.032, grey),
            ],
            // wrist 3: housing up to the flange face (z = 0 is tool0).
            vec![cyl([0.0, 0.0, -0.025], [0.0, 0.0, 0.0], 0.032, dark)],
        ];

        let mut links = vec![Link {
            name: BASE_LINK,
            primitives: vec![],
            inertial: None,
            urdf_only: false,
        }];
        let base_primitives = vec![cyl([0.0, 0.0, 0.0], [0.0, 0.0, base_height], 0.064, blue)];
        links.push(Link {
            name: BASE_LINK_INERTIA,
            inertial: inertial_of(BASE_MASS_KG, &base_primitives),
            primitives: base_primitives,
            urdf_only: false,
        });
        links.push(Link {
            name: UR_BASE,
            primitives: vec![],
            inertial: None,
            urdf_only: true,
        });

        let mut joints = vec![
            Joint {
                name: "base_link-base_link_inertia".to_owned(),
                kind: JointKind::Fixed,
                parent: BASE_LINK,
                child: BASE_LINK_INERTIA,
                parent_from_child: Isometry3::from_parts(Translation3::identity(), rotation_z_pi()),
                axis: Vector3::z(),
            },
            Joint {
                name: "base_link-base_fixed_joint".to_owned(),
                kind: JointKind::Fixed,
                parent: BASE_LINK,
                child: UR_BASE,
                parent_from_child: Isometry3::from_parts(Translation3::identity(), rotation_z_pi()),
                axis: Vector3::z(),
            },
        ];

        let mut parent = BASE_LINK_INERTIA;
        for (i, primitives) in arm_geometry.into_iter().enumerate() {
            let origin = if i == 0 {
                joint_origin(0.0, 0.0, d[0])
            } else {
                joint_origin(a[i - 1], alpha[i - 1], d[i])
            };
            joints.push(Joint {
                name: JOINT_NAMES[i].to_owned(),
                kind: JointKind::Revolute(i),
                parent,
                child: LINK_NAMES[i],
                parent_from_child: origin,
                axis: Vector3::z(),
            });
            links.push(Link {
                name: LINK_NAMES[i],
                inertial: inertial_of(self.link_masses_kg[i], &primitives),
                primitives,
                urdf_only: false,
            });
            parent = LINK_NAMES[i];
        }

        // tool0 = DH frame 6: the rest of T_6 after Rz(q6) Tz(d6).
        links.push(Link {
            name: TOOL0,
            primitives: vec![],
            inertial: None,
            urdf_only: false,
        });
        joints.push(Joint {
            name: "wrist_3_link-tool0_fixed_joint".to_owned(),
            kind: JointKind::Fixed,
            parent,
            child: TOOL0,
            parent_from_child: joint_origin(a[5], alpha[5], 0.0),
            axis: Vector3::z(),
        });

        // Gripper body, on tool0.
        let tcp_z = self.gripper.tool0_to_tcp_m;
        let body_centre_z = COUPLING_HEIGHT_M + GRIPPER_BODY_HALF_M[2];
        let gripper_primitives = vec![
            cyl([0.0, 0.0, 0.0], [0.0, 0.0, COUPLING_HEIGHT_M], 0.0375, dark),
            Primitive::cuboid(
                [0.0, 0.0, body_centre_z],
                GRIPPER_BODY_HALF_M,
                dark,
                Role::Body,
            ),
            Primitive::cuboid(
                CAMERA_HOUSING_CENTRE_M,
                CAMERA_HOUSING_HALF_M,
                grey,
                Role::VisualOnly,
            ),
        ];
        links.push(Link {
            name: GRIPPER_BASE_LINK,
            inertial: inertial_of(GRIPPER_BASE_MASS_KG, &gripper_primitives),
            primitives: gripper_primitives,
            urdf_only: false,
        });
        joints.push(Joint {
            name: "tool0-gripper_base".to_owned(),
            kind: JointKind::Fixed,
            parent: TOOL0,
            child: GRIPPER_BASE_LINK,
            parent_from_child: Isometry3::identity(),
            axis: Vector3::z(),
        });

        // Fingers: at zero travel the pads' inner faces meet on the centre line (y = 0).
        let finger = |sign: f64| {
            let pad_bottom_z = tcp_z + PAD_HALF_M[2];
            let bar_half_z = (pad_bottom_z - FINGER_TOP_Z_M) / 2.0;
            vec![
                Primitive::cuboid(
                    [0.0, sign * PAD_HALF_M[1], tcp_z],
                    PAD_HALF_M,
                    Material::Rubber,
                    Role::Pad,
                ),
                Primitive::cuboid(
                    [
                        0.0,
                        sign * (2.0 * PAD_HALF_M[1] + FINGER_BAR_HALF_Y_M),
                        FINGER_TOP_Z_M + bar_half_z,
                    ],
                    [PAD_HALF_M[0], FINGER_BAR_HALF_Y_M, bar_half_z],
                    grey,
                    Role::Finger,
                ),
            ]
        };
        for (link, joint, sign, mimic) in [
            (FINGER_LINK, self.gripper.joint_name, 1.0, false),
            (MIMIC_FINGER_LINK, GRIPPER_MIMIC_JOINT, -1.0, true),
        ] {
            let primitives = finger(sign);
            links.push(Link {
                name: link,
                inertial: inertial_of(GRIPPER_FINGER_MASS_KG, &primitives),
                primitives,
                urdf_only: false,
            });
            joints.push(Joint {
                name: joint.to_owned(),
                kind: JointKind::Prismatic { mimic },
                parent: GRIPPER_BASE_LINK,
                child: link,
                parent_from_child: Isometry3::identity(),
                axis: Vector3::y() * sign,
            });
        }

        links.push(Link {
            name: TCP,
            primitives: vec![],
            inertial: None,
            urdf_only: false,
        });
        joints.push(Joint {
            name: "gripper_base-tcp".to_owned(),
            kind: JointKind::Fixed,
            parent: GRIPPER_BASE_LINK,
            child: TCP,
            parent_from_child: Isometry3::translation(0.0, 0.0, tcp_z),
            axis: Vector3::z(),
        });

        Tree { links, joints }
    }
}

/// `x y z` for lengths, see [`num`].
pub(crate) fn fmt_vec3(v: &Vector3<f64>) -> String {
    format!("{} {} {}", num(v.x), num(v.y), num(v.z))
}

/// A length or inertia for the model files: 15 significant digits (so `0.02345` does not print
/// as `0.023450000000000006`; every DH value survives exactly), rounding residue below 1e-15
/// and negative zero written as `0`.
pub(crate) fn num(v: f64) -> f64 {
    if v.abs() < 1e-15 {
        return 0.0;
    }
    format!("{v:.14e}").parse().unwrap_or(v)
}

/// An angle for the model files: exact multiples of pi/2 where it is one up to rounding.
pub(crate) fn angle(v: f64) -> f64 {
    let quarter = std::f64::consts::FRAC_PI_2;
    let k = (v / quarter).round();
    if (v - k * quarter).abs() < 1e-12 {
        clean(k * quarter)
    } else {
        v
    }
}

/// Rounding residue below 1e-15 and negative zero written as `0`.
pub(crate) fn clean(v: f64) -> f64 {
    if v.abs() < 1e-15 { 0.0 } else { v }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::RobotModel;

    #[test]
    fn inertias_are_physical() {
        for model in RobotModel::ALL {
            let tree = RobotDescription::new(model).tree();
            for link in &tree.links {
                let Some(inertial) = &link.inertial else {
                    continue;
                };
                let eig = inertial.inertia_kg_m2.symmetric_eigenvalues();
                let (a, b, c) = (eig[0], eig[1], eig[2]);
                assert!(a > 0.0 && b > 0.0 && c > 0.0, "{}: {eig:?}", link.name);
                // Triangle inequality of principal moments.
                assert!(a + b >= c && b + c >= a && a + c >= b, "{}", link.name);
            }
        }
    }

    #[test]
    fn every_joint_child_is_a_link_and_parents_come_first() {
        let tree = RobotDescription::new(RobotModel::Ur3).tree();
        for joint in &tree.joints {
            let parent = tree
                .links
                .iter()
                .position(|l| l.name == joint.parent)
                .unwrap();
            let child = tree
                .links
                .iter()
                .position(|l| l.name == joint.child)
                .unwrap();
            assert!(parent < child, "{}", joint.name);
        }
    }
}
