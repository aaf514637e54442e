//! The emulated Nav2 navigator, without DDS: plans a goal on the rover's ground-truth grid with
//! an inflation cost that keeps the path clear of obstacles where there is room ([`costmap`]),
//! tracks the path with a regulated pure-pursuit controller whose lookahead shortens until the
//! arc to it stays on free cells, turns to the goal heading, and aborts like Nav2 does when the
//! goal sits in an obstacle, cannot be reached, or the rover makes no progress after its
//! recoveries. Stepped by simulation time.
//!
//! [`costmap`]: super::costmap
//!
//! Error codes are Nav2's (Jazzy) planner and controller codes, which `bt_navigator` passes up as
//! the `NavigateToPose` result's `error_code`: `ComputePathToPose` 204 `GOAL_OUTSIDE_MAP`,
//! 205 `START_OCCUPIED`, 206 `GOAL_OCCUPIED`, 208 `NO_VALID_PATH`; `FollowPath` 105
//! `FAILED_TO_MAKE_PROGRESS`.

use nalgebra::Vector2;

use super::costmap::{CostField, CostParams, Costmap};
use crate::truth::NavGrid;
use crate::vehicle::rover::{MAX_SPEED_MPS, Twist};

/// Why a goal was aborted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum AbortReason {
    /// The goal lies outside the grid.
    #[error("the goal lies outside the map")]
    GoalOutsideMap,
    /// The rover stands where no path can start from.
    #[error("the start is occupied")]
    StartOccupied,
    /// The goal lies in an obstacle (or too close to one for the rover's footprint).
    #[error("the goal is occupied")]
    GoalOccupied,
    /// No path joins the rover to the goal.
    #[error("no valid path to the goal")]
    NoValidPath,
    /// The rover did not move enough for too long, even after its recoveries.
    #[error("failed to make progress")]
    NoProgress,
}

impl AbortReason {
    /// Nav2's error code for it.
    pub fn error_code(self) -> u16 {
        match self {
            Self::GoalOutsideMap => 204,
            Self::StartOccupied => 205,
            Self::GoalOccupied => 206,
            Self::NoValidPath => 208,
            Self::NoProgress => 105,
        }
    }
}

/// Tuning of the navigator (Nav2-like defaults).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavParams {
    /// Pure-pursuit lookahead distance.
    pub lookahead_m: f64,
    /// The shortest lookahead: where the arc to the lookahead point crosses a blocked cell, the
    /// lookahead shrinks towards this (Nav2's regulated pure pursuit checks its arc the same
    /// way).
    pub min_lookahead_m: f64,
    /// The planner's inflation cost.
    pub costs: CostParams,
    /// Cruise speed.
    pub speed_mps: f64,
    /// Largest yaw rate the controller asks for.
    pub max_yaw_rate_radps: f64,
    /// Heading error above which the rover turns in place first.
    pub rotate_first_rad: f64,
    /// Within this distance of the goal, the position counts as reached (Nav2's
    /// `xy_goal_tolerance` is 0.25 m).
    pub xy_tolerance_m: f64,
    /// Heading tolerance at the goal (Nav2's `yaw_goal_tolerance` is 0.25 rad).
    pub yaw_tolerance_rad: f64,
    /// The progress checker: the rover must move this far …
    pub progress_radius_m: f64,
    /// … within this time, or a recovery runs.
    pub progress_timeout_s: f64,
    /// Recoveries (back up, replan) before the goal is aborted.
    pub max_recoveries: u16,
    /// How long a recovery backs up.
    pub backup_s: f64,
}

impl Default for NavParams {
    fn default() -> Self {
        Self {
            lookahead_m: 0.4,
            min_lookahead_m: 0.15,
            costs: CostParams::default(),
            speed_mps: MAX_SPEED_MPS,
            max_yaw_rate_radps: 1.0,
            rotate_first_rad: 0.8,
            xy_tolerance_m: 0.15,
            yaw_tolerance_rad: 0.15,
            progress_radius_m: 0.25,
            progress_timeout_s: 10.0,
            max_recoveries: 3,
            backup_s: 1.5,
        }
    }
}

