//! Scoring agents' trajectories against episode files (the `gta-sim metrics` command).
//!
//! Distances to the goal are geodesic on the scene's ground-truth grid (the scene must be a
//! generated house, `scene_id` `gta:seed:N` or `gta:seed:N:2f`, which is regenerated from its
//! seed) or Euclidean. Geodesic distances are measured on the floor plane of the chosen vehicle's
//! grid of the floor a point is on; in a two-storey house a point's floor is given by its height
//! ([`StoreyTruth::level_of`]), and the drone's distance across floors goes through the
//! stairwell: the geodesic to the stair on one floor, the climb ([`crate::world::storey::Stair::climb_m`]),
//! the geodesic from the stair on the other (the rover has none across floors). A `scene_id`
//! ending in `.obj` is a mesh scene ([`mesh_scene`]) loaded from that path (as R2R-CE names
//! dataset files; relative paths are relative to the working directory). Path lengths and nDTW always use the Euclidean distance between recorded positions,
//! as VLN-CE does.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use crate::episode::{Episode, EpisodeFile, GroundTruthFile, TrajectoryFile, habitat_to_world};
use crate::metrics::{self, EpisodeMetrics, Euclidean, GoalDistance, Summary};
use crate::truth::{CELL_M, DistanceField, NavGrid, Vehicle};
use crate::world::mesh_scene;
use crate::world::storey::{self, StoreyTruth};
use crate::world::{Scene, generate_house};

/// How distances to the goal are measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DistanceMode {
    /// Shortest paths on the ground-truth grid (VLN-CE's choice).
    Geodesic,
    /// Straight lines (open spaces, checking).
    Euclidean,
}

/// Why a set of trajectories cannot be scored.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Episodes without a trajectory.
    #[error("no trajectory for episode(s) {0} in the trajectories file")]
    MissingTrajectories(String),
    /// An episode has no goal.
    #[error("episode {0} has no goals")]
    NoGoal(String),
    /// The gt file lacks an episode.
    #[error("the gt file has no entry for episode {0}")]
    MissingGroundTruth(String),
    /// Geodesic distances need a generated scene.
    #[error(
        "episode {episode} has scene_id {scene_id:?}: geodesic distances need a gta scene (scene_id gta:seed:N, gta:seed:N:2f or a path to an .obj mesh scene); score it with --distance euclidean"
    )]
    NotAGtaScene {
        /// The episode.
        episode: String,
        /// Its scene id.
        scene_id: String,
    },
    /// A mesh scene (`scene_id` a path to an OBJ file) that cannot be loaded.
    #[error("episode {episode}: {source}")]
    MeshScene {
        /// The episode.
        episode: String,
        /// The cause.
        source: mesh_scene::Error,
    },
    /// A two-storey scene id whose seed gives no stair.
    #[error("episode {episode} has scene_id {scene_id:?}, but that seed gives no two-storey house")]
    NoStair {
        /// The episode.
        episode: String,
        /// Its scene id.
        scene_id: String,
    },
    /// The goal is not on the navigable floor of the scene.
    #[error(
        "episode {episode}: the goal {goal:?} is not on the {vehicle} grid of {scene_id} (inside furniture or outside the house)"
    )]
    GoalOffGrid {
        /// The episode.
        episode: String,
        /// Its scene id.
        scene_id: String,
        /// The grid's vehicle.
        vehicle: &'static str,
        /// The goal (episode coordinates).
        goal: [f64; 3],
    },
    /// The metrics of an episode are undefined.
    #[error("episode {episode}: {source}")]
    Metric {
        /// The episode.
        episode: String,
        /// The cause.
        source: metrics::Error,
    },
}

/// The metrics of one episode, with its ids.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeReport {
    /// The episode id (as in the trajectories file).
    pub episode_id: String,
    /// The scene.
    pub scene_id: String,
    /// The vehicle whose grid gave its geodesic distances.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vehicle: Option<Vehicle>,
    /// Its metrics.
    #[serde(flatten)]
    pub metrics: EpisodeMetrics,
}

/// The scores of a set of trajectories.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// How distances to the goal were measured.
    pub distance: DistanceMode,
    /// The vehicle whose grid gave every episode's geodesic distances, when one was chosen for
    /// all (else each episode's report names its own).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vehicle: Option<Vehicle>,
    /// Per episode, in the episode file's order.
    pub episodes: Vec<EpisodeReport>,
    /// Means over the episodes (absent when there are none).
    pub mean: Option<Summary>,
    /// Trajectories for episodes that are not in the episode file.
    pub ignored_trajectories: Vec<String>,
}

