//! The offboard Link server as the software-in-the-loop tests and benches run it: in their own
//! process, on 127.0.0.1 at a free port, over TLS with fresh credentials, with a token for one
//! robot.

use std::net::SocketAddr;

use gta_offboard::link::{self, RunningServer, ServerConfig, ServerCredentials, TokenStore};

/// A running Link server and what a robot needs to reach it.
pub struct TestServer {
    /// The runtime it runs on (tests drive their waits with it).
    pub rt: tokio::runtime::Runtime,
    /// Its key and certificate (`creds.fingerprint` goes in the robot's config).
    pub creds: ServerCredentials,
    /// Its tokens (to start it again with the same ones).
    pub tokens: TokenStore,
    /// The robot's token (`GTA_ROBOT_TOKEN`).
    pub token: String,
    /// The server.
    pub server: RunningServer,
}

impl std::fmt::Debug for TestServer {
    // no key, no token
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TestServer")
            .field("addr", &self.server.addr)
            .field("fingerprint", &self.creds.fingerprint)
            .finish_non_exhaustive()
    }
}

impl TestServer {
    /// Starts one for `robot` with `configure` applied to its config (an uplink budget, say).
    pub fn start_with(
        robot: &str,
        configure: impl FnOnce(&mut ServerConfig),
    ) -> anyhow::Result<Self> {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()?;
        let creds = ServerCredentials::generate_localhost()?;
        let mut tokens = TokenStore::new();
        let token = tokens.issue(robot)?;
        let mut config = ServerConfig::new(tokens.clone());
        configure(&mut config);
        let server = rt.block_on(link::serve("127.0.0.1:0".parse()?, &creds, config))?;
        Ok(Self {
            rt,
            creds,
            tokens,
            token,
            server,
        })
    }

    /// Starts one for `robot` with the default config.
    pub fn start(robot: &str) -> anyhow::Result<Self> {
        Self::start_with(robot, |_| {})
    }

    /// Where it listens.
    pub fn addr(&self) -> SocketAddr {
        self.server.addr
    }

    /// Shuts it down and waits until it has.
    pub fn shutdown(self) -> anyhow::Result<()> {
        let Self { rt, server, .. } = self;
        rt.block_on(server.shutdown())?;
        Ok(())
    }
}
