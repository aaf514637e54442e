//! Geodesic scoring of two-storey houses (`gta:seed:N:2f`): the drone's distance to a goal on
//! the other floor goes through the stairwell, so hovering under the goal on the wrong floor is
//! not a success, while following the reference path up the stairs is.

#![allow(
    clippy::unwrap_used,
    reason = "test helpers: a failure there is the test failing"
)]

use gta_sim::episode::generate::{DRONE_HEIGHT_M, to_file};
use gta_sim::episode::stairs::stair_episodes;
use gta_sim::episode::{TrajectoryFile, world_to_habitat};
use gta_sim::eval::{self, DistanceMode};
use gta_sim::metrics::Trajectory;
use gta_sim::truth::Vehicle;
use gta_sim::world::Rect;
use gta_sim::world::storey::{StoreyTruth, generate_two_storey_house};

#[test]
fn stair_episodes_score_geodesically_across_floors() {
    let seed = (1..=20)
        .find(|&s| generate_two_storey_house(s).is_some())
        .unwrap();
    let house = generate_two_storey_house(seed).unwrap();
    let truth = StoreyTruth::new(&house);
    let specs = stair_episodes(&house, 3, 700);
    assert!(!specs.is_empty());
    let file = to_file(&specs);
    let score = |trajectories: &TrajectoryFile| {
        eval::evaluate(
            &file,
            None,
            trajectories,
            DistanceMode::Geodesic,
            Some(Vehicle::Drone),
        )
        .unwrap()
    };

    // Following the reference path up the stairs and stopping: success, NE ≈ 0.
    let follow: TrajectoryFile = file
        .episodes
        .iter()
        .map(|e| {
            let t = Trajectory {
                positions: e.reference_path.clone(),
                stop_called: true,
            };
            (e.episode_id.to_string(), t)
        })
        .collect();
    let report = score(&follow);
    let mean = report.mean.unwrap();
    assert_eq!(mean.success, 1.0);
    assert!(mean.distance_to_goal < 0.05, "NE {}", mean.distance_to_goal);
    assert!(mean.spl > 0.95, "SPL {}", mean.spl);

    // Stopping at the start: NE is the episode's geodesic distance (stairs included).
    let stay: TrajectoryFile = file
        .episodes
        .iter()
        .map(|e| {
            let t = Trajectory {
                positions: vec![e.start_position],
                stop_called: true,
            };
            (e.episode_id.to_string(), t)
        })
        .collect();
    let report = score(&stay);
    for (r, spec) in report.episodes.iter().zip(&specs) {
        let g = spec.geodesic_distance_m.unwrap();
        let ne = r.metrics.distance_to_goal;
        assert!(
            (ne - g).abs() < 0.05 * g,
            "{}: NE {ne} vs {g}",
            r.episode_id
        );
        assert_eq!(r.metrics.success, 0.0);
    }

    // Hovering on the ground floor under the goal: a few metres away in a straight line (a
    // Euclidean success), but the geodesic goes round through the stairwell.
    let mut under = TrajectoryFile::new();
    let mut expected = Vec::new();
    for spec in &specs {
        let below = truth
            .grid(Vehicle::Drone, 0)
            .navigable_point_in(&Rect::centred([spec.goal[0], spec.goal[1]], [1.0, 1.0]));
        let Some(below) = below else { continue };
        let p = [below[0], below[1], DRONE_HEIGHT_M];
        let d = truth
            .geodesic_distance(Vehicle::Drone, p, spec.goal)
            .unwrap();
        let straight = (0..3)
            .map(|i| (p[i] - spec.goal[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        expected.push((spec.episode_id.to_string(), d, straight));
        let t = Trajectory {
            positions: vec![world_to_habitat(spec.start), world_to_habitat(p)],
            stop_called: true,
        };
        under.insert(spec.episode_id.to_string(), t);
    }
    assert!(!expected.is_empty(), "no ground-floor point under a goal");
    let sub = gta_sim::episode::EpisodeFile {
        episodes: file
            .episodes
            .iter()
            .filter(|e| under.contains_key(&e.episode_id.to_string()))
            .cloned()
            .collect(),
        extra: std::collections::BTreeMap::new(),
    };
    let report = eval::evaluate(
        &sub,
        None,
        &under,
        DistanceMode::Geodesic,
        Some(Vehicle::Drone),
    )
    .unwrap();
    for (r, (id, d, straight)) in report.episodes.iter().zip(&expected) {
        assert_eq!(&r.episode_id, id);
        let ne = r.metrics.distance_to_goal;
        println!("{id}: geodesic NE {ne:.2} m, straight line {straight:.2} m");
        assert!((ne - d).abs() < 0.3, "{id}: NE {ne} vs {d}");
        assert!(
            ne > straight + 1.0,
            "{id}: NE {ne} not longer than {straight}"
        );
        assert_eq!(r.metrics.success, 0.0);
    }
}
