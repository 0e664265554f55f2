//! 3Dconnexion SpaceMouse over Linux hidraw (no driver, no spacenavd needed).
//!
//! HID reports: id 1 carries translation (x, y, z as little-endian i16), id 2 rotation (older
//! devices, 7-byte reports); newer ones (SpaceMouse Compact, Wireless, Enterprise) send all six
//! axes in one 13-byte report 1. Report 3 is the button bitmask. Device axes: x right, y towards
//! the user, z down (pushing the cap in); full deflection reads about +-350.
//!
//! Mapping to base_link for an operator who faces the robot from the front camera's side (looking
//! along -x): cap right -> +y, cap away from you -> -x, cap up -> +z; rotations alike. Left
//! button: gripper open/close; right button: start an episode, or end it (success) if recording.

use std::io::Read as _;
use std::path::{Path, PathBuf};

use nalgebra::Vector3;

use crate::input::{DeviceError, EpisodeCommand, GripperCommand, InputDevice, InputEvent};

/// USB vendor ids of 3Dconnexion devices (old Logitech-made ones, and 3Dconnexion's own).
pub const VENDORS: [u32; 2] = [0x046d, 0x256f];
/// Logitech-made 3Dconnexion product ids (other Logitech devices share the vendor id).
pub const LOGITECH_PRODUCTS: [u32; 8] = [
    0xc603, 0xc605, 0xc606, 0xc621, 0xc623, 0xc625, 0xc626, 0xc627,
];
/// Raw count at full deflection.
pub const FULL_SCALE: f64 = 350.0;
/// Deflections below this fraction read as zero (the cap never rests exactly at 0).
pub const DEADZONE: f64 = 0.08;

/// Key help shown on the status line.
pub const SPACEMOUSE_HELP: &str = "push/tilt the cap to move  left button grip  right button record/success | terminal keys: 2 success 3 failure 0 discard n next q quit";

/// The device state the reports accumulate into.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SpaceMouseState {
    /// Raw counts: tx, ty, tz, rx, ry, rz.
    pub axes: [i16; 6],
    pub buttons: u32,
}

/// Folds one HID report into `state`; returns the button bits that went down, or `None` for a
/// report this device does not send.
pub fn parse_report(report: &[u8], state: &mut SpaceMouseState) -> Option<u32> {
    let word = |i: usize| i16::from_le_bytes([report[i], report[i + 1]]);
    match (report.first(), report.len()) {
        (Some(1), n) if n >= 13 => {
            for i in 0..6 {
                state.axes[i] = word(1 + 2 * i);
            }
            Some(0)
        }
        (Some(1), n) if n >= 7 => {
            for i in 0..3 {
                state.axes[i] = word(1 + 2 * i);
            }
            Some(0)
        }
        (Some(2), n) if n >= 7 => {
            for i in 0..3 {
                state.axes[3 + i] = word(1 + 2 * i);
            }
            Some(0)
        }
        (Some(3), n) if n >= 2 => {
            let mut bits = 0u32;
            for (i, b) in report[1..n.min(5)].iter().enumerate() {
                bits |= u32::from(*b) << (8 * i);
            }
            let down = bits & !state.buttons;
            state.buttons = bits;
            Some(down)
        }
        _ => None,
    }
}

fn scaled(raw: i16) -> f64 {
    let v = (f64::from(raw) / FULL_SCALE).clamp(-1.0, 1.0);
    if v.abs() < DEADZONE {
        0.0
    } else {
        v.signum() * (v.abs() - DEADZONE) / (1.0 - DEADZONE)
    }
}

/// The twist the cap's deflection stands for, in base_link (see the module docs).
pub fn twist(state: &SpaceMouseState) -> InputEvent {
    let a = state.axes.map(scaled);
    InputEvent::Twist {
        linear: Vector3::new(a[1], a[0], -a[2]),
        angular: Vector3::new(a[4], a[3], -a[5]),
    }
}

/// A SpaceMouse on `/dev/hidrawN`.
#[derive(Debug)]
pub struct SpaceMouse {
    path: PathBuf,
    file: std::fs::File,
    state: SpaceMouseState,
    recording: bool,
}

/// `(vendor, product)` from a hidraw node's `uevent` (`HID_ID=0003:0000256F:0000C635`).
pub fn hid_ids(uevent: &str) -> Option<(u32, u32)> {
    let id = uevent.lines().find_map(|l| l.strip_prefix("HID_ID="))?;
    let mut parts = id.split(':').skip(1);
    let vendor = u32::from_str_radix(parts.next()?, 16).ok()?;
    let product = u32::from_str_radix(parts.next()?, 16).ok()?;
    Some((vendor, product))
}

/// Whether a vendor/product pair is a 3Dconnexion device.
pub fn is_spacemouse(vendor: u32, product: u32) -> bool {
    vendor == 0x256f || (vendor == 0x046d && LOGITECH_PRODUCTS.contains(&product))
}

/// The hidraw nodes of connected 3Dconnexion devices.
pub fn find(sys_class_hidraw: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(sys_class_hidraw) else {
        return Vec::new();
    };
    let mut found: Vec<PathBuf> = entries
        .filter_map(Result::ok)
        .filter(|e| {
            std::fs::read_to_string(e.path().join("device/uevent"))
                .ok()
                .and_then(|u| hid_ids(&u))
                .is_some_and(|(v, p)| is_spacemouse(v, p))
        })
        .map(|e| Path::new("/dev").join(e.file_name()))
        .collect();
    found.sort();
    found
}

