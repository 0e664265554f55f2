//! The generated URDF and MJCF against each other and against the kinematics: URDF parsed with
//! urdf-rs and chained here, MJCF loaded and run in MuJoCo.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

use std::collections::HashMap;

use fiveshot_robot::{
    GRIPPER_MIMIC_JOINT, JOINT_NAMES, Joints, MJCF_COMPILER, MJCF_GRIPPER_ACTUATOR, MJCF_PAD_CLASS,
    MJCF_WRIST_CAMERA, RobotDescription, RobotModel,
};
use mujoco_rs::prelude::*;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, Unit, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn random_joints(robot: &RobotDescription, rng: &mut ChaCha8Rng) -> Joints {
    std::array::from_fn(|i| rng.random_range(robot.joints[i].lower_rad..robot.joints[i].upper_rad))
}

/// `base_link_from_<link>` by chaining the URDF's joints (origin, then motion about the axis).
fn urdf_pose(urdf: &urdf_rs::Robot, link: &str, positions: &HashMap<&str, f64>) -> Isometry3<f64> {
    let mut pose = Isometry3::identity();
    let mut link = link.to_owned();
    while link != "base_link" {
        let joint = urdf
            .joints
            .iter()
            .find(|j| j.child.link == link)
            .unwrap_or_else(|| panic!("no joint has child {link}"));
        let [x, y, z] = joint.origin.xyz.0;
        let [roll, pitch, yaw] = joint.origin.rpy.0;
        let origin = Isometry3::from_parts(
            Translation3::new(x, y, z),
            UnitQuaternion::from_euler_angles(roll, pitch, yaw),
        );
        let axis = Unit::new_normalize(Vector3::from(joint.axis.xyz.0));
        let value = positions.get(joint.name.as_str()).copied().unwrap_or(0.0);
        let motion = match joint.joint_type {
            urdf_rs::JointType::Fixed => Isometry3::identity(),
            urdf_rs::JointType::Revolute | urdf_rs::JointType::Continuous => Isometry3::from_parts(
                Translation3::identity(),
                UnitQuaternion::from_axis_angle(&axis, value),
            ),
            urdf_rs::JointType::Prismatic => Isometry3::from_parts(
                Translation3::from(axis.into_inner() * value),
                UnitQuaternion::identity(),
            ),
            ref other => panic!("unexpected joint type {other:?}"),
        };
        pose = origin * motion * pose;
        link = joint.parent.link.clone();
    }
    pose
}

fn mujoco_site(data: &MjData<&MjModel>, name: &str) -> Isometry3<f64> {
    let site = data.site(name).unwrap_or_else(|| panic!("no site {name}"));
    let view = site.view(data);
    let xpos = Vector3::new(view.xpos[0], view.xpos[1], view.xpos[2]);
    let xmat = Matrix3::from_row_slice(&view.xmat[..9]);
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(xmat));
    Isometry3::from_parts(Translation3::from(xpos), rotation)
}

fn assert_close(a: &Isometry3<f64>, b: &Isometry3<f64>, what: &str) {
    let position = (a.translation.vector - b.translation.vector).norm();
    let orientation = angle_between(&a.rotation, &b.rotation);
    assert!(
        position < 1e-6 && orientation < 1e-6,
        "{what}: {position:e} m, {orientation:e} rad"
    );
}

