//! Counterfactual rollouts of candidate moves (paper Sec. IV-C, "what happens if I go
//! there?"): each candidate is decoded and validated like a real move, then rolled out on the
//! mirrored map: path, length, the topological node it ends at and its visit count, unexplored
//! space around the end, height change; optionally an imagined view from the end pose facing
//! along the path. The text of the results is built here for [`crate::prompt::rollouts_prompt`].

use gta_proto::map::VoxelMap;
use gta_proto::wire;
use nalgebra::{Isometry3, Point3};

use crate::answer::Candidate;
use crate::decode::{DecodeConfig, DecodeError, DecodeInputs, Waypoint, decode_move};
use crate::nav::{Rollout, rollout};
use crate::prompt::Vertical;
use crate::render::imagined::render_imagined_with;
use crate::render::skip::SkipCaster;
use crate::render::{ImaginedConfig, ImaginedView, PinholeCamera, camera_looking_along};

/// Merge distance of the topological graph, metres (paper: `δ_merge` = 0.8 m): an end point
/// this close to a node is at that node.
pub const DELTA_MERGE_M: f64 = 0.8;

/// What one candidate would lead to.
#[derive(Debug, Clone, PartialEq)]
pub struct CandidateOutcome {
    /// The candidate.
    pub candidate: Candidate,
    /// The validated waypoint and its rollout, or why the move would be refused.
    pub result: Result<(Waypoint, Rollout), DecodeError>,
    /// The graph node within [`DELTA_MERGE_M`] of the end, `(node, visits)`; `None` for a new
    /// place (or a refused move).
    pub end_node: Option<(u32, u32)>,
}

/// The node nearest to world `(x, y)` within `radius_m`, `(node, visits)`.
pub fn nearest_node(graph: &wire::TopoGraph, x: f64, y: f64, radius_m: f64) -> Option<(u32, u32)> {
    graph
        .nodes
        .iter()
        .map(|n| ((n.x_m - x).hypot(n.y_m - y), n))
        .filter(|(d, _)| *d <= radius_m)
        .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.node_id.cmp(&b.1.node_id)))
        .map(|(_, n)| (n.node_id, n.visit_count))
}

/// Decodes, validates and rolls out every candidate.
pub fn evaluate(
    inputs: &DecodeInputs<'_>,
    candidates: &[Candidate],
    config: &DecodeConfig,
    graph: Option<&wire::TopoGraph>,
) -> Vec<CandidateOutcome> {
    let r = inputs.robot;
    candidates
        .iter()
        .map(|c| {
            let result = decode_move(inputs, &c.mv, config).map(|w| {
                let ro = rollout(inputs.grid, [r.x, r.y, r.z], w.target_m);
                (w, ro)
            });
            let end_node = match (&result, graph) {
                (Ok((w, _)), Some(g)) => {
                    nearest_node(g, w.target_m[0], w.target_m[1], DELTA_MERGE_M)
                }
                _ => None,
            };
            CandidateOutcome {
                candidate: c.clone(),
                result,
                end_node,
            }
        })
        .collect()
}

/// The camera pose at the end of a rollout, `eye_height_m` above the floor there, looking
/// along the last segment of the path and `pitch_down_rad` down. `None` for a path of fewer
/// than two distinct points.
pub fn end_camera_pose(
    rollout: &Rollout,
    eye_height_m: f64,
    pitch_down_rad: f64,
) -> Option<Isometry3<f64>> {
    let end = *rollout.path.last()?;
    let before = rollout
        .path
        .iter()
        .rev()
        .find(|p| (p[0] - end[0]).hypot(p[1] - end[1]) > 1e-6)?;
    let yaw = (end[1] - before[1]).atan2(end[0] - before[0]);
    Some(camera_looking_along(
        Point3::new(end[0], end[1], end[2] + eye_height_m),
        yaw,
        pitch_down_rad,
    ))
}

/// Imagined views at the end of every reachable candidate, `(candidate index (0-based), view)`.
pub fn imagined_views(
    map: &VoxelMap,
    outcomes: &[CandidateOutcome],
    camera: &PinholeCamera,
    eye_height_m: f64,
    config: &ImaginedConfig,
) -> Vec<(usize, ImaginedView)> {
    let caster = SkipCaster::new(map);
    outcomes
        .iter()
        .enumerate()
        .filter_map(|(i, o)| {
            let (_, ro) = o.result.as_ref().ok()?;
            let pose = end_camera_pose(ro, eye_height_m, 0.25)?;
            Some((i, render_imagined_with(&caster, &pose, camera, config)))
        })
        .collect()
}

