//! VLN episodes generated from a scene and a seed.
//!
//! An episode starts at a navigable point of some room with a seeded heading (a multiple of
//! 15°), where both vehicles can start (the [`START_COLUMN`] is free: nothing over it the drone
//! could not take off through), and ends at a goal: the reachable cell nearest to a landmark object (within
//! [`NEAR_M`](super::instruction::NEAR_M) of its footprint, in its room) or a point in a target
//! room. The reference path is the geodesic shortest path on the vehicle's ground-truth grid
//! (the rover's by default; the drone's at its flight height). Episodes shorter than
//! [`MIN_GEODESIC_M`] or whose goal cannot be reached are rejected, as are paths that enter a
//! room twice. Each episode belongs to a [`Group`]; the instruction is planned and rendered by
//! [`super::instruction`].
//!
//! An [`EpisodeSpec`] converts to and from the R2R-CE [`Episode`] layout; everything R2R-CE does
//! not have (the group, the rooms along the path, the goal object, the planned steps) goes into
//! `info.gta`, which R2R-CE readers ignore (VLN-CE keeps `info` as a free dictionary).

use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::instruction::{self, NEAR_M, PathGeometry, Step, Target};
use super::{
    Episode, EpisodeFile, EpisodeId, Error, Goal, GroundTruthFile, GroundTruthPath, Instruction,
    habitat_rotation_to_yaw, habitat_to_world, world_to_habitat, yaw_to_habitat_rotation,
};
use crate::rng::Rng;
use crate::truth::{CELL_M, GroundTruth, NavGrid, START_COLUMN, Vehicle};
use crate::world::{Object, Scene};

/// The version of the episode generator; bumped whenever the same scene and seed would give
/// other episodes.
pub const EPISODE_GENERATOR_VERSION: u32 = 5;
/// Episodes shorter than this (geodesic) are rejected.
pub const MIN_GEODESIC_M: f64 = 3.0;
/// A path at least this long is long-horizon whatever rooms it crosses.
pub const LONG_HORIZON_M: f64 = 10.0;
/// Rooms a long-horizon path runs through, at least (unless it is long enough).
pub const LONG_HORIZON_ROOMS: usize = 3;
/// The goal radius written to episode files (VLN-CE's success distance).
pub const SUCCESS_RADIUS_M: f64 = 3.0;
/// The spacing of the dense reference in `*_gt.json` (VLN-CE's forward step).
pub const GT_STEP_M: f64 = 0.25;
/// The height of drone episodes' positions (the middle of its flight band).
pub const DRONE_HEIGHT_M: f64 = 1.3;
/// Tries per episode before giving up on it.
const MAX_ATTEMPTS: usize = 40;
/// The chance that a multi-room or long-horizon episode's goal is a room, not an object.
const ROOM_GOAL_CHANCE: f64 = 0.25;

/// The kind of an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Group {
    /// Start and goal in one room.
    SingleRoom,
    /// Two rooms.
    MultiRoom,
    /// At least [`LONG_HORIZON_ROOMS`] rooms or [`LONG_HORIZON_M`] long.
    LongHorizon,
    /// "Find the lamp in the office": the instruction names only the goal object and its room.
    ObjectGoal,
}

impl Group {
    /// The default plan, cycled through: two in five are long-horizon.
    pub const PLAN: [Group; 5] = [
        Group::LongHorizon,
        Group::MultiRoom,
        Group::ObjectGoal,
        Group::LongHorizon,
        Group::SingleRoom,
    ];

    /// Its name in files ("long-horizon").
    pub fn name(self) -> &'static str {
        match self {
            Self::SingleRoom => "single-room",
            Self::MultiRoom => "multi-room",
            Self::LongHorizon => "long-horizon",
            Self::ObjectGoal => "object-goal",
        }
    }

    /// Whether a path of `rooms` room runs and `length_m` belongs to this group.
    pub fn admits(self, rooms: usize, length_m: f64) -> bool {
        let long = rooms >= LONG_HORIZON_ROOMS || length_m >= LONG_HORIZON_M;
        match self {
            Self::SingleRoom => rooms == 1 && !long,
            Self::MultiRoom => rooms == 2 && !long,
            Self::LongHorizon => long,
            Self::ObjectGoal => rooms >= 2,
        }
    }
}

