#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `damwatch simulate`: the written files are read back with the `las` crate directly and checked
//! against geometry derived here from the spec (not from the simulator's own truth), with
//! tolerances derived from the noise and the point counts.

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};

use assert_cmd::Command;
use chrono::{DateTime, TimeZone, Utc};
use damwatch::cluster::Rect;
use damwatch::simulate::{
    FieldDeformation, SimFormat, SimSpec, SurfaceKind, Vegetation, gps_adjusted_time, truth_path,
    utc_from_gps_adjusted, write_epoch,
};
use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use serde_json::Value;

/// LAS coordinate step, metres. Rounding to it adds a uniform error of variance q²/12 per axis.
const Q: f64 = 1e-4;

fn gon(rad: f64) -> f64 {
    rad * 200.0 / std::f64::consts::PI
}

fn rad(gon: f64) -> f64 {
    gon * std::f64::consts::PI / 200.0
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// The frame axes the brief defines, derived here independently: w from azimuth (north = +y,
/// clockwise to east = +x) and inclination; u = normalize(z × w); v = w × u.
fn axes(az_deg: f64, incl_deg: f64) -> [[f64; 3]; 3] {
    let (a, s) = (az_deg.to_radians(), incl_deg.to_radians());
    let w = [s.sin() * a.sin(), s.sin() * a.cos(), s.cos()];
    let h = (w[0] * w[0] + w[1] * w[1]).sqrt();
    let u = [-w[1] / h, w[0] / h, 0.0];
    let v = [
        w[1] * u[2] - w[2] * u[1],
        w[2] * u[0] - w[0] * u[2],
        w[0] * u[1] - w[1] * u[0],
    ];
    [u, v, w]
}

/// World point to (u, v, w) about `origin`.
fn local(p: [f64; 3], origin: [f64; 3], ax: &[[f64; 3]; 3]) -> [f64; 3] {
    let d = [p[0] - origin[0], p[1] - origin[1], p[2] - origin[2]];
    [dot(d, ax[0]), dot(d, ax[1]), dot(d, ax[2])]
}

struct Epoch {
    header: las::Header,
    xyz: Vec<[f64; 3]>,
    gps: Vec<f64>,
}

fn read(path: &Path) -> Epoch {
    let mut r = las::Reader::from_path(path).unwrap();
    let header = r.header().clone();
    let data = r.read_all().unwrap();
    let xyz: Vec<[f64; 3]> = data
        .x()
        .zip(data.y())
        .zip(data.z())
        .map(|((x, y), z)| [x, y, z])
        .collect();
    let gps: Vec<f64> = data.gps_time().unwrap().collect();
    Epoch { header, xyz, gps }
}

fn truth_json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(truth_path(path)).unwrap()).unwrap()
}

/// A 6 m × 4 m wall facing azimuth 30°, 2 cm spacing (about 60 000 points), 2 m fields.
fn wall() -> SimSpec {
    SimSpec {
        kind: SurfaceKind::Wall,
        azimuth_deg: 30.0,
        size_m: [6.0, 4.0],
        spacing_m: 0.02,
        field_size_m: [2.0, 2.0],
        ..SimSpec::default()
    }
}

fn write(spec: &SimSpec, dir: &Path, name: &str) -> PathBuf {
    let path = dir.join(name);
    let format = SimFormat::from_path(&path).unwrap();
    write_epoch(spec, &path, format).unwrap();
    path
}

/// Lattice nodes i·s (i = 0, 1, …, n−1 with (n−1)·s ≤ size) inside [a, b].
fn nodes_in(size: f64, s: f64, a: f64, b: f64) -> u64 {
    let n = (size / s + 1e-9).floor() as u64 + 1;
    (0..n)
        .map(|i| i as f64 * s)
        .filter(|&x| x >= a && x <= b)
        .count() as u64
}

/// Least squares w = c + a·(u − ū) + b·(v − v̄): returns ([a, b, c], [σa, σb, σc]) with the
/// textbook covariance s²(XᵀX)⁻¹ (the noise here is independent and normal, so it holds).
fn fit_plane(pts: &[[f64; 3]]) -> ([f64; 3], [f64; 3]) {
    let n = pts.len() as f64;
    let mu = pts.iter().map(|p| p[0]).sum::<f64>() / n;
    let mv = pts.iter().map(|p| p[1]).sum::<f64>() / n;
    let mut xtx = Matrix3::<f64>::zeros();
    let mut xty = Vector3::<f64>::zeros();
    for p in pts {
        let x = Vector3::new(p[0] - mu, p[1] - mv, 1.0);
        xtx += x * x.transpose();
        xty += x * p[2];
    }
    let inv = xtx.try_inverse().unwrap();
    let beta = inv * xty;
    let ss: f64 = pts
        .iter()
        .map(|p| {
            let r = p[2] - (beta[0] * (p[0] - mu) + beta[1] * (p[1] - mv) + beta[2]);
            r * r
        })
        .sum();
    let s2 = ss / (n - 3.0);
    (
        [beta[0], beta[1], beta[2]],
        [
            (s2 * inv[(0, 0)]).sqrt(),
            (s2 * inv[(1, 1)]).sqrt(),
            (s2 * inv[(2, 2)]).sqrt(),
        ],
    )
}

