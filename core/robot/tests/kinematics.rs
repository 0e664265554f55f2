//! Kinematics against itself: IK(FK(q)), branch continuity, singularities, errors, Jacobian.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

use std::f64::consts::{FRAC_PI_2, PI, TAU};

use fiveshot_robot::kinematics::{IK_ORIENTATION_TOLERANCE_RAD, IK_POSITION_TOLERANCE_M};
use fiveshot_robot::{IkError, Joints, RobotDescription, RobotModel};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn random_joints(robot: &RobotDescription, rng: &mut ChaCha8Rng) -> Joints {
    std::array::from_fn(|i| rng.random_range(robot.joints[i].lower_rad..robot.joints[i].upper_rad))
}

fn pose_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    let position = (a.translation.vector - b.translation.vector).norm();
    let orientation = angle_between(&a.rotation, &b.rotation);
    (position, orientation)
}

fn assert_reaches(robot: &RobotDescription, q: &Joints, target: &Isometry3<f64>, context: &str) {
    assert!(q.iter().all(|v| v.is_finite()), "{context}: {q:?}");
    assert!(robot.within_limits(q), "{context}: outside limits {q:?}");
    let (p, r) = pose_error(&robot.fk(q), target);
    assert!(
        p < IK_POSITION_TOLERANCE_M && r < IK_ORIENTATION_TOLERANCE_RAD,
        "{context}: {p:e} m {r:e} rad"
    );
}

/// Equal up to multiples of 2 pi, joint by joint.
fn same_angles(a: &Joints, b: &Joints, tol: f64) -> bool {
    a.iter().zip(b).all(|(x, y)| {
        let d = (x - y) / TAU;
        (d - d.round()).abs() * TAU < tol
    })
}

#[test]
fn ik_of_fk_reproduces_the_pose() {
    for model in RobotModel::ALL {
        let robot = RobotDescription::new(model);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut worst = (0.0f64, 0.0f64);
        for n in 0..1200 {
            let q = random_joints(&robot, &mut rng);
            let target = robot.fk(&q);

            // Seeded with the answer: the same joints come back.
            let same = robot
                .ik(&target, &q)
                .unwrap_or_else(|e| panic!("{model} #{n} {q:?}: {e}"));
            assert_reaches(&robot, &same, &target, &format!("{model} #{n} own seed"));
            assert!(
                same_angles(&same, &q, 1e-6),
                "{model} #{n}: {same:?} vs {q:?}"
            );
            assert!(
                same.iter().zip(&q).all(|(a, b)| (a - b).abs() < 1e-6),
                "{model} #{n}: wrapped"
            );

            // Seeded elsewhere: some branch, still exact and within limits.
            let seed = random_joints(&robot, &mut rng);
            let other = robot
                .ik(&target, &seed)
                .unwrap_or_else(|e| panic!("{model} #{n}: {e}"));
            assert_reaches(
                &robot,
                &other,
                &target,
                &format!("{model} #{n} random seed"),
            );
            let (p, r) = pose_error(&robot.fk(&other), &target);
            worst = (worst.0.max(p), worst.1.max(r));

            // The closed-form set contains the configuration.
            let all = robot.ik_solutions(&target);
            assert!(
                !all.is_empty() && all.len() <= 8,
                "{model} #{n}: {} solutions",
                all.len()
            );
            assert!(
                all.iter().any(|s| same_angles(s, &q, 1e-6)),
                "{model} #{n}: {q:?} not in {all:?}"
            );
            for s in &all {
                assert_reaches(&robot, s, &target, &format!("{model} #{n} ik_solutions"));
            }
        }
        println!(
            "{model}: worst residual with random seeds {:e} m, {:e} rad",
            worst.0, worst.1
        );
    }
}

#[test]
fn ik_tcp_inverts_fk_tcp() {
    let robot = RobotDescription::new(RobotModel::Ur3e);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for _ in 0..200 {
        let q = random_joints(&robot, &mut rng);
        let target = robot.fk_tcp(&q);
        let back = robot.ik_tcp(&target, &q).unwrap();
        let (p, r) = pose_error(&robot.fk_tcp(&back), &target);
        assert!(p < 1e-9 && r < 1e-9);
        assert!(
            (robot.fk(&q) * robot.tool0_from_tcp()).translation.vector == target.translation.vector
        );
    }
}

