//! Forward kinematics, the geometric Jacobian and inverse kinematics of the arm.
//!
//! All poses are in `base_link` (see the crate docs for the frames). Internally the DH chain
//! starts at `base_link_inertia` (`base_link_from_base = Rz(pi)`).
//!
//! Inverse kinematics is the closed-form solution of the UR family (Hawkins 2013, "Analytic
//! inverse kinematics for the Universal Robots UR-5/UR-10 arms"): two shoulder-pan solutions,
//! two wrist-2 solutions and two elbow solutions, up to eight branches. [`RobotDescription::ik`]
//! picks the branch nearest a seed, wrapping each joint by multiples of 2 pi to the equivalent
//! nearest the seed within the limits, polishes it with a few Newton steps, and falls back to
//! damped least squares where the closed form degenerates (wrist, shoulder and elbow
//! singularities).

use std::f64::consts::{FRAC_PI_2, PI, TAU};

use nalgebra::{Isometry3, Matrix6, Translation3, UnitQuaternion, Vector3, Vector6};

use crate::geometry::{rotation_x_exact, rotation_z_pi};
use crate::{Joints, RobotDescription};

/// Largest tool0 position error [`RobotDescription::ik`] accepts, m.
pub const IK_POSITION_TOLERANCE_M: f64 = 1e-9;
/// Largest tool0 orientation error [`RobotDescription::ik`] accepts, rad.
pub const IK_ORIENTATION_TOLERANCE_RAD: f64 = 1e-9;

/// Below this |sin(q5)| the wrist is treated as singular (q4 and q6 turn about parallel axes).
const WRIST_SINGULAR_SIN: f64 = 1e-12;
/// Below this |sin(q5)| the q6 from the orientation is checked against the arm's reach.
const WRIST_NEAR_SINGULAR_SIN: f64 = 1e-5;
/// How far past +-1 an arccos argument may be and still be treated as rounding. Loose, since
/// every branch is refined and checked against the target afterwards.
const ACOS_SLACK: f64 = 1e-7;
/// The elbow's arccos argument gets more slack: next to a wrist singularity q6 is only known to
/// eps / sin(q5), which moves frame 4 by d5 times that; at a stretched elbow refinement then
/// recovers the exact solution from the clamped one.
const ELBOW_SLACK: f64 = 1e-4;
/// How far past [`RobotDescription::max_reach_m`] the wrist centre may be (rounding), m.
const REACH_SLACK_M: f64 = 1e-9;
/// How far past a joint limit a closed-form value may be and still be clamped onto it, rad.
const LIMIT_SLACK_RAD: f64 = 1e-9;
/// The residual at which refinement stops improving.
const RESIDUAL_FLOOR: f64 = 1e-13;

/// Why [`RobotDescription::ik`] found no joint positions.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IkError {
    /// The target pose (or the seed) holds NaN or infinity.
    #[error("IK target pose or seed contains NaN or infinity")]
    NonFinite,
    /// The wrist centre (tool0 moved back by d6 along its z) is farther from the shoulder than
    /// the arm reaches.
    #[error(
        "IK target out of reach: the wrist centre is {distance_m:.3} m from the shoulder, the arm \
         reaches {max_reach_m:.3} m ({excess_m:.3} m too far)",
        excess_m = distance_m - max_reach_m
    )]
    Unreachable {
        /// Distance from the shoulder centre to the wrist centre, m.
        distance_m: f64,
        /// [`RobotDescription::max_reach_m`].
        max_reach_m: f64,
    },
    /// Every closed-form branch puts some joint outside its limits (this one on the branch
    /// nearest the seed).
    #[error(
        "IK: every solution violates a joint limit; nearest needs {joint} = {value_rad:.4} rad, \
         outside [{lower_rad:.4}, {upper_rad:.4}]"
    )]
    OutOfLimits {
        /// Joint name.
        joint: &'static str,
        /// The value the branch needs, rad.
        value_rad: f64,
        /// The joint's lower limit, rad.
        lower_rad: f64,
        /// The joint's upper limit, rad.
        upper_rad: f64,
    },
    /// Damped least squares (near a singularity, or at a pose the closed form cannot reach)
    /// ended with this residual.
    #[error(
        "IK did not converge: best residual {position_error_m:.3e} m, \
         {orientation_error_rad:.3e} rad"
    )]
    NoConvergence {
        /// Remaining tool0 position error, m.
        position_error_m: f64,
        /// Remaining tool0 orientation error, rad.
        orientation_error_rad: f64,
    },
}

