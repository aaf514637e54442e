//! The oracle brain: **privileged, simulation only**. It knows the episode's reference path and
//! goal (which no real robot has) and answers every request as a perfect model would, as JSON
//! text that goes through the same parsers, decoding and validation as a model's answer. It
//! exercises everything but the model, and its success rate is the ceiling the pipeline allows.
//!
//! - Step / Rollouts: the point `lookahead_m` ahead along the reference path from the point of
//!   the path nearest to the robot ([`super::StepContext::position`]), as a BEV move
//!   ([`crate::render::bev::BevTransform::world_to_uv`]); `stop` within `stop_radius_m` of the
//!   goal with at most that much of the path left from its point nearest to the robot (a goal
//!   behind a wall is near as the crow flies, not along the path: the success radius is
//!   geodesic).
//! - A robot that has not moved since the last move (the move failed: Nav2 found the point
//!   occupied, the way blocked) gets a point half as far ahead each time, and after
//!   [`STUCK_STOP`] such steps a stop: a perfect model does not send the same failing move
//!   forty times.
//! - Checklist: one item. Propose: that move as the only candidate.

use std::sync::{Mutex, PoisonError};
use std::time::Duration;

use serde_json::json;

use super::{Brain, BrainError, BrainFuture, ChatReply, ChatRequest, Purpose, Usage};

/// The oracle (privileged: reads the reference path; simulation only).
#[derive(Debug)]
pub struct OracleBrain {
    path: Vec<[f64; 3]>,
    goal: [f64; 3],
    lookahead_m: f64,
    stop_radius_m: f64,
    /// The last step's move: from where, and how many steps in a row the robot had not moved.
    last: Mutex<Option<LastMove>>,
}

#[derive(Debug, Clone, Copy)]
struct LastMove {
    from: [f64; 3],
    stuck: u32,
}

/// A robot within this of where it was at the last move has not moved (m).
const STUCK_M: f64 = 0.15;

/// After this many steps in a row without moving, the oracle stops.
pub const STUCK_STOP: u32 = 4;

impl OracleBrain {
    /// An oracle following `reference_path` (world metres) to `goal`; the goal is appended to the
    /// path when it is not its last point.
    pub fn new(
        reference_path: &[[f64; 3]],
        goal: [f64; 3],
        lookahead_m: f64,
        stop_radius_m: f64,
    ) -> Self {
        let mut path = reference_path.to_vec();
        if path.last().is_none_or(|p| dist2(*p, goal) > 1e-6) {
            path.push(goal);
        }
        Self {
            path,
            goal,
            lookahead_m,
            stop_radius_m,
            last: Mutex::new(None),
        }
    }

    /// How many steps in a row (this one included) the robot has not moved since the move
    /// before, counted at the first answer of each step (`first`), and noted for the next.
    fn stuck(&self, position: [f64; 3], first: bool) -> u32 {
        let mut last = self.last.lock().unwrap_or_else(PoisonError::into_inner);
        let stuck = match *last {
            Some(l) if !first => return l.stuck,
            Some(l) if dist2(l.from, position) < STUCK_M => l.stuck + 1,
            _ => 0,
        };
        *last = Some(LastMove {
            from: position,
            stuck,
        });
        stuck
    }

    /// The point it aims at from `position` (world x, y), or `None` for stop.
    pub fn target(&self, position: [f64; 3]) -> Option<[f64; 2]> {
        self.target_within(position, self.lookahead_m)
    }

