//! Procedural houses from a seed.
//!
//! A house is a hallway with a row of rooms on either side (two or three per side, so four to six
//! rooms besides the hallway), sometimes turned by 90°. Every room opens onto the hallway through
//! a doorway; neighbouring rooms (never the bathroom) are sometimes joined directly as well. The
//! room kinds are a living room, a kitchen, a bedroom and a bathroom, plus an office and a second
//! bedroom or a dining room in the bigger houses; the smallest room is the bathroom and the
//! largest the living room. Each room has walls of its own named colour and is furnished from a
//! recipe for its kind (a bed with nightstands, a sofa facing a TV across a coffee table, a
//! dining table with chairs …), every piece a labelled object made of boxes and cylinders with a
//! named colour.
//!
//! The layout is planned in whole centimetres (room sizes on a 5 cm lattice), so walls fall on
//! exact coordinates; furniture positions are rounded to 1 cm. No trigonometry is used (objects
//! face one of the four axis directions), so the same seed gives a bit-identical scene on every
//! platform. Furniture is placed by seeded rejection sampling, keeping the floor in front of each
//! doorway clear, and a piece is only kept if a disc of the larger vehicle's radius can still
//! reach every doorway of the room and most of its free floor.
//!
//! Not done yet: a second storey reached by stairs, and non-rectangular rooms.

use std::collections::BTreeMap;

use super::colour::{self, Colour, Swatch};
use super::{
    Axis, Doorway, Error, Footprint, GENERATOR_VERSION, Geom, Object, Rect, Room, RoomKind, Scene,
    Shape, Side, WallSegment,
};
use crate::rng::Rng;
use crate::truth::grid::Grid;

/// Parameters of the house generator. [`HouseParams::default`] is what [`generate_house`] uses.
#[derive(Debug, Clone, PartialEq)]
pub struct HouseParams {
    /// The clear width of every doorway (at least 0.9 m, so the rover and the drone pass).
    pub door_width_m: f64,
    /// The clear height of every doorway.
    pub door_height_m: f64,
    /// The height of the walls.
    pub wall_height_m: f64,
    /// The thickness of a wall between two rooms (each room has half of it).
    pub wall_thickness_m: f64,
}

impl Default for HouseParams {
    fn default() -> Self {
        Self {
            door_width_m: 1.0,
            door_height_m: 2.1,
            wall_height_m: 2.6,
            wall_thickness_m: 0.12,
        }
    }
}

impl HouseParams {
    fn validate(&self) -> Result<(), Error> {
        let bad = |what: &str| Err(Error::InvalidParams(what.to_owned()));
        if !(0.9..=1.6).contains(&self.door_width_m) {
            return bad("door_width_m must be in [0.9, 1.6] m");
        }
        if !(2.0..=4.0).contains(&self.wall_height_m) {
            return bad("wall_height_m must be in [2.0, 4.0] m");
        }
        if !(1.8..=self.wall_height_m).contains(&self.door_height_m) {
            return bad("door_height_m must be in [1.8 m, wall_height_m]");
        }
        if !(0.04..=0.3).contains(&self.wall_thickness_m) {
            return bad("wall_thickness_m must be in [0.04, 0.3] m");
        }
        Ok(())
    }
}

/// The inflation radius the furnishing check keeps passable (the drone's, the larger vehicle).
const CHECK_RADIUS_M: f64 = 0.25;
/// Cell size of the furnishing check.
const CHECK_CELL_M: f64 = 0.05;
/// How deep the kept-clear zone in front of a doorway reaches into the room.
const DOOR_ZONE_DEPTH_M: f64 = 1.1;
/// How far the kept-clear zone extends beside a doorway.
const DOOR_ZONE_SIDE_M: f64 = 0.2;
/// The narrowest room along the hallway, cm.
const MIN_WIDTH: i64 = 260;
/// The share of a room's free floor that must stay reachable from its doorways.
const MIN_REACHABLE_SHARE: f64 = 0.9;

/// The house generated from `seed` with the default parameters.
pub fn generate_house(seed: u64) -> Scene {
    build(seed, &HouseParams::default())
}

/// The house generated from `seed` with the given parameters.
pub fn generate_house_with(seed: u64, params: &HouseParams) -> Result<Scene, Error> {
    params.validate()?;
    Ok(build(seed, params))
}

// ---------------------------------------------------------------------------------------------
// Layout, in whole centimetres.

#[derive(Debug, Clone)]
struct PlanRoom {
    kind: RoomKind,
    /// x0, y0, x1, y1 in cm.
    rect: [i64; 4],
}

#[derive(Debug, Clone)]
struct PlanDoor {
    rooms: [usize; 2],
    axis: Axis,
    /// The coordinate of the wall line (y for an X wall, x for a Y wall), cm.
    line: i64,
    /// The centre along the wall, cm.
    along: i64,
}

#[derive(Debug)]
struct Plan {
    rooms: Vec<PlanRoom>,
    doors: Vec<PlanDoor>,
}

/// A multiple of 5 drawn uniformly from `[lo, hi]` (cm); `lo` rounded up if the range is empty.
fn lattice(rng: &mut Rng, lo: i64, hi: i64) -> i64 {
    let (a, b) = ((lo + 4).div_euclid(5), hi.div_euclid(5));
    rng.int_in(a, b.max(a)) * 5
}

/// Splits `total` cm into `n` widths on the 5 cm lattice, each at least `min`.
fn split(rng: &mut Rng, total: i64, n: usize, min: i64) -> Vec<i64> {
    for _ in 0..32 {
        let weights: Vec<f64> = (0..n).map(|_| rng.range(1.0, 1.7)).collect();
        let sum: f64 = weights.iter().sum();
        let mut widths: Vec<i64> = weights
            .iter()
            .take(n - 1)
            .map(|w| ((total as f64 * w / sum) / 5.0).round() as i64 * 5)
            .collect();
        widths.push(total - widths.iter().sum::<i64>());
        if widths.iter().all(|w| *w >= min) {
            return widths;
        }
    }
    let each = (total / n as i64) / 5 * 5;
    let mut widths = vec![each; n - 1];
    widths.push(total - each * (n as i64 - 1));
    widths
}

