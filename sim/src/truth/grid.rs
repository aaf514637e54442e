//! An occupancy grid on the floor plane: cells are free or blocked, judged at their centres.

use std::collections::VecDeque;

use crate::world::{Footprint, Rect};

/// How close two crossing parameters must be for a segment to count as passing a cell corner.
const CORNER_EPS: f64 = 1e-9;

/// The eight neighbours of a cell: `(dx, dy)`, the four axis moves first.
pub(crate) const NEIGHBOURS: [(i64, i64); 8] = [
    (1, 0),
    (-1, 0),
    (0, 1),
    (0, -1),
    (1, 1),
    (1, -1),
    (-1, 1),
    (-1, -1),
];

/// A square-celled grid over a rectangle of the floor plane.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    origin: [f64; 2],
    cell_m: f64,
    nx: usize,
    ny: usize,
    free: Vec<bool>,
}

impl Grid {
    /// A grid of `cell_m` cells covering `bounds` (rounded up to whole cells), all cells free or
    /// all blocked.
    pub fn new(bounds: Rect, cell_m: f64, free: bool) -> Self {
        let cells = |size: f64| ((size / cell_m - 1e-9).ceil().max(1.0)) as usize;
        let nx = cells(bounds.size_x());
        let ny = cells(bounds.size_y());
        Self {
            origin: bounds.min,
            cell_m,
            nx,
            ny,
            free: vec![free; nx * ny],
        }
    }

    /// The edge length of a cell.
    pub fn cell_m(&self) -> f64 {
        self.cell_m
    }

    /// Cells along x.
    pub fn nx(&self) -> usize {
        self.nx
    }

    /// Cells along y.
    pub fn ny(&self) -> usize {
        self.ny
    }

    /// The corner of cell `(0, 0)` with the smallest coordinates.
    pub fn origin(&self) -> [f64; 2] {
        self.origin
    }

    /// The number of cells.
    pub fn len(&self) -> usize {
        self.free.len()
    }

    /// Whether the grid has no cells (never: a grid has at least one).
    pub fn is_empty(&self) -> bool {
        self.free.is_empty()
    }

    /// The flat index of cell `(ix, iy)`, if it is inside the grid.
    pub fn index(&self, ix: i64, iy: i64) -> Option<usize> {
        let (x, y) = (usize::try_from(ix).ok()?, usize::try_from(iy).ok()?);
        (x < self.nx && y < self.ny).then_some(y * self.nx + x)
    }

    /// The cell coordinates of a flat index.
    pub fn coords(&self, index: usize) -> (i64, i64) {
        ((index % self.nx) as i64, (index / self.nx) as i64)
    }

    /// The cell that contains `p` (which may lie outside the grid).
    pub fn cell_of(&self, p: [f64; 2]) -> (i64, i64) {
        (
            ((p[0] - self.origin[0]) / self.cell_m).floor() as i64,
            ((p[1] - self.origin[1]) / self.cell_m).floor() as i64,
        )
    }

    /// The centre of cell `(ix, iy)`.
    pub fn centre(&self, ix: i64, iy: i64) -> [f64; 2] {
        [
            self.origin[0] + (ix as f64 + 0.5) * self.cell_m,
            self.origin[1] + (iy as f64 + 0.5) * self.cell_m,
        ]
    }

    /// The centre of the cell with this flat index.
    pub fn centre_of_index(&self, index: usize) -> [f64; 2] {
        let (ix, iy) = self.coords(index);
        self.centre(ix, iy)
    }

    /// Whether cell `(ix, iy)` is inside the grid and free.
    pub fn is_free(&self, ix: i64, iy: i64) -> bool {
        self.index(ix, iy).is_some_and(|i| self.free[i])
    }

    /// Whether the cell with this flat index is free.
    pub fn is_free_index(&self, index: usize) -> bool {
        self.free.get(index).copied().unwrap_or(false)
    }

    /// Whether the cell containing `p` is free.
    pub fn free_at(&self, p: [f64; 2]) -> bool {
        let (ix, iy) = self.cell_of(p);
        self.is_free(ix, iy)
    }

    /// The number of free cells.
    pub fn free_count(&self) -> usize {
        self.free.iter().filter(|f| **f).count()
    }

    /// The index range of cells whose centres may lie within `rect` grown by `margin`.
    fn cell_range(&self, rect: &Rect, margin: f64) -> (i64, i64, i64, i64) {
        let lo = |v: f64, o: f64| ((v - margin - o) / self.cell_m - 0.5).floor() as i64;
        let hi = |v: f64, o: f64| ((v + margin - o) / self.cell_m - 0.5).ceil() as i64;
        (
            lo(rect.min[0], self.origin[0]).max(0),
            hi(rect.max[0], self.origin[0]).min(self.nx as i64 - 1),
            lo(rect.min[1], self.origin[1]).max(0),
            hi(rect.max[1], self.origin[1]).min(self.ny as i64 - 1),
        )
    }