    /// [`OracleBrain::target`] with another lookahead.
    fn target_within(&self, position: [f64; 3], lookahead_m: f64) -> Option<[f64; 2]> {
        // The nearest point of the path: segment index and arc length there.
        let mut best = (f64::INFINITY, 0.0);
        let mut s0 = 0.0;
        let segs: Vec<([f64; 3], [f64; 3], f64)> = self
            .path
            .windows(2)
            .map(|w| (w[0], w[1], dist2(w[0], w[1])))
            .collect();
        let near_goal = dist2(position, self.goal) <= self.stop_radius_m;
        if segs.is_empty() {
            return (!near_goal).then_some([self.goal[0], self.goal[1]]);
        }
        for &(a, b, len) in &segs {
            let t = if len > 1e-9 {
                (((position[0] - a[0]) * (b[0] - a[0]) + (position[1] - a[1]) * (b[1] - a[1]))
                    / (len * len))
                    .clamp(0.0, 1.0)
            } else {
                0.0
            };
            let q = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), 0.0];
            let d = dist2(position, q);
            if d < best.0 - 1e-9 {
                best = (d, s0 + t * len);
            }
            s0 += len;
        }
        if near_goal && s0 - best.1 <= self.stop_radius_m {
            return None;
        }
        // Walk `lookahead` further along the path, less what it takes to get back onto it.
        let ahead = (lookahead_m - best.0).max(0.0);
        let mut s = best.1 + ahead;
        for &(a, b, len) in &segs {
            if s <= len {
                let t = if len > 1e-9 { s / len } else { 0.0 };
                let q = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
                if ahead > 0.0 {
                    return Some(q);
                }
                // Far from the path: head straight for its nearest point, at most lookahead.
                return Some(clamp_towards(position, q, lookahead_m));
            }
            s -= len;
        }
        Some(clamp_towards(
            position,
            [self.goal[0], self.goal[1]],
            lookahead_m,
        ))
    }

    fn answer(&self, request: &ChatRequest) -> Result<String, BrainError> {
        if request.purpose == Purpose::Checklist {
            return Ok(
                json!({"checklist": ["Follow the instruction to its goal and stop there"]})
                    .to_string(),
            );
        }
        let ctx = request.context.ok_or_else(|| {
            BrainError::Unavailable("the oracle needs the step's context (position, BEV)".into())
        })?;
        let checklist =
            json!([{"done": false, "item": "Follow the instruction to its goal and stop there"}]);
        // Each earlier answer in the conversation was refused (the episode sends the error back):
        // aim half as far per refusal, since a far point is the likeliest to be unobserved.
        let refusals = request
            .messages
            .iter()
            .filter(|m| m.role == super::Role::Assistant)
            .count();
        // A robot that has not moved since the last step's move: that move failed.
        let stuck = if request.purpose == Purpose::Propose {
            0
        } else {
            self.stuck(ctx.position, refusals == 0)
        };
        let halvings = (u32::try_from(refusals).unwrap_or(u32::MAX))
            .saturating_add(stuck)
            .min(4);
        let lookahead_m = self.lookahead_m / f64::from(1u32 << halvings);
        let target = if stuck >= STUCK_STOP {
            None
        } else {
            self.target_within(ctx.position, lookahead_m)
        };
        let Some(target) = target else {
            let done = json!([{"done": true, "item": "Follow the instruction to its goal and stop there"}]);
            // The same shape ends a proposal and a step.
            return Ok(json!({
                "reasoning": "The goal is within reach: stop.",
                "checklist": done,
                "action": {"kind": "stop"},
            })
            .to_string());
        };
        let [x, y] = inside_bev(&ctx, target);
        let [u, v] = ctx.bev.world_to_uv(x, y);
        let (u, v) = (u.round().clamp(0.0, 1000.0), v.round().clamp(0.0, 1000.0));
        let reasoning = format!(
            "The reference path continues towards ({x:.2}, {y:.2}) m in the world; that is \
             (u={u:.0}, v={v:.0}) in the bird's-eye view."
        );
        Ok(match request.purpose {
            Purpose::Propose => json!({
                "reasoning": reasoning,
                "checklist": checklist,
                "candidates": [{"view": "bev", "u": u, "v": v, "why": "along the reference path"}],
            }),
            _ => json!({
                "reasoning": reasoning,
                "checklist": checklist,
                "action": {"kind": "move", "view": "bev", "u": u, "v": v},
            }),
        }
        .to_string())
    }
}

/// Margin kept from the BEV's edge, in grid units: the edge is where the map ends.
const BEV_MARGIN: f64 = 30.0;

