//! Worlds: the description of a scene (rooms, doorways, walls, labelled objects), procedural
//! houses generated from a seed, and the MJCF that `MuJoCo` loads.
//!
//! Coordinates are the simulator's world frame (DESIGN §4): right-handed, z up, metres. The
//! floor is `z = 0`. Everything in a [`Scene`] is an axis-aligned box or an upright cylinder, so
//! the ground truth can rasterise it exactly.

pub mod colour;
pub mod house;
pub mod mesh_scene;
pub mod mjcf;
pub mod storey;

use serde::{Deserialize, Serialize};

pub use colour::Colour;
pub use house::{HouseParams, generate_house};

/// The version of the house generator; bumped whenever the same seed would give another house.
pub const GENERATOR_VERSION: u32 = 1;

/// The prefix of scene ids of generated houses: `gta:seed:<N>`.
pub const SEED_SCENE_PREFIX: &str = "gta:seed:";

/// Errors from building or reading scenes.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// House parameters that cannot give a house the vehicles can use.
    #[error("invalid house parameters: {0}")]
    InvalidParams(String),
}

/// An axis-aligned rectangle on the floor plane.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Rect {
    /// The corner with the smallest x and y.
    pub min: [f64; 2],
    /// The corner with the largest x and y.
    pub max: [f64; 2],
}

impl Rect {
    /// The rectangle between two corners, in any order.
    pub fn new(a: [f64; 2], b: [f64; 2]) -> Self {
        Self {
            min: [a[0].min(b[0]), a[1].min(b[1])],
            max: [a[0].max(b[0]), a[1].max(b[1])],
        }
    }

    /// The rectangle with this centre and these full extents.
    pub fn centred(centre: [f64; 2], size: [f64; 2]) -> Self {
        Self::new(
            [centre[0] - size[0] / 2.0, centre[1] - size[1] / 2.0],
            [centre[0] + size[0] / 2.0, centre[1] + size[1] / 2.0],
        )
    }

    /// Extent along x.
    pub fn size_x(&self) -> f64 {
        self.max[0] - self.min[0]
    }

    /// Extent along y.
    pub fn size_y(&self) -> f64 {
        self.max[1] - self.min[1]
    }

    /// Area in square metres.
    pub fn area(&self) -> f64 {
        self.size_x() * self.size_y()
    }

    /// The centre point.
    pub fn centre(&self) -> [f64; 2] {
        [
            f64::midpoint(self.min[0], self.max[0]),
            f64::midpoint(self.min[1], self.max[1]),
        ]
    }

    /// Whether `p` lies inside or on the boundary.
    pub fn contains(&self, p: [f64; 2]) -> bool {
        p[0] >= self.min[0] && p[0] <= self.max[0] && p[1] >= self.min[1] && p[1] <= self.max[1]
    }

    /// Whether `other` lies entirely inside this rectangle (boundaries may touch).
    pub fn contains_rect(&self, other: &Rect) -> bool {
        self.contains(other.min) && self.contains(other.max)
    }

    /// Whether the interiors of the two rectangles overlap (touching edges do not).
    pub fn overlaps(&self, other: &Rect) -> bool {
        self.min[0] < other.max[0]
            && other.min[0] < self.max[0]
            && self.min[1] < other.max[1]
            && other.min[1] < self.max[1]
    }

    /// The rectangle grown by `m` on every side (shrunk for negative `m`).
    #[must_use]
    pub fn expanded(&self, m: f64) -> Self {
        Self {
            min: [self.min[0] - m, self.min[1] - m],
            max: [self.max[0] + m, self.max[1] + m],
        }
    }

    /// The four corners, counter-clockwise from `min`.
    pub fn corners(&self) -> Vec<[f64; 2]> {
        vec![
            self.min,
            [self.max[0], self.min[1]],
            self.max,
            [self.min[0], self.max[1]],
        ]
    }

    /// The distance from `p` to the rectangle (0 inside).
    pub fn distance_to(&self, p: [f64; 2]) -> f64 {
        let dx = (self.min[0] - p[0]).max(0.0).max(p[0] - self.max[0]);
        let dy = (self.min[1] - p[1]).max(0.0).max(p[1] - self.max[1]);
        dx.hypot(dy)
    }
}

