//! Typed publishers and subscribers.

use std::marker::PhantomData;
use std::time::Duration;

use fiveshot_msgs::Message;
use zenoh::Wait;
use zenoh::handlers::{FifoChannel, FifoChannelHandler, RingChannel, RingChannelHandler};
use zenoh::qos::Reliability;
use zenoh::sample::Sample;

use crate::{BusError, Topic};

/// Publishes `M` on one key expression.
#[derive(Debug)]
pub struct Publisher<M> {
    key: String,
    inner: zenoh::pubsub::Publisher<'static>,
    _message: PhantomData<fn(M)>,
}

impl<M: Message> Publisher<M> {
    pub(crate) async fn declare(
        session: &zenoh::Session,
        key: String,
        topic: &Topic<M>,
    ) -> Result<Self, BusError> {
        // Reliable (ordered, retransmitted); on congestion the topic's choice: streams drop
        // at a link that stays full (a stuck reader loses samples, nobody else waits), episode
        // markers wait.
        // Self-describing on the wire: CDR, with the ROS 2 type as the encoding's schema
        // (`application/cdr;sensor_msgs/msg/JointState`), as zenoh's ROS 2 bridges publish.
        let inner = session
            .declare_publisher(key.clone())
            .encoding(wire_encoding(M::DEF))
            .reliability(Reliability::Reliable)
            .congestion_control(topic.congestion())
            .priority(topic.priority())
            .express(topic.express())
            .await
            .map_err(|e| BusError::Zenoh {
                key: key.clone(),
                reason: e.to_string(),
            })?;
        Ok(Self {
            key,
            inner,
            _message: PhantomData,
        })
    }

    /// The full key expression.
    pub fn key(&self) -> &str {
        &self.key
    }

    fn encode(&self, msg: &M) -> Result<Vec<u8>, BusError> {
        fiveshot_msgs::encode(msg).map_err(|source| BusError::Encode {
            key: self.key.clone(),
            source,
        })
    }

    fn zenoh_err(&self, e: &zenoh::Error) -> BusError {
        BusError::Zenoh {
            key: self.key.clone(),
            reason: e.to_string(),
        }
    }

    /// Whether any subscriber on the bus currently matches this key.
    pub async fn has_subscribers(&self) -> Result<bool, BusError> {
        let status = self
            .inner
            .matching_status()
            .await
            .map_err(|e| self.zenoh_err(&e))?;
        Ok(status.matching())
    }

    /// Waits until a subscriber matches (e.g. the driver is up), or `timeout` passes.
    pub async fn wait_for_subscribers(&self, timeout: Duration) -> Result<bool, BusError> {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            if self.has_subscribers().await? {
                return Ok(true);
            }
            if tokio::time::Instant::now() >= deadline {
                return Ok(false);
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }

    /// Publishes one message.
    pub async fn put(&self, msg: &M) -> Result<(), BusError> {
        let bytes = self.encode(msg)?;
        self.inner.put(bytes).await.map_err(|e| self.zenoh_err(&e))
    }

    /// Publishes one message from synchronous code (control loops on their own thread).
    pub fn put_blocking(&self, msg: &M) -> Result<(), BusError> {
        let bytes = self.encode(msg)?;
        self.inner.put(bytes).wait().map_err(|e| self.zenoh_err(&e))
    }

    /// Publishes an already-encoded CDR payload (bridges, replays).
    pub async fn put_raw(&self, cdr: Vec<u8>) -> Result<(), BusError> {
        self.inner.put(cdr).await.map_err(|e| self.zenoh_err(&e))
    }
}

/// The zenoh encoding every sample of type `def` is published with: `application/cdr` with the
/// full ROS 2 type name as its schema.
pub fn wire_encoding(def: &fiveshot_msgs::MsgDef) -> zenoh::bytes::Encoding {
    zenoh::bytes::Encoding::APPLICATION_CDR.with_schema(def.name)
}

/// A received message with its raw CDR payload (what the recorder writes to MCAP).
#[derive(Debug, Clone)]
pub struct Received<M> {
    pub msg: M,
    pub cdr: Vec<u8>,
}

/// Receives `M` from one key expression (or a wildcard) through a bounded queue: a FIFO that
/// back-pressures the publisher when full (recorders: every message counts), or a latest-wins
/// ring that drops its oldest sample instead ([`Subscriber::declare_latest`]: a driver's
/// command intake, where a backlog is worth nothing and must never delay the control loop).
#[derive(Debug)]
pub struct Subscriber<M> {
    key: String,
    inner: Queue,
    decode_errors: std::sync::atomic::AtomicU64,
    _message: PhantomData<fn() -> M>,
}

#[derive(Debug)]
enum Queue {
    Fifo(zenoh::pubsub::Subscriber<FifoChannelHandler<Sample>>),
    Ring(zenoh::pubsub::Subscriber<RingChannelHandler<Sample>>),
}

impl Queue {
    fn try_recv(&self) -> Result<Option<Sample>, ()> {
        match self {
            Queue::Fifo(s) => s.try_recv().map_err(|_| ()),
            Queue::Ring(s) => s.try_recv().map_err(|_| ()),
        }
    }