/// One line of the rollout report for candidate number `n` (1-based).
pub fn describe(n: usize, o: &CandidateOutcome) -> String {
    let m = &o.candidate.mv;
    let why = if o.candidate.why.is_empty() {
        String::new()
    } else {
        format!("; \"{}\"", o.candidate.why.replace('"', "'"))
    };
    let head = format!(
        "- Candidate {n} (view {}, u={:.0}, v={:.0}{why})",
        m.view, m.u, m.v
    );
    match &o.result {
        Err(e) => format!("{head}: refused: {e}."),
        Ok((w, ro)) => {
            let node = match o.end_node {
                Some((id, visits)) => format!(
                    "ends at node {id}, visited {visits} time{}",
                    if visits == 1 { "" } else { "s" }
                ),
                None => "ends at a place you have not been".to_owned(),
            };
            let dh = ro.height_change_m;
            let snapped = if w.snap_m > 0.1 {
                format!(
                    " (moved {:.1} m from the point you chose to the nearest open floor)",
                    w.snap_m
                )
            } else {
                String::new()
            };
            format!(
                "{head}: reachable{snapped}, path {:.1} m ({:.1} m straight); {node}; {:.0}% of \
                 the area around the end is unexplored; height change {}{dh:.2} m ({}).",
                w.path_length_m,
                w.distance_m,
                100.0 * ro.unknown_fraction_around_end,
                if dh >= 0.0 { "+" } else { "" },
                Vertical::from_height_change(dh).label()
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::answer::{Move, ViewRef};
    use crate::columns::{ColumnGrid, ColumnParams};
    use crate::nav::{NavConfig, NavGrid};
    use crate::render::{BevConfig, BevOverlay, Pose2, render_bev};
    use crate::synth::{Room, default_params};

    #[test]
    fn candidates_are_rolled_out_and_described() {
        let map = Room::with_table().build(default_params()).unwrap();
        let nav = NavConfig::default();
        let grid = NavGrid::from_map(&map, 0.0, &nav);
        let columns = ColumnGrid::from_map(&map, ColumnParams::for_robot(0.0, nav.robot_height_m));
        let overlay = BevOverlay {
            agent: Pose2 {
                x_m: 2.0,
                y_m: 1.0,
                yaw_rad: 0.0,
            },
            trajectory: &[],
            waypoints: &[],
        };
        let bev = render_bev(&columns, &overlay, &BevConfig::default()).transform;
        let inputs = DecodeInputs {
            map: &map,
            grid: &grid,
            bev: &bev,
            ego: &[],
            robot: Point3::new(3.0, 1.5, 0.3),
        };
        let at = |x: f64, y: f64, why: &str| {
            let [u, v] = bev.world_to_uv(x, y);
            Candidate {
                mv: Move {
                    view: ViewRef::Bev,
                    u,
                    v,
                },
                why: why.into(),
            }
        };
        let graph = wire::TopoGraph {
            nodes: vec![wire::TopoNode {
                node_id: 5,
                x_m: 1.0,
                y_m: 3.0,
                visit_count: 4,
            }],
            ..Default::default()
        };
        let candidates = [
            at(1.2, 3.0, "the \"old\" corner"),
            at(4.6, 3.2, "toward the unexplored corner"),
            at(5.8, 3.6, ""),
        ];
        let out = evaluate(&inputs, &candidates, &DecodeConfig::ground(), Some(&graph));
        assert_eq!(out[0].end_node, Some((5, 4)));
        assert_eq!(out[1].end_node, None);
        assert!(matches!(
            out[2].result,
            Err(DecodeError::UnknownSpace { .. })
        ));
        let (_, r0) = out[0].result.as_ref().unwrap();
        let (_, r1) = out[1].result.as_ref().unwrap();
        assert!(r1.unknown_fraction_around_end > r0.unknown_fraction_around_end);
        let text = describe(1, &out[0]);
        assert!(
            text.contains("reachable, path") && text.contains("node 5, visited 4 times"),
            "{text}"
        );
        assert!(text.contains("'old'"), "{text}");
        let text = describe(3, &out[2]);
        assert!(
            text.starts_with("- Candidate 3 (view bev") && text.contains("refused: the point"),
            "{text}"
        );
        // Imagined views for the two reachable candidates, facing along their paths.
        let cam = PinholeCamera::d435_scaled(48, 36);
        let views = imagined_views(&map, &out, &cam, 1.0, &ImaginedConfig::default());
        assert_eq!(views.iter().map(|v| v.0).collect::<Vec<_>>(), vec![0, 1]);
        let pose = end_camera_pose(r1, 1.0, 0.0).unwrap();
        let end = r1.path.last().unwrap();
        assert!((pose.translation.vector.z - (end[2] + 1.0)).abs() < 1e-9);
        let text = crate::prompt::rollouts_prompt(&out, &[(6, 1), (7, 2)], 3.0).unwrap();
        assert!(text.contains("Image 7: what the camera would see at the end of candidate 2"));
        assert!(text.contains("Reply with exactly one JSON object"));
    }
}
