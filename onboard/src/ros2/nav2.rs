//! The rover's autopilot: Nav2's `NavigateToPose` action as a client (DESIGN §7), polled, no
//! async runtime. One goal at a time: [`Nav2Client::send_goal`] sends it (a new goal preempts
//! the current one, as Nav2 does), [`Nav2Client::poll`] tracks the answer, the feedback and the
//! result, [`Nav2Client::cancel`] is the Stop. A Nav2 that never answers a goal is
//! [`Nav2Error::NoServer`], an input for the safety supervisor's autopilot health.

use std::time::Duration;

use gta_proto::ros::msgs::{
    Header, NavigateToPoseFeedback, NavigateToPoseGoal, NavigateToPoseResultHumble,
    NavigateToPoseResultJazzy, Point, Pose, PoseStamped, Quaternion,
};
use gta_proto::ros::node::{
    Error as DdsError, action_client_qos, dds, navigate_to_pose_type, ros_name,
};
use gta_proto::wire::{AckReason, Timestamp};
use ros2_client::action::{ActionClient, GoalId, GoalStatusEnum};
use ros2_client::{Node, RmwRequestId, ServiceMapping};

use crate::config::{Nav2Distro, ServiceMapping as ConfigMapping};

/// Errors of the Nav2 client.
#[derive(Debug, thiserror::Error)]
pub enum Nav2Error {
    /// Making or using a DDS endpoint failed.
    #[error(transparent)]
    Dds(#[from] DdsError),
    /// No action server answered the goal.
    #[error(
        "Nav2 did not answer the goal within {waited_ms} ms ({tries} tries): no action server?"
    )]
    NoServer {
        /// How long we waited in all.
        waited_ms: i64,
        /// Requests sent.
        tries: u32,
    },
    /// A goal with a non-finite coordinate.
    #[error("goal ({x}, {y}, yaw {yaw}) is not finite")]
    NotFinite {
        /// x, m.
        x: f64,
        /// y, m.
        y: f64,
        /// Heading, rad.
        yaw: f64,
    },
}

/// How a goal that did not arrive ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Nav2Failure {
    /// Nav2 refused the goal.
    Rejected,
    /// Nav2 gave up (planner or controller failure, goal occupied, preempted…).
    Aborted,
    /// Cancelled (our Stop).
    Canceled,
}

/// The end of a goal.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Nav2Outcome {
    /// Nav2 reports success.
    Reached,
    /// It did not get there.
    Failed {
        /// How.
        failure: Nav2Failure,
        /// Nav2's `error_code` (Jazzy; 0 in Humble, whose result carries none).
        error_code: u16,
        /// Nav2's `error_msg` (Jazzy), else a description.
        reason: String,
    },
}

impl Nav2Outcome {
    /// Whether the goal was reached.
    pub fn reached(&self) -> bool {
        matches!(self, Self::Reached)
    }

    /// The reason a `CommandAck` for a refused goal carries (`Unspecified` when reached or
    /// cancelled).
    pub fn ack_reason(&self) -> AckReason {
        match self {
            Self::Reached
            | Self::Failed {
                failure: Nav2Failure::Canceled,
                ..
            } => AckReason::Unspecified,
            Self::Failed { .. } => AckReason::Unreachable,
        }
    }
}

/// The latest feedback of the executing goal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Nav2Feedback {
    /// The robot's position (x, y) and heading in the goal's frame.
    pub current: [f64; 3],
    /// Path length left, m.
    pub distance_remaining: f64,
    /// Since the goal started, s.
    pub navigation_time_s: f64,
    /// Recoveries so far.
    pub recoveries: i16,
}

/// What [`Nav2Client::poll`] saw.
#[derive(Debug, Clone, PartialEq)]
pub enum Nav2Event {
    /// Nav2 accepted the goal.
    Accepted,
    /// New feedback.
    Feedback(Nav2Feedback),
    /// The goal ended.
    Done(Nav2Outcome),
}

/// Timings of the client.
#[derive(Debug, Clone, PartialEq)]
pub struct Nav2Params {
    /// How long to wait for the goal's answer before resending.
    pub answer_timeout: Duration,
    /// Goal requests sent before giving up (a first request can be lost while the DDS
    /// endpoints are still matching).
    pub tries: u32,
    /// The frame goals are in.
    pub frame_id: String,
}