/// The rover's planar pose in the planning frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose2 {
    /// x, m.
    pub x: f64,
    /// y, m.
    pub y: f64,
    /// Heading, rad.
    pub yaw: f64,
}

impl Pose2 {
    fn xy(&self) -> Vector2<f64> {
        Vector2::new(self.x, self.y)
    }
}

/// Where a goal stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NavStatus {
    /// Driving (or turning, or recovering).
    Running,
    /// At the goal pose.
    Succeeded,
    /// Given up.
    Aborted(AbortReason),
    /// Cancelled by the client.
    Canceled,
}

/// What Nav2's `NavigateToPose` feedback reports, without the pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Progress {
    /// Since the goal started, s.
    pub navigation_time_s: f64,
    /// Remaining distance along the path, m.
    pub distance_remaining_m: f64,
    /// Remaining time at the current (or cruise) speed, s.
    pub estimated_time_remaining_s: f64,
    /// Recoveries run so far.
    pub number_of_recoveries: u16,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Follow,
    Rotate,
    Backup { until_s: f64 },
}

#[derive(Debug, Clone)]
struct Active {
    goal: Vector2<f64>,
    goal_yaw: Option<f64>,
    path: Vec<Vector2<f64>>,
    /// Index of the path segment the rover is on.
    segment: usize,
    started_s: f64,
    progress_at_s: f64,
    progress_from: Vector2<f64>,
    recoveries: u16,
    phase: Phase,
    speed_mps: f64,
}

/// The emulated Nav2: one goal at a time on one grid.
#[derive(Debug, Clone)]
pub struct Navigator {
    grid: NavGrid,
    costmap: Costmap,
    params: NavParams,
    active: Option<Active>,
    last: NavStatus,
}

fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let r = (a + std::f64::consts::PI).rem_euclid(t) - std::f64::consts::PI;
    if r <= -std::f64::consts::PI { r + t } else { r }
}

impl Navigator {
    /// A navigator planning on `grid` (the rover's ground-truth grid, in the planning frame).
    pub fn new(grid: NavGrid, params: NavParams) -> Self {
        Self {
            costmap: Costmap::new(grid.grid().clone(), params.costs),
            grid,
            params,
            active: None,
            last: NavStatus::Succeeded,
        }
    }

    /// The grid it plans on.
    pub fn grid(&self) -> &NavGrid {
        &self.grid
    }

    /// Its parameters.
    pub fn params(&self) -> &NavParams {
        &self.params
    }

    /// Whether a goal is being driven to.
    pub fn is_active(&self) -> bool {
        self.active.is_some()
    }

    /// The status of the current goal, or how the last one ended.
    pub fn status(&self) -> NavStatus {
        if self.active.is_some() {
            NavStatus::Running
        } else {
            self.last
        }
    }

    /// The planned path (empty without a goal).
    pub fn path(&self) -> Vec<[f64; 2]> {
        self.active
            .as_ref()
            .map(|a| a.path.iter().map(|p| [p.x, p.y]).collect())
            .unwrap_or_default()
    }

    fn plan(&self, from: [f64; 2], goal: [f64; 2]) -> Result<Vec<Vector2<f64>>, AbortReason> {
        let g = self.grid.grid();
        let (ix, iy) = g.cell_of(goal);
        if g.index(ix, iy).is_none() {
            return Err(AbortReason::GoalOutsideMap);
        }
        if !self.grid.is_navigable(goal) {
            return Err(AbortReason::GoalOccupied);
        }
        let field =
            CostField::new(&self.costmap, goal, g.cell_m()).ok_or(AbortReason::GoalOccupied)?;
        if g.nearest_free(from, self.grid.snap_m()).is_none() {
            return Err(AbortReason::StartOccupied);
        }
        let path = field
            .path_from(from)
            .or_else(|| escape(&field, from))
            .ok_or(AbortReason::NoValidPath)?;
        Ok(path.into_iter().map(Vector2::from).collect())
    }