/// What a room is used for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RoomKind {
    /// The corridor the other rooms open onto.
    Hallway,
    /// Living room: sofa, TV, coffee table.
    LivingRoom,
    /// Kitchen: counter, stove, fridge.
    Kitchen,
    /// Bedroom: bed, nightstands, wardrobe.
    Bedroom,
    /// Bathroom: toilet, sink, bathtub.
    Bathroom,
    /// Office: desk, office chair, bookshelf.
    Office,
    /// Dining room: dining table and chairs.
    DiningRoom,
}

impl RoomKind {
    /// The name an instruction uses ("living room").
    pub fn name(self) -> &'static str {
        match self {
            Self::Hallway => "hallway",
            Self::LivingRoom => "living room",
            Self::Kitchen => "kitchen",
            Self::Bedroom => "bedroom",
            Self::Bathroom => "bathroom",
            Self::Office => "office",
            Self::DiningRoom => "dining room",
        }
    }

    /// The name as an identifier ("`living_room`").
    pub fn slug(self) -> &'static str {
        match self {
            Self::Hallway => "hallway",
            Self::LivingRoom => "living_room",
            Self::Kitchen => "kitchen",
            Self::Bedroom => "bedroom",
            Self::Bathroom => "bathroom",
            Self::Office => "office",
            Self::DiningRoom => "dining_room",
        }
    }
}

/// A room: a rectangle of floor bounded by walls (the rectangle runs to the middle of its walls).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Room {
    /// Unique id, the kind's slug and a number (`bedroom_0`).
    pub id: String,
    /// What the room is.
    pub kind: RoomKind,
    /// The name an instruction uses ("bedroom").
    pub name: String,
    /// The storey, 0 for the ground floor (only one storey so far).
    pub level: u32,
    /// The room's extent, to the middle of its walls.
    pub rect: Rect,
    /// The same extent as a counter-clockwise polygon (kept for non-rectangular rooms later).
    pub polygon: Vec<[f64; 2]>,
    /// The floor inside the walls, where objects and vehicles can be.
    pub interior: Rect,
    /// The colour of the room's side of its walls.
    pub wall_colour: Colour,
    /// The colour of its floor.
    pub floor_colour: Colour,
}

/// The direction a wall runs in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Axis {
    /// Along x (a wall at constant y).
    X,
    /// Along y (a wall at constant x).
    Y,
}

/// An opening in the wall between two rooms.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Doorway {
    /// Unique id (`door:3`).
    pub id: String,
    /// The ids of the two rooms it joins.
    pub rooms: [String; 2],
    /// The middle of the opening, on the wall's centre line.
    pub centre: [f64; 2],
    /// The clear width of the opening.
    pub width_m: f64,
    /// The clear height of the opening (a lintel fills the wall above it).
    pub height_m: f64,
    /// The direction of the wall it is cut into.
    pub wall_axis: Axis,
}

/// A side of a rectangular room.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Side {
    /// The wall at the room's largest y.
    North,
    /// The wall at the room's smallest y.
    South,
    /// The wall at the room's largest x.
    East,
    /// The wall at the room's smallest x.
    West,
}

impl Side {
    /// All four sides.
    pub const ALL: [Side; 4] = [Side::North, Side::South, Side::East, Side::West];

    /// One letter, for geom names.
    pub fn letter(self) -> char {
        match self {
            Self::North => 'n',
            Self::South => 's',
            Self::East => 'e',
            Self::West => 'w',
        }
    }

    /// The direction the wall runs in.
    pub fn axis(self) -> Axis {
        match self {
            Self::North | Self::South => Axis::X,
            Self::East | Self::West => Axis::Y,
        }
    }

    /// The unit vector from the wall into the room.
    pub fn inward(self) -> [f64; 2] {
        match self {
            Self::North => [0.0, -1.0],
            Self::South => [0.0, 1.0],
            Self::East => [-1.0, 0.0],
            Self::West => [1.0, 0.0],
        }
    }
}

/// The shape of a geom; boxes are axis-aligned, cylinders upright.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Shape {
    /// An axis-aligned box.
    Box {
        /// Half the extent along x, y and z.
        half_size: [f64; 3],
    },
    /// An upright cylinder.
    Cylinder {
        /// Radius.
        radius_m: f64,
        /// Half the height.
        half_height_m: f64,
    },
}

