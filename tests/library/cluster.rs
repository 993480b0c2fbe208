//! The cluster algorithm against the paper's tables, against ground truth, and against
//! independent reference implementations of its pieces.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::common;

use std::collections::HashMap;

use common::{Deform, Surface};
use damwatch::analyze::{AnalysisOptions, analyze};
use damwatch::cloud::spill::MemoryCloud;
use damwatch::cluster::compare::{CompareParams, compare_field};
use damwatch::cluster::fit::{FieldFit, FieldStatus, OlsPlane};
use damwatch::cluster::frame::FrameOptions;
use damwatch::cluster::{FitParams, GON_PER_RAD, Layout, Surface as SurfaceKind, sor};

fn options(field: f64, outward: [f64; 3]) -> AnalysisOptions {
    AnalysisOptions {
        frame: FrameOptions {
            outward: Some(outward),
            ..Default::default()
        },
        layout: Layout::square(field),
        fit: FitParams {
            rms_max: 0.025,
            ..FitParams::default()
        },
        compare: CompareParams::default(),
        c2c: true,
    }
}

fn fit_from_print(id: &str, n: [f64; 3], c: [f64; 3], rms: f64) -> FieldFit {
    let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
    let n = [n[0] / len, n[1] / len, n[2] / len];
    FieldFit {
        id: id.into(),
        status: FieldStatus::Ok,
        reason: String::new(),
        points: 1000,
        points_after_sor: 1000,
        points_clipped: 0,
        sor_rounds: 0,
        points_used: 1000,
        fill: 1.0,
        coverage: 1.0,
        centroid: c,
        normal: n,
        centroid_frame: c,
        normal_frame: n,
        rms_m: rms,
        rms_initial_m: rms,
        lambda: [1.0, 1.0],
        ols: OlsPlane {
            cov: [[1e-8, 0.0, 0.0], [0.0, 1e-8, 0.0], [0.0, 0.0, 1e-6]],
            ..OlsPlane::default()
        },
    }
}

fn decimals(s: &str) -> i32 {
    s.split_once('.').map(|(_, d)| d.len() as i32).unwrap_or(0)
}

/// Table 6 of the paper from its Tables 4 and 5: the angle between the printed normals and the
/// distance between the printed centroids.
#[test]
fn paper_table_6_from_tables_4_and_5() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data");
    let fields = std::fs::read_to_string(dir.join("okrzei-wall-fields.csv")).unwrap();
    let changes = std::fs::read_to_string(dir.join("okrzei-wall-changes.csv")).unwrap();
    let mut cycles: HashMap<(String, String), (FieldFit, f64)> = HashMap::new();
    for line in fields.lines().skip(1) {
        let c: Vec<&str> = line.split(',').collect();
        let v = |i: usize| c[i].parse::<f64>().unwrap();
        let n = [v(2), v(3), v(4)];
        let norm = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        cycles.insert(
            (c[0].to_string(), c[1].to_string()),
            (fit_from_print(c[0], n, [v(6), v(7), v(8)], v(5)), norm),
        );
    }
    let mut checked = 0;
    for line in changes.lines().skip(1) {
        let c: Vec<&str> = line.split(',').collect();
        let (r, nr) = &cycles[&(c[0].to_string(), "1".to_string())];
        let (k, nk) = &cycles[&(c[0].to_string(), "2".to_string())];
        let cmp = compare_field(
            r,
            k,
            10.0,
            &CompareParams {
                change_max_m: 10.0,
                ..Default::default()
            },
        );
        // Bound on the angle: each printed component is the true unit normal's rounded to 4
        // decimals, |δᵢ| ≤ 5e-5, so |δ| ≤ √3·5e-5 and the printed vector's direction is off by at
        // most asin(|δ|/|n_printed|). Both normals contribute; the printed angle itself is
        // rounded to its last decimal.
        let d = 3f64.sqrt() * 5e-5;
        let bound_gon =
            ((d / nr).asin() + (d / nk).asin()) * GON_PER_RAD + 0.5 * 10f64.powi(-decimals(c[1]));
        let printed: f64 = c[1].parse().unwrap();
        assert!(
            (cmp.angle_gon - printed).abs() <= bound_gon,
            "{}: angle {:.5} gon vs printed {printed} (bound {bound_gon:.5})",
            c[0],
            cmp.angle_gon
        );
        // s to the printed millimetre: the centroid distance of the printed centroids, rounded
        // to 1 mm as the table prints it, is the table's value (|Δ| ≤ 0.5 mm, plus 1e-9 m so an
        // exact half rounds either way).
        let s: f64 = c[2].parse().unwrap();
        assert!(
            (cmp.centroid_distance_m - s).abs() <= 0.0005 + 1e-9,
            "{}: s {:.4} m vs printed {s}",
            c[0],
            cmp.centroid_distance_m
        );
        checked += 1;
    }
    assert_eq!(checked, 14);
}

