//! The topological graph `G_topo` of the paper (Sec. III, Alg. 1): places the robot reached, as
//! nodes `⟨p_i, c_i⟩` (a 2D world position and a visit count).
//!
//! On reaching a pose ([`TopoGraph::visit`]): if the nearest node is closer than `δ_merge`
//! (0.8 m) its count goes up, otherwise a new node is added there. A count above `τ_loop`
//! (default 3) raises "CRITICAL: Potential Loop Detected". Vertical awareness compares the height
//! at each visit with the height at the episode's first visit: more than 0.3 m above is
//! "Upstairs", more than 0.3 m below "Downstairs".
//!
//! Beyond the paper, consecutive visits to different nodes add an undirected edge between them
//! (the wire `TopoGraph` carries edges, and they show how places connect). Nodes keep the position
//! of their first visit (the paper updates only the count). Ties in the nearest-node search go to
//! the lowest id, so the graph is a deterministic function of the visit sequence.

use std::collections::BTreeSet;

use gta_proto::wire::{self, Alert, AlertKind, AlertSeverity, Timestamp, VerticalStatus};
use thiserror::Error;

/// The text of the paper's loop alert.
pub const LOOP_ALERT_TEXT: &str = "CRITICAL: Potential Loop Detected";

/// Errors of the topological graph.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum Error {
    /// A visit at a position with a NaN or infinite coordinate.
    #[error("topological graph: visit at a non-finite position {position_m:?}")]
    NotFinite {
        /// The position given.
        position_m: [f64; 3],
    },
}

/// The graph's thresholds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Params {
    /// `δ_merge`: a visit closer than this to a node counts as that node, metres.
    pub merge_radius_m: f64,
    /// `τ_loop`: a visit count above this raises the loop alert.
    pub loop_threshold: u32,
    /// Vertical awareness: a height change beyond this from the start is another floor, metres.
    pub vertical_threshold_m: f64,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            merge_radius_m: 0.8,
            loop_threshold: 3,
            vertical_threshold_m: 0.3,
        }
    }
}

/// One place.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Node {
    /// Identity, in order of creation from 0.
    pub id: u32,
    /// World `(x, y)` of the first visit, metres.
    pub position_m: [f64; 2],
    /// How often the robot has been here.
    pub visits: u32,
}

/// Where the robot is relative to the episode's starting floor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Vertical {
    /// Within the threshold of the start height.
    Level,
    /// More than the threshold above.
    Upstairs,
    /// More than the threshold below.
    Downstairs,
}

impl Vertical {
    /// The word the prompt uses.
    pub fn label(self) -> &'static str {
        match self {
            Self::Level => "Level",
            Self::Upstairs => "Upstairs",
            Self::Downstairs => "Downstairs",
        }
    }

    /// The wire value.
    pub fn to_wire(self) -> VerticalStatus {
        match self {
            Self::Level => VerticalStatus::Level,
            Self::Upstairs => VerticalStatus::Upstairs,
            Self::Downstairs => VerticalStatus::Downstairs,
        }
    }
}

/// The outcome of one visit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Visit {
    /// The node visited.
    pub node_id: u32,
    /// Whether the visit created it.
    pub new_node: bool,
    /// Its visit count after this visit.
    pub visits: u32,
    /// Whether the count is above `τ_loop` (the paper's loop alert).
    pub loop_detected: bool,
    /// Height relative to the episode's first visit, metres.
    pub height_change_m: f64,
    /// Vertical awareness after this visit.
    pub vertical: Vertical,
    /// Whether `vertical` differs from before this visit.
    pub vertical_changed: bool,
}

