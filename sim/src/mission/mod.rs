//! `gta-sim run`: one closed-loop mission end to end, as separate processes over the real
//! transports on 127.0.0.1.
//!
//! The simulator (`gta-sim serve`, this binary), the robot's runtime (`gta-onboard run`) and
//! the reasoning server (`gta-offboard serve`) are started as children, each with its log in the
//! episode folder. Credentials are generated for the run (`gta-offboard init`); the robot pins
//! the server's certificate by the fingerprint the server prints. The drone talks MAVLink over
//! UDP to the simulated flight controller, the rover Nav2 over ROS 2 (loopback DDS); both get
//! their camera over ROS 2. Once the robot is connected and its map mirrored, the episode's
//! instruction is started through the operator API, and the run follows it until the brain
//! says stop, the step budget or the time budget ends, or a child fails.
//!
//! The episode folder: the children's logs and configs, the robot's MCAP recording, the
//! server's record of the model's requests, `episode.json` (every step as the server saw it),
//! `sim-report.json` (the true trajectory), `metrics.json` (DESIGN §6) and `transcript.html`.
//!
//! Time while the brain thinks: with `realtime_reasoning` off (the default) the server pauses
//! the simulator over its control port before each model request and resumes it after the
//! answer, so a slow model does not let the world move on; with it on, the robot holds in real
//! time, as on hardware. With `lockstep` the simulator starts paused and the robot
//! steps it (`gta-onboard run --lockstep`, [`crate::control`]): each tick it waits until it has
//! taken in what the steps produced (the flight controller's messages, or the rover's odometry,
//! servo state and Nav2 answers; the camera frame in its map) and the world stands still
//! whenever the robot has nothing to do, the brain thinking included. The same episode then
//! runs the same however loaded the machine is (measured: episode 101 twice, drone and rover,
//! 0.0 mm apart), and faster than real time where the machine allows.

pub mod eval;
pub mod http;
pub mod procs;
pub mod relay;
pub mod run;

pub use run::{
    Brain, DEFAULT_EPISODE, LinkCut, MissionConfig, MissionError, MissionResult, Progress, run,
};