/// What `info.gta` of a generated episode holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GtaInfo {
    /// [`EPISODE_GENERATOR_VERSION`] of the generator that made it.
    pub generator_version: u32,
    /// Whose grid the reference path is on.
    pub vehicle: Vehicle,
    /// Its group.
    pub group: Group,
    /// The ids of the rooms along the reference path, in order.
    pub rooms: Vec<String>,
    /// The room the goal is in.
    pub goal_room: String,
    /// The id of the goal object, if the goal is an object.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal_object: Option<String>,
    /// Its label ("sofa").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal_label: Option<String>,
    /// The start heading, world yaw (exact; `start_rotation` is rounded).
    pub start_yaw_rad: f64,
    /// The facts the instruction states.
    pub steps: Vec<Step>,
}

/// An episode in the simulator's terms (world frame, z up).
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeSpec {
    /// Its id.
    pub episode_id: EpisodeId,
    /// The scene (`gta:seed:N`).
    pub scene_id: String,
    /// The start position.
    pub start: [f64; 3],
    /// The start heading (world yaw).
    pub start_yaw_rad: f64,
    /// The goal position.
    pub goal: [f64; 3],
    /// The goal radius written to the file.
    pub goal_radius_m: f64,
    /// The reference path, start to goal.
    pub reference_path: Vec<[f64; 3]>,
    /// The geodesic start–goal distance (`info.geodesic_distance`), when known.
    pub geodesic_distance_m: Option<f64>,
    /// The instruction.
    pub instruction: String,
    /// The extra information of a generated episode.
    pub gta: Option<GtaInfo>,
}

/// `x` rounded to `1 / per_unit` (dividing by the exact integer `per_unit` gives the double
/// nearest the decimal, which prints and parses back exactly).
fn round_to(x: f64, per_unit: f64) -> f64 {
    let r = (x * per_unit).round() / per_unit;
    // Print 0 rather than -0.
    if r == 0.0 { 0.0 } else { r }
}

/// Rounds a coordinate to 0.1 mm, so files are short and stable.
fn round_m(x: f64) -> f64 {
    round_to(x, 1e4)
}

fn round3(p: [f64; 3]) -> [f64; 3] {
    p.map(round_m)
}

impl EpisodeSpec {
    /// The episode in the R2R-CE layout (Habitat coordinates).
    pub fn to_episode(&self) -> Episode {
        let mut extra = std::collections::BTreeMap::new();
        if let EpisodeId::Number(n) = self.episode_id {
            extra.insert("trajectory_id".to_owned(), Value::from(n));
        }
        let mut info = serde_json::Map::new();
        if let Some(d) = self.geodesic_distance_m {
            info.insert("geodesic_distance".to_owned(), Value::from(d));
        }
        if let Some(gta) = &self.gta
            && let Ok(value) = serde_json::to_value(gta)
        {
            info.insert("gta".to_owned(), value);
        }
        if !info.is_empty() {
            extra.insert("info".to_owned(), Value::Object(info));
        }
        Episode {
            episode_id: self.episode_id.clone(),
            scene_id: self.scene_id.clone(),
            start_position: round3(world_to_habitat(self.start)),
            start_rotation: yaw_to_habitat_rotation(self.start_yaw_rad).map(|c| round_to(c, 1e9)),
            goals: vec![Goal {
                position: round3(world_to_habitat(self.goal)),
                radius: Some(self.goal_radius_m),
                extra: std::collections::BTreeMap::new(),
            }],
            reference_path: self
                .reference_path
                .iter()
                .map(|&p| round3(world_to_habitat(p)))
                .collect(),
            instruction: Instruction {
                instruction_text: self.instruction.clone(),
                extra: std::collections::BTreeMap::new(),
            },
            extra,
        }
    }

