//! The terminal keyboard (crossterm raw mode: no display server, works over SSH).
//!
//! Terminals send key presses and auto-repeats but (mostly) no releases, so keys move the TCP
//! pose target by steps: each press or repeat moves it by speed x one step time. The driver's
//! Ruckig layer smooths the steps into motion.

use std::time::Duration;

use crossterm::event::{Event, KeyCode, KeyEvent, KeyEventKind, KeyModifiers};
use nalgebra::Vector3;

use crate::input::{DeviceError, EpisodeCommand, GripperCommand, InputDevice, InputEvent};

/// Key help shown on the status line.
pub const KEYBOARD_HELP: &str = "w/s x  a/d y  r/f z  u/o roll  i/k pitch  j/l yaw  space grip  +/- speed  \
     . stop  | 1 start  2 success  3 failure  0 discard  n next  q quit";

/// The event a key stands for (pure: the tests drive it with synthetic keys).
pub fn map_key(key: &KeyEvent) -> Option<InputEvent> {
    if key.kind == KeyEventKind::Release {
        return None;
    }
    if key.modifiers.contains(KeyModifiers::CONTROL) && key.code == KeyCode::Char('c') {
        return Some(InputEvent::Episode(EpisodeCommand::Quit));
    }
    let nudge = |l: [f64; 3], a: [f64; 3]| InputEvent::Nudge {
        linear: Vector3::from(l),
        angular: Vector3::from(a),
    };
    let event = match key.code {
        KeyCode::Char(c) => match c.to_ascii_lowercase() {
            'w' => nudge([1.0, 0.0, 0.0], [0.0; 3]),
            's' => nudge([-1.0, 0.0, 0.0], [0.0; 3]),
            'a' => nudge([0.0, 1.0, 0.0], [0.0; 3]),
            'd' => nudge([0.0, -1.0, 0.0], [0.0; 3]),
            'r' => nudge([0.0, 0.0, 1.0], [0.0; 3]),
            'f' => nudge([0.0, 0.0, -1.0], [0.0; 3]),
            'u' => nudge([0.0; 3], [1.0, 0.0, 0.0]),
            'o' => nudge([0.0; 3], [-1.0, 0.0, 0.0]),
            'i' => nudge([0.0; 3], [0.0, 1.0, 0.0]),
            'k' => nudge([0.0; 3], [0.0, -1.0, 0.0]),
            'j' => nudge([0.0; 3], [0.0, 0.0, 1.0]),
            'l' => nudge([0.0; 3], [0.0, 0.0, -1.0]),
            ' ' => InputEvent::Gripper(GripperCommand::Toggle),
            '+' | '=' => InputEvent::Speed(1),
            '-' | '_' => InputEvent::Speed(-1),
            '.' => InputEvent::Stop,
            '1' => InputEvent::Episode(EpisodeCommand::Start),
            '2' => InputEvent::Episode(EpisodeCommand::EndSuccess),
            '3' => InputEvent::Episode(EpisodeCommand::EndFailure),
            '0' => InputEvent::Episode(EpisodeCommand::Discard),
            'n' => InputEvent::Episode(EpisodeCommand::NextTask),
            'q' => InputEvent::Episode(EpisodeCommand::Quit),
            _ => return None,
        },
        KeyCode::Up => nudge([1.0, 0.0, 0.0], [0.0; 3]),
        KeyCode::Down => nudge([-1.0, 0.0, 0.0], [0.0; 3]),
        KeyCode::Left => nudge([0.0, 1.0, 0.0], [0.0; 3]),
        KeyCode::Right => nudge([0.0, -1.0, 0.0], [0.0; 3]),
        KeyCode::PageUp => nudge([0.0, 0.0, 1.0], [0.0; 3]),
        KeyCode::PageDown => nudge([0.0, 0.0, -1.0], [0.0; 3]),
        KeyCode::Enter => InputEvent::Episode(EpisodeCommand::Start),
        KeyCode::Esc => InputEvent::Stop,
        _ => return None,
    };
    Some(event)
}

