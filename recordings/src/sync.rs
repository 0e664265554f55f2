//! The per-episode sync report: per-topic rate and gaps, camera / joint-state skew, and warnings
//! about stalled or repeating cameras.
//!
//! Rates, gaps and skews use the capture stamps (message headers, the driver's clock); whether a
//! camera stopped before the end uses receive times, since "the end" is a wall-clock moment.

use std::collections::BTreeMap;
use std::fmt;

use serde::{Deserialize, Serialize};

/// Thresholds of the report.
#[derive(Clone, Debug)]
pub struct SyncConfig {
    /// A camera with no new frame for this long is reported as stalled.
    pub camera_stall_ms: f64,
    /// Joint states missing for this long are reported.
    pub state_stall_ms: f64,
    /// An interval longer than this many median intervals counts as a gap (dropped messages).
    pub gap_factor: f64,
    /// Camera-to-camera or camera-to-joint-state skew above this is reported.
    pub max_skew_ms: f64,
}

impl Default for SyncConfig {
    fn default() -> Self {
        Self {
            camera_stall_ms: 500.0,
            state_stall_ms: 100.0,
            gap_factor: 2.5,
            max_skew_ms: 50.0,
        }
    }
}

/// Collects stamps while an episode is written.
#[derive(Debug, Default, Clone)]
pub struct SyncTracker {
    topics: BTreeMap<String, Track>,
    first_log_ns: Option<i64>,
    left_out: BTreeMap<String, LeftOut>,
}

#[derive(Debug, Default, Clone)]
struct Track {
    log_ns: Vec<i64>,
    stamp_ns: Vec<i64>,
}

/// One topic's line of the report.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TopicSync {
    pub topic: String,
    pub count: u64,
    /// Messages per second of capture time (receive time for messages without a header).
    pub rate_hz: f64,
    pub median_period_ms: f64,
    pub max_gap_ms: f64,
    /// Intervals longer than `gap_factor` median intervals.
    pub gaps: u64,
    /// Messages whose capture stamp equals the previous one (a camera re-sending a stale frame).
    pub repeated_stamps: u64,
}

/// Largest capture-stamp distance from each message of `a` to the nearest message of `b`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Skew {
    pub a: String,
    pub b: String,
    pub max_ms: f64,
    pub mean_ms: f64,
}

/// Messages of one topic that reached the recorder but lie outside the episode, so were not
/// written: stamped before its START or after its END (a backlog, the next scene after a
/// `sim/reset`), or stamped earlier than the topic's previous message (a clock that restarted).
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct LeftOut {
    pub topic: String,
    pub before_start: u64,
    pub after_end: u64,
    pub backwards: u64,
}

impl LeftOut {
    pub fn total(&self) -> u64 {
        self.before_start + self.after_end + self.backwards
    }
}

/// Why a message was left out of an episode ([`LeftOut`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LeftOutReason {
    BeforeStart,
    AfterEnd,
    Backwards,
}

/// The sync report of one episode.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SyncReport {
    pub duration_s: f64,
    pub topics: Vec<TopicSync>,
    pub skews: Vec<Skew>,
    pub warnings: Vec<String>,
    /// Messages received but left out (outside the episode's span); absent in files recorded
    /// before 2026-12-25.
    #[serde(default)]
    pub left_out: Vec<LeftOut>,
}

/// Whether an MCAP topic is a camera's image stream, and which camera.
pub fn camera_of_topic(topic: &str) -> Option<&str> {
    let rest = topic.strip_prefix("/camera/")?;
    let (camera, kind) = rest.split_once('/')?;
    (kind == "image" || kind == "image/compressed").then_some(camera)
}

/// The joint state topic.
pub const JOINT_STATES_TOPIC: &str = "/joint_states";

impl SyncTracker {
    /// Notes one message: receive time, and capture stamp if it has a header.
    pub fn note(&mut self, topic: &str, log_ns: i64, stamp_ns: Option<i64>) {
        self.first_log_ns.get_or_insert(log_ns);
        let track = match self.topics.get_mut(topic) {
            Some(t) => t,
            None => self.topics.entry(topic.to_owned()).or_default(),
        };
        track.log_ns.push(log_ns);
        if let Some(s) = stamp_ns {
            track.stamp_ns.push(s);
        }
    }