/// `target`, pulled back towards the robot until it lies inside the BEV (with a margin): a point
/// off the image cannot be named, and clamping it to the border would name another place.
fn inside_bev(ctx: &super::StepContext, target: [f64; 2]) -> [f64; 2] {
    let inside = |p: [f64; 2]| {
        let [u, v] = ctx.bev.world_to_uv(p[0], p[1]);
        (BEV_MARGIN..=1000.0 - BEV_MARGIN).contains(&u)
            && (BEV_MARGIN..=1000.0 - BEV_MARGIN).contains(&v)
    };
    if inside(target) {
        return target;
    }
    let from = [ctx.position[0], ctx.position[1]];
    let at = |t: f64| {
        [
            from[0] + t * (target[0] - from[0]),
            from[1] + t * (target[1] - from[1]),
        ]
    };
    // The robot is inside its own map; bisect for the farthest inside point on the way.
    let (mut lo, mut hi) = (0.0, 1.0);
    for _ in 0..30 {
        let mid = 0.5 * (lo + hi);
        if inside(at(mid)) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    at(lo)
}

fn dist2(a: [f64; 3], b: [f64; 3]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

fn clamp_towards(from: [f64; 3], to: [f64; 2], max_m: f64) -> [f64; 2] {
    let (dx, dy) = (to[0] - from[0], to[1] - from[1]);
    let d = dx.hypot(dy);
    if d <= max_m || d < 1e-9 {
        to
    } else {
        [from[0] + dx * max_m / d, from[1] + dy * max_m / d]
    }
}

impl Brain for OracleBrain {
    fn name(&self) -> String {
        "oracle (privileged)".to_owned()
    }

    fn complete<'a>(&'a self, request: &'a ChatRequest) -> BrainFuture<'a> {
        Box::pin(async move {
            let text = self.answer(request)?;
            Ok(ChatReply {
                text,
                model: self.name(),
                usage: Usage::default(),
                latency: Duration::ZERO,
                attempts: 1,
            })
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::answer::{
        Action, ViewRef, parse_checklist_answer, parse_proposal, parse_step_answer,
    };
    use crate::brain::{Message, Role, StepContext};
    use crate::render::bev::BevTransform;

    fn bev() -> BevTransform {
        BevTransform {
            x_min_m: 0.0,
            y_max_m: 10.0,
            side_m: 10.0,
            side_px: 1000,
            left_px: 0,
            top_px: 0,
        }
    }

    fn request(purpose: Purpose, position: [f64; 3]) -> ChatRequest {
        ChatRequest {
            robot_id: String::new(),
            purpose,
            messages: vec![Message::text(Role::User, "go")],
            schema: None,
            context: Some(StepContext {
                position,
                yaw_rad: 0.0,
                bev: bev(),
            }),
        }
    }

    fn move_uv(text: &str) -> (f64, f64) {
        match parse_step_answer(text).unwrap().action {
            Action::Move(m) => (m.u, m.v),
            other @ Action::Stop => panic!("not a move: {other:?}"),
        }
    }

    #[test]
    fn keeps_the_target_inside_the_bev_and_aims_shorter_after_each_refusal() {
        // A path leaving the 10 m BEV to the right: the target is pulled back inside it, on the
        // way from the robot (not clamped onto the border somewhere else).
        let o = OracleBrain::new(
            &[[5.0, 5.0, 0.0], [30.0, 5.0, 0.0]],
            [30.0, 5.0, 0.0],
            8.0,
            1.0,
        );
        let mut req = request(Purpose::Step, [5.0, 5.0, 0.0]);
        let (u, v) = move_uv(&o.answer(&req).unwrap());
        assert!((960.0..=970.0).contains(&u), "u {u}");
        assert!((v - 500.0).abs() < 1.0, "v {v}");

        // After a refused answer it aims half as far: 4 m ahead → u 900.
        let o = OracleBrain::new(
            &[[1.0, 5.0, 0.0], [9.0, 5.0, 0.0]],
            [9.0, 5.0, 0.0],
            4.0,
            0.5,
        );
        req = request(Purpose::Step, [1.0, 5.0, 0.0]);
        assert_eq!(move_uv(&o.answer(&req).unwrap()).0, 500.0);
        req.messages.push(Message::text(Role::Assistant, "{}"));
        req.messages
            .push(Message::text(Role::User, "that point is unobserved"));
        assert_eq!(move_uv(&o.answer(&req).unwrap()).0, 300.0);
    }

    #[test]
    fn a_robot_that_does_not_move_gets_shorter_moves_then_a_stop() {
        let o = OracleBrain::new(
            &[[1.0, 5.0, 0.0], [9.0, 5.0, 0.0]],
            [9.0, 5.0, 0.0],
            4.0,
            0.5,
        );
        let req = request(Purpose::Step, [1.0, 5.0, 0.0]);
        // 4 m, then (the move failed: still there) 2 m, 1 m, 0.5 m ahead, then stop.
        for u in [500.0, 300.0, 200.0, 150.0] {
            assert_eq!(move_uv(&o.answer(&req).unwrap()).0, u);
        }
        let stop = parse_step_answer(&o.answer(&req).unwrap()).unwrap();
        assert_eq!(stop.action, Action::Stop);
        // Once it moves, full length again.
        let o = OracleBrain::new(
            &[[1.0, 5.0, 0.0], [9.0, 5.0, 0.0]],
            [9.0, 5.0, 0.0],
            4.0,
            0.5,
        );
        assert_eq!(move_uv(&o.answer(&req).unwrap()).0, 500.0);
        assert_eq!(move_uv(&o.answer(&req).unwrap()).0, 300.0);
        let moved = request(Purpose::Step, [2.0, 5.0, 0.0]);
        assert_eq!(move_uv(&o.answer(&moved).unwrap()).0, 600.0);
    }

    #[test]
    fn aims_ahead_along_the_path_and_stops_at_the_goal() {
        let o = OracleBrain::new(
            &[[1.0, 1.0, 0.0], [6.0, 1.0, 0.0]],
            [6.0, 5.0, 0.0],
            2.0,
            1.0,
        );
        let t = o.target([1.0, 1.2, 0.0]).unwrap();
        assert!(
            (t[0] - 2.8).abs() < 1e-6 && (t[1] - 1.0).abs() < 1e-6,
            "{t:?}"
        );
        // Around the corner.
        let t = o.target([5.5, 1.0, 0.0]).unwrap();
        assert!(
            (t[0] - 6.0).abs() < 1e-6 && (t[1] - 2.5).abs() < 1e-6,
            "{t:?}"
        );
        assert_eq!(o.target([6.0, 4.2, 0.0]), None);
        // Far off the path: straight towards it, no further than the lookahead.
        let t = o.target([1.0, 8.0, 0.0]).unwrap();
        assert!(
            dist2([1.0, 8.0, 0.0], [t[0], t[1], 0.0]) <= 2.0 + 1e-9,
            "{t:?}"
        );
        assert!(t[1] < 8.0);
    }

    /// Episode 501 stopped at its start: the goal was 1.7 m away through a wall, 5.9 m along
    /// the path. Near the goal counts only with the path's end near too.
    #[test]
    fn does_not_stop_beside_a_goal_behind_a_wall() {
        // Out of the room eastwards, along the corridor and back west to a goal just north of
        // the start (behind the wall between them).
        let o = OracleBrain::new(
            &[
                [0.0, 0.0, 0.0],
                [3.0, 0.0, 0.0],
                [3.0, 1.5, 0.0],
                [0.0, 1.5, 0.0],
            ],
            [0.0, 1.5, 0.0],
            2.0,
            1.6,
        );
        let t = o
            .target([0.0, 0.0, 0.0])
            .expect("a move, not stop, at the start");
        assert!(t[0] > 1.9 && t[1].abs() < 1e-9, "along the path: {t:?}");
        assert_eq!(o.target([0.5, 1.5, 0.0]), None, "at the path's end");
    }

    #[tokio::test]
    async fn answers_parse_with_the_same_parsers() {
        let o = OracleBrain::new(&[[1.0, 1.0, 0.0]], [6.0, 1.0, 0.0], 2.0, 1.0);
        let r = o
            .complete(&request(Purpose::Step, [1.0, 1.0, 0.0]))
            .await
            .unwrap();
        let a = parse_step_answer(&r.text).unwrap();
        let Action::Move(m) = a.action else {
            panic!("a move")
        };
        assert_eq!(m.view, ViewRef::Bev);
        let [x, y] = bev().uv_to_world(m.u, m.v);
        assert!((x - 3.0).abs() < 0.02 && (y - 1.0).abs() < 0.02, "{x} {y}");
        let r = o
            .complete(&request(Purpose::Step, [5.5, 1.0, 0.0]))
            .await
            .unwrap();
        assert_eq!(parse_step_answer(&r.text).unwrap().action, Action::Stop);
        let r = o
            .complete(&request(Purpose::Propose, [1.0, 1.0, 0.0]))
            .await
            .unwrap();
        assert_eq!(parse_proposal(&r.text, 3).unwrap().candidates.len(), 1);
        let mut c = request(Purpose::Checklist, [0.0; 3]);
        c.context = None;
        let r = o.complete(&c).await.unwrap();
        assert_eq!(parse_checklist_answer(&r.text).unwrap().len(), 1);
        let mut s = request(Purpose::Step, [0.0; 3]);
        s.context = None;
        assert!(matches!(
            o.complete(&s).await,
            Err(BrainError::Unavailable(_))
        ));
    }
}
