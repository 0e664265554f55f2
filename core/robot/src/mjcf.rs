//! MuJoCo MJCF writer.

use nalgebra::Isometry3;

use crate::geometry::{
    CAMERA_HOUSING_CENTRE_M, GRIPPER_BASE_LINK, JointKind, Link, Material, Primitive, Role, Shape,
    TCP, TOOL0, Tree, clean, fmt_vec3, num,
};
use crate::{GRIPPER_MIMIC_JOINT, JOINT_NAMES, RobotDescription};

/// The compiler settings the parts assume (joint ranges are in radians). A scene that uses
/// [`MjcfParts`] must carry this line (or an equivalent `angle="radian"`).
pub const MJCF_COMPILER: &str = r#"<compiler angle="radian" autolimits="true"/>"#;
/// Default class of the whole robot (`childclass` of `base_link`).
pub const MJCF_ROBOT_CLASS: &str = "fiveshot_robot";
/// Default class of visual geoms (group 2, no contacts).
pub const MJCF_VISUAL_CLASS: &str = "robot_visual";
/// Default class of arm and gripper-body collision geoms (group 3).
pub const MJCF_COLLISION_CLASS: &str = "robot_collision";
/// Default class of the finger joints and finger-bar collision geoms.
pub const MJCF_FINGER_CLASS: &str = "gripper_finger";
/// Default class of the finger pads: high friction, torsional friction (condim 4).
pub const MJCF_PAD_CLASS: &str = "gripper_pad";
/// Position actuator of the gripper; its control is the opening width between the pads, m.
pub const MJCF_GRIPPER_ACTUATOR: &str = "gripper";
/// Fixed tendon: the sum of both fingers' travel, i.e. the opening width between the pads, m.
pub const MJCF_GRIPPER_TENDON: &str = "gripper_opening";
/// Camera on the gripper body looking along tool0's +z, fingers in view.
pub const MJCF_WRIST_CAMERA: &str = "wrist";

/// Position gains (N m/rad) and damping (N m s/rad) of the arm's position actuators.
const ARM_KP: [f64; 6] = [2000.0, 2000.0, 1000.0, 500.0, 500.0, 500.0];
const ARM_KV: [f64; 6] = [100.0, 100.0, 50.0, 20.0, 20.0, 20.0];
/// Gripper actuator gain (N per m of opening) and damping (N s/m).
const GRIPPER_KP: f64 = 2000.0;
const GRIPPER_KV: f64 = 20.0;
/// Wrist camera: tilt towards the gripper axis, vertical field of view, rad / degrees.
const WRIST_CAMERA_TILT_RAD: f64 = 0.35;
const WRIST_CAMERA_FOVY_DEG: f64 = 70.0;

/// The robot's MJCF, cut into the contents of MJCF sections for a scene builder.
///
/// Each field is the *content* of the section it is named after, to be pasted inside it next
/// to the scene's own elements:
///
/// ```text
/// <mujoco model="scene">
///   <compiler angle="radian" autolimits="true"/>      (MJCF_COMPILER: ranges are radians)
///   <option integrator="implicitfast"/>
///   <default> {defaults} ...scene defaults... </default>
///   <asset> {assets} ...scene assets... </asset>
///   <worldbody> ...table, objects, cameras... {robot_body} </worldbody>
///   <tendon> {tendons} </tendon>
///   <actuator> {actuators} </actuator>
///   <equality> {equality} </equality>
///   <contact> {contact} </contact>
///   <sensor> {sensors} </sensor>
/// </mujoco>
/// ```
///
/// `robot_body` is placed at the world origin; wrap it in `<body pos=".." quat="..">` (or
/// `<frame>`) to mount the robot elsewhere. Robot geoms have `contype="2" conaffinity="1"`: they
/// collide with ordinary scene geoms (contype 1) but not with each other.
#[derive(Clone, Debug)]
pub struct MjcfParts {
    /// The default classes [`MJCF_ROBOT_CLASS`] and, nested in it, [`MJCF_VISUAL_CLASS`],
    /// [`MJCF_COLLISION_CLASS`], [`MJCF_FINGER_CLASS`] and [`MJCF_PAD_CLASS`].
    pub defaults: String,
    /// Materials (`robot_grey`, `robot_blue`, `robot_dark`, `robot_rubber`).
    pub assets: String,
    /// The `<body name="base_link">` tree, with sites `tool0` and `tcp` and the wrist camera.
    pub robot_body: String,
    /// The fixed tendon [`MJCF_GRIPPER_TENDON`] (opening width) that the gripper actuator pulls
    /// on, so the one motor pushes both fingers equally, as the 2F-85's linkage does.
    pub tendons: String,
    /// Position actuators named like the six arm joints (control in rad), and
    /// [`MJCF_GRIPPER_ACTUATOR`] on [`MJCF_GRIPPER_TENDON`] (control: opening width between the
    /// pads, 0..=stroke, m; its force is the force each pad presses with).
    pub actuators: String,
    /// The joint equality that keeps the mimic finger equal to the actuated one (against
    /// uneven loads; the tendon already drives them alike).
    pub equality: String,
    /// Contact exclusions (the two fingers).
    pub contact: String,
    /// `<joint>_pos` / `<joint>_vel` for the arm joints, `gripper_opening` (opening width, m), `tcp_pos` / `tcp_quat` (world frame), `tool0_force` / `tool0_torque` (what the
    /// gripper exerts on the flange, in the tool0 site frame).
    pub sensors: String,
}

