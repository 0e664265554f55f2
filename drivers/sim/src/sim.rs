//! The simulation itself, independent of the bus: MuJoCo physics stepped at the controller rate
//! under the shared motion layer, and two offscreen cameras.

use std::rc::Rc;

use fiveshot_motion::{
    Command, MotionConfig, MotionController, MotionEvent, Setpoint, TargetOutcome,
};
use fiveshot_msgs::fiveshot_msgs::Target;
use fiveshot_robot::{
    GRIPPER_MIMIC_JOINT, HOME_JOINTS, JOINT_NAMES, Joints, MJCF_GRIPPER_ACTUATOR,
    MJCF_WRIST_CAMERA, RobotDescription, RobotModel,
};
use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

use fiveshot_tasks::{ObjectKind, ObjectSpec, ObjectState, WorldState};

use crate::scene::{FRONT_CAMERA, Quality, SceneSpec, TIMESTEP_S, button_joint, scene_mjcf};

/// How the simulator is set up.
#[derive(Clone, Debug, PartialEq)]
pub struct SimConfig {
    pub model: RobotModel,
    /// Controller rate; defaults to the model's (125 Hz CB3, 500 Hz e-Series).
    pub controller_rate_hz: Option<f64>,
    pub image_width: u32,
    pub image_height: u32,
    pub camera_fps: f64,
    pub quality: Quality,
    /// Render cameras at all (off for physics-only runs).
    pub cameras: bool,
    pub objects: Vec<ObjectSpec>,
    pub motion: MotionConfig,
    /// Replaces the generated MJCF (a user's own scene); must keep the robot's names.
    pub mjcf_override: Option<String>,
    pub initial_joints: Joints,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            model: RobotModel::Ur3,
            controller_rate_hz: None,
            image_width: 640,
            image_height: 480,
            camera_fps: 30.0,
            quality: Quality::Fast,
            cameras: true,
            objects: Vec::new(),
            motion: MotionConfig::default(),
            mjcf_override: None,
            initial_joints: HOME_JOINTS,
        }
    }
}

/// Why the simulator could not start or was handed something it cannot use.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("MuJoCo could not load the scene: {0}")]
    Load(String),
    #[error("the scene has no {kind} named {name:?} (custom MJCF must keep the robot's names)")]
    MissingName { kind: &'static str, name: String },
    #[error("offscreen rendering failed (is Mesa EGL installed? libegl1 libgl1-mesa-dri): {0}")]
    Render(String),
    #[error("motion layer: {0}")]
    Motion(String),
    #[error("invalid configuration: {0}")]
    Config(String),
}

/// One camera frame (rgb8, row-major, top row first).
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub camera: fiveshot_bus::Camera,
    pub stamp_s: f64,
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

/// Measured robot state after a cycle.
#[derive(Clone, Debug, PartialEq)]
pub struct RobotState {
    pub stamp_s: f64,
    pub position_rad: Joints,
    pub velocity_rad_s: Joints,
    pub effort_nm: Joints,
    pub gripper_opening_m: f64,
    pub gripper_velocity_m_s: f64,
    pub base_link_from_tcp: Isometry3<f64>,
}

/// The simulated UR3: physics, motion layer, cameras. Not `Send` (MuJoCo's GL context and the
/// Ruckig planner live on the thread that created them).
pub struct Sim {
    config: SimConfig,
    robot: RobotDescription,
    data: MjData<Rc<MjModel>>,
    motion: MotionController,
    renderer: Option<MjRenderer>,
    camera_ids: [usize; 2],
    handles: Handles,
    substeps: usize,
    cycle: u64,
    next_frame_s: f64,
    last_setpoint: Option<Setpoint>,
}

impl std::fmt::Debug for Sim {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Sim")
            .field("model", &self.config.model)
            .field("time_s", &self.time_s())
            .field("cycle", &self.cycle)
            .finish_non_exhaustive()
    }
}