    /// Counts one message of `topic` that was not written, and why.
    pub fn note_left_out(&mut self, topic: &str, reason: LeftOutReason) {
        let entry = self
            .left_out
            .entry(topic.to_owned())
            .or_insert_with(|| LeftOut {
                topic: topic.to_owned(),
                ..LeftOut::default()
            });
        match reason {
            LeftOutReason::BeforeStart => entry.before_start += 1,
            LeftOutReason::AfterEnd => entry.after_end += 1,
            LeftOutReason::Backwards => entry.backwards += 1,
        }
    }

    /// Declares a topic the report must mention even if nothing arrives (the cameras).
    pub fn expect(&mut self, topic: &str) {
        self.topics.entry(topic.to_owned()).or_default();
    }

    /// The report for an episode that ended at receive time `end_log_ns`.
    pub fn report(&self, end_log_ns: i64, cfg: &SyncConfig) -> SyncReport {
        let start = self.first_log_ns.unwrap_or(end_log_ns);
        let mut report = SyncReport {
            duration_s: (end_log_ns - start).max(0) as f64 * 1e-9,
            left_out: self.left_out.values().cloned().collect(),
            ..SyncReport::default()
        };
        let mut camera_stamps: Vec<(&str, &[i64])> = Vec::new();
        for (topic, track) in &self.topics {
            // Capture stamps when every message had one; receive times otherwise.
            let times = if !track.stamp_ns.is_empty() && track.stamp_ns.len() == track.log_ns.len()
            {
                &track.stamp_ns
            } else {
                &track.log_ns
            };
            let line = topic_line(topic, times, cfg);
            let camera = camera_of_topic(topic);
            if let Some(camera) = camera {
                if track.log_ns.is_empty() {
                    report
                        .warnings
                        .push(format!("camera {camera}: no frames recorded ({topic})"));
                } else {
                    if line.max_gap_ms >= cfg.camera_stall_ms {
                        report.warnings.push(format!(
                            "camera {camera}: stalled, no new frame for {:.0} ms",
                            line.max_gap_ms
                        ));
                    }
                    let last = track.log_ns.last().copied().unwrap_or(end_log_ns);
                    let silent_ms = (end_log_ns - last) as f64 * 1e-6;
                    if silent_ms >= cfg.camera_stall_ms {
                        report.warnings.push(format!(
                            "camera {camera}: stalled, no frame in the last {silent_ms:.0} ms of the episode"
                        ));
                    }
                    if line.repeated_stamps > 0 {
                        report.warnings.push(format!(
                            "camera {camera}: {} stale frames (capture stamp repeated)",
                            line.repeated_stamps
                        ));
                    }
                    if line.gaps > 0 && line.max_gap_ms < cfg.camera_stall_ms {
                        report.warnings.push(format!(
                            "camera {camera}: {} gaps (dropped frames?), longest {:.0} ms",
                            line.gaps, line.max_gap_ms
                        ));
                    }
                }
                camera_stamps.push((camera, &track.stamp_ns));
            } else if topic == JOINT_STATES_TOPIC && line.max_gap_ms >= cfg.state_stall_ms {
                report.warnings.push(format!(
                    "joint states: no message for {:.0} ms",
                    line.max_gap_ms
                ));
            }
            report.topics.push(line);
        }
        let joints = self
            .topics
            .get(JOINT_STATES_TOPIC)
            .map(|t| t.stamp_ns.as_slice());
        if joints.is_none_or(<[i64]>::is_empty) {
            report
                .warnings
                .push("joint states: none recorded".to_owned());
        }
        // Two topics per camera are possible (raw and compressed); pair distinct cameras.
        let mut pairs: Vec<SkewPair<'_>> = Vec::new();
        for (i, (ca, sa)) in camera_stamps.iter().enumerate() {
            for (cb, sb) in &camera_stamps[i + 1..] {
                if ca != cb {
                    pairs.push(SkewPair {
                        a: ca.to_string(),
                        b: cb.to_string(),
                        sa,
                        sb,
                        silence_ms: cfg.camera_stall_ms,
                    });
                }
            }
            if let Some(j) = joints {
                pairs.push(SkewPair {
                    a: ca.to_string(),
                    b: "joint_states".into(),
                    sa,
                    sb: j,
                    silence_ms: cfg.state_stall_ms,
                });
            }
        }
        for SkewPair {
            a,
            b,
            sa,
            sb,
            silence_ms,
        } in pairs
        {
            if let Some((max_ms, mean_ms)) = skew_ms(sa, sb, (silence_ms * 1e6) as i64) {
                if max_ms > cfg.max_skew_ms {
                    report.warnings.push(format!(
                        "{a} vs {b}: capture stamps up to {max_ms:.1} ms apart"
                    ));
                }
                report.skews.push(Skew {
                    a,
                    b,
                    max_ms,
                    mean_ms,
                });
            }
        }
        report
    }
}