#[test]
fn straight_line_keeps_the_branch() {
    for model in RobotModel::ALL {
        let robot = RobotDescription::new(model);
        let start_q = [0.4, -1.3, 1.5, -1.8, -1.57, 0.3];
        let start = robot.fk_tcp(&start_q);
        let direction = Vector3::new(0.6, -0.5, -0.62).normalize();
        let steps: u32 = 200;
        let length_m = 0.2;
        let mut q = start_q;
        let mut largest_step = 0.0f64;
        for k in 1..=steps {
            let offset = direction * (length_m * f64::from(k) / f64::from(steps));
            let target = Isometry3::from_parts(
                Translation3::from(start.translation.vector + offset),
                start.rotation,
            );
            let next = robot
                .ik_tcp(&target, &q)
                .unwrap_or_else(|e| panic!("{model} step {k}: {e}"));
            let step = next
                .iter()
                .zip(&q)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            largest_step = largest_step.max(step);
            q = next;
        }
        // 1 mm per step at ~0.3 m from the joints: a few mrad. A branch flip is > 0.1 rad.
        assert!(
            largest_step < 0.02,
            "{model}: largest joint step {largest_step} rad"
        );
    }
}

#[test]
fn singular_poses_give_finite_joints_or_a_clean_error() {
    for model in RobotModel::ALL {
        let robot = RobotDescription::new(model);
        let d4 = robot.dh.d[3];
        let d6 = robot.dh.d[5];
        let mut targets: Vec<(String, Isometry3<f64>)> = Vec::new();
        // Wrist singularity (q5 = 0, q4 and q6 share an axis), stretched elbow, and both.
        for q in [
            [0.5, -1.0, 1.2, -0.7, 0.0, 0.3],
            [0.2, -0.5, 0.0, -1.0, 1.2, 0.0],
            [0.0; 6],
            [1.0, -FRAC_PI_2, 0.0, -FRAC_PI_2, 0.0, 0.0],
            [0.3, -0.8, PI, 0.5, 1.0, -0.4],
        ] {
            targets.push((format!("fk({q:?})"), robot.fk(&q)));
        }
        // Shoulder singularity: tool0 pointing down with the wrist centre at exactly d4 from the
        // base axis, where the two shoulder-pan solutions meet.
        for phi in [0.0, 0.7, 2.5, -1.9] {
            let down = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI)
                * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), phi);
            let position = Vector3::new(d4 * phi.cos(), d4 * phi.sin(), 0.35 - d6);
            targets.push((
                format!("shoulder phi={phi}"),
                Isometry3::from_parts(position.into(), down),
            ));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        // Random configurations pushed onto (or next to) the wrist and elbow singularities.
        for n in 0..300 {
            let mut q = random_joints(&robot, &mut rng);
            q[4] = [0.0, PI, -PI, 1e-7, -1e-9, 2e-6][n % 6];
            if n % 2 == 0 {
                q[2] = [0.0, 1e-8, -3e-7][n % 3];
            }
            targets.push((format!("fk({q:?})"), robot.fk(&q)));
        }
        // Random configurations with the wrist centre exactly d4 from the base axis (shoulder
        // singularity), half of them also at the wrist singularity.
        let (a2, a3, d5) = (robot.dh.a[1], robot.dh.a[2], robot.dh.d[4]);
        let mut shoulder_singular = 0;
        while shoulder_singular < 100 {
            let mut q = random_joints(&robot, &mut rng);
            let q234: f64 = rng.random_range(-PI..PI);
            // The wrist centre's component along the arm: a2 c2 + a3 c23 + d5 s234 = 0.
            let (a, b, c) = (a2 + a3 * q[2].cos(), -a3 * q[2].sin(), -d5 * q234.sin());
            if c.abs() > a.hypot(b) {
                continue;
            }
            q[1] = b.atan2(a) + (c / a.hypot(b)).acos();
            q[3] = q234 - q[1] - q[2];
            if shoulder_singular % 2 == 0 {
                q[4] = 0.0;
            }
            let wrist = robot.link_poses(&q)[5].translation.vector;
            assert!((wrist.x.hypot(wrist.y) - d4).abs() < 1e-12);
            targets.push((format!("fk({q:?})"), robot.fk(&q)));
            shoulder_singular += 1;
        }
        for (name, target) in &targets {
            let mut seeds = vec![[0.0; 6], [0.1, -1.0, 1.0, -1.0, -1.0, 0.1]];
            seeds.extend((0..4).map(|_| random_joints(&robot, &mut rng)));
            for seed in &seeds {
                match robot.ik(target, seed) {
                    Ok(q) => assert_reaches(&robot, &q, target, &format!("{model} {name}")),
                    Err(e) => {
                        let text = e.to_string();
                        assert!(!text.contains("NaN"), "{model} {name}: {text}");
                        panic!("{model} {name} from {seed:?}: reachable pose failed: {text}");
                    }
                }
            }
            for q in robot.ik_solutions(target) {
                assert_reaches(&robot, &q, target, &format!("{model} {name} ik_solutions"));
            }
        }
    }
}

