//! An optional second storey: the house of a seed with rooms above it, reached by a stair.
//!
//! [`generate_two_storey_house`] takes the single-storey house of the same seed (unchanged:
//! the benchmark's houses stay byte-identical, this is opt-in) and adds
//! - a straight stair (`obj:stairs:0`, label "stairs": [`STEPS`] solid steps of [`TREAD_M`],
//!   rising one storey) against a wall of the first ground-floor room that has room for it
//!   without cutting any room off, clear of furniture and doorways;
//! - the upper floor (`obj:floor_slab:0`): a [`SLAB_M`] slab over the whole house, open above
//!   the stair;
//! - the rooms above (level 1): the ground floor's rectangles, walls and doorways one storey
//!   up, the hallway staying a hallway and the others bedrooms, bathrooms or offices (no
//!   furniture up there yet).
//!
//! Its scene id is `gta:seed:N:2f`. Ground truth per vehicle and floor is [`StoreyTruth`]: the
//! steps block the rover (its band is the lowest 0.5 m) so it never reaches the upper floor;
//! the drone flies up the stairwell, so its geodesic distance across floors is the ground-floor
//! geodesic to the stair's [`Stair::entry`], the climb to [`Stair::exit`] (a straight line over
//! the steps), then the upper-floor geodesic.

use serde::Serialize;

use super::{Doorway, Geom, Object, Rect, Room, RoomKind, Scene, Shape, WallSegment, colour};
use crate::rng::Rng;
use crate::truth::{NavGrid, Vehicle};

/// The thickness of the upper floor.
pub const SLAB_M: f64 = 0.1;
/// Steps of the stair.
pub const STEPS: usize = 12;
/// The depth of one step.
pub const TREAD_M: f64 = 0.25;
/// The stair's width.
pub const STAIR_WIDTH_M: f64 = 1.0;
/// Clear floor kept before the first step and after the last; entry and exit lie in its middle.
const APPROACH_M: f64 = 0.6;
/// How far the stair and its approaches keep from a doorway's centre (half a doorway and a
/// margin; that every room stays reachable is checked on the grids).
const DOOR_CLEARANCE_M: f64 = 0.7;
/// The placement search's step along a wall.
const SEARCH_STEP_M: f64 = 0.1;

/// The stair between the floors.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Stair {
    /// The ground-floor room it stands in.
    pub room: String,
    /// The room above it.
    pub upper_room: String,
    /// The steps' footprint, which is also the opening in the upper floor.
    pub footprint: Rect,
    /// The direction it rises in (a unit vector along x or y).
    pub direction: [f64; 2],
    /// Where a vehicle starts up it: on the ground floor, before the first step.
    pub entry: [f64; 2],
    /// Where the climb ends: on the upper floor, beyond the opening.
    pub exit: [f64; 2],
    /// The number of steps.
    pub steps: usize,
    /// The height of one step.
    pub rise_m: f64,
    /// The depth of one step.
    pub tread_m: f64,
    /// Floor to floor.
    pub storey_height_m: f64,
}

impl Stair {
    /// The length of the drone's climb from [`Stair::entry`] (at the ground floor) to
    /// [`Stair::exit`] (at the upper floor): the straight line between them.
    pub fn climb_m(&self) -> f64 {
        let d = (self.exit[0] - self.entry[0]).hypot(self.exit[1] - self.entry[1]);
        d.hypot(self.storey_height_m)
    }
}

/// A house with two storeys.
#[derive(Debug, Clone, PartialEq)]
pub struct TwoStoreyHouse {
    /// The scene: both floors, the stair and the slab.
    pub scene: Scene,
    /// The stair.
    pub stair: Stair,
}

/// The scene id of the two-storey house of `seed`.
pub fn scene_id(seed: u64) -> String {
    format!("{}{seed}:2f", super::SEED_SCENE_PREFIX)
}

/// The seed of a two-storey scene id (`gta:seed:N:2f`).
pub fn parse_scene_id(id: &str) -> Option<u64> {
    id.strip_prefix(super::SEED_SCENE_PREFIX)?
        .strip_suffix(":2f")?
        .parse()
        .ok()
}

