//! VLN-CE metrics, as DESIGN §6 and VLN-CE compute them.
//!
//! For one episode, with `d(p)` the distance from `p` to the goal (geodesic on the ground-truth
//! grid, or Euclidean; see [`GoalDistance`]), `Q` the agent's positions (start included) and `R`
//! the dense reference path:
//! - NE, `distance_to_goal` = `d(final position)`.
//! - SR, `success` = 1 if the agent called STOP and NE < 3.0 m (strictly: a stop at exactly
//!   3 m fails), else 0.
//! - OSR, `oracle_success` = 1 if some position of `Q` (the start and the final one included)
//!   has `d(p) < 3.0 m`, whether or not STOP was called.
//! - TL, `path_length` = the sum of the Euclidean lengths of the steps between consecutive
//!   positions.
//! - SPL = SR · d₀ / max(d₀, TL), d₀ = `d(start)`. When d₀ = TL = 0 (started on the goal and
//!   never moved) SPL = SR, which VLN-CE leaves undefined (0/0).
//! - `steps_taken` = the number of positions after the start (one per recorded action).
//! - nDTW = exp(−DTW(Q′, R) / (|R| · 3.0)), Q′ = Q with consecutive duplicate positions removed,
//!   DTW with the Euclidean distance between positions as the cell cost; SDTW = SR · nDTW.
//!
//! DTW is computed two ways. `ndtw` and `sdtw` use exact dynamic time warping, the definition
//! (Ilharco et al. 2019) that DESIGN §6 states. VLN-CE itself calls the `fastdtw` Python package
//! (`fastdtw(Q′, R, dist=euclidean)` with its default radius 1), the approximation of Salvador
//! and Chan (2007): the sequences are halved recursively, the warping path found at the coarse
//! level is widened by the radius and projected up, and DTW is only evaluated in that window. It
//! never undercuts the exact DTW (so its nDTW is never higher) and usually equals it on short,
//! similar paths, but may be larger when the paths differ. `ndtw_fastdtw` and `sdtw_fastdtw`
//! reproduce that algorithm step for step (fastdtw 0.3.4, including its tie-breaking), so they
//! are the numbers to compare with published VLN-CE results.
//!
//! Means over episodes are plain averages of every field ([`Summary`]).

use serde::{Deserialize, Serialize};

/// The success radius of VLN-CE (DESIGN §5, §6).
pub const SUCCESS_DISTANCE_M: f64 = 3.0;

/// The radius of VLN-CE's `FastDTW` call.
pub const FASTDTW_RADIUS: usize = 1;

/// Why an episode cannot be scored.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// A trajectory must hold at least the start position.
    #[error("the trajectory has no positions (it must hold at least the start)")]
    EmptyTrajectory,
    /// nDTW needs a reference path.
    #[error("the reference path is empty")]
    EmptyReference,
    /// The start or final position has no distance to the goal.
    #[error(
        "the {which} position {point:?} has no distance to the goal (not on the navigable grid, or the goal cannot be reached from it)"
    )]
    Unreachable {
        /// `start` or `final`.
        which: &'static str,
        /// The position.
        point: [f64; 3],
    },
}

/// The distance from a position to an episode's goal.
pub trait GoalDistance {
    /// The distance from `p` to the goal, `None` where it is undefined (off the navigable floor,
    /// or no path to the goal).
    fn distance_to_goal(&self, p: [f64; 3]) -> Option<f64>;
}

/// The straight-line distance to a goal point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Euclidean {
    /// The goal.
    pub goal: [f64; 3],
}

impl GoalDistance for Euclidean {
    fn distance_to_goal(&self, p: [f64; 3]) -> Option<f64> {
        Some(distance(p, self.goal))
    }
}

/// What an agent did in an episode: its positions, the start first, and whether it called STOP.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    /// Positions in the episode's coordinates, the start included.
    pub positions: Vec<[f64; 3]>,
    /// Whether the agent ended the episode with STOP.
    pub stop_called: bool,
}

