//! Links gta-sim's binaries and tests to `MuJoCo` with an `rpath`, so they run without
//! `LD_LIBRARY_PATH`.
//!
//! mujoco-rs finds the library through pkg-config; the repository's `.cargo/config.toml` points
//! `PKG_CONFIG` at `scripts/mujoco-pkg-config`, which fetches `libmujoco` from the `PyPI` wheel into
//! `target/mujoco/<version>/lib` on first use. mujoco-rs sets no `rpath`, and a dependency cannot
//! set one for us, so this script asks the same helper for the directory (fetching it if this
//! script happens to run first, or if the cache was deleted) and adds `-Wl,-rpath,<dir>`.
//! With `MUJOCO_DYNAMIC_LINK_DIR` set, that directory is used instead.

use std::env;
use std::path::PathBuf;
use std::process::{Command, ExitCode};

/// The `MuJoCo` version that mujoco-rs `=7.0.0` binds.
const MUJOCO_VERSION: &str = "3.17.0";

fn main() -> ExitCode {
    println!("cargo::rerun-if-changed=build.rs");
    println!("cargo::rerun-if-changed=scripts/mujoco-pkg-config");
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    println!("cargo::rerun-if-env-changed=GTA_MUJOCO_CACHE_DIR");

    let lib_dir = match env::var_os("MUJOCO_DYNAMIC_LINK_DIR") {
        Some(dir) => PathBuf::from(dir),
        None => match fetched_lib_dir() {
            Ok(dir) => dir,
            Err(message) => {
                eprintln!("{message}");
                return ExitCode::FAILURE;
            }
        },
    };
    println!(
        "cargo::rerun-if-changed={}",
        lib_dir.join("libmujoco.so").display()
    );
    println!("cargo::rustc-link-arg=-Wl,-rpath,{}", lib_dir.display());
    ExitCode::SUCCESS
}

/// Runs `scripts/mujoco-pkg-config --ensure VERSION` and returns the directory it prints.
fn fetched_lib_dir() -> Result<PathBuf, String> {
    let manifest_dir = env::var_os("CARGO_MANIFEST_DIR")
        .map(PathBuf::from)
        .ok_or("cargo did not set CARGO_MANIFEST_DIR")?;
    let script = manifest_dir.join("scripts").join("mujoco-pkg-config");
    let output = Command::new("bash")
        .arg(&script)
        .args(["--ensure", MUJOCO_VERSION])
        .output()
        .map_err(|err| format!("could not run {}: {err}", script.display()))?;
    if !output.status.success() {
        return Err(format!(
            "{} failed ({}):\n{}",
            script.display(),
            output.status,
            String::from_utf8_lossy(&output.stderr)
        ));
    }
    let dir = String::from_utf8_lossy(&output.stdout).trim().to_owned();
    if dir.is_empty() {
        return Err(format!("{} printed no directory", script.display()));
    }
    Ok(PathBuf::from(dir))
}