fn inside(r: &Rect, p: [f64; 3], shrink: f64) -> bool {
    p[0] > r.u0 + shrink && p[0] < r.u1 - shrink && p[1] > r.v0 + shrink && p[1] < r.v1 - shrink
}

#[test]
fn point_count_matches_the_lattice_minus_the_holes_and_holes_are_empty() {
    let dir = tempfile::tempdir().unwrap();
    let mut spec = wall();
    let window = Rect {
        u0: 1.0,
        v0: 1.0,
        u1: 2.5,
        v1: 2.2,
    };
    // A hole at the right edge as well, where jitter reflects at the boundary.
    let edge = Rect {
        u0: 5.0,
        v0: 0.0,
        u1: 6.0,
        v1: 1.0,
    };
    spec.holes = vec![window, edge];
    let path = write(&spec, dir.path(), "holes.las");
    let e = read(&path);

    // Each coordinate moves at most jitter·s/2 = 5 mm from its node, so a node farther than that
    // inside a hole is always dropped and a node farther than that outside is always kept: the
    // count lies between "all nodes minus the grown holes" and "all nodes minus the shrunk holes".
    let (s, j) = (spec.spacing_m, spec.jitter * spec.spacing_m / 2.0 + 1e-9);
    let all = nodes_in(6.0, s, 0.0, 6.0) * nodes_in(4.0, s, 0.0, 4.0);
    let in_hole = |r: &Rect, grow: f64| {
        nodes_in(6.0, s, r.u0 - grow, r.u1 + grow) * nodes_in(4.0, s, r.v0 - grow, r.v1 + grow)
    };
    let lo = all - in_hole(&window, j) - in_hole(&edge, j);
    let hi = all - in_hole(&window, -j) - in_hole(&edge, -j);
    let n = e.xyz.len() as u64;
    assert!(lo <= n && n <= hi, "{n} points, expected {lo}–{hi}");
    assert_eq!(e.header.number_of_points(), n);
    assert_eq!(truth_json(&path)["counts"]["total"].as_u64().unwrap(), n);

    // Holes are empty (shrunk by the LAS rounding, ≤ q·√3/2 in any direction), and the check is
    // not vacuous: points lie within 3 cm outside each hole's edges.
    let ax = axes(30.0, 90.0);
    let pts: Vec<[f64; 3]> = e.xyz.iter().map(|p| local(*p, spec.origin, &ax)).collect();
    for r in [&window, &edge] {
        let n_in = pts.iter().filter(|p| inside(r, **p, Q)).count();
        assert_eq!(n_in, 0, "{n_in} points inside hole {r:?}");
        let grown = Rect {
            u0: r.u0 - 0.03,
            v0: r.v0 - 0.03,
            u1: r.u1 + 0.03,
            v1: r.v1 + 0.03,
        };
        let ring = pts.iter().filter(|p| inside(&grown, **p, 0.0)).count();
        assert!(ring > 100, "only {ring} points around hole {r:?}");
    }
}

#[test]
fn points_cover_the_surface_and_header_bounds_match() {
    let dir = tempfile::tempdir().unwrap();
    let spec = wall();
    let path = write(&spec, dir.path(), "bounds.las");
    let e = read(&path);
    let ax = axes(30.0, 90.0);
    let (mut lo, mut hi) = ([f64::MAX; 3], [f64::MIN; 3]);
    for p in &e.xyz {
        let q = local(*p, spec.origin, &ax);
        for k in 0..3 {
            lo[k] = lo[k].min(q[k]);
            hi[k] = hi[k].max(q[k]);
        }
    }
    // (u, v) within [0, size] up to the rounding (≤ q·√3/2 < 2e-4 m); w within 7σ of the plane
    // (P(|z| > 7) ≈ 2.6e-12 per point).
    let r = 2e-4;
    assert!(lo[0] >= -r && hi[0] <= 6.0 + r, "u {}–{}", lo[0], hi[0]);
    assert!(lo[1] >= -r && hi[1] <= 4.0 + r, "v {}–{}", lo[1], hi[1]);
    assert!(
        lo[2] >= -7.0 * 0.003 && hi[2] <= 7.0 * 0.003,
        "w {}–{}",
        lo[2],
        hi[2]
    );
    // The corner is at the origin: ~200 edge points each fall within 2 mm of the edge with
    // probability 0.4 (jitter ±5 mm reflected), so missing it has probability 0.6^200.
    assert!(lo[0] < 0.002 && lo[1] < 0.002 && hi[0] > 5.998 && hi[1] > 3.998);

    let b = e.header.bounds();
    let mins = [0, 1, 2].map(|k| e.xyz.iter().map(|p| p[k]).fold(f64::MAX, f64::min));
    let maxs = [0, 1, 2].map(|k| e.xyz.iter().map(|p| p[k]).fold(f64::MIN, f64::max));
    // The header encloses the data; the writer rounds its bounds outward to the 0.1 mm grid, so
    // they may lie one step (plus round-off) outside the points.
    for (k, (bl, bh)) in [(b.min.x, b.max.x), (b.min.y, b.max.y), (b.min.z, b.max.z)]
        .into_iter()
        .enumerate()
    {
        let ok = bl <= mins[k] + 1e-9
            && bl >= mins[k] - 1.01 * Q
            && bh >= maxs[k] - 1e-9
            && bh <= maxs[k] + 1.01 * Q;
        assert!(
            ok,
            "axis {k}: header {bl}–{bh}, data {}–{}",
            mins[k], maxs[k]
        );
    }
    // LAS 1.4, point format 6, 0.1 mm scale, offsets within a metre or two of the data minimum.
    assert_eq!(e.header.version(), las::Version::new(1, 4));
    assert_eq!(e.header.point_format().to_u8().unwrap(), 6);
    let t = e.header.transforms();
    for (k, tr) in [t.x, t.y, t.z].into_iter().enumerate() {
        assert_eq!(tr.scale, Q);
        assert!(
            (mins[k] - tr.offset).abs() < 2.0,
            "offset {k}: {}",
            tr.offset
        );
    }
}