fn topic_line(topic: &str, times: &[i64], cfg: &SyncConfig) -> TopicSync {
    let mut intervals: Vec<i64> = times.windows(2).map(|w| w[1] - w[0]).collect();
    let repeated_stamps = intervals.iter().filter(|&&d| d == 0).count() as u64;
    let span_ns = match (times.iter().min(), times.iter().max()) {
        (Some(a), Some(b)) => b - a,
        _ => 0,
    };
    let rate_hz = if span_ns > 0 {
        (times.len() - 1) as f64 / (span_ns as f64 * 1e-9)
    } else {
        0.0
    };
    let max_gap_ms = intervals.iter().copied().max().unwrap_or(0).max(0) as f64 * 1e-6;
    intervals.sort_unstable();
    let median = intervals.get(intervals.len() / 2).copied().unwrap_or(0);
    let gaps = if median > 0 {
        intervals
            .iter()
            .filter(|&&d| d as f64 > cfg.gap_factor * median as f64)
            .count() as u64
    } else {
        0
    };
    TopicSync {
        topic: topic.to_owned(),
        count: times.len() as u64,
        rate_hz,
        median_period_ms: median as f64 * 1e-6,
        max_gap_ms,
        gaps,
        repeated_stamps,
    }
}

/// Two streams whose skew is measured.
struct SkewPair<'a> {
    a: String,
    b: String,
    sa: &'a [i64],
    sb: &'a [i64],
    /// A silence of `b` this long already has its own warning.
    silence_ms: f64,
}

/// Max and mean distance from each stamp of `a` to the nearest stamp of `b`, over the span
/// both streams cover. Frames of one camera before the other's first or after its last (one
/// stream starting or ending a few frames apart at the episode's edges, as when a loaded
/// machine delivers one camera late) are not skew; a camera that stops early is the stall
/// check's business. Likewise a stamp of `a` inside a silence of `b` of `silence_ns` or more
/// (a stall of the whole machine, say, which the stall and missing-state warnings already
/// report) is not compared: the two streams' stalls start and end a frame apart. Streams that
/// do not overlap at all are compared whole.
fn skew_ms(a: &[i64], b: &[i64], silence_ns: i64) -> Option<(f64, f64)> {
    if a.is_empty() || b.is_empty() {
        return None;
    }
    let mut sorted_b = b.to_vec();
    sorted_b.sort_unstable();
    let (lo, hi) = (sorted_b[0], sorted_b[sorted_b.len() - 1]);
    let (a_lo, a_hi) = a
        .iter()
        .fold((i64::MAX, i64::MIN), |(l, h), &t| (l.min(t), h.max(t)));
    let (from, to) = (lo.max(a_lo), hi.min(a_hi));
    let inside: Vec<i64> = a
        .iter()
        .copied()
        .filter(|t| from > to || (from..=to).contains(t))
        .collect();
    let mut max = 0i64;
    let mut sum = 0f64;
    let mut n = 0usize;
    for &t in &inside {
        let i = sorted_b.partition_point(|&s| s < t);
        if let (Some(&next), Some(j)) = (sorted_b.get(i), i.checked_sub(1))
            && next - sorted_b[j] >= silence_ns
        {
            continue;
        }
        let after = sorted_b.get(i).map(|s| s - t);
        let before = i.checked_sub(1).map(|j| t - sorted_b[j]);
        let d = after.into_iter().chain(before).min().unwrap_or(0);
        max = max.max(d);
        sum += d as f64;
        n += 1;
    }
    Some((max as f64 * 1e-6, sum / n.max(1) as f64 * 1e-6))
}

