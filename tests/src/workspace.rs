//! Where the workspace and its build outputs are, and the binaries the end-to-end tests run.
//!
//! The tests run the real `gta-sim`, `gta-onboard` and `gta-offboard` executables. They are
//! built here with the same cargo and target directory as the test itself (debug profile), once
//! per test process, so a test never runs a stale binary.

use std::path::PathBuf;
use std::process::Command;
use std::sync::{Mutex, PoisonError};

/// The workspace root.
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Cargo's target directory (`CARGO_TARGET_DIR`, else `target/` in the workspace).
pub fn target_dir() -> PathBuf {
    std::env::var_os("CARGO_TARGET_DIR").map_or_else(|| root().join("target"), PathBuf::from)
}

/// Where the debug build of binary `bin` is (built or not).
pub fn debug_path(bin: &str) -> PathBuf {
    target_dir().join("debug").join(bin)
}

/// Builds the packages' binaries (debug, the test's target directory) unless this process
/// already did; panics naming the cargo command when the build fails.
pub fn build(packages: &[&str]) {
    let mut args = vec!["build"];
    for p in packages {
        args.extend(["-p", p]);
    }
    cargo_once(&args);
}

/// Where the release build of binary `bin` is (built or not).
pub fn release_path(bin: &str) -> PathBuf {
    target_dir().join("release").join(bin)
}

/// Builds the packages' binaries in release (for the bench binaries that run them) unless this
/// process already did; panics naming the cargo command when the build fails.
pub fn build_release(packages: &[&str]) {
    let mut args = vec!["build", "--release"];
    for p in packages {
        args.extend(["-p", p]);
    }
    cargo_once(&args);
}

/// The debug binary `bin` of `package`, built first (once per process).
pub fn binary(package: &str, bin: &str) -> PathBuf {
    cargo_once(&["build", "-p", package, "--bin", bin]);
    let path = debug_path(bin);
    assert!(
        path.exists(),
        "`cargo build -p {package} --bin {bin}` made no {}; this test needs it",
        path.display()
    );
    path
}

/// Runs `cargo ARGS` unless this process already ran exactly that successfully.
fn cargo_once(args: &[&str]) {
    static DONE: Mutex<Vec<String>> = Mutex::new(Vec::new());
    let key = args.join(" ");
    let mut done = DONE.lock().unwrap_or_else(PoisonError::into_inner);
    if done.contains(&key) {
        return;
    }
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let status = Command::new(&cargo)
        .args(args)
        .current_dir(root())
        .env("CARGO_TARGET_DIR", target_dir())
        .status()
        .unwrap_or_else(|e| panic!("cannot run {cargo} {key}: {e}"));
    assert!(
        status.success(),
        "`cargo {key}` exited with {status}; this test needs what it builds"
    );
    done.push(key);
}
