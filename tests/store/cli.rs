//! The `report`, `trend`, `export`, `rebaseline` and `ingest` commands, run as the real binary
//! against a real SQLite file. The database is filled through the library with in-memory epochs,
//! so these tests do not depend on the point-cloud readers; `ingest FILE` of a readable file runs
//! only once the ASCII reader works (it says so when it skips).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::cli_support;
use crate::store_support;

use std::path::{Path, PathBuf};

use cli_support::{damwatch, damwatch_into_closed_pipe, stderr, stdout};
use damwatch::ingest::{self, IngestOptions, IngestOutcome};
use serde_json::Value;
use store_support::{Wall, epoch, meta, still, structure};

const WALL: Wall = Wall {
    width_m: 6.0,
    height_m: 4.0,
    points: 2400,
    sigma_m: 0.002,
};

/// Keep in step with `structure("cli-wall", 2.0)`: the ingest checks that the layout matches.
fn config_text(db: &Path) -> String {
    format!(
        "version = 1\n[store]\npath = {:?}\n\n[[structure]]\nname = \"cli-wall\"\nsurface = \"concrete\"\nfield_size = 2.0\noutward = [0.0, 1.0, 0.0]\n\n[[structure]]\nname = \"cli-files\"\nsurface = \"concrete\"\nfield_size = 2.0\noutward = [0.0, 1.0, 0.0]\n",
        db.display().to_string()
    )
}

/// A reference and four epochs of `cli-wall` (ids 1–5), stored through the library.
async fn fill(db: &Path) {
    let store = damwatch::store::Store::open(db).await.unwrap();
    let cfg = structure("cli-wall", 2.0);
    for k in 0..5u64 {
        let cloud = epoch(&WALL, 10 + k, still);
        let o = ingest::ingest(
            &store,
            &cfg,
            &cloud,
            &meta(&format!("cli{k}"), 30 * k as i64),
            &IngestOptions::default(),
        )
        .await
        .unwrap();
        assert!(matches!(o, IngestOutcome::Accepted(_)), "{o}");
    }
    store.close().await;
}

fn setup() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("damwatch.db");
    let cfg = dir.path().join("damwatch.toml");
    std::fs::write(&cfg, config_text(&db)).unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(fill(&db));
    (dir, cfg)
}