impl Sim {
    /// Builds the scene, loads it in MuJoCo, places the arm at `initial_joints`.
    pub fn new(config: SimConfig) -> Result<Self, SimError> {
        let robot = RobotDescription::new(config.model);
        if config.image_width == 0 || config.image_height == 0 || config.camera_fps <= 0.0 {
            return Err(SimError::Config(format!(
                "image size {}x{} at {} fps",
                config.image_width, config.image_height, config.camera_fps
            )));
        }
        let rate_hz = config
            .controller_rate_hz
            .unwrap_or_else(|| config.model.controller_rate_hz());
        let substeps_f = 1.0 / (rate_hz * TIMESTEP_S);
        let substeps = substeps_f.round() as usize;
        if substeps == 0 || (substeps_f - substeps as f64).abs() > 1e-9 {
            return Err(SimError::Config(format!(
                "controller rate {rate_hz} Hz must divide the {} Hz physics rate",
                1.0 / TIMESTEP_S
            )));
        }
        let xml = match &config.mjcf_override {
            Some(xml) => xml.clone(),
            None => scene_mjcf(
                &robot,
                &SceneSpec {
                    objects: config.objects.clone(),
                    max_render_width: config.image_width,
                    max_render_height: config.image_height,
                    quality: config.quality,
                },
            ),
        };
        let model =
            Rc::new(MjModel::from_xml_string(&xml).map_err(|e| SimError::Load(e.to_string()))?);
        let data = MjData::new(Rc::clone(&model));
        let handles = Handles::find(&data, &robot)?;
        let find = |kind: &'static str, obj: MjtObjBase, name: &str| {
            model
                .name_to_id(obj, name)
                .ok_or_else(|| SimError::MissingName {
                    kind,
                    name: name.to_owned(),
                })
        };
        find("site", MjtObjBase::mjOBJ_SITE, "tcp")?;
        let camera_ids = [
            find("camera", MjtObjBase::mjOBJ_CAMERA, FRONT_CAMERA)?,
            find("camera", MjtObjBase::mjOBJ_CAMERA, MJCF_WRIST_CAMERA)?,
        ];
        let renderer = if config.cameras {
            let vis = &model.vis().global;
            if config.image_width > vis.offwidth as u32
                || config.image_height > vis.offheight as u32
            {
                return Err(SimError::Config(format!(
                    "render size {}x{} exceeds the offscreen buffer {}x{} (<visual><global offwidth offheight>)",
                    config.image_width, config.image_height, vis.offwidth, vis.offheight
                )));
            }
            Some(
                MjRenderer::builder()
                    .width(config.image_width)
                    .height(config.image_height)
                    .build(&model)
                    .map_err(|e| SimError::Render(e.to_string()))?,
            )
        } else {
            None
        };
        let mut motion_config = config.motion.clone();
        motion_config.controller_rate_hz = Some(rate_hz);
        let motion = MotionController::new(
            robot.clone(),
            motion_config,
            config.initial_joints,
            robot.gripper.stroke_m,
        )
        .map_err(|e| SimError::Motion(e.to_string()))?;
        let mut sim = Self {
            config,
            robot,
            data,
            motion,
            renderer,
            camera_ids,
            handles,
            substeps,
            cycle: 0,
            next_frame_s: 0.0,
            last_setpoint: None,
        };
        sim.place_arm(
            &sim.config.initial_joints.clone(),
            sim.robot.gripper.stroke_m,
        );
        Ok(sim)
    }

    fn place_arm(&mut self, q: &Joints, opening_m: f64) {
        let h = &self.handles;
        for ((joint, actuator), value) in h.arm_joints.iter().zip(&h.arm_actuators).zip(q) {
            joint.view_mut(&mut self.data).qpos[0] = *value;
            actuator.view_mut(&mut self.data).ctrl[0] = *value;
        }
        for finger in &h.fingers {
            finger.view_mut(&mut self.data).qpos[0] = opening_m / 2.0;
        }
        h.gripper.view_mut(&mut self.data).ctrl[0] = opening_m;
        self.data.forward();
    }

    /// Simulation time (s).
    pub fn time_s(&self) -> f64 {
        self.data.ffi().time
    }

    /// Controller period (s).
    pub fn dt_s(&self) -> f64 {
        self.substeps as f64 * TIMESTEP_S
    }

    pub fn robot(&self) -> &RobotDescription {
        &self.robot
    }

    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    /// Hands a target to the motion layer (validated there; a refusal is returned and also
    /// appears in [`Self::drain_events`]).
    pub fn set_target(
        &mut self,
        command: Command,
        gripper_opening_m: Option<f64>,
    ) -> Result<(), fiveshot_motion::SafetyViolation> {
        let now = self.time_s();
        self.motion.set_target(command, gripper_opening_m, now)
    }

    /// Hands one bus target to the motion layer ([`MotionController::apply_target`], the UR3
    /// bridge's path too), as the driver does with each one it takes. A target that cannot
    /// even be decoded comes back as the event to publish (motion-layer refusals are published
    /// from the motion events).
    pub fn apply_target(&mut self, msg: &Target) -> TargetOutcome {
        let now_s = self.time_s();
        self.motion.apply_target(msg, now_s)
    }

    /// Only the gripper.
    pub fn set_gripper(&mut self, opening_m: f64) -> Result<(), fiveshot_motion::SafetyViolation> {
        let now = self.time_s();
        self.motion.set_gripper(opening_m, now)
    }

    /// Motion-layer events since the last call.
    pub fn drain_events(&mut self) -> Vec<MotionEvent> {
        self.motion.drain_events()
    }

    /// The motion layer's last setpoint.
    pub fn last_setpoint(&self) -> Option<&Setpoint> {
        self.last_setpoint.as_ref()
    }

    /// One controller cycle: motion update, actuator commands, physics substeps. Returns the
    /// frames that came due during the cycle (30 Hz by simulation time).
    pub fn step_cycle(&mut self) -> Result<Vec<Frame>, SimError> {
        let now = self.time_s();
        let setpoint = self.motion.update(now);
        for (actuator, value) in self.handles.arm_actuators.iter().zip(setpoint.position_rad) {
            actuator.view_mut(&mut self.data).ctrl[0] = value;
        }
        self.handles.gripper.view_mut(&mut self.data).ctrl[0] = setpoint.gripper_opening_m;
        self.last_setpoint = Some(setpoint);
        for _ in 0..self.substeps {
            // Gravity and Coriolis compensation, as UR's controller does under servoj: the
            // position servos then track without a steady-state sag (6 mrad at the shoulder
            // without it).
            for joint in &self.handles.arm_joints {
                let bias = joint.view(&self.data).qfrc_bias[0];
                joint.view_mut(&mut self.data).qfrc_applied[0] = bias;
            }
            self.data.step();
        }
        self.cycle += 1;
        let mut frames = Vec::new();
        if self.renderer.is_some() && self.time_s() + 1e-9 >= self.next_frame_s {
            let stamp_s = self.time_s();
            self.next_frame_s += 1.0 / self.config.camera_fps;
            for camera in fiveshot_bus::Camera::ALL {
                frames.push(self.render(camera, stamp_s)?);
            }
        }
        Ok(frames)
    }

    /// Renders one camera now.
    pub fn render(
        &mut self,
        camera: fiveshot_bus::Camera,
        stamp_s: f64,
    ) -> Result<Frame, SimError> {
        let id = match camera {
            fiveshot_bus::Camera::Front => self.camera_ids[0],
            fiveshot_bus::Camera::Wrist => self.camera_ids[1],
        };
        let (width, height) = (self.config.image_width, self.config.image_height);
        let renderer = self
            .renderer
            .as_mut()
            .ok_or_else(|| SimError::Config("cameras are disabled".into()))?;
        renderer.set_camera(MjvCamera::new_fixed(id));
        renderer
            .sync_data(&mut self.data)
            .map_err(|e| SimError::Render(e.to_string()))?;
        renderer
            .render()
            .map_err(|e| SimError::Render(e.to_string()))?;
        let rgb = renderer
            .rgb_flat()
            .ok_or_else(|| SimError::Render("no RGB buffer".into()))?
            .to_vec();
        Ok(Frame {
            camera,
            stamp_s,
            width,
            height,
            rgb,
        })
    }

    /// Opens an on-screen viewer window on this scene (must be called on the main thread).
    #[cfg(feature = "viewer")]
    pub fn open_viewer(&self) -> Result<mujoco_rs::viewer::MjViewer, SimError> {
        mujoco_rs::viewer::MjViewer::builder()
            .window_name("fiveshot sim")
            .build_passive(self.data.model())
            .map_err(|e| SimError::Render(format!("viewer window: {e}")))
    }

    /// Shows the current state in `viewer` and handles its window events.
    #[cfg(feature = "viewer")]
    pub fn show(&mut self, viewer: &mut mujoco_rs::viewer::MjViewer) -> Result<(), SimError> {
        viewer.sync_data(&mut self.data);
        viewer
            .render()
            .map_err(|e| SimError::Render(format!("viewer window: {e}")))
    }

    /// Measured joints, gripper and TCP.
    pub fn state(&self) -> RobotState {
        let mut position_rad = [0.0; 6];
        let mut velocity_rad_s = [0.0; 6];
        let mut effort_nm = [0.0; 6];
        let h = &self.handles;
        for (i, (joint, actuator)) in h.arm_joints.iter().zip(&h.arm_actuators).enumerate() {
            let view = joint.view(&self.data);
            (position_rad[i], velocity_rad_s[i]) = (view.qpos[0], view.qvel[0]);
            effort_nm[i] = actuator.view(&self.data).force[0];
        }
        let [a, b] = h.fingers.each_ref().map(|f| f.view(&self.data).qpos[0]);
        let [va, vb] = h.fingers.each_ref().map(|f| f.view(&self.data).qvel[0]);
        RobotState {
            stamp_s: self.time_s(),
            position_rad,
            velocity_rad_s,
            effort_nm,
            gripper_opening_m: a + b,
            gripper_velocity_m_s: va + vb,
            base_link_from_tcp: self.site_pose("tcp").unwrap_or_else(Isometry3::identity),
        }
    }

    /// `base_link_from_<camera>_optical`: the ROS optical frame (z forward, x right, y down) of
    /// a camera; MuJoCo cameras look along -z with y up, a half turn about x away.
    pub fn camera_pose(&self, camera: fiveshot_bus::Camera) -> Option<Isometry3<f64>> {
        let name = match camera {
            fiveshot_bus::Camera::Front => FRONT_CAMERA,
            fiveshot_bus::Camera::Wrist => MJCF_WRIST_CAMERA,
        };
        let view = self.data.camera(name)?.view(&self.data);
        let xpos = Vector3::new(view.xpos[0], view.xpos[1], view.xpos[2]);
        let xmat = Matrix3::from_row_slice(&view.xmat[..9]);
        let mujoco = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(xmat));
        let optical =
            mujoco * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
        Some(Isometry3::from_parts(Translation3::from(xpos), optical))
    }

    fn site_pose(&self, name: &str) -> Option<Isometry3<f64>> {
        let site = self.data.site(name)?;
        let view = site.view(&self.data);
        let xpos = Vector3::new(view.xpos[0], view.xpos[1], view.xpos[2]);
        let xmat = Matrix3::from_row_slice(&view.xmat[..9]);
        let rotation =
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(xmat));
        Some(Isometry3::from_parts(Translation3::from(xpos), rotation))
    }

    /// Ground truth of every task object (success checks, experts): body poses, and the press
    /// depth of buttons.
    pub fn world(&self) -> WorldState {
        let objects = self
            .config
            .objects
            .iter()
            .filter_map(|o| {
                let body = self.data.body(&o.name)?;
                let view = body.view(&self.data);
                let q = view.xquat;
                let joint_m = match o.kind {
                    ObjectKind::Button { .. } => self
                        .data
                        .joint(&button_joint(&o.name))
                        .map(|j| j.view(&self.data).qpos[0]),
                    _ => None,
                };
                Some(ObjectState {
                    name: o.name.clone(),
                    position_m: [view.xpos[0], view.xpos[1], view.xpos[2]],
                    orientation_xyzw: [q[1], q[2], q[3], q[0]],
                    joint_m,
                })
            })
            .collect();
        WorldState {
            time_s: self.time_s(),
            objects,
        }
    }
}

