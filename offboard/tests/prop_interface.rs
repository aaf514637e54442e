//! Property tests of the reasoning interface: the answer parser never panics and round-trips
//! every well-formed answer, the BEV transform inverts itself, and A* paths are valid paths.

use gta_offboard::answer::{Action, AnswerError, ViewRef, parse_step_answer};
use gta_offboard::nav::{NavConfig, NavGrid};
use gta_offboard::render::BevTransform;
use gta_offboard::synth::{Room, closet, default_params};
use proptest::prelude::*;
use std::sync::OnceLock;

fn grid() -> &'static NavGrid {
    static GRID: OnceLock<NavGrid> = OnceLock::new();
    GRID.get_or_init(|| {
        let mut room = Room::with_table();
        room.boxes.extend(closet(0.4, 1.6, 0.1));
        let map = room.build(default_params()).expect("room builds");
        NavGrid::from_map(&map, 0.0, &NavConfig::default())
    })
}

fn view_strategy() -> impl Strategy<Value = ViewRef> {
    prop_oneof![Just(ViewRef::Bev), (0u8..4).prop_map(ViewRef::Ego)]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn parser_never_panics_on_arbitrary_text(text in "\\PC{0,200}") {
        let _ = parse_step_answer(&text);
    }

    #[test]
    fn parser_never_panics_on_json_like_text(text in "[{}\\[\\]\":,0-9a-z \\\\]{0,120}") {
        let _ = parse_step_answer(&text);
    }

    #[test]
    fn well_formed_answers_round_trip(
        view in view_strategy(),
        u in 0.0f64..=1000.0,
        v in 0.0f64..=1000.0,
        reasoning in "[a-zA-Z0-9 .,{}\"]{0,60}",
        prose in "[a-zA-Z .]{0,30}",
    ) {
        let view_json = match view {
            ViewRef::Bev => "\"bev\"".to_owned(),
            ViewRef::Ego(i) => i.to_string(),
        };
        let obj = serde_json::json!({
            "reasoning": reasoning,
            "checklist": [{"done": true, "item": "a"}],
            "action": {"kind": "move", "view": serde_json::from_str::<serde_json::Value>(&view_json).unwrap(), "u": u, "v": v},
        });
        let text = format!("{prose}\n{obj}\n{prose}");
        let a = parse_step_answer(&text).unwrap();
        prop_assert_eq!(a.reasoning, reasoning);
        // serde_json's default float parsing may be one ulp off.
        let Action::Move(m) = a.action else {
            return Err(TestCaseError::fail("not a move"));
        };
        prop_assert_eq!(m.view, view);
        prop_assert!((m.u - u).abs() < 1e-9 && (m.v - v).abs() < 1e-9, "{:?}", m);
    }

    #[test]
    fn out_of_range_coordinates_are_always_refused(u in prop_oneof![-1e6f64..-1e-9, 1000.0001f64..1e6]) {
        let text = format!(r#"{{"reasoning": "", "checklist": [], "action": {{"kind": "move", "view": "bev", "u": {u}, "v": 5}}}}"#);
        let refused = matches!(parse_step_answer(&text), Err(AnswerError::OutOfRange { .. }));
        prop_assert!(refused);
    }

    #[test]
    fn bev_transform_round_trips(
        x0 in -50.0f64..50.0, y1 in -50.0f64..50.0, side in 1.0f64..60.0,
        px in 16u32..1024, u in 0.0f64..1000.0, v in 0.0f64..1000.0,
    ) {
        let t = BevTransform { x_min_m: x0, y_max_m: y1, side_m: side, side_px: px, left_px: 40, top_px: 20 };
        let [x, y] = t.uv_to_world(u, v);
        let [bu, bv] = t.world_to_uv(x, y);
        prop_assert!((bu - u).abs() < 1e-6 && (bv - v).abs() < 1e-6);
        let [qx, qy] = t.uv_to_pixel(u, v);
        let [cu, cv] = t.pixel_to_uv(qx, qy);
        prop_assert!((cu - u).abs() < 1e-6 && (cv - v).abs() < 1e-6);
    }

    #[test]
    fn astar_paths_are_valid(ax in 0.0f64..6.0, ay in 0.0f64..4.0, bx in 0.0f64..6.0, by in 0.0f64..4.0) {
        let g = grid();
        let (Some(a), Some(b)) = (g.nearest_traversable(ax, ay, 0.5), g.nearest_traversable(bx, by, 0.5)) else {
            return Ok(());
        };
        if let Some(path) = g.astar(a, b) {
            prop_assert_eq!(path[0], a);
            prop_assert_eq!(*path.last().unwrap(), b);
            for w in path.windows(2) {
                let (p, q) = (w[0], w[1]);
                prop_assert!(g.traversable(q));
                let (di, dj) = (p.0.abs_diff(q.0), p.1.abs_diff(q.1));
                prop_assert!(di <= 1 && dj <= 1 && di + dj > 0);
                if di == 1 && dj == 1 {
                    // No corner cutting.
                    prop_assert!(g.traversable((q.0, p.1)) && g.traversable((p.0, q.1)));
                }
            }
            // Never shorter than the straight line.
            let [sx, sy, _] = g.point(a);
            let [ex, ey, _] = g.point(b);
            prop_assert!(g.path_length_m(&path) + 1e-9 >= (ex - sx).hypot(ey - sy));
        } else {
            // Unreachable pairs only involve the closet's inside.
            let inside = |c: (usize, usize)| {
                let [x, y, _] = g.point(c);
                (0.5..1.5).contains(&x) && (0.5..1.5).contains(&y)
            };
            prop_assert!(inside(a) != inside(b), "{:?} -> {:?}", g.point(a), g.point(b));
        }
    }
}
