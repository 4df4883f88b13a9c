//! The studies of `config/ablations/` keep meaning what they meant when they ran: every arm, written by
//! `deploy/ablate.py` itself from its study's frozen base overlay, resolves to the config recorded in
//! `tests/fixtures/ablation_arms_resolved.json` (each arm's resolved `config.toml`, seed 0; the studies ran without evaluation during training, so
//! each records `[eval]` off), and each
//! base pins every value in which its preset differs from the paper, so no preset change can move an arm.

// An integration test: a failed unwrap is a failed test (the workspace denies unwrap elsewhere).
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::Command;

use omt_common::config::{Config, Preset};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn studies() -> Vec<(String, serde_json::Value)> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(repo().join("config/ablations")).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "json") {
            let name = path.file_stem().unwrap().to_string_lossy().into_owned();
            out.push((name, serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap()));
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// Dotted keys and values of every leaf of a TOML table.
fn leaves(t: &toml::Table, prefix: &str, out: &mut Vec<(String, toml::Value)>) {
    for (k, v) in t {
        match v {
            toml::Value::Table(sub) => leaves(sub, &format!("{prefix}{k}."), out),
            _ => out.push((format!("{prefix}{k}"), v.clone())),
        }
    }
}

#[test]
fn every_arm_resolves_to_its_recorded_config() {
    let recorded: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(repo().join("tests/fixtures/ablation_arms_resolved.json")).unwrap(),
    )
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    // ablate.py writes each arm's config file exactly as a study run does.
    let script = r#"
import json, os, sys
sys.path.insert(0, os.path.join(sys.argv[1], "deploy"))
import ablate
for path in sys.argv[3:]:
    spec = ablate.read_json(path)
    study = os.path.splitext(os.path.basename(path))[0]
    for arm, a in spec["arms"].items():
        ablate.write_config(os.path.join(sys.argv[2], f"{study}__{arm}.toml"), spec["base"], a.get("config", {}), 0)
"#;
    let files: Vec<String> = studies()
        .iter()
        .map(|(name, _)| repo().join(format!("config/ablations/{name}.json")).display().to_string())
        .collect();
    let python = repo().join(".venv/bin/python");
    assert!(python.exists(), "{} is missing: run deploy/setup.sh first", python.display());
    let status =
        Command::new(python).args(["-c", script]).arg(repo()).arg(dir.path()).args(&files).status().unwrap();
    assert!(status.success(), "deploy/ablate.py could not write the arms' configs");
    let mut arms = 0;
    for (study, spec) in studies() {
        let arms_of = spec["arms"].as_object().unwrap();
        let recorded_of =
            recorded[&study].as_object().unwrap_or_else(|| panic!("no recorded arms of {study}"));
        let mut names: Vec<&String> = arms_of.keys().collect();
        names.sort();
        let mut recorded_names: Vec<&String> = recorded_of.keys().collect();
        recorded_names.sort();
        assert_eq!(names, recorded_names, "{study}: the arms are the recorded ones");
        for arm in names {
            let written = dir.path().join(format!("{study}__{arm}.toml"));
            let now = Config::load(&written).unwrap_or_else(|e| panic!("{study} arm {arm}: {e}"));
            let then = Config::from_toml(recorded_of[arm].as_str().unwrap(), Path::new(arm)).unwrap();
            assert_eq!(now, then, "{study} arm {arm} no longer resolves to its recorded config");
            arms += 1;
        }
    }
    assert!(arms >= 40, "only {arms} arms found");
}

#[test]
fn every_base_pins_what_its_preset_changes_and_names_its_page() {
    let mut paper = Vec::new();
    leaves(&toml::Table::try_from(Config::preset(Preset::Paper)).unwrap(), "", &mut paper);
    for (study, spec) in studies() {
        let doc =
            spec["doc"].as_str().unwrap_or_else(|| panic!("config/ablations/{study}.json names no \"doc\""));
        assert!(repo().join(doc).is_file(), "config/ablations/{study}.json: its page {doc} is missing");
        let base: toml::Table = toml::Table::try_from(spec["base"].clone()).unwrap();
        let preset: Preset = base["preset"].clone().try_into().unwrap();
        let mut pinned = Vec::new();
        leaves(&base, "", &mut pinned);
        let mut of_preset = Vec::new();
        leaves(&toml::Table::try_from(Config::preset(preset)).unwrap(), "", &mut of_preset);
        for (key, value) in of_preset {
            let differs = paper.iter().find(|(k, _)| *k == key).map(|(_, v)| v) != Some(&value);
            assert!(
                key == "preset" || !differs || pinned.iter().any(|(k, _)| *k == key),
                "config/ablations/{study}.json: the {} preset sets {key} = {value}, which its base does not \
                 pin: add that arm-time value to \"base\" so the preset cannot move the study",
                preset.name()
            );
        }
    }
}
