//! `damwatch info` end to end: the real binary on files written by the tests.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use assert_cmd::Command;
use damwatch::cloud::ascii::{self, Separator};
use damwatch::cloud::{ply, pts};
use predicates::prelude::*;

fn damwatch() -> Command {
    Command::cargo_bin("damwatch").unwrap()
}

/// A small, uneven cloud whose bounds the test knows without reading the file.
fn points() -> Vec<[f64; 3]> {
    (0..500)
        .map(|i| {
            let t = i as f64;
            [
                1000.0 + (t * 0.37).sin() * 12.5,
                2000.0 + t * 0.01,
                300.0 - (t * 0.11).cos(),
            ]
        })
        .collect()
}

fn bounds(points: &[[f64; 3]]) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    (lo, hi)
}

fn json_of(path: &Path, extra: &[&str]) -> serde_json::Value {
    let out = damwatch()
        .arg("info")
        .arg(path)
        .args(["--format", "json"])
        .args(extra)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn json_has_exactly_the_documented_keys_and_true_values() {
    let dir = tempfile::tempdir().unwrap();
    let pts_ = points();
    let path = dir.path().join("cloud.ply");
    ply::write(&path, pts_.iter().copied(), true).unwrap();
    let v = json_of(&path, &[]);
    let mut keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
    keys.sort_unstable();
    assert_eq!(
        keys,
        [
            "acquired_at",
            "bounds",
            "format",
            "points",
            "read_seconds",
            "scans"
        ]
    );
    assert_eq!(v["format"], "ply");
    assert_eq!(v["points"], 500);
    let (lo, hi) = bounds(&pts_);
    // Binary PLY stores the f64 bits and JSON prints the shortest round-trip decimal; serde_json's
    // default parser may be one ulp off, hence a relative 1e-12.
    for k in 0..3 {
        let (a, b) = (
            v["bounds"]["min"][k].as_f64().unwrap(),
            v["bounds"]["max"][k].as_f64().unwrap(),
        );
        assert!(
            (a - lo[k]).abs() <= 1e-12 * lo[k].abs(),
            "min {a} vs {}",
            lo[k]
        );
        assert!(
            (b - hi[k]).abs() <= 1e-12 * hi[k].abs(),
            "max {b} vs {}",
            hi[k]
        );
    }
    let scans = v["scans"].as_array().unwrap();
    assert_eq!(scans.len(), 1);
    assert_eq!(scans[0]["points"], 500);
    assert!(scans[0]["origin"].is_null());
    assert!(v["acquired_at"].is_null());
    assert!(v["read_seconds"].as_f64().unwrap() >= 0.0);
}

#[test]
fn pts_blocks_are_scans() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("two.pts");
    std::fs::write(
        &path,
        "2\n1 2 3 10 1 2 3\n4 5 6 11 1 2 3\n3\n7 8 9\n-1 0 0\n0 0 12\n",
    )
    .unwrap();
    let v = json_of(&path, &[]);
    assert_eq!(v["format"], "pts");
    assert_eq!(v["points"], 5);
    assert_eq!(v["scans"].as_array().unwrap().len(), 2);
    assert_eq!(v["scans"][0]["points"], 2);
    assert_eq!(v["scans"][1]["points"], 3);
    assert_eq!(v["bounds"]["min"], serde_json::json!([-1.0, 0.0, 0.0]));
    assert_eq!(v["bounds"]["max"], serde_json::json!([7.0, 8.0, 12.0]));
}

#[test]
fn columns_option_picks_one_based_columns() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ids.txt");
    std::fs::write(&path, "7 1 2 3\n8 4 5 6\n").unwrap();
    let v = json_of(&path, &["--columns", "2,3,4"]);
    assert_eq!(v["format"], "xyz");
    assert_eq!(v["bounds"]["min"], serde_json::json!([1.0, 2.0, 3.0]));
    assert_eq!(v["bounds"]["max"], serde_json::json!([4.0, 5.0, 6.0]));
    let v = json_of(&path, &[]);
    assert_eq!(v["bounds"]["min"], serde_json::json!([7.0, 1.0, 2.0]));
    damwatch()
        .args(["info", "--columns", "0,1,2"])
        .arg(&path)
        .assert()
        .failure()
        .stderr(predicate::str::contains("start at 1"));
}

#[test]
fn table_shows_format_points_bounds_scans_and_time() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cloud.csv");
    ascii::write(&path, points(), Separator::Comma, 4).unwrap();
    damwatch().arg("info").arg(&path).assert().success().stdout(
        predicate::str::contains("format:       xyz")
            .and(predicate::str::contains("points:       500"))
            .and(predicate::str::contains("bounds min:"))
            .and(predicate::str::contains(
                "scan 0:     500 points, origin unknown",
            ))
            .and(predicate::str::contains("acquired at:  unknown"))
            .and(predicate::str::contains("read in:")),
    );
    let path = dir.path().join("cloud.pts");
    pts::write(&path, points(), 4).unwrap();
    damwatch()
        .arg("info")
        .arg(&path)
        .assert()
        .success()
        .stdout(predicate::str::contains("format:       pts"));
}

#[test]
fn errors_exit_non_zero_with_one_message_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("missing.ply");
    let out = damwatch().arg("info").arg(&missing).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("missing.ply"), "{err}");

    let broken = dir.path().join("broken.pts");
    std::fs::write(&broken, "3\n1 2 3\n4 5 6\n").unwrap();
    let out = damwatch().arg("info").arg(&broken).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("broken.pts") && err.contains("line"), "{err}");
    assert!(out.stdout.is_empty(), "nothing on stdout for a failed read");
}

#[test]
fn help_has_examples() {
    damwatch()
        .args(["info", "--help"])
        .assert()
        .success()
        .stdout(predicate::str::contains("Examples:").and(predicate::str::contains("--columns")));
}