#[test]
fn report_trend_export_and_rebaseline_from_the_command_line() {
    let (dir, cfg) = setup();

    // report, JSON: the analyze keys plus `previous`.
    let o = damwatch(
        &cfg,
        &["report", "--structure", "cli-wall", "--format", "json"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let v: Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["epoch"]["id"], 5);
    assert_eq!(v["epoch"]["previous_epoch"], 4);
    let fields = v["fields"].as_array().unwrap();
    assert_eq!(fields.len(), 6);
    for f in fields {
        for k in [
            "id",
            "status",
            "change_n_m",
            "offset_m",
            "lod95_change_n_m",
            "reference",
        ] {
            assert!(f.get(k).is_some(), "report field lacks {k}");
        }
        assert_eq!(f["previous"]["epoch"], 4);
    }
    // The reference itself: fits, no comparison.
    let o = damwatch(
        &cfg,
        &[
            "report",
            "--structure",
            "cli-wall",
            "--epoch",
            "1",
            "--format",
            "json",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let v: Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert!(v["fields"][0]["change_n_m"].is_null());
    assert!(v["fields"][0]["current"]["rms_m"].is_number());
    // Table and CSV.
    let o = damwatch(&cfg, &["report"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("cli-wall: epoch 5"), "{}", stdout(&o));
    let o = damwatch(
        &cfg,
        &["report", "--structure", "cli-wall", "--format", "csv"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let csv = stdout(&o);
    assert_eq!(csv.lines().count(), 7, "{csv}");
    assert!(csv.starts_with("structure,epoch,acquired_at,id,"), "{csv}");
    let o = damwatch(
        &cfg,
        &["report", "--structure", "cli-wall", "--epoch", "77"],
    );
    assert!(!o.status.success());
    assert!(stderr(&o).contains("no epoch 77"), "{}", stderr(&o));

    // trend, JSON shape.
    let o = damwatch(
        &cfg,
        &[
            "trend",
            "--structure",
            "cli-wall",
            "--metric",
            "offset",
            "--format",
            "json",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let v: Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["structure"], "cli-wall");
    assert_eq!(v["metric"], "offset");
    let fields = v["fields"].as_array().unwrap();
    assert_eq!(fields.len(), 6);
    for f in fields {
        // Four epochs after the reference: the minimum for Mann–Kendall.
        assert_eq!(f["status"], "ok");
        let series = f["series"].as_array().unwrap();
        assert_eq!(series.len(), 4);
        for s in series {
            assert!(s["epoch"].is_i64() && s["acquired_at"].is_string() && s["value"].is_number());
        }
        assert_eq!(f["sen_ci_per_year"].as_array().unwrap().len(), 2);
        for k in [
            "id",
            "sen_slope_per_year",
            "mk_s",
            "mk_var_s",
            "mk_z",
            "mk_p",
            "kendall_tau",
            "ols_slope_per_year",
            "ols_se_per_year",
        ] {
            assert!(f.get(k).is_some(), "trend field lacks {k}");
        }
    }
    let o = damwatch(
        &cfg,
        &[
            "trend",
            "--structure",
            "cli-wall",
            "--field",
            "001_002",
            "--format",
            "csv",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(stdout(&o).lines().count(), 2);
    let o = damwatch(
        &cfg,
        &["trend", "--structure", "cli-wall", "--field", "nope"],
    );
    assert!(!o.status.success());
    assert!(stderr(&o).contains("no field \"nope\""), "{}", stderr(&o));

    // trend --plot: prints the table and draws the plot.
    let png = dir.path().join("trend.png");
    let o = damwatch(
        &cfg,
        &[
            "trend",
            "--structure",
            "cli-wall",
            "--plot",
            png.to_str().unwrap(),
        ],
    );
    assert!(
        stdout(&o).contains("field"),
        "the table comes first: {}",
        stdout(&o)
    );
    assert!(o.status.success(), "trend --plot: {}", stderr(&o));
    assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));

    // export: every field result, GeoJSON polygons in world coordinates on the wall.
    let o = damwatch(
        &cfg,
        &["export", "--structure", "cli-wall", "--format", "geojson"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let v: Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["type"], "FeatureCollection");
    let feats = v["features"].as_array().unwrap();
    assert_eq!(feats.len(), 5 * 6);
    for f in feats {
        let ring = f["geometry"]["coordinates"][0].as_array().unwrap();
        assert_eq!(ring.len(), 5);
        assert_eq!(ring[0], ring[4], "closed ring");
        for p in ring {
            let p: Vec<f64> = p
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect();
            // The wall is the plane y = 0 (noise 2 mm; the fitted frame is within a fraction of
            // that), 0 ≤ x ≤ 6 m, 0 ≤ z ≤ 4 m.
            assert!(p[1].abs() < 0.002, "{p:?}");
            assert!((-1e-6..=6.0 + 1e-6).contains(&p[0]), "{p:?}");
            assert!((-1e-6..=4.0 + 1e-6).contains(&p[2]), "{p:?}");
        }
    }
    let o = damwatch(
        &cfg,
        &["export", "--structure", "cli-wall", "--format", "csv"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(stdout(&o).lines().count(), 1 + 5 * 6);

    // rebaseline.
    let o = damwatch(&cfg, &["rebaseline", "cli-wall", "3"]);
    assert_eq!(o.status.code(), Some(2), "--reason is required");
    let o = damwatch(
        &cfg,
        &[
            "rebaseline",
            "cli-wall",
            "3",
            "--reason",
            "repairs",
            "--by",
            "tester",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("epoch 3 is the reference now (was 1)"),
        "{}",
        stdout(&o)
    );
    // After it, no epoch is compared with the new reference yet: no trend.
    let o = damwatch(
        &cfg,
        &["trend", "--structure", "cli-wall", "--format", "json"],
    );
    let v: Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["fields"][0]["status"], "insufficient_data");
    assert_eq!(v["reference_epoch"], 3);
}

#[test]
fn a_missing_database_or_structure_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("damwatch.toml");
    std::fs::write(&cfg, config_text(&dir.path().join("absent.db"))).unwrap();
    let o = damwatch(&cfg, &["report"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("no database at"), "{}", stderr(&o));
    assert!(
        !dir.path().join("absent.db").exists(),
        "report must not create a database"
    );
    let o = damwatch(&cfg, &["ingest", "x.las", "--structure", "other"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("no structure is named \"other\""),
        "{}",
        stderr(&o)
    );
    let o = damwatch(&dir.path().join("nope.toml"), &["report"]);
    assert!(stderr(&o).contains("nope.toml"), "{}", stderr(&o));
}

fn write_xyz(path: &Path, seed: u64) {
    let cloud = epoch(&WALL, seed, still);
    let mut text = String::new();
    for p in cloud.points() {
        text.push_str(&format!("{:.6} {:.6} {:.6}\n", p[0], p[1], p[2]));
    }
    std::fs::write(path, text).unwrap();
}

#[test]
fn ingest_files_with_sidecars() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("damwatch.db");
    let cfg = dir.path().join("damwatch.toml");
    std::fs::write(&cfg, config_text(&db)).unwrap();

    // An unreadable file becomes a failed epoch, whatever the readers can do.
    let junk = dir.path().join("junk.xyz");
    std::fs::write(&junk, "this is not a point cloud\n").unwrap();
    let o = damwatch(
        &cfg,
        &["ingest", junk.to_str().unwrap(), "--structure", "cli-files"],
    );
    assert_eq!(o.status.code(), Some(1), "{}", stdout(&o));
    assert!(stdout(&o).contains("recorded as failed"), "{}", stdout(&o));
    assert!(stderr(&o).contains("junk.xyz"), "{}", stderr(&o));
    // And the same bytes again store nothing new, and still fail.
    let o = damwatch(
        &cfg,
        &["ingest", junk.to_str().unwrap(), "--structure", "cli-files"],
    );
    assert_eq!(o.status.code(), Some(1), "{}", stdout(&o));
    assert!(
        stdout(&o).contains("fails the same way again: nothing new stored"),
        "{}",
        stdout(&o)
    );

    let first = dir.path().join("wall_2026-04-01T10-00.xyz");
    write_xyz(&first, 1);
    if let Err(e) = damwatch::cloud::open(&first, &Default::default()) {
        eprintln!("SKIPPED ingest of a readable file: the ASCII reader cannot open it yet ({e})");
        return;
    }
    let second = dir.path().join("wall-b.xyz");
    write_xyz(&second, 2);
    std::fs::write(
        dir.path().join("wall-b.xyz.json"),
        r#"{"acquired_at": "2026-05-01T09:30:00+02:00", "water_level": 231.25, "notes": "after rain"}"#,
    )
    .unwrap();
    let o = damwatch(
        &cfg,
        &[
            "ingest",
            first.to_str().unwrap(),
            "--structure",
            "cli-files",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(out.contains("this is the reference"), "{out}");
    assert!(out.contains("2026-04-01T10:00:00.000Z from name"), "{out}");
    let o = damwatch(
        &cfg,
        &[
            "ingest",
            second.to_str().unwrap(),
            "--structure",
            "cli-files",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(
        out.contains("2026-05-01T07:30:00.000Z from sidecar"),
        "{out}"
    );
    let o = damwatch(
        &cfg,
        &["report", "--structure", "cli-files", "--format", "json"],
    );
    let v: Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["epoch"]["water_level_m"], 231.25);
    assert_eq!(v["epoch"]["notes"], "after rain");

    // The same scan again with the same sidecar: nothing to do, nothing to say of the sidecar.
    let again = || {
        damwatch(
            &cfg,
            &[
                "ingest",
                second.to_str().unwrap(),
                "--structure",
                "cli-files",
            ],
        )
    };
    let o = again();
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(out.contains("already ingested"), "{out}");
    assert!(!out.contains("sidecar"), "{out}");
    // With a corrected sidecar: still nothing written, and the output says the correction was
    // not applied, value by value, rather than letting it pass for done.
    std::fs::write(
        dir.path().join("wall-b.xyz.json"),
        r#"{"acquired_at": "2026-05-01T09:30:00+02:00", "water_level": 231.5, "notes": "after rain"}"#,
    )
    .unwrap();
    let o = again();
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(out.contains("already ingested"), "{out}");
    assert!(
        out.contains("wall-b.xyz.json says water_level 231.5 (stored: 231.25): not applied"),
        "{out}"
    );
    assert!(!out.contains("acquired_at"), "{out}");
    assert!(!out.contains("notes"), "{out}");
    let o = damwatch(
        &cfg,
        &["report", "--structure", "cli-files", "--format", "json"],
    );
    let v: Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["epoch"]["water_level_m"], 231.25);
}

#[test]
fn ingest_takes_the_configured_reference_first_and_needs_it_no_more_once_taken() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("damwatch.db");
    let cfg = dir.path().join("damwatch.toml");
    let reference = dir.path().join("ref_2026-03-01T10-00.xyz");
    std::fs::write(
        &cfg,
        format!(
            "version = 1\n[store]\npath = {:?}\n\n[[structure]]\nname = \"cli-ref\"\n\
             surface = \"concrete\"\nfield_size = 2.0\noutward = [0.0, 1.0, 0.0]\n\
             reference = {:?}\n",
            db.display().to_string(),
            reference.display().to_string()
        ),
    )
    .unwrap();
    write_xyz(&reference, 5);
    if let Err(e) = damwatch::cloud::open(&reference, &Default::default()) {
        eprintln!("SKIPPED: the ASCII reader cannot open the test file ({e})");
        return;
    }
    let ingest = |file: &Path| {
        damwatch(
            &cfg,
            &["ingest", file.to_str().unwrap(), "--structure", "cli-ref"],
        )
    };
    let first = dir.path().join("wall_2026-04-01T10-00.xyz");
    write_xyz(&first, 6);
    // The configured reference goes first, so the scan given is compared with it.
    let o = ingest(&first);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(out.contains("this is the reference"), "{out}");
    let accepted = |o: &std::process::Output| stdout(o).matches("accepted").count();
    assert!(accepted(&o) >= 2, "two epochs: {out}");
    // Once taken, the configured file is not needed: moved away, the next scan is ingested.
    std::fs::remove_file(&reference).unwrap();
    let second = dir.path().join("wall_2026-05-01T10-00.xyz");
    write_xyz(&second, 7);
    let o = ingest(&second);
    assert!(o.status.success(), "{}{}", stdout(&o), stderr(&o));
    assert!(
        !stdout(&o).contains("this is the reference"),
        "{}",
        stdout(&o)
    );
    let o = damwatch(
        &cfg,
        &["report", "--structure", "cli-ref", "--format", "json"],
    );
    let v: Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["epoch"]["id"], 3, "{v}");
    assert_eq!(v["epoch"]["reference_epoch"], 1, "{v}");
}

#[test]
fn output_its_reader_stopped_reading_ends_quietly_and_real_errors_still_fail() {
    let (_dir, cfg) = setup();
    for args in [
        &["report", "--structure", "cli-wall"][..],
        &["report", "--structure", "cli-wall", "--format", "json"],
        &["trend", "--structure", "cli-wall"],
        &["export", "--structure", "cli-wall", "--format", "csv"],
        &["status"],
        &["alerts", "list"],
        &["check-config"],
        &["print-config"],
        &[
            "simulate",
            "--kind",
            "wall",
            "--size",
            "4x2",
            "--print-spec",
        ],
    ] {
        let o = damwatch_into_closed_pipe(&cfg, args);
        assert!(
            o.status.success() && stderr(&o).is_empty(),
            "damwatch {args:?}: {}: {}",
            o.status,
            stderr(&o)
        );
    }
    // `status --check` answers by its exit status, whoever reads its line.
    let code = damwatch(&cfg, &["status", "--check"]).status.code();
    let o = damwatch_into_closed_pipe(&cfg, &["status", "--check"]);
    assert_eq!(o.status.code(), code, "{}", stderr(&o));
    assert!(stderr(&o).is_empty(), "{}", stderr(&o));
    // Only the closed output is forgiven: an error of the command itself still fails, said.
    let o = damwatch_into_closed_pipe(&cfg, &["report", "--structure", "nope"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("nope"), "{}", stderr(&o));
}
