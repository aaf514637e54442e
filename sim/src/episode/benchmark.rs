//! The benchmark set shipped in `sim/benchmark/`: episodes of [`SEEDS`] houses, rebuilt from
//! their seeds byte for byte.
//!
//! Files: `gta_bench_v1.json` (episodes in the R2R-CE layout, one per line),
//! `gta_bench_v1_gt.json` (the dense references, `*_gt.json` layout, one per line),
//! `gta_bench_v1_stairs.json` and `gta_bench_v1_stairs_gt.json` (the drone's stair episodes of
//! the same seeds' two-storey houses, `gta:seed:N:2f`, where one has room for a stair) and
//! `README.md` (how it was made, with counts). Episode ids are `seed · 100 + k`, stair episodes
//! `seed · 100 + 50 + k`.

use std::fmt::Write as _;
use std::path::Path;

use super::generate::{
    EPISODE_GENERATOR_VERSION, EpisodeSpec, GT_STEP_M, GenerateParams, Group, generate_episodes,
    gt_file, to_file,
};
use super::{EpisodeFile, Error, GroundTruthFile};
use crate::truth::{GroundTruth, Vehicle};
use crate::world::storey::generate_two_storey_house;
use crate::world::{GENERATOR_VERSION, generate_house};

/// The house seeds of the set.
pub const SEEDS: std::ops::RangeInclusive<u64> = 1..=20;
/// Episodes per house.
pub const EPISODES_PER_HOUSE: usize = 5;
/// The name of the set (its file stem).
pub const NAME: &str = "gta_bench_v1";
/// Stair episodes per two-storey house.
pub const STAIR_EPISODES_PER_HOUSE: usize = 1;
/// Stair episode ids are `seed · 100 + STAIR_ID_OFFSET + k`.
pub const STAIR_ID_OFFSET: u64 = 50;

/// The stair episodes of seed `seed`'s two-storey house (none when it has no room for a stair).
fn stair_episodes_of(seed: u64) -> Vec<EpisodeSpec> {
    generate_two_storey_house(seed).map_or_else(Vec::new, |house| {
        super::stairs::stair_episodes(
            &house,
            STAIR_EPISODES_PER_HOUSE,
            seed * 100 + STAIR_ID_OFFSET,
        )
    })
}

/// The benchmark episode `id` (`seed · 100 + k`) in the file layout, rebuilt from its house's
/// seed alone (the same as its line in the shipped file); `None` if the set has no such id.
pub fn episode(id: u64) -> Option<super::Episode> {
    let seed = id / 100;
    if !SEEDS.contains(&seed) {
        return None;
    }
    if id % 100 >= STAIR_ID_OFFSET {
        return stair_episodes_of(seed)
            .into_iter()
            .find(|e| e.episode_id == super::EpisodeId::Number(id))
            .map(|e| e.to_episode());
    }
    let scene = generate_house(seed);
    let truth = GroundTruth::new(&scene);
    let params = GenerateParams {
        first_id: seed * 100,
        ..GenerateParams::new(&scene, EPISODES_PER_HOUSE)
    };
    generate_episodes(&scene, &truth, &params)
        .into_iter()
        .find(|e| e.episode_id == super::EpisodeId::Number(id))
        .map(|e| e.to_episode())
}

/// The built set.
#[derive(Debug, Clone)]
pub struct Benchmark {
    /// The episodes, house by house.
    pub episodes: Vec<EpisodeSpec>,
    /// The drone's stair episodes, house by house.
    pub stairs: Vec<EpisodeSpec>,
}

impl Benchmark {
    /// Builds the set from its seeds.
    pub fn build() -> Self {
        let mut episodes = Vec::new();
        let mut stairs = Vec::new();
        for seed in SEEDS {
            let scene = generate_house(seed);
            let truth = GroundTruth::new(&scene);
            let params = GenerateParams {
                first_id: seed * 100,
                ..GenerateParams::new(&scene, EPISODES_PER_HOUSE)
            };
            episodes.extend(generate_episodes(&scene, &truth, &params));
            stairs.extend(stair_episodes_of(seed));
        }
        Self { episodes, stairs }
    }

    /// The episodes file.
    pub fn episode_file(&self) -> EpisodeFile {
        to_file(&self.episodes)
    }

    /// The gt file.
    pub fn gt_file(&self) -> GroundTruthFile {
        gt_file(&self.episodes)
    }

    /// How many episodes of a group.
    pub fn count(&self, group: Group) -> usize {
        self.episodes
            .iter()
            .filter(|e| e.gta.as_ref().is_some_and(|g| g.group == group))
            .count()
    }

    /// The files of the set: name and contents.
    pub fn files(&self) -> Result<Vec<(String, String)>, Error> {
        let (episodes, gt) = Self::episode_files(&self.episodes)?;
        let (stairs, stairs_gt) = Self::episode_files(&self.stairs)?;
        Ok(vec![
            (format!("{NAME}.json"), episodes),
            (format!("{NAME}_gt.json"), gt),
            (format!("{NAME}_stairs.json"), stairs),
            (format!("{NAME}_stairs_gt.json"), stairs_gt),
            ("README.md".to_owned(), self.readme()),
        ])
    }

