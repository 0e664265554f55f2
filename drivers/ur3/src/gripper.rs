//! The Robotiq 2F-85 behind one of the configured interfaces ([`GripperConfig`]): a gripper
//! driver's command topic, the UR tool digital output, or none.

use fiveshot_msgs::sensor_msgs::JointState;
use fiveshot_msgs::std_msgs::{Float64, Float64MultiArray};
use ros2_client::dds::{Client, Publisher, ServiceMapping};
use ros2_client::{Name, RmwRequestId, ServiceTypeName};

use crate::config::{GripperCommandType, GripperConfig};
use crate::ros::{RosError, RosNode, command_qos, joint_position};
use crate::ur_msgs::{SetIoRequest, SetIoResponse};

/// A topic command is re-sent at least this often even when unchanged (s).
const TOPIC_REFRESH_S: f64 = 1.0;
/// Smallest opening change worth a new topic command (m).
const TOPIC_DEADBAND_M: f64 = 2e-4;
/// A SetIO call without a response for this long is sent again (s).
const SET_IO_RETRY_S: f64 = 0.5;

enum Output {
    None,
    Topic {
        publisher: Box<TopicPublisher>,
        open_position: f64,
        closed_position: f64,
        state_joint: Option<String>,
        last_sent: Option<(f64, f64)>,
    },
    ToolIo {
        client: Box<Client<SetIoRequest, SetIoResponse>>,
        pin: i8,
        high_closes: bool,
        /// The state the robot confirmed.
        confirmed_closed: Option<bool>,
        /// The request in flight: id, closed, sent at.
        pending: Option<(RmwRequestId, bool, f64)>,
    },
}

enum TopicPublisher {
    Array(Publisher<Float64MultiArray>),
    Scalar(Publisher<Float64>),
}

/// Sends gripper openings and reports the measured one.
pub struct Gripper {
    stroke_m: f64,
    output: Output,
    measured_m: Option<f64>,
}

impl std::fmt::Debug for Gripper {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Gripper")
            .field("stroke_m", &self.stroke_m)
            .field("measured_m", &self.measured_m)
            .finish_non_exhaustive()
    }
}

impl Gripper {
    /// `mapping`: how the UR driver's middleware lays out the `set_io` service
    /// ([`crate::config::Rmw::service_mapping`]).
    pub fn new(
        ros: &mut RosNode,
        cfg: &GripperConfig,
        stroke_m: f64,
        mapping: ServiceMapping,
    ) -> Result<Self, RosError> {
        let output = match cfg {
            GripperConfig::None => Output::None,
            GripperConfig::Topic {
                command_topic,
                command_type,
                open_position,
                closed_position,
                state_joint,
            } => Output::Topic {
                publisher: Box::new(match command_type {
                    GripperCommandType::Float64MultiArray => {
                        TopicPublisher::Array(ros.publish(command_topic, command_qos())?)
                    }
                    GripperCommandType::Float64 => {
                        TopicPublisher::Scalar(ros.publish(command_topic, command_qos())?)
                    }
                }),
                open_position: *open_position,
                closed_position: *closed_position,
                state_joint: state_joint.clone(),
                last_sent: None,
            },
            GripperConfig::ToolIo {
                service,
                pin,
                high_closes,
            } => {
                let err = |reason: String| RosError::Topic {
                    topic: service.clone(),
                    type_name: "ur_msgs/srv/SetIO".into(),
                    reason,
                };
                let name = Name::parse(service).map_err(|e| err(format!("{e:?}")))?;
                let qos = command_qos().history(ros2_client::qos::History::KeepLast { depth: 4 });
                let client = ros
                    .node_mut()
                    .create_client::<SetIoRequest, SetIoResponse>(
                        mapping,
                        &name,
                        &ServiceTypeName::new("ur_msgs", "SetIO"),
                        qos.clone(),
                        qos,
                    )
                    .map_err(|e| err(e.to_string()))?;
                Output::ToolIo {
                    client: Box::new(client),
                    pin: *pin,
                    high_closes: *high_closes,
                    confirmed_closed: None,
                    pending: None,
                }
            }
        };
        Ok(Self {
            stroke_m,
            output,
            measured_m: None,
        })
    }

