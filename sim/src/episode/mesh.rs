//! VLN episodes on a mesh scene ([`crate::world::mesh_scene`]): a start and a goal on the
//! vehicle's navigability grid, the geodesic shortest path between them as the reference, and an
//! instruction phrased from what the scene's sidecar (`FILE.gta.json`) says about it.
//!
//! What an instruction can name depends on the annotations:
//! - objects (`objects`: label, colour, position): the goal is the reachable cell nearest the
//!   object (within [`OBJECT_NEAR_M`] of its position), and the instruction names the object by
//!   its colour and label, and its room when the rooms are annotated ("Go to the red box in the
//!   east room and stop next to it.");
//! - rooms only (`rooms`: named polygons): the goal is the navigable point nearest the middle of
//!   another room, and the instruction names the start and goal rooms ("Leave the west room and
//!   go into the east room.");
//! - neither (a bare scan): the instruction can name no place; it describes the route itself
//!   from the reference path: the turns (left, right, around; from the start heading) and the
//!   distances between them, rounded to half a metre ("Turn left and go forward about 2.5 m,
//!   then turn right and go forward about 3 m, and stop.").
//!
//! Nothing else is known about a mesh scene: instructions never name doorways, furniture that is
//! not annotated, colours of walls, or landmarks passed on the way, as the procedural houses'
//! instructions do ([`super::instruction`]). Episodes carry `info.gta` with the vehicle, a group
//! (single-room, multi-room or long-horizon by the annotated rooms the path runs through and its
//! length; single-room or long-horizon by length alone without rooms), the rooms along the path,
//! the goal's room and object, and no planned steps.

use super::EpisodeId;
use super::generate::{
    DRONE_HEIGHT_M, EPISODE_GENERATOR_VERSION, EpisodeSpec, Group, GtaInfo, LONG_HORIZON_M,
    LONG_HORIZON_ROOMS, MIN_GEODESIC_M, SUCCESS_RADIUS_M,
};
use crate::rng::Rng;
use crate::truth::{NavGrid, Vehicle};
use crate::world::mesh_scene::{MeshScene, SidecarObject, polygon_contains};

/// How far from an annotated object's position its goal cell may be.
pub const OBJECT_NEAR_M: f64 = 1.0;
/// Tries per episode before giving up on it.
const MAX_ATTEMPTS: usize = 60;
/// Route segments shorter than this are folded into their neighbours in route instructions.
const MIN_SEGMENT_M: f64 = 0.4;
/// A bend smaller than this is "straight on" in route instructions.
const TURN_DEG: f64 = 30.0;

/// How episodes of a mesh scene are generated.
#[derive(Debug, Clone, PartialEq)]
pub struct MeshEpisodeParams {
    /// How many episodes (fewer come back when the scene has too few distinct ones).
    pub count: usize,
    /// Whose grid the paths are on.
    pub vehicle: Vehicle,
    /// The id of the first episode; the others follow.
    pub first_id: u64,
    /// The seed of the episodes.
    pub seed: u64,
}

/// Rounds to 0.1 mm (as the generator's files).
fn round_m(x: f64) -> f64 {
    let r = (x * 10_000.0).round() / 10_000.0;
    if r == 0.0 { 0.0 } else { r }
}

/// What an episode heads for.
enum Target<'s> {
    Object(&'s SidecarObject),
    Room(usize),
    Point,
}

/// A random navigable cell of the grid.
fn random_cell(scene: &MeshScene, grid: &NavGrid, rng: &mut Rng) -> Option<[f64; 2]> {
    let b = scene.bounds;
    let p = [rng.range(b.min[0], b.max[0]), rng.range(b.min[1], b.max[1])];
    let (index, _) = grid.grid().nearest_free(p, 0.5)?;
    Some(grid.grid().centre_of_index(index).map(round_m))
}

