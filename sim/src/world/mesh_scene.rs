//! Static scenes from triangle meshes (OBJ, with an optional `.mtl` for colours), for users who
//! have real scans: a small OBJ parser, the scene's MJCF, and its ground-truth grids.
//!
//! The parser reads `v`, `vt`, `vn` (texture coordinates and normals are read and checked but
//! not used), `f` (triangles, quads and polygons, fan-triangulated; `v`, `v/vt`, `v//vn`,
//! `v/vt/vn`; negative indices count back from the last vertex), `o` / `g` (group names),
//! `usemtl` and `mtllib` (the `Kd` colour of each material). Anything else is ignored. Errors
//! name the file and the line.
//!
//! Collisions: `MuJoCo` collides a mesh geom as its convex hull, so one mesh for a whole scan
//! would fill every room. Each `o`/`g`/`usemtl` group is therefore split into its connected
//! pieces (triangles sharing vertices), and each piece becomes one mesh geom, which collides as
//! the hull of that piece. Scans made of separate convex-ish parts (walls, boxes, furniture) then
//! collide as they look; the limit is a connected piece that is not convex (an L-shaped wall
//! welded to the floor in one piece, say): its hull is solid, so a doorway inside one piece is
//! closed to physics (the ground truth, which works on the triangles, still sees it open). Split
//! such scans per wall before loading. A flat piece (a floor quad) has no hull volume: it is
//! given a thickness of [`FLAT_THICKNESS_M`] below its plane.
//!
//! The floor: a scan's origin is rarely on its floor (a camera's start pose, say), so the scene
//! is moved down to put its floor at `z = 0`, where the vehicles start and the grids are made:
//! by the sidecar's `floor_z`, or by the height of the largest low level surface
//! ([`detect_floor_z`]).
//!
//! Ground truth ([`MeshTruth`]): a cell of a vehicle's grid is floor if a ray cast down from
//! the cell hits a level triangle near `z = 0`, and blocked if any triangle
//! enters the vehicle's height band within its inflation (triangles clipped to the band,
//! projected on the floor plane), or if the cell is inside a closed piece (the first surface a
//! ray cast up from the band meets faces up: this needs outward-facing, counter-clockwise faces,
//! the OBJ convention; a scan with flipped faces has its furniture hollow). Bumps lower than [`FLOOR_CLEARANCE_M`] are not obstacles. This
//! is a brute-force rasteriser (every triangle against the cells under it), fine for scenes of
//! up to some 10⁵ triangles; there is no BVH.
//!
//! Annotations come from a sidecar `FILE.gta.json` beside `FILE.obj` ([`Sidecar`]): how to load
//! the mesh (`scale`, `up`), rooms as named polygons, objects with labels, colours and positions,
//! all in the simulator's frame (z up) after scaling.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::Rect;
use crate::truth::grid::Grid;
use crate::truth::{CELL_M, NavGrid, Vehicle};

/// The thickness given to flat pieces so that `MuJoCo` has a hull to collide with.
pub const FLAT_THICKNESS_M: f64 = 0.02;

/// Geometry lower than this over the floor does not block a vehicle.
pub const FLOOR_CLEARANCE_M: f64 = 0.05;

/// Errors from reading a mesh scene.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// A line of an OBJ or MTL file is malformed.
    #[error("{path}:{line}: {message}")]
    Parse {
        /// The file.
        path: String,
        /// The line, from 1.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// The sidecar JSON is malformed.
    #[error("{path}: {source}")]
    Sidecar {
        /// The file.
        path: String,
        /// The cause.
        source: serde_json::Error,
    },
    /// The mesh has no faces.
    #[error("{0}: the mesh has no faces")]
    Empty(String),
    /// The sidecar's `floor_z` is not a finite number of metres.
    #[error("{scene_id}: the sidecar's floor_z {floor_z} is not a finite height in metres")]
    BadFloor {
        /// The scene.
        scene_id: String,
        /// The value given.
        floor_z: f64,
    },
}

/// Which axis of the file points up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum UpAxis {
    /// Z up, as the simulator (no change).
    #[default]
    Z,
    /// Y up, as most scans and OBJ exporters: `(x, y, z)` becomes `(x, −z, y)`.
    Y,
}

/// A run of faces with one name and one material.
#[derive(Debug, Clone, PartialEq)]
pub struct Group {
    /// The `o` / `g` name (`default` before any).
    pub name: String,
    /// The `usemtl` material, if any.
    pub material: Option<String>,
    /// Triangles, as indices into [`Obj::vertices`].
    pub triangles: Vec<[usize; 3]>,
}