impl Default for Nav2Params {
    fn default() -> Self {
        Self {
            answer_timeout: Duration::from_secs(3),
            tries: 3,
            frame_id: "map".to_owned(),
        }
    }
}

type Client<R> = ActionClient<NavigateToPoseGoal, R, NavigateToPoseFeedback>;

enum AnyClient {
    Jazzy(Client<NavigateToPoseResultJazzy>),
    Humble(Client<NavigateToPoseResultHumble>),
}

macro_rules! each {
    ($self:expr, $c:ident => $body:expr) => {
        match $self {
            AnyClient::Jazzy($c) => $body,
            AnyClient::Humble($c) => $body,
        }
    };
}

#[derive(Debug)]
enum State {
    Idle,
    Sending {
        goal: NavigateToPoseGoal,
        req: RmwRequestId,
        id: GoalId,
        since: Timestamp,
        first: Timestamp,
        tries: u32,
        /// [`Nav2Client::requests_sent`] once this goal's last request was sent.
        sent_as: u64,
    },
    Active {
        id: GoalId,
        result: RmwRequestId,
        cancel: Option<RmwRequestId>,
    },
}

/// The `NavigateToPose` client.
pub struct Nav2Client {
    client: AnyClient,
    params: Nav2Params,
    state: State,
    feedback: Option<Nav2Feedback>,
    /// The stamp of the last feedback's pose (ns).
    feedback_ns: Option<i64>,
    last_heard: Option<Timestamp>,
    requests_sent: u64,
}

impl std::fmt::Debug for Nav2Client {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Nav2Client")
            .field("params", &self.params)
            .field("state", &self.state)
            .field("feedback", &self.feedback)
            .field("last_heard", &self.last_heard)
            .field("requests_sent", &self.requests_sent)
            .finish_non_exhaustive()
    }
}

/// ros2-client's mapping for the configured one.
pub fn service_mapping(m: ConfigMapping) -> ServiceMapping {
    match m {
        ConfigMapping::Enhanced => ServiceMapping::Enhanced,
        ConfigMapping::Cyclone => ServiceMapping::Cyclone,
    }
}

fn feedback_of(f: &NavigateToPoseFeedback) -> Nav2Feedback {
    let p = f.current_pose.pose;
    Nav2Feedback {
        current: [
            p.position.x,
            p.position.y,
            p.orientation.yaw().unwrap_or(f64::NAN),
        ],
        distance_remaining: f64::from(f.distance_remaining),
        navigation_time_s: f.navigation_time.to_s(),
        recoveries: f.number_of_recoveries,
    }
}

fn outcome(status: GoalStatusEnum, error_code: u16, error_msg: &str) -> Nav2Outcome {
    let failure = match status {
        GoalStatusEnum::Succeeded => return Nav2Outcome::Reached,
        GoalStatusEnum::Canceled => Nav2Failure::Canceled,
        _ => Nav2Failure::Aborted,
    };
    let reason = if error_msg.is_empty() {
        format!("Nav2 goal ended {status:?} (error code {error_code})")
    } else {
        error_msg.to_owned()
    };
    Nav2Outcome::Failed {
        failure,
        error_code,
        reason,
    }
}

impl Nav2Client {
    /// The client of `action_name` in `distro`'s result layout, with `mapping`'s DDS names.
    pub fn new(
        node: &mut Node,
        action_name: &str,
        distro: Nav2Distro,
        mapping: ConfigMapping,
        params: Nav2Params,
    ) -> Result<Self, Nav2Error> {
        let name = ros_name(action_name)?;
        let ty = navigate_to_pose_type();
        let mapping = service_mapping(mapping);
        let client = match distro {
            Nav2Distro::Jazzy => AnyClient::Jazzy(
                node.create_action_client(mapping, &name, &ty, action_client_qos())
                    .map_err(dds)?,
            ),
            Nav2Distro::Humble => AnyClient::Humble(
                node.create_action_client(mapping, &name, &ty, action_client_qos())
                    .map_err(dds)?,
            ),
        };
        Ok(Self {
            client,
            params,
            state: State::Idle,
            feedback: None,
            feedback_ns: None,
            last_heard: None,
            requests_sent: 0,
        })
    }