impl SyncReport {
    /// The `fiveshot.sync` metadata record: flat keys to read in Foxglove, plus `json`.
    pub fn to_map(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        for t in &self.topics {
            m.insert(format!("{}.count", t.topic), t.count.to_string());
            m.insert(format!("{}.rate_hz", t.topic), format!("{:.2}", t.rate_hz));
            m.insert(
                format!("{}.max_gap_ms", t.topic),
                format!("{:.1}", t.max_gap_ms),
            );
            m.insert(format!("{}.gaps", t.topic), t.gaps.to_string());
        }
        for s in &self.skews {
            m.insert(
                format!("skew_max_ms.{}-{}", s.a, s.b),
                format!("{:.2}", s.max_ms),
            );
        }
        for l in &self.left_out {
            m.insert(format!("{}.left_out", l.topic), l.total().to_string());
        }
        m.insert("warnings".into(), self.warnings.join("; "));
        m.insert(
            "json".into(),
            serde_json::to_string(self).unwrap_or_default(),
        );
        m
    }

    /// Reads the report back from its metadata record.
    pub fn from_map(m: &BTreeMap<String, String>) -> Result<Self, String> {
        let json = m.get("json").ok_or("missing key \"json\"")?;
        serde_json::from_str(json).map_err(|e| format!("key \"json\": {e}"))
    }

    /// The line of `topic`, if it was recorded.
    pub fn topic(&self, topic: &str) -> Option<&TopicSync> {
        self.topics.iter().find(|t| t.topic == topic)
    }
}

