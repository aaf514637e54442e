//! The rover's DDS side: a loopback-only participant, the robot's topics and the
//! `NavigateToPose` action server (polled, no async runtime).
//!
//! Topics (ROS names; DDS adds `rt/`):
//! - `/clock` `rosgraph_msgs/Clock`, `/odom` `nav_msgs/Odometry` (`odom` → `base_link`), `/tf`
//!   `tf2_msgs/TFMessage` (`odom` → `base_link`, `base_link` → `camera_color_optical_frame`),
//!   `/servo/state` `sensor_msgs/JointState`: reliable.
//! - `/servo/command` `std_msgs/Float64` (rad) and `/cmd_vel` `geometry_msgs/Twist`
//!   (subscribed).
//! - `/camera/camera/color/image_raw` (`rgb8`), `/camera/camera/aligned_depth_to_color/image_raw`
//!   (`16UC1`, mm), `/camera/camera/color/camera_info`: best effort (sensor data).
//! - the action `/navigate_to_pose` `nav2_msgs/action/NavigateToPose` (services reliable and
//!   volatile, status transient-local), in the [`Distro`]'s result layout.

use ros2_client::action::{
    ActionServer, GetResultRequest, GoalId, GoalInfo, GoalStatusEnum, SendGoalRequest,
    SendGoalResponse,
};
use ros2_client::action_msgs::{
    CancelGoalRequest, CancelGoalResponse, CancelGoalResponseEnum, GoalStatus, GoalStatusArray,
};
use ros2_client::builtin_interfaces::Time as RosTime;
use ros2_client::{Context, Node, NodeName, NodeOptions, RmwRequestId, ServiceMapping};
use ros2_client::{Publisher, Subscription};
use serde::Deserialize;

use super::camera::CameraTopics;
use super::msgs::{
    Clock, Distro, Float64, JointState, NavResult, NavigateToPoseFeedback, NavigateToPoseGoal,
    NavigateToPoseResultHumble, NavigateToPoseResultJazzy, Odometry, TfMessage, Time, Twist,
    to_cdr,
};

use gta_proto::ros::node::dds;
pub use gta_proto::ros::node::{
    Error, MAX_DOMAIN_ID, action_server_qos, domain_id_from_env, loopback_context,
    navigate_to_pose_type, publisher, reliable_qos, ros_name, sensor_qos, subscription, topics,
};

/// `action_msgs/CancelGoal` request as it is on the wire (ros2-client keeps its fields private).
#[derive(Debug, Deserialize)]
struct CancelRequestMirror {
    goal_id: [u8; 16],
    stamp: Time,
}

type Server<R> = ActionServer<NavigateToPoseGoal, R, NavigateToPoseFeedback>;

/// The action server in one of the two result layouts.
enum NavServer {
    Jazzy(Server<NavigateToPoseResultJazzy>),
    Humble(Server<NavigateToPoseResultHumble>),
}

macro_rules! each {
    ($self:expr, $s:ident => $body:expr) => {
        match $self {
            NavServer::Jazzy($s) => $body,
            NavServer::Humble($s) => $body,
        }
    };
}

fn send_result<R: NavResult>(
    s: &Server<R>,
    req: RmwRequestId,
    status: GoalStatusEnum,
    code: u16,
    msg: &str,
) {
    let _ = s.send_result(
        req,
        ros2_client::action::GetResultResponse {
            status,
            result: R::from_outcome(code, msg),
        },
    );
}

#[derive(Debug, Clone)]
struct GoalRecord {
    info: GoalInfo,
    status: GoalStatusEnum,
    error_code: u16,
    error_msg: String,
}

/// What a poll of the action server brought.
#[derive(Debug, Clone, PartialEq)]
pub enum ActionEvent {
    /// A new goal was accepted and is now executing (it preempts the current one).
    Goal(NavigateToPoseGoal),
    /// The client asked to cancel the executing goal.
    Cancel,
}

/// What the robot sent that the node has taken off DDS but not handled yet: a simulator in
/// lockstep takes requests in while it waits for them, and handles them at its next step, as it
/// would have without lockstep.
#[derive(Default)]
struct Inbox {
    goals: Vec<(RmwRequestId, SendGoalRequest<NavigateToPoseGoal>)>,
    cancels: Vec<(RmwRequestId, CancelGoalRequest)>,
    results: Vec<(RmwRequestId, GetResultRequest)>,
    servo: Option<f64>,
    cmd_vel: Option<Twist>,
    /// Requests taken in from the start.
    taken: u64,
}