fn plan(rng: &mut Rng, params: &HouseParams) -> Plan {
    let door = (params.door_width_m * 100.0).round() as i64;
    let half_wall = (params.wall_thickness_m * 50.0).round() as i64;
    let hall_w = lattice(rng, 140, 180);
    let n_north = 2 + rng.below(2);
    let mut n_south = 2 + rng.below(2);
    let north: Vec<i64> = (0..n_north).map(|_| lattice(rng, 300, 460)).collect();
    let total: i64 = north.iter().sum();
    if total < n_south as i64 * (MIN_WIDTH + 20) {
        n_south = 2;
    }
    let south = split(rng, total, n_south, MIN_WIDTH);
    let depth_n = lattice(rng, 360, 480);
    let depth_s = lattice(rng, 340, 460);

    let mut rooms = vec![PlanRoom {
        kind: RoomKind::Hallway,
        rect: [0, depth_s, total, depth_s + hall_w],
    }];
    let mut x = 0;
    for w in &south {
        rooms.push(PlanRoom {
            kind: RoomKind::Hallway, // assigned below
            rect: [x, 0, x + w, depth_s],
        });
        x += w;
    }
    x = 0;
    let north_y = depth_s + hall_w;
    for w in &north {
        rooms.push(PlanRoom {
            kind: RoomKind::Hallway,
            rect: [x, north_y, x + w, north_y + depth_n],
        });
        x += w;
    }

    // Kinds: the bathroom is the smallest room, the living room the largest.
    let side: Vec<usize> = (1..rooms.len()).collect();
    let mut kinds = vec![RoomKind::Kitchen, RoomKind::Bedroom];
    if side.len() >= 5 {
        kinds.push(RoomKind::Office);
    }
    if side.len() >= 6 {
        kinds.push(if rng.chance(0.5) {
            RoomKind::Bedroom
        } else {
            RoomKind::DiningRoom
        });
    }
    rng.shuffle(&mut kinds);
    let area = |r: &PlanRoom| (r.rect[2] - r.rect[0]) * (r.rect[3] - r.rect[1]);
    let mut by_area = side.clone();
    by_area.sort_by_key(|&i| (area(&rooms[i]), i));
    let (smallest, largest) = (by_area[0], by_area[by_area.len() - 1]);
    rooms[smallest].kind = RoomKind::Bathroom;
    rooms[largest].kind = RoomKind::LivingRoom;
    let mut rest = kinds.into_iter();
    for &i in &side {
        if i != smallest && i != largest {
            rooms[i].kind = rest.next().unwrap_or(RoomKind::Bedroom);
        }
    }

    // Doorways: every room onto the hallway, and some neighbours to each other.
    let margin = half_wall + 15 + door / 2;
    let mut doors = Vec::new();
    for &i in &side {
        let [x0, y0, x1, y1] = rooms[i].rect;
        let line = if y0 == 0 { y1 } else { y0 };
        doors.push(PlanDoor {
            rooms: [0, i],
            axis: Axis::X,
            line,
            along: lattice(rng, x0 + margin, x1 - margin),
        });
    }
    for row in [1..=n_south, n_south + 1..=n_south + n_north] {
        let row: Vec<usize> = row.collect();
        for pair in row.windows(2) {
            let (a, b) = (pair[0], pair[1]);
            let kinds = [rooms[a].kind, rooms[b].kind];
            if kinds.contains(&RoomKind::Bathroom) {
                continue;
            }
            let social = [
                RoomKind::LivingRoom,
                RoomKind::Kitchen,
                RoomKind::DiningRoom,
            ];
            let p = if social.contains(&kinds[0]) && social.contains(&kinds[1]) {
                0.8
            } else {
                0.25
            };
            if rng.chance(p) {
                let [_, y0, x1, y1] = rooms[a].rect;
                doors.push(PlanDoor {
                    rooms: [a, b],
                    axis: Axis::Y,
                    line: x1,
                    along: lattice(rng, y0 + margin, y1 - margin),
                });
            }
        }
    }

    // Half of the houses run along y instead of x.
    if rng.chance(0.5) {
        for room in &mut rooms {
            let [x0, y0, x1, y1] = room.rect;
            room.rect = [y0, x0, y1, x1];
        }
        for door in &mut doors {
            door.axis = match door.axis {
                Axis::X => Axis::Y,
                Axis::Y => Axis::X,
            };
        }
    }
    Plan { rooms, doors }
}

fn cm(v: i64) -> f64 {
    v as f64 / 100.0
}

/// Rounds to whole centimetres.
fn round_cm(v: f64) -> f64 {
    (v * 100.0).round() / 100.0
}

// ---------------------------------------------------------------------------------------------
// Scene assembly.

fn build(seed: u64, params: &HouseParams) -> Scene {
    let mut layout_rng = Rng::stream(seed, 1);
    let mut colour_rng = Rng::stream(seed, 2);
    let plan = plan(&mut layout_rng, params);
    let half_wall_cm = (params.wall_thickness_m * 50.0).round() as i64;
    let door_cm = (params.door_width_m * 100.0).round() as i64;

    // Rooms, ids numbered per kind.
    let mut wall_paints: Vec<Swatch> = colour::WALLS.to_vec();
    colour_rng.shuffle(&mut wall_paints);
    let mut per_kind: BTreeMap<RoomKind, usize> = BTreeMap::new();
    let mut rooms = Vec::with_capacity(plan.rooms.len());
    for (i, planned) in plan.rooms.iter().enumerate() {
        let n = per_kind.entry(planned.kind).or_insert(0);
        let id = format!("{}_{n}", planned.kind.slug());
        *n += 1;
        let [x0, y0, x1, y1] = planned.rect;
        let rect = Rect::new([cm(x0), cm(y0)], [cm(x1), cm(y1)]);
        let interior = Rect::new(
            [cm(x0 + half_wall_cm), cm(y0 + half_wall_cm)],
            [cm(x1 - half_wall_cm), cm(y1 - half_wall_cm)],
        );
        let floors: &[Swatch] = match planned.kind {
            RoomKind::Bathroom => &colour::FLOORS[2..4],
            RoomKind::Kitchen => &colour::FLOORS[..4],
            RoomKind::Bedroom | RoomKind::Office => &[
                colour::FLOORS[0],
                colour::FLOORS[1],
                colour::FLOORS[4],
                colour::FLOORS[5],
            ],
            _ => &colour::FLOORS[..2],
        };
        let floor = colour_rng
            .pick(floors)
            .copied()
            .unwrap_or(colour::FLOORS[0]);
        let wall = wall_paints
            .get(i % wall_paints.len())
            .copied()
            .unwrap_or(colour::WALLS[0]);
        rooms.push(Room {
            id,
            kind: planned.kind,
            name: planned.kind.name().to_owned(),
            level: 0,
            polygon: rect.corners(),
            rect,
            interior,
            wall_colour: colour::of(wall),
            floor_colour: colour::of(floor),
        });
    }

    let doorways: Vec<Doorway> = plan
        .doors
        .iter()
        .enumerate()
        .map(|(k, door)| Doorway {
            id: format!("door:{k}"),
            rooms: [
                rooms[door.rooms[0]].id.clone(),
                rooms[door.rooms[1]].id.clone(),
            ],
            centre: match door.axis {
                Axis::X => [cm(door.along), cm(door.line)],
                Axis::Y => [cm(door.line), cm(door.along)],
            },
            width_m: cm(door_cm),
            height_m: params.door_height_m,
            wall_axis: door.axis,
        })
        .collect();

    let walls = build_walls(&plan, &rooms, params, half_wall_cm, door_cm);

    let mut counters: BTreeMap<String, usize> = BTreeMap::new();
    let mut objects = Vec::new();
    for (i, room) in rooms.iter().enumerate() {
        let doors: Vec<&Doorway> = doorways
            .iter()
            .filter(|d| d.rooms.contains(&room.id))
            .collect();
        let rng = Rng::stream(seed, 100 + i as u64);
        let mut furnisher = Furnisher::new(rng, room, &doors, &mut counters);
        furnisher.furnish(room.kind);
        objects.extend(furnisher.objects);
    }

    let mut bounds = rooms
        .first()
        .map_or(Rect::new([0.0, 0.0], [1.0, 1.0]), |r| r.rect);
    for room in &rooms {
        bounds = Rect::new(
            [
                bounds.min[0].min(room.rect.min[0]),
                bounds.min[1].min(room.rect.min[1]),
            ],
            [
                bounds.max[0].max(room.rect.max[0]),
                bounds.max[1].max(room.rect.max[1]),
            ],
        );
    }

    Scene {
        scene_id: Scene::seed_scene_id(seed),
        seed,
        generator_version: GENERATOR_VERSION,
        wall_height_m: params.wall_height_m,
        bounds,
        rooms,
        doorways,
        walls,
        objects,
    }
}