/// The reachable cell nearest `p` within `max_m`, inside `keep`.
fn nearest_reachable(
    grid: &NavGrid,
    from_start: &crate::truth::DistanceField<'_>,
    p: [f64; 2],
    max_m: f64,
    keep: &dyn Fn([f64; 2]) -> bool,
) -> Option<[f64; 2]> {
    let g = grid.grid();
    let (x0, y0) = g.cell_of([p[0] - max_m, p[1] - max_m]);
    let (x1, y1) = g.cell_of([p[0] + max_m, p[1] + max_m]);
    let mut best: Option<([f64; 2], f64)> = None;
    for iy in y0..=y1 {
        for ix in x0..=x1 {
            if !g.is_free(ix, iy) {
                continue;
            }
            let c = g.centre(ix, iy);
            let d = (c[0] - p[0]).hypot(c[1] - p[1]);
            if d > max_m || best.is_some_and(|(_, bd)| d >= bd) || !keep(c) {
                continue;
            }
            if from_start.distance_from(c).is_some() {
                best = Some((c, d));
            }
        }
    }
    best.map(|(c, _)| c.map(round_m))
}

/// The annotated rooms a path runs through, in order (a room entered again counts again).
fn rooms_along(scene: &MeshScene, path: &[[f64; 2]]) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for w in path.windows(2) {
        let d = (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
        let n = (d / 0.1).ceil().max(1.0) as usize;
        for k in 0..=n {
            let t = k as f64 / n as f64;
            let p = [
                w[0][0] + t * (w[1][0] - w[0][0]),
                w[0][1] + t * (w[1][1] - w[0][1]),
            ];
            if let Some(room) = scene.room_at(p)
                && out.last() != Some(&room.name)
            {
                out.push(room.name.clone());
            }
        }
    }
    out
}

/// "left", "right", "around" or `None` (straight on) for a heading change.
fn turn_word(from_rad: f64, to_rad: f64) -> Option<&'static str> {
    let d = (to_rad - from_rad + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
        - std::f64::consts::PI;
    let deg = d.to_degrees();
    if deg.abs() < TURN_DEG {
        None
    } else if deg.abs() > 150.0 {
        Some("around")
    } else if deg > 0.0 {
        Some("left")
    } else {
        Some("right")
    }
}

/// Metres rounded to half a metre, at least 0.5, as words ("2.5 m", "3 m").
fn metres(d: f64) -> String {
    let r = ((d * 2.0).round() / 2.0).max(0.5);
    if (r - r.round()).abs() < 1e-9 {
        format!("{} m", r.round() as i64)
    } else {
        format!("{r:.1} m")
    }
}

/// The route of `path` in words: turns and distances from the start heading.
pub fn route_instruction(path: &[[f64; 2]], start_yaw_rad: f64, rng: &mut Rng) -> String {
    // Merge short and nearly straight segments into legs of (heading, length).
    let mut legs: Vec<(f64, f64)> = Vec::new();
    for w in path.windows(2) {
        let (dx, dy) = (w[1][0] - w[0][0], w[1][1] - w[0][1]);
        let len = dx.hypot(dy);
        if len < 1e-9 {
            continue;
        }
        let heading = dy.atan2(dx);
        match legs.last_mut() {
            Some((h, l)) if turn_word(*h, heading).is_none() || len < MIN_SEGMENT_M => {
                // Keep the longer part's heading.
                if len > *l {
                    *h = heading;
                }
                *l += len;
            }
            _ => legs.push((heading, len)),
        }
    }
    let forward = ["go forward", "walk straight", "continue"];
    let stops = ["and stop.", "and stop there.", "and wait there."];
    let mut parts = Vec::new();
    let mut heading = start_yaw_rad;
    for (k, &(h, l)) in legs.iter().enumerate() {
        let go = if k == 0 {
            "go forward"
        } else {
            rng.pick(&forward).copied().unwrap_or("go forward")
        };
        let text = match turn_word(heading, h) {
            Some("around") => format!("turn around and {go} about {}", metres(l)),
            Some(side) => format!("turn {side} and {go} about {}", metres(l)),
            None => format!("{go} about {}", metres(l)),
        };
        parts.push(text);
        heading = h;
    }
    let mut out = String::new();
    for (k, p) in parts.iter().enumerate() {
        if k == 0 {
            let mut c = p.chars();
            if let Some(first) = c.next() {
                out.extend(first.to_uppercase());
                out.push_str(c.as_str());
            }
        } else {
            out.push_str(", then ");
            out.push_str(p);
        }
    }
    if out.is_empty() {
        out.push_str("Stay where you are");
    }
    out.push_str(", ");
    out.push_str(rng.pick(&stops).copied().unwrap_or("and stop."));
    out
}