#[test]
fn urdf_mjcf_and_fk_agree() {
    for model in RobotModel::ALL {
        let robot = RobotDescription::new(model);
        let urdf = urdf_rs::read_from_string(&robot.urdf()).unwrap();
        assert_eq!(urdf.name, model.name());
        let mj = MjModel::from_xml_string(&robot.mjcf()).unwrap();
        let mut data = mj.make_data();
        let joints: Vec<_> = JOINT_NAMES.iter().map(|n| data.joint(n).unwrap()).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for n in 0..1000 {
            let q = random_joints(&robot, &mut rng);
            let positions: HashMap<&str, f64> = JOINT_NAMES.iter().copied().zip(q).collect();
            for (info, value) in joints.iter().zip(q) {
                info.view_mut(&mut data).qpos[0] = value;
            }
            data.forward_kinematics();

            let fk_tcp = robot.fk_tcp(&q);
            let fk_tool0 = robot.fk(&q);
            let what = format!("{model} #{n} {q:?}");
            assert_close(
                &urdf_pose(&urdf, "tcp", &positions),
                &fk_tcp,
                &format!("URDF tcp {what}"),
            );
            assert_close(
                &urdf_pose(&urdf, "tool0", &positions),
                &fk_tool0,
                &format!("URDF tool0 {what}"),
            );
            assert_close(
                &mujoco_site(&data, "tcp"),
                &fk_tcp,
                &format!("MuJoCo tcp {what}"),
            );
            assert_close(
                &mujoco_site(&data, "tool0"),
                &fk_tool0,
                &format!("MuJoCo tool0 {what}"),
            );
        }
    }
}

#[test]
fn urdf_limits_come_from_the_description() {
    for model in RobotModel::ALL {
        let robot = RobotDescription::new(model);
        let urdf = urdf_rs::read_from_string(&robot.urdf()).unwrap();
        for limit in &robot.joints {
            let joint = urdf.joints.iter().find(|j| j.name == limit.name).unwrap();
            assert!(matches!(joint.joint_type, urdf_rs::JointType::Revolute));
            assert_eq!(joint.limit.lower, limit.lower_rad);
            assert_eq!(joint.limit.upper, limit.upper_rad);
            assert_eq!(joint.limit.velocity, limit.max_velocity_rad_s);
            assert_eq!(joint.limit.effort, limit.max_effort_nm);
        }
        let mimic = urdf
            .joints
            .iter()
            .find(|j| j.name == GRIPPER_MIMIC_JOINT)
            .unwrap();
        assert_eq!(
            mimic.mimic.as_ref().unwrap().joint,
            robot.gripper.joint_name
        );
        let finger = urdf
            .joints
            .iter()
            .find(|j| j.name == robot.gripper.joint_name)
            .unwrap();
        assert_eq!(finger.limit.upper, robot.gripper.stroke_m / 2.0);
        let links: Vec<&str> = urdf.links.iter().map(|l| l.name.as_str()).collect();
        for name in [
            "base_link",
            "base_link_inertia",
            "shoulder_link",
            "upper_arm_link",
            "forearm_link",
            "wrist_1_link",
            "wrist_2_link",
            "wrist_3_link",
            "tool0",
            "tcp",
        ] {
            assert!(links.contains(&name), "{model}: no link {name}");
        }
        let masses: Vec<f64> = ["shoulder_link", "upper_arm_link", "forearm_link"]
            .iter()
            .map(|n| {
                urdf.links
                    .iter()
                    .find(|l| l.name == *n)
                    .unwrap()
                    .inertial
                    .mass
                    .value
            })
            .collect();
        assert_eq!(masses, robot.link_masses_kg[..3]);
    }
}

/// The fingers at `opening` (per-finger travel), on both URDF joints: symmetric about tool0's y.
#[test]
fn urdf_fingers_are_mirrored() {
    let robot = RobotDescription::new(RobotModel::Ur3);
    let urdf = urdf_rs::read_from_string(&robot.urdf()).unwrap();
    let q = [0.2, -1.0, 1.0, -1.2, -1.5, 0.4];
    let travel = 0.03;
    let mut positions: HashMap<&str, f64> = JOINT_NAMES.iter().copied().zip(q).collect();
    positions.insert(robot.gripper.joint_name, travel);
    positions.insert(GRIPPER_MIMIC_JOINT, travel);
    let tool0 = robot.fk(&q);
    let left = tool0.inverse() * urdf_pose(&urdf, "gripper_finger_link", &positions);
    let right = tool0.inverse() * urdf_pose(&urdf, "gripper_mimic_finger_link", &positions);
    assert!((left.translation.vector - Vector3::new(0.0, travel, 0.0)).norm() < 1e-12);
    assert!((right.translation.vector - Vector3::new(0.0, -travel, 0.0)).norm() < 1e-12);
}