fn build_walls(
    plan: &Plan,
    rooms: &[Room],
    params: &HouseParams,
    half_wall_cm: i64,
    door_cm: i64,
) -> Vec<WallSegment> {
    let height = params.wall_height_m;
    let mut walls = Vec::new();
    for (i, (planned, room)) in plan.rooms.iter().zip(rooms).enumerate() {
        let [x0, y0, x1, y1] = planned.rect;
        for side in Side::ALL {
            let (line, from, to) = match side {
                Side::North => (y1, x0, x1),
                Side::South => (y0, x0, x1),
                Side::East => (x1, y0, y1),
                Side::West => (x0, y0, y1),
            };
            let mut openings: Vec<(i64, i64)> = plan
                .doors
                .iter()
                .filter(|d| d.rooms.contains(&i) && d.axis == side.axis() && d.line == line)
                .map(|d| (d.along - door_cm / 2, d.along + door_cm / 2))
                .collect();
            openings.sort_unstable();
            // The wall's extent across its line: this room's half of the wall.
            let (across0, across1) = match side {
                Side::North | Side::East => (line - half_wall_cm, line),
                Side::South | Side::West => (line, line + half_wall_cm),
            };
            let mut spans = Vec::new();
            let mut start = from;
            for &(a, b) in &openings {
                if a > start {
                    spans.push((start, a, false));
                }
                spans.push((a, b, true));
                start = start.max(b);
            }
            if to > start {
                spans.push((start, to, false));
            }
            for (k, (a, b, lintel)) in spans.into_iter().enumerate() {
                let (z0, z1) = if lintel {
                    (params.door_height_m, height)
                } else {
                    (0.0, height)
                };
                let (xa, xb, ya, yb) = match side.axis() {
                    Axis::X => (a, b, across0, across1),
                    Axis::Y => (across0, across1, a, b),
                };
                walls.push(WallSegment {
                    room: room.id.clone(),
                    side,
                    lintel,
                    geom: Geom {
                        name: format!("wall:{}:{}:{k}", room.id, side.letter()),
                        shape: Shape::Box {
                            half_size: [cm(xb - xa) / 2.0, cm(yb - ya) / 2.0, (z1 - z0) / 2.0],
                        },
                        centre: [cm(xa + xb) / 2.0, cm(ya + yb) / 2.0, f64::midpoint(z0, z1)],
                        colour: room.wall_colour.clone(),
                        collides: true,
                    },
                });
            }
        }
    }
    walls
}

// ---------------------------------------------------------------------------------------------
// Furniture.

/// The direction an object's front faces.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Facing {
    PosX,
    NegX,
    PosY,
    NegY,
}

impl Facing {
    fn of_side(side: Side) -> Self {
        match side {
            Side::North => Self::NegY,
            Side::South => Self::PosY,
            Side::East => Self::NegX,
            Side::West => Self::PosX,
        }
    }

    fn vector(self) -> [f64; 2] {
        match self {
            Self::PosX => [1.0, 0.0],
            Self::NegX => [-1.0, 0.0],
            Self::PosY => [0.0, 1.0],
            Self::NegY => [0.0, -1.0],
        }
    }

    fn reversed(self) -> Self {
        match self {
            Self::PosX => Self::NegX,
            Self::NegX => Self::PosX,
            Self::PosY => Self::NegY,
            Self::NegY => Self::PosY,
        }
    }

    /// The yaw in `[0, 2π)`.
    fn yaw_rad(self) -> f64 {
        use std::f64::consts::{FRAC_PI_2, PI};
        match self {
            Self::PosX => 0.0,
            Self::PosY => FRAC_PI_2,
            Self::NegX => PI,
            Self::NegY => 3.0 * FRAC_PI_2,
        }
    }

    fn along_x(self) -> bool {
        matches!(self, Self::PosX | Self::NegX)
    }

    /// World extents of a footprint `w` wide and `d` deep.
    fn extents(self, w: f64, d: f64) -> [f64; 2] {
        if self.along_x() { [d, w] } else { [w, d] }
    }
}

/// What can be placed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Bed,
    Nightstand,
    Wardrobe,
    Desk,
    Chair,
    OfficeChair,
    DiningTable,
    CoffeeTable,
    Sofa,
    Armchair,
    Tv,
    Bookshelf,
    Cabinet,
    Counter,
    Fridge,
    Stove,
    WashingMachine,
    Plant,
    Lamp,
    Rug,
    Toilet,
    Sink,
    Bathtub,
}

impl Kind {
    fn label(self) -> &'static str {
        match self {
            Self::Bed => "bed",
            Self::Nightstand => "nightstand",
            Self::Wardrobe => "wardrobe",
            Self::Desk => "desk",
            Self::Chair => "chair",
            Self::OfficeChair => "office chair",
            Self::DiningTable => "dining table",
            Self::CoffeeTable => "coffee table",
            Self::Sofa => "sofa",
            Self::Armchair => "armchair",
            Self::Tv => "tv",
            Self::Bookshelf => "bookshelf",
            Self::Cabinet => "cabinet",
            Self::Counter => "counter",
            Self::Fridge => "fridge",
            Self::Stove => "stove",
            Self::WashingMachine => "washing machine",
            Self::Plant => "plant",
            Self::Lamp => "lamp",
            Self::Rug => "rug",
            Self::Toilet => "toilet",
            Self::Sink => "sink",
            Self::Bathtub => "bathtub",
        }
    }
}

/// A part in the object's frame: `u` to its right, `v` towards its front, `z` up, from the
/// centre of its footprint on the floor.
struct LocalPart {
    name: &'static str,
    cylinder: bool,
    /// Centre `[u, v, z]`.
    centre: [f64; 3],
    /// Full size `[u, v, z]` (a cylinder's u is its diameter).
    size: [f64; 3],
    colour: Colour,
    collides: bool,
}