    /// Marks free every cell whose centre lies inside `rect` (boundary included).
    pub fn set_free_inside(&mut self, rect: &Rect) {
        let (x0, x1, y0, y1) = self.cell_range(rect, 0.0);
        for iy in y0..=y1 {
            for ix in x0..=x1 {
                if rect.contains(self.centre(ix, iy))
                    && let Some(i) = self.index(ix, iy)
                {
                    self.free[i] = true;
                }
            }
        }
    }

    /// Marks blocked every cell whose centre lies within `inflate_m` of `footprint` (inside it
    /// included): the cells a disc of radius `inflate_m` cannot be centred in.
    pub fn block(&mut self, footprint: &Footprint, inflate_m: f64) {
        let (x0, x1, y0, y1) = self.cell_range(&footprint.bounds(), inflate_m);
        for iy in y0..=y1 {
            for ix in x0..=x1 {
                if footprint.distance_to(self.centre(ix, iy)) <= inflate_m
                    && let Some(i) = self.index(ix, iy)
                {
                    self.free[i] = false;
                }
            }
        }
    }

    /// Whether a move from cell `(ix, iy)` by `(dx, dy)` stays on free cells; a diagonal move
    /// needs both cells beside it free, so no path squeezes between two blocked corners.
    pub(crate) fn can_step(&self, ix: i64, iy: i64, dx: i64, dy: i64) -> bool {
        self.is_free(ix + dx, iy + dy)
            && (dx == 0 || dy == 0 || (self.is_free(ix + dx, iy) && self.is_free(ix, iy + dy)))
    }

    /// Whether the straight segment from `a` to `b` crosses free cells only. Every cell the
    /// segment touches is checked; where it passes exactly through a cell corner, both cells
    /// beside the corner must be free (the same rule as a diagonal step).
    pub fn line_free(&self, a: [f64; 2], b: [f64; 2]) -> bool {
        let to_grid = |p: [f64; 2]| {
            [
                (p[0] - self.origin[0]) / self.cell_m,
                (p[1] - self.origin[1]) / self.cell_m,
            ]
        };
        let (ga, gb) = (to_grid(a), to_grid(b));
        let (mut ix, mut iy) = (ga[0].floor() as i64, ga[1].floor() as i64);
        let (ex, ey) = (gb[0].floor() as i64, gb[1].floor() as i64);
        if !self.is_free(ix, iy) || !self.is_free(ex, ey) {
            return false;
        }
        let (dx, dy) = (gb[0] - ga[0], gb[1] - ga[1]);
        let step_x = if dx > 0.0 { 1 } else { -1 };
        let step_y = if dy > 0.0 { 1 } else { -1 };
        let delta_x = if dx == 0.0 {
            f64::INFINITY
        } else {
            1.0 / dx.abs()
        };
        let delta_y = if dy == 0.0 {
            f64::INFINITY
        } else {
            1.0 / dy.abs()
        };
        let mut t_x = if dx > 0.0 {
            (ix as f64 + 1.0 - ga[0]) / dx
        } else if dx < 0.0 {
            (ix as f64 - ga[0]) / dx
        } else {
            f64::INFINITY
        };
        let mut t_y = if dy > 0.0 {
            (iy as f64 + 1.0 - ga[1]) / dy
        } else if dy < 0.0 {
            (iy as f64 - ga[1]) / dy
        } else {
            f64::INFINITY
        };
        let mut remaining = (ex - ix).abs() + (ey - iy).abs();
        while remaining > 0 {
            if (t_x - t_y).abs() < CORNER_EPS && remaining >= 2 {
                if !self.is_free(ix + step_x, iy) || !self.is_free(ix, iy + step_y) {
                    return false;
                }
                ix += step_x;
                iy += step_y;
                t_x += delta_x;
                t_y += delta_y;
                remaining -= 2;
            } else if t_x < t_y {
                ix += step_x;
                t_x += delta_x;
                remaining -= 1;
            } else {
                iy += step_y;
                t_y += delta_y;
                remaining -= 1;
            }
            if !self.is_free(ix, iy) {
                return false;
            }
        }
        true
    }

    /// The free cells reachable from the free cell `start` by 8-connected steps, as a mask.
    pub fn reachable_from(&self, start: usize) -> Vec<bool> {
        let mut seen = vec![false; self.free.len()];
        if !self.is_free_index(start) {
            return seen;
        }
        seen[start] = true;
        let mut queue = VecDeque::from([start]);
        while let Some(i) = queue.pop_front() {
            let (ix, iy) = self.coords(i);
            for (dx, dy) in NEIGHBOURS {
                if self.can_step(ix, iy, dx, dy)
                    && let Some(j) = self.index(ix + dx, iy + dy)
                    && !seen[j]
                {
                    seen[j] = true;
                    queue.push_back(j);
                }
            }
        }
        seen
    }

