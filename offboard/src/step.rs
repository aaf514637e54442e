//! One reasoning step's interface in one place: from the mirrored world (map, keyframes, pose,
//! graph, alerts) to the images and prompt the model gets, and back from its move to a
//! validated waypoint. Everything here is a composition of [`crate::render`],
//! [`crate::views`], [`crate::nav`], [`crate::prompt`] and [`crate::decode`]; the server calls
//! this, the bench times it.

use gta_proto::map::VoxelMap;
use gta_proto::map::traverse::{FlightBand, FloorBand};
use gta_proto::wire;
use nalgebra::{Point3, Vector3};

use crate::answer::{ChecklistItem, Move};
use crate::columns::{ColumnGrid, ColumnParams};
use crate::decode::{DecodeConfig, DecodeError, DecodeInputs, EgoCamera, Waypoint, decode_move};
use crate::nav::{FloorCache, NavConfig, NavGrid, reach_for_moves};
use crate::prompt::{self, Alerts, HistoryEntry, ImageList, StepInputs, TopoState};
use crate::raster::{self, Image};
use crate::render::{BevConfig, BevOverlay, BevRender, Pose2, render_bev};
use crate::views::{self, EgoImageError, EgoSelection, KeyframeInfo, select_ego_views};

/// Settings of the interface.
#[derive(Debug, Clone, PartialEq)]
pub struct StepConfig {
    /// `"ground robot"` or `"drone"` (said in the prompt).
    pub robot_kind: String,
    /// The BEV.
    pub bev: BevConfig,
    /// The robot's shape for the traversability grid.
    pub nav: NavConfig,
    /// Decoding limits.
    pub decode: DecodeConfig,
    /// View selection radius `δ_s`, metres.
    pub delta_s_m: f64,
    /// Loop threshold `τ_loop`.
    pub tau_loop: u32,
    /// History window `w`.
    pub history_window: usize,
}

impl StepConfig {
    /// A ground robot with the defaults of DESIGN §5.
    pub fn ground() -> Self {
        Self {
            robot_kind: "ground robot".to_owned(),
            bev: BevConfig::default(),
            nav: NavConfig::default(),
            decode: DecodeConfig::ground(),
            delta_s_m: views::DEFAULT_DELTA_S_M,
            tau_loop: prompt::DEFAULT_TAU_LOOP,
            history_window: prompt::DEFAULT_HISTORY_WINDOW,
        }
    }
}

/// A keyframe as the mirror holds it.
#[derive(Debug, Clone, Copy)]
pub struct StoredKeyframe<'a> {
    /// Its pose and intrinsics.
    pub info: &'a KeyframeInfo,
    /// Its colour image, JPEG.
    pub jpeg: &'a [u8],
}

/// What the mirror knows at the start of a step.
#[derive(Debug, Clone, Copy)]
pub struct World<'a> {
    /// The mirrored map.
    pub map: &'a VoxelMap,
    /// The keyframes.
    pub keyframes: &'a [StoredKeyframe<'a>],
    /// Robot position, metres.
    pub position: Point3<f64>,
    /// Robot heading, radians about world z from world x.
    pub yaw_rad: f64,
    /// World z of the floor the robot stands on, metres.
    pub floor_z_m: f64,
    /// Height change since the start of the episode, metres.
    pub height_change_m: f64,
    /// The planned trajectory (world x, y).
    pub trajectory: &'a [[f64; 2]],
    /// Past waypoints (world x, y).
    pub waypoints: &'a [[f64; 2]],
    /// The topological graph, if the robot sent one.
    pub graph: Option<&'a wire::TopoGraph>,
    /// The robot's recent alerts.
    pub alerts: &'a [wire::Alert],
}