/// A parsed OBJ file.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Obj {
    /// Vertex positions as written.
    pub vertices: Vec<[f64; 3]>,
    /// Texture coordinates (read, not used).
    pub tex_coords: usize,
    /// Normals (read, not used).
    pub normals: usize,
    /// The face groups, in file order (empty ones dropped).
    pub groups: Vec<Group>,
    /// The `mtllib` files named.
    pub mtllibs: Vec<String>,
}

fn parse_err(path: &str, line: usize, message: impl Into<String>) -> Error {
    Error::Parse {
        path: path.to_owned(),
        line,
        message: message.into(),
    }
}

fn floats<const N: usize>(path: &str, line: usize, words: &[&str]) -> Result<[f64; N], Error> {
    let mut out = [0.0_f64; N];
    if words.len() < N {
        return Err(parse_err(
            path,
            line,
            format!("expected {N} numbers, found {}", words.len()),
        ));
    }
    for (o, w) in out.iter_mut().zip(words) {
        *o = w
            .parse()
            .map_err(|_| parse_err(path, line, format!("not a number: {w:?}")))?;
        if !o.is_finite() {
            return Err(parse_err(path, line, format!("not a finite number: {w:?}")));
        }
    }
    Ok(out)
}

/// Parses OBJ text; `path` names it in errors.
pub fn parse_obj(text: &str, path: &str) -> Result<Obj, Error> {
    let mut obj = Obj::default();
    let mut current = Group {
        name: "default".to_owned(),
        material: None,
        triangles: Vec::new(),
    };
    for (k, raw) in text.lines().enumerate() {
        let line = k + 1;
        let content = raw.split('#').next().unwrap_or("").trim();
        let mut words = content.split_whitespace();
        let Some(keyword) = words.next() else {
            continue;
        };
        let rest: Vec<&str> = words.collect();
        match keyword {
            "v" => obj.vertices.push(floats::<3>(path, line, &rest)?),
            "vt" => {
                floats::<1>(path, line, &rest)?;
                obj.tex_coords += 1;
            }
            "vn" => {
                floats::<3>(path, line, &rest)?;
                obj.normals += 1;
            }
            "f" => {
                if rest.len() < 3 {
                    return Err(parse_err(
                        path,
                        line,
                        format!("a face needs at least 3 vertices, found {}", rest.len()),
                    ));
                }
                let mut idx = Vec::with_capacity(rest.len());
                for w in &rest {
                    idx.push(face_index(path, line, w, &obj)?);
                }
                for i in 1..idx.len() - 1 {
                    current.triangles.push([idx[0], idx[i], idx[i + 1]]);
                }
            }
            "o" | "g" | "usemtl" => {
                let name = rest.join(" ");
                let next = Group {
                    name: if keyword == "usemtl" {
                        current.name.clone()
                    } else if name.is_empty() {
                        "default".to_owned()
                    } else {
                        name.clone()
                    },
                    material: if keyword == "usemtl" {
                        (!name.is_empty()).then_some(name)
                    } else {
                        current.material.clone()
                    },
                    triangles: Vec::new(),
                };
                let done = std::mem::replace(&mut current, next);
                if !done.triangles.is_empty() {
                    obj.groups.push(done);
                }
            }
            "mtllib" => obj.mtllibs.extend(rest.iter().map(|s| (*s).to_owned())),
            _ => {}
        }
    }
    if !current.triangles.is_empty() {
        obj.groups.push(current);
    }
    Ok(obj)
}

fn face_index(path: &str, line: usize, word: &str, obj: &Obj) -> Result<usize, Error> {
    let v = word.split('/').next().unwrap_or("");
    let i: i64 = v
        .parse()
        .map_err(|_| parse_err(path, line, format!("bad face vertex {word:?}")))?;
    let n = obj.vertices.len();
    let resolved = match i {
        0 => None,
        i if i > 0 => usize::try_from(i - 1).ok(),
        i => usize::try_from(i.unsigned_abs())
            .ok()
            .and_then(|back| n.checked_sub(back)),
    };
    match resolved {
        Some(r) if r < n => Ok(r),
        _ => Err(parse_err(
            path,
            line,
            format!("face vertex {i} is out of range (there are {n} vertices so far)"),
        )),
    }
}