    /// The free cell nearest to `p` whose centre lies within `max_m` of it (ties to the lower
    /// index), and its distance.
    pub fn nearest_free(&self, p: [f64; 2], max_m: f64) -> Option<(usize, f64)> {
        let (ix, iy) = self.cell_of(p);
        if let Some(i) = self.index(ix, iy)
            && self.free[i]
        {
            let c = self.centre(ix, iy);
            return Some((i, (p[0] - c[0]).hypot(p[1] - c[1])));
        }
        let reach = (max_m / self.cell_m).ceil() as i64 + 1;
        let mut best: Option<(usize, f64)> = None;
        for jy in (iy - reach)..=(iy + reach) {
            for jx in (ix - reach)..=(ix + reach) {
                let Some(j) = self.index(jx, jy) else {
                    continue;
                };
                if !self.free[j] {
                    continue;
                }
                let c = self.centre(jx, jy);
                let d = (p[0] - c[0]).hypot(p[1] - c[1]);
                if d <= max_m && best.is_none_or(|(bj, bd)| d < bd || (d == bd && j < bj)) {
                    best = Some((j, d));
                }
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn open(size: f64) -> Grid {
        Grid::new(Rect::new([0.0, 0.0], [size, size]), 0.1, true)
    }

    #[test]
    fn cells_and_centres_agree() {
        let g = open(1.0);
        assert_eq!((g.nx(), g.ny()), (10, 10));
        assert_eq!(g.cell_of([0.05, 0.95]), (0, 9));
        let c = g.centre(3, 4);
        assert!((c[0] - 0.35).abs() < 1e-12 && (c[1] - 0.45).abs() < 1e-12);
        assert_eq!(g.index(10, 0), None);
        assert_eq!(g.index(-1, 0), None);
        assert_eq!(g.coords(g.index(3, 4).unwrap()), (3, 4));
    }

    #[test]
    fn blocking_inflates_the_footprint() {
        let mut g = open(2.0);
        g.block(&Footprint::Rect(Rect::new([0.95, 0.95], [1.05, 1.05])), 0.2);
        assert!(!g.free_at([1.0, 1.0]));
        assert!(!g.free_at([1.2, 1.0]));
        assert!(g.free_at([1.32, 1.0]));
        assert!(!g.free_at([1.15, 1.15]), "corner within 0.2 m");
        assert!(g.free_at([1.22, 1.22]), "corner beyond 0.2 m");
    }

    #[test]
    fn lines_are_blocked_by_any_touched_cell() {
        let mut g = open(1.0);
        assert!(g.line_free([0.05, 0.05], [0.95, 0.95]));
        assert!(g.line_free([0.05, 0.55], [0.95, 0.55]));
        g.block(&Footprint::Rect(Rect::new([0.42, 0.42], [0.58, 0.58])), 0.0);
        assert!(!g.free_at([0.55, 0.55]) && !g.free_at([0.45, 0.45]));
        assert!(!g.line_free([0.05, 0.05], [0.95, 0.95]));
        assert!(!g.line_free([0.05, 0.55], [0.95, 0.55]));
        assert!(g.line_free([0.05, 0.95], [0.95, 0.95]));
        // Through the corner between a free and a blocked cell.
        let mut g = open(1.0);
        g.block(&Footprint::Rect(Rect::new([0.52, 0.42], [0.58, 0.48])), 0.0);
        assert!(!g.line_free([0.15, 0.15], [0.85, 0.85]));
    }

    #[test]
    fn reachability_does_not_squeeze_through_diagonal_gaps() {
        let mut g = open(0.3);
        // Block (1,0) and (0,1): (0,0) is sealed off diagonally from (1,1).
        g.block(&Footprint::Rect(Rect::new([0.12, 0.02], [0.18, 0.08])), 0.0);
        g.block(&Footprint::Rect(Rect::new([0.02, 0.12], [0.08, 0.18])), 0.0);
        let start = g.index(0, 0).unwrap();
        let seen = g.reachable_from(start);
        assert_eq!(seen.iter().filter(|s| **s).count(), 1);
    }

    #[test]
    fn nearest_free_snaps_within_the_limit() {
        let mut g = open(1.0);
        g.block(&Footprint::Rect(Rect::new([0.0, 0.0], [0.5, 1.0])), 0.0);
        let (i, d) = g.nearest_free([0.45, 0.55], 0.3).unwrap();
        assert_eq!(g.coords(i), (5, 5));
        assert!((d - 0.1).abs() < 1e-9);
        assert!(g.nearest_free([0.1, 0.5], 0.3).is_none());
    }
}
