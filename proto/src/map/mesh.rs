//! Surface extraction: marching cubes over the voxel centres, and PLY export.
//!
//! A cube has its eight corners at the centres of voxels `g + {0, 1}³`; a cube with any corner
//! unallocated or unobserved is skipped. A corner is *inside* when its distance is `< 0`. Each
//! cube edge whose two corners differ gets one vertex, shared by all cubes around that edge
//! (vertices are keyed by the edge's start voxel and axis), placed where the linear
//! interpolation of the two distances is zero; its colour is interpolated the same way.
//!
//! The case table (which edges to connect into triangles for each of the 256 inside/outside
//! patterns) is not a copied table: [`case_table`] derives it at first use. For every face of the
//! cube it connects the crossed edges into oriented segments, chains the segments into closed
//! polygons and fan-triangulates them. A face with two diagonally opposite inside corners is
//! ambiguous; the rule used there ([`AMBIGUOUS_FACE_RULE`]) looks at that face's corners only, so
//! the two cubes sharing a face always cut it the same way and the mesh has no cracks.

use std::io::{self, Write};
use std::sync::OnceLock;

use super::storage::{BLOCK_SIDE, BLOCK_VOXELS, Block, BlockKey, VoxelMap};

/// How an ambiguous face (inside corners on one diagonal, outside corners on the other) is cut:
/// each inside corner is cut off on its own, so the outside (free) region stays connected across
/// the face.
pub const AMBIGUOUS_FACE_RULE: &str = "separate the inside corners";

/// A coloured triangle mesh.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    /// Vertex positions, world metres.
    pub vertices: Vec<[f32; 3]>,
    /// Vertex colours, RGB8, one per vertex.
    pub colors: Vec<[u8; 3]>,
    /// Triangles as vertex indices; counter-clockwise seen from the free side, so the right-hand
    /// normal `(b − a) × (c − a)` points towards positive distance.
    pub triangles: Vec<[u32; 3]>,
}

/// The derived marching-cubes case table (see [`case_table`]).
#[derive(Debug)]
pub struct CaseTable {
    polygons: Vec<Vec<Vec<u8>>>,
    triangles: Vec<Vec<[u8; 3]>>,
}

impl CaseTable {
    /// The closed polygons (as cube edge numbers, oriented like the triangles) for the corner
    /// pattern `case` (bit `c` set = corner `c` inside).
    pub fn polygons(&self, case: u8) -> &[Vec<u8>] {
        &self.polygons[usize::from(case)]
    }

    /// The triangles (as cube edge numbers) for the corner pattern `case`.
    pub fn triangles(&self, case: u8) -> &[[u8; 3]] {
        &self.triangles[usize::from(case)]
    }
}

/// Cube corner `c` sits at offset `(c & 1, (c >> 1) & 1, (c >> 2) & 1)`.
pub const fn corner_offset(c: usize) -> [usize; 3] {
    [c & 1, (c >> 1) & 1, (c >> 2) & 1]
}

/// Cube edge `e` (0..12) runs along axis `e / 4` from the corner returned here to that corner
/// plus the axis bit. The start corners of an axis are its four corners with that bit clear, in
/// ascending order.
pub const fn edge_start(e: usize) -> usize {
    let axis = e / 4;
    let k = e % 4;
    // Insert a zero bit at position `axis` into the two-bit number `k`.
    let low = k & ((1 << axis) - 1);
    let high = (k >> axis) << (axis + 1);
    high | low
}

/// The cube edge along `axis` that starts at corner `c` (whose `axis` bit must be clear).
const fn edge_of(c: usize, axis: usize) -> usize {
    let low = c & ((1 << axis) - 1);
    let high = c >> (axis + 1);
    axis * 4 + ((high << axis) | low)
}

/// The case table, derived on first use.
pub fn case_table() -> &'static CaseTable {
    static TABLE: OnceLock<CaseTable> = OnceLock::new();
    TABLE.get_or_init(build_case_table)
}