/// Parses MTL text: each material's `Kd` colour (materials without `Kd` are grey).
pub fn parse_mtl(text: &str, path: &str) -> Result<BTreeMap<String, [f64; 3]>, Error> {
    let mut out = BTreeMap::new();
    let mut current: Option<String> = None;
    for (k, raw) in text.lines().enumerate() {
        let line = k + 1;
        let content = raw.split('#').next().unwrap_or("").trim();
        let mut words = content.split_whitespace();
        let Some(keyword) = words.next() else {
            continue;
        };
        let rest: Vec<&str> = words.collect();
        match keyword {
            "newmtl" => {
                let name = rest.join(" ");
                if name.is_empty() {
                    return Err(parse_err(path, line, "newmtl without a name"));
                }
                out.insert(name.clone(), [0.7, 0.7, 0.7]);
                current = Some(name);
            }
            "Kd" => {
                let name = current
                    .as_ref()
                    .ok_or_else(|| parse_err(path, line, "Kd before any newmtl"))?;
                let kd = floats::<3>(path, line, &rest)?;
                out.insert(name.clone(), kd.map(|c| c.clamp(0.0, 1.0)));
            }
            _ => {}
        }
    }
    Ok(out)
}

/// A room of the sidecar: a named polygon on the floor plane.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SidecarRoom {
    /// Its name ("kitchen").
    pub name: String,
    /// Its outline, `[x, y]` corners in order.
    pub polygon: Vec<[f64; 2]>,
}

/// An object of the sidecar.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SidecarObject {
    /// What it is ("sofa").
    pub label: String,
    /// Its colour name, if any.
    #[serde(default)]
    pub colour: Option<String>,
    /// Where it is.
    pub position: [f64; 3],
}

/// `FILE.gta.json`: how to load `FILE.obj`, and its annotations.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Sidecar {
    /// Metres per file unit.
    #[serde(default = "one")]
    pub scale: f64,
    /// The file's up axis.
    #[serde(default)]
    pub up: UpAxis,
    /// The floor's height in the file (metres, after `scale` and `up`); absent: found from the
    /// geometry ([`detect_floor_z`]). The scene is moved down by it, so that its floor lies at
    /// `z = 0` like a generated house's; the rooms and objects here are given before that move.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub floor_z: Option<f64>,
    /// Named rooms.
    #[serde(default)]
    pub rooms: Vec<SidecarRoom>,
    /// Labelled objects.
    #[serde(default)]
    pub objects: Vec<SidecarObject>,
}

fn one() -> f64 {
    1.0
}

/// One connected piece of a group: one mesh geom.
#[derive(Debug, Clone, PartialEq)]
pub struct Piece {
    /// The geom's name: `mesh:<group>:<k>`.
    pub name: String,
    /// Its colour.
    pub rgb: [f64; 3],
    /// Its vertices (world frame).
    pub vertices: Vec<[f64; 3]>,
    /// Its triangles, into `vertices`.
    pub triangles: Vec<[usize; 3]>,
}

/// A mesh scene: the pieces in the world frame and the annotations.
#[derive(Debug, Clone, PartialEq)]
pub struct MeshScene {
    /// The scene id: the OBJ's path as given.
    pub scene_id: String,
    /// The pieces.
    pub pieces: Vec<Piece>,
    /// The annotations and load options.
    pub sidecar: Sidecar,
    /// The floor-plane bounds of all the geometry.
    pub bounds: Rect,
    /// How far the file's geometry (and the sidecar's objects) was moved down to put the floor
    /// at `z = 0`.
    pub floor_offset_m: f64,
}

/// The height of the floor among `triangles` (world frame, z up): of the upward-facing level
/// triangles, binned by height at 5 cm, the lowest bin with at least half the area of the
/// largest (so a ceiling slab's top as large as the floor does not win, nor a few low steps);
/// `None` without level, upward-facing geometry.
pub fn detect_floor_z(triangles: impl IntoIterator<Item = [[f64; 3]; 3]>) -> Option<f64> {
    const BIN_M: f64 = 0.05;
    let mut area: BTreeMap<i64, (f64, f64)> = BTreeMap::new();
    for t in triangles {
        let n = cross(sub(t[1], t[0]), sub(t[2], t[0]));
        let len = dot(n, n).sqrt();
        if len <= 1e-12 || n[2] / len < 0.95 {
            continue;
        }
        let z = (t[0][2] + t[1][2] + t[2][2]) / 3.0;
        let e = area.entry((z / BIN_M).round() as i64).or_default();
        e.0 += len / 2.0;
        e.1 += z * len / 2.0;
    }
    let largest = area.values().map(|a| a.0).fold(0.0, f64::max);
    area.values()
        .find(|a| a.0 > 0.0 && a.0 >= largest / 2.0)
        .map(|&(a, za)| za / a)
}

