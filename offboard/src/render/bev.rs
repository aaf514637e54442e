//! The top-down orthographic bird's-eye view (paper Sec. IV-B, Fig. 2).
//!
//! Each pixel shows the column of the map under it ([`ColumnGrid`]): floor in its voxel colour,
//! lightened; obstacles in their colour, darkened, tinted and brighter the higher they are, with
//! a dark outline where they meet the floor; unknown space as a dark hatch; observed free space
//! with no floor under it as a flat blue. The map area is square (so `u` and `v` have the same
//! metric scale) and framed by a margin that carries the labelled ticks of the normalised
//! `[0, 1000]²` grid. On top: the planned trajectory (yellow), past waypoints (blue dots) and the
//! agent (red arrow along its heading).
//!
//! Image axes: `u` grows to the right with world `x`, `v` grows downward with world `−y`
//! (north up, for a world whose `y` points left of `x`).

use crate::columns::{Column, ColumnClass, ColumnGrid};
use crate::raster::{Image, text_size};

/// Maps between world `(x, y)`, BEV pixels and the normalised grid `(u, v) ∈ [0, 1000]²`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BevTransform {
    /// World x of the map area's left edge (`u = 0`), metres.
    pub x_min_m: f64,
    /// World y of the map area's top edge (`v = 0`), metres.
    pub y_max_m: f64,
    /// Side of the (square) map area, metres.
    pub side_m: f64,
    /// Side of the map area, pixels.
    pub side_px: u32,
    /// Pixel column of the map area's left edge.
    pub left_px: u32,
    /// Pixel row of the map area's top edge.
    pub top_px: u32,
}

/// Largest normalised coordinate.
pub const GRID_MAX: f64 = 1000.0;

impl BevTransform {
    /// Normalised `(u, v)` of world `(x, y)` (may lie outside `[0, 1000]`).
    pub fn world_to_uv(&self, x: f64, y: f64) -> [f64; 2] {
        [
            (x - self.x_min_m) / self.side_m * GRID_MAX,
            (self.y_max_m - y) / self.side_m * GRID_MAX,
        ]
    }

    /// World `(x, y)` of normalised `(u, v)`.
    pub fn uv_to_world(&self, u: f64, v: f64) -> [f64; 2] {
        [
            self.x_min_m + u / GRID_MAX * self.side_m,
            self.y_max_m - v / GRID_MAX * self.side_m,
        ]
    }

    /// Continuous pixel position (pixel `i` covers `[i, i + 1)`) of normalised `(u, v)`.
    pub fn uv_to_pixel(&self, u: f64, v: f64) -> [f64; 2] {
        let s = f64::from(self.side_px) / GRID_MAX;
        [
            f64::from(self.left_px) + u * s,
            f64::from(self.top_px) + v * s,
        ]
    }

    /// Normalised `(u, v)` of a continuous pixel position.
    pub fn pixel_to_uv(&self, px: f64, py: f64) -> [f64; 2] {
        let s = GRID_MAX / f64::from(self.side_px);
        [
            (px - f64::from(self.left_px)) * s,
            (py - f64::from(self.top_px)) * s,
        ]
    }

    /// Continuous pixel position of world `(x, y)`.
    pub fn world_to_pixel(&self, x: f64, y: f64) -> [f64; 2] {
        let [u, v] = self.world_to_uv(x, y);
        self.uv_to_pixel(u, v)
    }

    /// World `(x, y)` of a continuous pixel position.
    pub fn pixel_to_world(&self, px: f64, py: f64) -> [f64; 2] {
        let [u, v] = self.pixel_to_uv(px, py);
        self.uv_to_world(u, v)
    }

    /// Metres per pixel.
    pub fn m_per_px(&self) -> f64 {
        self.side_m / f64::from(self.side_px)
    }
}

/// How the BEV is drawn.
#[derive(Debug, Clone, PartialEq)]
pub struct BevConfig {
    /// Pixels per metre of the map area (lowered when the area would exceed `max_side_px`).
    pub px_per_m: f64,
    /// Largest side of the map area, pixels.
    pub max_side_px: u32,
    /// Smallest side of the map area, pixels (small areas are drawn larger).
    pub min_side_px: u32,
    /// Margin around the explored area (and the agent), metres.
    pub margin_m: f64,
    /// Scale of the tick label font (each font pixel is `scale × scale`).
    pub label_scale: i64,
}

impl Default for BevConfig {
    fn default() -> Self {
        Self {
            px_per_m: 40.0,
            max_side_px: 768,
            min_side_px: 384,
            margin_m: 0.5,
            label_scale: 2,
        }
    }
}