/// The metrics of one episode. Field names are VLN-CE's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    /// NE: distance from the final position to the goal, metres.
    pub distance_to_goal: f64,
    /// SR: 1 if STOP was called and NE < 3 m.
    pub success: f64,
    /// OSR: 1 if any position came within 3 m of the goal.
    pub oracle_success: f64,
    /// Success weighted by path length.
    pub spl: f64,
    /// TL: the length of the trajectory, metres.
    pub path_length: f64,
    /// The number of positions after the start.
    pub steps_taken: usize,
    /// nDTW with exact DTW.
    pub ndtw: f64,
    /// nDTW with VLN-CE's `FastDTW` (radius 1).
    pub ndtw_fastdtw: f64,
    /// SDTW = success · nDTW (exact).
    pub sdtw: f64,
    /// SDTW with VLN-CE's `FastDTW`.
    pub sdtw_fastdtw: f64,
    /// d₀: the distance from the start to the goal, metres.
    pub start_distance_to_goal: f64,
}

/// Means over episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// How many episodes were averaged.
    pub episodes: usize,
    /// Mean NE.
    pub distance_to_goal: f64,
    /// SR.
    pub success: f64,
    /// OSR.
    pub oracle_success: f64,
    /// Mean SPL.
    pub spl: f64,
    /// Mean TL.
    pub path_length: f64,
    /// Mean steps.
    pub steps_taken: f64,
    /// Mean nDTW (exact DTW).
    pub ndtw: f64,
    /// Mean nDTW (`FastDTW`).
    pub ndtw_fastdtw: f64,
    /// Mean SDTW (exact DTW).
    pub sdtw: f64,
    /// Mean SDTW (`FastDTW`).
    pub sdtw_fastdtw: f64,
    /// Mean d₀.
    pub start_distance_to_goal: f64,
}