/// The height of the floor under a point of an episode or a trajectory: the upper floor's
/// ([`SLAB_M`] over the default walls) when `z` is at or above it, else the ground's (0). Episode
/// positions are at the floor (rover) or at flight height above it (drone).
pub fn floor_under(z: f64) -> f64 {
    let upper = super::HouseParams::default().wall_height_m + SLAB_M;
    if z >= upper - 1e-6 { upper } else { 0.0 }
}

/// The two-storey house of `seed`; `None` if no ground-floor room can take the stair.
pub fn generate_two_storey_house(seed: u64) -> Option<TwoStoreyHouse> {
    let ground = super::generate_house(seed);
    let storey_height_m = ground.wall_height_m + SLAB_M;
    let (upper_rooms, upper_walls, upper_doors) = upper_floor(&ground, seed, storey_height_m);
    for (stair, steps) in candidates(&ground, storey_height_m) {
        let Some(upper_room) = upper_rooms
            .iter()
            .find(|r| r.rect.contains(stair.exit))
            .map(|r| r.id.clone())
        else {
            continue;
        };
        let stair = Stair {
            upper_room,
            ..stair
        };
        let mut scene = ground.clone();
        scene.scene_id = scene_id(seed);
        // The furniture where the stair and its approaches go is left out.
        let approaches = stair_and_approaches(&stair).expanded(0.05);
        scene
            .objects
            .retain(|o| !(o.room == stair.room && o.footprint().overlaps(&approaches)));
        scene.objects.push(steps);
        if !ground_still_connected(&scene, &stair) {
            continue;
        }
        scene.rooms.extend(upper_rooms.iter().cloned());
        scene.walls.extend(upper_walls.iter().cloned());
        scene.doorways.extend(upper_doors.iter().cloned());
        scene.objects.push(slab(&ground, &stair));
        let upper = NavGrid::for_level(
            &scene,
            Vehicle::Drone,
            1,
            storey_height_m,
            &[stair.footprint],
        );
        if reaches_every_room(
            &upper,
            stair.exit,
            scene.rooms.iter().filter(|r| r.level == 1),
        ) {
            return Some(TwoStoreyHouse { scene, stair });
        }
    }
    None
}

/// The stair's footprint with its approaches before and after.
fn stair_and_approaches(stair: &Stair) -> Rect {
    let f = stair.footprint;
    let d = stair.direction;
    let grow = |r: Rect| {
        Rect::new(
            [
                r.min[0] - d[0].abs() * APPROACH_M,
                r.min[1] - d[1].abs() * APPROACH_M,
            ],
            [
                r.max[0] + d[0].abs() * APPROACH_M,
                r.max[1] + d[1].abs() * APPROACH_M,
            ],
        )
    };
    grow(f)
}

/// The rooms, walls and doorways one storey up.
fn upper_floor(
    ground: &Scene,
    seed: u64,
    storey_height_m: f64,
) -> (Vec<Room>, Vec<WallSegment>, Vec<Doorway>) {
    const KINDS: [RoomKind; 4] = [
        RoomKind::Bedroom,
        RoomKind::Bedroom,
        RoomKind::Bathroom,
        RoomKind::Office,
    ];
    let mut rng = Rng::stream(seed, 900);
    let mut counters: std::collections::BTreeMap<&str, usize> = std::collections::BTreeMap::new();
    for room in &ground.rooms {
        *counters.entry(room.kind.slug()).or_default() += 1;
    }
    let mut ids = Vec::new();
    let rooms: Vec<Room> = ground
        .rooms
        .iter()
        .map(|room| {
            let kind = if room.kind == RoomKind::Hallway {
                RoomKind::Hallway
            } else {
                *rng.pick(&KINDS).unwrap_or(&RoomKind::Bedroom)
            };
            let n = counters.entry(kind.slug()).or_default();
            let id = format!("{}_{n}", kind.slug());
            *n += 1;
            ids.push((room.id.clone(), id.clone()));
            Room {
                id,
                kind,
                name: kind.name().to_owned(),
                level: 1,
                ..room.clone()
            }
        })
        .collect();
    let map = |old: &str| {
        ids.iter()
            .find(|(o, _)| o == old)
            .map_or_else(|| old.to_owned(), |(_, n)| n.clone())
    };
    let walls = ground
        .walls
        .iter()
        .map(|w| {
            let room = map(&w.room);
            let mut geom = w.geom.clone();
            geom.name =
                geom.name
                    .replacen(&format!("wall:{}:", w.room), &format!("wall:{room}:"), 1);
            geom.centre[2] += storey_height_m;
            WallSegment {
                room,
                geom,
                ..w.clone()
            }
        })
        .collect();
    let doors = ground
        .doorways
        .iter()
        .map(|d| Doorway {
            id: d.id.replacen("door:", "door:up:", 1),
            rooms: [map(&d.rooms[0]), map(&d.rooms[1])],
            ..d.clone()
        })
        .collect();
    (rooms, walls, doors)
}

