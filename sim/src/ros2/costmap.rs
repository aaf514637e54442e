//! The emulated Nav2's planner: paths that keep clear of obstacles where there is room, as Nav2's
//! planners do on a costmap with an inflation layer.
//!
//! The ground-truth grid is already inflated by the rover's radius and margin (its free cells are
//! where the rover's centre may be). The shortest path on it hugs that boundary: at a furniture
//! corner the rover's edge passes within the margin (5 cm, less a cell) of it, and a pure-pursuit
//! controller cutting the corner touches it. So, like Nav2's inflation layer, a [`Costmap`] makes
//! cells near the boundary dearer: a cell whose centre lies `d` from the nearest blocked cell
//! costs `1 + weight · (1 − d / preferred)²` per metre while `d < preferred`, and 1 beyond.
//! A [`CostField`] holds every free cell's least cost to a goal (Dijkstra over the 8-connected
//! grid, the same steps as [`crate::truth::DistanceField`]); a path follows it down and is then
//! straightened wherever a straight segment costs no more than the cells it replaces. Paths
//! therefore keep `preferred` from the boundary in open rooms and take the middle of doorways and
//! passages narrower than that.

use std::collections::BinaryHeap;

use crate::truth::geodesic::{Entry, dist};
use crate::truth::grid::{Grid, NEIGHBOURS};

/// How the planner weighs clearance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CostParams {
    /// Clearance from the inflated boundary beyond which a cell costs its length only, m.
    pub preferred_m: f64,
    /// Extra cost per metre of a cell on the boundary.
    pub weight: f64,
}

impl Default for CostParams {
    fn default() -> Self {
        Self {
            preferred_m: 0.3,
            weight: 4.0,
        }
    }
}

/// Cost per metre of every cell of a grid.
#[derive(Debug, Clone)]
pub struct Costmap {
    grid: Grid,
    params: CostParams,
    /// Distance from each free cell's centre to the nearest blocked cell's centre (or the grid's
    /// edge), capped just above `preferred_m`; 0 for blocked cells.
    clearance: Vec<f64>,
}

impl Costmap {
    /// The costmap of `grid`.
    pub fn new(grid: Grid, params: CostParams) -> Self {
        let clearance = clearance(&grid, params.preferred_m + grid.cell_m());
        Self {
            grid,
            params,
            clearance,
        }
    }

    /// The grid it weighs.
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// The clearance of the cell containing `p` (0 outside the grid or in a blocked cell).
    pub fn clearance_at(&self, p: [f64; 2]) -> f64 {
        let (ix, iy) = self.grid.cell_of(p);
        self.grid.index(ix, iy).map_or(0.0, |i| self.clearance[i])
    }

    /// Cost per metre of cell `index`; infinite for a blocked cell.
    fn factor(&self, index: usize) -> f64 {
        if !self.grid.is_free_index(index) {
            return f64::INFINITY;
        }
        let CostParams {
            preferred_m,
            weight,
        } = self.params;
        let short = (1.0 - self.clearance[index] / preferred_m).max(0.0);
        1.0 + weight * short * short
    }

    /// Cost per metre at `p`.
    fn factor_at(&self, p: [f64; 2]) -> f64 {
        let (ix, iy) = self.grid.cell_of(p);
        self.grid
            .index(ix, iy)
            .map_or(f64::INFINITY, |i| self.factor(i))
    }

    /// The cost of the straight segment `a`–`b`, sampled every half cell.
    fn segment_cost(&self, a: [f64; 2], b: [f64; 2]) -> f64 {
        let length = dist(a, b);
        let n = (length / (0.5 * self.grid.cell_m())).ceil().max(1.0);
        let step = length / n;
        (0..n as usize)
            .map(|k| {
                let t = (k as f64 + 0.5) / n;
                self.factor_at([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]) * step
            })
            .sum()
    }
}