/// The distance to a goal along the ground-truth grid; positions in Habitat coordinates.
struct Geodesic<'a> {
    field: DistanceField<'a>,
}

impl GoalDistance for Geodesic<'_> {
    fn distance_to_goal(&self, p: [f64; 3]) -> Option<f64> {
        let w = habitat_to_world(p);
        self.field.distance_from([w[0], w[1]])
    }
}

/// The distance to a goal in a two-storey house; positions in Habitat coordinates.
struct StoreyGeodesic<'a> {
    truth: &'a StoreyTruth,
    goal_level: u32,
    /// From the goal, on its floor.
    here: DistanceField<'a>,
    /// The drone's: from the stair on the other floor, and what the rest costs (the climb and
    /// the goal floor's geodesic from the stair to the goal).
    other: Option<(DistanceField<'a>, f64)>,
}

impl<'a> StoreyGeodesic<'a> {
    /// `None` if the goal (world frame) is off its floor's grid.
    fn new(truth: &'a StoreyTruth, vehicle: Vehicle, goal: [f64; 3]) -> Option<Self> {
        let goal_level = truth.level_of(goal);
        let here = truth
            .grid(vehicle, goal_level)
            .distance_field([goal[0], goal[1]])?;
        let stair = truth.stair();
        let (near, far) = if goal_level == 0 {
            (stair.entry, stair.exit)
        } else {
            (stair.exit, stair.entry)
        };
        let other = if vehicle == Vehicle::Drone {
            here.distance_from(near).and_then(|rest| {
                let field = truth
                    .grid(vehicle, u32::from(goal_level == 0))
                    .distance_field(far)?;
                Some((field, rest + stair.climb_m()))
            })
        } else {
            None
        };
        Some(Self {
            truth,
            goal_level,
            here,
            other,
        })
    }
}

impl GoalDistance for StoreyGeodesic<'_> {
    fn distance_to_goal(&self, p: [f64; 3]) -> Option<f64> {
        let w = habitat_to_world(p);
        if self.truth.level_of(w) == self.goal_level {
            self.here.distance_from([w[0], w[1]])
        } else {
            let (field, rest) = self.other.as_ref()?;
            field.distance_from([w[0], w[1]]).map(|d| d + rest)
        }
    }
}

/// The vehicle an episode was made for: its `info.gta.vehicle` (the generator's episodes and
/// mesh scenes' carry it), else the drone in a two-storey house (only it climbs the stairs),
/// else the rover.
pub fn episode_vehicle(episode: &Episode) -> Vehicle {
    episode
        .extra
        .get("info")
        .and_then(|info| info.get("gta"))
        .and_then(|gta| gta.get("vehicle"))
        .and_then(|v| Vehicle::deserialize(v).ok())
        .unwrap_or_else(|| {
            if storey::parse_scene_id(&episode.scene_id).is_some() {
                Vehicle::Drone
            } else {
                Vehicle::Rover
            }
        })
}