/// Deformed wall: every field gets a known tilt or offset; the recovered values must lie within
/// their own 95 % uncertainty, and unchanged fields must be flagged at about the 5 % rate.
#[test]
fn ground_truth_wall_tilts_offsets_and_false_alarm_rate() {
    let mut wall = Surface::wall(37.0, [40.0, 10.0], 0.025, 0.003, 1.0);
    wall.origin = [500_100.0, 5_600_200.0, 120.0];
    wall.outliers = 0.005;
    ground_truth(wall, "wall", 1);
}

/// The same on a 30° slope (normal 30° from vertical) with rougher noise.
#[test]
fn ground_truth_slope_tilts_offsets_and_false_alarm_rate() {
    let t = 30f64.to_radians();
    let mut slope = Surface::with_normal(
        [0.3 * t.sin(), t.sin(), t.cos()],
        [40.0, 10.0],
        0.025,
        0.004,
        1.0,
    );
    slope.origin = [500_300.0, 5_600_100.0, 80.0];
    slope.outliers = 0.005;
    ground_truth(slope, "slope", 101);
}

fn ground_truth(mut wall: Surface, what: &str, seed: u64) {
    use rand::{Rng, SeedableRng};
    let field = wall.field;
    let (cols, rows) = (wall.size[0] as usize, wall.size[1] as usize);
    let reference = wall.points(seed);
    // Every fourth field deformed: tilts 0.02–0.5 gon about u or v, or an offset of 1–5 mm.
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed + 7);
    let mut truth: HashMap<String, Deform> = HashMap::new();
    for r in 0..rows {
        for c in 0..cols {
            let id = format!("{r:03}_{c:03}");
            let d = if (r * cols + c) % 4 == 0 {
                let g = rng.random_range(0.02..0.5) / GON_PER_RAD;
                match (r * cols + c) / 4 % 3 {
                    0 => Deform {
                        tilt_u: g,
                        ..Default::default()
                    },
                    1 => Deform {
                        tilt_v: -g,
                        ..Default::default()
                    },
                    _ => Deform {
                        offset: rng.random_range(0.001..0.005),
                        ..Default::default()
                    },
                }
            } else {
                Deform::default()
            };
            wall.deform.insert((c, r), d);
            truth.insert(id, d);
        }
    }
    let current = wall.points(seed + 1);
    // The grid is anchored at the wall's true corner (a configured origin), so the fields are
    // exactly the generator's: with the default (the minimum of the jittered points, a few mm
    // inside) every field would borrow a strip of its undeformed neighbour.
    let mut opts = options(field, wall.w);
    opts.frame.origin = Some(wall.origin);
    let a = analyze(
        &MemoryCloud::new(reference, None),
        &MemoryCloud::new(current, None),
        &opts,
    )
    .unwrap();
    assert_eq!(a.grid.fields.len(), cols * rows);
    let (mut n_def, mut cover_tilt, mut cover_off) = (0usize, 0usize, 0usize);
    let (mut n_undef, mut flagged) = (0usize, 0usize);
    for f in &a.comparison.fields {
        assert_eq!(f.status, FieldStatus::Ok, "{}: {}", f.id, f.reason);
        let t = truth[&f.id];
        let deformed = t.tilt_u != 0.0 || t.tilt_v != 0.0 || t.offset != 0.0;
        if deformed {
            n_def += 1;
            let tu = t.tilt_u * GON_PER_RAD;
            let tv = t.tilt_v * GON_PER_RAD;
            // 95 % two-sided: 1.96 σ of the reported (combined) uncertainty, per component.
            cover_tilt += usize::from((f.tilt_u_gon - tu).abs() <= 1.96 * f.sigma_tilt_u_gon);
            cover_tilt += usize::from((f.tilt_v_gon - tv).abs() <= 1.96 * f.sigma_tilt_v_gon);
            if std::env::var("DW_DEBUG").is_ok() {
                eprintln!(
                    "{} tu {:.4} z {:.2}  tv {:.4} z {:.2}  off {:.4} z {:.2}",
                    f.id,
                    tu,
                    (f.tilt_u_gon - tu) / f.sigma_tilt_u_gon,
                    tv,
                    (f.tilt_v_gon - tv) / f.sigma_tilt_v_gon,
                    t.offset,
                    (f.offset_m - t.offset) / f.sigma_offset_m
                );
            }
            if (f.offset_m - t.offset).abs() <= 1.96 * f.sigma_offset_m {
                cover_off += 1;
            }
            if t.tilt_u.abs() > 0.2 / GON_PER_RAD || t.tilt_v.abs() > 0.2 / GON_PER_RAD {
                // A 0.2 gon tilt over 1 m is 3 mm across the field, ~9 σ of the tilt: always seen.
                assert!(f.significant, "{}: tilt not detected: {:?}", f.id, f);
            }
        } else {
            n_undef += 1;
            flagged += usize::from(f.significant);
        }
    }
    // Each component is covered with probability 0.95 at 1.96 σ. The observed share of n
    // estimates has binomial sd sqrt(p(1−p)/n); we require it not to fall more than 2.33 sd
    // (one-sided 1 %) below 0.95. (Both tilt components of each deformed field count.)
    let lower = |p: f64, n: usize| p - 2.33 * (p * (1.0 - p) / n as f64).sqrt();
    let ct = cover_tilt as f64 / (2 * n_def) as f64;
    let co = cover_off as f64 / n_def as f64;
    eprintln!("{what}: deformed fields {n_def}: tilts covered {ct:.3}, offsets covered {co:.3}");
    assert!(ct >= lower(0.95, 2 * n_def), "tilt coverage {ct:.3}");
    assert!(co >= lower(0.95, n_def), "offset coverage {co:.3}");
    // False alarms: the joint χ² test at 95 % flags 5 % of unchanged fields; allow 2.33 sd above.
    let rate = flagged as f64 / n_undef as f64;
    let upper = 0.05 + 2.33 * (0.05 * 0.95 / n_undef as f64).sqrt();
    eprintln!(
        "{what}: undeformed fields {n_undef}: flagged significant {rate:.3} (limit {upper:.3})"
    );
    assert!(rate <= upper, "false-alarm rate {rate:.3} > {upper:.3}");
}

