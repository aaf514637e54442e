//! The text of the prompts (paper Sec. IV-C, "Procedural Reasoning Blueprints"):
//! `T_prompt = I_task ⊕ State(G_topo) ⊕ History(H_t) ⊕ I_instr`, plus a description of the
//! images and the answer format.
//!
//! Templates live in `offboard/prompts/`, compiled in, and are versioned by file name: a change
//! a model would read differently gets a new version rather than an edit.
//! - `checklist_v1.txt`: the first call of an episode, decomposing the instruction.
//! - `context_v1.txt`: images, instruction, checklist, state, alerts, history: the start of
//!   every step prompt.
//! - `answer_move_v1.txt`: asks for one move or `stop` (a direct step, and the commit turn of a
//!   counterfactual step).
//! - `answer_propose_v1.txt`: asks for up to K candidate moves (first turn of a counterfactual
//!   step).
//! - `rollouts_v1.txt`: what each candidate would lead to (second turn, before the answer).
//!
//! A template holds `{{name}}` placeholders; filling it fails if one is
//! left without a value or a value is given that the template does not use.

use std::fmt::Write as _;

use gta_proto::wire;

use crate::answer::{ChecklistItem, ViewRef};

/// The version of the templates this build uses.
pub const TEMPLATE_VERSION: &str = "v1";
/// The context part of every step prompt.
pub const CONTEXT_TEMPLATE: &str = include_str!("../prompts/context_v1.txt");
/// The answer part asking for one move or stop.
pub const ANSWER_MOVE_TEMPLATE: &str = include_str!("../prompts/answer_move_v1.txt");
/// The answer part asking for up to K candidates.
pub const ANSWER_PROPOSE_TEMPLATE: &str = include_str!("../prompts/answer_propose_v1.txt");
/// The rollout results of the counterfactual second turn.
pub const ROLLOUTS_TEMPLATE: &str = include_str!("../prompts/rollouts_v1.txt");
/// The checklist (task decomposition) template.
pub const CHECKLIST_TEMPLATE: &str = include_str!("../prompts/checklist_v1.txt");
/// History window `w` (paper: 5).
pub const DEFAULT_HISTORY_WINDOW: usize = 5;
/// Vertical awareness threshold, metres (paper: 0.3).
pub const VERTICAL_THRESHOLD_M: f64 = 0.3;
/// Loop threshold `τ_loop` (DESIGN §5: 3): more visits than this raise the loop alert.
pub const DEFAULT_TAU_LOOP: u32 = 3;
/// Longest thought kept per history entry, characters.
pub const MAX_THOUGHT_CHARS: usize = 400;

/// Errors filling a template.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Error {
    /// A placeholder without a value.
    #[error("template placeholder {{{{{name}}}}} has no value")]
    Unfilled {
        /// Its name.
        name: String,
    },
    /// A value for a placeholder the template does not have.
    #[error("template has no placeholder {{{{{name}}}}}")]
    Unused {
        /// Its name.
        name: String,
    },
    /// `{{` without a closing `}}`.
    #[error("template has an unclosed placeholder at byte {at}")]
    Unclosed {
        /// Byte offset.
        at: usize,
    },
}

/// Fills `template`'s `{{name}}` placeholders from `values`, each of which must be used.
pub fn fill(template: &str, values: &[(&str, &str)]) -> Result<String, Error> {
    let mut out = String::with_capacity(template.len() * 2);
    let mut used = vec![false; values.len()];
    let mut rest = template;
    let mut offset = 0;
    while let Some(i) = rest.find("{{") {
        out.push_str(&rest[..i]);
        let after = &rest[i + 2..];
        let Some(j) = after.find("}}") else {
            return Err(Error::Unclosed { at: offset + i });
        };
        let name = &after[..j];
        let k = values
            .iter()
            .position(|(n, _)| *n == name)
            .ok_or_else(|| Error::Unfilled {
                name: name.to_owned(),
            })?;
        used[k] = true;
        out.push_str(values[k].1);
        offset += i + 2 + j + 2;
        rest = &after[j + 2..];
    }
    out.push_str(rest);
    if let Some(k) = used.iter().position(|u| !u) {
        return Err(Error::Unused {
            name: values[k].0.to_owned(),
        });
    }
    Ok(out)
}