/// Why a step could not be prepared.
#[derive(Debug, thiserror::Error)]
pub enum StepError {
    /// No views could be selected.
    #[error("selecting ego views: {0}")]
    Views(#[from] views::Error),
    /// A selected keyframe's image is unusable.
    #[error("ego view {view_id} (keyframe {keyframe_id}): {source}")]
    EgoImage {
        /// The view.
        view_id: u8,
        /// Its keyframe.
        keyframe_id: u64,
        /// What went wrong.
        #[source]
        source: EgoImageError,
    },
    /// PNG encoding failed.
    #[error("encoding an image: {0}")]
    Png(#[from] raster::Error),
}

/// Everything the model is shown in a step, and what decoding its answer needs.
///
/// The prompt numbers the images in this order, so attach them so: `bev_png` (image 1), then
/// `ego_pngs` in order (images 2..); imagined views of a counterfactual turn follow, numbered
/// as given to [`prompt::rollouts_prompt`].
#[derive(Debug)]
pub struct PreparedStep {
    /// The BEV and its transform.
    pub bev: BevRender,
    /// The BEV as PNG.
    pub bev_png: Vec<u8>,
    /// The selected views; `None` when there is no keyframe yet (the step then shows the BEV
    /// only, and the robot should be asked to scan).
    pub selection: Option<EgoSelection>,
    /// The ego images (grid and view id drawn on), in view order.
    pub ego_images: Vec<Image>,
    /// The ego images as PNG, in view order.
    pub ego_pngs: Vec<Vec<u8>>,
    /// The cameras of the ego views, for decoding.
    pub ego_cameras: Vec<EgoCamera>,
    /// The traversability grid of this step.
    pub grid: NavGrid,
    /// `State(G_topo)`.
    pub topo: TopoState,
    /// The alerts.
    pub alerts: Alerts,
    /// What the images are, for the prompt.
    pub images: ImageList,
}

/// The traversability grid of a step over the map's `columns`: the robot's own rule for a
/// drone (its flight band) or a ground robot (its floor band, classified as far as the step's
/// moves can reach).
pub fn step_grid(
    columns: ColumnGrid,
    world: &World<'_>,
    config: &StepConfig,
    floor: &mut FloorCache,
) -> NavGrid {
    if let Some(h) = config.decode.flight_height_m {
        // A drone: the robot's own flight-band rule, with its clearance.
        NavGrid::from_flight(
            columns,
            world.map,
            FlightBand {
                flight_height_m: h,
                clearance_m: config.nav.robot_radius_m,
            },
            config.nav.body_radius_m,
            [world.position.x, world.position.y],
        )
    } else {
        // A ground robot: the robot's own floor rule, its z the floor it stands on (as its
        // validation takes it), its body height, step and clearance; classified as far as this
        // step's moves can reach.
        let reach_m = reach_for_moves(
            config.decode.d_max_m,
            config.decode.snap_radius_m,
            config.nav.robot_radius_m,
            columns.cell_m,
        );
        let band = FloorBand {
            floor_z_m: world.position.z,
            max_step_m: config.nav.step_m,
            body_height_m: config.nav.robot_height_m,
        };
        let position = [world.position.x, world.position.y];
        let states = floor.classify(&columns, world.map, band, position, reach_m);
        NavGrid::from_floor_states(
            columns,
            world.map,
            band,
            states,
            config.nav.robot_radius_m,
            config.nav.body_radius_m,
            config.nav.occupied_radius_m,
            position,
        )
    }
}

/// The ego views of a step: the keyframes chosen, each decoded with its grid drawn, as PNG, and
/// its camera for decoding.
struct EgoViews {
    selection: Option<EgoSelection>,
    images: Vec<Image>,
    pngs: Vec<Vec<u8>>,
    cameras: Vec<EgoCamera>,
}

fn ego_views(world: &World<'_>, config: &StepConfig) -> Result<EgoViews, StepError> {
    let infos: Vec<KeyframeInfo> = world.keyframes.iter().map(|k| k.info.clone()).collect();
    let selection = match select_ego_views(
        &infos,
        Vector3::new(world.position.x, world.position.y, world.position.z),
        world.yaw_rad,
        config.delta_s_m,
    ) {
        Ok(s) => Some(s),
        Err(views::Error::NoKeyframes) => None,
        Err(e) => return Err(e.into()),
    };
    let mut images = Vec::with_capacity(4);
    let mut pngs = Vec::with_capacity(4);
    let mut cameras = Vec::with_capacity(4);
    for v in selection.iter().flat_map(|s| s.views.iter()) {
        let k = &world.keyframes[v.index];
        let image = views::ego_image(k.jpeg, &k.info.camera, v.view_id).map_err(|source| {
            StepError::EgoImage {
                view_id: v.view_id,
                keyframe_id: v.keyframe_id,
                source,
            }
        })?;
        pngs.push(image.to_png()?);
        images.push(image);
        cameras.push(EgoCamera {
            view_id: v.view_id,
            keyframe_id: v.keyframe_id,
            world_from_camera: k.info.world_from_camera,
            camera: k.info.camera,
        });
    }
    Ok(EgoViews {
        selection,
        images,
        pngs,
        cameras,
    })
}

/// Renders the images and derives the state of a step.
pub fn prepare(world: &World<'_>, config: &StepConfig) -> Result<PreparedStep, StepError> {
    prepare_cached(world, config, &mut StepCache::default())
}

/// What [`prepare_cached`] keeps between the steps of an episode: the map's columns and a
/// ground robot's floor classes.
#[derive(Debug, Clone, Default)]
pub struct StepCache {
    columns: Option<ColumnGrid>,
    floor: FloorCache,
}

/// [`prepare`], keeping the map's columns and floor classes in `cache` between steps: only
/// what changed since the last step is scanned again ([`ColumnGrid::refresh`],
/// [`FloorCache::classify`]).
pub fn prepare_cached(
    world: &World<'_>,
    config: &StepConfig,
    cache: &mut StepCache,
) -> Result<PreparedStep, StepError> {
    let params = ColumnParams {
        step_m: config.nav.step_m,
        ..ColumnParams::for_robot(world.floor_z_m, config.nav.robot_height_m)
    };
    let columns = if let Some(grid) = &mut cache.columns {
        grid.refresh(world.map, params);
        grid.clone()
    } else {
        let grid = ColumnGrid::from_map(world.map, params);
        cache.columns = Some(grid.clone());
        grid
    };
    let overlay = BevOverlay {
        agent: Pose2 {
            x_m: world.position.x,
            y_m: world.position.y,
            yaw_rad: world.yaw_rad,
        },
        trajectory: world.trajectory,
        waypoints: world.waypoints,
    };
    // The BEV, the ego views and the grid are independent: made side by side (the PNG and
    // JPEG coders run on one core each, the grid's classification on what is left).
    let grid_columns = columns.clone();
    let (bev, (ego, grid)) = rayon::join(
        || -> Result<_, StepError> {
            let bev = render_bev(&columns, &overlay, &config.bev);
            let png = bev.image.to_png()?;
            Ok((bev, png))
        },
        || {
            rayon::join(
                || ego_views(world, config),
                || step_grid(grid_columns, world, config, &mut cache.floor),
            )
        },
    );
    let (bev, bev_png) = bev?;
    let EgoViews {
        selection,
        images: ego_images,
        pngs: ego_pngs,
        cameras: ego_cameras,
    } = ego?;
    let empty = wire::TopoGraph::default();
    let topo = TopoState::from_graph(world.graph.unwrap_or(&empty), world.height_change_m);
    let alerts = Alerts::collect(&topo, config.tau_loop, world.alerts);
    let images = ImageList {
        bev_side_m: bev.transform.side_m,
        ego_view_ids: ego_cameras.iter().map(|c| c.view_id).collect(),
        ego_fallback_m: selection.as_ref().and_then(|s| s.fallback_distance_m),
    };
    Ok(PreparedStep {
        bev,
        bev_png,
        selection,
        ego_images,
        ego_pngs,
        ego_cameras,
        grid,
        topo,
        alerts,
        images,
    })
}

impl PreparedStep {
    /// The inputs of this step's prompts.
    pub fn inputs<'a>(
        &'a self,
        config: &'a StepConfig,
        instruction: &'a str,
        checklist: &'a [ChecklistItem],
        history: &'a [HistoryEntry],
    ) -> StepInputs<'a> {
        StepInputs {
            robot_kind: &config.robot_kind,
            instruction,
            checklist,
            topo: &self.topo,
            alerts: &self.alerts,
            history,
            history_window: config.history_window,
            images: &self.images,
            d_max_m: config.decode.d_max_m,
        }
    }