    /// An episodes file and its gt file, one entry per line.
    fn episode_files(specs: &[EpisodeSpec]) -> Result<(String, String), Error> {
        let mut episodes = String::from("{\"episodes\": [\n");
        let lines: Vec<String> = specs
            .iter()
            .map(|e| serde_line(&e.to_episode()))
            .collect::<Result<_, _>>()?;
        episodes += &lines.join(",\n");
        episodes += "\n]}\n";
        let mut gt = String::from("{\n");
        let gt_lines: Vec<String> = gt_file(specs)
            .iter()
            .map(|(id, path)| Ok(format!("{}: {}", serde_line(id)?, serde_line(path)?)))
            .collect::<Result<_, Error>>()?;
        gt += &gt_lines.join(",\n");
        gt += "\n}\n";
        Ok((episodes, gt))
    }

    fn readme(&self) -> String {
        let mut text = String::new();
        let n = self.episodes.len();
        let _ = writeln!(
            text,
            "# {NAME}: the gta VLN benchmark set\n\n\
             Generated by `gta-sim benchmark --out sim/benchmark` (house generator version \
             {GENERATOR_VERSION}, episode generator version {EPISODE_GENERATOR_VERSION}); do not \
             edit by hand. `cargo test -p gta-sim --test episodes` regenerates it and fails if \
             a byte differs, so a generator change that alters it must bump the version and \
             regenerate these files on purpose.\n\n\
             - `{NAME}.json`: {n} episodes in the R2R-CE layout (Habitat coordinates, y up; one \
             episode per line), houses `gta:seed:{}` to `gta:seed:{}`, {EPISODES_PER_HOUSE} per \
             house, ids `seed * 100 + k`. `info.geodesic_distance` is the rover's geodesic \
             start-goal distance; `info.gta` holds the group, the rooms along the reference \
             path, the goal object and the facts the instruction states.\n\
             - `{NAME}_gt.json`: the dense reference of each episode every {GT_STEP_M} m \
             (`locations`, R2R-CE `*_gt.json` layout) for nDTW.\n\n\
             Reference paths are geodesic shortest paths on the rover's ground-truth grid (5 cm \
             cells, inflated by 0.22 m). Every start suits both vehicles: nothing stands within \
             0.25 m of it from the floor up to 1.6 m (the drone takes off there; before episode \
             generator version 5 a start could lie under a table). Score an agent with `gta-sim metrics --episodes \
             sim/benchmark/{NAME}.json --gt sim/benchmark/{NAME}_gt.json --trajectories FILE`.\n",
            SEEDS.start(),
            SEEDS.end(),
        );
        let _ = writeln!(text, "| group | episodes |\n|---|---|");
        for group in [
            Group::SingleRoom,
            Group::MultiRoom,
            Group::LongHorizon,
            Group::ObjectGoal,
        ] {
            let _ = writeln!(text, "| {} | {} |", group.name(), self.count(group));
        }
        let with_stairs = self
            .stairs
            .iter()
            .map(|e| e.scene_id.as_str())
            .collect::<std::collections::BTreeSet<_>>()
            .len();
        let _ = writeln!(
            text,
            "\nLong-horizon: at least 3 rooms or at least 10 m.\n\n\
             Stairs: `{NAME}_stairs.json` and `{NAME}_stairs_gt.json` hold {} drone episodes, \
             {STAIR_EPISODES_PER_HOUSE} in each of the {with_stairs} seeds' two-storey houses \
             (`gta:seed:N:2f`) that have room for a stair, ids `seed * 100 + {STAIR_ID_OFFSET}`: \
             start on the ground floor, go upstairs into a room of the upper floor. Their \
             reference paths are the drone's shortest paths at its flight height (ground-floor \
             geodesic to the stair, the climb, the upper-floor geodesic), and \
             `info.geodesic_distance` is that path's length. Score them with `--vehicle drone`.",
            self.stairs.len()
        );
        text
    }

    /// Writes the files into `dir`.
    pub fn write(&self, dir: &Path) -> Result<(), Error> {
        std::fs::create_dir_all(dir).map_err(|source| Error::Io {
            path: dir.display().to_string(),
            source,
        })?;
        for (name, text) in self.files()? {
            let path = dir.join(name);
            std::fs::write(&path, text).map_err(|source| Error::Io {
                path: path.display().to_string(),
                source,
            })?;
        }
        Ok(())
    }

    /// The files in `dir` that are missing or differ from this set.
    pub fn differences(&self, dir: &Path) -> Result<Vec<String>, Error> {
        let mut differ = Vec::new();
        for (name, text) in self.files()? {
            let path = dir.join(&name);
            if std::fs::read_to_string(&path).ok().as_deref() != Some(text.as_str()) {
                differ.push(path.display().to_string());
            }
        }
        Ok(differ)
    }
}

fn serde_line<T: serde::Serialize + ?Sized>(value: &T) -> Result<String, Error> {
    serde_json::to_string(value).map_err(|source| Error::Json {
        what: NAME.to_owned(),
        source,
    })
}

/// The vehicle the set's reference paths are for.
pub const VEHICLE: Vehicle = Vehicle::Rover;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_episode_rebuilt_from_its_seed_is_the_shipped_one() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("benchmark/gta_bench_v1.json");
        let shipped: EpisodeFile = super::super::load(&path).unwrap();
        let want = shipped
            .episodes
            .iter()
            .find(|e| e.episode_id == super::super::EpisodeId::Number(1302))
            .unwrap();
        assert_eq!(episode(1302).as_ref(), Some(want));
        assert_eq!(episode(2105), None);
        assert_eq!(episode(1399), None);
    }
}