/// The goal key of the lockstep record: the first 64 bits of the goal's UUID.
pub fn goal_key(id: &GoalId) -> u64 {
    id.uuid.as_u64_pair().0
}

/// The rover's node: its publishers, subscriptions and the action server.
pub struct RoverNode {
    node: Node,
    clock: Publisher<Clock>,
    odom: Publisher<Odometry>,
    tf: Publisher<TfMessage>,
    servo_state: Publisher<JointState>,
    servo_command: Subscription<Float64>,
    cmd_vel: Subscription<Twist>,
    camera: CameraTopics,
    nav: NavServer,
    goals: Vec<GoalRecord>,
    waiting_results: Vec<(RmwRequestId, GoalId)>,
    inbox: Inbox,
    nav_sent: Option<crate::control::NavSent>,
}

impl std::fmt::Debug for RoverNode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RoverNode")
            .field("node", &self.node.fully_qualified_name())
            .field("goals", &self.goals)
            .finish_non_exhaustive()
    }
}

/// How many finished goals the server remembers (for late result requests and the status).
const KEPT_GOALS: usize = 16;

impl RoverNode {
    /// The node `/gta_sim_rover` on `context` with every topic and the action server.
    pub fn new(
        context: &Context,
        distro: Distro,
        service_mapping: ServiceMapping,
    ) -> Result<Self, Error> {
        let mut node = context
            .new_node(
                NodeName::new("/", "gta_sim_rover").map_err(dds)?,
                NodeOptions::new().enable_rosout(false),
            )
            .map_err(dds)?;
        let state = reliable_qos(10);
        let clock = publisher(
            &mut node,
            topics::CLOCK,
            ("rosgraph_msgs", "Clock"),
            &reliable_qos(1),
        )?;
        let odom = publisher(&mut node, topics::ODOM, ("nav_msgs", "Odometry"), &state)?;
        let tf = publisher(
            &mut node,
            topics::TF,
            ("tf2_msgs", "TFMessage"),
            &reliable_qos(100),
        )?;
        let servo_state = publisher(
            &mut node,
            topics::SERVO_STATE,
            ("sensor_msgs", "JointState"),
            &state,
        )?;
        let servo_command = subscription(
            &mut node,
            topics::SERVO_COMMAND,
            ("std_msgs", "Float64"),
            &state,
        )?;
        let cmd_vel = subscription(
            &mut node,
            topics::CMD_VEL,
            ("geometry_msgs", "Twist"),
            &state,
        )?;
        let camera = CameraTopics::new(&mut node)?;
        let name = ros_name(topics::NAVIGATE_TO_POSE)?;
        let ty = navigate_to_pose_type();
        let nav = match distro {
            Distro::Jazzy => NavServer::Jazzy(
                node.create_action_server(service_mapping, &name, &ty, action_server_qos())
                    .map_err(dds)?,
            ),
            Distro::Humble => NavServer::Humble(
                node.create_action_server(service_mapping, &name, &ty, action_server_qos())
                    .map_err(dds)?,
            ),
        };
        Ok(Self {
            node,
            clock,
            odom,
            tf,
            servo_state,
            servo_command,
            cmd_vel,
            camera,
            nav,
            goals: Vec::new(),
            waiting_results: Vec::new(),
            inbox: Inbox::default(),
            nav_sent: None,
        })
    }

    /// Takes what the robot sent off DDS without handling it (see [`Inbox`]); the next
    /// [`RoverNode::poll_action`], [`RoverNode::take_servo_command`] and
    /// [`RoverNode::take_cmd_vel`] handle it.
    pub fn take_in(&mut self) {
        let inbox = &mut self.inbox;
        while let Ok(Some(g)) = each!(&self.nav, s => s.receive_goal()) {
            inbox.goals.push(g);
            inbox.taken += 1;
        }
        while let Ok(Some(c)) = each!(&self.nav, s => s.receive_cancel_request()) {
            inbox.cancels.push(c);
            inbox.taken += 1;
        }
        while let Ok(Some(r)) = each!(&self.nav, s => s.receive_result_request()) {
            inbox.results.push(r);
            inbox.taken += 1;
        }
        while let Ok(Some((m, _))) = self.servo_command.take() {
            inbox.servo = Some(m.data);
            inbox.taken += 1;
        }
        while let Ok(Some((m, _))) = self.cmd_vel.take() {
            inbox.cmd_vel = Some(m);
            inbox.taken += 1;
        }
    }