    /// Notes the gripper joint from a `/joint_states` message (topic interface only).
    pub fn observe(&mut self, msg: &JointState) {
        if let Output::Topic {
            state_joint: Some(joint),
            open_position,
            closed_position,
            ..
        } = &self.output
            && let Some(position) = joint_position(msg, joint)
        {
            let fraction = (position - closed_position) / (open_position - closed_position);
            self.measured_m = Some((fraction * self.stroke_m).clamp(0.0, self.stroke_m));
        }
    }

    /// The measured opening when the interface reports one, else the last confirmed state
    /// (tool IO), else `None`.
    pub fn measured_m(&self) -> Option<f64> {
        match &self.output {
            Output::ToolIo {
                confirmed_closed, ..
            } => confirmed_closed.map(|closed| if closed { 0.0 } else { self.stroke_m }),
            _ => self.measured_m,
        }
    }

    /// Sends `opening_m` if it changed (or is due again); call once per control cycle.
    pub fn command(&mut self, now_s: f64, opening_m: f64) {
        let stroke_m = self.stroke_m;
        match &mut self.output {
            Output::None => {}
            Output::Topic {
                publisher,
                open_position,
                closed_position,
                last_sent,
                ..
            } => {
                let due = last_sent.is_none_or(|(sent_m, sent_s)| {
                    (sent_m - opening_m).abs() > TOPIC_DEADBAND_M
                        || now_s - sent_s > TOPIC_REFRESH_S
                });
                if !due {
                    return;
                }
                let fraction = (opening_m / stroke_m).clamp(0.0, 1.0);
                let position = *closed_position + fraction * (*open_position - *closed_position);
                let result = match publisher.as_ref() {
                    TopicPublisher::Array(p) => p
                        .publish(Float64MultiArray {
                            data: vec![position],
                            ..Float64MultiArray::default()
                        })
                        .map_err(|e| e.to_string()),
                    TopicPublisher::Scalar(p) => p
                        .publish(Float64 { data: position })
                        .map_err(|e| e.to_string()),
                };
                match result {
                    Ok(()) => *last_sent = Some((opening_m, now_s)),
                    Err(e) => tracing::warn!("gripper command: {e}"),
                }
            }
            Output::ToolIo {
                client,
                pin,
                high_closes,
                confirmed_closed,
                pending,
            } => {
                // Collect the answer to the call in flight.
                match client.receive_response() {
                    Ok(Some((id, response))) => {
                        if let Some((pending_id, closed, _)) = *pending
                            && pending_id == id
                        {
                            *pending = None;
                            if response.success {
                                *confirmed_closed = Some(closed);
                            } else {
                                tracing::warn!("gripper: set_io pin {pin} refused by the robot");
                            }
                        }
                    }
                    Ok(None) => {}
                    Err(e) => tracing::warn!("gripper: set_io response: {e}"),
                }
                let want_closed = opening_m < 0.5 * stroke_m;
                let in_flight = pending.is_some_and(|(_, closed, sent_s)| {
                    closed == want_closed && now_s - sent_s < SET_IO_RETRY_S
                });
                if *confirmed_closed == Some(want_closed) || in_flight {
                    return;
                }
                let high = want_closed == *high_closes;
                let request = SetIoRequest {
                    fun: SetIoRequest::FUN_SET_DIGITAL_OUT,
                    pin: *pin,
                    state: if high {
                        SetIoRequest::STATE_ON
                    } else {
                        SetIoRequest::STATE_OFF
                    },
                };
                match client.send_request(request) {
                    Ok(id) => *pending = Some((id, want_closed, now_s)),
                    Err(e) => tracing::warn!("gripper: set_io pin {pin}: {e}"),
                }
            }
        }
    }
}