fn part(name: &'static str, centre: [f64; 3], size: [f64; 3], colour: &Colour) -> LocalPart {
    LocalPart {
        name,
        cylinder: false,
        centre,
        size,
        colour: colour.clone(),
        collides: true,
    }
}

fn cylinder(
    name: &'static str,
    centre: [f64; 3],
    diameter: f64,
    height: f64,
    colour: &Colour,
) -> LocalPart {
    LocalPart {
        name,
        cylinder: true,
        centre,
        size: [diameter, diameter, height],
        colour: colour.clone(),
        collides: true,
    }
}

/// Four legs of a table or chair `w` × `d`, inset by `inset`, `h` high.
fn legs(w: f64, d: f64, h: f64, side: f64, inset: f64, colour: &Colour) -> Vec<LocalPart> {
    let (u, v) = (w / 2.0 - inset, d / 2.0 - inset);
    [
        ("leg_0", -u, -v),
        ("leg_1", u, -v),
        ("leg_2", -u, v),
        ("leg_3", u, v),
    ]
    .into_iter()
    .map(|(name, pu, pv)| part(name, [pu, pv, h / 2.0], [side, side, h], colour))
    .collect()
}

/// The parts of a `kind` object `w` wide, `d` deep and `h` high.
fn parts_of(kind: Kind, [w, d, h]: [f64; 3], main: &Colour, second: &Colour) -> Vec<LocalPart> {
    let back = -d / 2.0;
    match kind {
        Kind::Bed => vec![
            part("frame", [0.0, 0.0, 0.15], [w, d, 0.3], second),
            part(
                "mattress",
                [0.0, 0.04, 0.4],
                [w - 0.06, d - 0.14, 0.2],
                main,
            ),
            part(
                "headboard",
                [0.0, back + 0.04, h / 2.0],
                [w, 0.08, h],
                second,
            ),
        ],
        Kind::Desk => vec![
            part("top", [0.0, 0.0, h - 0.02], [w, d, 0.04], main),
            part(
                "side_0",
                [-(w / 2.0 - 0.02), 0.0, (h - 0.04) / 2.0],
                [0.04, d, h - 0.04],
                main,
            ),
            part(
                "side_1",
                [w / 2.0 - 0.02, 0.0, (h - 0.04) / 2.0],
                [0.04, d, h - 0.04],
                main,
            ),
        ],
        Kind::Chair => {
            let mut parts = vec![
                part("seat", [0.0, 0.0, 0.435], [w, d, 0.05], main),
                part("back", [0.0, back + 0.025, 0.685], [w, 0.05, 0.45], main),
            ];
            parts.extend(legs(w, d, 0.41, 0.04, 0.03, main));
            parts
        }
        Kind::OfficeChair => vec![
            cylinder("base", [0.0, 0.0, 0.025], w, 0.05, second),
            cylinder("column", [0.0, 0.0, 0.24], 0.06, 0.38, second),
            cylinder("seat", [0.0, 0.0, 0.47], 0.48, 0.08, main),
            part("back", [0.0, back + 0.08, 0.78], [0.42, 0.05, 0.44], main),
        ],
        Kind::DiningTable | Kind::CoffeeTable => {
            let mut parts = vec![part("top", [0.0, 0.0, h - 0.025], [w, d, 0.05], main)];
            parts.extend(legs(w, d, h - 0.05, 0.06, 0.06, main));
            parts
        }
        Kind::Sofa | Kind::Armchair => vec![
            part("seat", [0.0, 0.0, 0.225], [w, d, 0.45], main),
            part(
                "back",
                [0.0, back + 0.1, 0.45 + (h - 0.45) / 2.0],
                [w, 0.2, h - 0.45],
                main,
            ),
            part(
                "arm_0",
                [-(w / 2.0 - 0.075), 0.1, 0.525],
                [0.15, d - 0.2, 0.15],
                main,
            ),
            part(
                "arm_1",
                [w / 2.0 - 0.075, 0.1, 0.525],
                [0.15, d - 0.2, 0.15],
                main,
            ),
        ],
        Kind::Tv => vec![
            part("stand", [0.0, 0.0, 0.25], [w, d, 0.5], second),
            part(
                "screen",
                [0.0, back + 0.1, 0.5 + (h - 0.5) / 2.0],
                [w - 0.1, 0.05, h - 0.5],
                main,
            ),
        ],
        Kind::Toilet => vec![
            part("tank", [0.0, back + 0.1, h / 2.0], [w, 0.2, h], main),
            part("bowl", [0.0, 0.1, 0.21], [w - 0.04, d - 0.2, 0.42], main),
        ],
        Kind::Plant => vec![
            cylinder("pot", [0.0, 0.0, 0.2], 0.36, 0.4, second),
            cylinder(
                "leaves",
                [0.0, 0.0, 0.4 + (h - 0.4) / 2.0],
                w,
                h - 0.4,
                main,
            ),
        ],
        Kind::Lamp => vec![
            cylinder("base", [0.0, 0.0, 0.015], 0.3, 0.03, second),
            cylinder(
                "pole",
                [0.0, 0.0, 0.03 + (h - 0.33) / 2.0],
                0.03,
                h - 0.33,
                second,
            ),
            cylinder("shade", [0.0, 0.0, h - 0.15], w, 0.3, main),
        ],
        Kind::Rug => vec![LocalPart {
            collides: false,
            ..part("rug", [0.0, 0.0, 0.005], [w, d, 0.01], main)
        }],
        Kind::Nightstand
        | Kind::Wardrobe
        | Kind::Bookshelf
        | Kind::Cabinet
        | Kind::Counter
        | Kind::Fridge
        | Kind::Stove
        | Kind::WashingMachine
        | Kind::Sink
        | Kind::Bathtub => vec![part("body", [0.0, 0.0, h / 2.0], [w, d, h], main)],
    }
}

/// A placed but not yet committed object.
#[derive(Debug, Clone, Copy)]
struct Spot {
    centre: [f64; 2],
    facing: Facing,
    /// Width, depth, height.
    size: [f64; 3],
}

impl Spot {
    fn footprint(&self) -> Rect {
        Rect::centred(self.centre, self.facing.extents(self.size[0], self.size[1]))
    }
}

struct Furnisher<'a> {
    rng: Rng,
    room_id: String,
    interior: Rect,
    /// Floor kept clear in front of doorways.
    zones: Vec<Rect>,
    /// Points just inside each doorway that must stay connected.
    door_points: Vec<[f64; 2]>,
    /// Footprints of solid objects placed so far.
    placed: Vec<Rect>,
    objects: Vec<Object>,
    counters: &'a mut BTreeMap<String, usize>,
}