    /// The robot's requests taken in from the start (goals, cancels, result requests, servo
    /// commands, `/cmd_vel`).
    pub fn requests_taken(&self) -> u64 {
        self.inbox.taken
    }

    /// What the action server last sent the robot about a goal (its feedback, its result).
    pub fn nav_sent(&self) -> Option<crate::control::NavSent> {
        self.nav_sent
    }

    fn note_sent(&mut self, goal: &GoalId, feedback_ns: Option<i64>, result: bool) {
        let key = goal_key(goal);
        let n = match self.nav_sent {
            Some(n) if n.goal == key => self.nav_sent.insert(n),
            _ => self.nav_sent.insert(crate::control::NavSent {
                goal: key,
                feedback_ns: None,
                result: false,
            }),
        };
        if feedback_ns.is_some() {
            n.feedback_ns = feedback_ns;
        }
        n.result |= result;
    }

    /// The executing goal's record, if any.
    fn executing(&mut self) -> Option<&mut GoalRecord> {
        self.goals.iter_mut().find(|g| {
            matches!(
                g.status,
                GoalStatusEnum::Executing | GoalStatusEnum::Accepted | GoalStatusEnum::Canceling
            )
        })
    }

    /// Whether a goal is executing.
    pub fn has_goal(&self) -> bool {
        self.goals.iter().any(|g| {
            matches!(
                g.status,
                GoalStatusEnum::Executing | GoalStatusEnum::Accepted | GoalStatusEnum::Canceling
            )
        })
    }

    fn publish_statuses(&self) {
        let array = GoalStatusArray {
            status_list: self
                .goals
                .iter()
                .map(|g| GoalStatus {
                    goal_info: g.info.clone(),
                    status: g.status,
                })
                .collect(),
        };
        let _ = each!(&self.nav, s => s.send_goal_statuses(array));
    }

    /// Ends the executing goal with `status` (`Succeeded`, `Aborted`, `Canceled`), Nav2's
    /// `error_code` (0 on success) and a message; answers the result requests waiting for it.
    pub fn finish(&mut self, status: GoalStatusEnum, error_code: u16, error_msg: &str) {
        let Some(g) = self.executing() else {
            return;
        };
        g.status = status;
        g.error_code = error_code;
        error_msg.clone_into(&mut g.error_msg);
        let id = g.info.goal_id;
        let waiting = std::mem::take(&mut self.waiting_results);
        for (req, goal) in waiting {
            if goal == id {
                each!(&self.nav, s => send_result(s, req, status, error_code, error_msg));
                self.note_sent(&id, None, true);
            } else {
                self.waiting_results.push((req, goal));
            }
        }
        while self.goals.len() > KEPT_GOALS {
            self.goals.remove(0);
        }
        self.publish_statuses();
    }

