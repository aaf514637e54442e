//! `gta-sim eval` end to end: episodes that cannot run are recorded as failed (not fatal),
//! `--resume` skips what results.jsonl has, an existing results file is not overwritten,
//! `--merge` combines shard folders; and one real mission (the three processes) writes its
//! result line, whatever the episode's outcome.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use serde_json::Value;

fn gta_sim(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_gta-sim"))
        .args(args)
        .output()
        .expect("gta-sim runs")
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("gta-sim-eval-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("a temporary directory");
    dir
}

fn path(p: &Path) -> &str {
    p.to_str().expect("temporary paths are UTF-8")
}

fn results(dir: &Path) -> Vec<Value> {
    std::fs::read_to_string(dir.join("results.jsonl"))
        .expect("results.jsonl")
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON line"))
        .collect()
}

fn ok(out: &Output) {
    assert!(
        out.status.success(),
        "gta-sim eval failed: {}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn failed_episodes_are_recorded_and_resume_skips_what_is_done() {
    let dir = temp_dir("resume");
    let (out, no_bins) = (dir.join("eval"), dir.join("no-bins"));
    std::fs::create_dir_all(&no_bins).unwrap();
    // Without gta-onboard and gta-offboard every mission fails at setup: two lines, no crash.
    let run = |extra: &[&str]| {
        let mut args = vec![
            "eval",
            "--out",
            path(&out),
            "--bin-dir",
            path(&no_bins),
            "--shard",
            "1/10",
        ];
        args.extend_from_slice(extra);
        gta_sim(&args)
    };
    let first = run(&["--max-episodes", "2"]);
    ok(&first);
    let lines = results(&out);
    // shard 1/10 of the benchmark (5 episodes a house, ids seed · 100 + k): its 2nd and 12th
    let ids: Vec<&str> = lines.iter().map(|l| l["id"].as_str().unwrap()).collect();
    assert_eq!(ids, ["101", "301"]);
    for l in &lines {
        assert_eq!(l["status"], "error");
        assert!(
            l["error"]
                .as_str()
                .unwrap()
                .contains("gta-onboard is missing"),
            "{l}"
        );
        assert!(l["metrics"].is_null());
        assert_eq!(
            l["folder"],
            format!("episodes/{}", l["id"].as_str().unwrap())
        );
    }
    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["failed"], 2);
    assert_eq!(summary["scored"], 0);
    assert!(
        std::fs::read_to_string(out.join("summary.md"))
            .unwrap()
            .contains("2 episodes, 0 scored, 2 failed to run (101, 301).")
    );
    assert!(out.join("report.html").is_file());

    // A second run into the same folder needs --resume ...
    let again = run(&["--max-episodes", "3"]);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("--resume"));
    assert_eq!(results(&out).len(), 2);
    // ... which runs only the episode not done yet.
    ok(&run(&["--max-episodes", "3", "--resume"]));
    let ids: Vec<String> = results(&out)
        .iter()
        .map(|l| l["id"].as_str().unwrap().to_owned())
        .collect();
    assert_eq!(ids, ["101", "301", "501"]);

    // --merge of this folder and a shard holding 501 again (now scored) and 131: one line each.
    let other = dir.join("other");
    std::fs::create_dir_all(&other).unwrap();
    let metrics = serde_json::json!({
        "distance_to_goal": 0.5, "success": 1.0, "oracle_success": 1.0, "spl": 0.9,
        "path_length": 6.0, "steps_taken": 40, "ndtw": 0.8, "ndtw_fastdtw": 0.8, "sdtw": 0.8,
        "sdtw_fastdtw": 0.8, "start_distance_to_goal": 5.4
    });
    let line = |id: &str, m: &Value| {
        serde_json::json!({"id": id, "group": "multi-room", "status": "stopped", "steps": 4,
            "metrics": m, "folder": format!("episodes/{id}"), "wall_s": 30.0})
        .to_string()
    };
    std::fs::write(
        other.join("results.jsonl"),
        format!("{}\n{}\n", line("501", &metrics), line("131", &metrics)),
    )
    .unwrap();
    let merged = dir.join("merged");
    let m = gta_sim(&[
        "eval",
        "--out",
        path(&merged),
        "--merge",
        path(&out),
        path(&other),
    ]);
    ok(&m);
    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(merged.join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary["episodes"], 4);
    assert_eq!(summary["scored"], 2);
    assert_eq!(summary["failed_ids"], serde_json::json!(["101", "301"]));
    assert_eq!(summary["overall"]["success"], 1.0);
    let md = String::from_utf8_lossy(&m.stdout);
    assert!(
        md.contains("| all | 2 | 0.50 | 100.0 | 100.0 | 90.0 | 80.0 | 6.00 |"),
        "{md}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn target_dir() -> PathBuf {
    std::env::var_os("CARGO_TARGET_DIR").map_or_else(|| root().join("target"), PathBuf::from)
}

/// Builds gta-onboard and gta-offboard (same target directory) once; returns their folder.
fn bin_dir() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let status = Command::new(&cargo)
            .args(["build", "-p", "gta-onboard", "--bin", "gta-onboard"])
            .args(["-p", "gta-offboard", "--bin", "gta-offboard"])
            .current_dir(root())
            .env("CARGO_TARGET_DIR", target_dir())
            .status()
            .unwrap_or_else(|e| panic!("cannot run {cargo}: {e}"));
        assert!(
            status.success(),
            "building gta-onboard and gta-offboard exited with {status}; this test needs them"
        );
        target_dir().join("debug")
    })
}

/// One real mission: the run completes and writes the episode's line (its status, whether or
/// not the episode succeeds) and its folder.
#[test]
fn one_real_episode_writes_its_result_and_summaries() {
    let bins = bin_dir();
    let out = temp_dir("real");
    let o = gta_sim(&[
        "eval",
        "--out",
        path(&out),
        "--bin-dir",
        path(bins),
        "--max-episodes",
        "1",
        "--workers",
        "1",
        // 220–226: no other sim test's domain
        "--ros-domain-base",
        "221",
        "--max-steps",
        "4",
        "--max-time-s",
        "40",
    ]);
    ok(&o);
    let lines = results(&out);
    assert_eq!(lines.len(), 1);
    let l = &lines[0];
    assert_eq!(l["id"], "100");
    assert_eq!(l["group"], "long-horizon");
    let status = l["status"].as_str().unwrap();
    assert!(
        ["stopped", "failed", "aborted", "limit_reached", "error"].contains(&status),
        "{l}"
    );
    if status == "error" {
        eprintln!("the episode did not run to an end: {}", l["error"]);
    } else {
        assert!(l["metrics"]["distance_to_goal"].is_f64(), "{l}");
        assert!(out.join("episodes/100/metrics.json").is_file());
        assert!(out.join("episodes/100/transcript.html").is_file());
    }
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("1/1 SR"), "no progress line: {stderr}");
    for f in ["summary.json", "summary.md", "report.html"] {
        assert!(out.join(f).is_file(), "{f}");
    }
    std::fs::remove_dir_all(&out).unwrap();
}