#[test]
fn truth_json_holds_the_spec_the_frame_and_every_field() {
    let dir = tempfile::tempdir().unwrap();
    let mut spec = wall();
    spec.seed = 42;
    spec.deformations.insert(
        "001_002".into(),
        FieldDeformation {
            tilt_u_gon: 0.25,
            offset_m: -0.004,
            ..Default::default()
        },
    );
    let path = write(&spec, dir.path(), "truth.las");
    assert_eq!(truth_path(&path), dir.path().join("truth.truth.json"));
    let t = truth_json(&path);
    assert_eq!(t["spec"]["seed"], 42);
    assert_eq!(t["spec"]["kind"], "wall");
    assert_eq!(t["file"], "truth.las");
    assert_eq!(t["format"], "las");

    let ax = axes(30.0, 90.0);
    for (name, k) in [("u", 0), ("v", 1), ("w", 2)] {
        for i in 0..3 {
            let got = t["frame"][name][i].as_f64().unwrap();
            assert!((got - ax[k][i]).abs() < 1e-12, "{name}[{i}] = {got}");
        }
    }
    assert_eq!(t["frame"]["origin"], serde_json::json!(spec.origin));
    assert_eq!(t["field_size_m"], serde_json::json!([2.0, 2.0]));
    // Default scanner: 20 m in front of the centre (3, 2) of the surface.
    for i in 0..3 {
        let want = spec.origin[i] + 3.0 * ax[0][i] + 2.0 * ax[1][i] + 20.0 * ax[2][i];
        assert!((t["scanner"][i].as_f64().unwrap() - want).abs() < 1e-9);
    }

    // 6 m × 4 m in 2 m fields: rows 000–001 along v, columns 000–002 along u.
    let fields = t["fields"].as_object().unwrap();
    let ids: Vec<&String> = fields.keys().collect();
    assert_eq!(
        ids,
        [
            "000_000", "000_001", "000_002", "001_000", "001_001", "001_002"
        ]
    );
    let f = &fields["001_002"];
    assert_eq!(f["tilt_u_gon"], 0.25);
    assert_eq!(f["tilt_v_gon"], 0.0);
    assert_eq!(f["offset_m"], -0.004);
    assert_eq!(f["bulge_m"], 0.0);
    assert_eq!(
        f["rect"],
        serde_json::json!({"u0": 4.0, "v0": 2.0, "u1": 6.0, "v1": 4.0})
    );
    for (id, f) in fields.iter().filter(|(id, _)| *id != "001_002") {
        for k in ["tilt_u_gon", "tilt_v_gon", "offset_m", "bulge_m"] {
            assert_eq!(f[k], 0.0, "{id}.{k}");
        }
    }
    let n = read(&path).xyz.len() as u64;
    assert_eq!(t["counts"]["total"].as_u64().unwrap(), n);
    assert_eq!(t["counts"]["surface"].as_u64().unwrap(), n);
}

