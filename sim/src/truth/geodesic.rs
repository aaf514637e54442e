//! Geodesic distances: any-angle shortest paths on a navigability grid.
//!
//! A [`DistanceField`] holds the distance from every navigable cell to one goal point, computed
//! by Dijkstra's algorithm over the 8-connected grid (axis steps of one cell, diagonal steps of
//! √2 cells, a diagonal step only where both cells beside it are free) with the any-angle
//! relaxation of Theta* (Nash, Daniel, Koenig and Felner 2007, "Basic Theta*"): when a cell is
//! reached from a neighbour, it may instead take that neighbour's parent as its own if the
//! straight segment between them crosses free cells only ([`Grid::line_free`]). Paths are then
//! polylines through cell centres, anchored at the exact goal and query points.
//!
//! Discretisation error, and why the any-angle relaxation is here: plain 8-connected Dijkstra
//! measures the octile metric, which overestimates a straight free line at angle θ to an axis by
//! `cos θ + (√2 − 1) sin θ`, up to 8.2 % at 22.5° (a 3 m segment read as 3.25 m: too much for a
//! 3 m success radius). With the relaxation, a point that sees the goal gets exactly the
//! Euclidean distance, and around obstacles the paths are within about 1 % of the true shortest
//! path through the free cells (Basic Theta* is not guaranteed optimal; in practice its paths
//! are close to the true any-angle ones), and never shorter than the straight line. What remains
//! is the grid itself: obstacles are grown to whole cells, so clearances are resolved to one
//! cell (5 cm), and a query point off the grid is snapped to the nearest navigable cell centre
//! (at most [`crate::truth::NavGrid::snap_m`] away), the snap segment being part of the path.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use super::grid::{Grid, NEIGHBOURS};
use crate::world::Rect;

/// No parent yet.
const NONE: u32 = u32::MAX;
/// The parent is the goal point itself.
const GOAL: u32 = u32::MAX - 1;

/// A heap entry; ordered so that `BinaryHeap` pops the smallest cost, ties to the lower index.
#[derive(Debug, PartialEq)]
pub(crate) struct Entry {
    pub(crate) cost: f64,
    pub(crate) index: usize,
}

impl Eq for Entry {}

impl PartialOrd for Entry {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for Entry {
    fn cmp(&self, other: &Self) -> Ordering {
        other
            .cost
            .total_cmp(&self.cost)
            .then_with(|| other.index.cmp(&self.index))
    }
}

pub(crate) fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Geodesic distances from every navigable cell of a grid to one goal point.
#[derive(Debug, Clone)]
pub struct DistanceField<'g> {
    grid: &'g Grid,
    goal: [f64; 2],
    snap_m: f64,
    cost: Vec<f64>,
    parent: Vec<u32>,
}

impl<'g> DistanceField<'g> {
    /// The field of distances to `goal`, which is snapped to the nearest free cell within
    /// `snap_m`; `None` if there is none.
    pub fn new(grid: &'g Grid, goal: [f64; 2], snap_m: f64) -> Option<Self> {
        let (start, _) = grid.nearest_free(goal, snap_m)?;
        let n = grid.len();
        let mut cost = vec![f64::INFINITY; n];
        let mut parent = vec![NONE; n];
        let mut closed = vec![false; n];
        cost[start] = dist(goal, grid.centre_of_index(start));
        parent[start] = GOAL;
        let mut heap = BinaryHeap::from([Entry {
            cost: cost[start],
            index: start,
        }]);
        let cell = grid.cell_m();
        while let Some(Entry { cost: c, index: u }) = heap.pop() {
            if closed[u] || c > cost[u] {
                continue;
            }
            closed[u] = true;
            let (ux, uy) = grid.coords(u);
            let pu = parent[u];
            let (pu_point, pu_cost) = if pu == GOAL {
                (goal, 0.0)
            } else {
                let p = pu as usize;
                (grid.centre_of_index(p), cost[p])
            };
            for (dx, dy) in NEIGHBOURS {
                if !grid.can_step(ux, uy, dx, dy) {
                    continue;
                }
                let Some(v) = grid.index(ux + dx, uy + dy) else {
                    continue;
                };
                if closed[v] {
                    continue;
                }
                let v_centre = grid.centre(ux + dx, uy + dy);
                let (candidate, via) = if grid.line_free(pu_point, v_centre) {
                    (pu_cost + dist(pu_point, v_centre), pu)
                } else {
                    let step = if dx != 0 && dy != 0 {
                        cell * std::f64::consts::SQRT_2
                    } else {
                        cell
                    };
                    (cost[u] + step, u as u32)
                };
                if candidate < cost[v] {
                    cost[v] = candidate;
                    parent[v] = via;
                    heap.push(Entry {
                        cost: candidate,
                        index: v,
                    });
                }
            }
        }
        Some(Self {
            grid,
            goal,
            snap_m,
            cost,
            parent,
        })
    }

    /// The goal point.
    pub fn goal(&self) -> [f64; 2] {
        self.goal
    }

    /// The grid the field lives on.
    pub fn grid(&self) -> &Grid {
        self.grid
    }

    /// The point a parent stands for.
    fn point(&self, parent: u32) -> [f64; 2] {
        if parent == GOAL {
            self.goal
        } else {
            self.grid.centre_of_index(parent as usize)
        }
    }

    fn cost_of(&self, parent: u32) -> f64 {
        if parent == GOAL {
            0.0
        } else {
            self.cost
                .get(parent as usize)
                .copied()
                .unwrap_or(f64::INFINITY)
        }
    }

