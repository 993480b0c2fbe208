//! One synthetic epoch pair, written by `damwatch simulate` in every format it knows, analysed
//! by `damwatch analyze` (the real binary): every format must give the LAS pair's field results,
//! to the precision the format stores. Also `damwatch info` on every file.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

/// Every format of `damwatch simulate --format`, LAS (the reference of the comparison) first.
const FORMATS: [&str; 7] = ["las", "laz", "e57", "ply", "xyz", "pts", "ptx"];

/// Azimuth of the simulated wall's outward normal, degrees: not a multiple of 90°, so x and y
/// rounding both reach the normal.
const AZIMUTH_DEG: f64 = 30.0;

/// Field size, metres (both axes).
const FIELD_M: f64 = 2.0;

fn damwatch() -> Command {
    Command::new(env!("CARGO_BIN_EXE_damwatch"))
}

fn run_json(cmd: &mut Command) -> Value {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{cmd:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Simulates one epoch of the pair (8 m × 4 m wall, 3 cm spacing, 2 m fields) in `format`,
/// named by `--format` when `explicit`, else by the extension alone (`info` checks which).
fn simulate(
    dir: &Path,
    stem: &str,
    format: &str,
    explicit: bool,
    seed: u32,
    extra: &[&str],
) -> PathBuf {
    let out = dir.join(format!("{stem}.{format}"));
    let mut cmd = damwatch();
    cmd.args(["simulate", "--kind", "wall", "--size", "8x4"])
        .args(["--spacing", "0.03", "--field-size", "2"])
        .args(["--azimuth", &AZIMUTH_DEG.to_string()])
        .args(["--seed", &seed.to_string()]);
    if explicit {
        cmd.args(["--format", format]);
    }
    let st = cmd.arg("--out").arg(&out).args(extra).output().unwrap();
    assert!(
        st.status.success(),
        "simulate {format}: {}",
        String::from_utf8_lossy(&st.stderr)
    );
    out
}

fn outward() -> [f64; 3] {
    let a = AZIMUTH_DEG.to_radians();
    [a.sin(), a.cos(), 0.0]
}

fn analyze(r: &Path, c: &Path, with_outward: bool) -> Value {
    let mut cmd = damwatch();
    cmd.arg("analyze")
        .args([r, c])
        .args(["--field-size", "2", "--format", "json"]);
    if with_outward {
        let w = outward();
        cmd.arg(format!("--outward={},{},{}", w[0], w[1], w[2]));
    }
    run_json(&mut cmd)
}

/// Largest rounding of one stored world coordinate against the generated one, metres, per
/// format: LAS/LAZ store 0.1 mm integers around whole-metre offsets and XYZ/PTS 4 decimals, so
/// both round to the nearest 0.1 mm (≤ 0.05 mm); E57 and PLY store f64 (the E57 reader adds the
/// pose's translation back to f64 local coordinates: ~1e-9 m at these magnitudes); PTX stores
/// the local coordinates with 6 decimals (≤ 0.5 µm) before its pose adds the scanner position.
fn rounding_m(format: &str) -> f64 {
    match format {
        "las" | "laz" | "xyz" | "pts" => 0.05e-3,
        "ptx" => 0.5e-6,
        _ => 1e-9,
    }
}

/// Tolerances of one format's results against LAS's, derived from the coordinate rounding.
#[derive(Debug)]
struct Tolerance {
    offset_m: f64,
    tilt_gon: f64,
    angle_gon: f64,
    change_n_m: f64,
}

/// A point of the format differs from the same point in LAS by at most e = rounding(format) +
/// rounding(las) per coordinate (both round the same generated value). So:
/// - along the outward normal w a point moves by at most e_n = e·(|w_x| + |w_y| + |w_z|), as a
///   vector by at most e_v = e·√3;
/// - a centroid (the mean of the same points) moves by at most e_v, along w by at most e_n;
/// - a plane fit's slope along an axis over which the field extends L changes by at most
///   Σ|x_i − x̄|·e_n / Σ(x_i − x̄)², which for points spread uniformly over L is (L/4)/(L²/12)·e_n
///   = 3·e_n/L rad (the worst case: every error at its bound, with the sign of x_i − x̄);
/// - tilts are differences of two epochs' normals: 2·3·e_n/L; the angle between the normals
///   combines both tilt components: √2 times that;
/// - offset = w_ref · (c_cur − c_ref): 2·e_n from the centroids, plus |c_cur − c_ref| times the
///   reference normal's rotation (≤ √2·3·e_n/L);
/// - change N = D·tan α + s: D·(angle tolerance) (tan α ≈ α for these small angles, with 1 %
///   margin for tan's slope) + 2·e_v for the centroid distance s.
///
/// This holds while both formats put the same points into each field and use the same ones (the
/// test checks the counts first): a point crossing a field edge or a clipping threshold would move
/// a centroid by up to (field size)/N instead.
fn tolerance(format: &str, field: &Value) -> Tolerance {
    let e = rounding_m(format) + rounding_m("las");
    let w = outward();
    let e_n = e * (w[0].abs() + w[1].abs() + w[2].abs());
    let e_v = e * 3f64.sqrt();
    let gon_per_rad = 200.0 / std::f64::consts::PI;
    let slope_rad = 3.0 * e_n / FIELD_M;
    let tilt_rad = 2.0 * slope_rad;
    let angle_rad = std::f64::consts::SQRT_2 * tilt_rad;
    let s = field["centroid_distance_m"].as_f64().unwrap();
    let d = field["diagonal_m"].as_f64().unwrap();
    Tolerance {
        offset_m: 2.0 * e_n + s * std::f64::consts::SQRT_2 * slope_rad,
        tilt_gon: tilt_rad * gon_per_rad,
        angle_gon: angle_rad * gon_per_rad,
        change_n_m: 1.01 * d * angle_rad + 2.0 * e_v,
    }
}

/// Compares every field of `got` (an analysis of the `format` pair) with the LAS pair's `want`.
fn assert_same_fields(format: &str, label: &str, want: &Value, got: &Value) {
    let wf = want["fields"].as_array().unwrap();
    let gf = got["fields"].as_array().unwrap();
    assert_eq!(wf.len(), gf.len(), "{label}: field count");
    // The largest |Δ| / tolerance seen, printed so a run shows the margin.
    let mut worst = (0.0f64, String::new());
    for (a, b) in wf.iter().zip(gf) {
        let id = a["id"].as_str().unwrap();
        assert_eq!(a["id"], b["id"], "{label}: field order");
        for key in ["status", "significant"] {
            assert_eq!(a[key], b[key], "{label} {id}: {key}");
        }
        for side in ["reference", "current"] {
            for key in ["points", "points_after_sor", "points_used"] {
                assert_eq!(a[side][key], b[side][key], "{label} {id}: {side}.{key}");
            }
        }
        if a["status"] != "ok" {
            continue;
        }
        let t = tolerance(format, a);
        for (key, tol) in [
            ("offset_m", t.offset_m),
            ("tilt_u_gon", t.tilt_gon),
            ("tilt_v_gon", t.tilt_gon),
            ("angle_gon", t.angle_gon),
            ("change_n_m", t.change_n_m),
        ] {
            let (x, y) = (a[key].as_f64().unwrap(), b[key].as_f64().unwrap());
            if (x - y).abs() / tol >= worst.0 {
                worst = (
                    (x - y).abs() / tol,
                    format!("{id} {key}: |Δ| {:.3e} of {tol:.3e}", (x - y).abs()),
                );
            }
            assert!(
                (x - y).abs() <= tol,
                "{label} {id}: {key} {y} vs LAS {x} (|Δ| {} > tolerance {tol})",
                (x - y).abs()
            );
        }
    }
    eprintln!(
        "{label}: largest |Δ|/tolerance {:.2e} ({})",
        worst.0, worst.1
    );
}

#[test]
fn every_format_gives_the_las_results() {
    let dir = tempfile::tempdir().unwrap();
    let mut pairs = Vec::new();
    for format in FORMATS {
        let r = simulate(dir.path(), &format!("ref_{format}"), format, false, 11, &[]);
        let c = simulate(
            dir.path(),
            &format!("cur_{format}"),
            format,
            true,
            12,
            &["--tilt", "000_001:u:0.3", "--offset", "001_002:0.005"],
        );
        pairs.push((format, r, c));
    }

    // `info`: the format's name and the truth's point count and (E57/PTX) scanner position.
    for (format, r, c) in &pairs {
        for path in [r, c] {
            let truth_file = path.with_file_name(format!(
                "{}.truth.json",
                path.file_stem().unwrap().to_string_lossy()
            ));
            let truth: Value =
                serde_json::from_str(&std::fs::read_to_string(truth_file).unwrap()).unwrap();
            assert_eq!(truth["format"], *format);
            let info = run_json(damwatch().args(["info", "--format", "json"]).arg(path));
            assert_eq!(info["format"], *format, "{}", path.display());
            assert_eq!(
                info["points"],
                truth["counts"]["total"],
                "{}: points",
                path.display()
            );
            if matches!(*format, "e57" | "ptx") {
                let origin = info["scans"][0]["origin"].as_array().unwrap();
                for k in 0..3 {
                    // The PTX header prints the position with 6 decimals (≤ 0.5 µm).
                    let (o, s) = (
                        origin[k].as_f64().unwrap(),
                        truth["scanner"][k].as_f64().unwrap(),
                    );
                    assert!(
                        (o - s).abs() <= 0.5e-6,
                        "{}: scanner {o} vs {s}",
                        path.display()
                    );
                }
            }
        }
    }

    let (_, lr, lc) = &pairs[0];
    let las = analyze(lr, lc, true);
    // The comparison is only worth something if the LAS pair finds the simulated changes: the
    // 0.3 gon tilt within 4σ (σ ≈ 0.007 gon for ~4 500 points with 3 mm noise per epoch).
    let fields = las["fields"].as_array().unwrap();
    assert_eq!(fields.len(), 8, "8 m × 4 m in 2 m fields");
    let tilted = fields.iter().find(|f| f["id"] == "000_001").unwrap();
    let tu = tilted["tilt_u_gon"].as_f64().unwrap();
    assert!(
        (tu - 0.3).abs() <= 4.0 * tilted["sigma_tilt_u_gon"].as_f64().unwrap(),
        "LAS tilt_u {tu}"
    );
    assert_eq!(tilted["significant"], true);
    assert!(
        fields.iter().all(|f| f["status"] == "ok"),
        "every field fits"
    );

    for (format, r, c) in &pairs[1..] {
        let got = analyze(r, c, true);
        assert_eq!(got["frame"]["orientation"], "outward", "{format}");
        assert_same_fields(format, format, &las, &got);
        if matches!(*format, "e57" | "ptx") {
            // The scanner stands 20 m in front of the wall: orienting toward it is outward, so
            // the results are the same without --outward.
            let got = analyze(r, c, false);
            assert_eq!(got["frame"]["orientation"], "scanner", "{format}");
            assert_same_fields(format, &format!("{format} (scanner)"), &las, &got);
        }
    }
}
