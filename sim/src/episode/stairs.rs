//! Stair episodes of a two-storey house ([`crate::world::storey`]): the drone starts on the
//! ground floor and is told to go upstairs, into a room of the upper floor.
//!
//! One episode per upper-floor room other than the landing (up to `count`), each starting in
//! another ground-floor room (taken in turn), heading from the seed. The reference path is the
//! drone's shortest path at its flight height ([`DRONE_HEIGHT_M`] above each floor): the
//! ground-floor geodesic to the stair's entry, the climb, the upper-floor geodesic; its length
//! is the `geodesic_distance`. Instructions name the stair's room and the goal room by what it is
//! and what lies under it ("the office above the kitchen"), with several phrasings.
//!
//! Scoring: `eval`'s geodesic mode measures these across floors for the drone (through the
//! stairwell, as [`StoreyTruth::geodesic_distance`] does).
//!
//! The rover cannot climb stairs (the steps are obstacles in its grid): its episodes of a
//! two-storey house stay on the ground floor ([`one_storey_episodes`]), generated as in a
//! one-storey house ([`super::generate`]) from the ground floor's rooms, doorways and
//! objects on the vehicle's ground-floor grid, under the two-storey scene id.

use super::EpisodeId;
use super::generate::{
    DRONE_HEIGHT_M, EpisodeSpec, GenerateParams, SUCCESS_RADIUS_M, generate_episodes,
};
use crate::rng::Rng;
use crate::truth::Vehicle;
use crate::world::storey::{StoreyTruth, TwoStoreyHouse};

/// Rounds to 0.1 mm (as the generator's files).
fn round_m(x: f64) -> f64 {
    let r = (x * 10_000.0).round() / 10_000.0;
    if r == 0.0 { 0.0 } else { r }
}

/// The drone's shortest path from `a` (ground floor) to `b` (upper floor), both `[x, y]`, at
/// its flight height over each floor; `None` if either floor's part has none.
pub fn path_up(truth: &StoreyTruth, a: [f64; 2], b: [f64; 2]) -> Option<Vec<[f64; 3]>> {
    let stair = truth.stair();
    let h = stair.storey_height_m;
    let down = truth
        .grid(Vehicle::Drone, 0)
        .shortest_path(a, stair.entry)?;
    let up = truth.grid(Vehicle::Drone, 1).shortest_path(stair.exit, b)?;
    let mut path: Vec<[f64; 3]> = down.iter().map(|p| [p[0], p[1], DRONE_HEIGHT_M]).collect();
    path.extend(up.iter().map(|p| [p[0], p[1], h + DRONE_HEIGHT_M]));
    Some(path)
}

fn length(path: &[[f64; 3]]) -> f64 {
    path.windows(2)
        .map(|w| {
            let d = [w[1][0] - w[0][0], w[1][1] - w[0][1], w[1][2] - w[0][2]];
            (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
        })
        .sum()
}

/// Up to `count` stair episodes of `house`, ids from `first_id`; the same house gives the same
/// episodes.
pub fn stair_episodes(house: &TwoStoreyHouse, count: usize, first_id: u64) -> Vec<EpisodeSpec> {
    let truth = StoreyTruth::new(house);
    let scene = &house.scene;
    let stair = truth.stair();
    let mut rng = Rng::stream(scene.seed, 950);
    let ground: Vec<_> = scene.rooms.iter().filter(|r| r.level == 0).collect();
    let upper: Vec<_> = scene.rooms.iter().filter(|r| r.level == 1).collect();
    let Some(stair_room) = scene.room(&stair.room) else {
        return Vec::new();
    };
    let starts: Vec<_> = ground.iter().filter(|r| r.id != stair.room).collect();
    let mut out = Vec::new();
    for (k, (goal_room, below)) in upper
        .iter()
        .zip(&ground)
        .filter(|(r, _)| r.kind != crate::world::RoomKind::Hallway)
        .enumerate()
    {
        if out.len() >= count {
            break;
        }
        let Some(start_room) = starts.get(k % starts.len().max(1)).copied().copied() else {
            break;
        };
        let (Some(start), Some(goal)) = (
            truth
                .grid(Vehicle::Drone, 0)
                .navigable_point_in(&start_room.interior),
            truth
                .grid(Vehicle::Drone, 1)
                .navigable_point_in(&goal_room.interior),
        ) else {
            continue;
        };
        let Some(path) = path_up(&truth, start, goal) else {
            continue;
        };
        let path: Vec<[f64; 3]> = path.iter().map(|p| p.map(round_m)).collect();
        let (Some(&first), Some(&last)) = (path.first(), path.last()) else {
            continue;
        };
        let goal_name = format!("{} above the {}", goal_room.name, below.name);
        let templates = [
            format!(
                "Leave the {} and go to the stairs in the {}. Fly up the stairs and stop in the {goal_name}.",
                start_room.name, stair_room.name
            ),
            format!(
                "Go upstairs: take the stairs in the {} up to the upper floor, then wait in the {goal_name}.",
                stair_room.name
            ),
            format!(
                "Walk out of the {}, head up the stairs from the {} and stop once you are in the {goal_name} upstairs.",
                start_room.name, stair_room.name
            ),
        ];
        let instruction = rng
            .pick(&templates)
            .cloned()
            .unwrap_or_else(|| templates[0].clone());
        let start_yaw_rad = round_m(rng.range(-std::f64::consts::PI, std::f64::consts::PI));
        out.push(EpisodeSpec {
            episode_id: EpisodeId::Number(first_id + out.len() as u64),
            scene_id: scene.scene_id.clone(),
            start: first,
            start_yaw_rad,
            goal: last,
            goal_radius_m: SUCCESS_RADIUS_M,
            geodesic_distance_m: Some(round_m(length(&path))),
            reference_path: path,
            instruction,
            gta: None,
        });
    }
    out
}

/// Up to `count` episodes of `house` that stay on its ground floor, for a vehicle that does not
/// take the stairs (the rover), ids from `first_id`: the ground floor's rooms, doorways and
/// objects (the stair among them, the slab above not) with the vehicle's ground-floor grid of [`StoreyTruth`],
/// generated by [`generate_episodes`] under the house's scene id (`gta:seed:N:2f`). The same
/// house gives the same episodes.
pub fn one_storey_episodes(
    house: &TwoStoreyHouse,
    vehicle: Vehicle,
    count: usize,
    first_id: u64,
) -> Vec<EpisodeSpec> {
    let truth = StoreyTruth::new(house);
    let mut ground = house.scene.clone();
    ground.rooms.retain(|r| r.level == 0);
    let keep: std::collections::BTreeSet<String> =
        ground.rooms.iter().map(|r| r.id.clone()).collect();
    ground
        .doorways
        .retain(|d| d.rooms.iter().all(|r| keep.contains(r)));
    // The upper floor's slab spans the house overhead: not a landmark on the ground floor.
    ground
        .objects
        .retain(|o| keep.contains(&o.room) && !o.id.starts_with("obj:floor_slab"));
    let grids = crate::truth::GroundTruth {
        rover: truth.grid(Vehicle::Rover, 0).clone(),
        drone: truth.grid(Vehicle::Drone, 0).clone(),
    };
    let params = GenerateParams {
        vehicle,
        first_id,
        ..GenerateParams::new(&ground, count)
    };
    generate_episodes(&ground, &grids, &params)
}