impl<'a> Furnisher<'a> {
    fn new(
        rng: Rng,
        room: &Room,
        doors: &[&Doorway],
        counters: &'a mut BTreeMap<String, usize>,
    ) -> Self {
        let mut zones = Vec::new();
        let mut door_points = Vec::new();
        for door in doors {
            // Which side of this room the doorway is on, and the inward direction.
            let inward = match door.wall_axis {
                Axis::X => {
                    if (door.centre[1] - room.rect.min[1]).abs() < 1e-6 {
                        [0.0, 1.0]
                    } else {
                        [0.0, -1.0]
                    }
                }
                Axis::Y => {
                    if (door.centre[0] - room.rect.min[0]).abs() < 1e-6 {
                        [1.0, 0.0]
                    } else {
                        [-1.0, 0.0]
                    }
                }
            };
            let half = door.width_m / 2.0 + DOOR_ZONE_SIDE_M;
            let far = [
                door.centre[0] + inward[0] * DOOR_ZONE_DEPTH_M,
                door.centre[1] + inward[1] * DOOR_ZONE_DEPTH_M,
            ];
            let zone = match door.wall_axis {
                Axis::X => Rect::new(
                    [door.centre[0] - half, door.centre[1]],
                    [far[0] + half, far[1]],
                ),
                Axis::Y => Rect::new(
                    [door.centre[0], door.centre[1] - half],
                    [far[0], far[1] + half],
                ),
            };
            zones.push(zone);
            let depth = (room.interior.min[0] - room.rect.min[0]) + CHECK_RADIUS_M + 0.15;
            door_points.push([
                door.centre[0] + inward[0] * depth,
                door.centre[1] + inward[1] * depth,
            ]);
        }
        Self {
            rng,
            room_id: room.id.clone(),
            interior: room.interior,
            zones,
            door_points,
            placed: Vec::new(),
            objects: Vec::new(),
            counters,
        }
    }

    fn fits(&self, footprint: &Rect, check_placed: bool) -> bool {
        self.interior.contains_rect(footprint)
            && !self.zones.iter().any(|z| z.overlaps(footprint))
            && (!check_placed
                || !self
                    .placed
                    .iter()
                    .any(|p| p.overlaps(&footprint.expanded(0.03))))
    }

    /// Whether every doorway of the room and most of its floor stay reachable with `extra`
    /// placed as well.
    fn stays_passable(&self, extra: &Rect) -> bool {
        let mut grid = Grid::new(self.interior, CHECK_CELL_M, true);
        let i = self.interior;
        let outside = [
            Rect::new([i.min[0] - 1.0, i.min[1] - 1.0], [i.max[0] + 1.0, i.min[1]]),
            Rect::new([i.min[0] - 1.0, i.max[1]], [i.max[0] + 1.0, i.max[1] + 1.0]),
            Rect::new([i.min[0] - 1.0, i.min[1]], [i.min[0], i.max[1]]),
            Rect::new([i.max[0], i.min[1]], [i.max[0] + 1.0, i.max[1]]),
        ];
        for rect in outside
            .iter()
            .chain(&self.placed)
            .chain(std::iter::once(extra))
        {
            grid.block(&Footprint::Rect(*rect), CHECK_RADIUS_M);
        }
        let free = grid.free_count();
        let mut starts = self.door_points.iter().map(|p| {
            let (ix, iy) = grid.cell_of(*p);
            grid.index(ix, iy).filter(|&k| grid.is_free_index(k))
        });
        let Some(first) = starts.next() else {
            return true;
        };
        let Some(first) = first else {
            return false;
        };
        let seen = grid.reachable_from(first);
        if !starts.all(|s| s.is_some_and(|k| seen[k])) {
            return false;
        }
        let reached = seen.iter().filter(|s| **s).count();
        reached as f64 >= MIN_REACHABLE_SHARE * free as f64
    }

    /// Turns a spot into an object if it fits and keeps the room passable.
    fn commit(&mut self, kind: Kind, spot: Spot, main: &Colour, second: &Colour) -> Option<Spot> {
        self.commit_over(kind, spot, main, second, false)
    }

    /// [`Furnisher::commit`]; a rug with `under_furniture` may lie under placed objects.
    fn commit_over(
        &mut self,
        kind: Kind,
        spot: Spot,
        main: &Colour,
        second: &Colour,
        under_furniture: bool,
    ) -> Option<Spot> {
        let footprint = spot.footprint();
        let solid = kind != Kind::Rug;
        if !self.fits(&footprint, !under_furniture) || (solid && !self.stays_passable(&footprint)) {
            return None;
        }
        if solid {
            self.placed.push(footprint);
        }
        let label = kind.label();
        let slug = label.replace(' ', "_");
        let n = self.counters.entry(slug.clone()).or_insert(0);
        let id = format!("obj:{slug}:{n}");
        *n += 1;
        let f = spot.facing.vector();
        let right = [f[1], -f[0]];
        let parts = parts_of(kind, spot.size, main, second)
            .into_iter()
            .map(|p| {
                let [u, v, z] = p.centre;
                let centre = [
                    round_cm(spot.centre[0] + u * right[0] + v * f[0]) + 0.0,
                    round_cm(spot.centre[1] + u * right[1] + v * f[1]) + 0.0,
                    z,
                ];
                let [su, sv, sz] = p.size;
                let shape = if p.cylinder {
                    Shape::Cylinder {
                        radius_m: su / 2.0,
                        half_height_m: sz / 2.0,
                    }
                } else {
                    let [sx, sy] = spot.facing.extents(su, sv);
                    Shape::Box {
                        half_size: [sx / 2.0, sy / 2.0, sz / 2.0],
                    }
                };
                Geom {
                    name: format!("{id}:{}", p.name),
                    shape,
                    centre,
                    colour: p.colour,
                    collides: p.collides,
                }
            })
            .collect();
        let [ex, ey] = spot.facing.extents(spot.size[0], spot.size[1]);
        self.objects.push(Object {
            id,
            label: label.to_owned(),
            room: self.room_id.clone(),
            colour: main.clone(),
            position: [spot.centre[0], spot.centre[1], 0.0],
            yaw_rad: spot.facing.yaw_rad(),
            size_m: [ex, ey, spot.size[2]],
            parts,
        });
        Some(spot)
    }

    /// A spot with its back against the `side` wall, at `along` (or anywhere along it).
    fn wall_spot(&mut self, side: Side, size: [f64; 3], along: Option<f64>) -> Option<Spot> {
        const GAP: f64 = 0.02;
        let [w, d, _] = size;
        let i = self.interior;
        let facing = Facing::of_side(side);
        let (lo, hi) = match side.axis() {
            Axis::X => (i.min[0] + w / 2.0 + GAP, i.max[0] - w / 2.0 - GAP),
            Axis::Y => (i.min[1] + w / 2.0 + GAP, i.max[1] - w / 2.0 - GAP),
        };
        if hi < lo {
            return None;
        }
        let a = round_cm(
            along
                .unwrap_or_else(|| self.rng.range(lo, hi))
                .clamp(lo, hi),
        );
        let across = match side {
            Side::North => i.max[1] - GAP - d / 2.0,
            Side::South => i.min[1] + GAP + d / 2.0,
            Side::East => i.max[0] - GAP - d / 2.0,
            Side::West => i.min[0] + GAP + d / 2.0,
        };
        let centre = match side.axis() {
            Axis::X => [a, round_cm(across)],
            Axis::Y => [round_cm(across), a],
        };
        Some(Spot {
            centre,
            facing,
            size,
        })
    }