    async fn recv_async(&self) -> Result<Sample, ()> {
        match self {
            Queue::Fifo(s) => s.recv_async().await.map_err(|_| ()),
            Queue::Ring(s) => s.recv_async().await.map_err(|_| ()),
        }
    }

    fn recv_deadline(&self, deadline: std::time::Instant) -> Result<Option<Sample>, ()> {
        match self {
            Queue::Fifo(s) => s.recv_deadline(deadline).map_err(|_| ()),
            Queue::Ring(s) => s
                .recv_timeout(deadline.saturating_duration_since(std::time::Instant::now()))
                .map_err(|_| ()),
        }
    }
}

impl<M: Message> Subscriber<M> {
    pub(crate) async fn declare(
        session: &zenoh::Session,
        key: String,
        queue_depth: usize,
    ) -> Result<Self, BusError> {
        let inner = session
            .declare_subscriber(key.clone())
            .with(FifoChannel::new(queue_depth))
            .await
            .map_err(|e| BusError::Zenoh {
                key: key.clone(),
                reason: e.to_string(),
            })?;
        Ok(Self::with_queue(key, Queue::Fifo(inner)))
    }

    /// A latest-wins subscription: at most `capacity` samples wait; a new one beyond that
    /// drops the oldest, so the network never waits for this reader.
    pub(crate) async fn declare_latest(
        session: &zenoh::Session,
        key: String,
        capacity: usize,
    ) -> Result<Self, BusError> {
        let inner = session
            .declare_subscriber(key.clone())
            .with(RingChannel::new(capacity.max(1)))
            .await
            .map_err(|e| BusError::Zenoh {
                key: key.clone(),
                reason: e.to_string(),
            })?;
        Ok(Self::with_queue(key, Queue::Ring(inner)))
    }

    fn with_queue(key: String, inner: Queue) -> Self {
        Self {
            key,
            inner,
            decode_errors: std::sync::atomic::AtomicU64::new(0),
            _message: PhantomData,
        }
    }

    /// The key expression subscribed to.
    pub fn key(&self) -> &str {
        &self.key
    }

    /// Samples received and waiting in the queue (a recorder drains to 0 before closing); a
    /// latest-wins queue does not tell and says 0.
    pub fn queued(&self) -> usize {
        match &self.inner {
            Queue::Fifo(s) => s.len(),
            Queue::Ring(_) => 0,
        }
    }