/// Whether `p` lies inside a polygon (any simple polygon; even-odd rule).
pub fn polygon_contains(poly: &[[f64; 2]], p: [f64; 2]) -> bool {
    let mut inside = false;
    for i in 0..poly.len() {
        let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
        if (a[1] > p[1]) != (b[1] > p[1]) {
            let x = a[0] + (p[1] - a[1]) / (b[1] - a[1]) * (b[0] - a[0]);
            if p[0] < x {
                inside = !inside;
            }
        }
    }
    inside
}

/// The bounding rectangle of a polygon.
fn polygon_bounds(poly: &[[f64; 2]]) -> Rect {
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in poly {
        for i in 0..2 {
            lo[i] = lo[i].min(p[i]);
            hi[i] = hi[i].max(p[i]);
        }
    }
    Rect::new(lo, hi)
}

impl MeshScene {
    /// The annotated room `p` is in (the first whose polygon contains it).
    pub fn room_at(&self, p: [f64; 2]) -> Option<&SidecarRoom> {
        self.sidecar
            .rooms
            .iter()
            .find(|r| polygon_contains(&r.polygon, p))
    }

    /// The navigable cell of `grid` nearest the middle of the first annotated room that has
    /// one (inside its polygon); without such a room, the navigable cell nearest the middle of
    /// the whole mesh.
    pub fn start_point(&self, grid: &NavGrid) -> Option<[f64; 2]> {
        let nearest = |rect: &Rect, keep: &dyn Fn([f64; 2]) -> bool| {
            let target = rect.centre();
            let g = grid.grid();
            let (x0, y0) = g.cell_of(rect.min);
            let (x1, y1) = g.cell_of(rect.max);
            let mut best: Option<([f64; 2], f64)> = None;
            for iy in y0..=y1 {
                for ix in x0..=x1 {
                    let c = g.centre(ix, iy);
                    if !g.is_free(ix, iy) || !keep(c) {
                        continue;
                    }
                    let d = (c[0] - target[0]).hypot(c[1] - target[1]);
                    if best.is_none_or(|(_, bd)| d < bd) {
                        best = Some((c, d));
                    }
                }
            }
            best.map(|(c, _)| c)
        };
        self.sidecar
            .rooms
            .iter()
            .find_map(|r| {
                nearest(&polygon_bounds(&r.polygon), &|c| {
                    polygon_contains(&r.polygon, c)
                })
            })
            .or_else(|| nearest(&self.bounds, &|_| true))
    }
}

/// The sidecar path of an OBJ: `FILE.gta.json` beside `FILE.obj`.
pub fn sidecar_path(obj: &Path) -> PathBuf {
    obj.with_extension("gta.json")
}

fn read(path: &Path) -> Result<String, Error> {
    std::fs::read_to_string(path).map_err(|source| Error::Io {
        path: path.display().to_string(),
        source,
    })
}

/// Whether a scene id names a mesh file (`*.obj`).
pub fn is_mesh_scene_id(scene_id: &str) -> bool {
    Path::new(scene_id)
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("obj"))
}

/// The file a mesh `scene_id` of an episode file names: an absolute path as it is; a relative
/// one under `scenes_dir` when given, else beside the episode file when it exists there, else as
/// given (from the working directory).
pub fn resolve(scene_id: &str, episode_file: Option<&Path>, scenes_dir: Option<&Path>) -> PathBuf {
    let id = Path::new(scene_id);
    if id.is_absolute() {
        return id.to_owned();
    }
    if let Some(dir) = scenes_dir {
        return dir.join(id);
    }
    if let Some(beside) = episode_file
        .and_then(Path::parent)
        .map(|dir| dir.join(id))
        .filter(|p| p.exists())
    {
        return beside;
    }
    id.to_owned()
}

/// Loads `path` (its `.mtl` files and its sidecar, when present).
pub fn load(path: &Path) -> Result<MeshScene, Error> {
    let shown = path.display().to_string();
    let obj = parse_obj(&read(path)?, &shown)?;
    let mut colours = BTreeMap::new();
    for lib in &obj.mtllibs {
        let p = path.parent().unwrap_or(Path::new(".")).join(lib);
        colours.extend(parse_mtl(&read(&p)?, &p.display().to_string())?);
    }
    let side = sidecar_path(path);
    let sidecar = if side.exists() {
        serde_json::from_str(&read(&side)?).map_err(|source| Error::Sidecar {
            path: side.display().to_string(),
            source,
        })?
    } else {
        Sidecar {
            scale: 1.0,
            ..Sidecar::default()
        }
    };
    build(shown, &obj, &colours, sidecar)
}