fn build_case_table() -> CaseTable {
    let mut polygons = Vec::with_capacity(256);
    let mut triangles = Vec::with_capacity(256);
    for case in 0..=255u8 {
        let polys = case_polygons(case);
        let mut tris = Vec::new();
        for poly in &polys {
            match triangulate(poly) {
                Some(t) => tris.extend(t),
                // Not reached for any case (the table test checks); a fan is the fallback.
                None => {
                    for i in 1..poly.len().saturating_sub(1) {
                        tris.push([poly[0], poly[i], poly[i + 1]]);
                    }
                }
            }
        }
        polygons.push(polys);
        triangles.push(tris);
    }
    CaseTable {
        polygons,
        triangles,
    }
}

/// Whether cube edges `e` and `f` lie on a common face of the cube.
fn share_face(e: u8, f: u8) -> bool {
    let ends = |e: u8| {
        let a = edge_start(usize::from(e));
        [a, a | 1 << (e / 4)]
    };
    let [a, b] = ends(e);
    let [c, d] = ends(f);
    // A face is "bit `axis` equals `side`": both edges lie on it if all four corners agree.
    (0..3).any(|axis| {
        let bit = |x: usize| (x >> axis) & 1;
        bit(a) == bit(b) && bit(a) == bit(c) && bit(a) == bit(d)
    })
}

/// Triangulates a polygon (keeping its orientation) so that no diagonal joins two vertices on a
/// common cube face. A diagonal on a face could be chosen by the neighbouring cube too (an edge
/// of four triangles); one across the cube's interior belongs to this cube alone, so every mesh
/// edge ends up in exactly two triangles. `None` if no such triangulation exists.
fn triangulate(poly: &[u8]) -> Option<Vec<[u8; 3]>> {
    let n = poly.len();
    if n < 3 {
        return None;
    }
    if n == 3 {
        return Some(vec![[poly[0], poly[1], poly[2]]]);
    }
    // The triangle on the side (first, last) has its apex at some `k`; both remaining pieces are
    // smaller polygons closed by the diagonals (first, k) and (k, last).
    let (first, last) = (poly[0], poly[n - 1]);
    for k in 1..n - 1 {
        let apex = poly[k];
        if (k > 1 && share_face(first, apex)) || (k < n - 2 && share_face(apex, last)) {
            continue;
        }
        let left = if k > 1 {
            match triangulate(&poly[..=k]) {
                Some(t) => t,
                None => continue,
            }
        } else {
            Vec::new()
        };
        let right = if k < n - 2 {
            match triangulate(&poly[k..]) {
                Some(t) => t,
                None => continue,
            }
        } else {
            Vec::new()
        };
        let mut tris = left;
        tris.push([first, apex, last]);
        tris.extend(right);
        return Some(tris);
    }
    None
}

/// The oriented, closed polygons of one corner pattern.
///
/// Each face is walked counter-clockwise as seen from outside the cube. Along that walk the
/// crossed edges alternate between outside→inside and inside→outside; every outside→inside
/// crossing starts a segment that ends at the next crossing along the walk. That cuts off each
/// run of inside corners (on an ambiguous face, each inside corner alone) and leaves the outside
/// of the face on the segment's left. Every crossed cube edge lies on two faces, walked in
/// opposite directions, so it starts exactly one segment and ends exactly one: the segments chain
/// into closed loops. A loop goes clockwise around the inside region seen from outside the cube,
/// so its right-hand normal points into the cube, away from the inside corners: to the free side.
fn case_polygons(case: u8) -> Vec<Vec<u8>> {
    let inside = |c: usize| (case >> c) & 1 == 1;
    let mut next: [Option<usize>; 12] = [None; 12];
    for axis in 0..3 {
        let (b, c) = ((axis + 1) % 3, (axis + 2) % 3);
        for side in 0..2 {
            // Counter-clockwise around +axis in the (b, c) plane; reversed for the −axis face.
            let mut ring = [(0, 0), (1, 0), (1, 1), (0, 1)]
                .map(|(ub, uc): (usize, usize)| (side << axis) | (ub << b) | (uc << c));
            if side == 0 {
                ring.reverse();
            }
            let edge = |k: usize| {
                let (p, q) = (ring[k], ring[(k + 1) % 4]);
                let start = p.min(q);
                let along = (p ^ q).trailing_zeros() as usize;
                edge_of(start, along)
            };
            let crossed = |k: usize| inside(ring[k]) != inside(ring[(k + 1) % 4]);
            for k in 0..4 {
                if !inside(ring[k]) && inside(ring[(k + 1) % 4]) {
                    let end = (1..4).map(|j| (k + j) % 4).find(|&j| crossed(j));
                    if let Some(j) = end {
                        next[edge(k)] = Some(edge(j));
                    }
                }
            }
        }
    }
    let mut used = [false; 12];
    let mut polys = Vec::new();
    for start in 0..12 {
        if used[start] || next[start].is_none() {
            continue;
        }
        let mut poly = Vec::new();
        let mut e = start;
        while !used[e] {
            used[e] = true;
            poly.push(e as u8);
            match next[e] {
                Some(n) => e = n,
                None => break,
            }
        }
        polys.push(poly);
    }
    polys
}

