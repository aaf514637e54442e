//! `gta-offboard`: the reasoning server.
//!
//! - `gta-offboard serve --config FILE`: the robots' gRPC/TLS link, one episode loop per robot,
//!   and the operator HTTP API on 127.0.0.1. Prints one line on stdout once listening:
//!   `gta-offboard listening link=ADDR operator=ADDR fingerprint=SHA256` (ports resolved, so a
//!   config with port 0 works); logs go to stderr. SIGINT/SIGTERM stop it cleanly.
//! - `gta-offboard init --dir DIR --robot ID...`: the server's TLS key and certificate and a
//!   token per robot (files mode 0600), and the `[server]` snippet each robot's config needs.
//! - `gta-offboard robots add|remove|list --dir DIR`: manage the accepted robots.
//!
//! Tokens and keys are never printed or logged: the snippet names the token file.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use gta_offboard::brain::openai::{OpenAiClient, OpenAiConfig};
use gta_offboard::brain::record::RecordingBrain;
use gta_offboard::brain::replay::ReplayBrain;
use gta_offboard::config::{self, BrainKind, Config};
use gta_offboard::episode::{BrainSource, EpisodeManager, EpisodeSettings};
use gta_offboard::link::{self, Event, ServerConfig, ServerCredentials, SystemClock};
use gta_offboard::operator;

#[derive(Debug, Parser)]
#[command(name = "gta-offboard", about = "The reasoning server of gta")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the server.
    Serve {
        /// The configuration (TOML).
        #[arg(long)]
        config: PathBuf,
    },
    /// Make the server's credentials and robot tokens.
    Init {
        /// The credentials folder.
        #[arg(long)]
        dir: PathBuf,
        /// A robot to accept (repeat for several).
        #[arg(long = "robot", required = true)]
        robots: Vec<String>,
        /// The address robots dial, for the printed snippet.
        #[arg(long, default_value = "127.0.0.1:50051")]
        address: String,
    },
    /// Manage the accepted robots.
    Robots {
        #[command(subcommand)]
        action: RobotsAction,
    },
}

#[derive(Debug, Subcommand)]
enum RobotsAction {
    /// Accept a robot (a fresh token).
    Add {
        /// The credentials folder.
        #[arg(long)]
        dir: PathBuf,
        /// The robot.
        id: String,
        /// The address robots dial, for the printed snippet.
        #[arg(long, default_value = "127.0.0.1:50051")]
        address: String,
    },
    /// Stop accepting a robot (its token is deleted).
    Remove {
        /// The credentials folder.
        #[arg(long)]
        dir: PathBuf,
        /// The robot.
        id: String,
    },
    /// List the accepted robots.
    List {
        /// The credentials folder.
        #[arg(long)]
        dir: PathBuf,
    },
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Serve { config } => {
            let runtime = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()
                .context("starting the tokio runtime")?;
            runtime.block_on(serve(&config))
        }
        Command::Init {
            dir,
            robots,
            address,
        } => init(&dir, &robots, &address),
        Command::Robots { action } => robots(action),
    }
}

#[allow(clippy::print_stdout)] // the CLI's output
fn snippet(dir: &Path, robot: &str, address: &str, fingerprint: &str) {
    let token_file = dir.join("robots").join(format!("{robot}.token"));
    println!(
        "# robot {robot}: the [server] section of its gta-onboard config\n[server]\naddress = \
         \"{address}\"\nfingerprint = \"{fingerprint}\"\ntoken_env = \"GTA_ROBOT_TOKEN\"\n# and \
         set GTA_ROBOT_TOKEN from {} (mode 0600; a secret: do not log it)\n",
        token_file.display()
    );
}

fn init(dir: &Path, robots: &[String], address: &str) -> Result<()> {
    for r in robots {
        config::check_robot_id(r)?;
    }
    let creds = config::init_credentials(dir)
        .with_context(|| format!("making credentials in {}", dir.display()))?;
    let existing = config::robot_ids(dir)?;
    for r in robots {
        if existing.contains(r) {
            eprintln!("gta-offboard: robot {r} already has a token; kept");
        } else {
            config::add_robot(dir, r)?;
        }
        snippet(dir, r, address, &creds.fingerprint);
    }
    Ok(())
}

#[allow(clippy::print_stdout)] // the CLI's output
fn robots(action: RobotsAction) -> Result<()> {
    match action {
        RobotsAction::Add { dir, id, address } => {
            let creds = ServerCredentials::read_from(&dir).with_context(|| {
                format!(
                    "no credentials in {} (run gta-offboard init)",
                    dir.display()
                )
            })?;
            if config::robot_ids(&dir)?.contains(&id) {
                bail!("robot {id} already has a token (remove it first to issue a new one)");
            }
            config::add_robot(&dir, &id)?;
            snippet(&dir, &id, &address, &creds.fingerprint);
        }
        RobotsAction::Remove { dir, id } => {
            if !config::remove_robot(&dir, &id)? {
                bail!("robot {id} has no token in {}", dir.display());
            }
            eprintln!(
                "gta-offboard: robot {id} removed (a running server keeps its session until restarted)"
            );
        }
        RobotsAction::List { dir } => {
            for id in config::robot_ids(&dir)? {
                println!("{id}");
            }
        }
    }
    Ok(())
}