    /// Places `kind` against a wall (any of `sides`, tried in random order, several positions
    /// each).
    fn against_wall(
        &mut self,
        kind: Kind,
        size: [f64; 3],
        main: &Colour,
        second: &Colour,
    ) -> Option<(Side, Spot)> {
        let mut sides = Side::ALL;
        self.rng.shuffle(&mut sides);
        for _ in 0..6 {
            for side in sides {
                if let Some(spot) = self.wall_spot(side, size, None)
                    && let Some(spot) = self.commit(kind, spot, main, second)
                {
                    return Some((side, spot));
                }
            }
        }
        // Random positions failed: every position along every wall, 10 cm apart.
        for side in sides {
            let i = self.interior;
            let (lo, hi) = match side.axis() {
                Axis::X => (i.min[0], i.max[0]),
                Axis::Y => (i.min[1], i.max[1]),
            };
            let steps = ((hi - lo) / 0.1).floor() as usize;
            for k in 0..=steps {
                let along = lo + k as f64 * 0.1;
                if let Some(spot) = self.wall_spot(side, size, Some(along))
                    && let Some(spot) = self.commit(kind, spot, main, second)
                {
                    return Some((side, spot));
                }
            }
        }
        None
    }

    /// Places `kind` against a wall in the first of `sizes` that fits (a smaller bed, a shorter
    /// sofa or counter when the full-size one does not).
    fn against_wall_sized(
        &mut self,
        kind: Kind,
        sizes: &[[f64; 3]],
        main: &Colour,
        second: &Colour,
    ) -> Option<(Side, Spot)> {
        sizes
            .iter()
            .find_map(|&size| self.against_wall(kind, size, main, second))
    }

    /// Places `kind` free-standing, at least `margin` from the walls.
    fn free_standing(
        &mut self,
        kind: Kind,
        size: [f64; 3],
        facing: Facing,
        margin: f64,
        main: &Colour,
        second: &Colour,
    ) -> Option<Spot> {
        let i = self.interior;
        let [ex, ey] = facing.extents(size[0], size[1]);
        let (x0, x1) = (i.min[0] + margin + ex / 2.0, i.max[0] - margin - ex / 2.0);
        let (y0, y1) = (i.min[1] + margin + ey / 2.0, i.max[1] - margin - ey / 2.0);
        if x1 < x0 || y1 < y0 {
            return None;
        }
        for _ in 0..24 {
            let centre = [
                round_cm(self.rng.range(x0, x1)),
                round_cm(self.rng.range(y0, y1)),
            ];
            let spot = Spot {
                centre,
                facing,
                size,
            };
            if let Some(spot) = self.commit(kind, spot, main, second) {
                return Some(spot);
            }
        }
        None
    }

    fn colour(&mut self, palette: &[Swatch]) -> Colour {
        colour::of(
            self.rng
                .pick(palette)
                .copied()
                .unwrap_or(("grey", [128, 128, 128])),
        )
    }

    fn maybe(&mut self, p: f64) -> bool {
        self.rng.chance(p)
    }

    /// A small piece against any wall: plant, lamp, cabinet, bookshelf, armchair …
    fn extra(&mut self, kind: Kind) {
        let (size, main, second) = match kind {
            Kind::Plant => {
                let h = round_cm(self.rng.range(0.9, 1.4));
                (
                    [0.56, 0.56, h],
                    self.colour(colour::FOLIAGE),
                    self.colour(colour::POTS),
                )
            }
            Kind::Lamp => {
                let h = round_cm(self.rng.range(1.55, 1.75));
                (
                    [0.4, 0.4, h],
                    self.colour(colour::FABRICS),
                    colour::of(colour::METAL),
                )
            }
            Kind::Bookshelf => {
                let w = round_cm(self.rng.range(0.8, 1.0));
                let c = self.colour(colour::WOODS);
                ([w, 0.35, 1.8], c.clone(), c)
            }
            Kind::Armchair => {
                let c = self.colour(colour::FABRICS);
                ([0.85, 0.85, 0.85], c.clone(), c)
            }
            Kind::WashingMachine => {
                let c = self.colour(colour::APPLIANCES);
                ([0.6, 0.6, 0.85], c.clone(), c)
            }
            _ => {
                let c = self.colour(colour::WOODS);
                ([0.8, 0.45, 0.9], c.clone(), c)
            }
        };
        let kind = if matches!(
            kind,
            Kind::Plant | Kind::Lamp | Kind::Bookshelf | Kind::Armchair | Kind::WashingMachine
        ) {
            kind
        } else {
            Kind::Cabinet
        };
        self.against_wall(kind, size, &main, &second);
    }

    /// A table with chairs around it; `seats_per_side` on each long side. Table positions (and
    /// smaller tables) are tried until the table and all its chairs fit.
    fn table_with_chairs(&mut self, size: [f64; 3], seats_per_side: usize, margin: f64) {
        let i = self.interior;
        // The table's long side runs along the room's long side.
        let facing = if i.size_x() >= i.size_y() {
            Facing::PosY
        } else {
            Facing::PosX
        };
        let wood = self.colour(colour::WOODS);
        let chair_colour = if self.maybe(0.5) {
            wood.clone()
        } else {
            self.colour(colour::FABRICS)
        };
        let mut w = size[0];
        let mut fallback = None;
        while w >= 1.0 - 1e-9 {
            let size = [round_cm(w), size[1], size[2]];
            let seats = if size[0] < 1.4 {
                seats_per_side.min(1)
            } else {
                seats_per_side
            };
            let [ex, ey] = facing.extents(size[0], size[1]);
            let (x0, x1) = (i.min[0] + margin + ex / 2.0, i.max[0] - margin - ex / 2.0);
            let (y0, y1) = (i.min[1] + margin + ey / 2.0, i.max[1] - margin - ey / 2.0);
            if x0 <= x1 && y0 <= y1 {
                for _ in 0..24 {
                    let centre = [
                        round_cm(self.rng.range(x0, x1)),
                        round_cm(self.rng.range(y0, y1)),
                    ];
                    let table = Spot {
                        centre,
                        facing,
                        size,
                    };
                    if !self.fits(&table.footprint(), true) {
                        continue;
                    }
                    let chairs = Self::chairs_around(&table, seats);
                    if chairs.iter().all(|c| self.fits(&c.footprint(), true)) {
                        if self
                            .commit(Kind::DiningTable, table, &wood, &wood)
                            .is_some()
                        {
                            for chair in chairs {
                                self.commit(Kind::Chair, chair, &chair_colour, &chair_colour);
                            }
                            return;
                        }
                    } else if fallback.is_none() {
                        fallback = Some(table);
                    }
                }
            }
            w -= 0.2;
        }
        // No spot for table and chairs together: the table alone, with what chairs fit.
        if let Some(table) = fallback
            && self
                .commit(Kind::DiningTable, table, &wood, &wood)
                .is_some()
        {
            for chair in Self::chairs_around(&table, seats_per_side.min(1)) {
                self.commit(Kind::Chair, chair, &chair_colour, &chair_colour);
            }
        }
    }