    /// An episode of any R2R-CE / RxR-CE file in the simulator's terms; `info.gta` is read when
    /// present.
    pub fn from_episode(episode: &Episode) -> Result<Self, Error> {
        let goal = episode
            .goals
            .first()
            .ok_or_else(|| Error::NoGoal(episode.episode_id.to_string()))?;
        let info = episode.extra.get("info");
        let geodesic_distance_m = info
            .and_then(|i| i.get("geodesic_distance"))
            .and_then(Value::as_f64);
        let gta: Option<GtaInfo> = info
            .and_then(|i| i.get("gta"))
            .map(|v| {
                serde_json::from_value(v.clone()).map_err(|source| Error::Json {
                    what: format!("info.gta of episode {}", episode.episode_id),
                    source,
                })
            })
            .transpose()?;
        let start_yaw_rad = gta.as_ref().map_or_else(
            || habitat_rotation_to_yaw(episode.start_rotation),
            |g| g.start_yaw_rad,
        );
        Ok(Self {
            episode_id: episode.episode_id.clone(),
            scene_id: episode.scene_id.clone(),
            start: habitat_to_world(episode.start_position),
            start_yaw_rad,
            goal: habitat_to_world(goal.position),
            goal_radius_m: goal.radius.unwrap_or(SUCCESS_RADIUS_M),
            reference_path: episode
                .reference_path
                .iter()
                .map(|&p| habitat_to_world(p))
                .collect(),
            geodesic_distance_m,
            instruction: episode.instruction.instruction_text.clone(),
            gta,
        })
    }

    /// The reference path resampled every `step_m` along its length (world frame), its first
    /// and last points included.
    pub fn dense_reference(&self, step_m: f64) -> Vec<[f64; 3]> {
        densify(&self.reference_path, step_m)
    }

    /// The `*_gt.json` entry: the dense reference every [`GT_STEP_M`] (Habitat coordinates)
    /// and `forward_steps`, the number of forward steps of that size it takes.
    pub fn ground_truth(&self) -> GroundTruthPath {
        let locations: Vec<[f64; 3]> = self
            .dense_reference(GT_STEP_M)
            .into_iter()
            .map(|p| round3(world_to_habitat(p)))
            .collect();
        let mut extra = std::collections::BTreeMap::new();
        extra.insert(
            "forward_steps".to_owned(),
            Value::from(locations.len().saturating_sub(1)),
        );
        GroundTruthPath { locations, extra }
    }
}

/// An episode file of specs (R2R-CE layout).
pub fn to_file(specs: &[EpisodeSpec]) -> EpisodeFile {
    EpisodeFile {
        episodes: specs.iter().map(EpisodeSpec::to_episode).collect(),
        extra: std::collections::BTreeMap::new(),
    }
}

/// The specs of every episode of a file (any R2R-CE / RxR-CE file; `info.gta` when present).
pub fn from_file(file: &EpisodeFile) -> Result<Vec<EpisodeSpec>, Error> {
    file.episodes
        .iter()
        .map(EpisodeSpec::from_episode)
        .collect()
}

/// The `*_gt.json` file of specs: episode id → dense reference.
pub fn gt_file(specs: &[EpisodeSpec]) -> GroundTruthFile {
    specs
        .iter()
        .map(|e| (e.episode_id.to_string(), e.ground_truth()))
        .collect()
}

/// A polyline resampled every `step_m` of arc length, the last point always included.
pub fn densify(path: &[[f64; 3]], step_m: f64) -> Vec<[f64; 3]> {
    let Some(&first) = path.first() else {
        return Vec::new();
    };
    let mut out = vec![first];
    let mut next = step_m;
    let mut base = 0.0;
    for w in path.windows(2) {
        let d = ((w[1][0] - w[0][0]).powi(2)
            + (w[1][1] - w[0][1]).powi(2)
            + (w[1][2] - w[0][2]).powi(2))
        .sqrt();
        while d > 0.0 && next <= base + d {
            let t = (next - base) / d;
            out.push([
                w[0][0] + (w[1][0] - w[0][0]) * t,
                w[0][1] + (w[1][1] - w[0][1]) * t,
                w[0][2] + (w[1][2] - w[0][2]) * t,
            ]);
            next += step_m;
        }
        base += d;
    }
    if let (Some(&last), Some(&end)) = (out.last(), path.last())
        && last != end
    {
        let gap = ((end[0] - last[0]).powi(2) + (end[1] - last[1]).powi(2)).sqrt();
        if gap < step_m * 0.25 {
            out.pop();
        }
        out.push(end);
    }
    out
}

/// How episodes of a scene are generated.
#[derive(Debug, Clone, PartialEq)]
pub struct GenerateParams {
    /// How many episodes (fewer come back when a group cannot be filled).
    pub count: usize,
    /// Whose grid the paths are on.
    pub vehicle: Vehicle,
    /// The id of the first episode; the others follow.
    pub first_id: u64,
    /// The groups, cycled through.
    pub groups: Vec<Group>,
    /// The seed of the episodes (the scene's own seed by default).
    pub seed: u64,
}