#[test]
fn undeformed_points_lie_on_the_plane_with_the_requested_noise() {
    let dir = tempfile::tempdir().unwrap();
    let spec = wall();
    let path = write(&spec, dir.path(), "noise.laz");
    let e = read(&path);
    let ax = axes(30.0, 90.0);
    let w: Vec<f64> = e
        .xyz
        .iter()
        .map(|p| local(*p, spec.origin, &ax)[2])
        .collect();
    let n = w.len() as f64;
    let mean = w.iter().sum::<f64>() / n;
    let sd = (w.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
    // Rounding adds q²/12 per axis; along the unit normal the three add up to q²/12.
    let sigma = (0.003f64.powi(2) + Q * Q / 12.0).sqrt();
    // Mean: 4 standard errors σ/√N. Sample SD of normal data: standard error σ/√(2(N−1)).
    assert!(mean.abs() < 4.0 * sigma / n.sqrt(), "mean w {mean}");
    let tol = 4.0 * sigma / (2.0 * (n - 1.0)).sqrt();
    assert!((sd - sigma).abs() < tol, "σ {sd} vs {sigma} ± {tol}");
}

#[test]
fn tilted_fields_have_the_requested_slopes() {
    let dir = tempfile::tempdir().unwrap();
    let mut spec = wall();
    spec.deformations.insert(
        "001_001".into(),
        FieldDeformation {
            tilt_u_gon: 0.5,
            ..Default::default()
        },
    );
    spec.deformations.insert(
        "000_002".into(),
        FieldDeformation {
            tilt_v_gon: -0.3,
            ..Default::default()
        },
    );
    let path = write(&spec, dir.path(), "tilt.las");
    let e = read(&path);
    let ax = axes(30.0, 90.0);
    let pts: Vec<[f64; 3]> = e.xyz.iter().map(|p| local(*p, spec.origin, &ax)).collect();
    let field = |r: Rect| -> Vec<[f64; 3]> {
        // Shrunk by the rounding so that no neighbour's point counts.
        pts.iter().copied().filter(|p| inside(&r, *p, Q)).collect()
    };
    let rect = |row: f64, col: f64| Rect {
        u0: 2.0 * col,
        v0: 2.0 * row,
        u1: 2.0 * col + 2.0,
        v1: 2.0 * row + 2.0,
    };
    // w = c + a·u + b·v: a tilt about u is b = tan θ (upper part outward for θ > 0); a tilt about
    // v is a = −tan φ. Each slope within 4 of its standard errors (s²(XᵀX)⁻¹, ≈ 5e-5 rad here).
    let check = |pts: &[[f64; 3]], tu_gon: f64, tv_gon: f64, what: &str| {
        assert!(pts.len() > 9000, "{what}: {} points", pts.len());
        let (beta, se) = fit_plane(pts);
        let got_u = gon(beta[1].atan());
        let got_v = gon((-beta[0]).atan());
        let (tol_u, tol_v) = (4.0 * gon(se[1]), 4.0 * gon(se[0]));
        assert!(
            (got_u - tu_gon).abs() < tol_u,
            "{what}: tilt u {got_u} gon vs {tu_gon} ± {tol_u}"
        );
        assert!(
            (got_v - tv_gon).abs() < tol_v,
            "{what}: tilt v {got_v} gon vs {tv_gon} ± {tol_v}"
        );
        // The tilt pivots on the field's centre: the plane's w there stays 0 (± 4 σ_c).
        assert!(beta[2].abs() < 4.0 * se[2], "{what}: offset {}", beta[2]);
    };
    check(&field(rect(1.0, 1.0)), 0.5, 0.0, "001_001");
    check(&field(rect(0.0, 2.0)), 0.0, -0.3, "000_002");
    check(&field(rect(1.0, 0.0)), 0.0, 0.0, "001_000");
    // The tilt is what it claims to be in metres: over the 2 m field, tan(0.5 gon)·2 m ≈ 15.7 mm
    // from bottom to top (fit residual SD ≈ σ, so a 4σ/√(N/10) band on each strip mean).
    let f = field(rect(1.0, 1.0));
    let strip = |v0: f64, v1: f64| {
        let s: Vec<f64> = f
            .iter()
            .filter(|p| p[1] > v0 && p[1] < v1)
            .map(|p| p[2])
            .collect();
        (s.iter().sum::<f64>() / s.len() as f64, s.len() as f64)
    };
    let (top, nt) = strip(3.9, 4.0);
    let (bottom, nb) = strip(2.0, 2.1);
    let want = rad(0.5).tan() * 1.9; // strip centres are 1.9 m apart
    let tol = 4.0 * 0.003 * (1.0 / nt + 1.0 / nb).sqrt();
    assert!(
        (top - bottom - want).abs() < tol,
        "{} vs {want}",
        top - bottom
    );
}

#[test]
fn a_bulge_is_a_centred_dome_a_plane_barely_sees() {
    let dir = tempfile::tempdir().unwrap();
    let mut spec = wall();
    spec.noise_m = 0.001;
    let a = 0.02;
    spec.deformations.insert(
        "000_001".into(),
        FieldDeformation {
            bulge_m: a,
            ..Default::default()
        },
    );
    let path = write(&spec, dir.path(), "bulge.las");
    let t = truth_json(&path);
    assert_eq!(t["fields"]["000_001"]["plane_offset_m"], a / 4.0);
    let e = read(&path);
    let ax = axes(30.0, 90.0);
    let f: Vec<[f64; 3]> = e
        .xyz
        .iter()
        .map(|p| local(*p, spec.origin, &ax))
        .filter(|p| p[0] > 2.0 + Q && p[0] < 4.0 - Q && p[1] > Q && p[1] < 2.0 - Q)
        .collect();
    let n = f.len() as f64;
    // The mean of cos²·cos² over the square is 1/4; sampling it on a ~100 × 100 jittered lattice
    // errs by O(1/100) of it, noise by σ/√N.
    let mean = f.iter().map(|p| p[2]).sum::<f64>() / n;
    let tol = a / 4.0 * 0.02 + 4.0 * 0.001 / n.sqrt();
    assert!((mean - a / 4.0).abs() < tol, "mean {mean} vs {}", a / 4.0);
    // Symmetric: the fitted plane does not tilt (4 standard errors).
    let (beta, se) = fit_plane(&f);
    assert!(beta[0].abs() < 4.0 * se[0] && beta[1].abs() < 4.0 * se[1]);
    // Peak A at the centre: within 5 cm of it the dome is ≥ A·cos⁴(π·0.05/2) ≥ 0.987 A.
    let near: Vec<f64> = f
        .iter()
        .filter(|p| (p[0] - 3.0).hypot(p[1] - 1.0) < 0.05)
        .map(|p| p[2])
        .collect();
    let m = near.iter().sum::<f64>() / near.len() as f64;
    let tol = 4.0 * 0.001 / (near.len() as f64).sqrt();
    assert!(m > 0.987 * a - tol && m < a + tol, "centre {m}");
    // Zero at the edges: within 2 cm of the left edge, dome ≤ A·sin²(π·0.02/2) ≈ 1e-3·A.
    let edge: Vec<f64> = f.iter().filter(|p| p[0] < 2.02).map(|p| p[2]).collect();
    let m = edge.iter().sum::<f64>() / edge.len() as f64;
    assert!(m.abs() < 1e-3 * a + 4.0 * 0.001 / (edge.len() as f64).sqrt());
}

#[test]
fn slope_has_the_requested_inclination_and_azimuth() {
    let dir = tempfile::tempdir().unwrap();
    let spec = SimSpec {
        kind: SurfaceKind::Slope,
        slope_deg: 25.0,
        azimuth_deg: 120.0,
        size_m: [6.0, 4.0],
        spacing_m: 0.02,
        noise_m: 0.005,
        ..SimSpec::default()
    };
    let path = write(&spec, dir.path(), "slope.laz");
    let e = read(&path);
    // Orthogonal least squares: the normal is the covariance's least eigenvector.
    let n = e.xyz.len() as f64;
    let c = e.xyz[0];
    let d: Vec<[f64; 3]> = e
        .xyz
        .iter()
        .map(|p| [p[0] - c[0], p[1] - c[1], p[2] - c[2]])
        .collect();
    let m = [0, 1, 2].map(|k| d.iter().map(|p| p[k]).sum::<f64>() / n);
    let mut cov = Matrix3::<f64>::zeros();
    for p in &d {
        let x = Vector3::new(p[0] - m[0], p[1] - m[1], p[2] - m[2]);
        cov += x * x.transpose() / n;
    }
    let eig = SymmetricEigen::new(cov);
    let k = eig.eigenvalues.imin();
    let mut nrm = eig.eigenvectors.column(k).into_owned();
    if nrm[2] < 0.0 {
        nrm = -nrm;
    }
    let incl = nrm[2].acos().to_degrees();
    let az = nrm[0].atan2(nrm[1]).to_degrees().rem_euclid(360.0);
    // The normal's angular error along each in-plane axis is σ/(√N·L/√12) (L the side: 6 m and
    // 4 m; take the shorter). 4 of those; the azimuth error is that divided by sin(inclination).
    let se = (0.005 / (n.sqrt() * 4.0 / 12f64.sqrt())).to_degrees();
    assert!(
        (incl - 25.0).abs() < 4.0 * se,
        "inclination {incl}° ± {}",
        4.0 * se
    );
    let tol_az = 4.0 * se / 25f64.to_radians().sin();
    assert!((az - 120.0).abs() < tol_az, "azimuth {az}° ± {tol_az}");

    // The truth's v goes up the slope, u is horizontal, and both match the definition.
    let t = truth_json(&path);
    let ax = axes(120.0, 25.0);
    for (name, k) in [("u", 0), ("v", 1), ("w", 2)] {
        for i in 0..3 {
            assert!((t["frame"][name][i].as_f64().unwrap() - ax[k][i]).abs() < 1e-12);
        }
    }
    assert!(ax[1][2] > 0.0 && ax[0][2] == 0.0);
    // And the points span 6 m × 4 m in that frame.
    let q: Vec<[f64; 3]> = e.xyz.iter().map(|p| local(*p, spec.origin, &ax)).collect();
    let umax = q.iter().map(|p| p[0]).fold(f64::MIN, f64::max);
    let vmax = q.iter().map(|p| p[1]).fold(f64::MIN, f64::max);
    assert!((umax - 6.0).abs() < 0.002 && (vmax - 4.0).abs() < 0.002);
}

#[test]
fn vegetation_and_birds_follow_their_fractions() {
    let dir = tempfile::tempdir().unwrap();
    let mut spec = wall();
    spec.noise_m = 0.001;
    let patch = Rect {
        u0: 1.0,
        v0: 1.0,
        u1: 3.0,
        v1: 3.0,
    };
    spec.vegetation = vec![Vegetation {
        rect: patch,
        fraction: 0.3,
    }];
    spec.birds = 0.01;
    let path = write(&spec, dir.path(), "outliers.las");
    let t = truth_json(&path);
    let veg = t["counts"]["vegetation"].as_u64().unwrap();
    let birds = t["counts"]["birds"].as_u64().unwrap();
    let e = read(&path);
    let ax = axes(30.0, 90.0);
    let q: Vec<[f64; 3]> = e.xyz.iter().map(|p| local(*p, spec.origin, &ax)).collect();
    let n = q.len() as f64;
    let n_patch = q.iter().filter(|p| inside(&patch, **p, -Q)).count() as f64;

    // Binomial counts, 4 standard deviations. Plants grow only where no bird is (1 % of the
    // points are birds), so plants are 0.3·0.99 of the patch.
    let binom = |got: u64, n: f64, p: f64, what: &str| {
        let tol = 4.0 * (n * p * (1.0 - p)).sqrt();
        assert!(
            (got as f64 - n * p).abs() < tol,
            "{what}: {got} vs {} ± {tol}",
            n * p
        );
    };
    binom(birds, n, 0.01, "birds");
    binom(veg, n_patch, 0.3 * 0.99, "vegetation");

    // In the file: birds sit 0.5–5 m out, plants 0.02–0.3 m, the rest within the noise. With
    // σ = 1 mm, 10σ separates them: thresholds 0.01 m and 0.4 m.
    let flying = q.iter().filter(|p| p[2] > 0.4).count() as u64;
    let plants = q.iter().filter(|p| p[2] > 0.01 && p[2] <= 0.4).count() as u64;
    assert_eq!(flying, birds);
    assert_eq!(plants, veg);
    assert!(
        q.iter()
            .filter(|p| p[2] > 0.01 && p[2] <= 0.4)
            .all(|p| inside(&patch, *p, -Q))
    );
    assert!(q.iter().all(|p| p[2] > -0.01 && p[2] < 5.01));
}

#[test]
fn same_seed_gives_identical_files_and_another_seed_other_points() {
    let dir = tempfile::tempdir().unwrap();
    let mut spec = wall();
    spec.size_m = [4.0, 2.0];
    spec.birds = 0.001;
    for ext in ["las", "laz"] {
        let a = write(&spec, dir.path(), &format!("a.{ext}"));
        let b = write(&spec, dir.path(), &format!("b.{ext}"));
        assert_eq!(
            std::fs::read(&a).unwrap(),
            std::fs::read(&b).unwrap(),
            "{ext}"
        );
        let (mut ta, mut tb) = (truth_json(&a), truth_json(&b));
        ta["file"] = Value::Null;
        tb["file"] = Value::Null;
        assert_eq!(ta, tb);
    }
    let mut other = spec.clone();
    other.seed = spec.seed + 1;
    let c = write(&other, dir.path(), "c.las");
    let pa = read(&dir.path().join("a.las")).xyz;
    let pc = read(&c).xyz;
    let key = |p: &[f64; 3]| p.map(|x| (x / Q).round() as i64);
    let set: HashSet<[i64; 3]> = pa.iter().map(key).collect();
    let shared = pc.iter().filter(|p| set.contains(&key(p))).count();
    // Two independent jitters coincide on a 0.1 mm grid in all three axes with probability
    // ~(1e-4/0.01)²·(1e-4/0.003) per node, about 1e-4 per point: 20 000 points share ~2 at most.
    assert!(shared < 20, "{shared} of {} points shared", pc.len());
}

#[test]
fn gps_time_decodes_back_to_acquired_at() {
    let dir = tempfile::tempdir().unwrap();
    let mut spec = wall();
    spec.size_m = [2.0, 2.0];
    let t: DateTime<Utc> = Utc.with_ymd_and_hms(2024, 5, 1, 12, 34, 56).unwrap();
    spec.acquired_at = t;
    let path = write(&spec, dir.path(), "time.laz");
    let e = read(&path);
    assert!(e.header.gps_time_type().is_standard());
    // Adjusted standard GPS time = GPS seconds − 1e9; GPS = UTC + 18 s (since 2017), and the GPS
    // epoch 1980-01-06T00:00:00Z is Unix time 315 964 800.
    let want = (t.timestamp() - 315_964_800 + 18) as f64 - 1e9;
    assert!(e.gps.iter().all(|&g| g == want), "{} vs {want}", e.gps[0]);
    let back = (e.gps[0] + 1e9) as i64 + 315_964_800 - 18;
    assert_eq!(back, t.timestamp());
    // The library's own pair agrees, and before 2017 uses fewer leap seconds (15 in 2010).
    assert_eq!(utc_from_gps_adjusted(e.gps[0]), Some(t));
    let t2010 = Utc.with_ymd_and_hms(2010, 3, 1, 0, 0, 0).unwrap();
    assert_eq!(
        gps_adjusted_time(t2010),
        (t2010.timestamp() - 315_964_800 + 15) as f64 - 1e9
    );
    assert_eq!(utc_from_gps_adjusted(gps_adjusted_time(t2010)), Some(t2010));
    // The header's creation date is the acquisition day (keeps files reproducible).
    assert_eq!(e.header.date(), Some(t.date_naive()));
}

#[test]
fn generation_is_lazy_and_the_point_source_matches() {
    // 1 km × 1 km at 2 cm is 2.5·10⁹ points: taking a few must not build the epoch.
    let spec = SimSpec {
        size_m: [1000.0, 1000.0],
        ..wall()
    };
    let first: Vec<[f64; 3]> = spec.points().unwrap().take(1000).collect();
    assert_eq!(first.len(), 1000);

    // The Replay source (what analyses read) yields the same points in the same order.
    use damwatch::cloud::{PointChunk, spill::Replay};
    let small = SimSpec {
        size_m: [2.0, 1.0],
        ..wall()
    };
    let sim = small.prepare().unwrap();
    let direct: Vec<[f64; 3]> = sim.points().collect();
    let mut src = sim.open().unwrap();
    assert_eq!(src.info().scans[0].origin, Some(sim.scanner()));
    let mut chunk = PointChunk::default();
    let mut streamed = Vec::new();
    while src.next_chunk(&mut chunk, 777).unwrap() {
        assert!(chunk.xyz.len() <= 777);
        streamed.extend_from_slice(&chunk.xyz);
    }
    assert_eq!(direct, streamed);
}

#[test]
fn the_file_holds_exactly_the_iterators_points() {
    // Rows of 5 001 nodes span two random-stream tiles (4 096 nodes each), and the writer makes
    // tiles in parallel: the file must still list the iterator's points, in its order, each
    // within half a LAS step per axis.
    let dir = tempfile::tempdir().unwrap();
    let spec = SimSpec {
        size_m: [100.0, 0.4],
        birds: 0.01,
        holes: vec![Rect {
            u0: 80.0,
            v0: 0.1,
            u1: 85.0,
            v1: 0.3,
        }],
        ..wall()
    };
    let path = write(&spec, dir.path(), "tiles.las");
    let file = read(&path).xyz;
    let iter: Vec<[f64; 3]> = spec.points().unwrap().collect();
    assert_eq!(file.len(), iter.len());
    for (a, b) in file.iter().zip(&iter) {
        for k in 0..3 {
            assert!((a[k] - b[k]).abs() <= Q / 2.0 + 1e-9, "{a:?} vs {b:?}");
        }
    }
}

#[test]
fn damwatch_analysis_recovers_the_known_deformations() {
    use damwatch::analyze::{AnalysisOptions, analyze};
    use damwatch::cluster::{CompareParams, FitParams, Layout, frame::FrameOptions};
    let reference = wall();
    let mut current = wall();
    current.seed = 2;
    let defs: BTreeMap<&str, FieldDeformation> = [
        (
            "001_001",
            FieldDeformation {
                tilt_u_gon: 0.5,
                ..Default::default()
            },
        ),
        (
            "000_002",
            FieldDeformation {
                tilt_v_gon: 0.4,
                ..Default::default()
            },
        ),
        (
            "000_000",
            FieldDeformation {
                offset_m: 0.01,
                ..Default::default()
            },
        ),
    ]
    .into_iter()
    .collect();
    for (id, d) in &defs {
        current.deformations.insert((*id).to_string(), *d);
    }
    let r = reference.prepare().unwrap();
    let c = current.prepare().unwrap();
    let opts = AnalysisOptions {
        frame: FrameOptions {
            outward: Some(r.frame().w),
            ..Default::default()
        },
        layout: Layout::square(2.0),
        fit: FitParams::default(),
        compare: CompareParams::default(),
        c2c: false,
    };
    let a = analyze(&r, &c, &opts).unwrap();
    assert_eq!(a.grid.fields.len(), 6);
    // Per field about 10 000 points per epoch at σ = 3 mm: a tilt's standard error is
    // σ/(√N·L/√12) ≈ 5e-5 rad ≈ 0.0033 gon per epoch, ×√2 for the difference; the offset's is
    // σ·√(2/N) ≈ 4e-5 m. 5 of those allow for the frame's own small fitting error.
    let (se_tilt, se_off) = (
        gon(0.003 / (100.0 * 2.0 / 12f64.sqrt())) * 2f64.sqrt(),
        4.3e-5,
    );
    for f in &a.comparison.fields {
        let d = defs.get(f.id.as_str()).copied().unwrap_or_default();
        assert!(
            (f.tilt_u_gon - d.tilt_u_gon).abs() < 5.0 * se_tilt,
            "{}: tilt_u {} vs {}",
            f.id,
            f.tilt_u_gon,
            d.tilt_u_gon
        );
        assert!(
            (f.tilt_v_gon - d.tilt_v_gon).abs() < 5.0 * se_tilt,
            "{}: tilt_v {} vs {}",
            f.id,
            f.tilt_v_gon,
            d.tilt_v_gon
        );
        assert!(
            (f.offset_m - d.offset_m).abs() < 5.0 * se_off,
            "{}: offset {} vs {}",
            f.id,
            f.offset_m,
            d.offset_m
        );
    }
}

fn damwatch() -> Command {
    Command::cargo_bin("damwatch").unwrap()
}

#[test]
fn cli_writes_laz_with_negative_origin_and_azimuth() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("cli.laz");
    damwatch()
        .args([
            "simulate",
            "--size",
            "4x2",
            "--spacing",
            "0.04",
            "--origin",
            "-100,-200,-5",
            "--azimuth",
            "-45",
            "--tilt",
            "000_001:u:0.1",
            "--offset",
            "000_000:-0.002",
            "--bulge",
            "000_001:0.01",
            "--acquired-at",
            "2024-05-01T12:00:00Z",
            "--seed",
            "9",
        ])
        .arg("--out")
        .arg(&out)
        .assert()
        .success()
        .stdout(predicates::str::contains("points"));
    let e = read(&out);
    let t = truth_json(&out);
    assert_eq!(t["counts"]["total"].as_u64().unwrap(), e.xyz.len() as u64);
    assert_eq!(
        t["spec"]["origin"],
        serde_json::json!([-100.0, -200.0, -5.0])
    );
    assert_eq!(t["spec"]["azimuth_deg"], -45.0);
    assert_eq!(t["spec"]["deformations"]["000_000"]["offset_m"], -0.002);
    assert_eq!(t["spec"]["deformations"]["000_001"]["tilt_u_gon"], 0.1);
    assert_eq!(t["spec"]["acquired_at"], "2024-05-01T12:00:00Z");
    assert!(e.header.point_format().is_compressed);
    // The corner at (−100, −200, −5): every point within the 4 m × 2 m surface around it.
    let ax = axes(-45.0, 90.0);
    assert!(e.xyz.iter().all(|p| {
        let q = local(*p, [-100.0, -200.0, -5.0], &ax);
        q[0] > -1e-3 && q[0] < 4.001 && q[1] > -1e-3 && q[1] < 2.001 && q[2].abs() < 0.05
    }));
    // No temporary file left behind.
    let names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), 2, "{names:?}");
}