/// Every stair placement to try, in order: ground rooms (the hallway first), the longer axis
/// first, against either wall, rising either way, along the wall in [`SEARCH_STEP_M`]; with the
/// stair's steps as an object. Placements too near furniture or a doorway are left out.
fn candidates(ground: &Scene, storey_height_m: f64) -> Vec<(Stair, Object)> {
    let run = STEPS as f64 * TREAD_M;
    let rise = storey_height_m / STEPS as f64;
    let mut out = Vec::new();
    for room in ground.rooms.iter().filter(|r| r.level == 0) {
        let i = room.interior;
        let axes = if i.size_x() >= i.size_y() {
            [0, 1]
        } else {
            [1, 0]
        };
        for axis in axes {
            let cross = 1 - axis;
            if i.max[cross] - i.min[cross] < STAIR_WIDTH_M + 1.0 {
                continue;
            }
            for against_max in [false, true] {
                let (c0, c1) = if against_max {
                    (i.max[cross] - STAIR_WIDTH_M, i.max[cross])
                } else {
                    (i.min[cross], i.min[cross] + STAIR_WIDTH_M)
                };
                for rising in [1.0_f64, -1.0] {
                    let lo = i.min[axis] + APPROACH_M;
                    let hi = i.max[axis] - APPROACH_M - run;
                    let mut k = 0;
                    while lo + f64::from(k) * SEARCH_STEP_M <= hi + 1e-9 {
                        let start = lo + f64::from(k) * SEARCH_STEP_M;
                        k += 1;
                        let at = |along: f64, across: f64| {
                            let mut p = [0.0; 2];
                            p[axis] = along;
                            p[cross] = across;
                            p
                        };
                        let footprint = Rect::new(at(start, c0), at(start + run, c1));
                        let approaches =
                            Rect::new(at(start - APPROACH_M, c0), at(start + run + APPROACH_M, c1));
                        let near_door = ground
                            .doorways_of(&room.id)
                            .any(|d| approaches.distance_to(d.centre) < DOOR_CLEARANCE_M);
                        if near_door {
                            continue;
                        }
                        let mid = f64::midpoint(c0, c1);
                        let (low_end, high_end) = if rising > 0.0 {
                            (start, start + run)
                        } else {
                            (start + run, start)
                        };
                        let stair = Stair {
                            room: room.id.clone(),
                            upper_room: String::new(),
                            footprint,
                            direction: at(rising, 0.0),
                            entry: at(low_end - rising * APPROACH_M / 2.0, mid),
                            exit: at(high_end + rising * APPROACH_M / 2.0, mid),
                            steps: STEPS,
                            rise_m: rise,
                            tread_m: TREAD_M,
                            storey_height_m,
                        };
                        let steps = steps_object(&stair, room, axis, low_end, c0, c1);
                        out.push((stair, steps));
                    }
                }
            }
        }
    }
    out
}