    /// Chairs facing a table from both long sides.
    fn chairs_around(table: &Spot, seats_per_side: usize) -> Vec<Spot> {
        let f = table.facing.vector();
        let right = [f[1], -f[0]];
        let [w, d, _] = table.size;
        let offsets: Vec<f64> = match seats_per_side {
            0 => Vec::new(),
            1 => vec![0.0],
            2 => vec![-w / 4.0, w / 4.0],
            _ => vec![-w / 3.0, 0.0, w / 3.0],
        };
        let mut chairs = Vec::new();
        for (side, chair_facing) in [(1.0, table.facing.reversed()), (-1.0, table.facing)] {
            for &u in &offsets {
                let v = side * (d / 2.0 + 0.3);
                chairs.push(Spot {
                    centre: [
                        round_cm(table.centre[0] + u * right[0] + v * f[0]),
                        round_cm(table.centre[1] + u * right[1] + v * f[1]),
                    ],
                    facing: chair_facing,
                    size: [0.45, 0.45, 0.9],
                });
            }
        }
        chairs
    }

    /// A desk against a wall and a chair in front of it.
    fn desk_with_chair(&mut self, office: bool) {
        let w = round_cm(self.rng.range(1.1, 1.5));
        let wood = self.colour(colour::WOODS);
        let sizes = [[w, 0.7, 0.75], [1.0, 0.6, 0.75]];
        let Some((_, desk)) = self.against_wall_sized(Kind::Desk, &sizes, &wood, &wood) else {
            return;
        };
        let f = desk.facing.vector();
        let (kind, size, main, second) = if office {
            (
                Kind::OfficeChair,
                [0.6, 0.6, 1.0],
                self.colour(colour::FABRICS),
                colour::of(colour::METAL),
            )
        } else {
            (Kind::Chair, [0.45, 0.45, 0.9], wood.clone(), wood)
        };
        let v = 0.35 + 0.1 + size[1] / 2.0;
        let centre = [
            round_cm(desk.centre[0] + v * f[0]),
            round_cm(desk.centre[1] + v * f[1]),
        ];
        let spot = Spot {
            centre,
            facing: desk.facing.reversed(),
            size,
        };
        self.commit(kind, spot, &main, &second);
    }

    fn furnish(&mut self, kind: RoomKind) {
        match kind {
            RoomKind::Hallway => {
                for extra in [Kind::Plant, Kind::Cabinet, Kind::Lamp] {
                    if self.maybe(0.45) {
                        self.extra(extra);
                    }
                }
            }
            RoomKind::LivingRoom => self.living_room(),
            RoomKind::Bedroom => self.bedroom(),
            RoomKind::Kitchen => self.kitchen(),
            RoomKind::Bathroom => self.bathroom(),
            RoomKind::Office => {
                self.desk_with_chair(true);
                for (extra, p) in [
                    (Kind::Bookshelf, 0.9),
                    (Kind::Cabinet, 0.5),
                    (Kind::Plant, 0.6),
                    (Kind::Lamp, 0.4),
                    (Kind::Armchair, 0.3),
                ] {
                    if self.maybe(p) {
                        self.extra(extra);
                    }
                }
            }
            RoomKind::DiningRoom => {
                let w = round_cm(self.rng.range(1.6, 2.0));
                self.table_with_chairs([w, 0.9, 0.75], 2, 0.75);
                for (extra, p) in [(Kind::Cabinet, 0.8), (Kind::Plant, 0.6), (Kind::Lamp, 0.4)] {
                    if self.maybe(p) {
                        self.extra(extra);
                    }
                }
            }
        }
    }

    fn living_room(&mut self) {
        let fabric = self.colour(colour::FABRICS);
        let w = round_cm(self.rng.range(1.8, 2.2));
        let sizes = [[w, 0.9, 0.85], [1.5, 0.85, 0.85]];
        if let Some((side, sofa)) = self.against_wall_sized(Kind::Sofa, &sizes, &fabric, &fabric) {
            let opposite = match side {
                Side::North => Side::South,
                Side::South => Side::North,
                Side::East => Side::West,
                Side::West => Side::East,
            };
            let along = match side.axis() {
                Axis::X => sofa.centre[0],
                Axis::Y => sofa.centre[1],
            };
            let screen = colour::of(colour::SCREEN);
            let stand = self.colour(colour::WOODS);
            let tv_size = [1.2, 0.4, 1.2];
            // Facing the sofa across the room if possible: opposite it, else elsewhere on the
            // opposite wall, else anywhere.
            let mut placed = false;
            for k in 0..10 {
                let at = (k == 0).then_some(along);
                if let Some(spot) = self.wall_spot(opposite, tv_size, at)
                    && self.commit(Kind::Tv, spot, &screen, &stand).is_some()
                {
                    placed = true;
                    break;
                }
            }
            if !placed {
                self.against_wall(Kind::Tv, tv_size, &screen, &stand);
            }
            // The coffee table in front of the sofa, a rug under it.
            let f = sofa.facing.vector();
            let v = 0.45 + 0.4 + 0.275;
            let centre = [
                round_cm(sofa.centre[0] + v * f[0]),
                round_cm(sofa.centre[1] + v * f[1]),
            ];
            let wood = self.colour(colour::WOODS);
            let table = Spot {
                centre,
                facing: sofa.facing,
                size: [1.0, 0.55, 0.42],
            };
            if self
                .commit(Kind::CoffeeTable, table, &wood, &wood)
                .is_some()
                && self.maybe(0.6)
            {
                let rug_colour = self.colour(colour::FABRICS);
                let rug = Spot {
                    centre,
                    facing: sofa.facing,
                    size: [2.0, 1.4, 0.01],
                };
                self.commit_over(Kind::Rug, rug, &rug_colour, &rug_colour, true);
            }
        } else {
            let screen = colour::of(colour::SCREEN);
            let stand = self.colour(colour::WOODS);
            self.against_wall(Kind::Tv, [1.2, 0.4, 1.2], &screen, &stand);
        }
        for (extra, p) in [
            (Kind::Armchair, 0.6),
            (Kind::Bookshelf, 0.6),
            (Kind::Plant, 0.8),
            (Kind::Lamp, 0.6),
            (Kind::Cabinet, 0.3),
        ] {
            if self.maybe(p) {
                self.extra(extra);
            }
        }
    }