/// The paper's warning case (its fields 001_005 and 002_005): a symmetric bulge leaves the
/// fitted plane's normal unchanged and its RMS low, so change N underestimates the real change.
#[test]
fn symmetric_bulge_is_underestimated_by_change_n_and_seen_by_offset() {
    let field = 2.0;
    let mut wall = Surface::wall(0.0, [10.0, 6.0], 0.02, 0.002, field);
    let reference = wall.points(11);
    let peak = 0.020;
    wall.deform.insert(
        (2, 1),
        Deform {
            bulge: peak,
            ..Default::default()
        },
    );
    let current = wall.points(12);
    let a = analyze(
        &MemoryCloud::new(reference, None),
        &MemoryCloud::new(current, None),
        &options(field, wall.w),
    )
    .unwrap();
    let i = a.grid.index_of("001_002").unwrap();
    let f = &a.comparison.fields[i];
    let cur = &a.current.fields[i];
    // A cos² bell over the square has mean A/4 and the plane moves by that mean: change N
    // reports ~5 mm of a 20 mm peak. Tolerance: the offset's own 4 σ plus the bell's residual
    // tilt (none by symmetry).
    let mean = peak / 4.0;
    eprintln!(
        "bulge peak {peak} m: change N {:.4} m, offset {:.4} m, angle {:.4} gon, rms {:.4} m",
        f.change_n_m, f.offset_m, f.angle_gon, cur.rms_m
    );
    assert!(
        f.change_n_m < peak / 2.0,
        "change N should underestimate the bulge"
    );
    assert!((f.offset_m - mean).abs() <= 4.0 * f.sigma_offset_m + 1e-4);
    assert!(
        f.offset_m > 0.0,
        "offset_m is signed: the bulge moved outward"
    );
    assert!(f.significant, "the mean shift is far above the noise");
    // The RMS stays low (bell sd = A·sqrt(5/64) ≈ 5.6 mm, with 2 mm noise ≈ 6 mm < rms_max).
    assert!(cur.rms_m < 0.025 && cur.status == FieldStatus::Ok);
    // The angle barely moves: the bulge is symmetric (tilt within 4 σ of zero).
    assert!(f.tilt_u_gon.abs() <= 4.0 * f.sigma_tilt_u_gon);
}