    /// The client of the `[autopilot]` section (`action_name`, `distro`, `service_mapping`).
    pub fn from_config(
        node: &mut Node,
        c: &crate::config::Autopilot,
        params: Nav2Params,
    ) -> Result<Self, Nav2Error> {
        Self::new(node, &c.action_name, c.distro, c.service_mapping, params)
    }

    /// When Nav2 last said anything (a goal answer, feedback, a result, a status array): the
    /// rover's autopilot heartbeat for the safety supervisor, together with the odometry.
    pub fn last_heard(&self) -> Option<Timestamp> {
        self.last_heard
    }

    /// Whether a goal is being sent or executed.
    pub fn is_active(&self) -> bool {
        !matches!(self.state, State::Idle)
    }

    /// The latest feedback of the current goal.
    pub fn feedback(&self) -> Option<&Nav2Feedback> {
        self.feedback.as_ref()
    }

    /// Requests sent from the start: goals (resent ones too), cancels, result requests.
    pub fn requests_sent(&self) -> u64 {
        self.requests_sent
    }

    /// Lockstep: whether the client still waits for something the simulator's Nav2 sent by the
    /// end of the last tick: the answer to a goal sent before it (the simulator answered every
    /// request it took in, and it took in the first `ticked` of ours), or, for the goal it
    /// follows, the feedback and the result `nav` names.
    pub fn lockstep_pending(&self, ticked: u64, nav: Option<&crate::lockstep::NavSent>) -> bool {
        match &self.state {
            State::Idle => false,
            State::Sending { sent_as, .. } => *sent_as <= ticked,
            State::Active { id, .. } => nav.is_some_and(|n| {
                n.goal == id.uuid.as_u64_pair().0
                    && (n.result || n.feedback_ns.is_some_and(|f| self.feedback_ns < Some(f)))
            }),
        }
    }

    /// Sends a goal: position `(x, y)` and heading `yaw` in the goal frame, at `now` (the
    /// client's clock, for the answer timeout). A goal in flight is replaced (Nav2 aborts it).
    pub fn send_goal(&mut self, x: f64, y: f64, yaw: f64, now: Timestamp) -> Result<(), Nav2Error> {
        if !(x.is_finite() && y.is_finite() && yaw.is_finite()) {
            return Err(Nav2Error::NotFinite { x, y, yaw });
        }
        let goal = NavigateToPoseGoal {
            pose: PoseStamped {
                header: Header::new(now.ns, &self.params.frame_id),
                pose: Pose {
                    position: Point { x, y, z: 0.0 },
                    orientation: Quaternion::from_yaw(yaw),
                },
            },
            behavior_tree: String::new(),
        };
        let (req, id) = each!(&self.client, c => c.send_goal(goal.clone())).map_err(dds)?;
        self.requests_sent += 1;
        self.feedback = None;
        self.feedback_ns = None;
        self.state = State::Sending {
            goal,
            req,
            id,
            since: now,
            first: now,
            tries: 1,
            sent_as: self.requests_sent,
        };
        Ok(())
    }

    /// Cancels the current goal (Stop); its `Canceled` result comes through [`Self::poll`].
    /// Returns whether there was a goal to cancel.
    pub fn cancel(&mut self) -> Result<bool, Nav2Error> {
        match &mut self.state {
            State::Idle => Ok(false),
            State::Sending { id, .. } => {
                // Not answered yet: cancel it by id (should Nav2 accept it after all) and stop
                // waiting for it.
                each!(&self.client, c => c.cancel_goal(*id)).map_err(dds)?;
                self.requests_sent += 1;
                self.state = State::Idle;
                Ok(true)
            }
            State::Active { id, cancel, .. } => {
                let req = each!(&self.client, c => c.cancel_goal(*id)).map_err(dds)?;
                self.requests_sent += 1;
                *cancel = Some(req);
                Ok(true)
            }
        }
    }