/// Each free cell's distance to the nearest blocked cell (cells outside the grid count as
/// blocked), up to `cap`: a Dijkstra from all blocked cells at once that carries each cell's
/// nearest blocked cell and measures the exact distance to it (within a fraction of a cell of
/// the true nearest).
fn clearance(grid: &Grid, cap: f64) -> Vec<f64> {
    let n = grid.len();
    let mut best = vec![f64::INFINITY; n];
    let mut source: Vec<[f64; 2]> = vec![[0.0; 2]; n];
    let mut heap = BinaryHeap::new();
    let half = 0.5 * grid.cell_m();
    for i in 0..n {
        if !grid.is_free_index(i) {
            best[i] = 0.0;
            source[i] = grid.centre_of_index(i);
            heap.push(Entry {
                cost: 0.0,
                index: i,
            });
            continue;
        }
        // Next to the grid's edge: the cell beyond it is the nearest blocked one.
        let (ix, iy) = grid.coords(i);
        let c = grid.centre_of_index(i);
        let edges = [
            (ix == 0, [c[0] - 2.0 * half, c[1]]),
            (ix + 1 == grid.nx() as i64, [c[0] + 2.0 * half, c[1]]),
            (iy == 0, [c[0], c[1] - 2.0 * half]),
            (iy + 1 == grid.ny() as i64, [c[0], c[1] + 2.0 * half]),
        ];
        for (at_edge, beyond) in edges {
            if at_edge && grid.cell_m() < best[i] {
                best[i] = grid.cell_m();
                source[i] = beyond;
                heap.push(Entry {
                    cost: best[i],
                    index: i,
                });
            }
        }
    }
    while let Some(Entry { cost, index: u }) = heap.pop() {
        if cost > best[u] || cost > cap {
            continue;
        }
        let (ux, uy) = grid.coords(u);
        for (dx, dy) in NEIGHBOURS {
            let Some(v) = grid.index(ux + dx, uy + dy) else {
                continue;
            };
            let d = dist(grid.centre_of_index(v), source[u]);
            if d < best[v] {
                best[v] = d;
                source[v] = source[u];
                heap.push(Entry { cost: d, index: v });
            }
        }
    }
    best.iter().map(|&d| d.min(cap)).collect()
}

/// No parent: the cell is the one the goal was snapped to.
const GOAL: u32 = u32::MAX;

/// The least cost from every free cell to one goal point on a [`Costmap`].
#[derive(Debug, Clone)]
pub struct CostField<'c> {
    costmap: &'c Costmap,
    goal: [f64; 2],
    snap_m: f64,
    cost: Vec<f64>,
    parent: Vec<u32>,
}