/// Padded copy of one block and its +x/+y/+z neighbours: voxels `0..=8` on each axis.
const PAD: usize = BLOCK_SIDE + 1;
const PAD_VOXELS: usize = PAD * PAD * PAD;
const PAD_STRIDE: [usize; 3] = [1, PAD, PAD * PAD];
/// No vertex on this edge.
const NONE: u32 = u32::MAX;

struct Padded {
    tsdf: Box<[f32; PAD_VOXELS]>,
    observed: Box<[bool; PAD_VOXELS]>,
    color: Box<[[u8; 3]; PAD_VOXELS]>,
}

impl Padded {
    fn new() -> Self {
        Self {
            tsdf: Box::new([0.0; PAD_VOXELS]),
            observed: Box::new([false; PAD_VOXELS]),
            color: Box::new([[0; 3]; PAD_VOXELS]),
        }
    }

    /// Fills from the blocks at offsets `d ∈ {0,1}³` (index `dx + 2dy + 4dz`) from the block.
    fn fill(&mut self, neighbours: &[Option<&Block>; 8]) {
        for z in 0..PAD {
            for y in 0..PAD {
                for x in 0..PAD {
                    let d = usize::from(x == BLOCK_SIDE)
                        | usize::from(y == BLOCK_SIDE) << 1
                        | usize::from(z == BLOCK_SIDE) << 2;
                    let p = x + PAD * (y + PAD * z);
                    match neighbours[d] {
                        Some(b) => {
                            let i = Block::index(x % BLOCK_SIDE, y % BLOCK_SIDE, z % BLOCK_SIDE);
                            self.tsdf[p] = b.tsdf[i];
                            self.observed[p] = b.weight[i] > 0.0;
                            self.color[p] = b.color[i];
                        }
                        None => self.observed[p] = false,
                    }
                }
            }
        }
    }
}

impl VoxelMap {
    /// Slots of the blocks at `key + d`, `d ∈ {0,1}³` (index `dx + 2dy + 4dz`).
    fn forward_neighbours(&self, key: BlockKey) -> [Option<usize>; 8] {
        let mut out = [None; 8];
        for (d, slot) in out.iter_mut().enumerate() {
            let [dx, dy, dz] = corner_offset(d);
            *slot = self.slot(BlockKey::new(
                key.x + dx as i32,
                key.y + dy as i32,
                key.z + dz as i32,
            ));
        }
        out
    }

