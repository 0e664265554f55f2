//! Teleoperation: input devices become TCP targets on the bus, plus recording controls.
//!
//! Every device implements [`InputDevice`] and produces device-independent [`InputEvent`]s; the
//! pure [`Teleop`] core turns them into one `fiveshot_msgs/Target` per tick (pose targets for
//! keyboard steps, twists for the gamepad and SpaceMouse, a stop when the deadman is released)
//! and episode controls. The driver's motion layer does IK, limits and smoothing, and its
//! watchdog stops the arm if teleop dies. [`app::run`] is `fiveshot teleop`.

pub mod app;
pub mod gamepad;
mod input;
pub mod keyboard;
pub mod spacemouse;
mod teleop;

pub use app::{DeviceKind, TeleopArgs, TeleopError, TeleopReport, run, run_with};
pub use input::{DeviceError, EpisodeCommand, GripperCommand, InputDevice, InputEvent};
pub use teleop::{EpisodeStatus, Motion, Teleop, TeleopConfig};
