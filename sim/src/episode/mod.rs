//! VLN episode files in the R2R-CE layout (DESIGN §6), the `*_gt.json` layout, and trajectory
//! files.
//!
//! Episode files are what VLN-CE reads (`{"episodes": [...]}` with `episode_id`, `scene_id`,
//! `start_position`, `start_rotation` as `[x, y, z, w]`, `goals: [{position, radius}]`,
//! `reference_path`, `instruction: {instruction_text}`), so real R2R-CE and RxR-CE files load.
//! Fields this crate does not use (`trajectory_id`, `info`, `instruction_tokens`,
//! `instruction_vocab`, …) are kept and written back unchanged. Files must be decompressed
//! first (`gunzip`): the published ones are `.json.gz`.
//!
//! Coordinates in these files are Habitat's: y up, x right, z towards the viewer (an agent with
//! the identity rotation faces −z). The simulator's world is z up (DESIGN §4). The mapping,
//! applied only at this boundary, is the proper rotation
//! `world = (x_h, −z_h, y_h)`, `habitat = (x_w, z_w, −y_w)`;
//! an agent's heading maps to a world yaw of `θ_h + π/2`, `θ_h` being its rotation about
//! Habitat's y axis (see [`habitat_rotation_to_yaw`]). Distances are the same in both frames,
//! so metrics may be computed in either.

pub mod benchmark;
pub mod generate;
pub mod instruction;
pub mod mesh;
pub mod stairs;

use std::collections::BTreeMap;
use std::fmt;
use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::metrics::Trajectory;

/// Errors reading or writing episode files.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The file is gzip-compressed.
    #[error("{path} is gzip-compressed: decompress it first (gunzip -k {path})")]
    Gzipped {
        /// The file.
        path: String,
    },
    /// An episode has no goal.
    #[error("episode {0} has no goals")]
    NoGoal(String),
    /// The JSON does not have the expected layout.
    #[error("{what}: {source}")]
    Json {
        /// The file or value.
        what: String,
        /// The cause.
        source: serde_json::Error,
    },
}

/// An episode id: R2R-CE uses numbers, other datasets strings.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(untagged)]
pub enum EpisodeId {
    /// A numeric id.
    Number(u64),
    /// A string id.
    Text(String),
}

impl fmt::Display for EpisodeId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Number(n) => write!(f, "{n}"),
            Self::Text(s) => f.write_str(s),
        }
    }
}

/// A goal of an episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Goal {
    /// The goal position (Habitat coordinates).
    pub position: [f64; 3],
    /// The goal radius stored in the file (VLN-CE scores success at 3 m regardless).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub radius: Option<f64>,
    /// Fields not used here, kept as they were.
    #[serde(flatten)]
    pub extra: BTreeMap<String, Value>,
}

/// The instruction of an episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Instruction {
    /// The instruction in words.
    pub instruction_text: String,
    /// Fields not used here (`instruction_tokens`, …), kept as they were.
    #[serde(flatten)]
    pub extra: BTreeMap<String, Value>,
}

/// One episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    /// Its id.
    pub episode_id: EpisodeId,
    /// The scene: `gta:seed:N` for a generated house, a dataset path otherwise.
    pub scene_id: String,
    /// The start position (Habitat coordinates).
    pub start_position: [f64; 3],
    /// The start rotation as a quaternion `[x, y, z, w]` (Habitat frame).
    pub start_rotation: [f64; 4],
    /// The goals; the first is the one scored.
    pub goals: Vec<Goal>,
    /// The reference path (Habitat coordinates).
    #[serde(default)]
    pub reference_path: Vec<[f64; 3]>,
    /// The instruction.
    pub instruction: Instruction,
    /// Fields not used here (`trajectory_id`, `info`, …), kept as they were.
    #[serde(flatten)]
    pub extra: BTreeMap<String, Value>,
}

impl Episode {
    /// Where the agent starts in the world frame (z up): the position and the yaw
    /// (counter-clockwise from +x).
    pub fn start_world(&self) -> ([f64; 3], f64) {
        (
            habitat_to_world(self.start_position),
            habitat_rotation_to_yaw(self.start_rotation),
        )
    }
}

/// A file of episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeFile {
    /// The episodes, in file order.
    pub episodes: Vec<Episode>,
    /// Other top-level fields (`instruction_vocab`, …), kept as they were.
    #[serde(flatten)]
    pub extra: BTreeMap<String, Value>,
}