#[test]
fn inside_the_shoulder_cylinder_is_a_clean_error() {
    // The wrist centre can never be closer than d4 to the base axis.
    let robot = RobotDescription::new(RobotModel::Ur3);
    let down = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI);
    let target = Isometry3::from_parts(Translation3::new(0.01, 0.0, 0.2), down);
    match robot.ik(&target, &[0.0; 6]) {
        Err(IkError::NoConvergence {
            position_error_m,
            orientation_error_rad,
        }) => {
            assert!(position_error_m.is_finite() && orientation_error_rad.is_finite());
            assert!(position_error_m > 1e-3);
        }
        other => panic!("expected NoConvergence, got {other:?}"),
    }
    assert!(robot.ik_solutions(&target).is_empty());
}

#[test]
fn unreachable_pose_says_how_far() {
    for model in RobotModel::ALL {
        let robot = RobotDescription::new(model);
        let target = Isometry3::translation(2.0, 0.0, 0.3);
        let err = robot.ik(&target, &[0.0; 6]).unwrap_err();
        let IkError::Unreachable {
            distance_m,
            max_reach_m,
        } = err
        else {
            panic!("{model}: expected Unreachable, got {err:?}");
        };
        assert!(distance_m > 1.8 && distance_m < 2.1, "{distance_m}");
        assert_eq!(max_reach_m, robot.max_reach_m());
        let text = err.to_string();
        assert!(text.contains(&format!("{distance_m:.3} m")), "{text}");
        assert!(text.contains(&format!("{max_reach_m:.3} m")), "{text}");
        println!("{text}");
    }
}

#[test]
fn max_reach_is_tight() {
    // Stretched arm: the wrist centre is exactly max_reach_m from the shoulder.
    for model in RobotModel::ALL {
        let robot = RobotDescription::new(model);
        let q = [0.3, -0.4, 0.0, -FRAC_PI_2, 0.9, 0.0];
        let wrist = robot.link_poses(&q)[5].translation.vector;
        let shoulder = Vector3::new(0.0, 0.0, robot.dh.d[0]);
        assert!(((wrist - shoulder).norm() - robot.max_reach_m()).abs() < 1e-12);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for _ in 0..500 {
            let q = random_joints(&robot, &mut rng);
            let wrist = robot.link_poses(&q)[5].translation.vector;
            assert!((wrist - shoulder).norm() <= robot.max_reach_m() + 1e-12);
        }
    }
}

#[test]
fn non_finite_input_is_rejected() {
    let robot = RobotDescription::new(RobotModel::Ur3);
    let nan = Isometry3::translation(f64::NAN, 0.0, 0.3);
    assert!(matches!(robot.ik(&nan, &[0.0; 6]), Err(IkError::NonFinite)));
    let inf = Isometry3::translation(0.3, f64::INFINITY, 0.3);
    assert!(matches!(robot.ik(&inf, &[0.0; 6]), Err(IkError::NonFinite)));
    let ok = robot.fk(&[0.1, -1.0, 1.0, -1.0, -1.0, 0.1]);
    let mut seed = [0.0; 6];
    seed[2] = f64::NAN;
    assert!(matches!(robot.ik(&ok, &seed), Err(IkError::NonFinite)));
    assert!(robot.ik_solutions(&nan).is_empty());
}

