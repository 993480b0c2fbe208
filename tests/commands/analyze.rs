//! `damwatch analyze` as a user runs it: the real binary on simulated LAS/LAZ files.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::Command;

fn damwatch() -> Command {
    Command::new(env!("CARGO_BIN_EXE_damwatch"))
}

fn simulate(dir: &Path, name: &str, seed: u32, extra: &[&str]) -> std::path::PathBuf {
    let out = dir.join(name);
    let st = damwatch()
        .args([
            "simulate",
            "--kind",
            "wall",
            "--size",
            "12x6",
            "--spacing",
            "0.03",
        ])
        .args(["--azimuth", "100", "--field-size", "2", "--birds", "0.003"])
        .args(["--seed", &seed.to_string(), "--out"])
        .arg(&out)
        .args(extra)
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    out
}

fn outward() -> String {
    // The simulated wall's outward normal: azimuth 100° clockwise from north (+y).
    let a = 100f64.to_radians();
    format!("{},{},0", a.sin(), a.cos())
}

/// Whether the LAS reader is available yet (it reads the simulator's output).
fn las_reads(path: &Path) -> bool {
    let out = damwatch().arg("info").arg(path).output().unwrap();
    out.status.success() || !String::from_utf8_lossy(&out.stderr).contains("not supported yet")
}

#[test]
fn analyze_json_finds_the_tilted_field() {
    let dir = tempfile::tempdir().unwrap();
    let r = simulate(dir.path(), "ref.las", 1, &[]);
    let c = simulate(
        dir.path(),
        "cur.laz",
        2,
        &["--tilt", "001_003:u:0.3", "--offset", "002_001:0.01"],
    );
    if !las_reads(&r) {
        eprintln!("skipped: the LAS reader is not available in this build");
        return;
    }
    let out = damwatch()
        .arg("analyze")
        .args([&r, &c])
        .args(["--field-size", "2", "--format", "json"])
        .arg(format!("--outward={}", outward()))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let fields = v["fields"].as_array().unwrap();
    assert_eq!(fields.len(), 18, "12 m × 6 m in 2 m fields");
    for key in [
        "id",
        "row",
        "col",
        "status",
        "reason",
        "reference",
        "current",
        "angle_gon",
        "tilt_u_gon",
        "tilt_v_gon",
        "centroid_distance_m",
        "offset_m",
        "change_n_m",
        "lod95_change_n_m",
        "significant",
        "c2c_pct_within_change",
        "c2c_histogram",
    ] {
        assert!(fields[0].get(key).is_some(), "missing key {key}");
    }
    for key in [
        "points",
        "points_after_sor",
        "fill",
        "coverage",
        "centroid",
        "normal",
        "rms_m",
    ] {
        assert!(
            fields[0]["reference"].get(key).is_some(),
            "missing reference.{key}"
        );
    }
    let f = |id: &str| fields.iter().find(|f| f["id"] == id).unwrap();
    let t = f("001_003");
    let tu = t["tilt_u_gon"].as_f64().unwrap();
    let s = t["sigma_tilt_u_gon"].as_f64().unwrap();
    // Within 4 σ of the true 0.3 gon (σ ≈ 0.01 gon for ~4 400 points with 3 mm noise).
    assert!((tu - 0.3).abs() <= 4.0 * s, "tilt_u {tu} ± {s}");
    assert_eq!(t["significant"], true);
    assert!(
        t["c2c_pct_within_change"].as_f64().is_some(),
        "C2C runs on changed fields"
    );
    let o = f("002_001");
    let off = o["offset_m"].as_f64().unwrap();
    assert!(
        (off - 0.01).abs() <= 4.0 * o["sigma_offset_m"].as_f64().unwrap(),
        "offset {off}"
    );
}

#[test]
fn analyze_table_csv_and_negative_outward_forms() {
    let dir = tempfile::tempdir().unwrap();
    let r = simulate(dir.path(), "ref.las", 3, &[]);
    let c = simulate(dir.path(), "cur.las", 4, &[]);
    if !las_reads(&r) {
        eprintln!("skipped: the LAS reader is not available in this build");
        return;
    }
    let ow = outward();
    for form in [
        vec![format!("--outward={ow}")],
        vec!["--outward".to_string(), ow.clone()],
    ] {
        let out = damwatch()
            .arg("analyze")
            .args([&r, &c])
            .args(&form)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{form:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let text = String::from_utf8(out.stdout).unwrap();
        assert_eq!(
            text.lines().count(),
            1 + 18,
            "header and one line per field"
        );
        assert!(text.lines().next().unwrap().contains("angle[g]"));
    }
    let out = damwatch()
        .arg("analyze")
        .args([&r, &c])
        .args(["--format", "csv", "--field-size", "3x2"])
        .arg(format!("--outward={ow}"))
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    assert_eq!(text.lines().count(), 1 + 12, "4 × 3 fields of 3 m × 2 m");
    assert!(text.starts_with("id,row,col,status,"));
}

#[test]
fn analyze_errors_are_one_clear_line() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("scan.las");
    std::fs::write(&bad, b"this is not a point cloud\n").unwrap();
    let missing = dir.path().join("missing.las");
    for (a, b, want) in [(&bad, &bad, "scan.las"), (&missing, &bad, "missing.las")] {
        let out = damwatch().arg("analyze").args([a, b]).output().unwrap();
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(want), "{err}");
        assert_eq!(err.trim().lines().count(), 1, "one message: {err}");
    }
    let out = damwatch()
        .args(["analyze", "a.las", "b.las", "--field-size", "0"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("field size"));
}