/// Vertical awareness: where the robot is relative to the floor it started on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Vertical {
    /// More than the threshold above the start.
    Upstairs,
    /// More than the threshold below the start.
    Downstairs,
    /// Within the threshold.
    SameFloor,
}

impl Vertical {
    /// From the height change since the start (paper: `Δh > 0.3 m` upstairs, `< −0.3 m`
    /// downstairs).
    pub fn from_height_change(dh_m: f64) -> Self {
        if dh_m > VERTICAL_THRESHOLD_M {
            Self::Upstairs
        } else if dh_m < -VERTICAL_THRESHOLD_M {
            Self::Downstairs
        } else {
            Self::SameFloor
        }
    }

    /// The words the prompt uses.
    pub fn label(self) -> &'static str {
        match self {
            Self::Upstairs => "Upstairs",
            Self::Downstairs => "Downstairs",
            Self::SameFloor => "Same floor",
        }
    }
}

/// `State(G_topo)`: where the robot is in its topological graph.
#[derive(Debug, Clone, PartialEq)]
pub struct TopoState {
    /// The node the robot is at.
    pub current_node: Option<u32>,
    /// Visit count of that node.
    pub current_visits: u32,
    /// Nodes in the graph.
    pub node_count: usize,
    /// Nodes visited more than once, `(node, visits)`, most visited first.
    pub revisited: Vec<(u32, u32)>,
    /// Height change since the start, metres.
    pub height_change_m: f64,
}

impl TopoState {
    /// From the robot's graph and its height change since the start.
    pub fn from_graph(graph: &wire::TopoGraph, height_change_m: f64) -> Self {
        let current_visits = graph
            .current_node_id
            .and_then(|id| graph.nodes.iter().find(|n| n.node_id == id))
            .map_or(0, |n| n.visit_count);
        let mut revisited: Vec<(u32, u32)> = graph
            .nodes
            .iter()
            .filter(|n| n.visit_count > 1)
            .map(|n| (n.node_id, n.visit_count))
            .collect();
        revisited.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
        Self {
            current_node: graph.current_node_id,
            current_visits,
            node_count: graph.nodes.len(),
            revisited,
            height_change_m,
        }
    }

    /// Vertical awareness of this state.
    pub fn vertical(&self) -> Vertical {
        Vertical::from_height_change(self.height_change_m)
    }

    fn render(&self) -> String {
        let mut s = String::new();
        match self.current_node {
            Some(id) => {
                let _ = writeln!(
                    s,
                    "- Current node: {id} (visited {} time{}); the graph has {} node{}.",
                    self.current_visits,
                    if self.current_visits == 1 { "" } else { "s" },
                    self.node_count,
                    if self.node_count == 1 { "" } else { "s" }
                );
            }
            None => s.push_str("- Current node: none yet (this is the start).\n"),
        }
        if self.revisited.is_empty() {
            s.push_str("- Nodes visited more than once: none.\n");
        } else {
            let list: Vec<String> = self
                .revisited
                .iter()
                .take(8)
                .map(|(n, c)| format!("{n} ({c} visits)"))
                .collect();
            let _ = writeln!(s, "- Nodes visited more than once: {}.", list.join(", "));
        }
        let dh = self.height_change_m;
        let _ = write!(
            s,
            "- Floor: {} ({}{:.2} m from the start).",
            self.vertical().label(),
            if dh >= 0.0 { "+" } else { "" },
            dh
        );
        s
    }
}

/// Safety alerts injected into the prompt.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Alerts {
    /// The current node's visit count exceeds `τ_loop`: `(node, visits)`.
    pub loop_detected: Option<(u32, u32)>,
    /// Why the previous action failed.
    pub previous_action_failed: Option<String>,
    /// Other alerts from the robot, as text.
    pub other: Vec<String>,
}