/// The stair's steps: solid blocks, step `k` as high as `k + 1` rises.
fn steps_object(stair: &Stair, room: &Room, axis: usize, low_end: f64, c0: f64, c1: f64) -> Object {
    let rising = stair.direction[axis];
    let id = "obj:stairs:0".to_owned();
    let wood = colour::of(colour::WOODS[0]);
    let parts = (0..stair.steps)
        .map(|k| {
            let a = low_end + rising * k as f64 * stair.tread_m;
            let b = a + rising * stair.tread_m;
            let height = (k + 1) as f64 * stair.rise_m;
            let mut half = [0.0, 0.0, height / 2.0];
            half[axis] = stair.tread_m / 2.0;
            half[1 - axis] = (c1 - c0) / 2.0;
            let mut centre = [0.0, 0.0, height / 2.0];
            centre[axis] = f64::midpoint(a, b);
            centre[1 - axis] = f64::midpoint(c0, c1);
            Geom {
                name: format!("{id}:step_{k}"),
                shape: Shape::Box { half_size: half },
                centre,
                colour: wood.clone(),
                collides: true,
            }
        })
        .collect();
    let c = stair.footprint.centre();
    Object {
        id,
        label: "stairs".into(),
        room: room.id.clone(),
        colour: wood,
        position: [c[0], c[1], 0.0],
        yaw_rad: stair.direction[1].atan2(stair.direction[0]),
        size_m: [
            stair.footprint.size_x(),
            stair.footprint.size_y(),
            stair.storey_height_m,
        ],
        parts,
    }
}

/// The upper floor: a slab over the house with the stair's opening.
fn slab(ground: &Scene, stair: &Stair) -> Object {
    let id = "obj:floor_slab:0".to_owned();
    let b = ground.bounds;
    let h = stair.footprint;
    let z = ground.wall_height_m + SLAB_M / 2.0;
    let white = colour::of(colour::WALLS[0]);
    let pieces = [
        Rect::new(b.min, [h.min[0], b.max[1]]),
        Rect::new([h.max[0], b.min[1]], b.max),
        Rect::new([h.min[0], b.min[1]], [h.max[0], h.min[1]]),
        Rect::new([h.min[0], h.max[1]], [h.max[0], b.max[1]]),
    ];
    let parts = pieces
        .iter()
        .filter(|r| r.size_x() > 1e-6 && r.size_y() > 1e-6)
        .enumerate()
        .map(|(k, r)| Geom {
            name: format!("{id}:{k}"),
            shape: Shape::Box {
                half_size: [r.size_x() / 2.0, r.size_y() / 2.0, SLAB_M / 2.0],
            },
            centre: [r.centre()[0], r.centre()[1], z],
            colour: white.clone(),
            collides: true,
        })
        .collect();
    let c = b.centre();
    Object {
        id,
        label: "upper floor".into(),
        room: stair.room.clone(),
        colour: white,
        position: [c[0], c[1], 0.0],
        yaw_rad: 0.0,
        size_m: [b.size_x(), b.size_y(), SLAB_M],
        parts,
    }
}

/// Whether both vehicles still reach every ground-floor room from the stair's entry.
fn ground_still_connected(scene: &Scene, stair: &Stair) -> bool {
    Vehicle::ALL.iter().all(|&v| {
        let grid = NavGrid::for_level(scene, v, 0, 0.0, &[]);
        reaches_every_room(
            &grid,
            stair.entry,
            scene.rooms.iter().filter(|r| r.level == 0),
        )
    })
}

/// Whether some navigable cell inside each room's interior is reachable from `from`.
fn reaches_every_room<'a>(
    grid: &NavGrid,
    from: [f64; 2],
    mut rooms: impl Iterator<Item = &'a Room>,
) -> bool {
    let g = grid.grid();
    let (ix, iy) = g.cell_of(from);
    let Some(start) = g.index(ix, iy).filter(|&i| g.is_free_index(i)) else {
        return false;
    };
    let seen = g.reachable_from(start);
    rooms.all(|room| {
        let (x0, y0) = g.cell_of(room.interior.min);
        let (x1, y1) = g.cell_of(room.interior.max);
        (y0..=y1).any(|y| {
            (x0..=x1).any(|x| {
                g.index(x, y)
                    .is_some_and(|i| seen[i] && room.interior.contains(g.centre(x, y)))
            })
        })
    })
}

