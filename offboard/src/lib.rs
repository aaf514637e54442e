//! The reasoning server of gta (runs on a workstation).
//!
//! It mirrors each robot's map from the deltas of [`gta_proto`], renders what the multimodal model
//! sees, builds the prompts, calls the model and turns its answer into a validated waypoint.
//! It depends on `gta-proto` only and never on `gta-onboard`.
//!
//! The server (`gta-offboard serve`, `src/main.rs`):
//! - [`link`]: the robots' gRPC/TLS `Link` service, one [`link::Mirror`] per robot.
//! - [`episode`]: the episode loop per robot (checklist, steps, retries, `GoTo`/`Hold`).
//! - [`operator`]: the token-protected operator HTTP API on 127.0.0.1.
//! - [`config`]: the server's TOML configuration and credentials folder.
//! - [`sim_pause`]: holding a simulated world still while the brain thinks (evaluation).
//!
//! The reasoning interface, as a library:
//! - [`brain`]: the chat-completion interface every model (and the oracle, and replay) answers
//!   through.
//! - [`answer`]: parsing the model's replies, with errors meant to be sent back to it.
//! - [`columns`]: the map seen from above (surface height and ground class per voxel column).
//! - [`counterfactual`]: candidate moves decoded, rolled out and described for the second turn.
//! - [`decode`]: a move `(view, u, v)` to a validated waypoint (ray cast, snap, `d_max`, A*).
//! - [`nav`]: the traversability grid, A* with clearance, counterfactual rollouts.
//! - [`prompt`]: the versioned prompt templates (`prompts/`) and what fills them.
//! - [`raster`]: RGB8 images, drawing, the built-in digit font, PNG.
//! - [`render`]: the bird's-eye view with its grid and overlays, imagined views by ray casting.
//! - [`step`]: one step end to end: world → images + prompt inputs, move → waypoint.
//! - [`synth`]: synthetic rooms written straight into a map, for tests and benches.
//! - [`views`]: the four ego views of a step (the paper's selection rule) and their grid overlay.

pub mod answer;
pub mod brain;
pub mod columns;
pub mod config;
pub mod console;
pub mod counterfactual;
pub mod decode;
pub mod episode;
pub mod link;
pub mod nav;
pub mod operator;
pub mod prompt;
pub mod raster;
pub mod render;
pub mod sim_pause;
pub mod step;
pub mod synth;
pub mod views;