/// Joint and actuator handles looked up once by name (the control loop runs at 125-500 Hz).
struct Handles {
    arm_joints: Vec<MjJointDataInfo>,
    arm_actuators: Vec<MjActuatorDataInfo>,
    /// The actuated finger joint and its mimic.
    fingers: [MjJointDataInfo; 2],
    gripper: MjActuatorDataInfo,
}

impl Handles {
    fn find(data: &MjData<Rc<MjModel>>, robot: &RobotDescription) -> Result<Self, SimError> {
        let missing = |kind: &'static str, name: &str| SimError::MissingName {
            kind,
            name: name.to_owned(),
        };
        let joint = |name: &str| data.joint(name).ok_or_else(|| missing("joint", name));
        let actuator = |name: &str| data.actuator(name).ok_or_else(|| missing("actuator", name));
        Ok(Self {
            arm_joints: JOINT_NAMES
                .iter()
                .map(|n| joint(n))
                .collect::<Result<_, _>>()?,
            arm_actuators: JOINT_NAMES
                .iter()
                .map(|n| actuator(n))
                .collect::<Result<_, _>>()?,
            fingers: [
                joint(robot.gripper.joint_name)?,
                joint(GRIPPER_MIMIC_JOINT)?,
            ],
            gripper: actuator(MJCF_GRIPPER_ACTUATOR)?,
        })
    }
}