/// One primitive of the scene as `MuJoCo` sees it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Geom {
    /// The MJCF geom name (`wall:kitchen_0:n:1`, `obj:sofa:0:seat`).
    pub name: String,
    /// Its shape.
    pub shape: Shape,
    /// Its centre in the world frame.
    pub centre: [f64; 3],
    /// Its colour.
    pub colour: Colour,
    /// Whether it collides (rugs and floor finishes do not, and are no obstacles).
    pub collides: bool,
}

impl Geom {
    /// The lowest and highest z it occupies.
    pub fn z_range(&self) -> [f64; 2] {
        let half = match self.shape {
            Shape::Box { half_size } => half_size[2],
            Shape::Cylinder { half_height_m, .. } => half_height_m,
        };
        [self.centre[2] - half, self.centre[2] + half]
    }

    /// Its outline on the floor plane.
    pub fn footprint(&self) -> Footprint {
        let c = [self.centre[0], self.centre[1]];
        match self.shape {
            Shape::Box { half_size } => {
                Footprint::Rect(Rect::centred(c, [2.0 * half_size[0], 2.0 * half_size[1]]))
            }
            Shape::Cylinder { radius_m, .. } => Footprint::Circle {
                centre: c,
                radius_m,
            },
        }
    }
}

/// The outline of a geom on the floor plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Footprint {
    /// An axis-aligned rectangle.
    Rect(Rect),
    /// A disc.
    Circle {
        /// Its centre.
        centre: [f64; 2],
        /// Its radius.
        radius_m: f64,
    },
}

impl Footprint {
    /// The distance from `p` to the outline's area (0 inside).
    pub fn distance_to(&self, p: [f64; 2]) -> f64 {
        match *self {
            Self::Rect(r) => r.distance_to(p),
            Self::Circle { centre, radius_m } => {
                ((p[0] - centre[0]).hypot(p[1] - centre[1]) - radius_m).max(0.0)
            }
        }
    }

    /// The smallest axis-aligned rectangle around it.
    pub fn bounds(&self) -> Rect {
        match *self {
            Self::Rect(r) => r,
            Self::Circle { centre, radius_m } => {
                Rect::centred(centre, [2.0 * radius_m, 2.0 * radius_m])
            }
        }
    }
}

/// A wall segment: a box on one side of a room's boundary, in that room's colour.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WallSegment {
    /// The room whose wall this is.
    pub room: String,
    /// Which of the room's walls.
    pub side: Side,
    /// Whether it is the part above a doorway.
    pub lintel: bool,
    /// The box.
    pub geom: Geom,
}

/// A piece of furniture or an object, made of one or more geoms.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Object {
    /// Unique id and MJCF body name: `obj:<label>:<n>` (`obj:coffee_table:0`).
    pub id: String,
    /// What it is, as an instruction says it ("coffee table").
    pub label: String,
    /// The id of the room it stands in.
    pub room: String,
    /// Its main colour (the fabric of a sofa, the shade of a lamp).
    pub colour: Colour,
    /// The centre of its footprint on the floor (`z = 0`).
    pub position: [f64; 3],
    /// The direction its front faces, counter-clockwise from +x (a multiple of π/2).
    pub yaw_rad: f64,
    /// The extent of its bounding box along world x, y and z.
    pub size_m: [f64; 3],
    /// Its geoms, in world coordinates.
    pub parts: Vec<Geom>,
}

impl Object {
    /// Its bounding rectangle on the floor.
    pub fn footprint(&self) -> Rect {
        Rect::centred(
            [self.position[0], self.position[1]],
            [self.size_m[0], self.size_m[1]],
        )
    }
}

/// A whole scene: what `MuJoCo` simulates and what the ground truth and episodes are built from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    /// The scene id used in episode files (`gta:seed:42`).
    pub scene_id: String,
    /// The seed it was generated from.
    pub seed: u64,
    /// [`GENERATOR_VERSION`] of the generator that made it.
    pub generator_version: u32,
    /// The height of the walls.
    pub wall_height_m: f64,
    /// The rectangle around all rooms.
    pub bounds: Rect,
    /// The rooms; the hallway first.
    pub rooms: Vec<Room>,
    /// The openings between rooms.
    pub doorways: Vec<Doorway>,
    /// The walls, each room's own side of each boundary.
    pub walls: Vec<WallSegment>,
    /// Furniture and objects.
    pub objects: Vec<Object>,
}