/// The paper's plane form z = −(ax + by + d) (an OLS fit of z on x and y) agrees with the
/// orthogonal fit on a gentle slope but cannot represent a vertical wall.
#[test]
fn orthogonal_fit_agrees_with_z_form_on_a_slope_and_survives_a_wall() {
    fn z_form_normal(pts: &[[f64; 3]]) -> Option<[f64; 3]> {
        // Normal equations of z = p·x + q·y + r in coordinates relative to the mean.
        let n = pts.len() as f64;
        let m = pts.iter().fold([0.0; 3], |a, p| {
            [a[0] + p[0] / n, a[1] + p[1] / n, a[2] + p[2] / n]
        });
        let (mut sxx, mut sxy, mut syy, mut sxz, mut syz) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for p in pts {
            let (x, y, z) = (p[0] - m[0], p[1] - m[1], p[2] - m[2]);
            sxx += x * x;
            sxy += x * y;
            syy += y * y;
            sxz += x * z;
            syz += y * z;
        }
        let det = sxx * syy - sxy * sxy;
        if det.abs() < 1e-12 * (sxx * syy).max(1e-300) {
            return None;
        }
        let p = (sxz * syy - syz * sxy) / det;
        let q = (syz * sxx - sxz * sxy) / det;
        let l = (p * p + q * q + 1.0).sqrt();
        Some([-p / l, -q / l, 1.0 / l])
    }
    let angle = |a: [f64; 3], b: [f64; 3]| {
        let d = (a[0] * b[0] + a[1] * b[1] + a[2] * b[2]).abs().min(1.0);
        d.acos() * GON_PER_RAD
    };
    let fit_normal = |s: &Surface| {
        let pts = s.points(3);
        let a = analyze(
            &MemoryCloud::new(pts.clone(), None),
            &MemoryCloud::new(pts.clone(), None),
            &options(s.size[0], s.w),
        )
        .unwrap();
        (a.reference.fields[0].normal, pts)
    };
    // Gentle slope: normal 10° from vertical.
    let t = 10f64.to_radians();
    let slope = Surface::with_normal([0.0, t.sin(), t.cos()], [4.0, 4.0], 0.05, 0.002, 4.0);
    let (n_orth, pts) = fit_normal(&slope);
    let n_z = z_form_normal(&pts).unwrap();
    // Both estimate the same normal; they differ by the noise's effect on two estimators:
    // σ/sqrt(N·λ) ≈ 0.002/sqrt(6400·1.33) ≈ 2e-5 rad ≈ 0.0014 gon; allow 0.01 gon.
    assert!(
        angle(n_orth, n_z) < 0.01,
        "slope: {:.5} gon apart",
        angle(n_orth, n_z)
    );
    assert!(angle(n_orth, slope.w) < 0.01);
    // Vertical wall: the z-form is singular or wildly wrong; the orthogonal fit is right.
    let wall = Surface::wall(30.0, [4.0, 4.0], 0.05, 0.002, 4.0);
    let (n_orth, pts) = fit_normal(&wall);
    assert!(angle(n_orth, wall.w) < 0.01, "orthogonal fit on the wall");
    match z_form_normal(&pts) {
        None => {}
        Some(nz) => {
            eprintln!(
                "z-form normal on the wall is {:.3} gon off",
                angle(nz, wall.w)
            );
            // Its normal lies in the direction of the wall's 2 mm noise: off by degrees, where
            // monitoring needs hundredths of a gon (the orthogonal fit is within 0.01 gon).
            assert!(
                angle(nz, wall.w) > 1.0,
                "z-form cannot represent a vertical plane"
            )
        }
    }
}