    /// Payloads that did not decode so far (each was logged and skipped).
    pub fn decode_errors(&self) -> u64 {
        self.decode_errors
            .load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Decodes one sample; `Err` names the sample's key expression and the expected type.
    pub fn decode_sample(sample: &Sample) -> Result<Received<M>, BusError> {
        let cdr = sample.payload().to_bytes().into_owned();
        match fiveshot_msgs::decode::<M>(&cdr) {
            Ok(msg) => Ok(Received { msg, cdr }),
            Err(source) => Err(BusError::Decode {
                key: sample.key_expr().as_str().to_owned(),
                source,
            }),
        }
    }

    /// Next sample, decoded or not: `Ok(Err(..))` is a malformed payload (the subscription goes
    /// on), `Err` means the session closed.
    pub async fn recv_checked(&self) -> Result<Result<Received<M>, BusError>, BusError> {
        let sample = self
            .inner
            .recv_async()
            .await
            .map_err(|()| BusError::Closed {
                key: self.key.clone(),
            })?;
        Ok(Self::decode_sample(&sample))
    }

    /// Next well-formed message; malformed payloads are logged (key and type) and skipped.
    /// `None` once the session is closed.
    pub async fn recv(&self) -> Option<Received<M>> {
        loop {
            match self.recv_checked().await {
                Ok(Ok(received)) => return Some(received),
                Ok(Err(err)) => self.note_decode_error(&err),
                Err(_) => return None,
            }
        }
    }

    /// Like [`Self::recv`] for synchronous code, giving up after `timeout`.
    pub fn recv_timeout(&self, timeout: Duration) -> Result<Option<Received<M>>, BusError> {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            let sample = self
                .inner
                .recv_deadline(deadline)
                .map_err(|()| BusError::Closed {
                    key: self.key.clone(),
                })?;
            match sample {
                None => return Ok(None),
                Some(sample) => match Self::decode_sample(&sample) {
                    Ok(received) => return Ok(Some(received)),
                    Err(err) => self.note_decode_error(&err),
                },
            }
        }
    }

    /// Everything queued now, without waiting.
    pub fn drain(&self) -> Result<Vec<Received<M>>, BusError> {
        self.drain_at_most(usize::MAX)
    }

    /// At most `max` queued messages, oldest first, without waiting: a control loop's bounded
    /// intake per cycle (what is left waits for the next cycle, or, in a latest-wins queue,
    /// is overwritten by newer samples).
    pub fn drain_at_most(&self, max: usize) -> Result<Vec<Received<M>>, BusError> {
        let mut out = Vec::new();
        let mut taken = 0;
        while taken < max {
            match self.inner.try_recv() {
                Ok(Some(sample)) => {
                    taken += 1;
                    match Self::decode_sample(&sample) {
                        Ok(received) => out.push(received),
                        Err(err) => self.note_decode_error(&err),
                    }
                }
                Ok(None) => break,
                Err(()) => {
                    return Err(BusError::Closed {
                        key: self.key.clone(),
                    });
                }
            }
        }
        Ok(out)
    }

    fn note_decode_error(&self, err: &BusError) {
        self.decode_errors
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        tracing::warn!("skipping malformed message: {err}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fiveshot_msgs::sensor_msgs::JointState;

    /// A subscriber that has not read our docs learns the encoding and the ROS 2 type of a key
    /// from the sample itself.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn samples_name_cdr_and_their_ros2_type() {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .map(|a| a.port())
            .unwrap();
        let bus = crate::BusArgs::loopback("enc", Some(port), &[])
            .open()
            .await
            .unwrap();
        let topic = crate::topics::joint_states();
        let raw = bus
            .session()
            .declare_subscriber(bus.key(&topic))
            .await
            .unwrap();
        let publisher = bus.publisher(&topic).await.unwrap();
        assert!(
            publisher
                .wait_for_subscribers(Duration::from_secs(10))
                .await
                .unwrap()
        );
        publisher.put(&JointState::default()).await.unwrap();
        let sample = tokio::time::timeout(Duration::from_secs(10), raw.recv_async())
            .await
            .unwrap()
            .unwrap();
        assert_eq!(
            sample.encoding().to_string(),
            "application/cdr;sensor_msgs/msg/JointState"
        );
        assert_eq!(
            *sample.encoding(),
            zenoh::bytes::Encoding::APPLICATION_CDR.with_schema("sensor_msgs/msg/JointState")
        );
        let _ = bus.close().await;
    }
}