/// Pose error of `q` against a target, in base_link.
#[derive(Clone, Copy, Debug)]
struct Residual {
    /// Linear (3) then angular (3), matching the Jacobian's rows.
    error: Vector6<f64>,
    position_m: f64,
    orientation_rad: f64,
}

impl Residual {
    fn cost(&self) -> f64 {
        self.error.norm_squared()
    }

    fn within_tolerance(&self) -> bool {
        self.position_m < IK_POSITION_TOLERANCE_M
            && self.orientation_rad < IK_ORIENTATION_TOLERANCE_RAD
    }

    fn at_floor(&self) -> bool {
        self.position_m < RESIDUAL_FLOOR && self.orientation_rad < RESIDUAL_FLOOR
    }
}

/// `base_link_from_base`: UR's controller base frame (DH frame 0) in base_link, `Rz(pi)`.
pub fn base_link_from_base() -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::identity(), rotation_z_pi())
}

/// The rotation vector (axis times angle, rad) of `rotation`, accurate down to the smallest
/// angles: nalgebra's `angle()` / `scaled_axis()` go through `acos(w)` and read anything below
/// about 1e-8 rad as 0 or 3e-8.
pub fn rotation_vector(rotation: &UnitQuaternion<f64>) -> Vector3<f64> {
    let q = rotation.quaternion();
    // q and -q are the same rotation; take the one with w >= 0 for the shorter angle.
    let (w, v) = if q.w < 0.0 {
        (-q.w, -q.imag())
    } else {
        (q.w, q.imag())
    };
    let sin_half = v.norm();
    if sin_half < 1e-150 {
        return v * 2.0;
    }
    v * (2.0 * sin_half.atan2(w) / sin_half)
}

/// `a` wrapped into `(-pi, pi]`.
fn wrap_pi(a: f64) -> f64 {
    let w = a - TAU * ((a + PI) / TAU).floor();
    // floor puts exactly +pi at -pi; keep +pi.
    if w <= -PI { w + TAU } else { w }
}

