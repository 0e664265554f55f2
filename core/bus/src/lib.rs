//! The fiveshot bus: every process (driver, teleop, recorder, policy, viewer) opens its zenoh
//! session through [`BusArgs`] and talks through typed, robot-namespaced [`Topic`]s.
//!
//! - [`BusArgs`] is the one set of command-line flags every app flattens in: robot name, zenoh
//!   mode, `--connect` / `--listen` endpoints, a zenoh config file, and opt-in scouting.
//!   [`BusArgs::open`] gives a [`Bus`].
//! - Defaults keep traffic on loopback: multicast scouting is off, and with no endpoints given
//!   the first process listens on `tcp/127.0.0.1:7447` and later ones connect to it (see
//!   [`DEFAULT_HUB`]). Across machines, run a `zenohd` router and pass `--connect`.
//! - [`topics`] lists every key expression and the ROS 2 type it carries; keys are
//!   `fiveshot/<robot>/<suffix>` (docs/BUS.md has the table).
//! - [`Publisher`] / [`Subscriber`] encode and decode with [`fiveshot_msgs::encode`] /
//!   [`fiveshot_msgs::decode`]. A malformed payload is reported with its key expression and type
//!   and skipped; it never ends the subscription.

mod args;
pub mod control;
mod pubsub;
mod shutdown;
mod survey;
pub mod topics;

pub use args::{BusArgs, DEFAULT_HUB, ZenohMode};
pub use pubsub::{Publisher, Received, Subscriber, wire_encoding};
pub use shutdown::stop_on_signals;
pub use survey::{TopicStats, format_survey, survey};
pub use topics::{Camera, Topic};

use std::path::PathBuf;

/// Errors of the bus layer; every variant names what it concerns.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("invalid robot name {0:?}: use letters, digits, '_' or '-' (it becomes a key chunk)")]
    InvalidRobotName(String),
    #[error("zenoh config{}: {reason}", path.as_ref().map(|p| format!(" {}", p.display())).unwrap_or_default())]
    Config {
        path: Option<PathBuf>,
        reason: String,
    },
    #[error("cannot open zenoh session: {0}")]
    Open(String),
    #[error("{key}: {source}")]
    Decode {
        key: String,
        #[source]
        source: fiveshot_msgs::DecodeError,
    },
    #[error("{key}: {source}")]
    Encode {
        key: String,
        #[source]
        source: fiveshot_msgs::EncodeError,
    },
    #[error("{key}: zenoh: {reason}")]
    Zenoh { key: String, reason: String },
    #[error("{key}: the subscription ended (session closed)")]
    Closed { key: String },
    #[error("{key}: refused: {message}")]
    Refused { key: String, message: String },
    #[error("{key}: no reply within {timeout_s} s (is the server running with the same --robot?)")]
    NoReply { key: String, timeout_s: f64 },
}

/// An open zenoh session bound to one robot's namespace.
#[derive(Debug, Clone)]
pub struct Bus {
    session: zenoh::Session,
    robot: String,
}

impl Bus {
    /// Wraps an already-open session (tests, embedding).
    pub fn from_session(session: zenoh::Session, robot: &str) -> Result<Self, BusError> {
        validate_robot_name(robot)?;
        Ok(Self {
            session,
            robot: robot.to_owned(),
        })
    }

    /// The robot this bus is namespaced to.
    pub fn robot(&self) -> &str {
        &self.robot
    }

    /// The underlying zenoh session, for queryables and other zenoh features.
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    /// The full key expression of `topic` for this robot.
    pub fn key<M: fiveshot_msgs::Message>(&self, topic: &Topic<M>) -> String {
        topic.key(&self.robot)
    }

    /// Declares a typed publisher with the topic's QoS.
    pub async fn publisher<M: fiveshot_msgs::Message>(
        &self,
        topic: &Topic<M>,
    ) -> Result<Publisher<M>, BusError> {
        Publisher::declare(&self.session, self.key(topic), topic).await
    }

    /// Declares a typed subscriber with a FIFO queue of the topic's depth: nothing is dropped,
    /// a slow reader back-pressures the publisher.
    pub async fn subscriber<M: fiveshot_msgs::Message>(
        &self,
        topic: &Topic<M>,
    ) -> Result<Subscriber<M>, BusError> {
        Subscriber::declare(&self.session, self.key(topic), topic.queue_depth()).await
    }

    /// A latest-wins subscriber to `topic` (a driver's command intake): at most `capacity`
    /// samples wait, a newer one drops the oldest, and the network never waits for it.
    /// Recorders and other readers that must see every message use [`Bus::subscriber`].
    pub async fn latest_subscriber<M: fiveshot_msgs::Message>(
        &self,
        topic: &Topic<M>,
        capacity: usize,
    ) -> Result<Subscriber<M>, BusError> {
        Subscriber::declare_latest(&self.session, self.key(topic), capacity).await
    }

    /// Closes the session, flushing what is queued.
    pub async fn close(self) -> Result<(), BusError> {
        self.session.close().await.map_err(|e| BusError::Zenoh {
            key: format!("fiveshot/{}", self.robot),
            reason: e.to_string(),
        })
    }
}

/// A robot name becomes one key-expression chunk, so it may not contain `/`, `*`, `$`, `?`, `#`.
pub fn validate_robot_name(robot: &str) -> Result<(), BusError> {
    let ok = !robot.is_empty()
        && robot
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
    if ok {
        Ok(())
    } else {
        Err(BusError::InvalidRobotName(robot.to_owned()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn robot_names_must_be_one_key_chunk() {
        for good in ["ur3", "lab-ur3e_2", "R1"] {
            validate_robot_name(good).unwrap();
        }
        for bad in ["", "ur3/arm", "ur*", "a b", "$x"] {
            assert!(validate_robot_name(bad).is_err(), "{bad:?}");
        }
    }
}