impl GenerateParams {
    /// `count` rover episodes of the default group plan, ids from 0, seeded by the scene's seed.
    pub fn new(scene: &Scene, count: usize) -> Self {
        Self {
            count,
            vehicle: Vehicle::Rover,
            first_id: 0,
            groups: Group::PLAN.to_vec(),
            seed: scene.seed,
        }
    }
}

/// The reachable cell in the object's room nearest its footprint (within [`NEAR_M`]; ties to
/// the lower cell index).
fn goal_near(
    scene: &Scene,
    grid: &NavGrid,
    field: &crate::truth::DistanceField<'_>,
    object: &Object,
) -> Option<[f64; 2]> {
    let rect = object.footprint();
    let g = grid.grid();
    let (x0, y0) = g.cell_of(rect.expanded(NEAR_M).min);
    let (x1, y1) = g.cell_of(rect.expanded(NEAR_M).max);
    let mut best: Option<([f64; 2], f64)> = None;
    for iy in y0..=y1 {
        for ix in x0..=x1 {
            if !g.is_free(ix, iy) {
                continue;
            }
            let c = g.centre(ix, iy);
            let d = rect.distance_to(c);
            if d >= NEAR_M - g.cell_m() || best.is_some_and(|(_, bd)| d >= bd) {
                continue;
            }
            if scene.room_at(c).is_none_or(|r| r.id != object.room) {
                continue;
            }
            if field.distance_from(c).is_some() {
                best = Some((c, d));
            }
        }
    }
    best.map(|(c, _)| c)
}

/// A random navigable start cell in a random room, its [`START_COLUMN`] free on `column`.
fn random_start<'s>(
    scene: &'s Scene,
    grid: &NavGrid,
    column: &NavGrid,
    rng: &mut Rng,
) -> Option<([f64; 2], &'s str)> {
    let room = rng.pick(&scene.rooms)?;
    let inner = room.interior.expanded(-0.3);
    let p = [
        rng.range(inner.min[0], inner.max[0]),
        rng.range(inner.min[1], inner.max[1]),
    ];
    let (index, _) = grid.grid().nearest_free(p, 0.5)?;
    let c = grid.grid().centre_of_index(index);
    (scene.room_at(c)?.id == room.id && column.is_navigable(c)).then_some((c, room.id.as_str()))
}

fn adjacent(scene: &Scene, a: &str, b: &str) -> bool {
    scene
        .doorways_of(a)
        .any(|door| door.rooms.iter().any(|r| r == b))
}

/// The rooms along a path if it suits `group` and ends in `goal_room` without entering a room
/// twice; `length_m` is its geodesic length (the path's own when `None`).
fn suitable(
    scene: &Scene,
    path: &[[f64; 2]],
    length_m: Option<f64>,
    group: Group,
    goal_room: &str,
) -> Option<Vec<String>> {
    let geometry = PathGeometry::new(scene, path)?;
    let length_m = length_m.unwrap_or_else(|| geometry.length_m());
    let rooms: Vec<String> = geometry.runs.iter().map(|r| r.room.clone()).collect();
    let mut seen = std::collections::BTreeSet::new();
    let ok = rooms.iter().all(|r| seen.insert(r.as_str()))
        && rooms.last().is_some_and(|r| r == goal_room)
        && length_m >= MIN_GEODESIC_M
        && group.admits(rooms.len(), length_m);
    ok.then_some(rooms)
}

/// What an episode heads for.
#[derive(Clone, Copy)]
enum Candidate<'s> {
    Room(&'s crate::world::Room),
    Object(&'s Object),
}

/// The candidate goals of `group` from a start room.
fn candidates<'s>(
    scene: &'s Scene,
    group: Group,
    start_room: &str,
    room_goal: bool,
) -> Vec<Candidate<'s>> {
    if room_goal {
        return scene
            .rooms
            .iter()
            .filter(|r| {
                r.id != start_room
                    && (group != Group::MultiRoom || adjacent(scene, start_room, &r.id))
            })
            .map(Candidate::Room)
            .collect();
    }
    scene
        .objects
        .iter()
        .filter(|o| {
            let same = o.room == start_room;
            let ok_room = match group {
                Group::SingleRoom => same,
                Group::MultiRoom => adjacent(scene, start_room, &o.room),
                Group::LongHorizon | Group::ObjectGoal => !same,
            };
            ok_room && o.label != "rug" && instruction::describe(scene, o).is_some()
        })
        .map(Candidate::Object)
        .collect()
}