    fn bedroom(&mut self) {
        let widths = [1.6, 1.4, 0.9];
        let first = self.rng.below(widths.len());
        let sizes: Vec<[f64; 3]> = widths[first..].iter().map(|&w| [w, 2.05, 1.0]).collect();
        let bedding = self.colour(colour::FABRICS);
        let wood = self.colour(colour::WOODS);
        if let Some((side, bed)) = self.against_wall_sized(Kind::Bed, &sizes, &bedding, &wood) {
            let w = bed.size[0];
            let along = match side.axis() {
                Axis::X => bed.centre[0],
                Axis::Y => bed.centre[1],
            };
            // Nightstands either side of the bed's head.
            for sign in [-1.0, 1.0] {
                if self.maybe(0.8) {
                    let a = along + sign * (w / 2.0 + 0.05 + 0.225);
                    if let Some(spot) = self.wall_spot(side, [0.45, 0.4, 0.55], Some(a)) {
                        self.commit(Kind::Nightstand, spot, &wood, &wood);
                    }
                }
            }
        }
        if self.maybe(0.9) {
            let w = round_cm(self.rng.range(1.0, 1.5));
            let c = self.colour(colour::WOODS);
            self.against_wall(Kind::Wardrobe, [w, 0.6, 2.0], &c, &c);
        }
        if self.maybe(0.4) {
            self.desk_with_chair(false);
        }
        for (extra, p) in [(Kind::Lamp, 0.5), (Kind::Plant, 0.5)] {
            if self.maybe(p) {
                self.extra(extra);
            }
        }
        if self.maybe(0.4) {
            let c = self.colour(colour::FABRICS);
            let facing = if self.maybe(0.5) {
                Facing::PosX
            } else {
                Facing::PosY
            };
            self.free_standing(Kind::Rug, [1.6, 1.2, 0.01], facing, 0.3, &c, &c);
        }
    }

    fn kitchen(&mut self) {
        let i = self.interior;
        let longest = i.size_x().max(i.size_y());
        let w = round_cm(self.rng.range(1.8, 2.8).min(longest - 0.3));
        let c = self.colour(colour::WOODS);
        let sizes = [[w, 0.6, 0.9], [1.6, 0.6, 0.9], [1.2, 0.6, 0.9]];
        self.against_wall_sized(Kind::Counter, &sizes, &c, &c);
        let c = self.colour(colour::APPLIANCES);
        self.against_wall(Kind::Fridge, [0.75, 0.7, 1.8], &c, &c);
        let c = self.colour(colour::APPLIANCES);
        self.against_wall(Kind::Stove, [0.6, 0.6, 0.9], &c, &c);
        if i.area() >= 10.0 && self.maybe(0.7) {
            let w = round_cm(self.rng.range(1.2, 1.6));
            let seats = if w >= 1.4 { 2 } else { 1 };
            self.table_with_chairs([w, 0.85, 0.75], seats, 0.7);
        }
        for (extra, p) in [
            (Kind::Plant, 0.4),
            (Kind::Cabinet, 0.3),
            (Kind::WashingMachine, 0.2),
        ] {
            if self.maybe(p) {
                self.extra(extra);
            }
        }
    }

    fn bathroom(&mut self) {
        let white = colour::of(colour::PORCELAIN);
        self.against_wall(Kind::Toilet, [0.4, 0.7, 0.8], &white, &white);
        self.against_wall(Kind::Sink, [0.6, 0.45, 0.85], &white, &white);
        if self.maybe(0.7) {
            self.against_wall(Kind::Bathtub, [1.7, 0.75, 0.55], &white, &white);
        }
        for (extra, p) in [
            (Kind::Cabinet, 0.3),
            (Kind::WashingMachine, 0.3),
            (Kind::Plant, 0.3),
        ] {
            if self.maybe(p) {
                self.extra(extra);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_same_seed_gives_the_same_house() {
        assert_eq!(generate_house(7), generate_house(7));
        assert_ne!(generate_house(7), generate_house(8));
    }

    #[test]
    fn houses_have_the_required_rooms_joined_by_wide_doorways() {
        for seed in 0..40 {
            let scene = generate_house(seed);
            let kinds: Vec<RoomKind> = scene.rooms.iter().map(|r| r.kind).collect();
            for required in [
                RoomKind::Hallway,
                RoomKind::LivingRoom,
                RoomKind::Kitchen,
                RoomKind::Bedroom,
                RoomKind::Bathroom,
            ] {
                assert!(kinds.contains(&required), "seed {seed}: no {required:?}");
            }
            assert!((5..=7).contains(&scene.rooms.len()));
            // Every room has a doorway to the hallway.
            for room in scene.rooms.iter().skip(1) {
                assert!(
                    scene
                        .doorways_of(&room.id)
                        .any(|d| d.rooms.contains(&"hallway_0".to_owned())),
                    "seed {seed}: {} does not open onto the hallway",
                    room.id
                );
            }
            for door in &scene.doorways {
                assert!(door.width_m >= 0.9);
            }
            // Wall colours are distinct.
            let mut colours: Vec<&str> = scene
                .rooms
                .iter()
                .map(|r| r.wall_colour.name.as_str())
                .collect();
            colours.sort_unstable();
            colours.dedup();
            assert_eq!(colours.len(), scene.rooms.len(), "seed {seed}");
        }
    }

    #[test]
    fn rooms_get_their_furniture() {
        for seed in 0..40 {
            let scene = generate_house(seed);
            for room in &scene.rooms {
                let labels: Vec<&str> = scene
                    .objects_in(&room.id)
                    .map(|o| o.label.as_str())
                    .collect();
                let needs: &[&str] = match room.kind {
                    RoomKind::Bedroom => &["bed"],
                    RoomKind::LivingRoom => &["sofa", "tv"],
                    RoomKind::Kitchen => &["counter", "fridge"],
                    RoomKind::Bathroom => &["toilet"],
                    RoomKind::Office => &["desk"],
                    RoomKind::DiningRoom => &["dining table"],
                    RoomKind::Hallway => &[],
                };
                for need in needs {
                    assert!(
                        labels.contains(need),
                        "seed {seed}: {} has no {need}: {labels:?}",
                        room.id
                    );
                }
            }
        }
    }

    #[test]
    fn objects_stay_inside_their_room_and_apart() {
        for seed in 0..20 {
            let scene = generate_house(seed);
            for object in &scene.objects {
                let room = scene.room(&object.room).unwrap();
                assert!(
                    room.interior
                        .expanded(1e-9)
                        .contains_rect(&object.footprint()),
                    "seed {seed}: {} leaves {}",
                    object.id,
                    room.id
                );
                assert!(object.parts.iter().all(|p| p.name.starts_with(&object.id)));
            }
            let solid: Vec<&Object> = scene.objects.iter().filter(|o| o.label != "rug").collect();
            for (k, a) in solid.iter().enumerate() {
                for b in &solid[k + 1..] {
                    assert!(
                        !a.footprint().overlaps(&b.footprint()),
                        "seed {seed}: {} overlaps {}",
                        a.id,
                        b.id
                    );
                }
            }
        }
    }

    #[test]
    fn invalid_parameters_are_refused() {
        let narrow = HouseParams {
            door_width_m: 0.8,
            ..HouseParams::default()
        };
        assert!(generate_house_with(1, &narrow).is_err());
        assert!(generate_house_with(1, &HouseParams::default()).is_ok());
    }
}