/// The object's description: "the red box" (and "in the east room" when known).
fn describe(scene: &MeshScene, object: &SidecarObject) -> String {
    let name = match &object.colour {
        Some(c) if !c.is_empty() => format!("the {c} {}", object.label),
        _ => format!("the {}", object.label),
    };
    match scene.room_at([object.position[0], object.position[1]]) {
        Some(room) => format!("{name} in the {}", room.name),
        None => name,
    }
}

/// Generates episodes of a mesh scene on `grid` (the vehicle's, from
/// [`crate::world::mesh_scene::nav_grid`]); the same scene, grid and params give the same
/// episodes. Their `scene_id` is `scene.scene_id`.
pub fn mesh_episodes(
    scene: &MeshScene,
    grid: &NavGrid,
    params: &MeshEpisodeParams,
) -> Vec<EpisodeSpec> {
    let mut out: Vec<EpisodeSpec> = Vec::new();
    let objects = &scene.sidecar.objects;
    let rooms = &scene.sidecar.rooms;
    for k in 0..params.count {
        let mut rng = Rng::stream(params.seed, 0x3E54_0000 + k as u64);
        for _ in 0..MAX_ATTEMPTS {
            if let Some(spec) = attempt(scene, grid, params, &mut rng, &out, objects, rooms) {
                out.push(EpisodeSpec {
                    episode_id: EpisodeId::Number(params.first_id + out.len() as u64),
                    ..spec
                });
                break;
            }
        }
    }
    out
}