/// The scene of a parsed OBJ with its colours and sidecar.
pub fn build(
    scene_id: String,
    obj: &Obj,
    colours: &BTreeMap<String, [f64; 3]>,
    sidecar: Sidecar,
) -> Result<MeshScene, Error> {
    let s = sidecar.scale;
    let mut world: Vec<[f64; 3]> = obj
        .vertices
        .iter()
        .map(|&[x, y, z]| match sidecar.up {
            UpAxis::Z => [x * s, y * s, z * s],
            UpAxis::Y => [x * s, -z * s, y * s],
        })
        .collect();
    let floor = sidecar.floor_z.or_else(|| {
        detect_floor_z(obj.groups.iter().flat_map(|g| {
            g.triangles
                .iter()
                .filter_map(|t| Some([*world.get(t[0])?, *world.get(t[1])?, *world.get(t[2])?]))
        }))
    });
    let floor_offset_m = floor.unwrap_or(0.0);
    if !floor_offset_m.is_finite() {
        return Err(Error::BadFloor {
            scene_id,
            floor_z: floor_offset_m,
        });
    }
    for v in &mut world {
        v[2] -= floor_offset_m;
    }
    let mut sidecar = sidecar;
    for o in &mut sidecar.objects {
        o.position[2] -= floor_offset_m;
    }
    let mut pieces = Vec::new();
    for group in &obj.groups {
        let rgb = group
            .material
            .as_ref()
            .and_then(|m| colours.get(m))
            .copied()
            .unwrap_or([0.7, 0.7, 0.7]);
        for (k, tris) in connected(&group.triangles).into_iter().enumerate() {
            let mut map = BTreeMap::new();
            let mut vertices = Vec::new();
            let triangles = tris
                .iter()
                .map(|t| {
                    t.map(|v| {
                        *map.entry(v).or_insert_with(|| {
                            vertices.push(world[v]);
                            vertices.len() - 1
                        })
                    })
                })
                .collect();
            let slug: String = group
                .name
                .chars()
                .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
                .collect();
            pieces.push(Piece {
                name: format!("mesh:{slug}:{k}"),
                rgb,
                vertices,
                triangles,
            });
        }
    }
    if pieces.is_empty() {
        return Err(Error::Empty(scene_id));
    }
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for v in pieces.iter().flat_map(|p| &p.vertices) {
        for i in 0..2 {
            lo[i] = lo[i].min(v[i]);
            hi[i] = hi[i].max(v[i]);
        }
    }
    Ok(MeshScene {
        scene_id,
        pieces,
        sidecar,
        bounds: Rect::new(lo, hi),
        floor_offset_m,
    })
}

/// The root of `i` in a union-find forest (halving the path).
fn find(parent: &mut [usize], mut i: usize) -> usize {
    while parent[i] != i {
        parent[i] = parent[parent[i]];
        i = parent[i];
    }
    i
}