    /// The zero level set of the map as a coloured triangle mesh (marching cubes, see the module
    /// docs). Deterministic: blocks are visited in key order.
    pub fn extract_mesh(&self) -> Mesh {
        let table = case_table();
        let s = f64::from(self.params().voxel_size_m);
        let keys = self.sorted_keys();
        let mut mesh = Mesh::default();
        // Per slot: vertex index of each edge starting in that block (`local * 3 + axis`).
        let mut edge_vertex: Vec<Option<Box<[u32; BLOCK_VOXELS * 3]>>> =
            (0..self.block_count()).map(|_| None).collect();
        let mut pad = Padded::new();
        let blocks_of =
            |slots: &[Option<usize>; 8]| slots.map(|s| s.and_then(|s| self.block_at(s)));

        // Pass 1: one vertex per crossed edge starting in each block.
        for &key in &keys {
            let slots = self.forward_neighbours(key);
            let Some(slot) = slots[0] else { continue };
            pad.fill(&blocks_of(&slots));
            let origin = key.origin_voxel();
            let mut ids: Option<Box<[u32; BLOCK_VOXELS * 3]>> = None;
            for local in 0..BLOCK_VOXELS {
                let [x, y, z] = Block::coords(local);
                let p = x + PAD * (y + PAD * z);
                if !pad.observed[p] {
                    continue;
                }
                let d0 = pad.tsdf[p];
                for (axis, stride) in PAD_STRIDE.iter().enumerate() {
                    let q = p + stride;
                    let d1 = pad.tsdf[q];
                    if !pad.observed[q] || (d0 < 0.0) == (d1 < 0.0) {
                        continue;
                    }
                    let t = f64::from(d0) / (f64::from(d0) - f64::from(d1));
                    let g = [
                        origin[0] + x as i32,
                        origin[1] + y as i32,
                        origin[2] + z as i32,
                    ];
                    let mut pos = self.params().voxel_center(g);
                    pos[axis] += t * s;
                    let (c0, c1) = (pad.color[p], pad.color[q]);
                    let color: [u8; 3] = std::array::from_fn(|ch| {
                        let v = f64::from(c0[ch]) + t * (f64::from(c1[ch]) - f64::from(c0[ch]));
                        v.round().clamp(0.0, 255.0) as u8
                    });
                    let id = mesh.vertices.len() as u32;
                    mesh.vertices.push(pos.map(|v| v as f32));
                    mesh.colors.push(color);
                    ids.get_or_insert_with(|| Box::new([NONE; BLOCK_VOXELS * 3]))
                        [local * 3 + axis] = id;
                }
            }
            edge_vertex[slot] = ids;
        }

        // Pass 2: triangles of every cube whose lowest corner lies in the block.
        let corner_pad: [usize; 8] = std::array::from_fn(|c| {
            let [x, y, z] = corner_offset(c);
            x + PAD * (y + PAD * z)
        });
        for &key in &keys {
            let slots = self.forward_neighbours(key);
            if slots[0].is_none() {
                continue;
            }
            pad.fill(&blocks_of(&slots));
            let ids: [Option<&[u32; BLOCK_VOXELS * 3]>; 8] =
                slots.map(|s| s.and_then(|s| edge_vertex[s].as_deref()));
            for local in 0..BLOCK_VOXELS {
                let [x, y, z] = Block::coords(local);
                let p = x + PAD * (y + PAD * z);
                let mut case = 0u8;
                let mut all_observed = true;
                for (c, off) in corner_pad.iter().enumerate() {
                    all_observed &= pad.observed[p + off];
                    if pad.tsdf[p + off] < 0.0 {
                        case |= 1 << c;
                    }
                }
                if !all_observed || case == 0 || case == 255 {
                    continue;
                }
                let vertex = |e: u8| -> Option<u32> {
                    let e = usize::from(e);
                    let [ox, oy, oz] = corner_offset(edge_start(e));
                    let v = [x + ox, y + oy, z + oz];
                    let d = v.map(|c| usize::from(c == BLOCK_SIDE));
                    let block_ids = ids[d[0] | d[1] << 1 | d[2] << 2]?;
                    let l = Block::index(v[0] % BLOCK_SIDE, v[1] % BLOCK_SIDE, v[2] % BLOCK_SIDE);
                    let id = block_ids[l * 3 + e / 4];
                    (id != NONE).then_some(id)
                };
                for tri in table.triangles(case) {
                    // Every edge of a triangle is crossed and has both ends observed, so pass 1
                    // made its vertex; a missing one would be a bug, and skipping is the safe way
                    // to handle it.
                    if let (Some(a), Some(b), Some(c)) =
                        (vertex(tri[0]), vertex(tri[1]), vertex(tri[2]))
                    {
                        mesh.triangles.push([a, b, c]);
                    }
                }
            }
        }
        mesh
    }
}