fn attempt(
    scene: &MeshScene,
    grid: &NavGrid,
    params: &MeshEpisodeParams,
    rng: &mut Rng,
    done: &[EpisodeSpec],
    objects: &[SidecarObject],
    rooms: &[crate::world::mesh_scene::SidecarRoom],
) -> Option<EpisodeSpec> {
    let start = random_cell(scene, grid, rng)?;
    let start_yaw_rad = ((rng.below(24) as f64) * 15.0).to_radians();
    let start_yaw_rad = (start_yaw_rad * 1e9).round() / 1e9;
    let from_start = grid.distance_field(start)?;
    let start_room = scene.room_at(start).map(|r| r.name.clone());
    let target = if !objects.is_empty() && (rooms.is_empty() || rng.chance(0.6)) {
        Target::Object(rng.pick(objects)?)
    } else if !rooms.is_empty() {
        Target::Room(rng.below(rooms.len()))
    } else {
        Target::Point
    };
    let goal = match &target {
        Target::Object(o) => nearest_reachable(
            grid,
            &from_start,
            [o.position[0], o.position[1]],
            OBJECT_NEAR_M,
            &|_| true,
        )?,
        Target::Room(i) => {
            let room = &rooms[*i];
            if start_room.as_deref() == Some(room.name.as_str()) {
                return None;
            }
            let n = room.polygon.len().max(1) as f64;
            let mid = room
                .polygon
                .iter()
                .fold([0.0, 0.0], |a, p| [a[0] + p[0] / n, a[1] + p[1] / n]);
            nearest_reachable(grid, &from_start, mid, 3.0, &|c| {
                polygon_contains(&room.polygon, c)
            })?
        }
        Target::Point => random_cell(scene, grid, rng)?,
    };
    let near = |a: [f64; 3], b: [f64; 2]| (a[0] - b[0]).hypot(a[1] - b[1]) < 1.0;
    if done
        .iter()
        .any(|e| near(e.start, start) && near(e.goal, goal))
    {
        return None;
    }
    // The path and distance from the goal's field, which is what scoring measures.
    let to_goal = grid.distance_field(goal)?;
    let distance = round_m(to_goal.distance_from(start)?);
    if distance < MIN_GEODESIC_M {
        return None;
    }
    let path: Vec<[f64; 2]> = to_goal
        .path_from(start)?
        .into_iter()
        .map(|p| p.map(round_m))
        .collect();
    let rooms_on_path = rooms_along(scene, &path);
    let goal_room = scene.room_at(goal).map(|r| r.name.clone());
    let instruction = match &target {
        Target::Object(o) => {
            let what = describe(scene, o);
            let templates = match &start_room {
                Some(s) if goal_room.as_ref() != Some(s) => vec![
                    format!("Leave the {s} and go to {what}. Stop next to it."),
                    format!("Walk out of the {s}, find {what} and stop by it."),
                ],
                _ => vec![
                    format!("Go to {what} and stop next to it."),
                    format!("Find {what} and wait beside it."),
                    format!("Head for {what} and stop when you reach it."),
                ],
            };
            rng.pick(&templates)?.clone()
        }
        Target::Room(i) => {
            let name = &rooms[*i].name;
            let templates = match &start_room {
                Some(s) => vec![
                    format!("Leave the {s} and go into the {name}. Stop there."),
                    format!("Walk from the {s} to the {name} and wait inside it."),
                ],
                None => vec![
                    format!("Go into the {name} and stop there."),
                    format!("Find the {name} and wait inside it."),
                ],
            };
            rng.pick(&templates)?.clone()
        }
        Target::Point => route_instruction(&path, start_yaw_rad, rng),
    };
    let group = if distance >= LONG_HORIZON_M || rooms_on_path.len() >= LONG_HORIZON_ROOMS {
        Group::LongHorizon
    } else if rooms_on_path.len() == 2 {
        Group::MultiRoom
    } else {
        Group::SingleRoom
    };
    let z = match params.vehicle {
        Vehicle::Rover => 0.0,
        Vehicle::Drone => DRONE_HEIGHT_M,
    };
    let lift = |p: [f64; 2]| [p[0], p[1], z];
    let object = match &target {
        Target::Object(o) => Some(*o),
        _ => None,
    };
    Some(EpisodeSpec {
        episode_id: EpisodeId::Number(0),
        scene_id: scene.scene_id.clone(),
        start: lift(*path.first()?),
        start_yaw_rad,
        goal: lift(*path.last()?),
        goal_radius_m: SUCCESS_RADIUS_M,
        reference_path: path.iter().map(|&p| lift(p)).collect(),
        geodesic_distance_m: Some(distance),
        instruction,
        gta: Some(GtaInfo {
            generator_version: EPISODE_GENERATOR_VERSION,
            vehicle: params.vehicle,
            group,
            rooms: rooms_on_path,
            goal_room: goal_room.unwrap_or_default(),
            goal_object: None,
            goal_label: object.map(|o| o.label.clone()),
            start_yaw_rad,
            steps: Vec::new(),
        }),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn routes_are_told_as_turns_and_distances() {
        let mut rng = Rng::new(1);
        // East 2 m, then north 3 m, starting facing north: turn right first, then left.
        let path = [[0.0, 0.0], [2.0, 0.0], [2.0, 3.0]];
        let text = route_instruction(&path, std::f64::consts::FRAC_PI_2, &mut rng);
        assert!(
            text.starts_with("Turn right and go forward about 2 m, then turn left and "),
            "{text}"
        );
        assert!(text.contains("about 3 m, and "), "{text}");
        // A short kink does not count as a turn; facing the way already: no turn.
        let path = [[0.0, 0.0], [1.5, 0.0], [1.7, 0.1], [3.2, 0.1]];
        let text = route_instruction(&path, 0.0, &mut rng);
        assert!(text.starts_with("Go forward about 3 m, "), "{text}");
        assert_eq!(turn_word(0.0, std::f64::consts::PI), Some("around"));
        assert_eq!(metres(2.3), "2.5 m");
        assert_eq!(metres(0.1), "0.5 m");
    }
}