/// Scores `trajectories` against `episodes`; the dense reference paths come from `gt` when given,
/// else from each episode's `reference_path`. Geodesic distances are on `vehicle`'s grid, or,
/// without one, on the grid of each episode's own vehicle ([`episode_vehicle`]).
pub fn evaluate(
    episodes: &EpisodeFile,
    gt: Option<&GroundTruthFile>,
    trajectories: &TrajectoryFile,
    mode: DistanceMode,
    vehicle: Option<Vehicle>,
) -> Result<Report, Error> {
    let every = vehicle;
    let missing: Vec<String> = episodes
        .episodes
        .iter()
        .map(|e| e.episode_id.to_string())
        .filter(|id| !trajectories.contains_key(id))
        .collect();
    if !missing.is_empty() {
        let mut shown = missing
            .iter()
            .take(10)
            .cloned()
            .collect::<Vec<_>>()
            .join(", ");
        if missing.len() > 10 {
            let _ = write!(shown, " and {} more", missing.len() - 10);
        }
        return Err(Error::MissingTrajectories(shown));
    }
    // Scenes are regenerated once per seed, grids once per seed and vehicle.
    let mut grids: BTreeMap<(u64, Vehicle), NavGrid> = BTreeMap::new();
    let mut storeys: BTreeMap<u64, Option<StoreyTruth>> = BTreeMap::new();
    let mut meshes: BTreeMap<(String, Vehicle), NavGrid> = BTreeMap::new();
    let mut reports = Vec::with_capacity(episodes.episodes.len());
    for episode in &episodes.episodes {
        let id = episode.episode_id.to_string();
        let vehicle = every.unwrap_or_else(|| episode_vehicle(episode));
        let trajectory = trajectories
            .get(&id)
            .ok_or_else(|| Error::MissingTrajectories(id.clone()))?;
        let goal = episode
            .goals
            .first()
            .ok_or_else(|| Error::NoGoal(id.clone()))?
            .position;
        let reference: &[[f64; 3]] = match gt {
            Some(gt) => {
                &gt.get(&id)
                    .ok_or_else(|| Error::MissingGroundTruth(id.clone()))?
                    .locations
            }
            None => &episode.reference_path,
        };
        let metrics = match mode {
            DistanceMode::Euclidean => metrics::score(trajectory, reference, &Euclidean { goal }),
            DistanceMode::Geodesic => {
                if mesh_scene::is_mesh_scene_id(&episode.scene_id) {
                    let key = (episode.scene_id.clone(), vehicle);
                    if !meshes.contains_key(&key) {
                        let scene = mesh_scene::load(std::path::Path::new(&episode.scene_id))
                            .map_err(|source| Error::MeshScene {
                                episode: id.clone(),
                                source,
                            })?;
                        let grid = mesh_scene::nav_grid(&scene, vehicle, CELL_M);
                        meshes.insert(key.clone(), grid);
                    }
                    let grid = &meshes[&key];
                    let w = habitat_to_world(goal);
                    let field =
                        grid.distance_field([w[0], w[1]])
                            .ok_or_else(|| Error::GoalOffGrid {
                                episode: id.clone(),
                                scene_id: episode.scene_id.clone(),
                                vehicle: vehicle.name(),
                                goal,
                            })?;
                    metrics::score(trajectory, reference, &Geodesic { field })
                } else if let Some(seed) = storey::parse_scene_id(&episode.scene_id) {
                    let truth = storeys
                        .entry(seed)
                        .or_insert_with(|| {
                            storey::generate_two_storey_house(seed).map(|h| StoreyTruth::new(&h))
                        })
                        .as_ref()
                        .ok_or_else(|| Error::NoStair {
                            episode: id.clone(),
                            scene_id: episode.scene_id.clone(),
                        })?;
                    let distance = StoreyGeodesic::new(truth, vehicle, habitat_to_world(goal))
                        .ok_or_else(|| Error::GoalOffGrid {
                            episode: id.clone(),
                            scene_id: episode.scene_id.clone(),
                            vehicle: vehicle.name(),
                            goal,
                        })?;
                    metrics::score(trajectory, reference, &distance)
                } else {
                    let seed = Scene::parse_seed_scene_id(&episode.scene_id).ok_or_else(|| {
                        Error::NotAGtaScene {
                            episode: id.clone(),
                            scene_id: episode.scene_id.clone(),
                        }
                    })?;
                    let grid = grids
                        .entry((seed, vehicle))
                        .or_insert_with(|| NavGrid::new(&generate_house(seed), vehicle));
                    let w = habitat_to_world(goal);
                    let field =
                        grid.distance_field([w[0], w[1]])
                            .ok_or_else(|| Error::GoalOffGrid {
                                episode: id.clone(),
                                scene_id: episode.scene_id.clone(),
                                vehicle: vehicle.name(),
                                goal,
                            })?;
                    metrics::score(trajectory, reference, &Geodesic { field })
                }
            }
        }
        .map_err(|source| Error::Metric {
            episode: id.clone(),
            source,
        })?;
        reports.push(EpisodeReport {
            episode_id: id,
            scene_id: episode.scene_id.clone(),
            vehicle: (mode == DistanceMode::Geodesic).then_some(vehicle),
            metrics,
        });
    }
    let known: std::collections::BTreeSet<String> = episodes
        .episodes
        .iter()
        .map(|e| e.episode_id.to_string())
        .collect();
    let ignored = trajectories
        .keys()
        .filter(|k| !known.contains(*k))
        .cloned()
        .collect();
    let all: Vec<EpisodeMetrics> = reports.iter().map(|r| r.metrics.clone()).collect();
    Ok(Report {
        distance: mode,
        vehicle: every.filter(|_| mode == DistanceMode::Geodesic),
        mean: metrics::summarise(&all),
        episodes: reports,
        ignored_trajectories: ignored,
    })
}