impl Mesh {
    /// Whether the mesh has no triangles.
    pub fn is_empty(&self) -> bool {
        self.triangles.is_empty()
    }

    /// Writes the mesh as binary little-endian PLY: `vertex` with `float x y z` and
    /// `uchar red green blue`, `face` with `list uchar int vertex_indices`.
    pub fn write_ply(&self, out: &mut impl Write) -> io::Result<()> {
        const CHUNK: usize = 1 << 14;
        if self.colors.len() != self.vertices.len() {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!(
                    "mesh has {} vertices but {} colours",
                    self.vertices.len(),
                    self.colors.len()
                ),
            ));
        }
        if i32::try_from(self.vertices.len()).is_err() {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                "mesh has more vertices than PLY int indices can address",
            ));
        }
        let header = format!(
            "ply\nformat binary_little_endian 1.0\ncomment gta TSDF mesh\n\
             element vertex {}\nproperty float x\nproperty float y\nproperty float z\n\
             property uchar red\nproperty uchar green\nproperty uchar blue\n\
             element face {}\nproperty list uchar int vertex_indices\nend_header\n",
            self.vertices.len(),
            self.triangles.len()
        );
        out.write_all(header.as_bytes())?;
        let mut buf = Vec::with_capacity(CHUNK * 15);
        for (v, c) in self.vertices.chunks(CHUNK).zip(self.colors.chunks(CHUNK)) {
            buf.clear();
            for (p, rgb) in v.iter().zip(c) {
                for x in p {
                    buf.extend_from_slice(&x.to_le_bytes());
                }
                buf.extend_from_slice(rgb);
            }
            out.write_all(&buf)?;
        }
        for tris in self.triangles.chunks(CHUNK) {
            buf.clear();
            for t in tris {
                buf.push(3);
                for &i in t {
                    buf.extend_from_slice(&i.to_le_bytes());
                }
            }
            out.write_all(&buf)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use super::*;
    use crate::map::MapParams;

    #[test]
    fn edge_numbering_round_trips() {
        for e in 0..12 {
            let start = edge_start(e);
            assert_eq!(start & (1 << (e / 4)), 0);
            assert_eq!(edge_of(start, e / 4), e);
        }
    }

    #[test]
    fn every_case_has_closed_polygons_using_each_crossed_edge_once() {
        let table = case_table();
        for case in 0..=255u8 {
            let inside = |c: usize| (case >> c) & 1 == 1;
            let crossed: Vec<u8> = (0..12u8)
                .filter(|&e| {
                    let a = edge_start(usize::from(e));
                    inside(a) != inside(a | 1 << (e / 4))
                })
                .collect();
            let mut used: Vec<u8> = table.polygons(case).iter().flatten().copied().collect();
            used.sort_unstable();
            assert_eq!(used, crossed, "case {case:#010b}");
            for poly in table.polygons(case) {
                assert!(poly.len() >= 3, "case {case:#010b}: {poly:?}");
                // Consecutive edges (cyclically) share a cube face: the loop is closed on the
                // cube's surface.
                for (i, &e) in poly.iter().enumerate() {
                    let f = poly[(i + 1) % poly.len()];
                    assert!(
                        share_face(e, f),
                        "case {case:#010b}: {poly:?} breaks at {e}-{f}"
                    );
                }
            }
            let n: usize = table.polygons(case).iter().map(|p| p.len() - 2).sum();
            assert_eq!(table.triangles(case).len(), n);
            for poly in table.polygons(case) {
                assert!(
                    triangulate(poly).is_some(),
                    "case {case:#010b}: {poly:?} has only fans"
                );
            }
        }
        assert!(table.triangles(0).is_empty() && table.triangles(255).is_empty());
    }

    #[test]
    fn single_corner_cases_face_away_from_the_inside_corner() {
        let table = case_table();
        let mid = |e: u8| -> [f64; 3] {
            let a = corner_offset(edge_start(usize::from(e))).map(|x| x as f64);
            let mut m = a;
            m[usize::from(e / 4)] += 0.5;
            m
        };
        for c in 0..8 {
            for (case, sign) in [(1u8 << c, 1.0), (!(1u8 << c), -1.0)] {
                for t in table.triangles(case) {
                    let [a, b, d] = t.map(mid);
                    let n = cross(sub(b, a), sub(d, a));
                    let corner = corner_offset(c).map(|x| x as f64);
                    let away = sub([0.5; 3], corner);
                    assert!(sign * dot(n, away) > 0.0, "case {case:#010b}");
                }
            }
        }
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

    /// Each undirected edge is used by exactly two triangles, once in each direction
    /// (closed and consistently oriented).
    fn assert_closed_and_oriented(mesh: &Mesh) {
        let mut directed: BTreeMap<(u32, u32), usize> = BTreeMap::new();
        for t in &mesh.triangles {
            for i in 0..3 {
                *directed.entry((t[i], t[(i + 1) % 3])).or_default() += 1;
            }
        }
        for (&(a, b), &n) in &directed {
            assert_eq!(n, 1, "directed edge {a}->{b} used {n} times");
            assert_eq!(directed.get(&(b, a)), Some(&1), "edge {a}-{b} has no twin");
        }
    }

    fn sphere_map(params: MapParams, c: [f64; 3], r: f64) -> VoxelMap {
        let trunc = params.truncation_m;
        let mut map = VoxelMap::new(params);
        let mut edit = map.edit();
        let n = (r / f64::from(params.block_size_m())).ceil() as i32 + 2;
        for bz in -n..n {
            for by in -n..n {
                for bx in -n..n {
                    let key = BlockKey::new(bx, by, bz);
                    let mut block = Block::unobserved(trunc);
                    let o = key.origin_voxel();
                    let mut any = false;
                    for i in 0..BLOCK_VOXELS {
                        let [x, y, z] = Block::coords(i);
                        let g = [o[0] + x as i32, o[1] + y as i32, o[2] + z as i32];
                        let p = params.voxel_center(g);
                        let d =
                            ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2))
                                .sqrt()
                                - r;
                        // Observed within the band only, like an integrator would leave it.
                        if d.abs() < f64::from(trunc) {
                            block.tsdf[i] = d as f32;
                            block.weight[i] = 1.0;
                            block.color[i] = [(p[2] * 100.0 + 128.0) as u8, 10, 20];
                            any = true;
                        }
                    }
                    if any {
                        let slot = edit.allocate(key).unwrap();
                        *edit.block_mut(slot).unwrap() = block;
                    }
                }
            }
        }
        map
    }

    #[test]
    fn sphere_mesh_is_watertight_accurate_and_faces_outward() {
        let params = MapParams::new(0.05, 0.15).unwrap();
        let (c, r) = ([0.013, -0.021, 0.007], 0.6);
        let map = sphere_map(params, c, r);
        let mesh = map.extract_mesh();
        assert!(mesh.triangles.len() > 1000, "{}", mesh.triangles.len());
        assert_eq!(mesh.vertices.len(), mesh.colors.len());
        assert_closed_and_oriented(&mesh);
        // Euler characteristic of a sphere.
        let edges = mesh.triangles.len() * 3 / 2;
        let euler = mesh.vertices.len() as i64 - edges as i64 + mesh.triangles.len() as i64;
        assert_eq!(euler, 2);
        let mut worst = 0.0f64;
        for v in &mesh.vertices {
            let d = sub(v.map(f64::from), c);
            worst = worst.max((dot(d, d).sqrt() - r).abs());
        }
        assert!(worst < 0.003, "worst vertex off the sphere by {worst} m");
        for t in &mesh.triangles {
            let [a, b, d] = t.map(|i| mesh.vertices[i as usize].map(f64::from));
            let n = cross(sub(b, a), sub(d, a));
            let centroid = [0, 1, 2].map(|k| (a[k] + b[k] + d[k]) / 3.0);
            assert!(
                dot(n, sub(centroid, c)) > 0.0,
                "triangle {t:?} faces inward"
            );
        }
    }

    #[test]
    fn random_fields_give_closed_oriented_meshes() {
        // Random signs inside, positive on the border: the surface is closed, and the ambiguous
        // faces are cut the same way from both sides.
        let params = MapParams::new(0.1, 0.3).unwrap();
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut rand = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for _ in 0..20 {
            let mut map = VoxelMap::new(params);
            let mut edit = map.edit();
            for bz in 0..2 {
                for by in 0..2 {
                    for bx in 0..2 {
                        let key = BlockKey::new(bx, by, bz);
                        let slot = edit.allocate(key).unwrap();
                        let block = edit.block_mut(slot).unwrap();
                        let o = key.origin_voxel();
                        for i in 0..BLOCK_VOXELS {
                            let [x, y, z] = Block::coords(i);
                            let g = [o[0] + x as i32, o[1] + y as i32, o[2] + z as i32];
                            let border = g.iter().any(|&v| v == 0 || v == 15);
                            let r = (rand() % 1000) as f32 / 1000.0;
                            block.tsdf[i] = if border { 0.2 } else { 0.3 * (2.0 * r - 1.0) };
                            block.weight[i] = 1.0;
                        }
                    }
                }
            }
            let mesh = map.extract_mesh();
            assert!(!mesh.is_empty());
            assert_closed_and_oriented(&mesh);
        }
    }

    #[test]
    fn cubes_with_an_unobserved_corner_are_skipped() {
        let params = MapParams::new(0.05, 0.15).unwrap();
        let mut map = sphere_map(params, [0.0; 3], 0.3);
        let full = map.extract_mesh().triangles.len();
        // Unobserve every voxel with x < 0: only the half sphere x > 0 remains.
        let slots: Vec<usize> = (0..map.block_count()).collect();
        let mut edit = map.edit();
        for (key, block) in edit.blocks_mut(&slots) {
            if key.x < 0 {
                block.weight = [0.0; BLOCK_VOXELS];
            }
        }
        let half = map.extract_mesh();
        assert!(half.triangles.len() < full * 6 / 10 && half.triangles.len() > full * 4 / 10);
        assert!(half.vertices.iter().all(|v| v[0] > 0.0));
    }

    #[test]
    fn ply_is_binary_little_endian_with_the_expected_layout() {
        let mesh = Mesh {
            vertices: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.5, 0.0]],
            colors: vec![[255, 0, 0], [0, 255, 0], [0, 0, 255]],
            triangles: vec![[0, 1, 2]],
        };
        let mut out = Vec::new();
        mesh.write_ply(&mut out).unwrap();
        let end = b"end_header\n";
        let body_at = out.windows(end.len()).position(|w| w == end).unwrap() + end.len();
        let header = std::str::from_utf8(&out[..body_at]).unwrap();
        assert!(header.starts_with("ply\nformat binary_little_endian 1.0\n"));
        assert!(header.contains("element vertex 3\n") && header.contains("element face 1\n"));
        assert!(header.contains("property list uchar int vertex_indices\n"));
        let body = &out[body_at..];
        assert_eq!(body.len(), 3 * 15 + 13);
        // Third vertex: y = 1.5, colour blue.
        assert_eq!(&body[30 + 4..30 + 8], &1.5f32.to_le_bytes());
        assert_eq!(&body[30 + 12..30 + 15], &[0, 0, 255]);
        assert_eq!(body[45], 3);
        assert_eq!(&body[45 + 9..45 + 13], &2i32.to_le_bytes());
    }
}
