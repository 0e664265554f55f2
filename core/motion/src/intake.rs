//! [`TargetIntake`]: which of the targets that arrived since the last cycle a driver applies.
//!
//! Targets are a latest-wins stream (teleop, the expert and policies send one every 20 ms), so
//! a backlog is worth nothing: after a network stall, executing the queued targets one by one
//! would replay the past late, and feeding the watchdog with them would keep a dead link
//! looking alive. Each cycle therefore
//!
//! - refuses every target whose header stamp is older than [`TargetIntake::max_age_s`] (or
//!   more than [`TargetIntake::max_lead_s`] ahead) of the robot's clock: a stale target never
//!   moves the arm and never feeds the watchdog;
//! - applies a STOP if the batch holds one (the newest; a STOP is always safe to apply, so it is
//!   never refused for its age), and nothing else;
//! - otherwise applies only the newest arm command, and the newest gripper-only command if it
//!   arrived after it: at most one trajectory plan per cycle, whatever the backlog.
//!
//! **The clock.** Senders stamp a target with the robot's clock as they last saw it: the
//! stamp of the latest joint state (`fiveshot teleop`, `expert`, `execute` all do). The driver
//! compares it with its own reading of the same clock, so no two machines' clocks meet:
//! simulation time in `fiveshot sim`; on the UR3 bridge, the stamp of the latest joint state
//! from the UR driver plus the time since it arrived (docs/UR3.md, "Command intake").

use fiveshot_msgs::fiveshot_msgs::{SafetyEvent, Target};
use fiveshot_msgs::std_msgs::Header;

/// Rule name of the `safety/events` report of a stale target.
pub const RULE_STALE_TARGET: &str = "stale_target";

/// Default [`TargetIntake::max_age_s`] (s): two watchdog periods. A target stamped with the
/// latest joint state is normally 10-40 ms old when it arrives (a joint-state period, the
/// sender's work, two bus hops).
pub const DEFAULT_MAX_TARGET_AGE_S: f64 = 0.2;

/// Default [`TargetIntake::max_lead_s`] (s): stamps from the future are a clock mix-up (a
/// sender still stamping with the clock of a scene that was reset), beyond jitter.
pub const DEFAULT_MAX_TARGET_LEAD_S: f64 = 0.05;

/// At most this many queued targets are taken from the bus per cycle (the driver's bounded
/// work); the latest-wins queue holds no more than this anyway.
pub const TARGETS_PER_CYCLE: usize = 16;

/// The targets of one cycle a driver applies, in order, and what it refused.
#[derive(Debug, Clone, PartialEq)]
pub struct Intake<'a> {
    /// The arm command to apply (a STOP when the batch holds one).
    pub arm: Option<&'a Target>,
    /// A gripper-only command newer than `arm`, applied after it.
    pub gripper: Option<&'a Target>,
    /// Refused for their stamp.
    pub stale: Vec<StaleTarget>,
    /// Fresh targets not applied because a newer one (or a STOP) came in the same batch.
    pub superseded: usize,
}

impl Intake<'_> {
    /// What to apply, in order.
    pub fn to_apply(&self) -> impl Iterator<Item = &Target> {
        self.arm.into_iter().chain(self.gripper)
    }
}

/// A target refused for its stamp.
#[derive(Debug, Clone, PartialEq)]
pub struct StaleTarget {
    pub source: String,
    /// Robot clock minus the target's stamp (s): positive is old, negative from the future.
    pub age_s: f64,
}

/// The intake rule (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetIntake {
    /// Oldest accepted target, by its stamp on the robot's clock (s).
    pub max_age_s: f64,
    /// Furthest a stamp may run ahead of the robot's clock (s).
    pub max_lead_s: f64,
}

impl Default for TargetIntake {
    fn default() -> Self {
        Self {
            max_age_s: DEFAULT_MAX_TARGET_AGE_S,
            max_lead_s: DEFAULT_MAX_TARGET_LEAD_S,
        }
    }
}

impl TargetIntake {
    pub fn new(max_age_s: f64) -> Self {
        Self {
            max_age_s,
            ..Self::default()
        }
    }

    /// Picks what to apply from `batch` (in arrival order) at robot time `robot_now_s`.
    pub fn select<'a>(&self, batch: &'a [Target], robot_now_s: f64) -> Intake<'a> {
        let mut stale = Vec::new();
        let mut fresh: Vec<&'a Target> = Vec::with_capacity(batch.len());
        for t in batch {
            if t.mode == Target::MODE_STOP {
                fresh.push(t);
                continue;
            }
            let age_s = robot_now_s - t.header.stamp.to_secs_f64();
            if age_s > self.max_age_s || age_s < -self.max_lead_s {
                stale.push(StaleTarget {
                    source: t.source.clone(),
                    age_s,
                });
            } else {
                fresh.push(t);
            }
        }
        let (arm, gripper) = match fresh.iter().rposition(|t| t.mode == Target::MODE_STOP) {
            Some(i) => (Some(fresh[i]), None),
            None => {
                let arm_at = fresh
                    .iter()
                    .rposition(|t| t.mode != Target::MODE_GRIPPER_ONLY);
                let gripper_at = fresh
                    .iter()
                    .rposition(|t| t.mode == Target::MODE_GRIPPER_ONLY)
                    .filter(|&g| arm_at.is_none_or(|a| g > a));
                (arm_at.map(|i| fresh[i]), gripper_at.map(|i| fresh[i]))
            }
        };
        let applied = usize::from(arm.is_some()) + usize::from(gripper.is_some());
        Intake {
            arm,
            gripper,
            superseded: fresh.len() - applied,
            stale,
        }
    }
}