    /// Starts a goal (replacing any current one): plans from `pose`. On an error the goal is
    /// aborted at once (Nav2 accepts every goal and aborts it when planning fails).
    pub fn start(
        &mut self,
        goal: [f64; 2],
        goal_yaw: Option<f64>,
        pose: &Pose2,
        now_s: f64,
    ) -> Result<(), AbortReason> {
        self.active = None;
        match self.plan([pose.x, pose.y], goal) {
            Ok(path) => {
                self.active = Some(Active {
                    goal: Vector2::from(goal),
                    goal_yaw,
                    path,
                    segment: 0,
                    started_s: now_s,
                    progress_at_s: now_s,
                    progress_from: pose.xy(),
                    recoveries: 0,
                    phase: Phase::Follow,
                    speed_mps: 0.0,
                });
                Ok(())
            }
            Err(e) => {
                self.last = NavStatus::Aborted(e);
                Err(e)
            }
        }
    }

    /// Cancels the current goal; the rover stops.
    pub fn cancel(&mut self) {
        if self.active.take().is_some() {
            self.last = NavStatus::Canceled;
        }
    }

    /// Progress of the current goal from `pose` at `now_s` (`None` without a goal).
    pub fn progress(&self, pose: &Pose2, now_s: f64) -> Option<Progress> {
        let a = self.active.as_ref()?;
        let remaining = remaining_length(&a.path, a.segment, pose.xy());
        let speed = if a.speed_mps > 0.05 {
            a.speed_mps
        } else {
            self.params.speed_mps
        };
        Some(Progress {
            navigation_time_s: now_s - a.started_s,
            distance_remaining_m: remaining,
            estimated_time_remaining_s: remaining / speed,
            number_of_recoveries: a.recoveries,
        })
    }

    /// One control step: the twist to drive with and the goal's status after it.
    pub fn step(&mut self, pose: &Pose2, now_s: f64) -> (Twist, NavStatus) {
        let p = self.params;
        let Some(a) = self.active.as_mut() else {
            return (Twist::default(), self.last);
        };
        let here = pose.xy();
        // The progress checker (turning at the goal does not need to move).
        if matches!(a.phase, Phase::Follow) {
            if (here - a.progress_from).norm() >= p.progress_radius_m {
                a.progress_from = here;
                a.progress_at_s = now_s;
            } else if now_s - a.progress_at_s > p.progress_timeout_s {
                if a.recoveries >= p.max_recoveries {
                    self.active = None;
                    self.last = NavStatus::Aborted(AbortReason::NoProgress);
                    return (Twist::default(), self.last);
                }
                a.recoveries += 1;
                a.phase = Phase::Backup {
                    until_s: now_s + p.backup_s,
                };
            }
        }
        match a.phase {
            Phase::Backup { until_s } => {
                if now_s < until_s {
                    return (
                        Twist {
                            linear_mps: -0.1,
                            angular_radps: 0.0,
                        },
                        NavStatus::Running,
                    );
                }
                // Replan from here.
                let goal = [a.goal.x, a.goal.y];
                let (goal_yaw, started, recoveries) = (a.goal_yaw, a.started_s, a.recoveries);
                if let Err(e) = self.start(goal, goal_yaw, pose, now_s) {
                    return (Twist::default(), NavStatus::Aborted(e));
                }
                if let Some(a) = self.active.as_mut() {
                    a.started_s = started;
                    a.recoveries = recoveries;
                }
                (Twist::default(), NavStatus::Running)
            }
            Phase::Rotate => {
                let err = a.goal_yaw.map_or(0.0, |y| wrap(y - pose.yaw));
                if err.abs() <= p.yaw_tolerance_rad {
                    self.active = None;
                    self.last = NavStatus::Succeeded;
                    return (Twist::default(), self.last);
                }
                let w = (1.5 * err).clamp(-p.max_yaw_rate_radps, p.max_yaw_rate_radps);
                let w = if w.abs() < 0.25 { 0.25 * w.signum() } else { w };
                (
                    Twist {
                        linear_mps: 0.0,
                        angular_radps: w,
                    },
                    NavStatus::Running,
                )
            }
            Phase::Follow => {
                let to_goal = (a.goal - here).norm();
                if to_goal <= p.xy_tolerance_m {
                    a.phase = Phase::Rotate;
                    a.speed_mps = 0.0;
                    return (Twist::default(), NavStatus::Running);
                }
                a.segment = closest_segment(&a.path, a.segment, here);
                let (target, alpha) = clear_lookahead(&self.grid, &a.path, a.segment, pose, &p);
                let d = target - here;
                if alpha.abs() > p.rotate_first_rad {
                    a.speed_mps = 0.0;
                    let w = (1.5 * alpha).clamp(-p.max_yaw_rate_radps, p.max_yaw_rate_radps);
                    return (
                        Twist {
                            linear_mps: 0.0,
                            angular_radps: w,
                        },
                        NavStatus::Running,
                    );
                }
                let l = d.norm().max(1e-3);
                let curvature = 2.0 * alpha.sin() / l;
                // Regulated: slow for sharp turns and near the goal.
                let mut v = p.speed_mps;
                if curvature.abs() > 1e-6 {
                    v = v.min(p.max_yaw_rate_radps / curvature.abs());
                }
                v = v.min((to_goal / 0.6).max(0.2) * p.speed_mps);
                let w = (v * curvature).clamp(-p.max_yaw_rate_radps, p.max_yaw_rate_radps);
                a.speed_mps = v;
                (
                    Twist {
                        linear_mps: v,
                        angular_radps: w,
                    },
                    NavStatus::Running,
                )
            }
        }
    }
}