#[allow(clippy::print_stdout)] // the one machine-readable line
fn announce(link: SocketAddr, op: SocketAddr, fingerprint: &str) {
    println!("gta-offboard listening link={link} operator={op} fingerprint={fingerprint}");
}

async fn serve(path: &Path) -> Result<()> {
    let config = Config::load(path)?;
    let dir = &config.link.credentials_dir;
    let creds = ServerCredentials::read_from(dir).with_context(|| {
        format!(
            "reading the server's TLS identity from {} (make it with gta-offboard init)",
            dir.display()
        )
    })?;
    let tokens = config::load_tokens(dir)?;
    if tokens.is_empty() {
        eprintln!(
            "gta-offboard: warning: no robot tokens in {}; no robot can connect (gta-offboard robots add)",
            dir.display()
        );
    }
    let op_token = config.operator.token()?;
    let clock = Arc::new(SystemClock::new());
    let mut recording: Option<Arc<RecordingBrain<OpenAiClient>>> = None;
    let brain = match config.brain.kind {
        BrainKind::Oracle => BrainSource::Oracle(config.brain.oracle),
        BrainKind::Openai => {
            let table = config
                .brain
                .openai
                .clone()
                .context("kind = \"openai\" needs [brain.openai]")?;
            let mut openai: OpenAiConfig = table
                .try_into()
                .map_err(|e| anyhow::anyhow!("[brain.openai]: {e}"))?;
            openai.apply_env_overrides(&|name| std::env::var(name).ok());
            let client = OpenAiClient::new(openai, clock.clone())?;
            if let Some(path) = &config.brain.record {
                let r = Arc::new(
                    RecordingBrain::create(client, path, clock.clone())
                        .with_context(|| format!("brain.record = {}", path.display()))?,
                );
                recording = Some(r.clone());
                BrainSource::Shared(r)
            } else {
                BrainSource::Shared(Arc::new(client))
            }
        }
        BrainKind::Replay => {
            let file = &config
                .brain
                .replay
                .as_ref()
                .context("kind = \"replay\" needs [brain.replay]")?
                .file;
            let replay = ReplayBrain::open(file)
                .with_context(|| format!("brain.replay.file = {}", file.display()))?;
            BrainSource::Shared(Arc::new(replay))
        }
    };
    let mut server_config = ServerConfig::new(tokens);
    server_config.uplink_budget_bytes_per_s = config.link.uplink_budget_bytes_per_s;
    server_config.clock = clock.clone();
    let server = link::serve(config.link.listen, &creds, server_config).await?;
    let hub = server.hub.clone();
    let manager = EpisodeManager::new(
        hub.clone(),
        clock,
        EpisodeSettings {
            step: config.step,
            limits: config.episode,
        },
        brain,
    );
    let op = operator::serve(
        config.operator.listen,
        manager.clone(),
        &op_token,
        Duration::from_secs_f64(config.step.ack_timeout_s),
    )
    .await
    .with_context(|| format!("operator API on {}", config.operator.listen))?;
    eprintln!(
        "gta-offboard: link on {} (TLS), operator API on http://{}, brain: {}{}",
        server.addr,
        op.addr,
        manager.brain_name(),
        if config.brain.kind == BrainKind::Oracle {
            " — simulation only, it reads the episode's reference path"
        } else {
            ""
        }
    );
    announce(server.addr, op.addr, &creds.fingerprint);
    // Link events to the log.
    let mut events = hub.subscribe();
    tokio::spawn(async move {
        loop {
            match events.recv().await {
                Ok(Event::Connected { robot_id }) => {
                    eprintln!("gta-offboard: robot {robot_id} connected");
                }
                Ok(Event::Disconnected { robot_id, reason }) => {
                    eprintln!("gta-offboard: robot {robot_id} disconnected: {reason}");
                }
                Ok(Event::ResyncRequested { robot_id, reason }) => {
                    eprintln!("gta-offboard: robot {robot_id}: resync requested ({reason:?})");
                }
                Ok(_) | Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {}
                Err(tokio::sync::broadcast::error::RecvError::Closed) => break,
            }
        }
    });
    shutdown_signal().await?;
    eprintln!("gta-offboard: shutting down");
    op.shutdown().await.context("operator API")?;
    server.shutdown().await.context("link server")?;
    if let Some(r) = recording {
        r.finish().context("finishing the model recording")?;
    }
    Ok(())
}

async fn shutdown_signal() -> Result<()> {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        let mut term = signal(SignalKind::terminate()).context("SIGTERM handler")?;
        let mut int = signal(SignalKind::interrupt()).context("SIGINT handler")?;
        tokio::select! {
            _ = term.recv() => {}
            _ = int.recv() => {}
        }
        Ok(())
    }
    #[cfg(not(unix))]
    {
        tokio::signal::ctrl_c().await.context("Ctrl-C handler")
    }
}