/// SOR removes exactly the points a brute-force O(n²) implementation of PCL's definition does.
#[test]
fn sor_matches_brute_force_definition() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(99);
    for trial in 0..5 {
        let n = 400 + 150 * trial;
        let mut pts: Vec<[f32; 3]> = (0..n)
            .map(|_| {
                [
                    rng.random_range(-1.0f32..1.0),
                    rng.random_range(-1.0f32..1.0),
                    rng.random_range(-0.003f32..0.003),
                ]
            })
            .collect();
        for _ in 0..n / 50 {
            pts.push([
                rng.random_range(-1.0f32..1.0),
                rng.random_range(-1.0f32..1.0),
                rng.random_range(0.05f32..0.5),
            ]);
        }
        // Exact duplicates: a point's own entry must be excluded, not its twin.
        let dup = pts[3];
        pts.push(dup);
        for k in [1usize, 8, 20] {
            let fast = sor::mean_knn_distances(&pts, k);
            let slow = sor::brute_force_mean_knn(&pts, k);
            for (a, b) in fast.iter().zip(&slow) {
                // Same distances summed in possibly different order: round-off only.
                assert!((a - b).abs() <= 1e-12 * b.max(1e-3), "{a} vs {b}");
            }
            let keep_fast = sor::keep_mask(&fast, 2.0);
            let keep_slow = sor::keep_mask(&slow, 2.0);
            assert_eq!(keep_fast, keep_slow, "trial {trial}, k {k}");
            assert!(keep_fast.iter().any(|k| !k), "some outliers must go");
        }
    }
}

/// The same cloud shifted by (500 000, 5 600 000, 0) m gives the same field results to 1e-9 m.
#[test]
fn results_are_invariant_to_a_utm_sized_shift() {
    let mut wall = Surface::wall(20.0, [8.0, 6.0], 0.03, 0.003, 2.0);
    wall.outliers = 0.005;
    let r0 = wall.points(5);
    wall.deform.insert(
        (1, 1),
        Deform {
            tilt_u: 0.001,
            ..Default::default()
        },
    );
    let c0 = wall.points(6);
    let shift = [500_000.0, 5_600_000.0, 0.0];
    let sh = |v: &Vec<[f64; 3]>| -> Vec<[f64; 3]> {
        v.iter()
            .map(|p| [p[0] + shift[0], p[1] + shift[1], p[2] + shift[2]])
            .collect()
    };
    let opts = options(2.0, wall.w);
    let a = analyze(
        &MemoryCloud::new(r0.clone(), None),
        &MemoryCloud::new(c0.clone(), None),
        &opts,
    )
    .unwrap();
    let b = analyze(
        &MemoryCloud::new(sh(&r0), None),
        &MemoryCloud::new(sh(&c0), None),
        &opts,
    )
    .unwrap();
    // Shifted inputs are themselves rounded: 5.6e6 m has an f64 spacing of 2⁻³⁰ m ≈ 9.3e-10 m,
    // so world centroids may differ by a few of those; frame-relative results by less.
    let ulp = 2f64.powi(-30);
    for (fa, fb) in a.comparison.fields.iter().zip(&b.comparison.fields) {
        assert_eq!(fa.status, fb.status);
        for (x, y, what) in [
            (fa.change_n_m, fb.change_n_m, "change N"),
            (fa.offset_m, fb.offset_m, "offset"),
            (fa.centroid_distance_m, fb.centroid_distance_m, "s"),
            // Angles in radians times the field diagonal: metres at the field edge.
            (
                fa.angle_gon / GON_PER_RAD * fa.diagonal_m,
                fb.angle_gon / GON_PER_RAD * fb.diagonal_m,
                "angle",
            ),
        ] {
            assert!((x - y).abs() <= 1e-9, "{}: {what} {x} vs {y}", fa.id);
        }
        assert_eq!(fa.significant, fb.significant);
    }
    for (fa, fb) in a.current.fields.iter().zip(&b.current.fields) {
        assert_eq!(fa.points, fb.points);
        assert_eq!(fa.points_used, fb.points_used);
        for k in 0..3 {
            assert!((fa.centroid_frame[k] - fb.centroid_frame[k]).abs() <= 1e-9);
            assert!((fa.centroid[k] + shift[k] - fb.centroid[k]).abs() <= 1e-9 + 4.0 * ulp);
        }
        assert!((fa.rms_m - fb.rms_m).abs() <= 1e-9);
    }
}