impl fmt::Display for SyncReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "sync report ({:.2} s):", self.duration_s)?;
        writeln!(
            f,
            "  {:<34} {:>7} {:>9} {:>11} {:>5}",
            "topic", "count", "rate Hz", "max gap ms", "gaps"
        )?;
        for t in &self.topics {
            writeln!(
                f,
                "  {:<34} {:>7} {:>9.2} {:>11.1} {:>5}",
                t.topic, t.count, t.rate_hz, t.max_gap_ms, t.gaps
            )?;
        }
        for s in &self.skews {
            writeln!(
                f,
                "  skew {} vs {}: max {:.2} ms, mean {:.2} ms",
                s.a, s.b, s.max_ms, s.mean_ms
            )?;
        }
        for l in &self.left_out {
            writeln!(
                f,
                "  left out (outside the episode) {}: {} before START, {} after END, {} stamped backwards",
                l.topic, l.before_start, l.after_end, l.backwards
            )?;
        }
        if self.warnings.is_empty() {
            writeln!(f, "  no warnings")?;
        }
        for w in &self.warnings {
            writeln!(f, "  WARNING: {w}")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: i64 = 1_000_000;

    fn tracker(stall_front_at: Option<i64>) -> SyncTracker {
        let mut t = SyncTracker::default();
        for i in 0..1000 {
            let ns = i * 2 * MS;
            t.note(JOINT_STATES_TOPIC, ns, Some(ns));
        }
        for i in 0..60 {
            let ns = i * 33 * MS;
            if stall_front_at.is_none_or(|s| ns < s || ns > s + 700 * MS) {
                t.note("/camera/front/image", ns + MS, Some(ns));
            }
            t.note("/camera/wrist/image/compressed", ns + MS, Some(ns + 4 * MS));
        }
        t
    }

    fn skew<'r>(r: &'r SyncReport, a: &str, b: &str) -> &'r Skew {
        r.skews.iter().find(|s| s.a == a && s.b == b).unwrap()
    }

    #[test]
    fn steady_streams_give_rates_skews_and_no_warnings() {
        let r = tracker(None).report(2000 * MS, &SyncConfig::default());
        assert!(r.warnings.is_empty(), "{:?}", r.warnings);
        let js = r.topic(JOINT_STATES_TOPIC).unwrap();
        assert!((js.rate_hz - 500.0).abs() < 0.1, "{}", js.rate_hz);
        let front = r.topic("/camera/front/image").unwrap();
        assert!((front.rate_hz - 30.3).abs() < 0.1);
        let fw = skew(&r, "front", "wrist");
        assert!((fw.max_ms - 4.0).abs() < 1e-9, "{fw:?}");
        let fj = skew(&r, "front", "joint_states");
        assert!(fj.max_ms <= 1.0, "{fj:?}");
        assert_eq!(SyncReport::from_map(&r.to_map()).unwrap(), r);
    }

    #[test]
    fn frames_inside_a_stall_of_the_other_stream_are_not_skew() {
        // Seen on CI: the real-time simulator stalled ~1.4 s; the joint states' silence began
        // 56 ms before the wrist camera's. The stall is reported; the edge is not skew.
        let mut t = SyncTracker::default();
        for i in 0..2000 {
            let ns = i * 2 * MS;
            if !(1000 * MS..2400 * MS).contains(&ns) {
                t.note(JOINT_STATES_TOPIC, ns, Some(ns));
            }
        }
        for i in 0..121 {
            let ns = i * 33 * MS;
            if !(1056 * MS..2400 * MS).contains(&ns) {
                t.note("/camera/wrist/image/compressed", ns + MS, Some(ns));
            }
        }
        let r = t.report(4000 * MS, &SyncConfig::default());
        let wj = skew(&r, "wrist", "joint_states");
        assert!(wj.max_ms <= 1.0, "{wj:?}");
        assert!(
            r.warnings
                .iter()
                .any(|w| w.contains("joint states: no message for")),
            "{:?}",
            r.warnings
        );
        assert!(
            !r.warnings.iter().any(|w| w.contains("apart")),
            "{:?}",
            r.warnings
        );
    }

    #[test]
    fn a_camera_ending_a_few_frames_early_is_not_skew() {
        // The wrist's last 3 frames never arrive (100 ms, under the 500 ms stall limit), and
        // its first frame comes one period late: the overlap still pairs frames 4 ms apart.
        let mut t = SyncTracker::default();
        for i in 0..1000 {
            t.note(JOINT_STATES_TOPIC, i * 2 * MS, Some(i * 2 * MS));
        }
        for i in 0..60 {
            let ns = i * 33 * MS;
            t.note("/camera/front/image", ns + MS, Some(ns));
            if (1..57).contains(&i) {
                t.note("/camera/wrist/image/compressed", ns + MS, Some(ns + 4 * MS));
            }
        }
        let r = t.report(2000 * MS, &SyncConfig::default());
        assert!(r.warnings.is_empty(), "{:?}", r.warnings);
        let fw = skew(&r, "front", "wrist");
        assert!((fw.max_ms - 4.0).abs() < 1e-9, "{fw:?}");
        // Inside the overlap a real offset is still caught.
        let mut t = SyncTracker::default();
        for i in 0..60 {
            let ns = i * 33 * MS;
            t.note("/camera/front/image", ns + MS, Some(ns));
            let late = if i == 30 { 60 * MS } else { 4 * MS };
            if i != 31 {
                t.note("/camera/wrist/image/compressed", ns + MS, Some(ns + late));
            }
        }
        let r = t.report(2000 * MS, &SyncConfig::default());
        let fw = skew(&r, "front", "wrist");
        assert!(fw.max_ms > 25.0, "{fw:?}");
    }

    #[test]
    fn a_stalled_camera_and_stale_frames_are_warned_about() {
        let mut t = tracker(Some(500 * MS));
        t.note(
            "/camera/wrist/image/compressed",
            1990 * MS,
            Some(59 * 33 * MS + 4 * MS),
        );
        let r = t.report(2000 * MS, &SyncConfig::default());
        let all = r.warnings.join("\n");
        assert!(all.contains("camera front: stalled"), "{all}");
        assert!(all.contains("camera wrist: 1 stale frames"), "{all}");
        let front = r.topic("/camera/front/image").unwrap();
        assert!(front.max_gap_ms > 700.0);
    }

    #[test]
    fn missing_camera_and_joint_states_are_warned_about() {
        let mut t = SyncTracker::default();
        t.expect("/camera/front/image");
        t.note("/tcp_pose", 0, Some(0));
        let r = t.report(1000 * MS, &SyncConfig::default());
        let all = r.warnings.join("\n");
        assert!(all.contains("camera front: no frames"), "{all}");
        assert!(all.contains("joint states: none"), "{all}");
    }
}
