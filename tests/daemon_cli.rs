#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `damwatch print-config`, `check-config` and the no-config message, as the real binary.

use assert_cmd::Command;
use predicates::prelude::*;

#[test]
fn print_config_prints_the_example_and_check_config_accepts_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::cargo_bin("damwatch")
        .unwrap()
        .arg("print-config")
        .env_remove("DAMWATCH_CONFIG")
        .output()
        .unwrap();
    assert!(out.status.success());
    let path = dir.path().join("damwatch.toml");
    std::fs::write(&path, &out.stdout).unwrap();
    Command::cargo_bin("damwatch")
        .unwrap()
        .args(["check-config", "--config"])
        .arg(&path)
        .assert()
        .success()
        .stdout(predicate::str::contains(
            "structure klimkowka-downstream: watching",
        ))
        .stdout(predicate::str::contains(
            "rule bulge-warning: warning change_n above 0.03",
        ));
    // The path from the environment.
    Command::cargo_bin("damwatch")
        .unwrap()
        .arg("check-config")
        .env("DAMWATCH_CONFIG", &path)
        .assert()
        .success();
}

#[test]
fn a_missing_config_is_one_line_naming_where_it_looked() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope.toml");
    let out = Command::cargo_bin("damwatch")
        .unwrap()
        .arg("check-config")
        .env("DAMWATCH_CONFIG", &missing)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(
        err.contains(&missing.display().to_string()) && err.contains("DAMWATCH_CONFIG"),
        "{err}"
    );
}

#[test]
fn check_config_names_the_key_of_a_bad_rule() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.toml");
    std::fs::write(
        &path,
        "version = 1\n[[structure]]\nname = \"w\"\nsurface = \"concrete\"\nfield_size = 1\n[[structure.rule]]\nmetric = \"change_n\"\nlevel = \"warning\"\nabove = 0.01\nmin_duration = \"3x\"\n",
    )
    .unwrap();
    Command::cargo_bin("damwatch")
        .unwrap()
        .args(["check-config", "--config"])
        .arg(&path)
        .assert()
        .failure()
        .stderr(predicate::str::contains(
            "structure[w].rule[0].min_duration",
        ));
}
