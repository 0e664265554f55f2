//! `fiveshot topics`: what is on the bus for one robot, at what rate, and whether it decodes.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use zenoh::handlers::FifoChannel;

use crate::topics::{self, ROOT};
use crate::{Bus, BusError};

/// Traffic seen on one key expression during a survey.
#[derive(Debug, Clone, PartialEq)]
pub struct TopicStats {
    pub key: String,
    /// The ROS 2 type the key should carry, or `None` for keys outside the fiveshot table.
    pub type_name: Option<&'static str>,
    pub messages: u64,
    pub bytes: u64,
    pub rate_hz: f64,
    pub decode_errors: u64,
    /// The first decode error, for the report.
    pub first_error: Option<String>,
}

/// Listens to `fiveshot/<robot>/**` for `duration` and reports every key heard, decoding each
/// payload as the type the key table gives it.
pub async fn survey(bus: &Bus, duration: Duration) -> Result<Vec<TopicStats>, BusError> {
    let prefix = format!("{ROOT}/{}/", bus.robot());
    let wildcard = format!("{prefix}**");
    let rows = topics::table();
    let sub = bus
        .session()
        .declare_subscriber(wildcard.clone())
        .with(FifoChannel::new(8192))
        .await
        .map_err(|e| BusError::Zenoh {
            key: wildcard.clone(),
            reason: e.to_string(),
        })?;
    let start = Instant::now();
    let deadline = start + duration;
    let mut stats: BTreeMap<String, TopicStats> = BTreeMap::new();
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            break;
        }
        let sample = match tokio::time::timeout(left, sub.recv_async()).await {
            Ok(Ok(sample)) => sample,
            Ok(Err(_)) => return Err(BusError::Closed { key: wildcard }),
            Err(_) => break,
        };
        let key = sample.key_expr().as_str().to_owned();
        let payload = sample.payload().to_bytes();
        let row = key
            .strip_prefix(&prefix)
            .and_then(|s| rows.iter().find(|r| r.suffix == s));
        let entry = stats.entry(key.clone()).or_insert_with(|| TopicStats {
            key,
            type_name: row.map(|r| r.type_name),
            messages: 0,
            bytes: 0,
            rate_hz: 0.0,
            decode_errors: 0,
            first_error: None,
        });
        entry.messages += 1;
        entry.bytes += payload.len() as u64;
        if let Some(row) = row
            && let Err(e) = (row.check)(&payload)
        {
            entry.decode_errors += 1;
            entry.first_error.get_or_insert_with(|| e.to_string());
        }
    }
    let secs = duration.as_secs_f64().max(1e-9);
    Ok(stats
        .into_values()
        .map(|mut s| {
            s.rate_hz = s.messages as f64 / secs;
            s
        })
        .collect())
}

/// The survey as an aligned text table (what `fiveshot topics` prints).
pub fn format_survey(stats: &[TopicStats]) -> String {
    if stats.is_empty() {
        return "nothing heard (is a driver running with the same --robot and endpoints?)\n".into();
    }
    let width = stats.iter().map(|s| s.key.len()).max().unwrap_or(3).max(3);
    let mut out = format!(
        "{:<width$}  {:<34} {:>9} {:>11}  status\n",
        "key", "type", "rate", "bandwidth"
    );
    for s in stats {
        let status = match (&s.type_name, s.decode_errors, &s.first_error) {
            (None, _, _) => "unknown key".to_owned(),
            (Some(_), 0, _) => "ok".to_owned(),
            (Some(_), n, e) => format!("{n} malformed: {}", e.as_deref().unwrap_or("")),
        };
        out.push_str(&format!(
            "{:<width$}  {:<34} {:>6.1} Hz {:>7.2} MB/s  {status}\n",
            s.key,
            s.type_name.unwrap_or("?"),
            s.rate_hz,
            s.bytes as f64 / 1e6 * s.rate_hz / (s.messages.max(1) as f64),
        ));
    }
    out
}