/// Earth surfaces add the mean RMS to change N (Eq. 3.2); concrete does not (Eq. 3.4).
#[test]
fn earth_change_n_adds_mean_rms() {
    let wall = Surface::wall(0.0, [4.0, 4.0], 0.05, 0.01, 2.0);
    let r = MemoryCloud::new(wall.points(1), None);
    let c = MemoryCloud::new(wall.points(2), None);
    let mut o = options(2.0, wall.w);
    let conc = analyze(&r, &c, &o).unwrap();
    o.compare.surface = SurfaceKind::Earth;
    let earth = analyze(&r, &c, &o).unwrap();
    for i in 0..conc.grid.fields.len() {
        let m = (conc.reference.fields[i].rms_m + conc.current.fields[i].rms_m) / 2.0;
        let d = earth.comparison.fields[i].change_n_m - conc.comparison.fields[i].change_n_m;
        assert!((d - m).abs() < 1e-12);
    }
}

/// Fields with too few points or half-empty coverage are rejected; an empty one is no data.
#[test]
fn fill_and_coverage_rejections() {
    let wall = Surface::wall(0.0, [8.0, 4.0], 0.04, 0.002, 2.0);
    let reference = wall.points(1);
    // Current: field 000_000 keeps only its left half (coverage 8/16), 001_003 is removed.
    let current: Vec<[f64; 3]> = wall
        .points(2)
        .into_iter()
        .filter(|p| {
            let d = [
                p[0] - wall.origin[0],
                p[1] - wall.origin[1],
                p[2] - wall.origin[2],
            ];
            let u = d[0] * wall.u[0] + d[1] * wall.u[1] + d[2] * wall.u[2];
            let v = d[0] * wall.v[0] + d[1] * wall.v[1] + d[2] * wall.v[2];
            !((u < 2.0 && v < 2.0 && u > 1.0) || (u > 6.0 && v > 2.0))
        })
        .collect();
    let a = analyze(
        &MemoryCloud::new(reference, None),
        &MemoryCloud::new(current, None),
        &options(2.0, wall.w),
    )
    .unwrap();
    let st = |id: &str| {
        let i = a.grid.index_of(id).unwrap();
        (
            a.current.fields[i].status,
            a.comparison.fields[i].status,
            a.current.fields[i].reason.clone(),
        )
    };
    let (fit, cmp, why) = st("000_000");
    assert_eq!(
        (fit, cmp),
        (FieldStatus::Rejected, FieldStatus::Rejected),
        "{why}"
    );
    assert!(why.contains("fill") && why.contains("coverage"), "{why}");
    assert_eq!(st("001_003").0, FieldStatus::NoData);
    assert_eq!(st("000_001").1, FieldStatus::Ok);
}

