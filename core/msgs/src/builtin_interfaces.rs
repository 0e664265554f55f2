//! `builtin_interfaces`: time stamps.

use serde::{Deserialize, Serialize};

/// `builtin_interfaces/msg/Time`: seconds and nanoseconds since an epoch (simulation time on
/// the simulated robot, wall time on the real one).
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize,
)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

crate::ros_message!(
    Time,
    TIME,
    "builtin_interfaces/msg/Time",
    [],
    "int32 sec\nuint32 nanosec\n"
);

impl Time {
    /// From nanoseconds since the epoch (negative stamps round towards minus infinity).
    pub fn from_nanos(stamp_ns: i64) -> Self {
        let sec = stamp_ns.div_euclid(1_000_000_000);
        let nanosec = stamp_ns.rem_euclid(1_000_000_000);
        Self {
            sec: i32::try_from(sec).unwrap_or(if sec < 0 { i32::MIN } else { i32::MAX }),
            nanosec: nanosec as u32,
        }
    }

    /// From seconds since the epoch.
    pub fn from_secs_f64(stamp_s: f64) -> Self {
        Self::from_nanos((stamp_s * 1e9).round() as i64)
    }

    /// Nanoseconds since the epoch.
    pub fn to_nanos(self) -> i64 {
        i64::from(self.sec) * 1_000_000_000 + i64::from(self.nanosec)
    }

    /// Seconds since the epoch.
    pub fn to_secs_f64(self) -> f64 {
        f64::from(self.sec) + f64::from(self.nanosec) * 1e-9
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nanos_round_trip_including_negative() {
        for ns in [
            0,
            1,
            999_999_999,
            1_000_000_000,
            1_765_000_000_123_456_789,
            -1,
            -1_500_000_000,
        ] {
            assert_eq!(Time::from_nanos(ns).to_nanos(), ns);
        }
        assert_eq!(
            Time::from_nanos(-1),
            Time {
                sec: -1,
                nanosec: 999_999_999
            }
        );
        assert_eq!(
            Time::from_secs_f64(1.25),
            Time {
                sec: 1,
                nanosec: 250_000_000
            }
        );
    }
}
