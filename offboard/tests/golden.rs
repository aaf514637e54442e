//! Golden files of the reasoning interface: the BEV and an imagined view of the synthetic room
//! (compared with a tolerance: mean absolute difference per channel), and a full step prompt
//! (compared exactly).
//!
//! `GTA_UPDATE_GOLDEN=1 cargo test -p gta-offboard --test golden` rewrites the files in
//! `offboard/golden/`; review the images before committing them.

// Test helpers outside `#[test]` functions: a failure here is a test failure.
#![allow(clippy::unwrap_used)]

use std::path::PathBuf;

use gta_offboard::columns::{ColumnGrid, ColumnParams};
use gta_offboard::raster::Image;
use gta_offboard::render::{
    BevConfig, BevOverlay, ImaginedConfig, PinholeCamera, Pose2, camera_looking_along, render_bev,
    render_imagined,
};
use gta_offboard::synth::{Room, default_params};
use nalgebra::Point3;

/// Largest mean absolute difference per channel (0..=255) an image may have from its golden.
const TOLERANCE: f64 = 1.0;

fn golden_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("golden")
}

fn update() -> bool {
    std::env::var("GTA_UPDATE_GOLDEN").is_ok_and(|v| v == "1")
}

fn check_image(name: &str, image: &Image) {
    let path = golden_dir().join(name);
    let png = image.to_png().unwrap();
    if update() {
        std::fs::create_dir_all(golden_dir()).unwrap();
        std::fs::write(&path, &png).unwrap();
        return;
    }
    let bytes = std::fs::read(&path).unwrap_or_else(|err| {
        panic!(
            "cannot read {} ({err}); GTA_UPDATE_GOLDEN=1 writes it",
            path.display()
        )
    });
    let golden = Image::from_png(&bytes).unwrap();
    let diff = image.mean_abs_diff(&golden).unwrap_or_else(|| {
        panic!(
            "{name}: size {}×{} differs from the golden {}×{}",
            image.width(),
            image.height(),
            golden.width(),
            golden.height()
        )
    });
    eprintln!("{name}: mean abs diff {diff:.4} (tolerance {TOLERANCE})");
    assert!(
        diff <= TOLERANCE,
        "{name}: mean abs diff {diff:.3} > {TOLERANCE} (GTA_UPDATE_GOLDEN=1 rewrites it after review)"
    );
}

fn check_text(name: &str, text: &str) {
    let path = golden_dir().join(name);
    if update() {
        std::fs::create_dir_all(golden_dir()).unwrap();
        std::fs::write(&path, text).unwrap();
        return;
    }
    let golden = std::fs::read_to_string(&path).unwrap_or_else(|err| {
        panic!(
            "cannot read {} ({err}); GTA_UPDATE_GOLDEN=1 writes it",
            path.display()
        )
    });
    if golden != text {
        let line = golden
            .lines()
            .zip(text.lines())
            .position(|(a, b)| a != b)
            .unwrap_or_else(|| golden.lines().count().min(text.lines().count()));
        panic!(
            "{name} differs from the golden at line {} (GTA_UPDATE_GOLDEN=1 rewrites it):\n\
             golden: {:?}\n   now: {:?}",
            line + 1,
            golden.lines().nth(line),
            text.lines().nth(line)
        );
    }
}

#[test]
fn bev_of_the_room_matches_golden() {
    let map = Room::with_table().build(default_params()).unwrap();
    let columns = ColumnGrid::from_map(&map, ColumnParams::for_robot(0.0, 1.0));
    let overlay = BevOverlay {
        agent: Pose2 {
            x_m: 1.5,
            y_m: 1.0,
            yaw_rad: 0.6,
        },
        trajectory: &[[1.5, 1.0], [2.6, 1.2], [3.0, 3.2], [5.0, 3.4]],
        waypoints: &[[0.6, 0.6], [1.0, 0.8], [1.5, 1.0]],
    };
    let config = BevConfig {
        max_side_px: 320,
        min_side_px: 320,
        ..BevConfig::default()
    };
    let bev = render_bev(&columns, &overlay, &config);
    check_image("bev_room.png", &bev.image);
}

#[test]
fn imagined_view_of_the_room_matches_golden() {
    let map = Room::with_table().build(default_params()).unwrap();
    let camera = PinholeCamera::d435_scaled(160, 120);
    let pose = camera_looking_along(Point3::new(1.0, 1.2, 1.2), 0.35, 0.3);
    let view = render_imagined(&map, &pose, &camera, &ImaginedConfig::default());
    check_image("imagined_room.png", &view.image);
}