fn scene_from_parts(robot: &RobotDescription) -> String {
    let p = robot.mjcf_parts();
    format!(
        r#"<mujoco model="scene">
{MJCF_COMPILER}
<option timestep="0.002" integrator="implicitfast"/>
<default>
{defaults}<default class="scene"><geom rgba="0.6 0.5 0.4 1"/></default>
</default>
<asset>
{assets}<material name="wood" rgba="0.6 0.5 0.4 1"/>
</asset>
<worldbody>
<light pos="0 0 2" dir="0 0 -1"/>
<geom name="table" type="box" pos="0.35 0 -0.02" size="0.5 0.5 0.02" material="wood"/>
<camera name="front" pos="1.2 0 0.6" xyaxes="0 1 0 -0.4 0 0.9"/>
<body name="cube" pos="0.3 0.2 0.03"><freejoint/><geom class="scene" type="box" size="0.02 0.02 0.02"/></body>
<body name="mount" pos="0 0 0">
{robot_body}</body>
</worldbody>
<tendon>
{tendons}</tendon>
<actuator>
{actuators}</actuator>
<equality>
{equality}</equality>
<contact>
{contact}</contact>
<sensor>
{sensors}</sensor>
</mujoco>
"#,
        defaults = p.defaults,
        assets = p.assets,
        robot_body = p.robot_body,
        tendons = p.tendons,
        actuators = p.actuators,
        equality = p.equality,
        contact = p.contact,
        sensors = p.sensors,
    )
}

/// Arm held at `q`, gripper commanded to `opening_m`, `steps` steps; returns both finger travels.
fn run_gripper(
    data: &mut MjData<&MjModel>,
    robot: &RobotDescription,
    q: &Joints,
    opening_m: f64,
    steps: usize,
) -> (f64, f64) {
    let mut set_ctrl = |name: &str, value: f64| {
        let actuator = data
            .actuator(name)
            .unwrap_or_else(|| panic!("no actuator {name}"));
        actuator.view_mut(data).ctrl[0] = value;
    };
    for (name, value) in JOINT_NAMES.iter().zip(q) {
        set_ctrl(name, *value);
    }
    set_ctrl(MJCF_GRIPPER_ACTUATOR, opening_m);
    let joint = |name: &str| {
        data.joint(name)
            .unwrap_or_else(|| panic!("no joint {name}"))
    };
    let (finger, mimic) = (joint(robot.gripper.joint_name), joint(GRIPPER_MIMIC_JOINT));
    let mut worst_asymmetry = 0.0f64;
    for _ in 0..steps {
        data.step();
        let a = finger.view(data).qpos[0];
        let b = mimic.view(data).qpos[0];
        worst_asymmetry = worst_asymmetry.max((a - b).abs());
    }
    assert!(
        worst_asymmetry < 1e-4,
        "fingers drifted apart by {worst_asymmetry} m"
    );
    (finger.view(data).qpos[0], mimic.view(data).qpos[0])
}

#[test]
fn standalone_and_scene_load_and_the_fingers_stay_symmetric() {
    for model in RobotModel::ALL {
        let robot = RobotDescription::new(model);
        for (what, xml) in [
            ("standalone", robot.mjcf()),
            ("scene", scene_from_parts(&robot)),
        ] {
            let mj = MjModel::from_xml_string(&xml)
                .unwrap_or_else(|e| panic!("{model} {what}: {e}\n{xml}"));
            let mut data = mj.make_data();
            assert!(
                data.camera(MJCF_WRIST_CAMERA).is_some(),
                "{model} {what}: no wrist camera"
            );
            assert!(data.site("tcp").is_some() && data.site("tool0").is_some());

            let q = [0.0, -1.2, 1.3, -1.7, -1.57, 0.0];
            for (name, value) in JOINT_NAMES.iter().zip(q) {
                data.joint(name).unwrap().view_mut(&mut data).qpos[0] = value;
            }
            data.forward();

            let stroke = robot.gripper.stroke_m;
            let (a, b) = run_gripper(&mut data, &robot, &q, 0.06, 400);
            assert!(
                (a - 0.03).abs() < 2e-3 && (b - 0.03).abs() < 2e-3,
                "{model} {what}: {a} {b}"
            );
            let (a, b) = run_gripper(&mut data, &robot, &q, stroke, 400);
            assert!(
                a > stroke / 2.0 - 2e-3 && b > stroke / 2.0 - 2e-3,
                "{model} {what}: {a} {b}"
            );
            let (a, b) = run_gripper(&mut data, &robot, &q, 0.0, 400);
            assert!(a < 2e-3 && b < 2e-3, "{model} {what}: {a} {b}");

            // The arm tracks its position targets against gravity.
            for (name, target) in JOINT_NAMES.iter().zip(q) {
                let value = data.joint(name).unwrap().view(&data).qpos[0];
                assert!(
                    (value - target).abs() < 0.05,
                    "{model} {what} {name}: {value} vs {target}"
                );
            }
            // The TCP sensor reads the TCP site.
            let tcp = mujoco_site(&data, "tcp");
            let sensor = data.sensor("tcp_pos").unwrap();
            let reading = sensor.view(&data).data.to_vec();
            let reading = Vector3::new(reading[0], reading[1], reading[2]);
            assert!((reading - tcp.translation.vector).norm() < 1e-9);
        }
    }
}