/// The triangles split into connected sets (sharing a vertex), in order of first triangle.
fn connected(triangles: &[[usize; 3]]) -> Vec<Vec<[usize; 3]>> {
    let n = triangles.iter().flatten().max().map_or(0, |m| m + 1);
    let mut parent: Vec<usize> = (0..n).collect();
    for t in triangles {
        let a = find(&mut parent, t[0]);
        for &v in &t[1..] {
            let b = find(&mut parent, v);
            parent[b] = a;
        }
    }
    let mut order: BTreeMap<usize, usize> = BTreeMap::new();
    let mut out: Vec<Vec<[usize; 3]>> = Vec::new();
    for t in triangles {
        let root = find(&mut parent, t[0]);
        let k = *order.entry(root).or_insert_with(|| {
            out.push(Vec::new());
            out.len() - 1
        });
        out[k].push(*t);
    }
    out
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn unit_normal(p: &Piece, t: [usize; 3]) -> Option<[f64; 3]> {
    let n = cross(
        sub(p.vertices[t[1]], p.vertices[t[0]]),
        sub(p.vertices[t[2]], p.vertices[t[0]]),
    );
    let len = dot(n, n).sqrt();
    (len > 1e-12).then(|| n.map(|c| c / len))
}

/// The vertices `MuJoCo` gets for a piece: a flat piece is thickened below its plane.
fn hull_vertices(piece: &Piece) -> Vec<[f64; 3]> {
    let mut v = piece.vertices.clone();
    let Some(n) = piece.triangles.iter().find_map(|&t| unit_normal(piece, t)) else {
        return v;
    };
    let o = piece.vertices[0];
    let flat = piece
        .vertices
        .iter()
        .all(|&p| dot(sub(p, o), n).abs() < 1e-6);
    if flat {
        // Downwards for a floor (normal up), else behind the face.
        let s = if n[2] >= 0.0 { -1.0 } else { 1.0 } * FLAT_THICKNESS_M;
        v.extend(
            piece
                .vertices
                .iter()
                .map(|p| [p[0] + s * n[0], p[1] + s * n[1], p[2] + s * n[2]]),
        );
    }
    v
}

fn num(x: f64) -> String {
    let r = (x * 1e5).round() / 1e5;
    if r == 0.0 {
        "0".to_owned()
    } else {
        format!("{r}")
    }
}

/// The MJCF of a mesh scene: one static mesh geom per piece, `extra` inserted into the
/// worldbody (vehicles, test bodies).
pub fn write_mjcf(scene: &MeshScene, extra: &str) -> String {
    let mut out = String::with_capacity(32 * 1024);
    let _ = writeln!(out, "<mujoco model=\"mesh scene\">");
    out.push_str("  <compiler angle=\"radian\" autolimits=\"true\"/>\n");
    out.push_str(
        "  <option timestep=\"0.002\" gravity=\"0 0 -9.81\" integrator=\"implicitfast\"/>\n",
    );
    out.push_str(concat!(
        "  <visual>\n",
        "    <global offwidth=\"640\" offheight=\"480\"/>\n",
        "    <quality shadowsize=\"0\" offsamples=\"0\"/>\n",
        "    <headlight ambient=\"0.35 0.35 0.35\" diffuse=\"0.4 0.4 0.4\" specular=\"0 0 0\"/>\n",
        "    <map znear=\"0.01\" zfar=\"60\"/>\n",
        "  </visual>\n",
        "  <asset>\n",
    ));
    for (k, piece) in scene.pieces.iter().enumerate() {
        let verts: Vec<String> = hull_vertices(piece)
            .iter()
            .flat_map(|v| v.iter().map(|&c| num(c)))
            .collect();
        let faces: Vec<String> = piece
            .triangles
            .iter()
            .flat_map(|t| t.iter().map(ToString::to_string))
            .collect();
        let _ = writeln!(
            out,
            "    <mesh name=\"m{k}\" inertia=\"convex\" vertex=\"{}\" face=\"{}\"/>",
            verts.join(" "),
            faces.join(" ")
        );
    }
    out.push_str("  </asset>\n  <worldbody>\n");
    for (k, piece) in scene.pieces.iter().enumerate() {
        let [r, g, b] = piece.rgb;
        let _ = writeln!(
            out,
            "    <geom name=\"{}\" type=\"mesh\" mesh=\"m{k}\" rgba=\"{} {} {} 1\" friction=\"0.8 0.005 0.0001\"/>",
            piece.name,
            num(r),
            num(g),
            num(b)
        );
    }
    out.push_str(extra);
    out.push_str("  </worldbody>\n</mujoco>\n");
    out
}

/// Clips a polygon to `z >= lo` (`keep_above`) or `z <= lo`.
fn clip(poly: &[[f64; 3]], lo: f64, keep_above: bool) -> Vec<[f64; 3]> {
    let inside = |p: &[f64; 3]| if keep_above { p[2] >= lo } else { p[2] <= lo };
    let mut out = Vec::with_capacity(poly.len() + 2);
    for i in 0..poly.len() {
        let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
        let (ia, ib) = (inside(&a), inside(&b));
        if ia {
            out.push(a);
        }
        if ia != ib {
            let t = (lo - a[2]) / (b[2] - a[2]);
            out.push([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), lo]);
        }
    }
    out
}

fn segment_distance(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let d = [b[0] - a[0], b[1] - a[1]];
    let len2 = d[0] * d[0] + d[1] * d[1];
    let t = if len2 > 0.0 {
        (((p[0] - a[0]) * d[0] + (p[1] - a[1]) * d[1]) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p[0] - a[0] - t * d[0]).hypot(p[1] - a[1] - t * d[1])
}

/// The distance from `p` to a convex polygon on the floor plane (0 inside).
fn polygon_distance(p: [f64; 2], poly: &[[f64; 2]]) -> f64 {
    let n = poly.len();
    let mut sign = 0.0_f64;
    let mut inside = n >= 3;
    let mut best = f64::INFINITY;
    for i in 0..n {
        let (a, b) = (poly[i], poly[(i + 1) % n]);
        best = best.min(segment_distance(p, a, b));
        let c = (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]);
        if c.abs() > 1e-12 {
            if sign == 0.0 {
                sign = c.signum();
            } else if c.signum() != sign {
                inside = false;
            }
        }
    }
    if inside && sign != 0.0 { 0.0 } else { best }
}