/// Named rectangles are analysed alongside the grid (a point may be in both); exclusion
/// rectangles and the `max_offset` crop remove points before any step.
#[test]
fn named_fields_exclusions_and_crop() {
    use damwatch::cluster::grid::{NamedRect, Rect};
    let mut wall = Surface::wall(0.0, [8.0, 4.0], 0.04, 0.002, 2.0);
    let reference = wall.points(1);
    wall.deform.insert(
        (1, 0),
        Deform {
            offset: 0.01,
            ..Default::default()
        },
    );
    let mut current = wall.points(2);
    // A person standing 1.5 m in front of field 000_003: far off the surface.
    for k in 0..400 {
        let q = [
            6.5 + 0.001 * f64::from(k % 20),
            0.2 + 0.08 * f64::from(k / 20),
            1.5,
        ];
        current.push(wall.to_world(q));
    }
    let mut o = options(2.0, wall.w);
    o.frame.origin = Some(wall.origin);
    o.layout.named = vec![
        NamedRect {
            name: "entire".into(),
            rect: Rect {
                u0: 0.0,
                v0: 0.0,
                u1: 8.0,
                v1: 4.0,
            },
        },
        NamedRect {
            name: "fragment".into(),
            rect: Rect {
                u0: 2.0,
                v0: 0.0,
                u1: 4.0,
                v1: 2.0,
            },
        },
    ];
    // A window in field 001_000.
    o.layout.exclusions = vec![Rect {
        u0: 0.5,
        v0: 2.5,
        u1: 1.5,
        v1: 3.5,
    }];
    o.layout.max_offset = Some(0.5);
    // Count independently what "entire" must hold: inside it, outside the window, within 0.5 m.
    let expected_entire = current
        .iter()
        .filter(|p| {
            let d = [
                p[0] - wall.origin[0],
                p[1] - wall.origin[1],
                p[2] - wall.origin[2],
            ];
            let dot = |a: [f64; 3]| d[0] * a[0] + d[1] * a[1] + d[2] * a[2];
            let (u, v, w) = (dot(wall.u), dot(wall.v), dot(wall.w));
            let window = (0.5..=1.5).contains(&u) && (2.5..=3.5).contains(&v);
            (0.0..=8.0).contains(&u) && (0.0..=4.0).contains(&v) && !window && w.abs() <= 0.5
        })
        .count() as u64;
    let a = analyze(
        &MemoryCloud::new(reference, None),
        &MemoryCloud::new(current, None),
        &o,
    )
    .unwrap();
    assert_eq!(a.grid.n_cells, 8);
    assert_eq!(a.grid.fields.len(), 10);
    let idx = |id: &str| a.grid.index_of(id).unwrap();
    // The fragment is exactly cell 000_001: the same points, the same offset.
    let (frag, cell) = (idx("fragment"), idx("000_001"));
    assert_eq!(a.current.fields[frag].points, a.current.fields[cell].points);
    let off = a.comparison.fields[frag].offset_m;
    assert!((off - 0.01).abs() <= 4.0 * a.comparison.fields[frag].sigma_offset_m);
    assert_eq!(
        a.comparison.fields[frag].offset_m,
        a.comparison.fields[cell].offset_m
    );
    // "entire" holds every point inside it once, the window and the person removed. (The grid
    // ends at the reference's extent, so it may hold a few points fewer.)
    assert_eq!(a.current.fields[idx("entire")].points, expected_entire);
    let grid_points: u64 = a.current.fields[..8].iter().map(|f| f.points).sum();
    assert!(grid_points <= expected_entire && grid_points + 200 > expected_entire);
    // The window's 1 m² of 16 m² is gone from field 001_000: about 1/4 of its 4 m².
    let w = &a.reference.fields[idx("001_000")];
    let full = &a.reference.fields[idx("001_001")];
    let ratio = w.points as f64 / full.points as f64;
    // Expected 0.75; the lattice jitter moves the edge counts by a few rows of points.
    assert!((ratio - 0.75).abs() < 0.02, "window ratio {ratio}");
    // The person is cropped: field 000_003 has as many points as its neighbours, and its plane
    // is unchanged.
    let p = &a.comparison.fields[idx("000_003")];
    assert!(!p.significant || p.change_n_m < 0.005, "{p:?}");
    assert!(
        a.current.fields[idx("000_003")].points <= a.reference.fields[idx("000_003")].points + 100
    );
}