/// A planar pose: position and heading (radians about world z from world x).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose2 {
    /// World x, metres.
    pub x_m: f64,
    /// World y, metres.
    pub y_m: f64,
    /// Heading, radians.
    pub yaw_rad: f64,
}

/// What the BEV shows besides the map.
#[derive(Debug, Clone, Copy)]
pub struct BevOverlay<'a> {
    /// The agent.
    pub agent: Pose2,
    /// Planned trajectory, world `(x, y)`, drawn as a yellow polyline.
    pub trajectory: &'a [[f64; 2]],
    /// Past waypoints, world `(x, y)`, drawn as blue dots.
    pub waypoints: &'a [[f64; 2]],
}

/// A rendered BEV and the transform that decodes it.
#[derive(Debug, Clone)]
pub struct BevRender {
    /// The image.
    pub image: Image,
    /// Its geometry.
    pub transform: BevTransform,
}

/// Colours of the BEV.
pub mod palette {
    /// Never observed.
    pub const UNKNOWN: [u8; 3] = [30, 30, 38];
    /// The hatch lines over unknown space.
    pub const UNKNOWN_HATCH: [u8; 3] = [52, 52, 62];
    /// Observed free space with no floor under it.
    pub const VOID: [u8; 3] = [70, 110, 160];
    /// Tint mixed into obstacles.
    pub const OBSTACLE_TINT: [u8; 3] = [150, 40, 40];
    /// Outline of obstacles next to floor.
    pub const OUTLINE: [u8; 3] = [15, 15, 15];
    /// The frame with the tick labels.
    pub const FRAME: [u8; 3] = [250, 250, 250];
    /// Tick labels.
    pub const LABEL: [u8; 3] = [0, 0, 0];
    /// Grid lines.
    pub const GRID: [u8; 3] = [255, 255, 255];
    /// Planned trajectory.
    pub const TRAJECTORY: [u8; 3] = [255, 215, 0];
    /// Past waypoints.
    pub const WAYPOINT: [u8; 3] = [30, 90, 255];
    /// The agent.
    pub const AGENT: [u8; 3] = [230, 25, 25];
}

fn mix(a: [u8; 3], b: [u8; 3], t: f64) -> [u8; 3] {
    [0, 1, 2].map(|k| (f64::from(a[k]) * (1.0 - t) + f64::from(b[k]) * t).round() as u8)
}

fn scale(a: [u8; 3], f: f64) -> [u8; 3] {
    a.map(|c| (f64::from(c) * f).round().clamp(0.0, 255.0) as u8)
}

/// Renders the BEV of `columns` around the explored area and the agent.
pub fn render_bev(columns: &ColumnGrid, overlay: &BevOverlay<'_>, config: &BevConfig) -> BevRender {
    render_bev_including(columns, overlay, &[], config)
}