/// How many goals are tried from one start.
const GOALS_PER_START: usize = 8;

/// Tries one start and a few goals from it to make an episode of `group`.
fn attempt(
    scene: &Scene,
    grid: &NavGrid,
    column: &NavGrid,
    vehicle: Vehicle,
    group: Group,
    rng: &mut Rng,
    used: &[(String, String)],
) -> Option<(EpisodeSpec, (String, String))> {
    // Positions are rounded before any distance is measured from them, so what the file says is
    // exactly what was measured (line of sight through cell corners is sensitive to the last
    // bit of a coordinate).
    let (start, start_room) = random_start(scene, grid, column, rng)?;
    let start = start.map(round_m);
    let start_yaw_rad = round_to((rng.below(24) as f64 * 15.0).to_radians(), 1e9);
    let from_start = grid.distance_field(start)?;
    let room_goal =
        matches!(group, Group::MultiRoom | Group::LongHorizon) && rng.chance(ROOM_GOAL_CHANCE);
    let mut options = candidates(scene, group, start_room, room_goal);
    rng.shuffle(&mut options);
    for candidate in options.into_iter().take(GOALS_PER_START) {
        let (goal, goal_room, object) = match candidate {
            Candidate::Room(room) => (
                from_start.reachable_point_in(&room.interior.expanded(-0.4)),
                room.id.as_str(),
                None,
            ),
            Candidate::Object(o) => (
                goal_near(scene, grid, &from_start, o),
                o.room.as_str(),
                Some(o),
            ),
        };
        let Some(goal) = goal.map(|g| g.map(round_m)) else {
            continue;
        };
        let key = (
            start_room.to_owned(),
            object.map_or_else(|| goal_room.to_owned(), |o| o.id.clone()),
        );
        if used.contains(&key) {
            continue;
        }
        // Screen on the start's field, then take the path and distance from the goal's field,
        // which is what scoring measures (the any-angle distances are not exactly symmetric).
        let Some(mut screen) = from_start.path_from(goal) else {
            continue;
        };
        screen.reverse();
        if suitable(scene, &screen, None, group, goal_room).is_none() {
            continue;
        }
        let to_goal = grid.distance_field(goal)?;
        let distance = to_goal.distance_from(start)?;
        let path: Vec<[f64; 2]> = to_goal
            .path_from(start)?
            .into_iter()
            .map(|p| p.map(round_m))
            .collect();
        let Some(rooms) = suitable(scene, &path, Some(round_m(distance)), group, goal_room) else {
            continue;
        };
        let target = match (candidate, group) {
            (Candidate::Room(room), _) => Target::Room(room.id.as_str()),
            (Candidate::Object(o), Group::ObjectGoal) => Target::Find(o),
            (Candidate::Object(o), _) => Target::Object(o),
        };
        let Some(steps) = instruction::plan(scene, &path, start_yaw_rad, target, rng) else {
            continue;
        };
        let text = instruction::render(&steps, rng);
        let z = match vehicle {
            Vehicle::Rover => 0.0,
            Vehicle::Drone => DRONE_HEIGHT_M,
        };
        let lift = |p: [f64; 2]| [p[0], p[1], z];
        let spec = EpisodeSpec {
            episode_id: EpisodeId::Number(0),
            scene_id: scene.scene_id.clone(),
            start: lift(*path.first()?),
            start_yaw_rad,
            goal: lift(*path.last()?),
            goal_radius_m: SUCCESS_RADIUS_M,
            reference_path: path.iter().map(|&p| lift(p)).collect(),
            geodesic_distance_m: Some(round_m(distance)),
            instruction: text,
            gta: Some(GtaInfo {
                generator_version: EPISODE_GENERATOR_VERSION,
                vehicle,
                group,
                rooms,
                goal_room: goal_room.to_owned(),
                goal_object: object.map(|o| o.id.clone()),
                goal_label: object.map(|o| o.label.clone()),
                start_yaw_rad,
                steps,
            }),
        };
        return Some((spec, key));
    }
    None
}

