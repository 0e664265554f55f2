//! What every input device produces: device-independent events.

use nalgebra::Vector3;

/// A recording control, from the device or the terminal.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EpisodeCommand {
    Start,
    EndSuccess,
    EndFailure,
    /// Throw the current (or last) episode away and record it again.
    Discard,
    NextTask,
    Quit,
}

/// A gripper command.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum GripperCommand {
    Open,
    Close,
    Toggle,
    /// Opening width, m.
    Set(f64),
}

/// One input event, device-independent.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum InputEvent {
    /// Continuous 6-DoF deflection, each axis in -1..1 (translation in base_link x, y, z;
    /// rotation about base_link x, y, z at the TCP). Held until the next one; zero stops.
    Twist {
        linear: Vector3<f64>,
        angular: Vector3<f64>,
    },
    /// A discrete step of the pose target, in units of one step (the keyboard: one key press
    /// or auto-repeat moves the target by speed x step time).
    Nudge {
        linear: Vector3<f64>,
        angular: Vector3<f64>,
    },
    /// Whether the deadman is held (devices without one never send it).
    Deadman(bool),
    Gripper(GripperCommand),
    /// Change the speed level by this many steps.
    Speed(i32),
    /// Stop the arm now and hold.
    Stop,
    Episode(EpisodeCommand),
}

/// Why a device stopped working.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    #[error("{device}: {reason}")]
    Failed { device: String, reason: String },
    #[error("{device} disconnected")]
    Lost { device: String },
    #[error("no {device} found: {hint}")]
    NotFound { device: String, hint: String },
}

/// An input device: polled by the teleop loop at its rate, never blocking.
pub trait InputDevice {
    /// Short name for logs and the status line (`keyboard`, `gamepad Xbox Controller`, ...).
    fn name(&self) -> String;
    /// Whether motion requires a held deadman (then no motion until `Deadman(true)`).
    fn has_deadman(&self) -> bool;
    /// The events since the last poll. An error means the device is gone: the teleop loop stops
    /// the arm.
    fn poll(&mut self) -> Result<Vec<InputEvent>, DeviceError>;
    /// Key help for the status line.
    fn help(&self) -> &'static str;
}