impl RobotDescription {
    /// DH transform `T_i = Rz(q) Tz(d_i) Tx(a_i) Rx(alpha_i)` of joint `i` (0-based).
    fn dh_transform(&self, i: usize, q: f64) -> Isometry3<f64> {
        let (d, a, alpha) = (self.dh.d[i], self.dh.a[i], self.dh.alpha[i]);
        let (s, c) = q.sin_cos();
        let rotation =
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), q) * rotation_x_exact(alpha);
        Isometry3::from_parts(Translation3::new(a * c, a * s, d), rotation)
    }

    /// `base_link_from_tool0`: `Rz(pi) * T_1 ... T_6`.
    pub fn fk(&self, q: &Joints) -> Isometry3<f64> {
        (0..6).fold(base_link_from_base(), |acc, i| {
            acc * self.dh_transform(i, q[i])
        })
    }

    /// `base_link_from_tcp`.
    pub fn fk_tcp(&self, q: &Joints) -> Isometry3<f64> {
        self.fk(q) * self.tool0_from_tcp()
    }

    /// `tool0_from_tcp`: a translation of [`crate::GripperSpec::tool0_to_tcp_m`] along tool0's z.
    pub fn tool0_from_tcp(&self) -> Isometry3<f64> {
        Isometry3::translation(0.0, 0.0, self.gripper.tool0_to_tcp_m)
    }

    /// `base_link_from_link_i` for the DH frames: index 0 is DH frame 0 (`base_link_inertia`,
    /// UR's base), index i is DH frame i (moved by joints 1..=i), index 6 is tool0.
    pub fn link_poses(&self, q: &Joints) -> [Isometry3<f64>; 7] {
        let mut poses = [base_link_from_base(); 7];
        for i in 0..6 {
            poses[i + 1] = poses[i] * self.dh_transform(i, q[i]);
        }
        poses
    }

    /// Geometric Jacobian of tool0 in base_link: rows are the linear velocity of tool0's origin
    /// (3) then the angular velocity (3), both in base_link; column i is joint i.
    pub fn jacobian(&self, q: &Joints) -> Matrix6<f64> {
        let poses = self.link_poses(q);
        let tool0 = poses[6].translation.vector;
        let mut jacobian = Matrix6::zeros();
        for (i, frame) in poses[..6].iter().enumerate() {
            let z = frame.rotation * Vector3::z();
            let linear = z.cross(&(tool0 - frame.translation.vector));
            jacobian.fixed_view_mut::<3, 1>(0, i).copy_from(&linear);
            jacobian.fixed_view_mut::<3, 1>(3, i).copy_from(&z);
        }
        jacobian
    }

    /// Farthest the wrist centre (DH frame 5's origin, tool0 moved back by d6 along its z) can
    /// be from the shoulder centre (`(0, 0, d1)` in base_link), m. A tool0 position can be at
    /// most `max_reach_m() + d6` from the shoulder.
    pub fn max_reach_m(&self) -> f64 {
        let planar = self.dh.a[1].abs() + self.dh.a[2].abs() + self.dh.d[4];
        planar.hypot(self.dh.d[3])
    }

    /// Every closed-form IK branch for `base_link_from_tool0` (up to 8, duplicates at
    /// singularities merged), each wrapped into the joint limits (the equivalent nearest zero).
    /// Branches that cannot be brought within the limits are left out; a non-finite or
    /// unreachable target gives none. At a wrist singularity (q5 = 0 or pi, a one-parameter
    /// family) q6 is 0 where the arm can reach that way, else the nearest q6 that works.
    pub fn ik_solutions(&self, base_link_from_tool0: &Isometry3<f64>) -> Vec<Joints> {
        if !isometry_is_finite(base_link_from_tool0) {
            return Vec::new();
        }
        let base_from_tool0 = base_link_from_base().inverse() * base_link_from_tool0;
        let zero = [0.0; 6];
        let mut solutions: Vec<Joints> = Vec::new();
        for branch in self.closed_form(&base_from_tool0, 0.0) {
            let Ok(q) = self.wrap_near(&branch, &zero) else {
                continue;
            };
            let Some(q) = self.polish(base_link_from_tool0, q) else {
                continue;
            };
            let duplicate = solutions
                .iter()
                .any(|s| s.iter().zip(&q).all(|(a, b)| (a - b).abs() < 1e-9));
            if !duplicate {
                solutions.push(q);
            }
        }
        solutions
    }

    /// Joint positions reaching `base_link_from_tool0`, on the branch nearest `seed`.
    ///
    /// Each joint is the 2 pi-equivalent nearest the seed that stays within its limits. Near a
    /// singularity (or where the closed form fails by rounding) damped least squares takes over,
    /// seeded from the best branch and then from `seed`. The result reproduces the pose within
    /// [`IK_POSITION_TOLERANCE_M`] and [`IK_ORIENTATION_TOLERANCE_RAD`], and is never NaN.
    pub fn ik(
        &self,
        base_link_from_tool0: &Isometry3<f64>,
        seed: &Joints,
    ) -> Result<Joints, IkError> {
        if !isometry_is_finite(base_link_from_tool0) || seed.iter().any(|v| !v.is_finite()) {
            return Err(IkError::NonFinite);
        }
        let base_from_tool0 = base_link_from_base().inverse() * base_link_from_tool0;
        let distance_m = self.wrist_centre_distance_m(&base_from_tool0);
        let max_reach_m = self.max_reach_m();
        if distance_m > max_reach_m + REACH_SLACK_M {
            return Err(IkError::Unreachable {
                distance_m,
                max_reach_m,
            });
        }

        // Closed-form branches, nearest the seed first.
        let mut candidates: Vec<(f64, Joints)> = Vec::new();
        let mut violations: Vec<(f64, IkError)> = Vec::new();
        for branch in self.closed_form(&base_from_tool0, seed[5]) {
            match self.wrap_near(&branch, seed) {
                Ok(q) => candidates.push((joint_distance(&q, seed), q)),
                Err(e) => violations.push((joint_distance(&branch, seed), e)),
            }
        }
        candidates.sort_by(|a, b| a.0.total_cmp(&b.0));
        if candidates.is_empty()
            && let Some((_, e)) = violations.into_iter().min_by(|a, b| a.0.total_cmp(&b.0))
        {
            return Err(e);
        }

        let mut best: Option<(Joints, Residual)> = None;
        let mut keep_best = |q: Joints, r: Residual| {
            if best.as_ref().is_none_or(|(_, b)| r.cost() < b.cost()) {
                best = Some((q, r));
            }
        };
        for &(_, q) in &candidates {
            let (q, r) = self.refine(base_link_from_tool0, q, 50);
            if r.within_tolerance()
                && let Ok(q) = self.wrap_near(&q, seed)
            {
                return Ok(q);
            }
            keep_best(q, r);
        }
        // Damped least squares from the seed: the closed form degenerated or failed by rounding.
        let start = self.clamp_to_limits(seed);
        let (q, r) = self.refine(base_link_from_tool0, start, 300);
        if r.within_tolerance()
            && let Ok(q) = self.wrap_near(&q, seed)
        {
            return Ok(q);
        }
        keep_best(q, r);
        let (position_error_m, orientation_error_rad) = best
            .map_or((f64::INFINITY, f64::INFINITY), |(_, r)| {
                (r.position_m, r.orientation_rad)
            });
        Err(IkError::NoConvergence {
            position_error_m,
            orientation_error_rad,
        })
    }

    /// [`RobotDescription::ik`] for a TCP target: `base_link_from_tcp * tcp_from_tool0`.
    pub fn ik_tcp(
        &self,
        base_link_from_tcp: &Isometry3<f64>,
        seed: &Joints,
    ) -> Result<Joints, IkError> {
        self.ik(
            &(base_link_from_tcp * self.tool0_from_tcp().inverse()),
            seed,
        )
    }

    /// `q` with every joint clamped into its limits.
    pub fn clamp_to_limits(&self, q: &Joints) -> Joints {
        std::array::from_fn(|i| q[i].clamp(self.joints[i].lower_rad, self.joints[i].upper_rad))
    }

    fn wrist_centre_distance_m(&self, base_from_tool0: &Isometry3<f64>) -> f64 {
        let z6 = base_from_tool0.rotation * Vector3::z();
        let wrist = base_from_tool0.translation.vector - z6 * self.dh.d[5];
        (wrist - Vector3::new(0.0, 0.0, self.dh.d[0])).norm()
    }

    /// The closed-form branches in DH frame 0, each joint in `(-pi, pi]`. `q6_hint` is used for
    /// q6 where the wrist is singular (any q6 works there; q4 absorbs it).
    fn closed_form(&self, base_from_tool0: &Isometry3<f64>, q6_hint: f64) -> Vec<Joints> {
        let [_, _, _, d4, _, d6] = self.dh.d;
        let (a2, a3) = (self.dh.a[1], self.dh.a[2]);
        let rotation = base_from_tool0.rotation.to_rotation_matrix();
        let r = rotation.matrix();
        let (n, o, z6) = (r.column(0), r.column(1), r.column(2));
        let p = base_from_tool0.translation.vector;
        let wrist = p - z6 * d6;

        let radius = wrist.x.hypot(wrist.y);
        let Some(shoulder) = acos_checked(d4 / radius) else {
            return Vec::new();
        };
        let psi = wrist.y.atan2(wrist.x);
        let mut branches = Vec::with_capacity(8);
        for q1 in [psi + shoulder + FRAC_PI_2, psi - shoulder + FRAC_PI_2] {
            let (s1, c1) = q1.sin_cos();
            // Everything off the arm plane lies along z1 = (s1, -c1, 0): p . z1 = d4 + d6 c5.
            // Everything off the arm plane lies along z1 = (s1, -c1, 0): z6 . z1 = c5 (the
            // position part, p . z1 = d4 + d6 c5, holds by the choice of q1), while
            // x6 . z1 = c6 s5 and y6 . z1 = -s6 s5 give |s5| without acos's loss of precision.
            let c5 = z6.x * s1 - z6.y * c1;
            let (nz, oz) = (n.x * s1 - n.y * c1, o.x * s1 - o.y * c1);
            let s5_abs = nz.hypot(oz);
            let wrist_singular = s5_abs < WRIST_SINGULAR_SIN;
            let wrist_2 = if wrist_singular {
                if c5 > 0.0 { 0.0 } else { PI }
            } else {
                s5_abs.atan2(c5)
            };
            let wrist_branches: &[f64] = if wrist_singular {
                &[wrist_2]
            } else {
                &[wrist_2, -wrist_2]
            };
            for &q5 in wrist_branches {
                let s5 = q5.sin();
                let q6 = if wrist_singular {
                    self.singular_q6(q1, base_from_tool0, c5 > 0.0, q6_hint)
                } else {
                    let sign = s5.signum();
                    let q6 = (-oz * sign).atan2(nz * sign);
                    if s5_abs < WRIST_NEAR_SINGULAR_SIN {
                        // q6 is only good to eps / |s5| here, enough to break a stretched elbow;
                        // keep it if the arm can still reach, else take the nearest that can.
                        self.singular_q6(q1, base_from_tool0, c5 > 0.0, q6)
                    } else {
                        q6
                    }
                };
                // Frame 4 in frame 1: the planar 2R problem for q2, q3, and q4 from the rest.
                let one_from_four = self.dh_transform(0, q1).inverse()
                    * base_from_tool0
                    * self.dh_transform(5, q6).inverse()
                    * self.dh_transform(4, q5).inverse();
                let (x, y) = (one_from_four.translation.x, one_from_four.translation.y);
                let c3 = (x * x + y * y - a2 * a2 - a3 * a3) / (2.0 * a2 * a3);
                let Some(elbow) = acos_within(c3, ELBOW_SLACK) else {
                    continue;
                };
                let x4 = one_from_four.rotation * Vector3::x();
                let q234 = x4.y.atan2(x4.x);
                for q3 in [elbow, -elbow] {
                    let (s3, c3) = q3.sin_cos();
                    let q2 = y.atan2(x) - (a3 * s3).atan2(a2 + a3 * c3);
                    let q4 = q234 - q2 - q3;
                    let q = [q1, q2, q3, q4, q5, q6].map(wrap_pi);
                    if q.iter().all(|v| v.is_finite()) {
                        branches.push(q);
                    }
                }
            }
        }
        branches
    }

    /// q6 at (or next to) the wrist singularity (q5 = 0 or pi), where axes 2, 3, 4 and 6 are
    /// parallel and only `q2 + q3 + q4 +- q6` is fixed by the orientation. Keeps `q6_hint` where
    /// that leaves the 2R problem for q2, q3 solvable, else moves q6 as little as needed (at a
    /// stretched or folded elbow exactly one q6 works).
    fn singular_q6(
        &self,
        q1: f64,
        base_from_tool0: &Isometry3<f64>,
        q5_zero: bool,
        q6_hint: f64,
    ) -> f64 {
        let (a2, a3, d5) = (self.dh.a[1].abs(), self.dh.a[2].abs(), self.dh.d[4]);
        let one_from_six = self.dh_transform(0, q1).inverse() * base_from_tool0;
        let r = one_from_six.rotation.to_rotation_matrix();
        let r = r.matrix();
        // q5 = 0: R16 = Rz(q234 + q6); q5 = pi: R16 = Rz(q234 - q6) Ry(pi).
        let (theta, preferred_q234) = if q5_zero {
            let theta = r[(1, 0)].atan2(r[(0, 0)]);
            (theta, theta - q6_hint)
        } else {
            let theta = (-r[(1, 0)]).atan2(-r[(0, 0)]);
            (theta, theta + q6_hint)
        };
        // Frame 4's origin is P - d5 (sin q234, -cos q234), P = tool0 in frame 1's plane. It must
        // lie between |a2| - |a3| and |a2| + |a3| from the shoulder-lift axis.
        let (px, py) = (one_from_six.translation.x, one_from_six.translation.y);
        let p_norm = px.hypot(py);
        if p_norm < 1e-12 {
            return q6_hint;
        }
        let beta = px.atan2(-py);
        let bound = |reach: f64| {
            ((p_norm * p_norm + d5 * d5 - reach * reach) / (2.0 * d5 * p_norm))
                .clamp(-1.0, 1.0)
                .acos()
        };
        let (outer, inner) = (bound(a2 + a3), bound((a2 - a3).abs()));
        let deviation = wrap_pi(preferred_q234 - beta);
        let q234 = if inner <= outer {
            beta + deviation.abs().clamp(inner, outer).copysign(deviation)
        } else {
            preferred_q234
        };
        if q5_zero { theta - q234 } else { q234 - theta }
    }

    /// Each joint of `q` moved by multiples of 2 pi to the value nearest `seed` within its
    /// limits (values a rounding error past a limit are clamped onto it).
    fn wrap_near(&self, q: &Joints, seed: &Joints) -> Result<Joints, IkError> {
        let mut out = [0.0; 6];
        for i in 0..6 {
            let limit = &self.joints[i];
            let k_range = |slack: f64| {
                let k_min = ((limit.lower_rad - slack - q[i]) / TAU).ceil();
                let k_max = ((limit.upper_rad + slack - q[i]) / TAU).floor();
                (k_min <= k_max).then_some((k_min, k_max))
            };
            // The slack only where no equivalent is strictly inside: clamping moves the joint.
            let Some((k_min, k_max)) = k_range(0.0).or_else(|| k_range(LIMIT_SLACK_RAD)) else {
                return Err(IkError::OutOfLimits {
                    joint: limit.name,
                    value_rad: q[i],
                    lower_rad: limit.lower_rad,
                    upper_rad: limit.upper_rad,
                });
            };
            let k = ((seed[i] - q[i]) / TAU).round().clamp(k_min, k_max);
            out[i] = (q[i] + k * TAU).clamp(limit.lower_rad, limit.upper_rad);
        }
        Ok(out)
    }

    fn residual(&self, target: &Isometry3<f64>, q: &Joints) -> Residual {
        let current = self.fk(q);
        let linear = target.translation.vector - current.translation.vector;
        let angular = rotation_vector(&(target.rotation * current.rotation.inverse()));
        let mut error = Vector6::zeros();
        error.fixed_rows_mut::<3>(0).copy_from(&linear);
        error.fixed_rows_mut::<3>(3).copy_from(&angular);
        Residual {
            error,
            position_m: linear.norm(),
            orientation_rad: angular.norm(),
        }
    }

    /// Levenberg-Marquardt (damped least squares with adaptive damping), within the limits.
    /// Close to a solution this is Newton's method; at a singularity the damping keeps the steps
    /// bounded. Returns the best point found and its residual.
    fn refine(
        &self,
        target: &Isometry3<f64>,
        start: Joints,
        max_iterations: usize,
    ) -> (Joints, Residual) {
        let mut q = start;
        let mut residual = self.residual(target, &q);
        let mut damping = 1e-6;
        for _ in 0..max_iterations {
            if residual.at_floor() {
                break;
            }
            // Damped pseudo-inverse through the SVD: accurate in the small singular directions
            // (the normal equations would square their condition number).
            let svd = self.jacobian(&q).svd(true, true);
            let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
                break;
            };
            let projected = u.transpose() * residual.error;
            let scaled = Vector6::from_fn(|i, _| {
                let sigma = svd.singular_values[i];
                projected[i] * sigma / (sigma * sigma + damping)
            });
            let step = v_t.transpose() * scaled;
            let trial: Joints = self.clamp_to_limits(&std::array::from_fn(|i| q[i] + step[i]));
            let trial_residual = self.residual(target, &trial);
            if trial_residual.cost() < residual.cost() {
                q = trial;
                residual = trial_residual;
                damping = (damping * 0.1).max(1e-15);
            } else {
                damping *= 10.0;
                if damping > 1e6 {
                    break;
                }
            }
        }
        (q, residual)
    }

    /// `q` if its residual is tiny, else refined; `None` if refinement does not get there.
    fn polish(&self, target: &Isometry3<f64>, q: Joints) -> Option<Joints> {
        let (refined, residual) = self.refine(target, q, 50);
        residual.within_tolerance().then_some(refined)
    }
}