/// The height of a triangle over `p` if `p` lies inside its floor-plane projection.
fn height_at(t: [[f64; 3]; 3], p: [f64; 2]) -> Option<f64> {
    let [a, b, c] = t;
    let det = (b[1] - c[1]) * (a[0] - c[0]) + (c[0] - b[0]) * (a[1] - c[1]);
    if det.abs() < 1e-12 {
        return None;
    }
    let l1 = ((b[1] - c[1]) * (p[0] - c[0]) + (c[0] - b[0]) * (p[1] - c[1])) / det;
    let l2 = ((c[1] - a[1]) * (p[0] - c[0]) + (a[0] - c[0]) * (p[1] - c[1])) / det;
    let l3 = 1.0 - l1 - l2;
    let e = -1e-9;
    (l1 >= e && l2 >= e && l3 >= e).then(|| l1 * a[2] + l2 * b[2] + l3 * c[2])
}

/// The ground truth of a mesh scene: each vehicle's grid on the floor at `z = 0`.
#[derive(Debug, Clone)]
pub struct MeshTruth {
    grids: [NavGrid; 2],
}

impl MeshTruth {
    /// Both vehicles' grids.
    pub fn new(scene: &MeshScene) -> Self {
        Self {
            grids: [
                nav_grid(scene, Vehicle::Rover, CELL_M),
                nav_grid(scene, Vehicle::Drone, CELL_M),
            ],
        }
    }

    /// A vehicle's grid.
    pub fn grid(&self, vehicle: Vehicle) -> &NavGrid {
        match vehicle {
            Vehicle::Rover => &self.grids[0],
            Vehicle::Drone => &self.grids[1],
        }
    }
}