/// [`render_bev`] with the frame grown to show the world points `include` as well (the
/// trajectory picture's reference path and goal, which the map may not reach).
pub fn render_bev_including(
    columns: &ColumnGrid,
    overlay: &BevOverlay<'_>,
    include: &[[f64; 2]],
    config: &BevConfig,
) -> BevRender {
    let transform = layout(columns, overlay, include, config);
    let (lw, lh) = text_size("1000", config.label_scale);
    let width = transform.left_px + transform.side_px + (lw / 2 + 6) as u32;
    let height = transform.top_px + transform.side_px + (lh / 2 + 6) as u32;
    let mut image = Image::new(width, height, palette::FRAME);

    // The map area, one column lookup per pixel.
    let side = transform.side_px as usize;
    let mut classes = vec![ColumnClass::Unknown; side * side];
    let p = &columns.params;
    let span = (p.cut_z_m - p.floor_z_m).max(1e-3);
    // x depends on the pixel column only and y on the row only: look the grid indices up once.
    let index = |w: f64, origin: i32, n: usize| -> Option<usize> {
        let i = (w / columns.cell_m).floor() - f64::from(origin);
        (i >= 0.0 && i < n as f64).then_some(i as usize)
    };
    let cols_i: Vec<Option<usize>> = (0..side)
        .map(|px| {
            let [x, _] = transform.pixel_to_world(
                f64::from(transform.left_px) + px as f64 + 0.5,
                f64::from(transform.top_px),
            );
            index(x, columns.ix0, columns.nx)
        })
        .collect();
    let rows_j: Vec<Option<usize>> = (0..side)
        .map(|py| {
            let [_, y] = transform.pixel_to_world(
                f64::from(transform.left_px),
                f64::from(transform.top_px) + py as f64 + 0.5,
            );
            index(y, columns.iy0, columns.ny)
        })
        .collect();
    let unknown = Column {
        class: ColumnClass::Unknown,
        height_m: f32::NAN,
        color: [0; 3],
    };
    for py in 0..side {
        for px in 0..side {
            let col = match (cols_i[px], rows_j[py]) {
                (Some(i), Some(j)) => columns.cell(i, j).copied().unwrap_or(unknown),
                _ => unknown,
            };
            classes[py * side + px] = col.class;
            let h = f64::from(col.height_m) - p.floor_z_m;
            let color = match col.class {
                ColumnClass::Unknown => {
                    if (px + py) % 8 == 0 {
                        palette::UNKNOWN_HATCH
                    } else {
                        palette::UNKNOWN
                    }
                }
                ColumnClass::Void => palette::VOID,
                ColumnClass::Floor => mix(col.color, [240, 240, 235], 0.35),
                ColumnClass::Below => scale(mix(col.color, [240, 240, 235], 0.2), 0.55),
                ColumnClass::Obstacle => {
                    let lift = if h.is_finite() {
                        (h / span).clamp(0.0, 1.0)
                    } else {
                        1.0
                    };
                    scale(
                        mix(col.color, palette::OBSTACLE_TINT, 0.35),
                        0.5 + 0.4 * lift,
                    )
                }
            };
            image.put(
                i64::from(transform.left_px) + px as i64,
                i64::from(transform.top_px) + py as i64,
                color,
            );
        }
    }
    // Outline obstacles where they meet floor.
    for py in 0..side {
        for px in 0..side {
            if classes[py * side + px] != ColumnClass::Obstacle {
                continue;
            }
            let next_to_floor = [(1i64, 0i64), (-1, 0), (0, 1), (0, -1)]
                .iter()
                .any(|(dx, dy)| {
                    let (qx, qy) = (px as i64 + dx, py as i64 + dy);
                    qx >= 0
                        && qy >= 0
                        && (qx as usize) < side
                        && (qy as usize) < side
                        && classes[qy as usize * side + qx as usize] == ColumnClass::Floor
                });
            if next_to_floor {
                image.put(
                    i64::from(transform.left_px) + px as i64,
                    i64::from(transform.top_px) + py as i64,
                    palette::OUTLINE,
                );
            }
        }
    }

    draw_grid(&mut image, &transform, config.label_scale);
    draw_overlay(&mut image, &transform, overlay);
    // The view's name in the empty corner of the frame, as the ego views carry theirs.
    image.text(2, 2, "BEV", config.label_scale, palette::AGENT);
    BevRender { image, transform }
}

/// The square map area: the known columns and the agent, plus the margin.
fn layout(
    columns: &ColumnGrid,
    overlay: &BevOverlay<'_>,
    include: &[[f64; 2]],
    config: &BevConfig,
) -> BevTransform {
    let a = overlay.agent;
    let mut b = columns
        .known_bounds()
        .unwrap_or([a.x_m, a.y_m, a.x_m, a.y_m]);
    for p in std::iter::once([a.x_m, a.y_m]).chain(include.iter().copied()) {
        if p[0].is_finite() && p[1].is_finite() {
            b = [
                b[0].min(p[0]),
                b[1].min(p[1]),
                b[2].max(p[0]),
                b[3].max(p[1]),
            ];
        }
    }
    let side_m = ((b[2] - b[0]).max(b[3] - b[1]) + 2.0 * config.margin_m).max(1.0);
    let cx = f64::midpoint(b[0], b[2]);
    let cy = f64::midpoint(b[1], b[3]);
    let side_px = (side_m * config.px_per_m)
        .round()
        .clamp(f64::from(config.min_side_px), f64::from(config.max_side_px))
        as u32;
    let (lw, lh) = text_size("1000", config.label_scale);
    BevTransform {
        x_min_m: cx - side_m / 2.0,
        y_max_m: cy + side_m / 2.0,
        side_m,
        side_px,
        left_px: (lw + 8) as u32,
        top_px: (lh + 8) as u32,
    }
}