impl SpaceMouse {
    /// Opens `path`, or the first 3Dconnexion hidraw node.
    pub fn open(path: Option<&Path>) -> Result<Self, DeviceError> {
        use std::os::unix::fs::OpenOptionsExt as _;
        let path = match path {
            Some(p) => p.to_owned(),
            None => find(Path::new("/sys/class/hidraw"))
                .into_iter()
                .next()
                .ok_or_else(|| DeviceError::NotFound {
                    device: "SpaceMouse".into(),
                    hint: "no 3Dconnexion device under /sys/class/hidraw (plugged in? a udev rule giving your user access to /dev/hidraw*?)".into(),
                })?,
        };
        // O_NONBLOCK (Linux): reads return WouldBlock when no report is waiting.
        const O_NONBLOCK: i32 = 0o4000;
        let file = std::fs::OpenOptions::new()
            .read(true)
            .custom_flags(O_NONBLOCK)
            .open(&path)
            .map_err(|e| DeviceError::Failed {
                device: format!("SpaceMouse {}", path.display()),
                reason: e.to_string(),
            })?;
        Ok(Self {
            path,
            file,
            state: SpaceMouseState::default(),
            recording: false,
        })
    }
}

impl InputDevice for SpaceMouse {
    fn name(&self) -> String {
        format!("SpaceMouse {}", self.path.display())
    }

    fn has_deadman(&self) -> bool {
        false
    }

    fn poll(&mut self) -> Result<Vec<InputEvent>, DeviceError> {
        let mut events = Vec::new();
        let mut buf = [0u8; 64];
        loop {
            match self.file.read(&mut buf) {
                Ok(0) => {
                    return Err(DeviceError::Lost {
                        device: self.name(),
                    });
                }
                Ok(n) => {
                    let Some(down) = parse_report(&buf[..n], &mut self.state) else {
                        continue;
                    };
                    if down & 1 != 0 {
                        events.push(InputEvent::Gripper(GripperCommand::Toggle));
                    }
                    if down & 2 != 0 {
                        events.push(InputEvent::Episode(if self.recording {
                            EpisodeCommand::EndSuccess
                        } else {
                            EpisodeCommand::Start
                        }));
                        self.recording = !self.recording;
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(_) => {
                    return Err(DeviceError::Lost {
                        device: self.name(),
                    });
                }
            }
        }
        events.push(twist(&self.state));
        Ok(events)
    }

    fn help(&self) -> &'static str {
        SPACEMOUSE_HELP
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(id: u8, words: &[i16]) -> Vec<u8> {
        let mut r = vec![id];
        for w in words {
            r.extend_from_slice(&w.to_le_bytes());
        }
        r
    }

    #[test]
    fn old_and_new_reports_fill_all_six_axes() {
        let mut s = SpaceMouseState::default();
        assert_eq!(parse_report(&report(1, &[350, -175, 0]), &mut s), Some(0));
        assert_eq!(parse_report(&report(2, &[0, 0, 350]), &mut s), Some(0));
        assert_eq!(s.axes, [350, -175, 0, 0, 0, 350]);
        let mut n = SpaceMouseState::default();
        parse_report(&report(1, &[1, 2, 3, 4, 5, 6]), &mut n);
        assert_eq!(n.axes, [1, 2, 3, 4, 5, 6]);
        assert_eq!(parse_report(&[9, 0, 0], &mut n), None);
        assert_eq!(parse_report(&[], &mut n), None);
        assert_eq!(parse_report(&[1, 0], &mut n), None, "truncated");
    }

    #[test]
    fn buttons_fire_on_press_only() {
        let mut s = SpaceMouseState::default();
        assert_eq!(parse_report(&[3, 0b01, 0], &mut s), Some(0b01));
        assert_eq!(parse_report(&[3, 0b11, 0], &mut s), Some(0b10));
        assert_eq!(parse_report(&[3, 0b11, 0], &mut s), Some(0));
        assert_eq!(parse_report(&[3, 0, 0], &mut s), Some(0));
    }

    #[test]
    fn cap_deflection_maps_to_base_link() {
        let s = SpaceMouseState {
            // Cap to the right, pulled towards the user, pushed in; yawed.
            axes: [350, 350, 350, 0, 0, 350],
            buttons: 0,
        };
        let InputEvent::Twist { linear, angular } = twist(&s) else {
            panic!()
        };
        assert_eq!(linear, Vector3::new(1.0, 1.0, -1.0));
        assert_eq!(angular, Vector3::new(0.0, 0.0, -1.0));
        let rest = SpaceMouseState {
            axes: [10, -12, 5, 0, 3, -20],
            buttons: 0,
        };
        let InputEvent::Twist { linear, angular } = twist(&rest) else {
            panic!()
        };
        assert_eq!((linear, angular), (Vector3::zeros(), Vector3::zeros()));
    }

    #[test]
    fn finds_3dconnexion_nodes_by_their_hid_ids() {
        assert_eq!(
            hid_ids("DRIVER=hid-generic\nHID_ID=0003:0000256F:0000C635\nHID_NAME=3Dconnexion"),
            Some((0x256f, 0xc635))
        );
        assert!(is_spacemouse(0x256f, 0xc635));
        assert!(is_spacemouse(0x046d, 0xc626));
        assert!(!is_spacemouse(0x046d, 0xc52b), "a Logitech receiver");
        let dir = tempfile::tempdir().unwrap();
        for (node, id) in [
            ("hidraw0", "0003:0000046D:0000C52B"),
            ("hidraw3", "0003:0000256F:0000C635"),
        ] {
            std::fs::create_dir_all(dir.path().join(node).join("device")).unwrap();
            std::fs::write(
                dir.path().join(node).join("device/uevent"),
                format!("HID_ID={id}\n"),
            )
            .unwrap();
        }
        assert_eq!(find(dir.path()), vec![PathBuf::from("/dev/hidraw3")]);
    }
}
