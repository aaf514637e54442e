//! The workstation's deployment material in `hardware/workstation/`: every `gta-offboard` config
//! loads with the real config type, its `[brain.openai]` table is a valid client config of the
//! preset it names, and the unit passes `systemd-analyze verify` (installed by `.ci/run`; where
//! it is missing locally the test fails unless `GTA_SKIP_MISSING_TOOLS=1` is set).

use std::path::{Path, PathBuf};
use std::process::Command;

use gta_offboard::brain::openai::{OpenAiConfig, Preset};
use gta_offboard::config::{BrainKind, Config};

fn workstation() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../hardware/workstation")
}

fn configs() -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(workstation())
        .expect("hardware/workstation")
        .map(|e| e.expect("entry").path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    v.sort();
    v
}

#[test]
fn every_workstation_config_loads_with_a_valid_model_client_config() {
    let mut presets = Vec::new();
    for path in configs() {
        let c = Config::load(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert_eq!(c.brain.kind, BrainKind::Openai, "{}", path.display());
        assert!(
            !c.link.listen.ip().is_loopback(),
            "{}: robots must reach the link",
            path.display()
        );
        let table = c.brain.openai.clone().expect("[brain.openai]");
        let openai: OpenAiConfig = table
            .try_into()
            .unwrap_or_else(|e| panic!("{}: [brain.openai]: {e}", path.display()));
        openai
            .validate()
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        presets.push(openai.preset);
    }
    presets.sort_by_key(|p| p.as_str());
    assert_eq!(presets, [Preset::Gemini, Preset::OpenAi, Preset::Vllm]);
}

#[test]
fn workstation_unit_passes_systemd_analyze_verify() {
    if Command::new("systemd-analyze")
        .arg("--version")
        .output()
        .is_err()
    {
        assert!(
            std::env::var_os("GTA_SKIP_MISSING_TOOLS").is_some(),
            "systemd-analyze is not installed (apt-get install systemd); .ci/run installs it \
             (set GTA_SKIP_MISSING_TOOLS=1 to skip)"
        );
        eprintln!("SKIPPED: systemd-analyze is not installed");
        return;
    }
    let text = std::fs::read_to_string(workstation().join("gta-offboard.service"))
        .expect("unit")
        .replace(
            "/usr/local/bin/gta-offboard",
            env!("CARGO_BIN_EXE_gta-offboard"),
        );
    let tmp = std::env::temp_dir().join(format!("gta-ws-unit-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).expect("temp dir");
    let unit = tmp.join("gta-offboard.service");
    std::fs::write(&unit, text).expect("write unit");
    let out = Command::new("systemd-analyze")
        .arg("verify")
        .arg(&unit)
        .output()
        .expect("systemd-analyze");
    let _ = std::fs::remove_dir_all(&tmp);
    let stderr = String::from_utf8_lossy(&out.stderr);
    let problems = stderr.lines().any(|l| {
        ["Unknown", "Failed", "not executable", "nvalid", "ignoring"]
            .iter()
            .any(|w| l.contains(w))
    });
    assert!(out.status.success() && !problems, "{stderr}");
}