impl Alerts {
    /// The alerts of a step: the loop alert from the graph (visits `> tau_loop`), and the
    /// robot's alerts (loop and action-failed ones fill their slots, the rest are listed).
    pub fn collect(topo: &TopoState, tau_loop: u32, robot: &[wire::Alert]) -> Self {
        let mut out = Self::default();
        if let Some(node) = topo.current_node
            && topo.current_visits > tau_loop
        {
            out.loop_detected = Some((node, topo.current_visits));
        }
        for a in robot {
            match a.kind() {
                wire::AlertKind::LoopDetected => {
                    if out.loop_detected.is_none() {
                        out.loop_detected =
                            Some((topo.current_node.unwrap_or(0), topo.current_visits));
                    }
                }
                wire::AlertKind::ActionFailed => {
                    out.previous_action_failed = Some(a.text.clone());
                }
                _ => out.other.push(a.text.clone()),
            }
        }
        out
    }

    fn render(&self) -> String {
        let mut lines = Vec::new();
        if let Some((node, visits)) = self.loop_detected {
            lines.push(format!(
                "- CRITICAL: Potential Loop Detected: you are at node {node} for visit {visits}. \
                 Do not repeat the moves that brought you back here; choose a direction you have \
                 not explored."
            ));
        }
        if let Some(why) = &self.previous_action_failed {
            lines.push(format!(
                "- WARNING: previous action failed: {why}. Choose a different point."
            ));
        }
        for o in &self.other {
            lines.push(format!("- {o}"));
        }
        if lines.is_empty() {
            "- none".to_owned()
        } else {
            lines.join("\n")
        }
    }
}

/// One step of the execution history.
#[derive(Debug, Clone, PartialEq)]
pub struct HistoryEntry {
    /// Step number (1-based).
    pub step: u32,
    /// The model's reasoning at that step.
    pub thought: String,
    /// The view it chose (none for `stop` or an unusable answer).
    pub view: Option<ViewRef>,
    /// What was done, e.g. `move to (512, 300) in view bev`.
    pub action: String,
    /// How it ended, e.g. `reached`, `failed: blocked`.
    pub outcome: String,
}

fn shorten(s: &str, max: usize) -> String {
    let s = s.split_whitespace().collect::<Vec<_>>().join(" ");
    if s.chars().count() <= max {
        s
    } else {
        let cut: String = s.chars().take(max).collect();
        format!("{cut}…")
    }
}

fn render_history(history: &[HistoryEntry], window: usize) -> String {
    let start = history.len().saturating_sub(window);
    let recent = &history[start..];
    if recent.is_empty() {
        return "- none (this is the first step)".to_owned();
    }
    recent
        .iter()
        .map(|h| {
            format!(
                "- Step {}: thought: {}\n  view: {}; action: {}; outcome: {}",
                h.step,
                shorten(&h.thought, MAX_THOUGHT_CHARS),
                h.view.map_or_else(|| "none".to_owned(), |v| v.to_string()),
                h.action,
                h.outcome
            )
        })
        .collect::<Vec<_>>()
        .join("\n")
}

fn render_checklist(items: &[ChecklistItem]) -> String {
    if items.is_empty() {
        return "- (empty)".to_owned();
    }
    items
        .iter()
        .map(|i| format!("- {i}"))
        .collect::<Vec<_>>()
        .join("\n")
}

/// What the images attached to the step are, in order.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageList {
    /// Side of the BEV's map area, metres.
    pub bev_side_m: f64,
    /// The ego views attached (view ids, in order).
    pub ego_view_ids: Vec<u8>,
    /// Set when the ego views were taken away from the current position (view-selection
    /// fallback): how far, metres.
    pub ego_fallback_m: Option<f64>,
}