fn draw_grid(image: &mut Image, t: &BevTransform, scale: i64) {
    let (lw, lh) = text_size("1000", scale);
    // Label every 100 if the labels fit between the lines, else every 200.
    let every = if f64::from(t.side_px) / 10.0 >= (lw + 4) as f64 {
        1
    } else {
        2
    };
    let left = i64::from(t.left_px);
    let top = i64::from(t.top_px);
    let side = i64::from(t.side_px);
    for k in 0..=10 {
        let g = f64::from(k) * 100.0;
        let alpha = if k % 5 == 0 { 150 } else { 90 };
        let [px, _] = t.uv_to_pixel(g, 0.0);
        let [_, py] = t.uv_to_pixel(0.0, g);
        let x = (px.floor() as i64).min(left + side - 1);
        let y = (py.floor() as i64).min(top + side - 1);
        for i in 0..side {
            image.blend(x, top + i, palette::GRID, alpha);
            image.blend(left + i, y, palette::GRID, alpha);
        }
        // Tick marks into the frame.
        image.fill_rect(x, top - 4, x + 1, top, palette::LABEL, 255);
        image.fill_rect(left - 4, y, left, y + 1, palette::LABEL, 255);
        if k % every == 0 {
            let text = format!("{}", k * 100);
            let (w, h) = text_size(&text, scale);
            let tx = (x - w / 2).clamp(0, i64::from(image.width()) - w);
            image.text(tx, top - 6 - h, &text, scale, palette::LABEL);
            let ty = (y - h / 2).clamp(0, i64::from(image.height()) - h);
            image.text(left - 6 - w, ty, &text, scale, palette::LABEL);
        }
    }
    let _ = lh;
}