/// One entry of a `*_gt.json` file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroundTruthPath {
    /// The dense reference positions (Habitat coordinates) nDTW is measured against.
    pub locations: Vec<[f64; 3]>,
    /// Fields not used here (`forward_steps`, `actions`, …), kept as they were.
    #[serde(flatten)]
    pub extra: BTreeMap<String, Value>,
}

/// A `*_gt.json` file: episode id (as a string) → its dense reference path.
pub type GroundTruthFile = BTreeMap<String, GroundTruthPath>;

/// A trajectories file: episode id (as a string) → what the agent did.
pub type TrajectoryFile = BTreeMap<String, Trajectory>;

fn read(path: &Path) -> Result<String, Error> {
    let shown = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| Error::Io {
        path: shown.clone(),
        source,
    })?;
    if bytes.starts_with(&[0x1f, 0x8b]) {
        return Err(Error::Gzipped { path: shown });
    }
    String::from_utf8(bytes).map_err(|err| Error::Io {
        path: shown,
        source: std::io::Error::new(std::io::ErrorKind::InvalidData, err),
    })
}

/// Parses JSON text of type `T`; `what` names it in errors.
pub fn from_json<T: serde::de::DeserializeOwned>(text: &str, what: &str) -> Result<T, Error> {
    serde_json::from_str(text).map_err(|source| Error::Json {
        what: what.to_owned(),
        source,
    })
}

/// Reads a JSON file of type `T` (an [`EpisodeFile`], a [`GroundTruthFile`], a
/// [`TrajectoryFile`]).
pub fn load<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, Error> {
    from_json(&read(path)?, &path.display().to_string())
}

/// Writes a value as pretty JSON.
pub fn save<T: Serialize>(path: &Path, value: &T) -> Result<(), Error> {
    let text = serde_json::to_string_pretty(value).map_err(|source| Error::Json {
        what: path.display().to_string(),
        source,
    })?;
    std::fs::write(path, text + "\n").map_err(|source| Error::Io {
        path: path.display().to_string(),
        source,
    })
}

/// A Habitat (y-up) position in the world frame (z up).
pub fn habitat_to_world(p: [f64; 3]) -> [f64; 3] {
    [p[0], -p[2], p[1]]
}

/// A world (z-up) position in Habitat's frame (y up).
pub fn world_to_habitat(p: [f64; 3]) -> [f64; 3] {
    [p[0], p[2], -p[1]]
}

