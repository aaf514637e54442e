//! DESIGN §3: `gta-proto` has no async runtime. Its default dependency tree (normal edges, every
//! target platform) must not contain tokio, hyper, tower or any other runtime or transport;
//! only the `grpc` feature brings tonic's codegen.

use std::process::Command;

/// Crates that mean an async runtime or a network transport; `name` also bans `name-*`.
const BANNED: &[&str] = &[
    "tokio",
    "hyper",
    "tower",
    "h2",
    "axum",
    "mio",
    "tonic",
    "async-std",
    "smol",
];

/// Crate names in `cargo tree -p gta-proto -e normal` with the given extra arguments.
fn tree(extra: &[&str]) -> Vec<String> {
    let manifest = concat!(env!("CARGO_MANIFEST_DIR"), "/Cargo.toml");
    let out = Command::new(env!("CARGO"))
        .args([
            "tree",
            "--manifest-path",
            manifest,
            "-p",
            "gta-proto",
            "-e",
            "normal",
            "--target",
            "all",
            "--prefix",
            "none",
            "--offline",
            "--locked",
        ])
        .args(extra)
        .output()
        .expect("run cargo tree");
    assert!(
        out.status.success(),
        "cargo tree failed (it needs Cargo.lock and the crates fetched; run `cargo fetch`):\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout)
        .expect("cargo tree prints UTF-8")
        .lines()
        .filter_map(|line| line.split_whitespace().next())
        .map(str::to_owned)
        .collect()
}

fn banned(names: &[String]) -> Vec<&String> {
    names
        .iter()
        .filter(|name| {
            BANNED.iter().any(|b| {
                name.as_str() == *b
                    || name
                        .strip_prefix(b)
                        .is_some_and(|rest| rest.starts_with('-'))
            })
        })
        .collect()
}

#[test]
fn default_build_has_no_async_runtime() {
    let names = tree(&[]);
    // The tree really is gta-proto's (guards against an empty or unrelated listing).
    for expected in ["gta-proto", "prost", "nalgebra"] {
        assert!(
            names.iter().any(|n| n == expected),
            "{expected} missing from the tree: {names:?}"
        );
    }
    let found = banned(&names);
    assert!(
        found.is_empty(),
        "gta-proto's default dependencies pull in {found:?}"
    );
}

#[test]
fn grpc_feature_brings_tonic() {
    let names = tree(&["--features", "grpc"]);
    assert!(
        names.iter().any(|n| n == "tonic"),
        "the grpc feature should depend on tonic: {names:?}"
    );
    // And the check above would see it: tonic brings tokio (its `sync` types, no runtime).
    assert!(
        banned(&names).iter().any(|n| n.as_str() == "tokio"),
        "expected tokio under the grpc feature: {names:?}"
    );
}