#[test]
fn cli_reads_a_spec_file_and_applies_overrides() {
    let dir = tempfile::tempdir().unwrap();
    let spec = dir.path().join("spec.json");
    std::fs::write(
        &spec,
        r#"{"kind": "slope", "slope_deg": 40, "size_m": [2, 2], "spacing_m": 0.05, "seed": 3,
            "deformations": {"000_000": {"offset_m": 0.01}}}"#,
    )
    .unwrap();
    let out = dir.path().join("s.las");
    damwatch()
        .args([
            "simulate",
            "--seed",
            "5",
            "--offset",
            "000_000:0.02",
            "--spec",
        ])
        .arg(&spec)
        .arg("--out")
        .arg(&out)
        .assert()
        .success();
    let t = truth_json(&out);
    assert_eq!(t["spec"]["kind"], "slope");
    assert_eq!(t["spec"]["slope_deg"], 40.0);
    assert_eq!(t["spec"]["seed"], 5);
    assert_eq!(t["fields"]["000_000"]["offset_m"], 0.02);

    // An unknown key names the file and the key.
    std::fs::write(&spec, r#"{"sise_m": [2, 2]}"#).unwrap();
    damwatch()
        .args(["simulate", "--spec"])
        .arg(&spec)
        .arg("--out")
        .arg(dir.path().join("bad.las"))
        .assert()
        .failure()
        .stderr(predicates::str::contains("spec.json"))
        .stderr(predicates::str::contains("sise_m"));
}