impl MjcfParts {
    /// The sections that follow `</worldbody>`: tendon, actuator, equality, contact, sensor.
    pub fn sections_after_worldbody(&self) -> String {
        format!(
            "<tendon>\n{}</tendon>\n<actuator>\n{}</actuator>\n<equality>\n{}</equality>\n<contact>\n{}</contact>\n<sensor>\n{}</sensor>\n",
            self.tendons, self.actuators, self.equality, self.contact, self.sensors
        )
    }
}

fn pos_quat(pose: &Isometry3<f64>) -> String {
    let q = pose.rotation.quaternion();
    let mut s = String::new();
    if pose.translation.vector.norm() > 0.0 {
        s.push_str(&format!(r#" pos="{}""#, fmt_vec3(&pose.translation.vector)));
    }
    if pose.rotation.angle() > 0.0 {
        s.push_str(&format!(
            r#" quat="{} {} {} {}""#,
            clean(q.w),
            clean(q.i),
            clean(q.j),
            clean(q.k)
        ));
    }
    s
}

fn geom_shape(shape: &Shape) -> String {
    match *shape {
        Shape::Cylinder {
            radius_m,
            half_length_m,
        } => {
            format!(
                r#"type="cylinder" size="{} {}""#,
                num(radius_m),
                num(half_length_m)
            )
        }
        Shape::Box { half_m: [x, y, z] } => {
            format!(r#"type="box" size="{} {} {}""#, num(x), num(y), num(z))
        }
    }
}

fn push_geoms(out: &mut String, indent: &str, link: &Link) {
    for (i, p) in link.primitives.iter().enumerate() {
        let Primitive {
            shape,
            link_from_shape,
            material,
            role,
        } = p;
        let shape = geom_shape(shape);
        let at = pos_quat(link_from_shape);
        out.push_str(&format!(
            "{indent}<geom class=\"{MJCF_VISUAL_CLASS}\" {shape}{at} material=\"{}\"/>\n",
            material.name()
        ));
        let class = match role {
            Role::Body => MJCF_COLLISION_CLASS,
            Role::Finger => MJCF_FINGER_CLASS,
            Role::Pad => MJCF_PAD_CLASS,
            Role::VisualOnly => continue,
        };
        let name = if *role == Role::Pad {
            format!(" name=\"{}_pad\"", link.name)
        } else {
            format!(" name=\"{}_collision_{i}\"", link.name)
        };
        out.push_str(&format!(
            "{indent}<geom{name} class=\"{class}\" {shape}{at}/>\n"
        ));
    }
}

fn push_body(out: &mut String, robot: &RobotDescription, tree: &Tree, link: &Link, depth: usize) {
    let indent = "  ".repeat(depth + 1);
    if let Some(inertial) = &link.inertial {
        let i = &inertial.inertia_kg_m2;
        out.push_str(&format!(
            "{indent}<inertial pos=\"{}\" mass=\"{}\" fullinertia=\"{} {} {} {} {} {}\"/>\n",
            fmt_vec3(&inertial.com_m),
            inertial.mass_kg,
            num(i[(0, 0)]),
            num(i[(1, 1)]),
            num(i[(2, 2)]),
            num(i[(0, 1)]),
            num(i[(0, 2)]),
            num(i[(1, 2)]),
        ));
    }
    push_geoms(out, &indent, link);
    match link.name {
        TOOL0 => out.push_str(&format!(
            "{indent}<site name=\"{TOOL0}\" size=\"0.005\"/>\n"
        )),
        TCP => out.push_str(&format!(
            "{indent}<site name=\"{TCP}\" size=\"0.005\" rgba=\"1 0.2 0.2 1\"/>\n"
        )),
        GRIPPER_BASE_LINK => {
            // MuJoCo cameras look along their -z with +y up. View direction: tool0's +z tilted
            // towards the gripper axis; image up is tool0's -y.
            let (s, c) = WRIST_CAMERA_TILT_RAD.sin_cos();
            let [x, y, z] = CAMERA_HOUSING_CENTRE_M;
            out.push_str(&format!(
                "{indent}<camera name=\"{MJCF_WRIST_CAMERA}\" pos=\"{x} {y} {}\" \
                 xyaxes=\"{} 0 {} 0 -1 0\" fovy=\"{WRIST_CAMERA_FOVY_DEG}\"/>\n",
                num(z + 0.013),
                num(c),
                num(-s)
            ));
        }
        _ => {}
    }
    for joint in tree.children(link.name) {
        let Some(child) = tree.link(joint.child) else {
            continue;
        };
        if child.urdf_only {
            continue;
        }
        out.push_str(&format!(
            "{indent}<body name=\"{}\"{}>\n",
            child.name,
            pos_quat(&joint.parent_from_child)
        ));
        let inner = "  ".repeat(depth + 2);
        match joint.kind {
            JointKind::Fixed => {}
            JointKind::Revolute(i) => {
                let limit = &robot.joints[i];
                out.push_str(&format!(
                    "{inner}<joint name=\"{}\" axis=\"{}\" range=\"{} {}\" \
                     actuatorfrcrange=\"{} {}\"/>\n",
                    joint.name,
                    fmt_vec3(&joint.axis),
                    limit.lower_rad,
                    limit.upper_rad,
                    -limit.max_effort_nm,
                    limit.max_effort_nm
                ));
            }
            JointKind::Prismatic { .. } => {
                out.push_str(&format!(
                    "{inner}<joint name=\"{}\" class=\"{MJCF_FINGER_CLASS}\" axis=\"{}\" range=\"0 {}\"/>\n",
                    joint.name,
                    fmt_vec3(&joint.axis),
                    robot.gripper.finger_travel_m()
                ));
            }
        }
        push_body(out, robot, tree, child, depth + 1);
        out.push_str(&format!("{indent}</body>\n"));
    }
}

pub(crate) fn parts(robot: &RobotDescription) -> MjcfParts {
    let tree = robot.tree();
    let gripper = &robot.gripper;

    let defaults = format!(
        r#"<default class="{MJCF_ROBOT_CLASS}">
  <joint armature="0.1" damping="1"/>
  <site group="4"/>
  <default class="{MJCF_VISUAL_CLASS}">
    <geom contype="0" conaffinity="0" group="2"/>
  </default>
  <default class="{MJCF_COLLISION_CLASS}">
    <geom contype="2" conaffinity="1" group="3"/>
  </default>
  <default class="{MJCF_FINGER_CLASS}">
    <joint type="slide" armature="0.05" damping="2"/>
    <geom contype="2" conaffinity="1" group="3" friction="1 0.005 0.0001"/>
  </default>
  <default class="{MJCF_PAD_CLASS}">
    <geom contype="2" conaffinity="1" group="3" friction="1.5 0.02 0.002" condim="4" solref="0.004 1" solimp="0.95 0.99 0.001"/>
  </default>
</default>
"#
    );

    let mut assets = String::new();
    for m in Material::ALL {
        let [r, g, b, a] = m.rgba();
        assets.push_str(&format!(
            "<material name=\"{}\" rgba=\"{r} {g} {b} {a}\" specular=\"0.3\"/>\n",
            m.name()
        ));
    }

    let mut robot_body = String::new();
    if let Some(root) = tree.links.first() {
        robot_body.push_str(&format!(
            "<body name=\"{}\" childclass=\"{MJCF_ROBOT_CLASS}\">\n",
            root.name
        ));
        push_body(&mut robot_body, robot, &tree, root, 0);
        robot_body.push_str("</body>\n");
    }

    let mut actuators = String::new();
    for (i, limit) in robot.joints.iter().enumerate() {
        actuators.push_str(&format!(
            "<position name=\"{0}\" joint=\"{0}\" kp=\"{1}\" kv=\"{2}\" ctrlrange=\"{3} {4}\" \
             forcerange=\"{5} {6}\"/>\n",
            limit.name,
            ARM_KP[i],
            ARM_KV[i],
            limit.lower_rad,
            limit.upper_rad,
            -limit.max_effort_nm,
            limit.max_effort_nm,
        ));
    }
    actuators.push_str(&format!(
        "<position name=\"{MJCF_GRIPPER_ACTUATOR}\" tendon=\"{MJCF_GRIPPER_TENDON}\" kp=\"{GRIPPER_KP}\" \
         kv=\"{GRIPPER_KV}\" ctrlrange=\"0 {}\" forcerange=\"{} {}\"/>\n",
        gripper.stroke_m, -gripper.max_force_n, gripper.max_force_n
    ));
    let tendons = format!(
        "<fixed name=\"{MJCF_GRIPPER_TENDON}\">\n  <joint joint=\"{}\" coef=\"1\"/>\n  \
         <joint joint=\"{GRIPPER_MIMIC_JOINT}\" coef=\"1\"/>\n</fixed>\n",
        gripper.joint_name
    );

    let equality = format!(
        "<joint name=\"gripper_mimic\" joint1=\"{GRIPPER_MIMIC_JOINT}\" joint2=\"{}\" \
         polycoef=\"0 1 0 0 0\" solref=\"0.005 1\" solimp=\"0.95 0.99 0.001\"/>\n",
        gripper.joint_name
    );
    let contact = format!(
        "<exclude body1=\"{}\" body2=\"{}\"/>\n",
        crate::geometry::FINGER_LINK,
        crate::geometry::MIMIC_FINGER_LINK
    );

    let mut sensors = String::new();
    for name in JOINT_NAMES {
        sensors.push_str(&format!(
            "<jointpos name=\"{name}_pos\" joint=\"{name}\"/>\n"
        ));
    }
    for name in JOINT_NAMES {
        sensors.push_str(&format!(
            "<jointvel name=\"{name}_vel\" joint=\"{name}\"/>\n"
        ));
    }
    sensors.push_str(&format!(
        "<tendonpos name=\"{MJCF_GRIPPER_TENDON}\" tendon=\"{MJCF_GRIPPER_TENDON}\"/>\n"
    ));
    sensors.push_str(&format!(
        "<framepos name=\"tcp_pos\" objtype=\"site\" objname=\"{TCP}\"/>\n\
         <framequat name=\"tcp_quat\" objtype=\"site\" objname=\"{TCP}\"/>\n\
         <force name=\"tool0_force\" site=\"{TOOL0}\"/>\n\
         <torque name=\"tool0_torque\" site=\"{TOOL0}\"/>\n"
    ));

    MjcfParts {
        defaults,
        assets,
        robot_body,
        tendons,
        actuators,
        equality,
        contact,
        sensors,
    }
}

pub(crate) fn standalone(robot: &RobotDescription) -> String {
    let parts = parts(robot);
    let after_worldbody = parts.sections_after_worldbody();
    let MjcfParts {
        defaults,
        assets,
        robot_body,
        ..
    } = parts;
    let name = robot.model.name();
    let model = robot.model;
    format!(
        r#"<!-- Generated by fiveshot-robot from RobotDescription::new({model:?}); do not edit. -->
<mujoco model="{name}">
{MJCF_COMPILER}
<option integrator="implicitfast"/>
<visual>
  <global offwidth="1280" offheight="960"/>
</visual>
<default>
{defaults}</default>
<asset>
{assets}</asset>
<worldbody>
<light name="top" pos="0 0 3" dir="0 0 -1" directional="true"/>
<geom name="floor" type="plane" size="0 0 0.05" rgba="0.8 0.8 0.8 1"/>
{robot_body}</worldbody>
{after_worldbody}</mujoco>
"#
    )
}