/// Generates episodes of a scene on the grid of `params.vehicle`. The same scene and params
/// give the same episodes.
pub fn generate_episodes(
    scene: &Scene,
    truth: &GroundTruth,
    params: &GenerateParams,
) -> Vec<EpisodeSpec> {
    let grid = truth.grid(params.vehicle);
    let column = NavGrid::with_profile(scene, START_COLUMN, CELL_M);
    let mut out = Vec::new();
    let mut used: Vec<(String, String)> = Vec::new();
    if params.groups.is_empty() {
        return out;
    }
    let vehicle_stream = match params.vehicle {
        Vehicle::Rover => 0,
        Vehicle::Drone => 1 << 32,
    };
    for k in 0..params.count {
        let group = params.groups[k % params.groups.len()];
        let mut rng = Rng::stream(params.seed, 0xE915_0DE5 + vehicle_stream + k as u64);
        for _ in 0..MAX_ATTEMPTS {
            if let Some((mut spec, key)) =
                attempt(scene, grid, &column, params.vehicle, group, &mut rng, &used)
            {
                spec.episode_id = EpisodeId::Number(params.first_id + out.len() as u64);
                used.push(key);
                out.push(spec);
                break;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rxr_ce_files_with_string_ids_read_and_write_back() {
        let file: EpisodeFile = serde_json::from_str(
            r#"{"episodes": [{"episode_id": "rxr-7", "scene_id": "gta:seed:3",
                "start_position": [1.0, 0.0, -2.0], "start_rotation": [0, 0, 0, 1],
                "goals": [{"position": [2.0, 0.0, -2.0]}],
                "instruction": {"instruction_text": "Go."}}]}"#,
        )
        .unwrap();
        let specs = from_file(&file).unwrap();
        assert_eq!(specs[0].episode_id, EpisodeId::Text("rxr-7".to_owned()));
        assert_eq!(specs[0].goal_radius_m, SUCCESS_RADIUS_M);
        assert!(specs[0].reference_path.is_empty() && specs[0].geodesic_distance_m.is_none());
        let back = to_file(&specs);
        let e = &back.episodes[0];
        assert_eq!(e.start_position, file.episodes[0].start_position);
        assert_eq!(e.goals[0].position, file.episodes[0].goals[0].position);
        assert_eq!(e.instruction.instruction_text, "Go.");
        // No numeric id, no trajectory_id; no distance or gta info, no info.
        assert!(e.extra.is_empty());
        assert_eq!(gt_file(&specs)["rxr-7"].locations, Vec::<[f64; 3]>::new());
    }

    #[test]
    fn densify_keeps_the_ends_and_the_spacing() {
        let path = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.6, 0.0]];
        let dense = densify(&path, 0.25);
        assert_eq!(dense.first(), Some(&path[0]));
        assert_eq!(dense.last(), Some(&path[2]));
        // 1.6 m: samples at 0, 0.25, …, 1.5 and the end.
        assert_eq!(dense.len(), 8);
        assert!((dense[4][0] - 1.0).abs() < 1e-12 && dense[4][1].abs() < 1e-12);
        assert!(densify(&[], 0.25).is_empty());
        assert_eq!(densify(&path[..1], 0.25), vec![path[0]]);
    }

    #[test]
    fn r2r_ce_episodes_without_gta_info_read_as_specs() {
        let episode: Episode = serde_json::from_str(
            r#"{"episode_id": 7, "trajectory_id": 3, "scene_id": "mp3d/x/x.glb",
                "start_position": [1.0, 0.2, -2.0], "start_rotation": [0, 0, 0, 1],
                "info": {"geodesic_distance": 6.5},
                "goals": [{"position": [3.0, 0.2, -4.0], "radius": 3.0}],
                "reference_path": [[1.0, 0.2, -2.0], [3.0, 0.2, -4.0]],
                "instruction": {"instruction_text": "Walk to the sofa."}}"#,
        )
        .unwrap();
        let spec = EpisodeSpec::from_episode(&episode).unwrap();
        assert_eq!(spec.start, [1.0, 2.0, 0.2]);
        assert_eq!(spec.goal, [3.0, 4.0, 0.2]);
        assert_eq!(spec.geodesic_distance_m, Some(6.5));
        assert!((spec.start_yaw_rad - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!(spec.gta.is_none());
        let mut no_goal = episode;
        no_goal.goals.clear();
        assert!(matches!(
            EpisodeSpec::from_episode(&no_goal),
            Err(Error::NoGoal(_))
        ));
    }
}
