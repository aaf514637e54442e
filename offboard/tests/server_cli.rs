//! The server's configuration and the `gta-offboard` binary: the shipped `config/sim.toml`
//! parses, bad configs fail with the setting named, and `init` → `robots` → `serve` (real
//! process, ports picked by the OS, the operator API answering, SIGTERM ending it cleanly).

use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use gta_offboard::config::{BrainKind, Config, ConfigError, Counterfactual};
use gta_offboard::link::ServerCredentials;

const BIN: &str = env!("CARGO_BIN_EXE_gta-offboard");

fn sim_toml() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("config/sim.toml")
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gta-offboard-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

#[test]
fn the_shipped_sim_config_parses() {
    let c = Config::load(&sim_toml()).expect("config/sim.toml");
    assert_eq!(c.brain.kind, BrainKind::Oracle);
    assert_eq!(c.step.history_window, 5);
    assert_eq!(c.step.retries, 2);
    assert_eq!(c.step.counterfactual, Counterfactual::Off);
    assert!(c.operator.listen.ip().is_loopback());
    assert_eq!(c.operator.token_env, "GTA_OPERATOR_TOKEN");
    // Relative to the config file.
    assert_eq!(
        c.link.credentials_dir,
        sim_toml().parent().expect("dir").join("credentials")
    );
}

fn parse(text: &str) -> Result<Config, ConfigError> {
    Config::parse(text, "test.toml", Path::new("/base"))
}

const MINIMAL: &str = r#"
[link]
listen = "127.0.0.1:0"
credentials_dir = "creds"
[operator]
listen = "127.0.0.1:0"
[brain]
kind = "oracle"
"#;

#[test]
fn config_errors_name_the_setting() {
    let c = parse(MINIMAL).expect("minimal config");
    assert_eq!(c.link.credentials_dir, Path::new("/base/creds"));
    assert_eq!(c.episode.max_steps, 60, "defaults fill the rest");
    assert_eq!(c.brain.oracle.stop_radius_m, 1.0);

    let e = parse(&format!("{MINIMAL}\n[step]\nretrys = 3\n")).unwrap_err();
    assert!(matches!(e, ConfigError::Parse { .. }), "{e}");
    assert!(e.to_string().contains("retrys"), "{e}");
    let e = parse(&MINIMAL.replace(
        "[operator]\nlisten = \"127.0.0.1:0\"",
        "[operator]\nlisten = \"0.0.0.0:8640\"",
    ))
    .unwrap_err();
    assert!(e.to_string().contains("operator.listen"), "{e}");
    let e = parse(&MINIMAL.replace("kind = \"oracle\"", "kind = \"openai\"")).unwrap_err();
    assert!(e.to_string().contains("brain.openai"), "{e}");
    let e = parse(&MINIMAL.replace("kind = \"oracle\"", "kind = \"gpt\"")).unwrap_err();
    assert!(e.to_string().contains("gpt"), "{e}");
    let e = parse(&format!(
        "{MINIMAL}\n[step]\ncounterfactual = \"text\"\nk = 0\n"
    ))
    .unwrap_err();
    assert!(e.to_string().contains("step.k"), "{e}");
    let e = parse(&format!("{MINIMAL}\n[episode]\nmax_time_s = -1.0\n")).unwrap_err();
    assert!(e.to_string().contains("episode.max_time_s"), "{e}");
    // openai keeps its table for the client's own config type.
    let c = parse(&format!(
        "{}\n[brain.openai]\npreset = \"vllm\"\n",
        MINIMAL.replace("kind = \"oracle\"", "kind = \"openai\"")
    ))
    .expect("openai table");
    assert!(c.brain.openai.is_some());
}

fn run(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(BIN)
        .args(args)
        .output()
        .expect("run gta-offboard");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[cfg(unix)]
fn mode(p: &Path) -> u32 {
    use std::os::unix::fs::PermissionsExt as _;
    std::fs::metadata(p).expect("metadata").permissions().mode() & 0o777
}

fn get(addr: &str, path: &str, token: &str) -> (u16, String) {
    let mut s = std::net::TcpStream::connect(addr).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(10)))
        .expect("timeout");
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nAuthorization: Bearer {token}\r\nConnection: close\r\n\r\n"
    )
    .expect("write");
    let mut out = String::new();
    s.read_to_string(&mut out).expect("read");
    let status = out
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .expect("status");
    (status, out)
}