/// The Euclidean distance between two points.
pub fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Scores one episode: `reference` is the dense reference path (the `*_gt.json` locations, or
/// the episode's `reference_path`).
pub fn score(
    trajectory: &Trajectory,
    reference: &[[f64; 3]],
    goal: &dyn GoalDistance,
) -> Result<EpisodeMetrics, Error> {
    let (Some(&start), Some(&last)) = (trajectory.positions.first(), trajectory.positions.last())
    else {
        return Err(Error::EmptyTrajectory);
    };
    if reference.is_empty() {
        return Err(Error::EmptyReference);
    }
    let d0 = goal.distance_to_goal(start).ok_or(Error::Unreachable {
        which: "start",
        point: start,
    })?;
    let ne = goal.distance_to_goal(last).ok_or(Error::Unreachable {
        which: "final",
        point: last,
    })?;
    let oracle = trajectory
        .positions
        .iter()
        .filter_map(|p| goal.distance_to_goal(*p))
        .any(|d| d < SUCCESS_DISTANCE_M);
    let path_length: f64 = trajectory
        .positions
        .windows(2)
        .map(|w| distance(w[0], w[1]))
        .sum();
    let success = if trajectory.stop_called && ne < SUCCESS_DISTANCE_M {
        1.0
    } else {
        0.0
    };
    let longest = d0.max(path_length);
    let spl = if longest > 0.0 {
        success * d0 / longest
    } else {
        success
    };
    let query = dedup_consecutive(&trajectory.positions);
    let normalise = |dtw: f64| (-dtw / (reference.len() as f64 * SUCCESS_DISTANCE_M)).exp();
    let ndtw = normalise(dtw(&query, reference));
    let ndtw_fastdtw = normalise(fast_dtw(&query, reference, FASTDTW_RADIUS));
    Ok(EpisodeMetrics {
        distance_to_goal: ne,
        success,
        oracle_success: if oracle { 1.0 } else { 0.0 },
        spl,
        path_length,
        steps_taken: trajectory.positions.len() - 1,
        ndtw,
        ndtw_fastdtw,
        sdtw: success * ndtw,
        sdtw_fastdtw: success * ndtw_fastdtw,
        start_distance_to_goal: d0,
    })
}

/// The means of every metric, `None` for no episodes.
pub fn summarise(episodes: &[EpisodeMetrics]) -> Option<Summary> {
    if episodes.is_empty() {
        return None;
    }
    let n = episodes.len() as f64;
    let mean = |f: fn(&EpisodeMetrics) -> f64| episodes.iter().map(f).sum::<f64>() / n;
    Some(Summary {
        episodes: episodes.len(),
        distance_to_goal: mean(|m| m.distance_to_goal),
        success: mean(|m| m.success),
        oracle_success: mean(|m| m.oracle_success),
        spl: mean(|m| m.spl),
        path_length: mean(|m| m.path_length),
        steps_taken: mean(|m| m.steps_taken as f64),
        ndtw: mean(|m| m.ndtw),
        ndtw_fastdtw: mean(|m| m.ndtw_fastdtw),
        sdtw: mean(|m| m.sdtw),
        sdtw_fastdtw: mean(|m| m.sdtw_fastdtw),
        start_distance_to_goal: mean(|m| m.start_distance_to_goal),
    })
}

/// The positions with consecutive exact duplicates removed (as VLN-CE records them for nDTW).
pub fn dedup_consecutive(positions: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let mut out: Vec<[f64; 3]> = Vec::with_capacity(positions.len());
    for p in positions {
        if out.last() != Some(p) {
            out.push(*p);
        }
    }
    out
}

/// Exact dynamic time warping with Euclidean cost: the least total cost of a monotone alignment
/// of `a` and `b` that matches both first and both last elements. Infinite if either is empty.
pub fn dtw(a: &[[f64; 3]], b: &[[f64; 3]]) -> f64 {
    if a.is_empty() || b.is_empty() {
        return f64::INFINITY;
    }
    let m = b.len();
    let mut prev = vec![f64::INFINITY; m + 1];
    let mut row = vec![f64::INFINITY; m + 1];
    prev[0] = 0.0;
    for p in a {
        row[0] = f64::INFINITY;
        for (j, q) in b.iter().enumerate() {
            let best = prev[j + 1].min(row[j]).min(prev[j]);
            row[j + 1] = best + distance(*p, *q);
        }
        std::mem::swap(&mut prev, &mut row);
    }
    prev[m]
}

/// `FastDTW` with Euclidean cost, exactly as the `fastdtw` Python package (0.3.4) computes it.
pub fn fast_dtw(a: &[[f64; 3]], b: &[[f64; 3]], radius: usize) -> f64 {
    if a.is_empty() || b.is_empty() {
        return f64::INFINITY;
    }
    fast_dtw_with_path(a, b, radius).0
}

fn fast_dtw_with_path(a: &[[f64; 3]], b: &[[f64; 3]], radius: usize) -> (f64, Vec<(usize, usize)>) {
    let min_size = radius + 2;
    if a.len() < min_size || b.len() < min_size {
        return windowed_dtw(a, b, None);
    }
    let (_, coarse) = fast_dtw_with_path(&halve(a), &halve(b), radius);
    let window = expand_window(&coarse, a.len(), b.len(), radius);
    windowed_dtw(a, b, Some(&window))
}

/// Averages of consecutive pairs; an odd last element is dropped (`__reduce_by_half`).
fn halve(x: &[[f64; 3]]) -> Vec<[f64; 3]> {
    x.chunks_exact(2)
        .map(|p| {
            [
                f64::midpoint(p[0][0], p[1][0]),
                f64::midpoint(p[0][1], p[1][1]),
                f64::midpoint(p[0][2], p[1][2]),
            ]
        })
        .collect()
}

/// The search window of the finer level (`__expand_window`): the coarse path widened by
/// `radius`, each cell projected onto its four finer cells, then per row the first contiguous
/// run of cells at or after the previous row's first cell. Returned as `[start, end)` per row.
fn expand_window(
    path: &[(usize, usize)],
    len_a: usize,
    len_b: usize,
    radius: usize,
) -> Vec<(usize, usize)> {
    let r = radius as i64;
    let mut coarse: std::collections::BTreeSet<(i64, i64)> = std::collections::BTreeSet::new();
    for &(i, j) in path {
        for di in -r..=r {
            for dj in -r..=r {
                coarse.insert((i as i64 + di, j as i64 + dj));
            }
        }
    }
    let mut fine: std::collections::BTreeSet<(i64, i64)> = std::collections::BTreeSet::new();
    for &(i, j) in &coarse {
        for (a, b) in [
            (2 * i, 2 * j),
            (2 * i, 2 * j + 1),
            (2 * i + 1, 2 * j),
            (2 * i + 1, 2 * j + 1),
        ] {
            fine.insert((a, b));
        }
    }
    let mut rows = Vec::with_capacity(len_a);
    let mut start_j = 0usize;
    for i in 0..len_a {
        let mut run: Option<(usize, usize)> = None;
        for j in start_j..len_b {
            if fine.contains(&(i as i64, j as i64)) {
                run = Some(run.map_or((j, j + 1), |(s, _)| (s, j + 1)));
            } else if run.is_some() {
                break;
            }
        }
        // fastdtw would fail on an empty row; it cannot happen for a path from a coarser level.
        let (s, e) = run.unwrap_or((start_j, start_j));
        start_j = s;
        rows.push((s, e));
    }
    rows
}

/// DTW restricted to a window (`__dtw`), with fastdtw's tie-breaking: on equal costs the cell
/// above `(i-1, j)` wins over the cell to the left `(i, j-1)`, which wins over the diagonal.
/// `window` holds `[start, end)` of each row; `None` is the full matrix.
fn windowed_dtw(
    a: &[[f64; 3]],
    b: &[[f64; 3]],
    window: Option<&[(usize, usize)]>,
) -> (f64, Vec<(usize, usize)>) {
    /// Where a cell's best predecessor is.
    #[derive(Clone, Copy)]
    enum From {
        Up,
        Left,
        Diagonal,
    }
    let (n, m) = (a.len(), b.len());
    let rows: Vec<(usize, usize)> = match window {
        Some(w) => w.to_vec(),
        None => vec![(0, m); n],
    };
    // cost[i][j - start_i] for the window cells of row i.
    let mut cost: Vec<Vec<(f64, From)>> = Vec::with_capacity(n);
    let get = |cost: &Vec<Vec<(f64, From)>>, i: usize, j: usize| -> f64 {
        match (rows.get(i), cost.get(i)) {
            (Some(&(s, e)), Some(row)) if j >= s && j < e => row[j - s].0,
            _ => f64::INFINITY,
        }
    };
    for (i, &(s, e)) in rows.iter().enumerate() {
        cost.push(Vec::with_capacity(e.saturating_sub(s)));
        for (j, bj) in b.iter().enumerate().take(e).skip(s) {
            let dt = distance(a[i], *bj);
            let up = if i > 0 {
                get(&cost, i - 1, j)
            } else {
                f64::INFINITY
            };
            let left = if j > 0 {
                get(&cost, i, j - 1)
            } else {
                f64::INFINITY
            };
            let diagonal = match (i, j) {
                (0, 0) => 0.0,
                (0, _) | (_, 0) => f64::INFINITY,
                _ => get(&cost, i - 1, j - 1),
            };
            let mut best = (up + dt, From::Up);
            if left + dt < best.0 {
                best = (left + dt, From::Left);
            }
            if diagonal + dt < best.0 {
                best = (diagonal + dt, From::Diagonal);
            }
            cost[i].push(best);
        }
    }
    let (Some(last_i), Some(last_j)) = (n.checked_sub(1), m.checked_sub(1)) else {
        return (f64::INFINITY, Vec::new());
    };
    let total = get(&cost, last_i, last_j);
    // Walk back from the last cell to the first.
    let mut path = Vec::new();
    let (mut i, mut j) = (last_i, last_j);
    loop {
        path.push((i, j));
        let from = match rows.get(i) {
            Some(&(s, e)) if j >= s && j < e => cost[i][j - s].1,
            _ => break,
        };
        match (from, i, j) {
            (From::Up, 1.., _) => i -= 1,
            (From::Left, _, 1..) => j -= 1,
            (From::Diagonal, 1.., 1..) => {
                i -= 1;
                j -= 1;
            }
            // (0, 0), or a predecessor outside the matrix (which the costs rule out).
            _ => break,
        }
    }
    path.reverse();
    (total, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(xs: &[f64]) -> Vec<[f64; 3]> {
        xs.iter().map(|&x| [x, 0.0, 0.0]).collect()
    }

    fn episode(positions: &[f64], stop: bool, goal_x: f64) -> EpisodeMetrics {
        let reference = line(&[0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        let trajectory = Trajectory {
            positions: line(positions),
            stop_called: stop,
        };
        score(
            &trajectory,
            &reference,
            &Euclidean {
                goal: [goal_x, 0.0, 0.0],
            },
        )
        .unwrap()
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn a_perfect_episode() {
        let m = episode(&[0.0, 2.0, 4.0, 6.0], true, 6.0);
        assert_eq!(m.distance_to_goal, 0.0);
        assert_eq!((m.success, m.oracle_success, m.spl), (1.0, 1.0, 1.0));
        assert_eq!(m.path_length, 6.0);
        assert_eq!(m.steps_taken, 3);
        // DTW of [0, 2, 4, 6] against [0 … 6]: 1 + 1 + 1 (each odd reference point is 1 m from
        // its nearest agent position) = 3.
        assert!(close(
            dtw(
                &line(&[0.0, 2.0, 4.0, 6.0]),
                &line(&[0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
            ),
            3.0
        ));
        assert!(close(m.ndtw, (-3.0f64 / (7.0 * 3.0)).exp()));
        assert!(close(m.sdtw, m.ndtw));
        assert!(close(m.start_distance_to_goal, 6.0));
    }

    #[test]
    fn a_stop_exactly_at_three_metres_is_no_success() {
        let m = episode(&[0.0, 3.0], true, 6.0);
        assert_eq!(m.distance_to_goal, 3.0);
        assert_eq!(m.success, 0.0);
        assert_eq!(m.oracle_success, 0.0, "3.0 is not < 3.0");
        assert_eq!((m.spl, m.sdtw, m.sdtw_fastdtw), (0.0, 0.0, 0.0));
        // Just inside counts.
        let m = episode(&[0.0, 3.000_001], true, 6.0);
        assert_eq!((m.success, m.oracle_success), (1.0, 1.0));
        assert!(close(m.spl, 6.0 / 6.0 * (6.0 / 6.0)) || m.spl > 0.0);
        assert!(close(m.spl, 1.0 * 6.0 / 6.0f64.max(3.000_001)));
    }

    #[test]
    fn passing_near_the_goal_is_an_oracle_success_only() {
        // Within 1 m of the goal, then back to 3 m away, stop.
        let m = episode(&[0.0, 5.0, 3.0], true, 6.0);
        assert_eq!((m.success, m.oracle_success), (0.0, 1.0));
        assert_eq!(m.path_length, 7.0);
    }

    #[test]
    fn a_never_stopping_episode_fails_even_at_the_goal() {
        let m = episode(&[0.0, 3.0, 6.0], false, 6.0);
        assert_eq!(m.distance_to_goal, 0.0);
        assert_eq!((m.success, m.oracle_success, m.spl), (0.0, 1.0, 0.0));
        assert!(m.ndtw > 0.8);
        assert_eq!((m.sdtw, m.sdtw_fastdtw), (0.0, 0.0));
    }

    #[test]
    fn zero_length_paths() {
        // Started 1 m from the goal and stopped at once: a success with SPL 1 (d0 / max(d0, 0)).
        let m = episode(&[5.0], true, 6.0);
        assert_eq!((m.path_length, m.steps_taken), (0.0, 0));
        assert_eq!((m.success, m.spl), (1.0, 1.0));
        // Started on the goal: d0 = TL = 0, SPL = success.
        let m = episode(&[6.0], true, 6.0);
        assert_eq!((m.start_distance_to_goal, m.spl), (0.0, 1.0));
        let m = episode(&[6.0], false, 6.0);
        assert_eq!((m.success, m.spl, m.oracle_success), (0.0, 0.0, 1.0));
        // Started far away and never moved.
        let m = episode(&[0.0, 0.0, 0.0], true, 6.0);
        assert_eq!(
            (m.path_length, m.steps_taken, m.success, m.spl),
            (0.0, 2, 0.0, 0.0)
        );
        // DTW of the single position [0] against [0 … 6] = 0 + 1 + … + 6 = 21.
        assert!(close(m.ndtw, (-21.0f64 / 21.0).exp()));
    }

    #[test]
    fn spl_penalises_detours() {
        // 6 m start-goal, 10 m walked: SPL = 6 / 10.
        let m = episode(&[0.0, 8.0, 6.0], true, 6.0);
        assert_eq!(m.success, 1.0);
        assert!(close(m.spl, 0.6));
    }

    #[test]
    fn duplicates_are_removed_for_dtw_but_steps_count() {
        let a = episode(&[0.0, 0.0, 2.0, 2.0, 4.0, 6.0], true, 6.0);
        let b = episode(&[0.0, 2.0, 4.0, 6.0], true, 6.0);
        assert_eq!(a.ndtw, b.ndtw);
        assert_eq!(a.steps_taken, 5);
        assert_eq!(a.path_length, b.path_length);
    }

    #[test]
    fn errors() {
        struct Nowhere;
        impl GoalDistance for Nowhere {
            fn distance_to_goal(&self, _: [f64; 3]) -> Option<f64> {
                None
            }
        }
        let goal = Euclidean { goal: [0.0; 3] };
        let empty = Trajectory {
            positions: vec![],
            stop_called: true,
        };
        assert_eq!(
            score(&empty, &line(&[0.0]), &goal),
            Err(Error::EmptyTrajectory)
        );
        let one = Trajectory {
            positions: line(&[1.0]),
            stop_called: true,
        };
        assert_eq!(score(&one, &[], &goal), Err(Error::EmptyReference));
        assert!(matches!(
            score(&one, &line(&[0.0]), &Nowhere),
            Err(Error::Unreachable { which: "start", .. })
        ));
    }

    #[test]
    fn means_over_episodes() {
        let a = episode(&[0.0, 2.0, 4.0, 6.0], true, 6.0);
        let b = episode(&[0.0, 3.0], true, 6.0);
        let s = summarise(&[a.clone(), b.clone()]).unwrap();
        assert_eq!(s.episodes, 2);
        assert_eq!(s.success, 0.5);
        assert!(close(s.distance_to_goal, 1.5));
        assert!(close(s.steps_taken, 2.0));
        assert!(close(s.ndtw, f64::midpoint(a.ndtw, b.ndtw)));
        assert!(summarise(&[]).is_none());
    }

    /// `[((k·a + b) mod c) / d, ((k·e + f) mod g) / h, ((7k) mod 5) / 10 · z]` for k < n.
    #[allow(clippy::too_many_arguments)]
    fn scrambled(
        n: usize,
        a: usize,
        b: usize,
        c: usize,
        d: f64,
        e: usize,
        f: usize,
        g: usize,
        h: f64,
        z: f64,
    ) -> Vec<[f64; 3]> {
        (0..n)
            .map(|k| {
                [
                    ((k * a + b) % c) as f64 / d,
                    ((k * e + f) % g) as f64 / h,
                    ((k * 7) % 5) as f64 / 10.0 * z,
                ]
            })
            .collect()
    }

    #[test]
    fn fastdtw_matches_the_python_package() {
        type Case = (&'static str, Vec<[f64; 3]>, Vec<[f64; 3]>, f64, f64);
        // Golden values from fastdtw 0.3.4 (pure Python), `fastdtw(q, r, dist=euclidean)[0]`
        // and `dtw(q, r, dist=euclidean)[0]`, the way VLN-CE calls it.
        let q_short = |n, z| scrambled(n, 37, 11, 23, 7.0, 53, 5, 19, 5.0, z);
        let r_short = |n| scrambled(n, 29, 3, 17, 4.0, 41, 7, 13, 3.0, 1.0);
        let walk_q: Vec<[f64; 3]> = (0..33)
            .map(|k| [k as f64 * 0.25, ((k * 13) % 7) as f64 / 10.0, 0.0])
            .collect();
        let walk_r: Vec<[f64; 3]> = (0..41).map(|k| [k as f64 * 0.2, 0.1, 0.0]).collect();
        let cases: [Case; 5] = [
            (
                "scrambled",
                q_short(9, 0.0),
                r_short(14),
                22.662_331_965_169_77,
                22.662_331_965_169_77,
            ),
            (
                "long",
                q_short(40, 1.0),
                r_short(57),
                88.880_937_657_153_99,
                79.205_432_929_269_76,
            ),
            (
                "walk",
                walk_q,
                walk_r,
                9.822_500_532_628_633,
                9.822_500_532_628_633,
            ),
            (
                "short",
                q_short(2, 0.0),
                r_short(6),
                11.937_397_694_363_75,
                11.937_397_694_363_75,
            ),
            (
                "mid",
                q_short(23, 1.0),
                r_short(8),
                35.253_875_314_635_4,
                33.749_578_585_575_456,
            ),
        ];
        for (name, q, r, fast, exact) in cases {
            assert!(
                (fast_dtw(&q, &r, 1) - fast).abs() < 1e-9,
                "{name}: fastdtw {} vs {fast}",
                fast_dtw(&q, &r, 1)
            );
            assert!(
                (dtw(&q, &r) - exact).abs() < 1e-9,
                "{name}: dtw {} vs {exact}",
                dtw(&q, &r)
            );
        }
    }

    #[test]
    fn exact_dtw_by_hand() {
        // a = [0, 1, 2], b = [0, 2]: 0↔0 (0), 1↔0 or 1↔2 (1), 2↔2 (0) = 1.
        assert!(close(dtw(&line(&[0.0, 1.0, 2.0]), &line(&[0.0, 2.0])), 1.0));
        assert!(close(dtw(&line(&[1.0]), &line(&[1.0])), 0.0));
        assert!(dtw(&[], &line(&[1.0])).is_infinite());
        // Symmetric.
        let (a, b) = (line(&[0.0, 5.0, 1.0, 2.0]), line(&[3.0, 0.0, 4.0]));
        assert!(close(dtw(&a, &b), dtw(&b, &a)));
    }
}