#[test]
fn narrowed_limits_give_out_of_limits() {
    let mut robot = RobotDescription::new(RobotModel::Ur3);
    let q = [2.0, -1.0, 1.0, -1.0, -1.0, 0.1];
    let target = robot.fk(&q);
    // Neither shoulder-pan branch (2.0 and about 2.0 - pi + ...) fits in [-0.1, 0.1].
    robot.joints[0].lower_rad = -0.1;
    robot.joints[0].upper_rad = 0.1;
    match robot.ik(&target, &[0.0; 6]) {
        Err(IkError::OutOfLimits {
            joint,
            value_rad,
            lower_rad,
            upper_rad,
        }) => {
            assert_eq!(joint, "shoulder_pan_joint");
            assert!(!(lower_rad..=upper_rad).contains(&value_rad));
        }
        other => panic!("expected OutOfLimits, got {other:?}"),
    }
    assert!(robot.ik_solutions(&target).is_empty());
}

#[test]
fn seed_wrapping_picks_the_nearest_equivalent() {
    let robot = RobotDescription::new(RobotModel::Ur3);
    let q = [0.5, -1.0, 1.2, -0.7, 0.9, 0.3];
    let target = robot.fk(&q);
    let seed = [0.5 - TAU, -1.0, 1.2, -0.7 + TAU, 0.9, 0.3 - TAU + 0.2];
    let back = robot.ik(&target, &seed).unwrap();
    let expected = [0.5 - TAU, -1.0, 1.2, -0.7 + TAU, 0.9, 0.3 - TAU];
    assert!(
        back.iter()
            .zip(&expected)
            .all(|(a, b)| (a - b).abs() < 1e-9),
        "{back:?}"
    );
    // A seed past the limits still gets an answer within them.
    let far = [9.0, -1.0, 1.2, -0.7, 0.9, -9.0];
    let back = robot.ik(&target, &far).unwrap();
    assert!(robot.within_limits(&back));
}

#[test]
fn jacobian_matches_finite_differences() {
    for model in RobotModel::ALL {
        let robot = RobotDescription::new(model);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let h = 1e-6;
        for _ in 0..200 {
            let q = random_joints(&robot, &mut rng);
            let jacobian = robot.jacobian(&q);
            for i in 0..6 {
                let (mut plus, mut minus) = (q, q);
                plus[i] += h;
                minus[i] -= h;
                let (a, b) = (robot.fk(&plus), robot.fk(&minus));
                let linear = (a.translation.vector - b.translation.vector) / (2.0 * h);
                let angular = (a.rotation * b.rotation.inverse()).scaled_axis() / (2.0 * h);
                let column = jacobian.column(i);
                for k in 0..3 {
                    assert!((column[k] - linear[k]).abs() < 1e-7, "{model} J[{k},{i}]");
                    assert!(
                        (column[k + 3] - angular[k]).abs() < 1e-7,
                        "{model} J[{},{i}]",
                        k + 3
                    );
                }
            }
        }
    }
}

#[test]
fn link_poses_chain_to_fk() {
    let robot = RobotDescription::new(RobotModel::Ur3);
    let q = [0.1, -0.9, 1.1, -1.4, -1.2, 0.7];
    let poses = robot.link_poses(&q);
    assert_eq!(poses[6], robot.fk(&q));
    // Frame 0 is base_link rotated by pi about z (UR's base frame).
    let base = poses[0];
    assert!((base.rotation * Vector3::x() + Vector3::x()).norm() < 1e-15);
    assert!(base.translation.vector.norm() == 0.0);
    // The shoulder-lift axis (z of frame 1) is horizontal and at height d1.
    assert!((poses[1].translation.z - robot.dh.d[0]).abs() < 1e-15);
    assert!((poses[1].rotation * Vector3::z()).z.abs() < 1e-15);
}

/// Angle between two orientations from their matrices (||Ra - Rb||_F = 2 sqrt(2) sin(angle / 2)),
/// independent of the crate and exact for small angles (nalgebra's `angle_to` is not below 1e-8).
fn angle_between(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    let diff = a.to_rotation_matrix().matrix() - b.to_rotation_matrix().matrix();
    2.0 * (diff.norm() / (2.0 * 2f64.sqrt())).min(1.0).asin()
}