impl Visit {
    /// The alerts this visit raises: the loop alert, and a change of floor.
    pub fn alerts(&self, stamp: Timestamp) -> Vec<Alert> {
        let mut out = Vec::new();
        if self.loop_detected {
            out.push(Alert {
                stamp: Some(stamp),
                severity: AlertSeverity::Critical.into(),
                kind: AlertKind::LoopDetected.into(),
                text: format!(
                    "{LOOP_ALERT_TEXT} (node {} visited {} times)",
                    self.node_id, self.visits
                ),
                command_id: None,
            });
        }
        if self.vertical_changed {
            out.push(Alert {
                stamp: Some(stamp),
                severity: AlertSeverity::Info.into(),
                kind: AlertKind::Vertical.into(),
                text: format!(
                    "{}: {:+.2} m from the start floor",
                    self.vertical.label(),
                    self.height_change_m
                ),
                command_id: None,
            });
        }
        out
    }
}

/// The topological graph of one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct TopoGraph {
    params: Params,
    nodes: Vec<Node>,
    edges: BTreeSet<(u32, u32)>,
    current: Option<u32>,
    start_height_m: Option<f64>,
    vertical: Vertical,
    height_change_m: f64,
}

impl TopoGraph {
    /// An empty graph.
    pub fn new(params: Params) -> Self {
        Self {
            params,
            nodes: Vec::new(),
            edges: BTreeSet::new(),
            current: None,
            start_height_m: None,
            vertical: Vertical::Level,
            height_change_m: 0.0,
        }
    }

    /// The thresholds.
    pub fn params(&self) -> &Params {
        &self.params
    }

    /// The nodes, by id.
    pub fn nodes(&self) -> &[Node] {
        &self.nodes
    }

    /// The edges, each `(lower id, higher id)`, sorted.
    pub fn edges(&self) -> impl ExactSizeIterator<Item = (u32, u32)> + '_ {
        self.edges.iter().copied()
    }

    /// The node of the last visit.
    pub fn current(&self) -> Option<&Node> {
        self.current.and_then(|id| self.nodes.get(id as usize))
    }

    /// Vertical awareness after the last visit.
    pub fn vertical(&self) -> Vertical {
        self.vertical
    }

    /// Height of the episode's first visit (the start floor), if any.
    pub fn start_height_m(&self) -> Option<f64> {
        self.start_height_m
    }

    /// Forgets everything: a new episode.
    pub fn reset(&mut self) {
        *self = Self::new(self.params);
    }

    /// The nearest node to `(x, y)` and its distance (lowest id on ties).
    pub fn nearest(&self, x: f64, y: f64) -> Option<(&Node, f64)> {
        let mut best: Option<(&Node, f64)> = None;
        for node in &self.nodes {
            let d = (node.position_m[0] - x).hypot(node.position_m[1] - y);
            if best.is_none_or(|(_, bd)| d < bd) {
                best = Some((node, d));
            }
        }
        best
    }

    /// The robot reached `position_m`: world `(x, y)` and a height for vertical awareness (the
    /// floor under the robot: a rover's z, a drone's ground height, not its flight height).
    pub fn visit(&mut self, position_m: [f64; 3]) -> Result<Visit, Error> {
        if !position_m.iter().all(|v| v.is_finite()) {
            return Err(Error::NotFinite { position_m });
        }
        let [x, y, z] = position_m;
        let merge = self
            .nearest(x, y)
            .filter(|&(_, d)| d < self.params.merge_radius_m)
            .map(|(n, _)| n.id);
        let (id, new_node) = if let Some(id) = merge {
            if let Some(node) = self.nodes.get_mut(id as usize) {
                node.visits = node.visits.saturating_add(1);
            }
            (id, false)
        } else {
            let id = u32::try_from(self.nodes.len()).unwrap_or(u32::MAX);
            self.nodes.push(Node {
                id,
                position_m: [x, y],
                visits: 1,
            });
            (id, true)
        };
        if let Some(prev) = self.current
            && prev != id
        {
            self.edges.insert((prev.min(id), prev.max(id)));
        }
        self.current = Some(id);

        let start = *self.start_height_m.get_or_insert(z);
        let dh = z - start;
        let vertical = if dh > self.params.vertical_threshold_m {
            Vertical::Upstairs
        } else if dh < -self.params.vertical_threshold_m {
            Vertical::Downstairs
        } else {
            Vertical::Level
        };
        let vertical_changed = vertical != self.vertical;
        self.vertical = vertical;
        self.height_change_m = dh;

        let visits = self.nodes.get(id as usize).map_or(1, |n| n.visits);
        Ok(Visit {
            node_id: id,
            new_node,
            visits,
            loop_detected: visits > self.params.loop_threshold,
            height_change_m: dh,
            vertical,
            vertical_changed,
        })
    }

    /// The wire message: nodes by id, edges sorted.
    pub fn to_wire(&self) -> wire::TopoGraph {
        wire::TopoGraph {
            nodes: self
                .nodes
                .iter()
                .map(|n| wire::TopoNode {
                    node_id: n.id,
                    x_m: n.position_m[0],
                    y_m: n.position_m[1],
                    visit_count: n.visits,
                })
                .collect(),
            edges: self
                .edges
                .iter()
                .map(|&(a, b)| wire::TopoEdge {
                    from_node_id: a,
                    to_node_id: b,
                })
                .collect(),
            current_node_id: self.current,
            vertical_status: self.vertical.to_wire().into(),
        }
    }
}