impl Scene {
    /// The scene id of the house generated from `seed`.
    pub fn seed_scene_id(seed: u64) -> String {
        format!("{SEED_SCENE_PREFIX}{seed}")
    }

    /// The seed in a scene id of the form `gta:seed:N`, if it is one.
    pub fn parse_seed_scene_id(scene_id: &str) -> Option<u64> {
        scene_id.strip_prefix(SEED_SCENE_PREFIX)?.parse().ok()
    }

    /// The room that contains `p`; on a boundary, the first in [`Scene::rooms`].
    pub fn room_at(&self, p: [f64; 2]) -> Option<&Room> {
        self.rooms.iter().find(|room| room.rect.contains(p))
    }

    /// The room with this id.
    pub fn room(&self, id: &str) -> Option<&Room> {
        self.rooms.iter().find(|room| room.id == id)
    }

    /// The object with this id.
    pub fn object(&self, id: &str) -> Option<&Object> {
        self.objects.iter().find(|object| object.id == id)
    }

    /// The objects standing in a room.
    pub fn objects_in<'a>(&'a self, room_id: &'a str) -> impl Iterator<Item = &'a Object> + 'a {
        self.objects
            .iter()
            .filter(move |object| object.room == room_id)
    }

    /// The doorways of a room.
    pub fn doorways_of<'a>(&'a self, room_id: &'a str) -> impl Iterator<Item = &'a Doorway> + 'a {
        self.doorways
            .iter()
            .filter(move |door| door.rooms.iter().any(|r| r == room_id))
    }

    /// The object whose geom has this MJCF name (`obj:sofa:0:seat` → the sofa).
    pub fn object_of_geom(&self, geom_name: &str) -> Option<&Object> {
        self.objects.iter().find(|object| {
            geom_name
                .strip_prefix(object.id.as_str())
                .is_some_and(|rest| rest.is_empty() || rest.starts_with(':'))
        })
    }

    /// Every geom that collides: walls and solid object parts (not floors or rugs).
    pub fn solid_geoms(&self) -> impl Iterator<Item = &Geom> {
        self.walls
            .iter()
            .map(|wall| &wall.geom)
            .chain(self.objects.iter().flat_map(|object| object.parts.iter()))
            .filter(|geom| geom.collides)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rect_geometry() {
        let r = Rect::new([2.0, 3.0], [0.0, 1.0]);
        assert_eq!(r.min, [0.0, 1.0]);
        assert_eq!(r.area(), 4.0);
        assert_eq!(r.centre(), [1.0, 2.0]);
        assert!(r.contains([0.0, 1.0]) && !r.contains([2.1, 2.0]));
        assert_eq!(r.distance_to([1.0, 2.0]), 0.0);
        assert!((r.distance_to([5.0, 7.0]) - 5.0).abs() < 1e-12);
        let touching = Rect::new([2.0, 1.0], [3.0, 3.0]);
        assert!(!r.overlaps(&touching));
        assert!(r.overlaps(&touching.expanded(0.01)));
        assert!(r.expanded(0.5).contains_rect(&r));
    }

    #[test]
    fn seed_scene_ids_round_trip() {
        assert_eq!(Scene::seed_scene_id(42), "gta:seed:42");
        assert_eq!(Scene::parse_seed_scene_id("gta:seed:42"), Some(42));
        assert_eq!(Scene::parse_seed_scene_id("mp3d/x/x.glb"), None);
        assert_eq!(Scene::parse_seed_scene_id("gta:seed:-1"), None);
    }

    #[test]
    fn footprints_measure_distance_from_their_outline() {
        let disc = Footprint::Circle {
            centre: [0.0, 0.0],
            radius_m: 1.0,
        };
        assert!((disc.distance_to([3.0, 0.0]) - 2.0).abs() < 1e-12);
        assert_eq!(disc.distance_to([0.5, 0.0]), 0.0);
        assert_eq!(disc.bounds(), Rect::new([-1.0, -1.0], [1.0, 1.0]));
    }
}