#[test]
fn init_robots_and_serve_as_a_process() {
    let dir = temp_dir("cli");
    let creds = dir.join("creds");
    let creds_s = creds.to_str().expect("utf-8 path");
    let (ok, stdout, stderr) = run(&[
        "init", "--dir", creds_s, "--robot", "sim1", "--robot", "sim2",
    ]);
    assert!(ok, "{stderr}");
    let identity = ServerCredentials::read_from(&creds).expect("identity written");
    assert!(stdout.contains(&identity.fingerprint), "{stdout}");
    assert!(
        stdout.contains("token_env = \"GTA_ROBOT_TOKEN\""),
        "{stdout}"
    );
    for r in ["sim1", "sim2"] {
        let f = creds.join("robots").join(format!("{r}.token"));
        let token = std::fs::read_to_string(&f).expect("token file");
        assert!(
            !stdout.contains(token.trim()) && !stderr.contains(token.trim()),
            "a token was printed"
        );
        #[cfg(unix)]
        assert_eq!(mode(&f), 0o600);
    }
    #[cfg(unix)]
    assert_eq!(mode(&creds.join("server.key")), 0o600);
    // init again keeps the identity and the tokens.
    let (ok, _, _) = run(&["init", "--dir", creds_s, "--robot", "sim1"]);
    assert!(ok);
    assert_eq!(
        ServerCredentials::read_from(&creds)
            .expect("identity")
            .fingerprint,
        identity.fingerprint
    );
    let (ok, list, _) = run(&["robots", "list", "--dir", creds_s]);
    assert!(ok);
    assert_eq!(list, "sim1\nsim2\n");
    assert!(run(&["robots", "remove", "--dir", creds_s, "sim2"]).0);
    assert!(
        !run(&["robots", "remove", "--dir", creds_s, "sim2"]).0,
        "already gone"
    );
    assert!(run(&["robots", "add", "--dir", creds_s, "sim3"]).0);
    assert!(!run(&["robots", "add", "--dir", creds_s, "bad/id"]).0);
    let (_, list, _) = run(&["robots", "list", "--dir", creds_s]);
    assert_eq!(list, "sim1\nsim3\n");

    // serve, from the shipped config with free ports and this credentials folder.
    let text = std::fs::read_to_string(sim_toml())
        .expect("sim.toml")
        .replace("127.0.0.1:50051", "127.0.0.1:0")
        .replace("127.0.0.1:8640", "127.0.0.1:0")
        .replace(
            "credentials_dir = \"credentials\"",
            &format!("credentials_dir = {creds_s:?}"),
        )
        .replace("GTA_OPERATOR_TOKEN", "GTA_TEST_OPERATOR_TOKEN_CLI");
    let config = dir.join("serve.toml");
    std::fs::write(&config, text).expect("write config");
    // Without its token variable it refuses to start, naming it.
    let (ok, _, stderr) = run(&["serve", "--config", config.to_str().expect("path")]);
    assert!(!ok);
    assert!(stderr.contains("GTA_TEST_OPERATOR_TOKEN_CLI"), "{stderr}");

    // The openai brain needs its key from the environment; replay needs its file.
    let openai = std::fs::read_to_string(&config)
        .expect("config")
        .replace(
            "kind = \"oracle\"",
            "kind = \"openai\"\n[brain.openai]\npreset = \"openai\"\nmodel = \"gpt-4o\"\napi_key_env = \"GTA_TEST_KEY_THAT_IS_NOT_SET_CLI\"",
        );
    let openai_config = dir.join("openai.toml");
    std::fs::write(&openai_config, openai).expect("write config");
    let out = Command::new(BIN)
        .args(["serve", "--config", openai_config.to_str().expect("path")])
        .env("GTA_TEST_OPERATOR_TOKEN_CLI", "t")
        .env_remove("GTA_MLLM_MODEL")
        .output()
        .expect("serve openai");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("GTA_TEST_KEY_THAT_IS_NOT_SET_CLI"), "{err}");
    let replay = std::fs::read_to_string(&config).expect("config").replace(
        "kind = \"oracle\"",
        "kind = \"replay\"\n[brain.replay]\nfile = \"missing.mcap\"",
    );
    let replay_config = dir.join("replay.toml");
    std::fs::write(&replay_config, replay).expect("write config");
    let out = Command::new(BIN)
        .args(["serve", "--config", replay_config.to_str().expect("path")])
        .env("GTA_TEST_OPERATOR_TOKEN_CLI", "t")
        .output()
        .expect("serve replay");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("missing.mcap"), "{err}");

    let mut child = Command::new(BIN)
        .args(["serve", "--config", config.to_str().expect("path")])
        .env("GTA_TEST_OPERATOR_TOKEN_CLI", "cli-operator-token")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn serve");
    let mut line = String::new();
    BufReader::new(child.stdout.take().expect("stdout"))
        .read_line(&mut line)
        .expect("the listening line");
    assert!(
        line.starts_with("gta-offboard listening link=127.0.0.1:"),
        "{line:?}"
    );
    assert!(
        line.contains(&format!("fingerprint={}", identity.fingerprint)),
        "{line}"
    );
    let op = line
        .split_whitespace()
        .find_map(|w| w.strip_prefix("operator="))
        .expect("operator address")
        .to_owned();
    let (st, body) = get(&op, "/api/robots", "cli-operator-token");
    assert_eq!(st, 200, "{body}");
    assert!(body.contains("{\"robots\":[]}"), "{body}");
    assert_eq!(get(&op, "/api/robots", "nope").0, 401);

    let pid = child.id().to_string();
    let killed = Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .expect("kill");
    assert!(killed.success());
    let mut status = None;
    for _ in 0..100 {
        if let Some(s) = child.try_wait().expect("wait") {
            status = Some(s);
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let Some(status) = status else {
        let _ = child.kill();
        panic!("gta-offboard serve did not stop within 5 s of SIGTERM");
    };
    let mut err = String::new();
    let _ = child
        .stderr
        .take()
        .expect("stderr")
        .read_to_string(&mut err);
    assert!(status.success(), "{status:?}: {err}");
    assert!(err.contains("oracle (privileged)"), "{err}");
    assert!(err.contains("shutting down"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