    /// Where a path from `p` joins the field: the vertex after `p`, and the path length.
    fn entry(&self, p: [f64; 2]) -> Option<(u32, f64)> {
        let (cell, _) = self.grid.nearest_free(p, self.snap_m)?;
        let cell_cost = *self.cost.get(cell)?;
        if !cell_cost.is_finite() {
            return None;
        }
        let parent = self.parent[cell];
        let parent_point = self.point(parent);
        if self.grid.line_free(p, parent_point) {
            Some((parent, dist(p, parent_point) + self.cost_of(parent)))
        } else {
            let centre = self.grid.centre_of_index(cell);
            Some((cell as u32, dist(p, centre) + cell_cost))
        }
    }

    /// The geodesic distance from `p` to the goal; `None` if `p` is not within the snap radius of
    /// a navigable cell or cannot reach the goal.
    pub fn distance_from(&self, p: [f64; 2]) -> Option<f64> {
        self.entry(p).map(|(_, length)| length)
    }

    /// The shortest path from `p` to the goal: a polyline starting at `p`, through cell centres,
    /// ending at the goal.
    pub fn path_from(&self, p: [f64; 2]) -> Option<Vec<[f64; 2]>> {
        let (mut vertex, _) = self.entry(p)?;
        let mut path = vec![p];
        // Parents strictly decrease in cost, so this ends; the bound guards against a bug.
        for _ in 0..=self.grid.len() {
            let point = self.point(vertex);
            if path.last() != Some(&point) {
                path.push(point);
            }
            if vertex == GOAL {
                return Some(path);
            }
            vertex = *self.parent.get(vertex as usize)?;
        }
        None
    }

    /// The cell centre inside `rect` that reaches the goal and lies nearest to the centre of
    /// `rect` (ties to the lower cell index), if any cell in it reaches the goal.
    pub fn reachable_point_in(&self, rect: &Rect) -> Option<[f64; 2]> {
        let target = rect.centre();
        let (x0, y0) = self.grid.cell_of(rect.min);
        let (x1, y1) = self.grid.cell_of(rect.max);
        let mut best: Option<([f64; 2], f64)> = None;
        for iy in y0..=y1 {
            for ix in x0..=x1 {
                let Some(i) = self.grid.index(ix, iy) else {
                    continue;
                };
                let c = self.grid.centre(ix, iy);
                if !self.cost[i].is_finite() || !rect.contains(c) {
                    continue;
                }
                let d = dist(c, target);
                if best.is_none_or(|(_, bd)| d < bd) {
                    best = Some((c, d));
                }
            }
        }
        best.map(|(c, _)| c)
    }

    /// The length of a polyline.
    pub fn length(path: &[[f64; 2]]) -> f64 {
        path.windows(2).map(|w| dist(w[0], w[1])).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::Footprint;

    fn open_room() -> Grid {
        Grid::new(Rect::new([0.0, 0.0], [6.0, 4.0]), 0.05, true)
    }

    #[test]
    fn in_the_open_the_distance_is_euclidean() {
        let grid = open_room();
        let goal = [5.33, 3.21];
        let field = DistanceField::new(&grid, goal, 0.3).unwrap();
        for p in [[0.1, 0.1], [2.0, 3.9], [5.9, 0.2], [3.01, 1.77], goal] {
            let d = field.distance_from(p).unwrap();
            let e = dist(p, goal);
            assert!((d - e).abs() < 1e-9, "{p:?}: {d} vs {e}");
        }
        let path = field.path_from([0.1, 0.1]).unwrap();
        assert_eq!(path, vec![[0.1, 0.1], goal]);
    }

    #[test]
    fn around_a_wall_the_distance_is_longer_than_euclidean_but_close_to_optimal() {
        let mut grid = open_room();
        // A wall across x = 3 from y = 0 to y = 3; the way round is over its end at (3, 3).
        grid.block(&Footprint::Rect(Rect::new([2.95, 0.0], [3.05, 3.0])), 0.0);
        let (a, b) = ([1.0, 1.0], [5.0, 1.0]);
        let field = DistanceField::new(&grid, b, 0.3).unwrap();
        let d = field.distance_from(a).unwrap();
        // The true shortest path hugs the wall's end, about (3, 3.05).
        let corner = [3.0, 3.05];
        let optimal = dist(a, corner) + dist(corner, b);
        assert!(d >= optimal - 0.1, "{d} < {optimal}");
        assert!(d <= optimal * 1.02, "{d} is more than 2 % over {optimal}");
        let path = field.path_from(a).unwrap();
        assert!((DistanceField::length(&path) - d).abs() < 1e-9);
        assert!(
            path.iter().any(|p| p[1] > 3.0),
            "the path goes round the wall: {path:?}"
        );
        for pair in path.windows(2) {
            assert!(grid.line_free(pair[0], pair[1]));
        }
    }

    #[test]
    fn sealed_regions_are_unreachable() {
        let mut grid = open_room();
        grid.block(&Footprint::Rect(Rect::new([2.95, 0.0], [3.05, 4.0])), 0.0);
        let field = DistanceField::new(&grid, [5.0, 1.0], 0.3).unwrap();
        assert!(field.distance_from([1.0, 1.0]).is_none());
        assert!(field.path_from([1.0, 1.0]).is_none());
        assert!(field.distance_from([4.0, 2.0]).is_some());
        assert!(field.distance_from([40.0, 2.0]).is_none(), "off the grid");
        assert!(DistanceField::new(&grid, [50.0, 1.0], 0.3).is_none());
    }
}
