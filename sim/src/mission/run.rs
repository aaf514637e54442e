//! The mission runner (see the module docs of [`crate::mission`]).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::Read as _;
use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::thread;
use std::time::Duration;

use gta_proto::clock::SystemClock;
use serde_json::{Value, json};

use super::http::{Client, HttpError};
use super::procs::{Proc, ProcError};
use super::relay::Relay;
use crate::episode::generate::{EpisodeSpec, GT_STEP_M};
use crate::episode::{
    Episode, EpisodeFile, GroundTruthFile, TrajectoryFile, benchmark, habitat_to_world,
    world_to_habitat,
};
use crate::eval::{self, DistanceMode};
use crate::metrics::{EpisodeMetrics, Trajectory};
use crate::truth::Vehicle;

/// The robot id the runs use (the example configs' ids).
fn robot_id(vehicle: Vehicle) -> &'static str {
    match vehicle {
        Vehicle::Drone => "sim-drone",
        Vehicle::Rover => "sim-rover",
    }
}

const DRONE_CONFIG: &str = include_str!("../../../onboard/config/sim-drone.toml");
const ROVER_CONFIG: &str = include_str!("../../../onboard/config/sim-rover.toml");
const SERVER_CONFIG: &str = include_str!("../../../offboard/config/sim.toml");

/// How often the runner looks at the children and the episode.
const POLL: Duration = Duration::from_millis(250);
/// How long a child may take to come up (print its address, connect).
const STARTUP: Duration = Duration::from_mins(1);
/// How long each child gets to stop cleanly before it is killed.
const GRACE: Duration = Duration::from_secs(10);

/// Who answers the steps.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Brain {
    /// The privileged oracle (simulation only): it follows the episode's reference path.
    Oracle,
    /// An OpenAI-compatible endpoint from `GTA_MLLM_BASE_URL`, `GTA_MLLM_MODEL`,
    /// `GTA_MLLM_API_KEY`.
    OpenAi,
    /// The answers of a recorded run (the server's `model.mcap`).
    Replay(PathBuf),
}

impl Brain {
    fn kind(&self) -> &'static str {
        match self {
            Self::Oracle => "oracle",
            Self::OpenAi => "openai",
            Self::Replay(_) => "replay",
        }
    }
}

/// What to run.
#[derive(Debug, Clone)]
pub struct MissionConfig {
    /// The benchmark episode (`seed · 100 + k`), or the episode of `episodes_file`.
    pub episode_id: u64,
    /// An episode file (R2R-CE layout: seeded houses or mesh scenes) to take the episode from
    /// instead of the shipped benchmark.
    pub episodes_file: Option<PathBuf>,
    /// Where the mesh scenes that `episodes_file` names are (default: beside it).
    pub scenes_dir: Option<PathBuf>,
    /// The vehicle.
    pub vehicle: Vehicle,
    /// The drone's flight controller: `px4` or `ardupilot`.
    pub autopilot: String,
    /// Who answers.
    pub brain: Brain,
    /// Simulation speed (1: real time).
    pub speed: f64,
    /// The camera stream, `WxH@HZ`.
    pub camera: String,
    /// The ROS 2 domain of the run (private to it, so runs can go side by side).
    pub ros_domain: u16,
    /// The episode folder.
    pub out_dir: PathBuf,
    /// Where `gta-onboard` and `gta-offboard` are.
    pub bin_dir: PathBuf,
    /// The step budget.
    pub max_steps: u32,
    /// The time budget (wall clock), seconds.
    pub max_time_s: f64,
    /// Let the world run while the brain thinks (as on hardware).
    pub realtime_reasoning: bool,
    /// The robot steps the simulator (drone only): `gta-sim serve` starts paused and moves only
    /// when `gta-onboard run --lockstep` asks, after taking in everything the last steps
    /// produced, so the same episode flies the same however loaded the machine is; the world
    /// stands still whenever the robot waits for the brain.
    pub lockstep: bool,
    /// Start nothing: with everything up, print the operator console's URL and wait for an
    /// episode someone starts there (the web console, issue 7) to end, or for Ctrl-C. The
    /// oracle block for the episode is written to `oracle.json` in the episode folder. Once the
    /// episode is scored the console stays up (its metrics attached) until Ctrl-C.
    pub operator_only: bool,
    /// Cut the robot's link to the server once, mid-episode (fault injection; see
    /// [`LinkCut`]).
    pub link_cut: Option<LinkCut>,
}

/// A cut of the robot's link to the server: once step `at_step` is moving (its command sent),
/// every connection between the robot and the server is closed and new ones are refused for
/// `duration`. The robot reaches the server through a loopback relay owned by the runner
/// ([`super::relay`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkCut {
    /// The step (1-based) during whose move the link drops.
    pub at_step: u64,
    /// How long the link stays down.
    pub duration: Duration,
}

impl std::str::FromStr for LinkCut {
    type Err = String;

    /// `STEP:SECONDS`, e.g. `2:5`.
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("{s:?}: the link cut is STEP:SECONDS, e.g. 2:5");
        let (step, secs) = s.split_once(':').ok_or_else(bad)?;
        let at_step: u64 = step.trim().parse().map_err(|_| bad())?;
        let secs: f64 = secs.trim().parse().map_err(|_| bad())?;
        if at_step == 0 || !secs.is_finite() || secs <= 0.0 || secs > 600.0 {
            return Err(format!(
                "{s:?}: the step counts from 1 and the cut lasts more than 0 and at most 600 s"
            ));
        }
        Ok(Self {
            at_step,
            duration: Duration::from_secs_f64(secs),
        })
    }
}

