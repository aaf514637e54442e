//! The operator web console end to end in a real browser (issue 7): runs the Node script
//! `tests/browser/console.test.mjs` (playwright-core driving headless Debian Chromium) against
//! `gta-sim run --operator-only` (drone, oracle brain): a wrong token is refused, log in, start
//! an episode from the instruction box, the BEV and the checklist update, E-STOP (confirmed)
//! stops the robot and an alert appears; the past-episodes page shows the episode with its
//! trajectory picture and, once `gta-sim run` scored it, its metrics; Ctrl-C ends the run with
//! 0. Screenshots go to `target/browser-artifacts/`.
//!
//! Needs `node`, `/usr/bin/chromium` and `npm ci --prefix tests/browser` (all installed by
//! `.ci/run`); without them it fails under `CI=true` and skips with a message elsewhere.

use std::path::Path;
use std::process::Command;

use gta_tests::workspace::{binary, root, target_dir};

/// What is missing for the browser test, if anything.
fn missing(browser_dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    if Command::new("node").arg("--version").output().is_err() {
        out.push("node (apt-get install nodejs)".to_owned());
    }
    if !Path::new("/usr/bin/chromium").exists() {
        out.push("/usr/bin/chromium (apt-get install chromium)".to_owned());
    }
    if !browser_dir
        .join("node_modules")
        .join("playwright-core")
        .exists()
    {
        out.push("playwright-core (npm ci --prefix tests/browser)".to_owned());
    }
    out
}

#[test]
fn the_console_drives_an_episode_and_estops_it_in_headless_chromium() {
    let browser_dir = root().join("tests").join("browser");
    let missing = missing(&browser_dir);
    if !missing.is_empty() {
        let text = format!("the browser test needs: {}", missing.join(", "));
        assert!(std::env::var("CI").as_deref() != Ok("true"), "{text}");
        eprintln!("SKIPPED (not in CI): {text}");
        return;
    }
    let sim = binary("gta-sim", "gta-sim");
    binary("gta-onboard", "gta-onboard");
    binary("gta-offboard", "gta-offboard");
    let out = Command::new("node")
        .arg(browser_dir.join("console.test.mjs"))
        .env("GTA_SIM", &sim)
        .env("GTA_BIN_DIR", target_dir().join("debug"))
        .env("GTA_ARTIFACTS", target_dir().join("browser-artifacts"))
        .output()
        .expect("running node");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        out.status.success(),
        "the browser test failed ({}):\n{text}",
        out.status
    );
    assert!(text.contains("PASS"), "{text}");
    println!("{text}");
}
