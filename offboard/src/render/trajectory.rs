//! The trajectory picture of an episode, for people (never shown to the model): the final
//! bird's-eye view of the robot's map with the path it travelled (yellow), its waypoints (blue),
//! where it ended (red arrow), and, from the evaluation, the reference path (green) and the goal
//! with its success radius (green ring). The frame grows to show the reference and the goal
//! even where the robot never mapped.

use super::bev::{BevConfig, BevOverlay, BevRender, Pose2, render_bev_including};
use crate::columns::ColumnGrid;
use crate::raster::text_size;

/// The reference path's colour.
pub const REFERENCE: [u8; 3] = [40, 200, 90];
/// The goal's colour.
pub const GOAL: [u8; 3] = [40, 200, 90];

/// What the picture shows besides the map.
#[derive(Debug, Clone, Copy)]
pub struct TrajectoryPicture<'a> {
    /// Where the robot ended.
    pub agent: Pose2,
    /// The path it travelled, world `(x, y)`.
    pub path: &'a [[f64; 2]],
    /// The waypoints it was sent.
    pub waypoints: &'a [[f64; 2]],
    /// The reference path, world `(x, y)` (empty: none).
    pub reference: &'a [[f64; 2]],
    /// The goal, world `(x, y)`.
    pub goal: Option<[f64; 2]>,
    /// The success radius drawn around the goal, metres (VLN-CE: 3 m).
    pub success_radius_m: f64,
}

/// Renders the picture over `columns` (the whole mirrored map).
pub fn render_trajectory(
    columns: &ColumnGrid,
    pic: &TrajectoryPicture<'_>,
    config: &BevConfig,
) -> BevRender {
    let overlay = BevOverlay {
        agent: pic.agent,
        trajectory: pic.path,
        waypoints: pic.waypoints,
    };
    let mut include: Vec<[f64; 2]> = pic.reference.to_vec();
    if let Some(g) = pic.goal {
        let r = pic.success_radius_m.max(0.0);
        include.extend([[g[0] - r, g[1] - r], [g[0] + r, g[1] + r]]);
    }
    let mut out = render_bev_including(columns, &overlay, &include, config);
    let t = out.transform;
    let img = &mut out.image;
    for pair in pic.reference.windows(2) {
        let a = t.world_to_pixel(pair[0][0], pair[0][1]);
        let b = t.world_to_pixel(pair[1][0], pair[1][1]);
        img.line(a, b, 2.0, REFERENCE);
    }
    if let Some(g) = pic.goal {
        let c = t.world_to_pixel(g[0], g[1]);
        let r_px = pic.success_radius_m / t.m_per_px();
        if r_px > 1.0 {
            const SEGMENTS: u32 = 64;
            let at = |k: u32| {
                let a = f64::from(k) * std::f64::consts::TAU / f64::from(SEGMENTS);
                [c[0] + r_px * a.cos(), c[1] + r_px * a.sin()]
            };
            for k in 0..SEGMENTS {
                img.line(at(k), at(k + 1), 1.5, GOAL);
            }
        }
        img.disc(c, 6.0, [255, 255, 255]);
        img.disc(c, 4.5, GOAL);
    }
    // The legend, bottom left inside the map area.
    let scale = config.label_scale;
    let (_, h) = text_size("A", scale);
    let x = i64::from(t.left_px) + 4;
    let mut legend = vec![("travelled", super::bev::palette::TRAJECTORY)];
    if !pic.reference.is_empty() {
        legend.push(("reference", REFERENCE));
    }
    if pic.goal.is_some() {
        legend.push(("goal", GOAL));
    }
    let rows = i64::try_from(legend.len()).unwrap_or(3);
    let mut y = i64::from(t.top_px + t.side_px) - 4 - rows * (h + 4);
    for (text, colour) in legend {
        img.label(x, y, text, scale, colour, [20, 20, 20]);
        y += h + 4;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::columns::ColumnParams;
    use crate::synth::{Room, default_params};

    #[test]
    fn the_reference_the_goal_and_its_ring_are_drawn_even_outside_the_map() {
        let map = Room::with_table().build(default_params()).unwrap();
        let columns = ColumnGrid::from_map(&map, ColumnParams::for_robot(0.0, 1.0));
        let goal = [12.0, 1.0];
        let reference = [[1.0, 1.0], [6.0, 1.0], goal];
        let pic = TrajectoryPicture {
            agent: Pose2 {
                x_m: 2.0,
                y_m: 1.0,
                yaw_rad: 0.0,
            },
            path: &[[1.0, 1.0], [2.0, 1.0]],
            waypoints: &[[2.0, 1.0]],
            reference: &reference,
            goal: Some(goal),
            success_radius_m: 3.0,
        };
        let out = render_trajectory(&columns, &pic, &BevConfig::default());
        let t = out.transform;
        let at = |x: f64, y: f64| {
            let [px, py] = t.world_to_pixel(x, y);
            out.image.get(px as i64, py as i64)
        };
        // the goal (far outside the room's map) is inside the frame, green
        assert_eq!(at(goal[0], goal[1]), Some(GOAL));
        // the reference line half way to the goal, beyond the map
        assert_eq!(at(9.0, 1.0), Some(REFERENCE));
        // the success ring 3 m north of the goal (image up), and not 1.5 m north
        let [gx, gy] = t.world_to_pixel(goal[0], goal[1]);
        let r_px = 3.0 / t.m_per_px();
        let ring = (-2..=2).any(|d| out.image.get(gx as i64, (gy - r_px) as i64 + d) == Some(GOAL));
        assert!(ring, "no ring pixel at 3 m");
        assert_ne!(at(goal[0], goal[1] + 1.5), Some(GOAL));
        // the frame holds the ring
        let [_, top] = t.world_to_pixel(goal[0], goal[1] + 3.0);
        assert!(top >= f64::from(t.top_px) - 1.0, "{top} {t:?}");
    }

    #[test]
    fn without_a_reference_it_is_the_bev_with_a_legend() {
        let map = Room::with_table().build(default_params()).unwrap();
        let columns = ColumnGrid::from_map(&map, ColumnParams::for_robot(0.0, 1.0));
        let pic = TrajectoryPicture {
            agent: Pose2 {
                x_m: 1.0,
                y_m: 1.0,
                yaw_rad: 0.0,
            },
            path: &[],
            waypoints: &[],
            reference: &[],
            goal: None,
            success_radius_m: 3.0,
        };
        let out = render_trajectory(&columns, &pic, &BevConfig::default());
        let plain = super::super::bev::render_bev(
            &columns,
            &BevOverlay {
                agent: pic.agent,
                trajectory: &[],
                waypoints: &[],
            },
            &BevConfig::default(),
        );
        assert_eq!(out.transform, plain.transform);
        // the same map pixels; the legend is the difference
        let (w, h) = (out.image.width(), out.image.height());
        let differ = (0..h)
            .flat_map(|y| (0..w).map(move |x| (x, y)))
            .filter(|&(x, y)| {
                out.image.get(i64::from(x), i64::from(y))
                    != plain.image.get(i64::from(x), i64::from(y))
            })
            .count();
        assert!(
            differ > 0 && differ < (w * h / 20) as usize,
            "{differ} of {}",
            w * h
        );
    }
}