/// A vehicle's navigability grid of a mesh scene (see the module's doc).
pub fn nav_grid(scene: &MeshScene, vehicle: Vehicle, cell_m: f64) -> NavGrid {
    let profile = vehicle.profile();
    let inflation = profile.inflation_m();
    let bounds = scene.bounds.expanded(cell_m);
    let probe = Grid::new(bounds, cell_m, false);
    let (nx, ny) = (probe.nx(), probe.ny());
    let tris: Vec<[[f64; 3]; 3]> = scene
        .pieces
        .iter()
        .flat_map(|p| p.triangles.iter().map(|t| t.map(|v| p.vertices[v])))
        .collect();
    let band = [profile.band_m[0].max(FLOOR_CLEARANCE_M), profile.band_m[1]];
    // Floor: a ray cast down through the cell hits a level triangle near z = 0 (the drone may
    // fly over furniture, whose tops the band then leaves alone).
    let floors: Vec<[[f64; 3]; 3]> = tris
        .iter()
        .copied()
        .filter(|t| {
            let n = cross(sub(t[1], t[0]), sub(t[2], t[0]));
            let len = dot(n, n).sqrt();
            len > 1e-12 && n[2].abs() / len > 0.7
        })
        .collect();
    let mut free = vec![false; nx * ny];
    for (i, f) in free.iter_mut().enumerate() {
        let c = probe.centre_of_index(i);
        let floor = floors
            .iter()
            .filter_map(|&t| height_at(t, c))
            .any(|z| z.abs() <= 0.1);
        // Inside a closed solid (furniture whose top is above the band): the first surface a
        // ray cast up from the band's bottom meets shows its back, i.e. faces up.
        let above = tris
            .iter()
            .filter_map(|&t| height_at(t, c).map(|z| (z, t)))
            .filter(|(z, _)| *z > band[0])
            .min_by(|a, b| a.0.total_cmp(&b.0));
        let inside = above.is_some_and(|(_, t)| cross(sub(t[1], t[0]), sub(t[2], t[0]))[2] > 0.0);
        *f = floor && !inside;
    }
    // Obstacles: triangles clipped to the band, within the inflation of a cell centre.
    for t in &tris {
        let poly = clip(&clip(t, band[0], true), band[1], false);
        if poly.is_empty() {
            continue;
        }
        let flat: Vec<[f64; 2]> = poly.iter().map(|p| [p[0], p[1]]).collect();
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for p in &flat {
            for i in 0..2 {
                lo[i] = lo[i].min(p[i]);
                hi[i] = hi[i].max(p[i]);
            }
        }
        let r = Rect::new(lo, hi).expanded(inflation);
        let (x0, y0) = probe.cell_of(r.min);
        let (x1, y1) = probe.cell_of(r.max);
        for iy in y0.max(0)..=y1 {
            for ix in x0.max(0)..=x1 {
                if let Some(i) = probe.index(ix, iy)
                    && free[i]
                    && polygon_distance(probe.centre(ix, iy), &flat) <= inflation
                {
                    free[i] = false;
                }
            }
        }
    }
    let mut grid = Grid::new(bounds, cell_m, false);
    let half = cell_m * 0.25;
    for (i, _) in free.iter().enumerate().filter(|(_, f)| **f) {
        grid.set_free_inside(&Rect::centred(probe.centre_of_index(i), [half, half]));
    }
    NavGrid::from_grid(profile, grid)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn faces_are_fan_triangulated_with_negative_indices_and_groups() {
        let text = "mtllib x.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvn 0 0 1\n\
                    o floor\nusemtl grey\nf 1/1/1 2/1/1 3/1/1 4/1/1\n\
                    g other\nv 5 5 5\nv 6 5 5\nv 6 6 5\nf -3//1 -2//1 -1//1\nf 5 6 7\n";
        let obj = parse_obj(text, "t.obj").unwrap();
        assert_eq!(obj.vertices.len(), 7);
        assert_eq!(obj.mtllibs, vec!["x.mtl".to_owned()]);
        assert_eq!(obj.groups.len(), 2);
        assert_eq!(obj.groups[0].name, "floor");
        assert_eq!(obj.groups[0].material.as_deref(), Some("grey"));
        assert_eq!(obj.groups[0].triangles, vec![[0, 1, 2], [0, 2, 3]]);
        assert_eq!(obj.groups[1].name, "other");
        assert_eq!(obj.groups[1].material.as_deref(), Some("grey"));
        assert_eq!(obj.groups[1].triangles, vec![[4, 5, 6], [4, 5, 6]]);
    }

    #[test]
    fn errors_name_the_line() {
        let e = parse_obj("v 0 0 0\nv 1 0 0\nf 1 2 3\n", "a.obj").unwrap_err();
        assert!(e.to_string().starts_with("a.obj:3: face vertex 3"), "{e}");
        let e = parse_obj("v 0 0\n", "a.obj").unwrap_err();
        assert!(e.to_string().starts_with("a.obj:1: expected 3"), "{e}");
        let e = parse_obj("v 0 0 0\nf 1 -4 1\n", "a.obj").unwrap_err();
        assert!(e.to_string().contains(":2:"), "{e}");
        let e = parse_obj("v 0 0 0\nf 1 x 1\n", "a.obj").unwrap_err();
        assert!(e.to_string().contains("bad face vertex"), "{e}");
        let e = parse_mtl("Kd 1 0 0\n", "a.mtl").unwrap_err();
        assert!(e.to_string().starts_with("a.mtl:1:"), "{e}");
    }

    #[test]
    fn materials_give_kd_colours() {
        let m = parse_mtl("newmtl red\nKd 1 0 0\nnewmtl plain\nNs 10\n", "a.mtl").unwrap();
        assert_eq!(m["red"], [1.0, 0.0, 0.0]);
        assert_eq!(m["plain"], [0.7, 0.7, 0.7]);
    }

    #[test]
    fn polygons_contain_their_inside_only() {
        let l = [
            [0.0, 0.0],
            [2.0, 0.0],
            [2.0, 1.0],
            [1.0, 1.0],
            [1.0, 2.0],
            [0.0, 2.0],
        ];
        assert!(polygon_contains(&l, [0.5, 1.5]));
        assert!(polygon_contains(&l, [1.5, 0.5]));
        assert!(!polygon_contains(&l, [1.5, 1.5]), "the L's notch");
        assert!(!polygon_contains(&l, [-0.1, 0.5]));
    }

    #[test]
    fn pieces_are_connected_sets() {
        let c = connected(&[[0, 1, 2], [5, 6, 7], [2, 3, 0], [7, 8, 5]]);
        assert_eq!(c.len(), 2);
        assert_eq!(c[0], vec![[0, 1, 2], [2, 3, 0]]);
    }
}