impl TargetIntake {
    /// The `safety/events` report of one cycle's refused `stale` targets (not empty), at robot
    /// time `robot_now_s`, stamped `stamp_s` on the driver's event clock; `earlier_cycles`
    /// counts the cycles with stale targets since the last report ([`RateLimited`]).
    pub fn stale_event(
        &self,
        stamp_s: f64,
        robot_now_s: f64,
        stale: &[StaleTarget],
        earlier_cycles: u64,
    ) -> SafetyEvent {
        let (source, worst) = stale
            .iter()
            .max_by(|a, b| a.age_s.abs().total_cmp(&b.age_s.abs()))
            .map_or(("", 0.0), |s| (s.source.as_str(), s.age_s));
        SafetyEvent {
            header: Header::at_secs(stamp_s, "base_link"),
            rule: RULE_STALE_TARGET.into(),
            message: format!(
                "{} target(s) from {source:?} refused: stamped {:.3} s {} the robot clock \
                 {robot_now_s:.3} s (accepted: at most {:.3} s old); {earlier_cycles} earlier \
                 cycle(s) with stale targets not reported",
                stale.len(),
                worst.abs(),
                if worst >= 0.0 { "before" } else { "after" },
                self.max_age_s,
            ),
            action: SafetyEvent::REJECTED,
            value: worst,
            limit: self.max_age_s,
            ..SafetyEvent::default()
        }
    }
}

/// Says "go" at most once per period, counting the calls it swallowed in between: how the
/// drivers rate-limit repeated safety events and logs.
#[derive(Debug)]
pub struct RateLimited {
    period_s: f64,
    last_s: f64,
    skipped: u64,
}

impl RateLimited {
    pub fn new(period_s: f64) -> Self {
        Self {
            period_s,
            last_s: f64::NEG_INFINITY,
            skipped: 0,
        }
    }

    /// `Some(skipped since the last go)` when a period has passed since then.
    pub fn ready(&mut self, now_s: f64) -> Option<u64> {
        // Simulated time restarts at 0 on a reset: a clock that went back is a new period.
        if now_s - self.last_s >= self.period_s || now_s < self.last_s {
            self.last_s = now_s;
            Some(std::mem::take(&mut self.skipped))
        } else {
            self.skipped += 1;
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use fiveshot_msgs::std_msgs::Header;

    use super::*;

    fn target(mode: u8, stamp_s: f64, source: &str) -> Target {
        Target {
            header: Header::at_secs(stamp_s, "base_link"),
            mode,
            source: source.into(),
            ..Target::default()
        }
    }

    #[test]
    fn the_newest_fresh_target_wins() {
        let batch: Vec<Target> = (0..5)
            .map(|i| {
                target(
                    Target::MODE_JOINTS,
                    9.9 + 0.01 * f64::from(i),
                    &format!("t{i}"),
                )
            })
            .collect();
        let intake = TargetIntake::default().select(&batch, 10.0);
        assert_eq!(intake.arm.map(|t| t.source.as_str()), Some("t4"));
        assert_eq!((intake.superseded, intake.stale.len()), (4, 0));
    }

    #[test]
    fn stale_and_future_targets_are_refused_with_their_age() {
        let batch = [
            target(Target::MODE_JOINTS, 9.0, "old"),
            target(Target::MODE_TCP_POSE, 10.5, "future"),
            target(Target::MODE_JOINTS, 9.85, "ok"),
        ];
        let intake = TargetIntake::default().select(&batch, 10.0);
        assert_eq!(intake.arm.map(|t| t.source.as_str()), Some("ok"));
        let ages: Vec<(String, f64)> = intake
            .stale
            .iter()
            .map(|s| (s.source.clone(), (s.age_s * 100.0).round() / 100.0))
            .collect();
        assert_eq!(ages, [("old".into(), 1.0), ("future".into(), -0.5)]);
        // A burst of stale targets applies nothing.
        let burst: Vec<Target> = (0..1000)
            .map(|_| target(Target::MODE_JOINTS, 5.0, "backlog"))
            .collect();
        let intake = TargetIntake::default().select(&burst, 10.0);
        assert_eq!(intake.to_apply().count(), 0);
        assert_eq!(intake.stale.len(), 1000);
    }

    #[test]
    fn a_stop_anywhere_wins_whatever_its_stamp() {
        let batch = [
            target(Target::MODE_JOINTS, 9.95, "a"),
            target(Target::MODE_STOP, 0.0, "stop"),
            target(Target::MODE_JOINTS, 9.99, "b"),
            target(Target::MODE_GRIPPER_ONLY, 9.99, "g"),
        ];
        let intake = TargetIntake::default().select(&batch, 10.0);
        assert_eq!(intake.arm.map(|t| t.source.as_str()), Some("stop"));
        assert_eq!(intake.gripper, None);
        assert_eq!(intake.superseded, 3);
    }

    #[test]
    fn a_gripper_command_after_the_arm_command_rides_along() {
        let batch = [
            target(Target::MODE_GRIPPER_ONLY, 9.95, "g0"),
            target(Target::MODE_TCP_POSE, 9.96, "arm"),
            target(Target::MODE_GRIPPER_ONLY, 9.97, "g1"),
        ];
        let intake = TargetIntake::default().select(&batch, 10.0);
        let applied: Vec<&str> = intake.to_apply().map(|t| t.source.as_str()).collect();
        assert_eq!(applied, ["arm", "g1"]);
        // One that came before the arm command is superseded by it.
        let intake = TargetIntake::default().select(&batch[..2], 10.0);
        let applied: Vec<&str> = intake.to_apply().map(|t| t.source.as_str()).collect();
        assert_eq!(applied, ["arm"]);
    }
}