/// Why a mission could not run to an end.
#[derive(Debug, thiserror::Error)]
pub enum MissionError {
    /// Bad options or a missing part.
    #[error("{0}")]
    Setup(String),
    /// A file of the episode folder.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        #[source]
        source: std::io::Error,
    },
    /// A child failed.
    #[error(transparent)]
    Child(#[from] ProcError),
    /// The operator API.
    #[error(transparent)]
    Http(#[from] HttpError),
    /// The server answered, but not as expected.
    #[error("the operator API: {0}")]
    Api(String),
    /// Scoring.
    #[error("scoring the episode: {0}")]
    Score(#[from] eval::Error),
    /// Interrupted (Ctrl-C).
    #[error("interrupted")]
    Interrupted,
}

/// One line of progress.
#[derive(Debug, Clone, PartialEq)]
pub enum Progress {
    /// Something the user should know (which brain, where the folder is, a child is up).
    Note(String),
    /// A step finished.
    Step {
        /// Its number (1-based).
        step: u64,
        /// The action, as the server describes it.
        action: String,
        /// Its outcome.
        outcome: String,
        /// The robot's distance to the goal (straight line), metres.
        to_goal_m: Option<f64>,
        /// Alerts raised since the last line.
        alerts: Vec<String>,
    },
}

/// How a mission ended.
#[derive(Debug, Clone)]
pub struct MissionResult {
    /// The episode's final status (`stopped`: the brain said stop).
    pub status: String,
    /// Why it ended, when the server says.
    pub reason: Option<String>,
    /// Steps taken.
    pub steps: usize,
    /// The VLN-CE metrics.
    pub metrics: EpisodeMetrics,
    /// Seconds the server's steps spent waiting for the model (the brain), in all.
    pub brain_s: f64,
    /// Seconds the server's steps spent on their own work (renders, prompt, decoding), in all.
    pub overhead_s: f64,
    /// The episode folder.
    pub out_dir: PathBuf,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> MissionError + '_ {
    move |source| MissionError::Io {
        path: path.to_owned(),
        source,
    }
}

fn write(path: &Path, text: &str) -> Result<(), MissionError> {
    std::fs::write(path, text).map_err(io_err(path))
}

fn write_bytes(path: &Path, bytes: &[u8]) -> Result<(), MissionError> {
    std::fs::write(path, bytes).map_err(io_err(path))
}

/// A free UDP port on 127.0.0.1 (free when asked; the child binds it a moment later).
fn free_udp_port() -> Result<u16, MissionError> {
    let s = UdpSocket::bind("127.0.0.1:0").map_err(io_err(Path::new("udp:127.0.0.1:0")))?;
    Ok(s.local_addr().map_err(io_err(Path::new("udp")))?.port())
}

/// A secret for the operator API of this run.
fn random_token() -> Result<String, MissionError> {
    let path = Path::new("/dev/urandom");
    let mut bytes = [0u8; 24];
    std::fs::File::open(path)
        .and_then(|mut f| f.read_exact(&mut bytes))
        .map_err(io_err(path))?;
    Ok(bytes.iter().fold(String::new(), |mut s, b| {
        let _ = write!(s, "{b:02x}");
        s
    }))
}

/// Waits until a line of `proc`'s log starts with `prefix` and returns the rest of it.
fn wait_for_line(
    proc: &mut Proc,
    prefix: &str,
    interrupted: &dyn Fn() -> bool,
) -> Result<String, MissionError> {
    let mut waited = Duration::ZERO;
    loop {
        let text = std::fs::read_to_string(proc.log()).unwrap_or_default();
        if let Some(line) = text.lines().find_map(|l| l.strip_prefix(prefix)) {
            return Ok(line.trim().to_owned());
        }
        proc.check()?;
        if interrupted() {
            return Err(MissionError::Interrupted);
        }
        if waited > STARTUP {
            return Err(MissionError::Setup(format!(
                "{} did not print {prefix:?} within {STARTUP:?}; its log: {}",
                proc.name(),
                proc.log().display()
            )));
        }
        thread::sleep(Duration::from_millis(50));
        waited += Duration::from_millis(50);
    }
}

fn parse_table(text: &str, what: &str) -> Result<toml::Table, MissionError> {
    text.parse::<toml::Table>()
        .map_err(|e| MissionError::Setup(format!("the built-in {what} config: {e}")))
}

/// `table[a][b] = value`, creating `[a]` if needed.
fn set(table: &mut toml::Table, a: &str, b: &str, value: impl Into<toml::Value>) {
    let section = table
        .entry(a.to_owned())
        .or_insert_with(|| toml::Value::Table(toml::Table::new()));
    if let toml::Value::Table(t) = section {
        t.insert(b.to_owned(), value.into());
    }
}

fn path_str(p: &Path) -> String {
    p.to_string_lossy().into_owned()
}

/// The episode: from `config.episodes_file` (a mesh `scene_id` resolved to its file), else from
/// the shipped benchmark.
fn load_episode(config: &MissionConfig) -> Result<Episode, MissionError> {
    let id = config.episode_id;
    if let Some(path) = &config.episodes_file {
        let file: EpisodeFile = crate::episode::load(path)
            .map_err(|e| MissionError::Setup(format!("the episode file: {e}")))?;
        let mut episode = file
            .episodes
            .into_iter()
            .find(|e| e.episode_id == crate::episode::EpisodeId::Number(id))
            .ok_or_else(|| {
                MissionError::Setup(format!("{} has no episode {id}", path.display()))
            })?;
        if crate::world::mesh_scene::is_mesh_scene_id(&episode.scene_id) {
            episode.scene_id = crate::world::mesh_scene::resolve(
                &episode.scene_id,
                Some(path),
                config.scenes_dir.as_deref(),
            )
            .display()
            .to_string();
        }
        return Ok(episode);
    }
    benchmark::episode(id).ok_or_else(|| {
        MissionError::Setup(format!(
            "there is no benchmark episode {id} (ids are seed · 100 + k, seeds {}..={}, k < {})",
            benchmark::SEEDS.start(),
            benchmark::SEEDS.end(),
            benchmark::EPISODES_PER_HOUSE
        ))
    })
}

/// Runs one mission. `progress` gets a line per step; `interrupted` is polled (Ctrl-C).
pub fn run(
    config: &MissionConfig,
    progress: &mut dyn FnMut(Progress),
    interrupted: &dyn Fn() -> bool,
) -> Result<MissionResult, MissionError> {
    let episode = load_episode(config)?;
    let instruction = episode.instruction.instruction_text.clone();
    let goal_world = habitat_to_world(
        episode
            .goals
            .first()
            .ok_or_else(|| MissionError::Setup("the episode has no goal".into()))?
            .position,
    );
    let reference_world: Vec<[f64; 3]> = episode
        .reference_path
        .iter()
        .map(|&p| habitat_to_world(p))
        .collect();
    let out = &config.out_dir;
    std::fs::create_dir_all(out).map_err(io_err(out))?;
    let out = std::fs::canonicalize(out).map_err(io_err(out))?;
    let robot = robot_id(config.vehicle);

    let sim_bin = std::env::current_exe().map_err(io_err(Path::new("gta-sim")))?;
    let onboard_bin = config.bin_dir.join("gta-onboard");
    let offboard_bin = config.bin_dir.join("gta-offboard");
    for b in [&onboard_bin, &offboard_bin] {
        if !b.is_file() {
            return Err(MissionError::Setup(format!(
                "{} is missing; build the three binaries together: \
                 cargo build --release -p gta-sim -p gta-onboard -p gta-offboard",
                b.display()
            )));
        }
    }

    // Credentials for this run: the server's TLS identity and the robot's token.
    let creds = out.join("credentials");
    let _ = std::fs::remove_dir_all(&creds);
    let init = Command::new(&offboard_bin)
        .args(["init", "--dir"])
        .arg(&creds)
        .args(["--robot", robot])
        .output()
        .map_err(io_err(&offboard_bin))?;
    if !init.status.success() {
        return Err(MissionError::Setup(format!(
            "gta-offboard init failed: {}",
            String::from_utf8_lossy(&init.stderr)
        )));
    }
    let token_path = creds.join("robots").join(format!("{robot}.token"));
    let robot_token = std::fs::read_to_string(&token_path)
        .map_err(io_err(&token_path))?
        .trim()
        .to_owned();
    // `GTA_OPERATOR_TOKEN` when set (a browser test logs in with it), else a fresh one.
    let operator_token = match std::env::var("GTA_OPERATOR_TOKEN") {
        Ok(t) if !t.trim().is_empty() => t.trim().to_owned(),
        _ => random_token()?,
    };

    // The server.
    let mut server_cfg = parse_table(SERVER_CONFIG, "server")?;
    set(&mut server_cfg, "link", "listen", "127.0.0.1:0");
    set(&mut server_cfg, "link", "credentials_dir", path_str(&creds));
    set(&mut server_cfg, "operator", "listen", "127.0.0.1:0");
    set(&mut server_cfg, "brain", "kind", config.brain.kind());
    match &config.brain {
        Brain::Replay(file) => {
            let file = std::fs::canonicalize(file).map_err(io_err(file))?;
            let mut t = toml::Table::new();
            t.insert("file".into(), path_str(&file).into());
            set(&mut server_cfg, "brain", "replay", toml::Value::Table(t));
        }
        Brain::OpenAi => {
            // The model from the environment (the server applies GTA_MLLM_BASE_URL and
            // GTA_MLLM_API_KEY itself; the key never lands in a file).
            let env = |k: &str| std::env::var(k).ok().filter(|v| !v.trim().is_empty());
            let model = env("GTA_MLLM_MODEL").ok_or_else(|| {
                MissionError::Setup(
                    "the openai brain needs GTA_MLLM_MODEL (with GTA_MLLM_BASE_URL and, where \
                     the endpoint wants one, GTA_MLLM_API_KEY)"
                        .into(),
                )
            })?;
            let preset = env("GTA_MLLM_PRESET").unwrap_or_else(|| {
                if env("GTA_MLLM_BASE_URL").is_some() {
                    "vllm".into()
                } else {
                    "openai".into()
                }
            });
            let mut t = toml::Table::new();
            t.insert("preset".into(), preset.into());
            t.insert("model".into(), model.into());
            set(&mut server_cfg, "brain", "openai", toml::Value::Table(t));
            set(
                &mut server_cfg,
                "brain",
                "record",
                path_str(&out.join("model.mcap")),
            );
        }
        Brain::Oracle => {}
    }
    set(
        &mut server_cfg,
        "episode",
        "max_steps",
        i64::from(config.max_steps),
    );
    set(&mut server_cfg, "episode", "max_time_s", config.max_time_s);
    let server_cfg_path = out.join("offboard.toml");
    write(
        &server_cfg_path,
        &toml::to_string(&server_cfg).unwrap_or_default(),
    )?;
    let mut offboard = {
        let mut c = Command::new(&offboard_bin);
        c.arg("serve")
            .arg("--config")
            .arg(&server_cfg_path)
            .env("GTA_OPERATOR_TOKEN", &operator_token);
        Proc::spawn("gta-offboard", c, &out.join("offboard.log"))?
    };
    let listening = wait_for_line(&mut offboard, "gta-offboard listening ", interrupted)?;
    let field = |name: &str| {
        listening
            .split_whitespace()
            .find_map(|w| w.strip_prefix(name))
            .map(str::to_owned)
            .ok_or_else(|| MissionError::Setup(format!("gta-offboard printed {listening:?}")))
    };
    let link_addr = field("link=")?;
    let operator_addr: SocketAddr = field("operator=")?
        .parse()
        .map_err(|e| MissionError::Setup(format!("the operator address: {e}")))?;
    let fingerprint = field("fingerprint=")?;
    progress(Progress::Note(format!(
        "gta-offboard up: link {link_addr}, operator http://{operator_addr}"
    )));

    if config.lockstep && config.realtime_reasoning {
        return Err(MissionError::Setup(
            "in lockstep the robot steps the world, which cannot also run on while the brain \
             thinks (--realtime-reasoning)"
                .into(),
        ));
    }

    // The simulator.
    let mavlink_port = free_udp_port()?;
    let mut sim = {
        let mut c = Command::new(&sim_bin);
        c.arg("serve")
            .args(["--vehicle", config.vehicle.name()])
            .args(["--episode", &config.episode_id.to_string()])
            .args(["--control", "tcp:127.0.0.1:0"]);
        if let Some(file) = &config.episodes_file {
            c.arg("--episodes").arg(file);
            if let Some(dir) = &config.scenes_dir {
                c.arg("--scenes").arg(dir);
            }
        }
        c
            // in lockstep it starts paused; the robot steps it (and a resume runs it at SPEED)
            .args([
                "--speed",
                &if config.lockstep {
                    "0".to_owned()
                } else {
                    config.speed.to_string()
                },
            ])
            .args(["--camera", &config.camera])
            .args(["--ros-domain", &config.ros_domain.to_string()])
            .arg("--report")
            .arg(out.join("sim-report.json"));
        if config.vehicle == Vehicle::Drone {
            c.args(["--autopilot", &config.autopilot])
                .args(["--mavlink", &format!("udp:127.0.0.1:{mavlink_port}")])
                .args(["--mavlink-listen", "udp:127.0.0.1:0"]);
        }
        Proc::spawn("gta-sim serve", c, &out.join("sim.log"))?
    };
    let control = wait_for_line(&mut sim, "control listening tcp:", interrupted)?;
    let control_addr = control
        .split_whitespace()
        .next()
        .unwrap_or_default()
        .to_owned();
    progress(Progress::Note(format!(
        "gta-sim up: {} in {}, control tcp:{control_addr}",
        config.vehicle.name(),
        episode.scene_id
    )));
    // The robot's world is where it starts: the drone's local NED origin (axes along the
    // simulator's), the rover's odom frame (its start pose, heading included). The episode's
    // points are given to the server in that frame.
    let start = control_status(&control_addr)?;
    let to_robot = RobotFrame::new(config.vehicle, start.position, start.yaw_rad);
    let goal_robot = to_robot.point(goal_world);
    let reference_robot: Vec<[f64; 3]> =
        reference_world.iter().map(|&p| to_robot.point(p)).collect();

    // The robot.
    let mut robot_cfg = parse_table(
        match config.vehicle {
            Vehicle::Drone => DRONE_CONFIG,
            Vehicle::Rover => ROVER_CONFIG,
        },
        "robot",
    )?;
    // With a link cut to come, the robot reaches the server through the runner's relay.
    let relay = match config.link_cut {
        Some(_) => {
            let server: SocketAddr = link_addr
                .parse()
                .map_err(|e| MissionError::Setup(format!("the link address {link_addr}: {e}")))?;
            let relay = Relay::start(server, Arc::new(SystemClock::new()))
                .map_err(io_err(Path::new("the link relay")))?;
            progress(Progress::Note(format!(
                "the robot's link goes through a relay on {} (a cut is planned)",
                relay.addr()
            )));
            Some(relay)
        }
        None => None,
    };
    let robot_link = relay
        .as_ref()
        .map_or_else(|| link_addr.clone(), |r| r.addr().to_string());
    set(&mut robot_cfg, "server", "address", robot_link);
    set(&mut robot_cfg, "server", "fingerprint", fingerprint);
    set(&mut robot_cfg, "server", "token_env", "GTA_ROBOT_TOKEN");
    set(
        &mut robot_cfg,
        "ros2",
        "domain_id",
        i64::from(config.ros_domain),
    );
    set(
        &mut robot_cfg,
        "recording",
        "dir",
        path_str(&out.join("recording")),
    );
    if config.vehicle == Vehicle::Drone {
        set(
            &mut robot_cfg,
            "autopilot",
            "flavor",
            config.autopilot.clone(),
        );
        set(
            &mut robot_cfg,
            "autopilot",
            "url",
            format!("udpin:127.0.0.1:{mavlink_port}"),
        );
    }
    let robot_cfg_path = out.join("onboard.toml");
    write(
        &robot_cfg_path,
        &toml::to_string(&robot_cfg).unwrap_or_default(),
    )?;
    let mut onboard = {
        let mut c = Command::new(&onboard_bin);
        c.arg("run")
            .arg("--config")
            .arg(&robot_cfg_path)
            // the simulator's /clock is the robot's clock (ROS's use_sim_time)
            .arg("--sim-time")
            .env("GTA_ROBOT_TOKEN", &robot_token);
        if config.lockstep {
            c.args(["--lockstep", &control_addr]);
        }
        Proc::spawn("gta-onboard", c, &out.join("onboard.log"))?
    };

    let api = Client::new(operator_addr, operator_token, Duration::from_secs(10));
    let check_all = |procs: &mut [&mut Proc]| -> Result<(), MissionError> {
        for p in procs.iter_mut() {
            p.check()?;
        }
        Ok(())
    };

    // Wait for the robot to connect and its map to arrive.
    let mut waited = Duration::ZERO;
    loop {
        check_all(&mut [&mut offboard, &mut sim, &mut onboard])?;
        if interrupted() {
            return Err(MissionError::Interrupted);
        }
        let r = api.get("/api/robots")?;
        let connected = r.json().ok().is_some_and(|v| {
            v["robots"].as_array().is_some_and(|rs| {
                rs.iter().any(|x| {
                    x["robot_id"] == robot
                        && x["connected"] == true
                        && x["map_version"].as_u64().unwrap_or(0) > 0
                })
            })
        });
        if connected {
            break;
        }
        if waited > STARTUP {
            return Err(MissionError::Setup(format!(
                "{robot} did not connect with a map within {STARTUP:?}; see {}",
                onboard.log().display()
            )));
        }
        thread::sleep(POLL);
        waited += POLL;
    }
    progress(Progress::Note(format!("{robot} connected; map mirrored")));

    // The episode.
    let mut body = json!({ "instruction": instruction });
    if config.brain == Brain::Oracle {
        body["oracle"] = json!({ "reference_path": reference_robot, "goal": goal_robot });
    }
    if config.lockstep {
        progress(Progress::Note(
            "time: lockstep: the robot steps the world, which stands still while the brain thinks"
                .into(),
        ));
    } else if config.realtime_reasoning {
        progress(Progress::Note(
            "time: the world runs on while the brain thinks (--realtime-reasoning)".into(),
        ));
    } else {
        // the server holds the world still while the brain thinks
        body["sim_control"] = json!(control_addr);
        progress(Progress::Note(
            "time: the world is paused while the brain thinks (--realtime-reasoning: it runs on)"
                .into(),
        ));
    }
    if config.operator_only {
        let path = out.join("oracle.json");
        write(&path, &body["oracle"].to_string())?;
        progress(Progress::Note(format!(
            "operator console: http://{operator_addr}/ (waiting for an episode; oracle block in {})",
            path.display()
        )));
    } else {
        let r = api.post(&format!("/api/robots/{robot}/episode"), &body)?;
        if r.status != 200 {
            return Err(MissionError::Api(format!(
                "starting the episode: {} {}",
                r.status,
                r.text()
            )));
        }
        let started = r.json().unwrap_or(Value::Null);
        progress(Progress::Note(format!(
            "episode {} started with brain {}: {instruction:?}",
            config.episode_id, started["brain"]
        )));
    }

    let mut reported = 0usize;
    let mut seen_alerts = 0usize;
    // The server ends the episode at its time budget between steps; should a step hang, the
    // runner stops it a little after that, and gives up waiting a little later still.
    let mut polled = Duration::ZERO;
    let budget = Duration::from_secs_f64(config.max_time_s.max(1.0));
    let mut stop_sent = false;
    let mut cut_done = false;
    let mut cut_over_noted = false;
    let episode_json = loop {
        check_all(&mut [&mut offboard, &mut sim, &mut onboard])?;
        if interrupted() {
            let _ = api.post(&format!("/api/robots/{robot}/episode/stop"), &json!({}));
            return Err(MissionError::Interrupted);
        }
        let r = api.get(&format!("/api/robots/{robot}/episode"))?;
        let ep = r
            .json()
            .map_err(|e| MissionError::Api(format!("GET episode: {e}: {}", r.text())))?;
        let steps = ep["steps"].as_array().cloned().unwrap_or_default();
        let state = api
            .get(&format!("/api/robots/{robot}/state"))
            .ok()
            .and_then(|r| r.json().ok())
            .unwrap_or(Value::Null);
        while reported < steps.len() {
            let s = &steps[reported];
            // a step is shown once its outcome is known (not while thinking or moving)
            let pending = matches!(s["outcome"].as_str(), None | Some("thinking" | "running"));
            if pending && !is_terminal(&ep["status"]) {
                break;
            }
            let to_goal_m = state["pose"]["x_m"]
                .as_f64()
                .zip(state["pose"]["y_m"].as_f64())
                .map(|(x, y)| ((x - goal_robot[0]).powi(2) + (y - goal_robot[1]).powi(2)).sqrt());
            let alerts: Vec<String> = state["alerts"]
                .as_array()
                .map(|a| {
                    a.iter()
                        .skip(seen_alerts)
                        .map(|x| format!("{}: {}", x["kind"], x["text"]))
                        .collect()
                })
                .unwrap_or_default();
            seen_alerts = state["alerts"].as_array().map_or(seen_alerts, Vec::len);
            progress(Progress::Step {
                step: reported as u64 + 1,
                action: s["action"].as_str().unwrap_or("?").to_owned(),
                outcome: s["outcome"].as_str().unwrap_or("-").to_owned(),
                to_goal_m,
                alerts,
            });
            reported += 1;
        }
        if let (Some(cut), Some(relay)) = (config.link_cut, &relay)
            && !cut_done
            && steps.iter().any(|s| {
                s["step"].as_u64() >= Some(cut.at_step) && s["outcome"].as_str() == Some("running")
            })
        {
            relay.cut(cut.duration);
            cut_done = true;
            progress(Progress::Note(format!(
                "link cut for {:.1} s during step {} (fault injection)",
                cut.duration.as_secs_f64(),
                cut.at_step
            )));
        }
        if let Some(relay) = &relay
            && cut_done
            && !relay.is_cut()
            && !cut_over_noted
        {
            cut_over_noted = true;
            progress(Progress::Note(
                "link cut over: connections go through again".into(),
            ));
        }
        if is_terminal(&ep["status"]) {
            break ep;
        }
        if polled > budget + Duration::from_secs(30) && !stop_sent {
            progress(Progress::Note(format!(
                "the episode ran past its time budget ({budget:?}); stopping it"
            )));
            let _ = api.post(&format!("/api/robots/{robot}/episode/stop"), &json!({}));
            stop_sent = true;
        }
        if polled > budget + Duration::from_mins(1) {
            let mut ep = ep;
            ep["status"] = json!("aborted");
            ep["reason"] = json!("the episode did not end after its time budget and a stop");
            break ep;
        }
        thread::sleep(POLL);
        polled += POLL;
    };
    // The images each step showed the brain, for the transcript (before the server goes).
    let images_dir = out.join("images");
    std::fs::create_dir_all(&images_dir).map_err(io_err(&images_dir))?;
    for s in episode_json["steps"].as_array().into_iter().flatten() {
        let n = s["step"].as_u64().unwrap_or(0);
        let labels: Vec<String> = s["exchanges"]
            .as_array()
            .into_iter()
            .flatten()
            .flat_map(|x| x["images"].as_array().cloned().unwrap_or_default())
            .filter_map(|l| l.as_str().map(|l| l.replace(' ', "_")))
            .collect();
        for label in labels {
            let file = images_dir.join(format!("step{n}_{label}.png"));
            if file.exists() {
                continue;
            }
            if let Ok(r) = api.get(&format!(
                "/api/robots/{robot}/episode/steps/{n}/{label}.png"
            )) && r.status == 200
            {
                write_bytes(&file, &r.body)?;
            }
        }
    }
    // The trajectory picture: the server's final map with the path, the reference and the goal
    // (robot frame, as the server sees the world).
    let picture = out.join("trajectory.png");
    let has_picture = match api.post(
        &format!("/api/robots/{robot}/episode/trajectory.png"),
        &json!({ "reference_path": reference_robot, "goal": goal_robot, "success_radius_m": crate::metrics::SUCCESS_DISTANCE_M }),
    ) {
        Ok(r) if r.status == 200 => {
            write_bytes(&picture, &r.body)?;
            true
        }
        Ok(r) => {
            progress(Progress::Note(format!(
                "no trajectory picture: the server answered {}: {}",
                r.status,
                r.text()
            )));
            false
        }
        Err(e) => {
            progress(Progress::Note(format!("no trajectory picture: {e}")));
            false
        }
    };
    let ep_path = out.join("episode.json");
    write(
        &ep_path,
        &serde_json::to_string_pretty(&episode_json).unwrap_or_default(),
    )?;

    let link = link_record(&api, robot, config.link_cut, cut_done, relay.as_ref());
    if let Some(cut) = config.link_cut
        && !cut_done
    {
        progress(Progress::Note(format!(
            "the link cut planned for step {} never happened: the episode ended first",
            cut.at_step
        )));
    }

    // Stop the robot first (it lands or stops), then the world (which writes the true
    // trajectory), score it, give the server the scores for its episode history, then stop it.
    onboard.stop(GRACE);
    sim.stop(GRACE);

    let status = episode_json["status"].as_str().unwrap_or("?").to_owned();
    let metrics = score(config, &episode, &out, status == "stopped")?;
    attach_metrics(&api, &episode_json, &metrics, progress);
    if config.operator_only {
        // The operator looks at the scored episode on the console's past-episodes page.
        progress(Progress::Note(format!(
            "episode scored: SR {}, SPL {:.2}, NE {:.2} m; the console stays up at \
             http://{operator_addr}/ until Ctrl-C",
            metrics.success, metrics.spl, metrics.distance_to_goal
        )));
        while !interrupted() {
            if let Err(e) = offboard.check() {
                progress(Progress::Note(format!("the console went away: {e}")));
                break;
            }
            thread::sleep(POLL);
        }
    }
    offboard.stop(GRACE);
    write(
        &out.join("metrics.json"),
        &serde_json::to_string_pretty(&json!({
            "episode_id": config.episode_id,
            "scene_id": episode.scene_id,
            "vehicle": config.vehicle.name(),
            "brain": episode_json["brain"],
            "status": status,
            "reason": episode_json["reason"],
            "steps": episode_json["steps"].as_array().map_or(0, Vec::len),
            "usage": episode_json["usage"],
            "cost_usd": episode_json["cost_usd"],
            "link": link,
            "time": {
                "lockstep": config.lockstep,
                "realtime_reasoning": config.realtime_reasoning,
            },
            "metrics": metrics,
        }))
        .unwrap_or_default(),
    )?;
    write(
        &out.join("transcript.html"),
        &transcript(&episode_json, &instruction, has_picture),
    )?;
    let step_s = |key: &str| -> f64 {
        episode_json["steps"].as_array().map_or(0.0, |steps| {
            steps.iter().filter_map(|st| st[key].as_f64()).sum::<f64>() * 1e-3
        })
    };
    Ok(MissionResult {
        status,
        reason: episode_json["reason"].as_str().map(str::to_owned),
        steps: episode_json["steps"].as_array().map_or(0, Vec::len),
        metrics,
        brain_s: step_s("brain_ms"),
        overhead_s: step_s("overhead_ms"),
        out_dir: out,
    })
}

/// The vehicle's pose as the simulator's control port reports it.
#[derive(Debug, Clone, Copy)]
struct SimPose {
    position: [f64; 3],
    yaw_rad: f64,
}

/// Asks the control port for the status (the vehicle's pose, without moving anything).
fn control_status(addr: &str) -> Result<SimPose, MissionError> {
    use std::io::{BufRead as _, Write as _};
    let bad =
        |why: String| MissionError::Setup(format!("the simulator's control port {addr}: {why}"));
    let stream = std::net::TcpStream::connect(addr).map_err(|e| bad(e.to_string()))?;
    stream
        .set_read_timeout(Some(Duration::from_secs(10)))
        .map_err(|e| bad(e.to_string()))?;
    (&stream)
        .write_all(b"status\n")
        .map_err(|e| bad(e.to_string()))?;
    let mut line = String::new();
    std::io::BufReader::new(&stream)
        .read_line(&mut line)
        .map_err(|e| bad(e.to_string()))?;
    let v: Value = serde_json::from_str(&line).map_err(|e| bad(format!("{e}: {line:?}")))?;
    let p = v["position"]
        .as_array()
        .filter(|p| p.len() == 3)
        .ok_or_else(|| bad(format!("no position in {line:?}")))?;
    let c = |i: usize| p[i].as_f64().unwrap_or(f64::NAN);
    Ok(SimPose {
        position: [c(0), c(1), c(2)],
        yaw_rad: v["yaw_rad"].as_f64().unwrap_or(0.0),
    })
}

/// The simulator's world → the robot's world (see where it is used).
#[derive(Debug, Clone, Copy)]
struct RobotFrame {
    origin: [f64; 3],
    yaw_rad: f64,
}

impl RobotFrame {
    fn new(vehicle: Vehicle, start: [f64; 3], start_yaw_rad: f64) -> Self {
        Self {
            origin: start,
            // MAVLink's local frame keeps north along the world's x; odom turns with the rover.
            yaw_rad: match vehicle {
                Vehicle::Drone => 0.0,
                Vehicle::Rover => start_yaw_rad,
            },
        }
    }

    fn point(&self, p: [f64; 3]) -> [f64; 3] {
        let (dx, dy) = (p[0] - self.origin[0], p[1] - self.origin[1]);
        let (s, c) = self.yaw_rad.sin_cos();
        [c * dx + s * dy, -s * dx + c * dy, p[2] - self.origin[2]]
    }
}

/// The link's record for `metrics.json`: the robot's reconnects and the mirror's resyncs as
/// the server saw them at the end, whether the mirror's map hash equals the robot's (waited
/// for up to 5 s: the last deltas may be in flight), and the cut, if one was planned.
fn link_record(
    api: &Client,
    robot: &str,
    cut: Option<LinkCut>,
    cut_happened: bool,
    relay: Option<&Relay>,
) -> Value {
    let mut state = Value::Null;
    for _ in 0..20 {
        state = api
            .get(&format!("/api/robots/{robot}/state"))
            .ok()
            .and_then(|r| r.json().ok())
            .unwrap_or(Value::Null);
        if state["map"]["hash_matches"] == true {
            break;
        }
        thread::sleep(POLL);
    }
    json!({
        "connected": state["link"]["connected"],
        "reconnects": state["link"]["reconnects"],
        "resyncs": state["map"]["resyncs"],
        "hash_matches": state["map"]["hash_matches"],
        "cut": cut.map(|c| {
            let stats = relay.map(Relay::stats).unwrap_or_default();
            json!({
                "at_step": c.at_step,
                "seconds": c.duration.as_secs_f64(),
                "happened": cut_happened,
                "connections_cut": stats.cut,
                "connections_refused": stats.refused,
            })
        }),
    })
}

fn is_terminal(status: &Value) -> bool {
    matches!(
        status.as_str(),
        Some("stopped" | "failed" | "aborted" | "limit_reached")
    )
}

/// Attaches the episode's scores to the server's record of it (`PUT /api/episodes/{id}/metrics`,
/// shown on the console's past-episodes page); a refusal is only noted, the run folder has them.
fn attach_metrics(
    api: &Client,
    episode_json: &Value,
    metrics: &EpisodeMetrics,
    progress: &mut dyn FnMut(Progress),
) {
    let Some(id) = episode_json["episode_id"].as_u64() else {
        progress(Progress::Note(
            "the server's episode has no id: its metrics stay in the run folder".to_owned(),
        ));
        return;
    };
    let body = match serde_json::to_value(metrics) {
        Ok(b) => b,
        Err(e) => {
            progress(Progress::Note(format!("metrics not attached: {e}")));
            return;
        }
    };
    match api.request("PUT", &format!("/api/episodes/{id}/metrics"), Some(&body)) {
        Ok(r) if r.status == 200 => {}
        Ok(r) => progress(Progress::Note(format!(
            "metrics not attached to the server's episode {id}: it answered {}: {}",
            r.status,
            r.text()
        ))),
        Err(e) => progress(Progress::Note(format!(
            "metrics not attached to the server's episode {id}: {e}"
        ))),
    }
}

/// Scores the true trajectory the simulator reported. The drone's positions are taken on the
/// floor plane of its start (its take-off and landing are not path).
fn score(
    config: &MissionConfig,
    episode: &Episode,
    out: &Path,
    stop_called: bool,
) -> Result<EpisodeMetrics, MissionError> {
    let path = out.join("sim-report.json");
    let text = std::fs::read_to_string(&path).map_err(io_err(&path))?;
    let report: Value = serde_json::from_str(&text)
        .map_err(|e| MissionError::Setup(format!("{}: {e}", path.display())))?;
    let (start, _) = episode.start_world();
    let positions: Vec<[f64; 3]> = report["trajectory"]
        .as_array()
        .map(|t| {
            t.iter()
                .filter_map(|s| {
                    let p = s["position"].as_array()?;
                    let (x, y, z) = (
                        p.first()?.as_f64()?,
                        p.get(1)?.as_f64()?,
                        p.get(2)?.as_f64()?,
                    );
                    let z = if config.vehicle == Vehicle::Drone {
                        start[2]
                    } else {
                        z
                    };
                    Some(world_to_habitat([x, y, z]))
                })
                .collect()
        })
        .unwrap_or_default();
    // VLN-CE agents move in 0.25 m steps; the 10 Hz samples are resampled at that spacing so
    // nDTW compares like with like (the dense reference has the same spacing).
    let positions = resample(&positions, GT_STEP_M);
    let id = episode.episode_id.to_string();
    let spec = EpisodeSpec::from_episode(episode)
        .map_err(|e| MissionError::Setup(format!("episode {id}: {e}")))?;
    let mut gt = GroundTruthFile::new();
    gt.insert(id.clone(), spec.ground_truth());
    let mut trajectories = TrajectoryFile::new();
    trajectories.insert(
        id.clone(),
        Trajectory {
            positions,
            stop_called,
        },
    );
    let file = EpisodeFile {
        episodes: vec![episode.clone()],
        extra: BTreeMap::new(),
    };
    let report = eval::evaluate(
        &file,
        Some(&gt),
        &trajectories,
        DistanceMode::Geodesic,
        Some(config.vehicle),
    )?;
    report
        .episodes
        .into_iter()
        .next()
        .map(|e| e.metrics)
        .ok_or_else(|| MissionError::Setup(format!("episode {id} was not scored")))
}

/// The first point, then each point at least `step_m` from the last one kept, and the last.
fn resample(points: &[[f64; 3]], step_m: f64) -> Vec<[f64; 3]> {
    let mut out: Vec<[f64; 3]> = Vec::new();
    for &p in points {
        match out.last() {
            Some(&q) if crate::metrics::distance(p, q) < step_m => {}
            _ => out.push(p),
        }
    }
    if let (Some(&last), Some(&kept)) = (points.last(), out.last())
        && last != kept
    {
        out.push(last);
    }
    out
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// A readable page of every prompt and answer of the episode.
fn transcript(ep: &Value, instruction: &str, has_picture: bool) -> String {
    let mut h = String::from(
        "<!doctype html><meta charset=utf-8><title>gta episode transcript</title>\
         <style>body{font:14px sans-serif;max-width:60em;margin:2em auto}\
         pre{white-space:pre-wrap;background:#f4f4f4;padding:.6em}\
         .reply{background:#eef6ee}.err{color:#a00}</style>",
    );
    let _ = write!(
        h,
        "<h1>{}</h1><p>brain {} · status {} · {} steps</p>",
        escape(instruction),
        escape(&ep["brain"].to_string()),
        escape(ep["status"].as_str().unwrap_or("?")),
        ep["steps"].as_array().map_or(0, Vec::len)
    );
    if has_picture {
        h.push_str(
            "<p><img src=\"trajectory.png\" alt=\"trajectory: travelled (yellow), reference \
             (green), goal with its success radius\" style=\"max-width:100%\"></p>",
        );
    }
    let exchanges = |h: &mut String, xs: &Value| {
        for x in xs.as_array().into_iter().flatten() {
            let _ = write!(
                h,
                "<h3>{} · {} · {} ms</h3><p>images: {}</p><pre>{}</pre><pre class=reply>{}</pre>",
                escape(x["purpose"].as_str().unwrap_or("")),
                escape(x["model"].as_str().unwrap_or("")),
                x["latency_ms"],
                escape(&x["images"].to_string()),
                escape(x["prompt"].as_str().unwrap_or("")),
                escape(x["reply"].as_str().unwrap_or("")),
            );
            if let Some(e) = x["error"].as_str() {
                let _ = write!(h, "<p class=err>{}</p>", escape(e));
            }
        }
    };
    h.push_str("<h2>Checklist</h2>");
    exchanges(&mut h, &ep["checklist_exchanges"]);
    for s in ep["steps"].as_array().into_iter().flatten() {
        let n = s["step"].as_u64().unwrap_or(0);
        let mut imgs = String::new();
        for x in s["exchanges"].as_array().into_iter().flatten().take(1) {
            for l in x["images"].as_array().into_iter().flatten() {
                if let Some(l) = l.as_str() {
                    let file = format!("images/step{n}_{}.png", l.replace(' ', "_"));
                    let _ = write!(
                        imgs,
                        "<figure style=display:inline-block><img src=\"{f}\" width=240>\
                         <figcaption>{c}</figcaption></figure>",
                        f = escape(&file),
                        c = escape(l)
                    );
                }
            }
        }
        h.push_str(&imgs);
        let _ = write!(
            h,
            "<h2>Step {} — {} → {}</h2><p>{}</p>",
            s["step"],
            escape(s["action"].as_str().unwrap_or("")),
            escape(s["outcome"].as_str().unwrap_or("")),
            escape(s["thought"].as_str().unwrap_or("")),
        );
        exchanges(&mut h, &s["exchanges"]);
    }
    h
}

/// The episode `gta-sim run` runs when none is named: the first of the first house.
pub const DEFAULT_EPISODE: u64 = 101;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_link_cut_is_step_colon_seconds_and_bad_ones_say_what_is_expected() {
        let c: LinkCut = "2:5".parse().expect("2:5");
        assert_eq!(c.at_step, 2);
        assert_eq!(c.duration, Duration::from_secs(5));
        let c: LinkCut = "3:0.5".parse().expect("3:0.5");
        assert_eq!(c.duration, Duration::from_millis(500));
        for bad in [
            "", "2", "2:", ":5", "x:5", "2:y", "0:5", "2:0", "2:-1", "2:inf", "2:601",
        ] {
            let e = bad.parse::<LinkCut>().expect_err(bad);
            assert!(
                e.contains("STEP:SECONDS") || e.contains("counts from 1"),
                "{bad}: {e}"
            );
        }
    }
}