fn draw_overlay(image: &mut Image, t: &BevTransform, overlay: &BevOverlay<'_>) {
    let px_per_m = 1.0 / t.m_per_px();
    for pair in overlay.trajectory.windows(2) {
        let a = t.world_to_pixel(pair[0][0], pair[0][1]);
        let b = t.world_to_pixel(pair[1][0], pair[1][1]);
        image.line(a, b, 3.0, palette::TRAJECTORY);
    }
    for w in overlay.waypoints {
        let c = t.world_to_pixel(w[0], w[1]);
        image.disc(c, 5.0, [255, 255, 255]);
        image.disc(c, 3.5, palette::WAYPOINT);
    }
    let a = overlay.agent;
    let c = t.world_to_pixel(a.x_m, a.y_m);
    // Length 0.5 m, at least 16 px; image y points down, world y up.
    let len = (0.5 * px_per_m).max(16.0);
    let (s, co) = a.yaw_rad.sin_cos();
    let dir = [co, -s];
    let normal = [-dir[1], dir[0]];
    let tip = [c[0] + dir[0] * len * 0.6, c[1] + dir[1] * len * 0.6];
    let back = [c[0] - dir[0] * len * 0.4, c[1] - dir[1] * len * 0.4];
    let half = len * 0.35;
    let l = [back[0] + normal[0] * half, back[1] + normal[1] * half];
    let r = [back[0] - normal[0] * half, back[1] - normal[1] * half];
    let grow = |p: [f64; 2], k: f64| [c[0] + (p[0] - c[0]) * k, c[1] + (p[1] - c[1]) * k];
    image.triangle(
        [grow(tip, 1.25), grow(l, 1.25), grow(r, 1.25)],
        [255, 255, 255],
    );
    image.triangle([tip, l, r], palette::AGENT);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::columns::ColumnParams;
    use crate::synth::{Room, default_params};

    pub(crate) fn room_bev() -> BevRender {
        let map = Room::with_table().build(default_params()).unwrap();
        let columns = ColumnGrid::from_map(&map, ColumnParams::for_robot(0.0, 1.0));
        let overlay = BevOverlay {
            agent: Pose2 {
                x_m: 1.0,
                y_m: 1.0,
                yaw_rad: 0.5,
            },
            trajectory: &[[1.0, 1.0], [2.0, 1.2], [2.8, 3.0]],
            waypoints: &[[0.5, 0.5], [1.0, 1.0]],
        };
        render_bev(&columns, &overlay, &BevConfig::default())
    }

    #[test]
    fn transform_round_trips() {
        let t = room_bev().transform;
        for (x, y) in [(0.0, 0.0), (1.3, -2.0), (5.9, 3.9)] {
            let [u, v] = t.world_to_uv(x, y);
            let [bx, by] = t.uv_to_world(u, v);
            assert!((bx - x).abs() < 1e-9 && (by - y).abs() < 1e-9);
            let [px, py] = t.world_to_pixel(x, y);
            let [bx, by] = t.pixel_to_world(px, py);
            assert!((bx - x).abs() < 1e-9 && (by - y).abs() < 1e-9);
        }
        // The room (with its walls) lies inside the grid; +y is up in the image.
        let [u0, v0] = t.world_to_uv(-0.15, -0.15);
        let [u1, v1] = t.world_to_uv(6.15, 4.15);
        assert!(u0 > 0.0 && u1 < 1000.0 && v1 > 0.0 && v0 < 1000.0);
        assert!(v1 < v0);
    }

    #[test]
    fn classes_are_visually_distinct_and_overlays_are_where_they_belong() {
        let bev = room_bev();
        let (img, t) = (&bev.image, &bev.transform);
        let at = |x: f64, y: f64| {
            let [px, py] = t.world_to_pixel(x, y);
            img.get(px as i64, py as i64).unwrap()
        };
        let floor = at(1.5, 3.0);
        let table = at(4.1, 1.9);
        let unknown = at(5.7, 3.4);
        let outside = at(-0.4, 0.5);
        let dist = |a: [u8; 3], b: [u8; 3]| -> i32 {
            (0..3)
                .map(|k| (i32::from(a[k]) - i32::from(b[k])).abs())
                .sum()
        };
        assert!(dist(floor, table) > 60, "{floor:?} {table:?}");
        assert!(dist(floor, unknown) > 200, "{floor:?} {unknown:?}");
        assert!(dist(table, unknown) > 60, "{table:?} {unknown:?}");
        assert!(dist(outside, unknown) < 60, "{outside:?}");
        // Agent red at its position, a waypoint blue, the trajectory yellow mid-segment.
        assert_eq!(at(1.0, 1.0), palette::AGENT);
        assert_eq!(at(0.5, 0.5), palette::WAYPOINT);
        assert_eq!(at(2.4, 2.1), palette::TRAJECTORY);
        // The arrow points along the heading: red ahead, not behind.
        let (s, c) = 0.5f64.sin_cos();
        assert_eq!(at(1.0 + 0.2 * c, 1.0 + 0.2 * s), palette::AGENT);
        assert_ne!(at(1.0 - 0.3 * c, 1.0 - 0.3 * s), palette::AGENT);
    }

    #[test]
    fn tick_labels_are_drawn_in_the_frame() {
        let bev = room_bev();
        let (img, t) = (&bev.image, &bev.transform);
        // Some dark label pixels above the map area near u = 500, and left of it near v = 500.
        let [px, py] = t.uv_to_pixel(500.0, 500.0);
        let top_dark = (0..i64::from(t.top_px))
            .flat_map(|y| (px as i64 - 12..px as i64 + 12).map(move |x| (x, y)))
            .filter(|&(x, y)| img.get(x, y) == Some(palette::LABEL))
            .count();
        let left_dark = (0..i64::from(t.left_px) - 4)
            .flat_map(|x| (py as i64 - 5..py as i64 + 5).map(move |y| (x, y)))
            .filter(|&(x, y)| img.get(x, y) == Some(palette::LABEL))
            .count();
        assert!(top_dark > 20 && left_dark > 20, "{top_dark} {left_dark}");
        // The view name in the corner.
        let red = (0..i64::from(t.left_px))
            .flat_map(|x| (0..i64::from(t.top_px)).map(move |y| (x, y)))
            .filter(|&(x, y)| img.get(x, y) == Some(palette::AGENT))
            .count();
        assert!(red > 30, "{red}");
    }

    #[test]
    fn an_empty_map_renders_unknown_around_the_agent() {
        let map = gta_proto::map::VoxelMap::new(default_params());
        let columns = ColumnGrid::from_map(&map, ColumnParams::for_robot(0.0, 1.0));
        let overlay = BevOverlay {
            agent: Pose2 {
                x_m: 10.0,
                y_m: -3.0,
                yaw_rad: 2.0,
            },
            trajectory: &[],
            waypoints: &[],
        };
        let bev = render_bev(&columns, &overlay, &BevConfig::default());
        let [u, v] = bev.transform.world_to_uv(10.0, -3.0);
        assert!((u - 500.0).abs() < 1e-9 && (v - 500.0).abs() < 1e-9);
        let [px, py] = bev.transform.world_to_pixel(10.27, -2.73);
        let c = bev.image.get(px as i64, py as i64).unwrap();
        assert!(
            c == palette::UNKNOWN || c == palette::UNKNOWN_HATCH,
            "{c:?}"
        );
    }

    #[test]
    fn render_is_deterministic() {
        let a = room_bev().image.to_png().unwrap();
        let b = room_bev().image.to_png().unwrap();
        assert_eq!(a, b);
    }
}
