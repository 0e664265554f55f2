//! Request/reply control keys (zenoh queryables): episode control, ground-truth queries.
//!
//! Control payloads are small JSON documents (they are rare, human-debuggable, and not
//! recorded), under `fiveshot/<robot>/<suffix>`; docs/BUS.md lists them.

use std::time::Duration;

use zenoh::handlers::{FifoChannel, FifoChannelHandler};
use zenoh::query::{Query, Queryable};

use crate::{Bus, BusError};

/// `sim/reset`: lay the scene out again (JSON request, JSON reply).
pub const SIM_RESET: &str = "sim/reset";

/// `sim/objects`: ground-truth poses of the free objects (simulation only).
pub const SIM_OBJECTS: &str = "sim/objects";

/// The payload of the error reply zenoh itself gives a query that timed out.
const ZENOH_TIMEOUT_REPLY: &[u8] = b"Timeout";

/// A served control key: poll it from the owner's loop.
#[derive(Debug)]
pub struct ControlServer {
    key: String,
    inner: Queryable<FifoChannelHandler<Query>>,
}

/// One pending request.
#[derive(Debug)]
pub struct ControlRequest {
    query: Query,
}

impl ControlRequest {
    /// The request payload (empty if none).
    pub fn payload(&self) -> Vec<u8> {
        self.query
            .payload()
            .map(|p| p.to_bytes().into_owned())
            .unwrap_or_default()
    }

    /// Answers with `reply`.
    pub async fn reply(self, reply: Vec<u8>) -> Result<(), BusError> {
        let key = self.query.key_expr().clone();
        self.query
            .reply(key.clone(), reply)
            .await
            .map_err(|e| BusError::Zenoh {
                key: key.as_str().to_owned(),
                reason: e.to_string(),
            })
    }

    /// Answers with an error message (the requester gets [`BusError::Refused`]).
    pub async fn refuse(self, message: &str) -> Result<(), BusError> {
        let key = self.query.key_expr().as_str().to_owned();
        self.query
            .reply_err(message.as_bytes().to_vec())
            .await
            .map_err(|e| BusError::Zenoh {
                key,
                reason: e.to_string(),
            })
    }
}

impl ControlServer {
    /// The full key expression served.
    pub fn key(&self) -> &str {
        &self.key
    }

    /// Pending requests, without waiting.
    pub fn drain(&self) -> Result<Vec<ControlRequest>, BusError> {
        let mut out = Vec::new();
        loop {
            match self.inner.try_recv() {
                Ok(Some(query)) => out.push(ControlRequest { query }),
                Ok(None) => return Ok(out),
                Err(_) => {
                    return Err(BusError::Closed {
                        key: self.key.clone(),
                    });
                }
            }
        }
    }
}

impl Bus {
    /// `fiveshot/<robot>/<suffix>`, as topics are keyed.
    pub fn control_key(&self, suffix: &str) -> String {
        format!("{}/{}/{suffix}", crate::topics::ROOT, self.robot())
    }

    /// Serves the control key `suffix` for this robot.
    pub async fn serve_control(&self, suffix: &str) -> Result<ControlServer, BusError> {
        let key = self.control_key(suffix);
        let inner = self
            .session()
            .declare_queryable(key.clone())
            .with(FifoChannel::new(64))
            .await
            .map_err(|e| BusError::Zenoh {
                key: key.clone(),
                reason: e.to_string(),
            })?;
        Ok(ControlServer { key, inner })
    }

    /// Sends a request to the control key `suffix` and waits for the first reply.
    pub async fn request(
        &self,
        suffix: &str,
        payload: Vec<u8>,
        timeout: Duration,
    ) -> Result<Vec<u8>, BusError> {
        let key = self.control_key(suffix);
        let zerr = |e: zenoh::Error| BusError::Zenoh {
            key: key.clone(),
            reason: e.to_string(),
        };
        let replies = self
            .session()
            .get(key.clone())
            .payload(payload)
            .timeout(timeout)
            .await
            .map_err(zerr)?;
        match replies.recv_async().await {
            Ok(reply) => match reply.into_result() {
                Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
                // zenoh answers a query that timed out with an error reply of its own.
                Err(err) if err.payload().to_bytes().as_ref() == ZENOH_TIMEOUT_REPLY => {
                    Err(BusError::NoReply {
                        key,
                        timeout_s: timeout.as_secs_f64(),
                    })
                }
                Err(err) => Err(BusError::Refused {
                    key,
                    message: String::from_utf8_lossy(&err.payload().to_bytes()).into_owned(),
                }),
            },
            Err(_) => Err(BusError::NoReply {
                key,
                timeout_s: timeout.as_secs_f64(),
            }),
        }
    }
}