#[test]
fn step_prompt_matches_golden() {
    use gta_offboard::answer::{ChecklistItem, ViewRef};
    use gta_offboard::prompt::{
        Alerts, HistoryEntry, ImageList, StepInputs, TopoState, checklist_prompt, propose_prompt,
        step_prompt,
    };
    use gta_proto::wire;

    let graph = wire::TopoGraph {
        nodes: vec![
            wire::TopoNode {
                node_id: 0,
                x_m: 0.0,
                y_m: 0.0,
                visit_count: 2,
            },
            wire::TopoNode {
                node_id: 1,
                x_m: 1.2,
                y_m: 0.3,
                visit_count: 4,
            },
            wire::TopoNode {
                node_id: 2,
                x_m: 2.5,
                y_m: 1.0,
                visit_count: 1,
            },
        ],
        edges: vec![],
        current_node_id: Some(1),
        vertical_status: wire::VerticalStatus::Upstairs as i32,
    };
    let topo = TopoState::from_graph(&graph, 0.42);
    let robot_alerts = [
        wire::Alert {
            kind: wire::AlertKind::ActionFailed as i32,
            text: "the path to (2.10, 0.80) is blocked".into(),
            ..Default::default()
        },
        wire::Alert {
            kind: wire::AlertKind::Battery as i32,
            text: "battery at 25%".into(),
            ..Default::default()
        },
    ];
    let alerts = Alerts::collect(&topo, 3, &robot_alerts);
    let history: Vec<HistoryEntry> = (1..=6)
        .map(|i| HistoryEntry {
            step: i,
            thought: format!("Step {i}: the hallway continues to the left, the stairs are ahead."),
            view: Some(if i % 2 == 0 {
                ViewRef::Bev
            } else {
                ViewRef::Ego(1)
            }),
            action: format!(
                "move to ({}, 400) in view {}",
                100 * i,
                if i % 2 == 0 { "bev" } else { "1" }
            ),
            outcome: if i == 6 {
                "failed: blocked".to_owned()
            } else {
                "reached".to_owned()
            },
        })
        .collect();
    let checklist = [
        ChecklistItem {
            done: true,
            text: "Leave the bedroom".into(),
        },
        ChecklistItem {
            done: true,
            text: "Go up the stairs".into(),
        },
        ChecklistItem {
            done: false,
            text: "Stop next to the plant".into(),
        },
    ];
    let images = ImageList {
        bev_side_m: 7.3,
        ego_view_ids: vec![0, 1, 2, 3],
        ego_fallback_m: Some(0.8),
    };
    let inputs = StepInputs {
        robot_kind: "ground robot",
        instruction: "Leave the bedroom, go up the stairs and stop next to the plant.",
        checklist: &checklist,
        topo: &topo,
        alerts: &alerts,
        history: &history,
        history_window: 5,
        images: &images,
        d_max_m: 3.0,
    };
    check_text("step_prompt_v1.txt", &step_prompt(&inputs).unwrap());
    check_text(
        "propose_prompt_v1.txt",
        &propose_prompt(&inputs, 3).unwrap(),
    );
    let prompt =
        checklist_prompt("Leave the bedroom, go up the stairs and stop next to the plant.")
            .unwrap();
    check_text("checklist_prompt_v1.txt", &prompt);
}

#[test]
fn rollouts_prompt_matches_golden() {
    use gta_offboard::answer::{Candidate, Move, ViewRef};
    use gta_offboard::counterfactual::evaluate;
    use gta_offboard::decode::{DecodeConfig, DecodeInputs};
    use gta_offboard::nav::{NavConfig, NavGrid};
    use gta_offboard::prompt::rollouts_prompt;
    use gta_proto::wire;

    let map = Room::with_table().build(default_params()).unwrap();
    let nav = NavConfig::default();
    let grid = NavGrid::from_map(&map, 0.0, &nav);
    let columns = ColumnGrid::from_map(&map, ColumnParams::for_robot(0.0, nav.robot_height_m));
    let overlay = BevOverlay {
        agent: Pose2 {
            x_m: 3.0,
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
        robot: Point3::new(3.0, 1.0, 0.3),
    };
    let candidate = |x: f64, y: f64, why: &str| {
        let [u, v] = bev.world_to_uv(x, y);
        Candidate {
            mv: Move {
                view: ViewRef::Bev,
                u: u.round(),
                v: v.round(),
            },
            why: why.into(),
        }
    };
    let graph = wire::TopoGraph {
        nodes: vec![wire::TopoNode {
            node_id: 2,
            x_m: 1.5,
            y_m: 2.5,
            visit_count: 3,
        }],
        ..Default::default()
    };
    let candidates = [
        candidate(1.4, 2.6, "back to the entrance"),
        candidate(4.8, 3.0, "the unexplored corner behind the table"),
        candidate(4.0, 2.0, "on the table"),
        candidate(0.5, 3.8, "the far corner"),
    ];
    let outcomes = evaluate(&inputs, &candidates, &DecodeConfig::ground(), Some(&graph));
    let text = rollouts_prompt(&outcomes, &[(6, 1), (7, 2)], 3.0).unwrap();
    check_text("rollouts_prompt_v1.txt", &text);
}