/// The point on segment `a`–`b` closest to `p`, and its parameter in [0, 1].
fn project(a: Vector2<f64>, b: Vector2<f64>, p: Vector2<f64>) -> (Vector2<f64>, f64) {
    let ab = b - a;
    let len2 = ab.norm_squared();
    if len2 < 1e-12 {
        return (a, 0.0);
    }
    let t = ((p - a).dot(&ab) / len2).clamp(0.0, 1.0);
    (a + ab * t, t)
}

/// How far from the rover the planner looks for a start when no path starts where it stands (m).
const ESCAPE_M: f64 = 0.3;

/// A path from `from` when none starts there: the rover pushed against an obstacle stands in its
/// inflation margin, in a free cell cut off from the goal. Like Nav2's planners, which start
/// from a cell in the inflation layer, plan from the nearest point around it (rings of 5 cm to
/// [`ESCAPE_M`], 16 directions) that reaches the goal, the shortest way on at the nearest ring.
fn escape(field: &CostField<'_>, from: [f64; 2]) -> Option<Vec<[f64; 2]>> {
    const STEP_M: f64 = 0.05;
    let rings = (ESCAPE_M / STEP_M).round() as u32;
    (1..=rings).find_map(|ring| {
        let r = f64::from(ring) * STEP_M;
        (0..16)
            .filter_map(|k| {
                let a = f64::from(k) * std::f64::consts::TAU / 16.0;
                let p = [from[0] + r * a.cos(), from[1] + r * a.sin()];
                Some((field.cost_from(p)?, field.path_from(p)?))
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map(|(_, mut path)| {
                path.insert(0, from);
                path
            })
    })
}

/// The segment nearest `p` among the next few from `from` (the rover only moves forward along
/// the path).
fn closest_segment(path: &[Vector2<f64>], from: usize, p: Vector2<f64>) -> usize {
    let last = path.len().saturating_sub(2);
    let mut best = (from.min(last), f64::INFINITY);
    let mut walked = 0.0;
    for i in from.min(last)..=last {
        if i + 1 >= path.len() {
            break;
        }
        let (q, _) = project(path[i], path[i + 1], p);
        let d = (q - p).norm();
        if d < best.1 {
            best = (i, d);
        }
        walked += (path[i + 1] - path[i]).norm();
        if walked > 2.0 {
            break;
        }
    }
    best.0
}

/// The point `lookahead` along the path beyond the projection of `p` on `segment`.
fn lookahead_point(
    path: &[Vector2<f64>],
    segment: usize,
    p: Vector2<f64>,
    lookahead: f64,
) -> Vector2<f64> {
    let Some(&end) = path.last() else {
        return p;
    };
    if segment + 1 >= path.len() {
        return end;
    }
    let (mut at, _) = project(path[segment], path[segment + 1], p);
    let mut left = lookahead;
    for i in segment..path.len() - 1 {
        let next = path[i + 1];
        let seg = (next - at).norm();
        if seg >= left {
            return at + (next - at) * (left / seg.max(1e-12));
        }
        left -= seg;
        at = next;
    }
    end
}

/// The pure-pursuit target and its bearing from the rover's heading: the point `lookahead_m`
/// along the path, brought nearer (down to `min_lookahead_m`) while the arc the controller would
/// drive to it crosses a blocked cell of `grid`. Blocked cells the rover already stands in (it
/// may have been pushed into the margin) do not count until the arc has left them.
fn clear_lookahead(
    grid: &NavGrid,
    path: &[Vector2<f64>],
    segment: usize,
    pose: &Pose2,
    p: &NavParams,
) -> (Vector2<f64>, f64) {
    let here = pose.xy();
    let aim = |lookahead: f64| {
        let target = lookahead_point(path, segment, here, lookahead);
        let d = target - here;
        (target, wrap(d.y.atan2(d.x) - pose.yaw))
    };
    let mut lookahead = p.lookahead_m;
    loop {
        let (target, alpha) = aim(lookahead);
        // A turn in place comes first; the arc is checked once the rover faces the target.
        if lookahead <= p.min_lookahead_m
            || alpha.abs() > p.rotate_first_rad
            || arc_free(grid, pose, target, alpha)
        {
            return (target, alpha);
        }
        lookahead = (lookahead - 0.05).max(p.min_lookahead_m);
    }
}

/// Whether the circular arc from `pose` (tangent to its heading) to `target`, whose bearing is
/// `alpha`, stays on free cells, sampled every 2.5 cm; samples in a blocked run starting at the
/// rover are skipped.
fn arc_free(grid: &NavGrid, pose: &Pose2, target: Vector2<f64>, alpha: f64) -> bool {
    let chord = (target - pose.xy()).norm();
    if chord < 1e-6 {
        return true;
    }
    // Central angle 2α, radius chord / (2 sin α); straight when α is 0.
    let (length, curvature) = if alpha.abs() < 1e-6 {
        (chord, 0.0)
    } else {
        (chord * alpha / alpha.sin(), 2.0 * alpha.sin() / chord)
    };
    let n = (length / 0.025).ceil().max(1.0) as usize;
    let g = grid.grid();
    let mut leaving = !g.free_at([pose.x, pose.y]);
    (1..=n).all(|k| {
        let s = length * k as f64 / n as f64;
        let at = if curvature == 0.0 {
            [pose.x + s * pose.yaw.cos(), pose.y + s * pose.yaw.sin()]
        } else {
            let yaw = pose.yaw + curvature * s;
            [
                pose.x + (yaw.sin() - pose.yaw.sin()) / curvature,
                pose.y - (yaw.cos() - pose.yaw.cos()) / curvature,
            ]
        };
        let free = g.free_at(at);
        leaving &= !free;
        free || leaving
    })
}

/// The path length left from the projection of `p` on `segment` to the end.
fn remaining_length(path: &[Vector2<f64>], segment: usize, p: Vector2<f64>) -> f64 {
    if path.len() < 2 || segment + 1 >= path.len() {
        return path.last().map_or(0.0, |e| (e - p).norm());
    }
    let (at, _) = project(path[segment], path[segment + 1], p);
    let mut total = (path[segment + 1] - at).norm();
    for w in path[segment + 1..].windows(2) {
        total += (w[1] - w[0]).norm();
    }
    total
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::truth::Vehicle;
    use crate::world::generate_house;

    /// A unicycle integrating twists exactly (the navigator's logic without physics).
    fn drive(pose: &mut Pose2, twist: Twist, dt: f64) {
        pose.yaw = wrap(pose.yaw + twist.angular_radps * dt);
        pose.x += twist.linear_mps * pose.yaw.cos() * dt;
        pose.y += twist.linear_mps * pose.yaw.sin() * dt;
    }

    fn house() -> (NavGrid, [f64; 2], [f64; 2]) {
        let scene = generate_house(3);
        let grid = NavGrid::new(&scene, Vehicle::Rover);
        let start = grid.navigable_point_in(&scene.rooms[0].interior).unwrap();
        let field = grid.distance_field(start).unwrap();
        // The room farthest (by path) from the start that is reachable.
        let goal = scene
            .rooms
            .iter()
            .filter_map(|r| field.reachable_point_in(&r.interior))
            .max_by(|a, b| {
                field
                    .distance_from(*a)
                    .unwrap()
                    .total_cmp(&field.distance_from(*b).unwrap())
            })
            .unwrap();
        (grid, start, goal)
    }

    #[test]
    fn it_drives_a_geodesic_path_to_another_room_and_turns_to_the_goal_heading() {
        let (grid, start, goal) = house();
        let geodesic = grid.geodesic_distance(start, goal).unwrap();
        assert!(geodesic > 3.0, "{geodesic}");
        let mut nav = Navigator::new(grid.clone(), NavParams::default());
        let mut pose = Pose2 {
            x: start[0],
            y: start[1],
            yaw: 0.0,
        };
        nav.start(goal, Some(1.0), &pose, 0.0).unwrap();
        let first = nav.progress(&pose, 0.0).unwrap();
        // The planned path keeps clear of obstacles, so it is a little longer than the geodesic.
        assert!(
            first.distance_remaining_m > geodesic - 0.05
                && first.distance_remaining_m < geodesic * 1.1 + 0.2,
            "{first:?} vs {geodesic}"
        );
        let dt = 0.02;
        let mut t = 0.0;
        let mut travelled = 0.0;
        let status = loop {
            let (twist, status) = nav.step(&pose, t);
            if status != NavStatus::Running {
                break status;
            }
            let before = pose;
            drive(&mut pose, twist, dt);
            travelled += (pose.xy() - before.xy()).norm();
            assert!(
                grid.grid().nearest_free([pose.x, pose.y], 0.1).is_some(),
                "left the navigable area at {pose:?}"
            );
            t += dt;
            assert!(t < 300.0, "never arrived: {pose:?}");
        };
        assert_eq!(status, NavStatus::Succeeded);
        assert!((pose.xy() - Vector2::from(goal)).norm() <= 0.15, "{pose:?}");
        assert!(wrap(pose.yaw - 1.0).abs() <= 0.15, "{pose:?}");
        assert!(
            travelled < geodesic * 1.15 + 0.5,
            "{travelled} vs {geodesic}"
        );
        assert!(t > geodesic / MAX_SPEED_MPS, "faster than the top speed");
    }

    #[test]
    fn a_goal_in_a_wall_or_outside_the_map_aborts_with_nav2_codes() {
        let scene = generate_house(3);
        let grid = NavGrid::new(&scene, Vehicle::Rover);
        let start = grid.navigable_point_in(&scene.rooms[0].interior).unwrap();
        let pose = Pose2 {
            x: start[0],
            y: start[1],
            yaw: 0.0,
        };
        let mut nav = Navigator::new(grid, NavParams::default());
        // On the outer wall line of the first room.
        let r = scene.rooms[0].rect;
        let wall = [r.min[0], r.min[1] + 0.3];
        assert_eq!(
            nav.start(wall, None, &pose, 0.0),
            Err(AbortReason::GoalOccupied)
        );
        assert_eq!(nav.status(), NavStatus::Aborted(AbortReason::GoalOccupied));
        assert_eq!(AbortReason::GoalOccupied.error_code(), 206);
        assert_eq!(
            nav.start([1e4, 1e4], None, &pose, 0.0),
            Err(AbortReason::GoalOutsideMap)
        );
        assert!(!nav.is_active());
    }

    /// Benchmark episode 1101: the rover, pushed against the bathroom's furniture, stands in a
    /// free cell the planner's field does not reach. Nav2 plans out of the inflation layer.
    #[test]
    fn a_rover_standing_where_no_path_starts_plans_out_of_it() {
        let scene = generate_house(11);
        let grid = NavGrid::new(&scene, Vehicle::Rover);
        let at = [4.652_539, 1.974_749];
        let goal = [4.281_042, 3.916_201];
        let g = grid.grid();
        let costmap = Costmap::new(g.clone(), CostParams::default());
        let field = CostField::new(&costmap, goal, g.cell_m()).unwrap();
        assert!(field.path_from(at).is_none(), "no path starts there");
        let mut nav = Navigator::new(grid, NavParams::default());
        let pose = Pose2 {
            x: at[0],
            y: at[1],
            yaw: -3.05,
        };
        nav.start(goal, None, &pose, 0.0).unwrap();
        let path = nav.path();
        assert_eq!(path[0], at);
        assert!(
            (Vector2::from(path[1]) - Vector2::from(at)).norm() <= ESCAPE_M + 1e-9,
            "{path:?}"
        );
    }

    /// Round a corner the arc to the 0.4 m lookahead point cuts through the obstacle; the
    /// lookahead shortens until the arc stays on free cells.
    #[test]
    fn the_lookahead_shortens_until_its_arc_misses_the_corner() {
        use crate::truth::Grid;
        use crate::world::{Footprint, Rect};
        let mut g = Grid::new(
            Rect {
                min: [0.0, 0.0],
                max: [3.0, 3.0],
            },
            0.05,
            true,
        );
        g.block(
            &Footprint::Rect(Rect {
                min: [1.0, 1.0],
                max: [2.0, 2.0],
            }),
            0.0,
        );
        let grid = NavGrid::from_grid(Vehicle::Rover.profile(), g);
        // Along the block's south side, then north past its east side.
        let path = [
            Vector2::new(0.5, 0.95),
            Vector2::new(2.05, 0.95),
            Vector2::new(2.05, 2.5),
        ];
        let pose = Pose2 {
            x: 1.8,
            y: 0.95,
            yaw: 0.0,
        };
        let p = NavParams::default();
        let far = lookahead_point(&path, 0, pose.xy(), p.lookahead_m);
        let far_alpha = wrap((far - pose.xy()).y.atan2((far - pose.xy()).x));
        assert!(!arc_free(&grid, &pose, far, far_alpha), "{far}");
        let (target, alpha) = clear_lookahead(&grid, &path, 0, &pose, &p);
        assert!(arc_free(&grid, &pose, target, alpha));
        let along = (target - pose.xy()).norm();
        assert!(
            along < 0.4 && along >= p.min_lookahead_m,
            "{target} at {along}"
        );
        // Still a point of the path beyond the corner's approach.
        assert!(target.x > 1.95, "{target}");
    }

    #[test]
    fn a_stuck_rover_recovers_then_aborts_and_cancel_stops() {
        let (grid, start, goal) = house();
        let params = NavParams::default();
        let mut nav = Navigator::new(grid, params);
        let pose = Pose2 {
            x: start[0],
            y: start[1],
            yaw: 0.0,
        };
        nav.start(goal, None, &pose, 0.0).unwrap();
        // The rover never moves.
        let mut t = 0.0;
        let mut backed_up = false;
        let status = loop {
            let (twist, status) = nav.step(&pose, t);
            backed_up |= twist.linear_mps < 0.0;
            if status != NavStatus::Running {
                break status;
            }
            t += 0.05;
            assert!(t < 200.0);
        };
        assert!(backed_up);
        assert_eq!(status, NavStatus::Aborted(AbortReason::NoProgress));
        let expected = f64::from(params.max_recoveries + 1) * params.progress_timeout_s;
        assert!(t > expected && t < expected + 10.0, "{t}");
        // Cancel.
        nav.start(goal, None, &pose, t).unwrap();
        let (twist, _) = nav.step(&pose, t + 0.05);
        assert!(twist.linear_mps != 0.0 || twist.angular_radps != 0.0);
        nav.cancel();
        assert_eq!(nav.status(), NavStatus::Canceled);
        assert_eq!(
            nav.step(&pose, t + 0.1),
            (Twist::default(), NavStatus::Canceled)
        );
    }
}