    /// What decoding a move of this step looks at.
    pub fn decode_inputs<'a>(&'a self, map: &'a VoxelMap, robot: Point3<f64>) -> DecodeInputs<'a> {
        DecodeInputs {
            map,
            grid: &self.grid,
            bev: &self.bev.transform,
            ego: &self.ego_cameras,
            robot,
        }
    }

    /// Decodes and validates a move against this step's images.
    pub fn decode(
        &self,
        map: &VoxelMap,
        robot: Point3<f64>,
        mv: &Move,
        config: &StepConfig,
    ) -> Result<Waypoint, DecodeError> {
        decode_move(&self.decode_inputs(map, robot), mv, &config.decode)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::answer::{Action, ViewRef, parse_step_answer};
    use crate::render::{PinholeCamera, camera_looking_along};
    use crate::synth::{Room, default_params};

    #[test]
    fn a_step_from_world_to_waypoint() {
        let map = Room::with_table().build(default_params()).unwrap();
        let jpeg = include_bytes!("../tests/fixtures/split_32x16.jpg");
        let infos: Vec<KeyframeInfo> = (0..4u32)
            .map(|k| KeyframeInfo {
                keyframe_id: u64::from(k) + 10,
                world_from_camera: camera_looking_along(
                    Point3::new(2.0, 1.0, 1.0),
                    f64::from(k) * std::f64::consts::FRAC_PI_2,
                    0.5,
                ),
                camera: PinholeCamera::d435_scaled(32, 16),
            })
            .collect();
        let stored: Vec<StoredKeyframe<'_>> = infos
            .iter()
            .map(|info| StoredKeyframe { info, jpeg })
            .collect();
        let world = World {
            map: &map,
            keyframes: &stored,
            // a ground robot's z is the floor it stands on (its validation takes it so)
            position: Point3::new(2.0, 1.0, 0.0),
            yaw_rad: std::f64::consts::FRAC_PI_2,
            floor_z_m: 0.0,
            height_change_m: 0.0,
            trajectory: &[],
            waypoints: &[],
            graph: None,
            alerts: &[],
        };
        let config = StepConfig::ground();
        let step = prepare(&world, &config).unwrap();
        // With the columns and floor classes kept the same step comes out.
        let mut cache = StepCache::default();
        let first = prepare_cached(&world, &config, &mut cache).unwrap();
        let again = prepare_cached(&world, &config, &mut cache).unwrap();
        assert_eq!(first.bev_png, step.bev_png);
        assert_eq!(again.bev_png, step.bev_png);
        // Facing +y: view 0 is the keyframe facing 90°, view 1 the one facing 180°.
        let selection = step.selection.as_ref().unwrap();
        let ids: Vec<u64> = selection.views.iter().map(|v| v.keyframe_id).collect();
        assert_eq!(ids, [11, 12, 13, 10]);
        assert_eq!(step.ego_pngs.len(), 4);
        assert!(step.bev_png.starts_with(b"\x89PNG"));
        let text =
            prompt::step_prompt(&step.inputs(&config, "Go to the table.", &[], &[])).unwrap();
        assert!(text.contains("Image 5: ego view 3"));
        // The model answers a point on the floor 1.5 m ahead of the robot in the BEV.
        let [u, v] = step.bev.transform.world_to_uv(2.0, 2.5);
        let reply = format!(
            r#"{{"reasoning": "ahead", "checklist": [], "action": {{"kind": "move", "view": "bev", "u": {u}, "v": {v}}}}}"#
        );
        let Action::Move(mv) = parse_step_answer(&reply).unwrap().action else {
            panic!("a move");
        };
        assert_eq!(mv.view, ViewRef::Bev);
        let w = step.decode(&map, world.position, &mv, &config).unwrap();
        assert!((w.target_m[1] - 2.5).abs() < 0.05, "{w:?}");
        // A keyframe whose JPEG does not match its intrinsics is reported with its ids.
        let bad_info = KeyframeInfo {
            camera: PinholeCamera::d435_scaled(64, 48),
            ..infos[1].clone()
        };
        let mut bad = stored.clone();
        bad[1] = StoredKeyframe {
            info: &bad_info,
            jpeg,
        };
        let e = prepare(
            &World {
                keyframes: &bad,
                ..world
            },
            &config,
        )
        .unwrap_err();
        assert!(
            matches!(
                e,
                StepError::EgoImage {
                    view_id: 0,
                    keyframe_id: 11,
                    ..
                }
            ),
            "{e}"
        );
    }
}