/// Rotates `v` by the unit quaternion `q = [x, y, z, w]`.
fn rotate(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
    let (u, w) = ([q[0], q[1], q[2]], q[3]);
    let cross = |a: [f64; 3], b: [f64; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let t = cross(u, v).map(|c| 2.0 * c);
    let ut = cross(u, t);
    [
        v[0] + w * t[0] + ut[0],
        v[1] + w * t[1] + ut[1],
        v[2] + w * t[2] + ut[2],
    ]
}

/// The world yaw (counter-clockwise from +x, z up) of an agent with this Habitat rotation
/// `[x, y, z, w]`: the direction its forward axis (Habitat −z) points, projected on the floor.
pub fn habitat_rotation_to_yaw(q: [f64; 4]) -> f64 {
    let norm = q.iter().map(|c| c * c).sum::<f64>().sqrt();
    let q = if norm > 0.0 {
        q.map(|c| c / norm)
    } else {
        [0.0, 0.0, 0.0, 1.0]
    };
    let forward = habitat_to_world(rotate(q, [0.0, 0.0, -1.0]));
    forward[1].atan2(forward[0])
}

/// The Habitat rotation `[x, y, z, w]` of an upright agent with this world yaw.
pub fn yaw_to_habitat_rotation(yaw_rad: f64) -> [f64; 4] {
    let theta = yaw_rad - std::f64::consts::FRAC_PI_2;
    [0.0, (theta / 2.0).sin(), 0.0, (theta / 2.0).cos()]
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::{FRAC_PI_2, PI};

    const R2R_CE: &str = r#"{
  "episodes": [
    {
      "episode_id": 1,
      "trajectory_id": 4,
      "scene_id": "mp3d/7y3sRwLe3Va/7y3sRwLe3Va.glb",
      "start_position": [-16.2, 0.17, 0.1],
      "start_rotation": [0, 0.98, 0, -0.18],
      "info": {"geodesic_distance": 9.89},
      "goals": [{"position": [-12.0, 0.17, 6.8], "radius": 3.0}],
      "instruction": {"instruction_text": "Walk past the sofa.", "instruction_tokens": [2384, 1703]},
      "reference_path": [[-16.2, 0.17, 0.1], [-12.0, 0.17, 6.8]]
    },
    {
      "episode_id": "rxr-7",
      "scene_id": "gta:seed:3",
      "start_position": [1.0, 0.0, -2.0],
      "start_rotation": [0, 0, 0, 1],
      "goals": [{"position": [2.0, 0.0, -2.0]}],
      "instruction": {"instruction_text": "Go."}
    }
  ],
  "instruction_vocab": {"word_list": ["a", "b"]}
}"#;

    #[test]
    fn r2r_ce_files_load_and_round_trip() {
        let file: EpisodeFile = from_json(R2R_CE, "test").unwrap();
        assert_eq!(file.episodes.len(), 2);
        let e = &file.episodes[0];
        assert_eq!(e.episode_id, EpisodeId::Number(1));
        assert_eq!(e.episode_id.to_string(), "1");
        assert_eq!(e.goals[0].radius, Some(3.0));
        assert_eq!(e.instruction.instruction_text, "Walk past the sofa.");
        assert_eq!(e.extra["trajectory_id"], serde_json::json!(4));
        assert_eq!(file.episodes[1].episode_id.to_string(), "rxr-7");
        assert!(file.episodes[1].reference_path.is_empty());
        assert!(file.extra.contains_key("instruction_vocab"));
        let again: EpisodeFile =
            from_json(&serde_json::to_string(&file).unwrap(), "again").unwrap();
        assert_eq!(again, file);
        let text = serde_json::to_value(&file).unwrap();
        assert_eq!(
            text["episodes"][0]["instruction"]["instruction_tokens"],
            serde_json::json!([2384, 1703])
        );
    }

    #[test]
    fn gt_and_trajectory_files_load() {
        let gt: GroundTruthFile = from_json(
            r#"{"1": {"locations": [[0, 0, 0], [1, 0, 0]], "forward_steps": 4, "actions": [1, 0]}}"#,
            "gt",
        )
        .unwrap();
        assert_eq!(gt["1"].locations.len(), 2);
        assert!(gt["1"].extra.contains_key("actions"));
        let t: TrajectoryFile = from_json(
            r#"{"1": {"positions": [[0, 0, 0], [0.25, 0, 0]], "stop_called": true}}"#,
            "trajectories",
        )
        .unwrap();
        assert!(t["1"].stop_called);
    }

    #[test]
    fn gzip_files_are_refused_with_advice() {
        let dir = std::env::temp_dir().join(format!("gta-sim-gz-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("val_seen.json.gz");
        std::fs::write(&path, [0x1f, 0x8b, 8, 0]).unwrap();
        let err = load::<EpisodeFile>(&path).unwrap_err();
        assert!(err.to_string().contains("gunzip"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn coordinates_map_between_y_up_and_z_up() {
        // Habitat up (y) is world up (z); Habitat −z (forward at identity) is world +y.
        assert_eq!(habitat_to_world([0.0, 1.0, 0.0]), [0.0, 0.0, 1.0]);
        assert_eq!(habitat_to_world([0.0, 0.0, -1.0]), [0.0, 1.0, 0.0]);
        assert_eq!(habitat_to_world([1.0, 0.0, 0.0]), [1.0, 0.0, 0.0]);
        let p = [1.5, -2.0, 0.25];
        assert_eq!(habitat_to_world(world_to_habitat(p)), p);
        assert_eq!(world_to_habitat(habitat_to_world(p)), p);
    }

    #[test]
    fn rotations_map_to_world_yaw() {
        let close = |a: f64, b: f64| {
            let d = (a - b).rem_euclid(2.0 * PI);
            d.min(2.0 * PI - d) < 1e-9
        };
        assert!(close(
            habitat_rotation_to_yaw([0.0, 0.0, 0.0, 1.0]),
            FRAC_PI_2
        ));
        for yaw in [0.0, 0.3, FRAC_PI_2, PI, -2.0, 3.0] {
            assert!(close(
                habitat_rotation_to_yaw(yaw_to_habitat_rotation(yaw)),
                yaw
            ));
        }
        // 90° about Habitat y turns the agent from −z to −x: world −x, yaw π.
        let s = (PI / 4.0).sin();
        assert!(close(habitat_rotation_to_yaw([0.0, s, 0.0, s]), PI));
    }
}