    /// Handles every request waiting at the action server: new goals (accepted; a new goal
    /// preempts the executing one, which is aborted), cancel requests (the executing goal turns
    /// `Canceling`; the caller stops and calls [`RoverNode::finish`] with `Canceled`), result
    /// requests (answered now for finished goals, later for the executing one).
    pub fn poll_action(&mut self, now_ns: i64) -> Vec<ActionEvent> {
        self.take_in();
        let mut events = Vec::new();
        for (req, goal) in std::mem::take(&mut self.inbox.goals) {
            if self.has_goal() {
                self.finish(GoalStatusEnum::Aborted, 0, "preempted by a new goal");
            }
            let info = GoalInfo {
                goal_id: goal.goal_id,
                stamp: RosTime::from_nanos(now_ns),
            };
            let _ = each!(&self.nav, s => s.send_goal_response(
                req,
                SendGoalResponse {
                    accepted: true,
                    stamp: info.stamp,
                },
            ));
            self.goals.push(GoalRecord {
                info,
                status: GoalStatusEnum::Executing,
                error_code: 0,
                error_msg: String::new(),
            });
            self.publish_statuses();
            events.push(ActionEvent::Goal(goal.goal));
        }
        for (req, cancel) in std::mem::take(&mut self.inbox.cancels) {
            let mirror: Option<CancelRequestMirror> = {
                use ros2_client::dds::rustdds::no_key::DeserializerAdapter as _;
                use ros2_client::dds::rustdds::{CDRDeserializerAdapter, RepresentationIdentifier};
                CDRDeserializerAdapter::<CancelRequestMirror>::from_bytes(
                    &to_cdr(&cancel),
                    RepresentationIdentifier::CDR_LE,
                )
                .ok()
            };
            let mut canceling = Vec::new();
            if let Some(m) = mirror {
                let zero_id = m.goal_id == [0; 16];
                let stamp_ns = m.stamp.to_ns();
                if let Some(g) = self.executing() {
                    let id_bytes = to_cdr(&g.info.goal_id);
                    let by_id = !zero_id && id_bytes == m.goal_id;
                    let by_time = zero_id && (stamp_ns == 0 || g.info.stamp.to_nanos() <= stamp_ns);
                    if (by_id || by_time) && g.status != GoalStatusEnum::Canceling {
                        g.status = GoalStatusEnum::Canceling;
                        canceling.push(g.info.clone());
                    }
                }
            }
            let response = CancelGoalResponse {
                return_code: if canceling.is_empty() {
                    CancelGoalResponseEnum::Rejected
                } else {
                    CancelGoalResponseEnum::None
                },
                goals_canceling: canceling.clone(),
            };
            let _ = each!(&self.nav, s => s.send_cancel_response(req, response));
            if !canceling.is_empty() {
                self.publish_statuses();
                events.push(ActionEvent::Cancel);
            }
        }
        for (req, r) in std::mem::take(&mut self.inbox.results) {
            match self.goals.iter().find(|g| g.info.goal_id == r.goal_id) {
                Some(g)
                    if matches!(
                        g.status,
                        GoalStatusEnum::Succeeded
                            | GoalStatusEnum::Aborted
                            | GoalStatusEnum::Canceled
                    ) =>
                {
                    let (status, code, msg) = (g.status, g.error_code, g.error_msg.clone());
                    each!(&self.nav, s => send_result(s, req, status, code, &msg));
                    self.note_sent(&r.goal_id, None, true);
                }
                Some(_) => self.waiting_results.push((req, r.goal_id)),
                None => {
                    each!(&self.nav, s => send_result(s, req, GoalStatusEnum::Unknown, 0, "unknown goal"));
                }
            }
        }
        events
    }

    /// Publishes feedback for the executing goal.
    pub fn feedback(&mut self, feedback: &NavigateToPoseFeedback) {
        let Some(id) = self.executing().map(|g| g.info.goal_id) else {
            return;
        };
        let _ = each!(&self.nav, s => s.send_feedback(id, feedback.clone()));
        self.note_sent(&id, Some(feedback.current_pose.header.stamp.to_ns()), false);
    }

    /// The newest servo command waiting (rad), if any.
    pub fn take_servo_command(&mut self) -> Option<f64> {
        self.take_in();
        self.inbox.servo.take()
    }

    /// The newest `/cmd_vel` waiting, if any.
    pub fn take_cmd_vel(&mut self) -> Option<Twist> {
        self.take_in();
        self.inbox.cmd_vel.take()
    }

    /// Publishes `/clock`.
    pub fn publish_clock(&self, now_ns: i64) {
        let _ = self.clock.publish(Clock {
            clock: Time::from_ns(now_ns),
        });
    }

    /// Publishes `/odom`.
    pub fn publish_odom(&self, odom: Odometry) {
        let _ = self.odom.publish(odom);
    }

    /// Publishes `/tf`.
    pub fn publish_tf(&self, tf: TfMessage) {
        let _ = self.tf.publish(tf);
    }

    /// Publishes `/servo/state`.
    pub fn publish_servo_state(&self, state: JointState) {
        let _ = self.servo_state.publish(state);
    }

    /// Publishes one RGB-D frame: colour, aligned depth and camera info.
    pub fn publish_camera(
        &self,
        frame: &crate::camera::RgbdFrame,
        info: &crate::camera::CameraInfo,
    ) {
        self.camera.publish(frame, info);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_goal_id_is_sixteen_raw_bytes() {
        let id = GoalId::new_random();
        assert_eq!(to_cdr(&id), id.uuid.as_bytes().to_vec());
    }
}