impl Default for TopoGraph {
    fn default() -> Self {
        Self::new(Params::default())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn visits_closer_than_the_merge_radius_bump_the_count_others_add_nodes() {
        let mut g = TopoGraph::default();
        let a = g.visit([0.0, 0.0, 0.0]).unwrap();
        assert_eq!((a.node_id, a.new_node, a.visits), (0, true, 1));
        // 0.79 m away: merged.
        let b = g.visit([0.79, 0.0, 0.0]).unwrap();
        assert_eq!((b.node_id, b.new_node, b.visits), (0, false, 2));
        // 0.8 m away is not closer than δ_merge: a new node.
        let c = g.visit([0.0, 0.8, 0.0]).unwrap();
        assert_eq!((c.node_id, c.new_node), (1, true));
        // Nearest wins: (0.0, 0.5) is 0.5 from node 0 and 0.3 from node 1.
        let d = g.visit([0.0, 0.5, 0.0]).unwrap();
        assert_eq!(d.node_id, 1);
        assert_eq!(g.nodes().len(), 2);
        assert_eq!(
            g.nodes()[0].position_m,
            [0.0, 0.0],
            "first visit's position kept"
        );
        assert_eq!(g.edges().collect::<Vec<_>>(), vec![(0, 1)]);
    }

    #[test]
    fn a_count_above_tau_loop_raises_the_papers_alert() {
        let mut g = TopoGraph::default();
        let mut loops = Vec::new();
        for i in 0..5 {
            // Walk away and come back to the origin each time.
            g.visit([3.0, 0.0, 0.0]).unwrap();
            let v = g.visit([0.1 * f64::from(i % 2), 0.0, 0.0]).unwrap();
            loops.push((v.visits, v.loop_detected));
        }
        assert_eq!(
            loops,
            vec![(1, false), (2, false), (3, false), (4, true), (5, true)],
            "τ_loop = 3: the fourth visit is the first above it"
        );
        let mut g = TopoGraph::default();
        for _ in 0..4 {
            g.visit([0.0, 0.0, 0.0]).unwrap();
        }
        let v = g.visit([0.0, 0.0, 0.0]).unwrap();
        let alerts = v.alerts(Timestamp::from_ns(7));
        assert_eq!(alerts.len(), 1);
        assert_eq!(alerts[0].kind(), AlertKind::LoopDetected);
        assert_eq!(alerts[0].severity(), AlertSeverity::Critical);
        assert!(
            alerts[0].text.starts_with(LOOP_ALERT_TEXT),
            "{}",
            alerts[0].text
        );
    }

    #[test]
    fn vertical_awareness_is_relative_to_the_first_visit() {
        let mut g = TopoGraph::default();
        let v = g.visit([0.0, 0.0, 0.0]).unwrap();
        assert_eq!((v.vertical, v.vertical_changed), (Vertical::Level, false));
        assert_eq!(g.start_height_m(), Some(0.0));
        let v = g.visit([2.0, 0.0, 0.3]).unwrap();
        assert_eq!(v.vertical, Vertical::Level, "exactly 0.3 m is not beyond");
        let v = g.visit([4.0, 0.0, 0.35]).unwrap();
        assert_eq!((v.vertical, v.vertical_changed), (Vertical::Upstairs, true));
        assert!((v.height_change_m - 0.35).abs() < 1e-9);
        let alerts = v.alerts(Timestamp::from_ns(1));
        assert_eq!(alerts.len(), 1);
        assert_eq!(alerts[0].kind(), AlertKind::Vertical);
        assert!(alerts[0].text.starts_with("Upstairs"), "{}", alerts[0].text);
        let v = g.visit([6.0, 0.0, -0.4]).unwrap();
        assert_eq!(v.vertical.label(), "Downstairs");
        let v = g.visit([8.0, 0.0, -0.2]).unwrap();
        assert_eq!((v.vertical, v.vertical_changed), (Vertical::Level, true));
        g.reset();
        assert!(g.nodes().is_empty() && g.start_height_m().is_none());
    }

    #[test]
    fn wire_message_lists_nodes_edges_current_and_vertical() {
        let mut g = TopoGraph::default();
        assert_eq!(g.to_wire().current_node_id, None);
        for p in [
            [0.0, 0.0, 0.0],
            [2.0, 0.0, 0.0],
            [2.0, 2.0, 0.5],
            [0.1, 0.0, 0.5],
        ] {
            g.visit(p).unwrap();
        }
        let w = g.to_wire();
        assert_eq!(
            w.nodes
                .iter()
                .map(|n| (n.node_id, n.visit_count))
                .collect::<Vec<_>>(),
            vec![(0, 2), (1, 1), (2, 1)]
        );
        assert_eq!(w.nodes[2].x_m, 2.0);
        assert_eq!(w.nodes[2].y_m, 2.0);
        assert_eq!(
            w.edges
                .iter()
                .map(|e| (e.from_node_id, e.to_node_id))
                .collect::<Vec<_>>(),
            vec![(0, 1), (0, 2), (1, 2)]
        );
        assert_eq!(w.current_node_id, Some(0));
        assert_eq!(w.vertical_status(), VerticalStatus::Upstairs);
        // It survives the wire.
        let up = wire::Uplink {
            msg_seq: 2,
            stamp: None,
            body: Some(wire::uplink::Body::TopoGraph(w.clone())),
        };
        let back: wire::Uplink = wire::decode(&wire::encode(&up).unwrap()).unwrap();
        assert_eq!(back.body, Some(wire::uplink::Body::TopoGraph(w)));
    }

    #[test]
    fn non_finite_visits_are_refused_and_change_nothing() {
        let mut g = TopoGraph::default();
        g.visit([0.0, 0.0, 0.0]).unwrap();
        let before = g.clone();
        assert!(g.visit([f64::NAN, 0.0, 0.0]).is_err());
        assert!(g.visit([0.0, f64::INFINITY, 0.0]).is_err());
        assert_eq!(g, before);
    }

    proptest! {
        #[test]
        fn nodes_stay_apart_and_counts_add_up(
            pts in prop::collection::vec((-5.0f64..5.0, -5.0f64..5.0), 1..200)
        ) {
            let mut g = TopoGraph::default();
            let mut replay = TopoGraph::default();
            for &(x, y) in &pts {
                let v = g.visit([x, y, 0.0]).unwrap();
                prop_assert_eq!(v, replay.visit([x, y, 0.0]).unwrap(), "deterministic");
            }
            let n = g.nodes();
            for (i, a) in n.iter().enumerate() {
                for b in &n[i + 1..] {
                    let d = (a.position_m[0] - b.position_m[0]).hypot(a.position_m[1] - b.position_m[1]);
                    prop_assert!(d >= 0.8, "nodes {} and {} only {} m apart", a.id, b.id, d);
                }
            }
            let total: u32 = n.iter().map(|n| n.visits).sum();
            prop_assert_eq!(total as usize, pts.len());
        }
    }
}