impl ImageList {
    fn render(&self) -> String {
        let mut s = format!(
            "Image 1: the bird's-eye view (view \"bev\"), a top-down map {:.1} m across.\n",
            self.bev_side_m
        );
        for (k, id) in self.ego_view_ids.iter().enumerate() {
            let dir = match id {
                0 => "ahead (0°)",
                1 => "to your left (90°)",
                2 => "behind you (180°)",
                _ => "to your right (270°)",
            };
            let _ = writeln!(
                s,
                "Image {}: ego view {id}, the camera facing {dir}.",
                k + 2
            );
        }
        if let Some(d) = self.ego_fallback_m {
            let _ = writeln!(
                s,
                "No camera view was taken where you are now: the ego views were taken {d:.1} m away."
            );
        }
        s
    }
}

/// Everything a step prompt says.
#[derive(Debug, Clone, Copy)]
pub struct StepInputs<'a> {
    /// `"ground robot"` or `"drone"`.
    pub robot_kind: &'a str,
    /// The original instruction.
    pub instruction: &'a str,
    /// The checklist as the model last updated it.
    pub checklist: &'a [ChecklistItem],
    /// The topological state.
    pub topo: &'a TopoState,
    /// The alerts.
    pub alerts: &'a Alerts,
    /// The whole history; the last `history_window` entries are shown.
    pub history: &'a [HistoryEntry],
    /// History window `w`.
    pub history_window: usize,
    /// The images.
    pub images: &'a ImageList,
    /// Largest move distance, metres.
    pub d_max_m: f64,
}

fn context(inputs: &StepInputs<'_>) -> Result<String, Error> {
    let images = inputs.images.render();
    let checklist = render_checklist(inputs.checklist);
    let state = inputs.topo.render();
    let alerts = inputs.alerts.render();
    let history = render_history(inputs.history, inputs.history_window);
    let window = inputs.history_window.to_string();
    fill(
        CONTEXT_TEMPLATE,
        &[
            ("robot_kind", inputs.robot_kind),
            ("images", images.trim_end()),
            ("instruction", inputs.instruction.trim()),
            ("checklist", &checklist),
            ("state", &state),
            ("alerts", &alerts),
            ("history_window", &window),
            ("history", &history),
        ],
    )
}

fn answer_move(d_max_m: f64) -> Result<String, Error> {
    fill(
        ANSWER_MOVE_TEMPLATE,
        &[("d_max_m", &format!("{d_max_m:.1}"))],
    )
}

/// Builds the text of a step prompt that asks for one move or `stop`.
pub fn step_prompt(inputs: &StepInputs<'_>) -> Result<String, Error> {
    Ok(context(inputs)? + &answer_move(inputs.d_max_m)?)
}

/// Builds the text of the first turn of a counterfactual step: up to `k` candidates.
pub fn propose_prompt(inputs: &StepInputs<'_>, k: usize) -> Result<String, Error> {
    let answer = fill(
        ANSWER_PROPOSE_TEMPLATE,
        &[
            ("k", &k.to_string()),
            ("d_max_m", &format!("{:.1}", inputs.d_max_m)),
        ],
    )?;
    Ok(context(inputs)? + &answer)
}

/// Builds the second turn of a counterfactual step: what each candidate would lead to, which
/// attached images are imagined views (`(image number, candidate index)`, both 1-based), and
/// the request for one move.
pub fn rollouts_prompt(
    outcomes: &[crate::counterfactual::CandidateOutcome],
    imagined: &[(usize, usize)],
    d_max_m: f64,
) -> Result<String, Error> {
    let lines: Vec<String> = outcomes
        .iter()
        .enumerate()
        .map(|(i, o)| crate::counterfactual::describe(i + 1, o))
        .collect();
    let rollouts = if lines.is_empty() {
        "- (no candidates)".to_owned()
    } else {
        lines.join("\n")
    };
    let mut imagined_text = String::new();
    for (img, cand) in imagined {
        let _ = writeln!(
            imagined_text,
            "Image {img}: what the camera would see at the end of candidate {cand}, facing \
             along its path (rendered from the map; dark hatching = never observed)."
        );
    }
    let part = fill(
        ROLLOUTS_TEMPLATE,
        &[("rollouts", &rollouts), ("imagined", &imagined_text)],
    )?;
    Ok(part + &answer_move(d_max_m)?)
}

