#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `damwatch print-config`, `check-config` and the no-config message, as the real binary.

use assert_cmd::Command;
use predicates::prelude::*;

/// `damwatch check-config --config CONFIG`, ready to run.
fn check_config(config: &std::path::Path) -> Command {
    let mut cmd = Command::cargo_bin("damwatch").unwrap();
    cmd.args(["check-config", "--config"]).arg(config);
    cmd
}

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
    // As printed, its drop folder (/srv/damwatch/drop/...) does not exist here: the check says
    // which one, and what to do, and fails, as the daemon would.
    let example_drop = "/srv/damwatch/drop/klimkowka-downstream";
    if !std::path::Path::new(example_drop).exists() {
        check_config(&path)
            .assert()
            .failure()
            .stderr(predicate::str::contains(format!(
                "the drop folder {example_drop} does not exist"
            )))
            .stderr(predicate::str::contains("sudo install -d -o damwatch"))
            .stderr(predicate::str::contains(
                "structure[klimkowka-downstream].drop",
            ));
    }
    // With the folder in place (here: a temporary one) the example is accepted.
    let drop = dir.path().join("drop");
    std::fs::create_dir_all(&drop).unwrap();
    let text = String::from_utf8(out.stdout.clone())
        .unwrap()
        .replace(example_drop, &drop.display().to_string());
    std::fs::write(&path, text).unwrap();
    check_config(&path)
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
fn a_missing_drop_folder_stops_run_saying_what_to_do() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("c.toml");
    std::fs::write(
        &path,
        "version = 1\n[store]\npath = \"x.db\"\n[[structure]]\nname = \"w\"\n\
         drop = \"nodrop\"\nsurface = \"concrete\"\nfield_size = 2.0\n",
    )
    .unwrap();
    let out = Command::cargo_bin("damwatch")
        .unwrap()
        .args(["run", "--config"])
        .arg(&path)
        .timeout(std::time::Duration::from_secs(20))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    let folder = dir.path().join("nodrop").display().to_string();
    assert!(
        err.contains(&format!("the drop folder {folder} does not exist")),
        "{err}"
    );
    assert!(err.contains("structure[w].drop"), "{err}");
    assert!(
        err.contains(&format!("sudo install -d -o damwatch -g damwatch {folder}")),
        "{err}"
    );
}

#[test]
fn an_unreadable_config_says_what_to_do() {
    let dir = tempfile::tempdir().unwrap();
    // A folder given as the configuration.
    let out = check_config(dir.path()).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("that is a folder: give the .toml file inside it"),
        "{err}"
    );
    // A file the user may not read (not testable as root, who reads everything).
    let path = dir.path().join("secret.toml");
    std::fs::write(&path, "version = 1\n").unwrap();
    std::fs::set_permissions(&path, std::os::unix::fs::PermissionsExt::from_mode(0o000)).unwrap();
    if std::fs::read(&path).is_ok() {
        println!("skipped the permission case: this user (root?) reads a mode-000 file");
        return;
    }
    let out = check_config(&path).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("sudo chown root:damwatch"), "{err}");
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
    check_config(&path)
        .assert()
        .failure()
        .stderr(predicate::str::contains(
            "structure[w].rule[0].min_duration",
        ));
}

/// Two structures: `a` with its drop folder `drop-a/`, `b` with `drop-b/` and `extra` keys.
fn two_structures(dir: &std::path::Path, extra: &str) -> std::path::PathBuf {
    let path = dir.join("c.toml");
    std::fs::write(
        &path,
        format!(
            "version = 1\n[store]\npath = \"x.db\"\n\
             [[structure]]\nname = \"a\"\ndrop = \"drop-a\"\nsurface = \"concrete\"\nfield_size = 2.0\n\
             [[structure]]\nname = \"b\"\ndrop = \"drop-b\"\nsurface = \"concrete\"\nfield_size = 2.0\n{extra}"
        ),
    )
    .unwrap();
    path
}

#[test]
fn check_config_says_which_structures_the_daemon_would_not_monitor_and_starts_with_the_others() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(dir.path().join("drop-a")).unwrap();
    let path = two_structures(dir.path(), "");
    // b's drop folder is missing: the daemon starts with a; the check passes and says so.
    let missing = dir.path().join("drop-b").display().to_string();
    check_config(&path)
        .assert()
        .success()
        .stderr(predicate::str::contains(format!(
            "warning: structure b: the drop folder {missing} does not exist"
        )))
        .stderr(predicate::str::contains(
            "the daemon starts with the other structures, but does not monitor b",
        ))
        .stderr(predicate::str::contains("would not start").not())
        .stdout(predicate::str::contains("structure b: watching"))
        .stdout(predicate::str::contains("NOT MONITORED at the start"));

    // b's folder is there, its configured reference is not: the same.
    std::fs::create_dir_all(dir.path().join("drop-b")).unwrap();
    let path = two_structures(dir.path(), "reference = \"ref/b.las\"\n");
    let reference = dir.path().join("ref/b.las").display().to_string();
    check_config(&path)
        .assert()
        .success()
        .stderr(predicate::str::contains(format!(
            "warning: structure b: the configured reference {reference} does not exist"
        )))
        .stderr(predicate::str::contains("structure[b].reference"))
        .stdout(predicate::str::contains("NOT MONITORED at the start"));

    // Neither structure could be monitored: the daemon would not start, and the check fails.
    std::fs::remove_dir(dir.path().join("drop-a")).unwrap();
    check_config(&path)
        .assert()
        .failure()
        .stderr(predicate::str::contains("structure[a].drop"))
        .stderr(predicate::str::contains("structure[b].reference"))
        .stderr(predicate::str::contains(
            "the daemon would not start: no structure could be monitored",
        ));

    // Once b has its reference in the database (here its first scan, ingested before the
    // configuration named a reference file), the file is not needed any more (the daemon does
    // not read it again), and the check does not count it.
    std::fs::create_dir_all(dir.path().join("drop-a")).unwrap();
    let without = two_structures(dir.path(), "");
    let scan = dir.path().join("b-first.las");
    Command::cargo_bin("damwatch")
        .unwrap()
        .args([
            "simulate",
            "--size",
            "6x4",
            "--spacing",
            "0.05",
            "--seed",
            "1",
            "--out",
        ])
        .arg(&scan)
        .assert()
        .success();
    Command::cargo_bin("damwatch")
        .unwrap()
        .arg("--config")
        .arg(&without)
        .arg("ingest")
        .arg(&scan)
        .args(["--structure", "b"])
        .assert()
        .success();
    let path = two_structures(dir.path(), "reference = \"ref/b.las\"\n");
    check_config(&path)
        .assert()
        .success()
        .stderr(predicate::str::contains("warning").not())
        .stdout(predicate::str::contains("NOT MONITORED").not());
}