#[test]
fn cli_rejects_bad_arguments_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x.las");
    let cases: &[(&[&str], &str)] = &[
        (&["--size", "0x2"], "must be positive"),
        (
            &["--size", "4x2", "--tilt", "009_000:u:0.1"],
            "\"009_000\" is not in the grid",
        ),
        (&["--tilt", "000_000:w:0.1"], "tilt axis must be u or v"),
        (&["--tilt", "0_0:u:0.1"], "field id must be RRR_CCC"),
        (&["--offset", "000_000"], "expected FIELD:METRES"),
        (&["--vegetation", "1,2,3"], "U0,V0,U1,V1"),
        (&["--vegetation", "1,1,2,2:1.5"], "within 0–1"),
        (&["--hole", "3,1,2,2"], "U0 < U1"),
        (&["--birds", "2"], "birds must be within 0–1"),
        (&["--spacing", "0"], "spacing_m must be positive"),
        (&["--spacing", "0.0001", "--size", "1000x1000"], "more than"),
        (
            &["--kind", "slope", "--slope", "95"],
            "slope_deg must be within 0–90",
        ),
        (&["--origin", "1,2"], "expected X,Y,Z"),
        (&["--acquired-at", "yesterday"], "RFC 3339"),
        (
            &["--acquired-at", "1970-01-01T00:00:00Z"],
            "after the GPS epoch",
        ),
        (
            &["--tilt", "000_000:u:0.1", "--tilt", "000_000:u:0.2"],
            "given twice",
        ),
        (&["--format", "laz"], "contradicts"),
        (&["--kind", "dome"], "invalid value 'dome'"),
    ];
    for (args, msg) in cases {
        damwatch()
            .arg("simulate")
            .args(*args)
            .arg("--out")
            .arg(&out)
            .assert()
            .failure()
            .stderr(predicates::str::contains(*msg));
        assert!(!out.exists(), "{args:?} wrote a file");
    }
    damwatch()
        .args(["simulate", "--out"])
        .arg(dir.path().join("x.txt"))
        .assert()
        .failure()
        .stderr(predicates::str::contains("cannot tell the output format"));
    damwatch()
        .args(["simulate", "--size", "2x2"])
        .assert()
        .failure()
        .stderr(predicates::str::contains("--out"));
    damwatch()
        .args(["simulate", "--help"])
        .assert()
        .success()
        .stdout(predicates::str::contains("Examples:"))
        .stdout(predicates::str::contains("--tilt"));
}