/// Ground truth of a two-storey house: each vehicle's grid on each floor, and distances across
/// floors.
#[derive(Debug, Clone)]
pub struct StoreyTruth {
    stair: Stair,
    /// `[rover ground, rover upper, drone ground, drone upper]`.
    grids: [NavGrid; 4],
}

impl StoreyTruth {
    /// The grids of a house.
    pub fn new(house: &TwoStoreyHouse) -> Self {
        let s = &house.scene;
        let h = house.stair.storey_height_m;
        let hole = [house.stair.footprint];
        Self {
            stair: house.stair.clone(),
            grids: [
                NavGrid::for_level(s, Vehicle::Rover, 0, 0.0, &[]),
                NavGrid::for_level(s, Vehicle::Rover, 1, h, &hole),
                NavGrid::for_level(s, Vehicle::Drone, 0, 0.0, &[]),
                NavGrid::for_level(s, Vehicle::Drone, 1, h, &hole),
            ],
        }
    }

    /// The stair.
    pub fn stair(&self) -> &Stair {
        &self.stair
    }

    /// The grid of a vehicle on a floor (0: ground; anything higher: the upper floor).
    pub fn grid(&self, vehicle: Vehicle, level: u32) -> &NavGrid {
        let v = match vehicle {
            Vehicle::Rover => 0,
            Vehicle::Drone => 2,
        };
        &self.grids[v + usize::from(level > 0)]
    }

    /// The floor a world point is on: its z (the floor height under it, or a flying height)
    /// at or above the upper floor is level 1.
    pub fn level_of(&self, p: [f64; 3]) -> u32 {
        u32::from(p[2] >= self.stair.storey_height_m - 1e-6)
    }

    /// Whether the vehicle can be at `p` on its floor.
    pub fn is_navigable(&self, vehicle: Vehicle, p: [f64; 3]) -> bool {
        self.grid(vehicle, self.level_of(p))
            .is_navigable([p[0], p[1]])
    }

    /// The geodesic distance between two points (each on the floor its z gives). Across
    /// floors only the drone has one: through the stairwell ([`Stair::climb_m`]).
    pub fn geodesic_distance(&self, vehicle: Vehicle, a: [f64; 3], b: [f64; 3]) -> Option<f64> {
        let (la, lb) = (self.level_of(a), self.level_of(b));
        if la == lb {
            return self
                .grid(vehicle, la)
                .geodesic_distance([a[0], a[1]], [b[0], b[1]]);
        }
        if vehicle == Vehicle::Rover {
            return None;
        }
        let (low, high) = if la < lb { (a, b) } else { (b, a) };
        let down = self
            .grid(vehicle, 0)
            .geodesic_distance([low[0], low[1]], self.stair.entry)?;
        let up = self
            .grid(vehicle, 1)
            .geodesic_distance(self.stair.exit, [high[0], high[1]])?;
        Some(down + self.stair.climb_m() + up)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episode_heights_stand_on_their_floor() {
        let upper = super::super::HouseParams::default().wall_height_m + SLAB_M;
        assert_eq!(floor_under(0.0), 0.0);
        assert_eq!(floor_under(1.3), 0.0);
        assert_eq!(floor_under(upper), upper);
        assert_eq!(floor_under(upper + 1.3), upper);
    }

    #[test]
    fn scene_ids_round_trip() {
        assert_eq!(scene_id(7), "gta:seed:7:2f");
        assert_eq!(parse_scene_id("gta:seed:7:2f"), Some(7));
        assert_eq!(parse_scene_id("gta:seed:7"), None);
        assert_eq!(
            super::super::Scene::parse_seed_scene_id("gta:seed:7:2f"),
            None
        );
    }
}