#[test]
fn wrist_camera_sees_both_pads() {
    let robot = RobotDescription::new(RobotModel::Ur3e);
    let mj = MjModel::from_xml_string(&robot.mjcf()).unwrap();
    let mut data = mj.make_data();
    let finger = data.joint(robot.gripper.joint_name).unwrap();
    let mimic = data.joint(GRIPPER_MIMIC_JOINT).unwrap();
    for travel in [0.0, robot.gripper.stroke_m / 2.0] {
        finger.view_mut(&mut data).qpos[0] = travel;
        mimic.view_mut(&mut data).qpos[0] = travel;
        data.forward_kinematics();
        let camera = data.camera(MJCF_WRIST_CAMERA).unwrap();
        let view = camera.view(&data);
        let position = Vector3::new(view.xpos[0], view.xpos[1], view.xpos[2]);
        let rotation = Matrix3::from_row_slice(&view.xmat[..9]);
        // 4:3 image (offwidth x offheight), 70 degree vertical field of view.
        let tan_v = 35f64.to_radians().tan();
        let tan_h = tan_v * 4.0 / 3.0;
        for pad in ["gripper_finger_link_pad", "gripper_mimic_finger_link_pad"] {
            let geom = data.geom(pad).unwrap().view(&data);
            let world = Vector3::new(geom.xpos[0], geom.xpos[1], geom.xpos[2]);
            let in_camera = rotation.transpose() * (world - position);
            let depth = -in_camera.z; // MuJoCo cameras look along their -z.
            assert!(depth > 0.05, "{pad} behind the camera: {in_camera:?}");
            assert!(
                (in_camera.x / depth).abs() < tan_h * 0.9,
                "{pad} outside horizontally: {in_camera:?}"
            );
            assert!(
                (in_camera.y / depth).abs() < tan_v * 0.9,
                "{pad} outside vertically: {in_camera:?}"
            );
        }
    }
}

#[test]
fn pad_class_is_named_and_high_friction() {
    let parts = RobotDescription::new(RobotModel::Ur3).mjcf_parts();
    assert!(
        parts
            .defaults
            .contains(&format!("<default class=\"{MJCF_PAD_CLASS}\">"))
    );
    assert!(parts.defaults.contains("friction=\"1.5 0.02 0.002\""));
    assert!(
        parts
            .robot_body
            .contains(&format!("class=\"{MJCF_PAD_CLASS}\""))
    );
    assert!(parts.robot_body.starts_with("<body name=\"base_link\""));
}

/// Angle between two orientations from their matrices (||Ra - Rb||_F = 2 sqrt(2) sin(angle / 2)),
/// independent of the crate and exact for small angles (nalgebra's `angle_to` is not below 1e-8).
fn angle_between(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    let diff = a.to_rotation_matrix().matrix() - b.to_rotation_matrix().matrix();
    2.0 * (diff.norm() / (2.0 * 2f64.sqrt())).min(1.0).asin()
}
