//! Gamepads through gilrs (evdev on Linux), Xbox layout names:
//!
//! | control | does |
//! |---|---|
//! | LB (hold) | deadman: no motion unless held |
//! | left stick | TCP x (up = away from the base) and y (left = +y) |
//! | right stick | up/down = TCP z, left/right = yaw |
//! | d-pad | up/down = pitch, left/right = roll |
//! | A | gripper open / close |
//! | X / Y | speed down / up |
//! | B | stop |
//! | Start | start episode; RB = end (success); Back = end (failure) |
//! | right stick click | discard; left stick click = next task; Guide = quit |

use gilrs::{Axis, Button, Gilrs};
use nalgebra::Vector3;

use crate::input::{DeviceError, EpisodeCommand, GripperCommand, InputDevice, InputEvent};

/// Sticks inside this radius read as zero.
pub const DEADZONE: f64 = 0.12;

/// Key help shown on the status line.
pub const GAMEPAD_HELP: &str = "hold LB + sticks/d-pad to move  A grip  X/Y speed  B stop | Start record  RB success  Back failure  R3 discard  L3 next  Guide quit";

/// One reading of a gamepad's controls.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PadState {
    /// Left stick x, y; right stick x, y (gilrs convention: up and right positive).
    pub sticks: [f64; 4],
    pub dpad: [bool; 4],
    /// Buttons in [`BUTTONS`] order.
    pub buttons: [bool; 11],
}

/// The buttons read, in `PadState::buttons` order.
pub const BUTTONS: [Button; 11] = [
    Button::LeftTrigger,
    Button::South,
    Button::West,
    Button::North,
    Button::East,
    Button::Start,
    Button::RightTrigger,
    Button::Select,
    Button::RightThumb,
    Button::LeftThumb,
    Button::Mode,
];

fn dead(v: f64) -> f64 {
    if v.abs() < DEADZONE {
        0.0
    } else {
        // Rescale so motion starts from zero at the edge of the dead zone.
        v.signum() * (v.abs() - DEADZONE) / (1.0 - DEADZONE)
    }
}

/// The events from one reading, given the previous one (pure: the tests drive it).
pub fn map_pad(prev: &PadState, now: &PadState) -> Vec<InputEvent> {
    let mut events = Vec::new();
    let pressed = |i: usize| now.buttons[i] && !prev.buttons[i];
    if now.buttons[0] != prev.buttons[0] {
        events.push(InputEvent::Deadman(now.buttons[0]));
    }
    let [lx, ly, rx, ry] = now.sticks.map(dead);
    let d = |b: bool| if b { 1.0 } else { 0.0 };
    let [up, down, left, right] = now.dpad;
    events.push(InputEvent::Twist {
        linear: Vector3::new(ly, -lx, ry),
        angular: Vector3::new(d(right) - d(left), d(up) - d(down), -rx),
    });
    let commands = [
        (1, InputEvent::Gripper(GripperCommand::Toggle)),
        (2, InputEvent::Speed(-1)),
        (3, InputEvent::Speed(1)),
        (4, InputEvent::Stop),
        (5, InputEvent::Episode(EpisodeCommand::Start)),
        (6, InputEvent::Episode(EpisodeCommand::EndSuccess)),
        (7, InputEvent::Episode(EpisodeCommand::EndFailure)),
        (8, InputEvent::Episode(EpisodeCommand::Discard)),
        (9, InputEvent::Episode(EpisodeCommand::NextTask)),
        (10, InputEvent::Episode(EpisodeCommand::Quit)),
    ];
    for (i, event) in commands {
        if pressed(i) {
            events.push(event);
        }
    }
    events
}

/// The first connected gamepad.
pub struct Gamepad {
    gilrs: Gilrs,
    id: gilrs::GamepadId,
    name: String,
    last: PadState,
}

impl std::fmt::Debug for Gamepad {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Gamepad")
            .field("name", &self.name)
            .finish_non_exhaustive()
    }
}

impl Gamepad {
    pub fn open() -> Result<Self, DeviceError> {
        let gilrs = Gilrs::new().map_err(|e| DeviceError::Failed {
            device: "gamepad".into(),
            reason: e.to_string(),
        })?;
        let (id, name) = gilrs
            .gamepads()
            .find(|(_, g)| g.is_connected())
            .map(|(id, g)| (id, g.name().to_owned()))
            .ok_or_else(|| DeviceError::NotFound {
                device: "gamepad".into(),
                hint: "none connected (check /dev/input/event* permissions: the input group)"
                    .into(),
            })?;
        Ok(Self {
            gilrs,
            id,
            name,
            last: PadState::default(),
        })
    }

    fn read(&self) -> Option<PadState> {
        let pad = self.gilrs.connected_gamepad(self.id)?;
        let axis = |a| f64::from(pad.value(a));
        Some(PadState {
            sticks: [
                axis(Axis::LeftStickX),
                axis(Axis::LeftStickY),
                axis(Axis::RightStickX),
                axis(Axis::RightStickY),
            ],
            dpad: [
                pad.is_pressed(Button::DPadUp),
                pad.is_pressed(Button::DPadDown),
                pad.is_pressed(Button::DPadLeft),
                pad.is_pressed(Button::DPadRight),
            ],
            buttons: BUTTONS.map(|b| pad.is_pressed(b)),
        })
    }
}

impl InputDevice for Gamepad {
    fn name(&self) -> String {
        format!("gamepad {}", self.name)
    }

    fn has_deadman(&self) -> bool {
        true
    }

    fn poll(&mut self) -> Result<Vec<InputEvent>, DeviceError> {
        // Drain gilrs' queue so that its cached state is current.
        while self.gilrs.next_event().is_some() {}
        let now = self.read().ok_or_else(|| DeviceError::Lost {
            device: self.name(),
        })?;
        let events = map_pad(&self.last, &now);
        self.last = now;
        Ok(events)
    }

    fn help(&self) -> &'static str {
        GAMEPAD_HELP
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sticks_become_twists_and_buttons_fire_once_per_press() {
        let idle = PadState::default();
        let mut held = idle;
        held.buttons[0] = true;
        held.sticks = [0.05, 1.0, -1.0, 0.0];
        let events = map_pad(&idle, &held);
        assert_eq!(events[0], InputEvent::Deadman(true));
        let InputEvent::Twist { linear, angular } = events[1] else {
            panic!("{events:?}")
        };
        // Stick up = +x; inside the dead zone = 0; right stick left = +yaw.
        assert_eq!(linear, Vector3::new(1.0, 0.0, 0.0));
        assert_eq!(angular, Vector3::new(0.0, 0.0, 1.0));
        // Just outside the dead zone moves slowly, not with a jump.
        let mut edge = held;
        edge.sticks = [0.0, DEADZONE + 0.01, 0.0, 0.0];
        let InputEvent::Twist { linear, .. } = map_pad(&held, &edge)[0] else {
            panic!()
        };
        assert!(linear.x > 0.0 && linear.x < 0.02, "{linear}");

        let mut a = held;
        a.buttons[1] = true;
        a.buttons[5] = true;
        let events = map_pad(&held, &a);
        assert!(events.contains(&InputEvent::Gripper(GripperCommand::Toggle)));
        assert!(events.contains(&InputEvent::Episode(EpisodeCommand::Start)));
        // Still held: no repeat.
        assert_eq!(map_pad(&a, &a).len(), 1, "only the twist");
        // Releasing the deadman.
        let events = map_pad(&a, &idle);
        assert_eq!(events[0], InputEvent::Deadman(false));
    }
}