/// Builds the text of the checklist (task decomposition) prompt.
pub fn checklist_prompt(instruction: &str) -> Result<String, Error> {
    fill(CHECKLIST_TEMPLATE, &[("instruction", instruction.trim())])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fill_checks_both_directions() {
        assert_eq!(fill("a {{x}} b {{x}}", &[("x", "1")]).unwrap(), "a 1 b 1");
        assert_eq!(
            fill("a {{x}} {{y}}", &[("x", "1")]),
            Err(Error::Unfilled { name: "y".into() })
        );
        assert_eq!(
            fill("a {{x}}", &[("x", "1"), ("z", "2")]),
            Err(Error::Unused { name: "z".into() })
        );
        assert_eq!(fill("a {{x", &[]), Err(Error::Unclosed { at: 2 }));
        // A value holding braces is not expanded again.
        assert_eq!(fill("{{x}}", &[("x", "{{y}}")]).unwrap(), "{{y}}");
    }

    #[test]
    fn both_templates_fill() {
        let p = checklist_prompt("  Walk past the sofa and stop at the door. ").unwrap();
        assert!(p.contains("Instruction: \"Walk past the sofa and stop at the door.\""));
        assert!(!p.contains("{{"));
    }

    #[test]
    fn vertical_awareness_thresholds() {
        assert_eq!(Vertical::from_height_change(0.31), Vertical::Upstairs);
        assert_eq!(Vertical::from_height_change(0.3), Vertical::SameFloor);
        assert_eq!(Vertical::from_height_change(-0.31), Vertical::Downstairs);
        assert_eq!(Vertical::Downstairs.label(), "Downstairs");
    }

    #[test]
    fn topo_state_and_loop_alert_from_the_graph() {
        let graph = wire::TopoGraph {
            nodes: vec![
                wire::TopoNode {
                    node_id: 1,
                    x_m: 0.0,
                    y_m: 0.0,
                    visit_count: 2,
                },
                wire::TopoNode {
                    node_id: 2,
                    x_m: 1.0,
                    y_m: 0.0,
                    visit_count: 4,
                },
                wire::TopoNode {
                    node_id: 3,
                    x_m: 2.0,
                    y_m: 0.0,
                    visit_count: 1,
                },
            ],
            edges: vec![],
            current_node_id: Some(2),
            vertical_status: 0,
        };
        let topo = TopoState::from_graph(&graph, 0.0);
        assert_eq!(topo.current_visits, 4);
        assert_eq!(topo.revisited, vec![(2, 4), (1, 2)]);
        let failed = wire::Alert {
            kind: wire::AlertKind::ActionFailed as i32,
            text: "blocked by an obstacle".into(),
            ..Default::default()
        };
        let alerts = Alerts::collect(&topo, 3, &[failed]);
        assert_eq!(alerts.loop_detected, Some((2, 4)));
        let text = alerts.render();
        assert!(text.contains("CRITICAL: Potential Loop Detected"), "{text}");
        assert!(
            text.contains("previous action failed: blocked by an obstacle"),
            "{text}"
        );
        // At the threshold, no loop alert.
        let alerts = Alerts::collect(
            &TopoState {
                current_visits: 3,
                ..topo
            },
            3,
            &[],
        );
        assert_eq!(alerts.render(), "- none");
    }

    #[test]
    fn history_keeps_the_last_w_steps() {
        let h: Vec<HistoryEntry> = (1..=8)
            .map(|i| HistoryEntry {
                step: i,
                thought: format!("thought {i}"),
                view: Some(ViewRef::Ego(1)),
                action: "move".into(),
                outcome: "reached".into(),
            })
            .collect();
        let text = render_history(&h, 5);
        assert!(!text.contains("Step 3:") && text.contains("Step 4:") && text.contains("Step 8:"));
        assert_eq!(text.matches("- Step").count(), 5);
    }
}