/// The terminal in raw mode; restored when dropped.
#[derive(Debug)]
pub struct Keyboard {
    _raw: RawMode,
}

#[derive(Debug)]
struct RawMode;

impl Drop for RawMode {
    fn drop(&mut self) {
        let _ = crossterm::terminal::disable_raw_mode();
    }
}

impl Keyboard {
    /// Puts the terminal in raw mode (stdin must be a terminal).
    pub fn open() -> Result<Self, DeviceError> {
        use std::io::IsTerminal as _;
        if !std::io::stdin().is_terminal() {
            return Err(DeviceError::NotFound {
                device: "keyboard".into(),
                hint: "stdin is not a terminal (run in a terminal, over ssh -t, or in tmux)".into(),
            });
        }
        crossterm::terminal::enable_raw_mode().map_err(|e| DeviceError::Failed {
            device: "keyboard".into(),
            reason: format!("raw mode: {e}"),
        })?;
        Ok(Self { _raw: RawMode })
    }
}

impl InputDevice for Keyboard {
    fn name(&self) -> String {
        "keyboard".into()
    }

    fn has_deadman(&self) -> bool {
        false
    }

    fn poll(&mut self) -> Result<Vec<InputEvent>, DeviceError> {
        let failed = |e: std::io::Error| DeviceError::Failed {
            device: "keyboard".into(),
            reason: e.to_string(),
        };
        let mut events = Vec::new();
        while crossterm::event::poll(Duration::ZERO).map_err(failed)? {
            if let Event::Key(key) = crossterm::event::read().map_err(failed)?
                && let Some(event) = map_key(&key)
            {
                events.push(event);
            }
        }
        Ok(events)
    }

    fn help(&self) -> &'static str {
        KEYBOARD_HELP
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(c: KeyCode) -> KeyEvent {
        KeyEvent::new(c, KeyModifiers::NONE)
    }

    #[test]
    fn keys_map_to_steps_gripper_speed_and_episode_controls() {
        let Some(InputEvent::Nudge { linear, angular }) = map_key(&key(KeyCode::Char('w'))) else {
            panic!("w is a step")
        };
        assert_eq!((linear, angular), (Vector3::x(), Vector3::zeros()));
        let Some(InputEvent::Nudge { linear, .. }) = map_key(&key(KeyCode::Char('F'))) else {
            panic!("shifted keys too")
        };
        assert_eq!(linear, -Vector3::z());
        let Some(InputEvent::Nudge { angular, .. }) = map_key(&key(KeyCode::Char('j'))) else {
            panic!("j is a yaw step")
        };
        assert_eq!(angular, Vector3::z());
        assert_eq!(
            map_key(&key(KeyCode::Char(' '))),
            Some(InputEvent::Gripper(GripperCommand::Toggle))
        );
        assert_eq!(
            map_key(&key(KeyCode::Char('+'))),
            Some(InputEvent::Speed(1))
        );
        assert_eq!(map_key(&key(KeyCode::Esc)), Some(InputEvent::Stop));
        for (c, command) in [
            ('1', EpisodeCommand::Start),
            ('2', EpisodeCommand::EndSuccess),
            ('3', EpisodeCommand::EndFailure),
            ('0', EpisodeCommand::Discard),
            ('n', EpisodeCommand::NextTask),
            ('q', EpisodeCommand::Quit),
        ] {
            assert_eq!(
                map_key(&key(KeyCode::Char(c))),
                Some(InputEvent::Episode(command))
            );
        }
        let ctrl_c = KeyEvent::new(KeyCode::Char('c'), KeyModifiers::CONTROL);
        assert_eq!(
            map_key(&ctrl_c),
            Some(InputEvent::Episode(EpisodeCommand::Quit))
        );
        assert_eq!(map_key(&key(KeyCode::Char('z'))), None);
        let mut release = key(KeyCode::Char('w'));
        release.kind = KeyEventKind::Release;
        assert_eq!(map_key(&release), None);
    }
}