/// `acos(x)` for `x` in `[-1, 1]` (rounding slack allowed), else `None`.
fn acos_checked(x: f64) -> Option<f64> {
    acos_within(x, ACOS_SLACK)
}

/// `acos(x)` for `x` in `[-1 - slack, 1 + slack]`, clamped, else `None`.
fn acos_within(x: f64, slack: f64) -> Option<f64> {
    if !x.is_finite() || x.abs() > 1.0 + slack {
        return None;
    }
    Some(x.clamp(-1.0, 1.0).acos())
}

fn joint_distance(a: &Joints, b: &Joints) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

fn isometry_is_finite(pose: &Isometry3<f64>) -> bool {
    pose.translation.vector.iter().all(|v| v.is_finite())
        && pose.rotation.coords.iter().all(|v| v.is_finite())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::RobotModel;

    #[test]
    fn wrap_pi_range() {
        for a in [-7.0, -PI, -1.0, 0.0, 1.0, PI, 4.0, 10.0] {
            let w = wrap_pi(a);
            assert!(w > -PI && w <= PI, "{a} -> {w}");
            assert!(((a - w) / TAU - ((a - w) / TAU).round()).abs() < 1e-12);
        }
        assert_eq!(wrap_pi(PI), PI);
        assert_eq!(wrap_pi(-PI), PI);
    }

    #[test]
    fn zero_pose_is_the_stretched_arm() {
        let robot = RobotDescription::new(RobotModel::Ur3);
        let pose = robot.fk(&[0.0; 6]);
        let [d1, _, _, d4, d5, d6] = robot.dh.d;
        let reach = robot.dh.a[1] + robot.dh.a[2];
        // In UR's base frame tool0 is at (a2 + a3, -(d4 + d6), d1 - d5); base_link flips x, y.
        let expected = Vector3::new(-reach, d4 + d6, d1 - d5);
        assert!(
            (pose.translation.vector - expected).norm() < 1e-12,
            "{pose}"
        );
    }
}