    /// Tracks the current goal at `now`: its answer (resent after the timeout, then
    /// [`Nav2Error::NoServer`]), feedback and result.
    pub fn poll(&mut self, now: Timestamp) -> Result<Vec<Nav2Event>, Nav2Error> {
        let mut events = Vec::new();
        while let Ok(Some(_)) = each!(&self.client, c => c.receive_status()) {
            self.last_heard = Some(now);
        }
        if let State::Sending {
            goal,
            req,
            id,
            since,
            first,
            tries,
            sent_as,
        } = &mut self.state
        {
            match each!(&self.client, c => c.receive_goal_response(*req)) {
                Ok(Some(r)) if r.accepted => {
                    self.last_heard = Some(now);
                    let result = each!(&self.client, c => c.request_result(*id)).map_err(dds)?;
                    self.requests_sent += 1;
                    self.state = State::Active {
                        id: *id,
                        result,
                        cancel: None,
                    };
                    events.push(Nav2Event::Accepted);
                }
                Ok(Some(_)) => {
                    self.last_heard = Some(now);
                    self.state = State::Idle;
                    events.push(Nav2Event::Done(Nav2Outcome::Failed {
                        failure: Nav2Failure::Rejected,
                        error_code: 0,
                        reason: "Nav2 rejected the goal".to_owned(),
                    }));
                    return Ok(events);
                }
                Ok(None) | Err(_) => {
                    let timeout =
                        i64::try_from(self.params.answer_timeout.as_nanos()).unwrap_or(i64::MAX);
                    if now.ns - since.ns > timeout {
                        if *tries >= self.params.tries {
                            let err = Nav2Error::NoServer {
                                waited_ms: (now.ns - first.ns) / 1_000_000,
                                tries: *tries,
                            };
                            self.state = State::Idle;
                            return Err(err);
                        }
                        let (r, i) =
                            each!(&self.client, c => c.send_goal(goal.clone())).map_err(dds)?;
                        self.requests_sent += 1;
                        *req = r;
                        *id = i;
                        *since = now;
                        *tries += 1;
                        *sent_as = self.requests_sent;
                    }
                    return Ok(events);
                }
            }
        }
        if let State::Active { id, result, cancel } = &mut self.state {
            let id = *id;
            if let Some(c) = cancel
                && let Ok(Some(_)) = each!(&self.client, cl => cl.receive_cancel_response(*c))
            {
                *cancel = None;
            }
            while let Ok(Some(f)) = each!(&self.client, c => c.receive_feedback(id)) {
                self.feedback_ns = Some(f.current_pose.header.stamp.to_ns());
                let f = feedback_of(&f);
                self.last_heard = Some(now);
                self.feedback = Some(f);
                events.push(Nav2Event::Feedback(f));
            }
            let done = match &self.client {
                AnyClient::Jazzy(c) => c
                    .receive_result(*result)
                    .ok()
                    .flatten()
                    .map(|(s, r)| outcome(s, r.error_code, &r.error_msg)),
                AnyClient::Humble(c) => c
                    .receive_result(*result)
                    .ok()
                    .flatten()
                    .map(|(s, _)| outcome(s, 0, "")),
            };
            if let Some(o) = done {
                self.last_heard = Some(now);
                self.state = State::Idle;
                events.push(Nav2Event::Done(o));
            }
        }
        Ok(events)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn results_map_to_reached_or_failed_with_nav2s_reason() {
        assert_eq!(
            outcome(GoalStatusEnum::Succeeded, 0, ""),
            Nav2Outcome::Reached
        );
        let o = outcome(GoalStatusEnum::Aborted, 206, "the goal is occupied");
        assert_eq!(
            o,
            Nav2Outcome::Failed {
                failure: Nav2Failure::Aborted,
                error_code: 206,
                reason: "the goal is occupied".into()
            }
        );
        assert_eq!(o.ack_reason(), AckReason::Unreachable);
        // Humble: no message, so the status and code describe it.
        let Nav2Outcome::Failed {
            failure, reason, ..
        } = outcome(GoalStatusEnum::Canceled, 0, "")
        else {
            panic!("a cancelled goal is not reached")
        };
        assert_eq!(failure, Nav2Failure::Canceled);
        assert!(reason.contains("Canceled"), "{reason}");
        assert_eq!(
            outcome(GoalStatusEnum::Canceled, 0, "").ack_reason(),
            AckReason::Unspecified
        );
    }
}