impl<'c> CostField<'c> {
    /// The field of costs to `goal`, which is snapped to the nearest free cell within `snap_m`;
    /// `None` if there is none.
    pub fn new(costmap: &'c Costmap, goal: [f64; 2], snap_m: f64) -> Option<Self> {
        let grid = costmap.grid();
        let (start, _) = grid.nearest_free(goal, snap_m)?;
        let n = grid.len();
        let mut cost = vec![f64::INFINITY; n];
        let mut parent = vec![GOAL; n];
        let mut closed = vec![false; n];
        cost[start] = dist(goal, grid.centre_of_index(start)) * costmap.factor(start);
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
            let fu = costmap.factor(u);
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
                let step = if dx != 0 && dy != 0 {
                    cell * std::f64::consts::SQRT_2
                } else {
                    cell
                };
                let candidate = c + step * 0.5 * (fu + costmap.factor(v));
                if candidate < cost[v] {
                    cost[v] = candidate;
                    parent[v] = u as u32;
                    heap.push(Entry {
                        cost: candidate,
                        index: v,
                    });
                }
            }
        }
        Some(Self {
            costmap,
            goal,
            snap_m,
            cost,
            parent,
        })
    }

    /// The cell a path from `p` enters the field at, if it reaches the goal.
    fn entry(&self, p: [f64; 2]) -> Option<usize> {
        let (cell, _) = self.costmap.grid().nearest_free(p, self.snap_m)?;
        self.cost[cell].is_finite().then_some(cell)
    }

    /// The cost from `p` to the goal; `None` if `p` is not within the snap radius of a free cell
    /// or cannot reach the goal.
    pub fn cost_from(&self, p: [f64; 2]) -> Option<f64> {
        let cell = self.entry(p)?;
        let centre = self.costmap.grid().centre_of_index(cell);
        Some(self.cost[cell] + dist(p, centre) * self.costmap.factor(cell))
    }

    /// The least-cost path from `p` to the goal, straightened: a polyline from `p` to the goal.
    pub fn path_from(&self, p: [f64; 2]) -> Option<Vec<[f64; 2]>> {
        let grid = self.costmap.grid();
        let mut cell = self.entry(p)?;
        let mut raw = vec![p];
        // Parents strictly decrease in cost, so this ends; the bound guards against a bug.
        for _ in 0..=grid.len() {
            raw.push(grid.centre_of_index(cell));
            let parent = self.parent[cell];
            if parent == GOAL {
                raw.push(self.goal);
                return Some(self.straighten(&raw));
            }
            cell = parent as usize;
        }
        None
    }

    /// The polyline with every run of vertices replaced by a straight segment where that segment
    /// crosses free cells only and costs no more than the run (greedily, farthest first).
    fn straighten(&self, raw: &[[f64; 2]]) -> Vec<[f64; 2]> {
        /// How far ahead a shortcut is looked for, in vertices (about 5 m of cells).
        const WINDOW: usize = 100;
        let grid = self.costmap.grid();
        let mut along = vec![0.0; raw.len()];
        for i in 1..raw.len() {
            along[i] = along[i - 1] + self.costmap.segment_cost(raw[i - 1], raw[i]);
        }
        let mut out = vec![raw[0]];
        let mut i = 0;
        while i + 1 < raw.len() {
            let far = (i + WINDOW).min(raw.len() - 1);
            let j = (i + 2..=far)
                .rev()
                .find(|&j| {
                    grid.line_free(raw[i], raw[j])
                        && self.costmap.segment_cost(raw[i], raw[j]) <= along[j] - along[i] + 1e-9
                })
                .unwrap_or(i + 1);
            if raw[j] != raw[i] {
                out.push(raw[j]);
            }
            i = j;
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::Rect;

    /// A 4 m × 2 m room whose free cells are 0.1 m in from its walls, with a 0.6 m block in the
    /// middle of its south half.
    fn room() -> Grid {
        let mut g = Grid::new(
            Rect {
                min: [0.0, 0.0],
                max: [4.0, 2.0],
            },
            0.05,
            false,
        );
        g.set_free_inside(&Rect {
            min: [0.1, 0.1],
            max: [3.9, 1.9],
        });
        g
    }

    #[test]
    fn clearance_is_the_distance_to_the_nearest_blocked_cell() {
        let map = Costmap::new(room(), CostParams::default());
        // 0.5 m in from the west wall's first blocked column (centre x = 0.075), at mid-height.
        let c = map.clearance_at([0.575, 1.025]);
        assert!((c - 0.35).abs() < 1e-9, "capped at preferred + a cell: {c}");
        let near = map.clearance_at([0.175, 1.025]);
        assert!((near - 0.1).abs() < 1e-9, "{near}");
        assert_eq!(map.clearance_at([0.05, 1.0]), 0.0, "a blocked cell");
    }

    #[test]
    fn a_path_along_a_wall_keeps_the_preferred_clearance_and_stays_straight() {
        let map = Costmap::new(room(), CostParams::default());
        // From near the south wall to near the south wall, 3 m further east.
        let (a, b) = ([0.4, 0.2], [3.6, 0.2]);
        let field = CostField::new(&map, b, 0.05).unwrap();
        let path = field.path_from(a).unwrap();
        assert_eq!(path.first(), Some(&a));
        assert_eq!(path.last(), Some(&b));
        // It leaves the wall, runs straight at about the preferred clearance, and comes back.
        let mut middle = 0;
        for w in path.windows(2) {
            for k in 0..20 {
                let t = f64::from(k) / 20.0;
                let p = [
                    w[0][0] + t * (w[1][0] - w[0][0]),
                    w[0][1] + t * (w[1][1] - w[0][1]),
                ];
                if (1.2..2.8).contains(&p[0]) {
                    middle += 1;
                    assert!(map.clearance_at(p) >= 0.25, "{p:?} in {path:?}");
                }
            }
        }
        assert!(middle > 0);
        assert!(path.len() <= 8, "{path:?}");
        let length: f64 = path.windows(2).map(|w| dist(w[0], w[1])).sum();
        assert!(length < 3.2 + 0.6, "{length}");
    }

    #[test]
    fn a_narrow_passage_is_taken_through_its_middle() {
        // A wall across the room at x = 2 with a 0.4 m gap: free cells from y = 0.8 to 1.2.
        let mut g = room();
        let wall = crate::world::Footprint::Rect(Rect {
            min: [1.95, 0.0],
            max: [2.05, 0.8],
        });
        g.block(&wall, 0.0);
        let wall = crate::world::Footprint::Rect(Rect {
            min: [1.95, 1.2],
            max: [2.05, 2.0],
        });
        g.block(&wall, 0.0);
        let map = Costmap::new(g, CostParams::default());
        let field = CostField::new(&map, [3.5, 0.3], 0.05).unwrap();
        let path = field.path_from([0.5, 0.3]).unwrap();
        let crossing = path
            .windows(2)
            .find(|w| w[0][0] <= 2.0 && w[1][0] >= 2.0)
            .unwrap();
        let t = (2.0 - crossing[0][0]) / (crossing[1][0] - crossing[0][0]);
        let y = crossing[0][1] + t * (crossing[1][1] - crossing[0][1]);
        assert!((y - 1.0).abs() <= 0.06, "crossed at y = {y}: {path:?}");
        assert!(field.cost_from([0.5, 0.3]).unwrap() > 3.0);
        assert!(
            CostField::new(&map, [2.0, 0.3], 0.05).is_none(),
            "in the wall"
        );
    }
}
