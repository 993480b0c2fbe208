//! E57 and PTX readers and writers: the sample files of the shared data folder (counts and
//! bounds from its README), round trips through the writers, hostile input, property tests.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use chrono::{TimeZone, Utc};
use damwatch::cloud::e57::{E57Source, Pose, WriterScan, gps_seconds_to_utc, utc_to_gps_seconds};
use damwatch::cloud::ptx::PtxSource;
use damwatch::cloud::{CloudError, PointChunk, PointSource, SourceInfo};
use proptest::prelude::*;

// ---------------------------------------------------------------------------------------------
// Helpers

/// Points of each scan, as the reader delivered them.
type Scans = Vec<Vec<[f64; 3]>>;

fn drain(mut src: Box<dyn PointSource>) -> Result<(SourceInfo, Scans), CloudError> {
    let info = src.info().clone();
    let mut scans: Scans = vec![Vec::new(); info.scans.len()];
    let mut chunk = PointChunk::default();
    // An odd chunk size, so chunk boundaries fall inside packets and scans.
    while src.next_chunk(&mut chunk, 777)? {
        assert!(!chunk.xyz.is_empty(), "a chunk reported as read was empty");
        assert!(chunk.xyz.len() <= 777);
        scans[chunk.scan].extend_from_slice(&chunk.xyz);
    }
    assert!(chunk.xyz.is_empty());
    Ok((info, scans))
}

fn read_e57(path: &Path) -> Result<(SourceInfo, Scans), CloudError> {
    drain(Box::new(E57Source::open(path)?))
}

fn read_ptx(path: &Path) -> Result<(SourceInfo, Scans), CloudError> {
    drain(Box::new(PtxSource::open(path)?))
}

/// Reads with the format chosen by detection (content first, then extension).
fn read_any(path: &Path) -> Result<(SourceInfo, Scans), CloudError> {
    drain(damwatch::cloud::open(path, &Default::default())?)
}

fn data_dir() -> Option<PathBuf> {
    let d = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data");
    if d.join("README.md").is_file() {
        Some(d)
    } else {
        println!(
            "skipped: the shared sample data folder {} is absent, so the sample files cannot be checked",
            d.display()
        );
        None
    }
}

type Bbox = ([f64; 3], [f64; 3]);

fn bbox(points: &[[f64; 3]]) -> Option<Bbox> {
    let mut it = points.iter();
    let first = *it.next()?;
    let (mut lo, mut hi) = (first, first);
    for p in it {
        for i in 0..3 {
            lo[i] = lo[i].min(p[i]);
            hi[i] = hi[i].max(p[i]);
        }
    }
    Some((lo, hi))
}

/// The README prints bounds with 3 decimals: a true bound is within half a unit of the last
/// digit (0.0005), plus a little for the decimal→binary conversion.
const README_ROUNDING: f64 = 0.0005 + 1e-9;

fn assert_bbox_close(what: &str, got: Bbox, want: Bbox) {
    for i in 0..3 {
        assert!(
            (got.0[i] - want.0[i]).abs() <= README_ROUNDING
                && (got.1[i] - want.1[i]).abs() <= README_ROUNDING,
            "{what}: bounds {got:?}, README says {want:?}"
        );
    }
}

fn assert_bbox_inside(what: &str, got: Bbox, outer: Bbox) {
    for i in 0..3 {
        assert!(
            got.0[i] >= outer.0[i] - README_ROUNDING && got.1[i] <= outer.1[i] + README_ROUNDING,
            "{what}: bounds {got:?} are not inside the README's {outer:?}"
        );
    }
}

fn close(a: [f64; 3], b: [f64; 3], tol: f64) -> bool {
    (0..3).all(|i| (a[i] - b[i]).abs() <= tol)
}

fn assert_error_names_file(err: &CloudError, path: &Path, cause: &str) {
    let msg = err.to_string();
    let name = path.file_name().unwrap().to_string_lossy();
    assert!(msg.contains(&*name), "error does not name the file: {msg}");
    assert!(
        msg.to_lowercase().contains(&cause.to_lowercase()),
        "error does not say {cause:?}: {msg}"
    );
}

// ---------------------------------------------------------------------------------------------
// The data folder's README

/// What the README says about one scan: its point count and bounds, when it gives them.
#[derive(Debug, Clone, Default)]
struct ScanRow {
    n: Option<u64>,
    bbox: Option<Bbox>,
}

#[derive(Debug, Clone)]
struct Row {
    /// The file is broken on purpose (`ERR`).
    err: bool,
    /// Number of scans (E57 `scans=`, PTX `scans=`).
    scans: Option<usize>,
    /// E57: one entry per scan. PTX: one entry for the whole file.
    per_scan: Vec<ScanRow>,
}

fn parse_triplet(s: &str) -> [f64; 3] {
    let v: Vec<f64> = s.split(',').map(|x| x.trim().parse().unwrap()).collect();
    [v[0], v[1], v[2]]
}

fn parse_scan_row(s: &str) -> ScanRow {
    let n = s
        .split_whitespace()
        .find_map(|t| t.strip_prefix("n="))
        .map(|t| t.parse().unwrap());
    let bbox = s.find("bbox=(").map(|i| {
        let rest = &s[i + 6..];
        let close1 = rest.find(')').unwrap();
        let lo = parse_triplet(&rest[..close1]);
        let rest = &rest[close1 + 3..]; // skip ")-("
        let close2 = rest.find(')').unwrap();
        (lo, parse_triplet(&rest[..close2]))
    });
    ScanRow { n, bbox }
}

/// The README rows of E57 and PTX files, by path relative to the data folder.
fn readme_rows(dir: &Path) -> Vec<(String, Row)> {
    let text = std::fs::read_to_string(dir.join("README.md")).unwrap();
    let mut rows = Vec::new();
    for line in text.lines() {
        let cols: Vec<&str> = line.split(" | ").collect();
        if cols.len() < 3 {
            continue;
        }
        let file = cols[0].trim_start_matches("| ").trim().to_string();
        if !(file.ends_with(".e57") || file.ends_with(".ptx")) {
            continue;
        }
        let desc = cols[2].trim();
        let scans = desc
            .split_whitespace()
            .find_map(|t| t.strip_prefix("scans="))
            .map(|t| t.parse().unwrap());
        let per_scan = if desc.starts_with("E57") {
            // "E57 scans=2 [0] n=.. bbox=.. fields=.. [1] ..." or "[0] err ...".
            desc.split('[')
                .skip(1)
                .map(|part| {
                    let body = part.split_once(']').unwrap().1;
                    parse_scan_row(body)
                })
                .collect()
        } else if desc.starts_with("PTX") {
            vec![parse_scan_row(desc)]
        } else {
            Vec::new()
        };
        rows.push((
            file,
            Row {
                err: desc.starts_with("ERR"),
                scans,
                per_scan,
            },
        ));
    }
    rows
}

/// All files with this extension in the folders the README lists for these formats.
fn sample_files(dir: &Path, folders: &[&str], ext: &str) -> Vec<String> {
    let mut files = Vec::new();
    for f in folders {
        let Ok(entries) = std::fs::read_dir(dir.join("formats").join(f)) else {
            continue;
        };
        for e in entries {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == ext) {
                files.push(format!(
                    "formats/{f}/{}",
                    p.file_name().unwrap().to_string_lossy()
                ));
            }
        }
    }
    files.sort();
    files
}

/// Records of each scan whose position is unknown, counted from the raw values with the `e57`
/// crate's raw reader (independently of the point iterator the reader uses): neither
/// `cartesianInvalidState` nor `sphericalInvalidState` is 0 (E57 §8.4.4: 0 = valid, 1 = a
/// direction only, 2 = invalid; an absent state field means valid).
fn raw_invalid_counts(path: &Path) -> Vec<u64> {
    use e57::RecordName as N;
    let mut r = e57::E57Reader::from_file(path).unwrap();
    let mut out = Vec::new();
    for pc in r.pointclouds() {
        let pos = |n: N| pc.prototype.iter().position(|r| r.name == n);
        let cart = pos(N::CartesianX).map(|_| pos(N::CartesianInvalidState));
        let sph = pos(N::SphericalRange).map(|_| pos(N::SphericalInvalidState));
        let state = |v: &[e57::RecordValue], i: Option<usize>| {
            i.map_or(0, |i| v[i].to_i64(&pc.prototype[i].data_type).unwrap())
        };
        let mut invalid = 0;
        if pc.records > 0 {
            for rec in r.pointcloud_raw(&pc).unwrap() {
                let v = rec.unwrap();
                let cart_ok = cart.is_some_and(|i| state(&v, i) == 0);
                let sph_ok = sph.is_some_and(|i| state(&v, i) == 0);
                if !cart_ok && !sph_ok {
                    invalid += 1;
                }
            }
        }
        out.push(invalid);
    }
    out
}

// ---------------------------------------------------------------------------------------------
// Sample files

/// Every E57 sample reads with the README's count and bounds, and every `ERR` file is rejected.
///
/// How the README counted: its counts are the scans' record counts, invalid records included
/// (`cartesian_invalid_state_single.e57`: n=3 with bounds spanning all three records, whose
/// states are 0, 1 and 2; `tiny_spherical.e57`: n=360 of which 180 have sphericalInvalidState
/// 1). The E57 standard gives records with a non-zero invalid state no position, so the reader
/// skips them; the test counts them from the raw values and checks `delivered + invalid = n`.
/// Where there are invalid records, the README's bounds include them, so ours must lie inside.
///
/// Where the README's bounds ignore the pose (see `pose_offsets`), the expected bounds are the
/// README's shifted by the pose translation written in the file.
#[test]
fn e57_samples_match_the_readme() {
    let Some(dir) = data_dir() else { return };
    let rows = readme_rows(&dir);
    let files = sample_files(
        &dir,
        &["e57-rs", "libe57format", "pye57", "pdal/e57"],
        "e57",
    );
    assert!(
        files.len() >= 30,
        "expected the E57 samples, found {files:?}"
    );
    // `pye57/translationWithoutRotation.e57` has a pose with translation (4, 5, 6) and no
    // rotation element (XML: <pose><translation><x>4</x><y>5</y><z>6</z>). E57 §8.4.3 makes
    // the pose the transform from the scan's local frame to the file's frame, so the world
    // points are the stored ones plus (4, 5, 6). The README's bounds (0,0,0)-(1,1,0) are the
    // stored local coordinates: pye57 did not apply a pose without a rotation.
    let pose_offsets = [(
        "formats/pye57/translationWithoutRotation.e57",
        [4.0, 5.0, 6.0],
    )];
    let mut checked_counts = 0;
    for file in &files {
        let path = dir.join(file);
        let row = rows
            .iter()
            .find(|(f, _)| f == file)
            .unwrap_or_else(|| panic!("{file} is not in the README"))
            .1
            .clone();
        let result = read_e57(&path);
        if row.err {
            let err = result.expect_err(file);
            let msg = err.to_string();
            assert!(
                msg.contains(path.file_name().unwrap().to_str().unwrap()),
                "{msg}"
            );
            assert!(msg.to_lowercase().contains("checksum"), "{file}: {msg}");
            continue;
        }
        let (info, scans) = result.unwrap_or_else(|e| panic!("{file}: {e}"));
        assert_eq!(Some(info.scans.len()), row.scans, "{file}: scan count");
        let invalid = raw_invalid_counts(&path);
        let offset = pose_offsets
            .iter()
            .find(|(f, _)| f == file)
            .map_or([0.0; 3], |o| o.1);
        for (k, pts) in scans.iter().enumerate() {
            let declared = info.scans[k].points.unwrap();
            // Always: the reader skips exactly the invalid records.
            assert_eq!(pts.len() as u64 + invalid[k], declared, "{file} scan {k}");
            let Some(expect) = row.per_scan.get(k) else {
                continue;
            };
            let Some(n) = expect.n else { continue };
            assert_eq!(
                pts.len() as u64 + invalid[k],
                n,
                "{file} scan {k}: delivered + invalid must equal the README's record count"
            );
            checked_counts += 1;
            if let (Some(want), Some(got)) = (expect.bbox, bbox(pts)) {
                let shift = |b: [f64; 3]| [b[0] + offset[0], b[1] + offset[1], b[2] + offset[2]];
                let want = (shift(want.0), shift(want.1));
                if invalid[k] == 0 {
                    assert_bbox_close(&format!("{file} scan {k}"), got, want);
                } else {
                    assert_bbox_inside(&format!("{file} scan {k}"), got, want);
                }
            }
        }
    }
    assert!(
        checked_counts >= 25,
        "only {checked_counts} scans were checked"
    );

    // Origins: a pose gives the scan's origin; spherical coordinates are centred on the sensor.
    let (info, _) = read_e57(&dir.join("formats/pye57/translationWithoutRotation.e57")).unwrap();
    assert_eq!(info.scans[0].origin, Some([4.0, 5.0, 6.0]));
    let (info, _) = read_e57(&dir.join("formats/e57-rs/tiny_spherical.e57")).unwrap();
    assert_eq!(info.scans[0].origin, Some([0.0; 3]));
    let (info, _) = read_e57(&dir.join("formats/e57-rs/bunnyDouble.e57")).unwrap();
    assert_eq!(info.scans[0].origin, None);
}

/// Every PTX sample reads with the README's count and bounds where the README followed the
/// format; where it did not (it counted missing points and ignored the matrix), the expected
/// values are derived from the file's own numbers in the comments below.
#[test]
fn ptx_samples_match_the_readme() {
    let Some(dir) = data_dir() else { return };
    let rows = readme_rows(&dir);
    let files = sample_files(&dir, &["pdal/ptx"], "ptx");
    assert_eq!(files.len(), 4, "{files:?}");
    for file in &files {
        let path = dir.join(file);
        let row = &rows.iter().find(|(f, _)| f == file).unwrap().1;
        let (info, scans) = read_ptx(&path).unwrap_or_else(|e| panic!("{file}: {e}"));
        assert_eq!(Some(info.scans.len()), row.scans, "{file}");
        let all: Vec<[f64; 3]> = scans.concat();
        let name = path.file_name().unwrap().to_str().unwrap();
        match name {
            "complex-transform.ptx" => {
                // 2 × 6 = 12 cells (the README's n=12), 8 of them the missing-point lines
                // "0 0 0 0.500000 0 0 0"; the README's bounds include those zeros and are not
                // transformed. The 4 real points, in local coordinates, and the matrix as
                // printed in the file (row-vector convention: p' = p · M[0..3] + M[3]):
                assert_eq!(row.per_scan[0].n, Some(12));
                let local = [
                    [-0.005630, 0.645218, -0.440506],
                    [-0.005630, 0.646835, -0.440475],
                    [-0.005600, 0.650467, -0.441879],
                    [-0.005600, 0.647598, -0.438828],
                ];
                let m = [
                    [0.999979, -0.003604, -0.005365],
                    [0.003613, 0.999992, 0.001630],
                    [0.005359, -0.001650, 0.999984],
                ];
                let t = [-3.028748, -3.819741, -1.384333];
                assert_eq!(all.len(), 4);
                for (p, q) in local.iter().zip(&all) {
                    let want = [
                        p[0] * m[0][0] + p[1] * m[1][0] + p[2] * m[2][0] + t[0],
                        p[0] * m[0][1] + p[1] * m[1][1] + p[2] * m[2][1] + t[1],
                        p[0] * m[0][2] + p[1] * m[1][2] + p[2] * m[2][2] + t[2],
                    ];
                    // Same products in another order: a few ulp of 4 m.
                    assert!(close(*q, want, 1e-12), "{q:?} vs {want:?}");
                }
                // The header position equals the matrix translation: it is the origin.
                assert_eq!(info.scans[0].origin, Some(t));
            }
            "multiple-and-transform.ptx" => {
                // Scan 0: 2 × 2 points with matrix diag(1, 1, 2) and translation
                // (600000, 800000, 400); scan 1: the same 4 points stored already transformed,
                // with the identity. The README's bounds mix scan 0's raw values with scan 1's.
                // Applying the matrix must give scan 1's points exactly: e.g. 37012.24 + 600000
                // = 637012.24 and 15.83 · 2 + 400 = 431.66.
                assert_eq!(row.per_scan[0].n, Some(8));
                assert_eq!((scans[0].len(), scans[1].len()), (4, 4));
                for (a, b) in scans[0].iter().zip(&scans[1]) {
                    // Decimal inputs of 6–7 significant digits summed at 6e5: ulp ≈ 1e-10.
                    assert!(close(*a, *b, 1e-9), "{a:?} vs {b:?}");
                }
                assert_bbox_close(
                    file,
                    bbox(&all).unwrap(),
                    (
                        [636699.38, 848991.01, 425.39],
                        [637012.24, 849106.66, 446.39],
                    ),
                );
                assert_eq!(info.scans[0].origin, Some([600000.0, 800000.0, 400.0]));
                assert_eq!(info.scans[1].origin, Some([0.0; 3]));
            }
            _ => {
                // Identity matrices and no missing points: the README's numbers apply as such.
                assert_eq!(Some(all.len() as u64), row.per_scan[0].n, "{file}");
                assert_bbox_close(file, bbox(&all).unwrap(), row.per_scan[0].bbox.unwrap());
                assert_eq!(info.declared_points, row.per_scan[0].n);
            }
        }
        // Detection picks the same reader.
        let (_, again) = read_any(&path).unwrap();
        assert_eq!(again, scans);
    }
}

// ---------------------------------------------------------------------------------------------
// Writers: round trips

const H: f64 = std::f64::consts::FRAC_1_SQRT_2;

/// A small grid of scanner-local points, metres.
fn grid(n: usize, z: f64) -> Vec<[f64; 3]> {
    (0..n)
        .map(|i| [1.0 + (i % 10) as f64 * 0.25, 2.0 + (i / 10) as f64 * 0.5, z])
        .collect()
}

#[test]
fn e57_round_trip_with_poses() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("three scans.e57");
    let a = grid(1000, 0.5);
    let b = grid(257, -1.5);
    let c = grid(3, 7.0);
    let t_a = [100.0, 200.0, 30.0];
    let t_b = [-5.0, 0.0, 2.0];
    let when =
        Utc.with_ymd_and_hms(2026, 3, 1, 12, 0, 0).unwrap() + chrono::Duration::milliseconds(500);
    let scans = vec![
        // 90° about z: (x, y, z) → (−y, x, z).
        WriterScan {
            points: a.clone(),
            pose: Some(Pose {
                rotation: [H, 0.0, 0.0, H],
                translation_m: t_a,
            }),
            acquired_at: Some(when),
        },
        // 180° about x: (x, y, z) → (x, −y, −z).
        WriterScan::local(
            b.clone(),
            Some(Pose {
                rotation: [0.0, 1.0, 0.0, 0.0],
                translation_m: t_b,
            }),
        ),
        WriterScan::local(c.clone(), None),
    ];
    let n = damwatch::cloud::e57::write(&path, scans).unwrap();
    assert_eq!(n, 1260);
    assert!(!tmp.path().join("three scans.e57.part").exists());
    let (info, got) = read_any(&path).unwrap();
    assert_eq!(info.format, damwatch::cloud::Format::E57);
    assert_eq!(info.declared_points, Some(1260));
    assert_eq!(
        info.scans.iter().map(|s| s.points).collect::<Vec<_>>(),
        vec![Some(1000), Some(257), Some(3)]
    );
    assert_eq!(info.scans[0].origin, Some(t_a));
    assert_eq!(info.scans[1].origin, Some(t_b));
    // No pose and Cartesian coordinates: the scanner position is unknown.
    assert_eq!(info.scans[2].origin, None);
    // The time survives GPS → UTC conversion to within float rounding of ~1.4e9 s (≈ 0.2 µs).
    let back = info.acquired_at.unwrap();
    assert!(
        (back - when).num_microseconds().unwrap().abs() <= 1,
        "{back} vs {when}"
    );
    // Rotations by quaternion components 1/√2: products carry ~1e-16 relative error on
    // coordinates up to ~200 m, so 1e-12 m is generous.
    for (p, q) in a.iter().zip(&got[0]) {
        let want = [-p[1] + t_a[0], p[0] + t_a[1], p[2] + t_a[2]];
        assert!(close(*q, want, 1e-12), "{q:?} vs {want:?}");
    }
    for (p, q) in b.iter().zip(&got[1]) {
        let want = [p[0] + t_b[0], -p[1] + t_b[1], -p[2] + t_b[2]];
        assert!(close(*q, want, 1e-12), "{q:?} vs {want:?}");
    }
    assert_eq!(got[2], c);
}

#[test]
fn e57_and_ptx_writers_take_world_points_and_an_origin() {
    let tmp = tempfile::tempdir().unwrap();
    let origin = [512_000.0, 5_400_000.0, 310.0];
    let world: Vec<[f64; 3]> = grid(500, 0.0)
        .iter()
        .map(|p| [origin[0] + 30.0 + p[0], origin[1] + p[1], origin[2] + p[2]])
        .collect();
    let e = tmp.path().join("sim.e57");
    damwatch::cloud::e57::write(&e, [WriterScan::from_world(world.clone(), origin)]).unwrap();
    let (info, got) = read_e57(&e).unwrap();
    assert_eq!(info.scans[0].origin, Some(origin));
    // world − origin + origin at 5e6: one ulp there is 1e-9.
    for (p, q) in world.iter().zip(&got[0]) {
        assert!(close(*p, *q, 2e-9), "{p:?} vs {q:?}");
    }
    let x = tmp.path().join("sim.ptx");
    damwatch::cloud::ptx::write(&x, [WriterScan::from_world(world.clone(), origin)]).unwrap();
    let (info, got) = read_ptx(&x).unwrap();
    assert_eq!(info.scans[0].origin, Some(origin));
    // Local coordinates printed with 6 decimals: ±0.5 µm, plus rounding at 5e6 (1e-9).
    for (p, q) in world.iter().zip(&got[0]) {
        assert!(close(*p, *q, 5.1e-7), "{p:?} vs {q:?}");
    }
}

#[test]
fn ptx_round_trip_with_transforms() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("two.ptx");
    let a = grid(300, 1.25);
    let b = grid(41, -0.75);
    let t_a = [10.0, -20.0, 3.5];
    // The second scan comes from a lazy iterator without an exact length: the writer must
    // fill in the column count after the points.
    type Lazy = std::iter::Filter<std::vec::IntoIter<[f64; 3]>, fn(&[f64; 3]) -> bool>;
    let lazy = |v: Vec<[f64; 3]>| -> Lazy { v.into_iter().filter(|_| true) };
    let scans = vec![
        WriterScan::local(
            lazy(a.clone()),
            Some(Pose {
                rotation: [H, 0.0, 0.0, H],
                translation_m: t_a,
            }),
        ),
        WriterScan::local(lazy(b.clone()), None),
    ];
    assert_eq!(damwatch::cloud::ptx::write(&path, scans).unwrap(), 341);
    let (info, got) = read_any(&path).unwrap();
    assert_eq!(info.format, damwatch::cloud::Format::Ptx);
    assert_eq!(info.declared_points, Some(341));
    assert_eq!(info.scans[0].origin, Some(t_a));
    assert_eq!(info.scans[1].origin, Some([0.0; 3]));
    // Error budget: local values printed with 6 decimals (±5e-7 each; a rotation row mixes
    // them with weights of total magnitude ≤ √2 here), matrix entries with 9 decimals (±5e-10
    // times coordinates ≤ 10 m), translation with 6 decimals (±5e-7): ≤ 1.3e-6 m.
    for (p, q) in a.iter().zip(&got[0]) {
        let want = [-p[1] + t_a[0], p[0] + t_a[1], p[2] + t_a[2]];
        assert!(close(*q, want, 1.3e-6), "{q:?} vs {want:?}");
    }
    for (p, q) in b.iter().zip(&got[1]) {
        assert!(close(*p, *q, 5.1e-7), "{p:?} vs {q:?}");
    }
    // An exact-length iterator gets a plain header; the points must be the same either way.
    let plain = tmp.path().join("plain.ptx");
    damwatch::cloud::ptx::write(&plain, [WriterScan::local(b.clone(), None)]).unwrap();
    let text = std::fs::read_to_string(&plain).unwrap();
    assert!(text.starts_with("41\n1\n"), "{}", &text[..20]);
    assert_eq!(read_ptx(&plain).unwrap().1[0], got[1]);
}

#[test]
fn writers_reject_what_their_format_cannot_hold() {
    let tmp = tempfile::tempdir().unwrap();
    let ptx = tmp.path().join("zero.ptx");
    let err = damwatch::cloud::ptx::write(
        &ptx,
        [WriterScan::local(vec![[1.0, 2.0, 3.0], [0.0; 3]], None)],
    )
    .unwrap_err();
    assert_error_names_file(&err, &ptx, "missing points");
    assert!(!ptx.exists() && !tmp.path().join("zero.ptx.part").exists());
    let e57 = tmp.path().join("nan.e57");
    let err =
        damwatch::cloud::e57::write(&e57, [WriterScan::local(vec![[f64::NAN, 0.0, 0.0]], None)])
            .unwrap_err();
    assert_error_names_file(&err, &e57, "non-finite");
    assert!(!e57.exists());
    let err = damwatch::cloud::e57::write(
        &e57,
        [WriterScan::local(
            vec![[1.0, 0.0, 0.0]],
            Some(Pose {
                rotation: [0.0; 4],
                translation_m: [0.0; 3],
            }),
        )],
    )
    .unwrap_err();
    assert_error_names_file(&err, &e57, "quaternion");
}

/// GPS second 1 000 000 000 was 2011-09-14T01:46:25Z (GPS−UTC was 15 s then), a widely
/// published conversion; 2017-01-01T00:00:00Z, just after the last leap second, is GPS
/// (1483228800 − 315964800) + 18 s.
#[test]
fn gps_time_converts_with_leap_seconds() {
    let t = gps_seconds_to_utc(1e9).unwrap();
    assert_eq!(t, Utc.with_ymd_and_hms(2011, 9, 14, 1, 46, 25).unwrap());
    let t = Utc.with_ymd_and_hms(2017, 1, 1, 0, 0, 0).unwrap();
    assert_eq!(utc_to_gps_seconds(t), 1_167_264_018.0);
    assert_eq!(gps_seconds_to_utc(1_167_264_018.0), Some(t));
    // One second earlier in GPS time is the leap second 2016-12-31T23:59:60, folded onto
    // midnight; two seconds earlier is 23:59:59.
    assert_eq!(gps_seconds_to_utc(1_167_264_017.0), Some(t));
    assert_eq!(
        gps_seconds_to_utc(1_167_264_016.0),
        Some(Utc.with_ymd_and_hms(2016, 12, 31, 23, 59, 59).unwrap())
    );
    for bad in [0.0, -5.0, f64::NAN, f64::INFINITY, 1e12] {
        assert_eq!(gps_seconds_to_utc(bad), None, "{bad}");
    }
}

// ---------------------------------------------------------------------------------------------
// E57 files built by hand: pages, checksums, packets

fn crc32c(data: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in data {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0x82F6_3B78
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

/// Logical bytes (no checksums) → pages of 1020 bytes + a big-endian CRC32C each.
fn paginate(logical: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    for chunk in logical.chunks(1020) {
        let mut page = chunk.to_vec();
        page.resize(1020, 0);
        let crc = crc32c(&page);
        out.extend_from_slice(&page);
        out.extend_from_slice(&crc.to_be_bytes());
    }
    out
}

fn unpaginate(physical: &[u8]) -> Vec<u8> {
    physical
        .chunks(1024)
        .flat_map(|p| p[..p.len().min(1020)].to_vec())
        .collect()
}

fn phys(logical: usize) -> u64 {
    (logical / 1020 * 1024 + logical % 1020) as u64
}

/// Re-writes the 48-byte header inside logical page data.
fn set_header(logical: &mut [u8], phys_len: u64, xml_phys: u64, xml_len: u64) {
    logical[0..8].copy_from_slice(b"ASTM-E57");
    logical[8..12].copy_from_slice(&1u32.to_le_bytes());
    logical[12..16].copy_from_slice(&0u32.to_le_bytes());
    logical[16..24].copy_from_slice(&phys_len.to_le_bytes());
    logical[24..32].copy_from_slice(&xml_phys.to_le_bytes());
    logical[32..40].copy_from_slice(&xml_len.to_le_bytes());
    logical[40..48].copy_from_slice(&1024u64.to_le_bytes());
}

/// One data packet holding the given byte streams.
fn data_packet(streams: &[Vec<u8>]) -> Vec<u8> {
    let body: usize = streams.iter().map(Vec::len).sum();
    let mut len = 6 + 2 * streams.len() + body;
    len += (4 - len % 4) % 4;
    let mut p = vec![1u8, 0];
    p.extend_from_slice(&((len - 1) as u16).to_le_bytes());
    p.extend_from_slice(&(streams.len() as u16).to_le_bytes());
    for s in streams {
        p.extend_from_slice(&(s.len() as u16).to_le_bytes());
    }
    for s in streams {
        p.extend_from_slice(s);
    }
    p.resize(len, 0);
    p
}

/// A compressed vector section starting at logical offset `at`, its data packets right behind
/// its 32-byte header.
fn cv_section(at: usize, packets: &[u8]) -> Vec<u8> {
    let mut s = vec![1u8];
    s.extend_from_slice(&[0; 7]);
    s.extend_from_slice(&((32 + packets.len()) as u64).to_le_bytes());
    s.extend_from_slice(&phys(at + 32).to_le_bytes());
    s.extend_from_slice(&0u64.to_le_bytes());
    s.extend_from_slice(packets);
    s
}

/// One `data3D` child: a scan of `records` with `prototype` whose section is at `file_offset`.
fn scan_xml(guid: &str, file_offset: u64, records: u64, prototype: &str) -> String {
    format!(
        r#"<vectorChild type="Structure">
<guid type="String"><![CDATA[{guid}]]></guid>
<points type="CompressedVector" fileOffset="{file_offset}" recordCount="{records}">
<prototype type="Structure">{prototype}</prototype>
<codecs type="Vector" allowHeterogeneousChildren="1"></codecs>
</points>
</vectorChild>
"#
    )
}

/// A complete E57 file: `sections` at logical (= physical) offset 48, then the XML section with
/// `data3d` as the children of `data3D` and `extra` before `images2D`.
fn e57_file(sections: &[u8], data3d: &str, extra: &str) -> Vec<u8> {
    let mut logical = vec![0u8; 48];
    logical.extend_from_slice(sections);
    while !logical.len().is_multiple_of(4) {
        logical.push(0);
    }
    let xml = format!(
        r#"<?xml version="1.0" encoding="UTF-8"?>
<e57Root type="Structure" xmlns="http://www.astm.org/COMMIT/E57/2010-e57-v1.0">
<formatName type="String"><![CDATA[ASTM E57 3D Imaging Data File]]></formatName>
<guid type="String"><![CDATA[{{root}}]]></guid>
<versionMajor type="Integer">1</versionMajor>
<versionMinor type="Integer">0</versionMinor>
<data3D type="Vector" allowHeterogeneousChildren="1">
{data3d}</data3D>
{extra}<images2D type="Vector" allowHeterogeneousChildren="1"></images2D>
</e57Root>
"#
    );
    let xml_logical = logical.len();
    logical.extend_from_slice(xml.as_bytes());
    let pages = logical.len().div_ceil(1020) as u64;
    set_header(
        &mut logical,
        pages * 1024,
        phys(xml_logical),
        xml.len() as u64,
    );
    paginate(&logical)
}

/// A complete E57 file: one scan with `prototype` (XML elements) and `records`, whose binary
/// section holds `packets`.
fn build_e57(prototype: &str, records: u64, packets: &[u8]) -> Vec<u8> {
    e57_file(
        &cv_section(48, packets),
        &scan_xml("{scan}", 48, records, prototype),
        "",
    )
}

const XYZ_1BIT: &str = r#"<cartesianX type="Integer" minimum="0" maximum="1"/><cartesianY type="Integer" minimum="0" maximum="1"/><cartesianZ type="Integer" minimum="0" maximum="1"/>"#;

fn write_file(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

/// A small valid file from the writer, for mutations.
fn valid_e57(dir: &Path) -> Vec<u8> {
    let p = dir.join("valid.e57");
    damwatch::cloud::e57::write(
        &p,
        [
            WriterScan::local(grid(60, 1.0), Some(Pose::at([1.0, 2.0, 3.0]))),
            WriterScan::local(grid(20, 2.0), None),
        ],
    )
    .unwrap();
    std::fs::read(p).unwrap()
}

#[test]
fn hand_built_e57_files_read_and_hostile_ones_fail_cleanly() {
    let tmp = tempfile::tempdir().unwrap();
    // A well-formed file: 8 records of 1-bit coordinates, x = 1 for the first four.
    let ok = build_e57(
        XYZ_1BIT,
        8,
        &data_packet(&[vec![0x0f], vec![0x00], vec![0xff]]),
    );
    let p = write_file(tmp.path(), "ok.e57", &ok);
    let (_, scans) = read_e57(&p).unwrap();
    assert_eq!(scans[0].len(), 8);
    assert_eq!(scans[0][0], [1.0, 0.0, 1.0]);
    assert_eq!(scans[0][7], [0.0, 0.0, 1.0]);

    // Unbalanced packets: the x stream gets 60 000 bytes a packet (480 000 values), y and z one
    // byte (8 values). Each packet yields 8 points while x's queue grows by 479 992 values of
    // 16 bytes; 40 packets would hold ~300 MB. The guard stops after about 1 MiB of input.
    let packet = data_packet(&[vec![0x55; 60_000], vec![0x0f], vec![0xf0]]);
    let packets: Vec<u8> = (0..40).flat_map(|_| packet.clone()).collect();
    let bad = build_e57(XYZ_1BIT, 8 * 40, &packets);
    let p = write_file(tmp.path(), "unbalanced.e57", &bad);
    let t = Instant::now();
    let err = read_e57(&p).unwrap_err();
    assert_error_names_file(&err, &p, "unbalanced");
    assert!(t.elapsed() < Duration::from_secs(5), "{:?}", t.elapsed());

    // Every field constant (min = max: zero bits): the crate would generate points from an
    // empty packet without end.
    let constant = r#"<cartesianX type="Integer" minimum="3" maximum="3"/><cartesianY type="Integer" minimum="3" maximum="3"/><cartesianZ type="Integer" minimum="3" maximum="3"/>"#;
    let bad = build_e57(constant, 1000, &data_packet(&[vec![], vec![], vec![]]));
    let p = write_file(tmp.path(), "constant.e57", &bad);
    assert_error_names_file(&read_e57(&p).unwrap_err(), &p, "zero bits");

    // A record count the file cannot hold: 10^12 records of 3 bits = 375 GB.
    let bad = build_e57(
        XYZ_1BIT,
        1_000_000_000_000,
        &data_packet(&[vec![0], vec![0], vec![0]]),
    );
    let p = write_file(tmp.path(), "lying-count.e57", &bad);
    assert_error_names_file(&read_e57(&p).unwrap_err(), &p, "more than the file");

    // A count that fits the file but exceeds the data: the reader runs into the XML section.
    let bad = build_e57(
        XYZ_1BIT,
        2000,
        &data_packet(&[vec![0x0f], vec![0x00], vec![0xff]]),
    );
    let p = write_file(tmp.path(), "short-data.e57", &bad);
    let err = read_e57(&p).unwrap_err();
    assert_error_names_file(&err, &p, "record 8");

    // No coordinates at all.
    let bad = build_e57(
        r#"<intensity type="Integer" minimum="0" maximum="255"/>"#,
        1,
        &data_packet(&[vec![7]]),
    );
    let p = write_file(tmp.path(), "no-xyz.e57", &bad);
    assert_error_names_file(&read_e57(&p).unwrap_err(), &p, "neither cartesian");
}

#[test]
fn e57_xml_with_many_namespaces_or_deep_nesting_is_refused_before_parsing() {
    let tmp = tempfile::tempdir().unwrap();
    let section = cv_section(48, &data_packet(&[vec![0x0f], vec![0x00], vec![0xff]]));
    let scan = scan_xml("{scan}", 48, 8, XYZ_1BIT);

    // 10 000 nested elements, each declaring a new prefix (about 300 KB of XML): the XML parser
    // would need O(D³) time for it, minutes at this size. Refused at the 65th declaration.
    let d = 10_000;
    let nest: String = (0..d)
        .map(|i| format!(r#"<n{i} xmlns:p{i}="u">"#))
        .chain((0..d).rev().map(|i| format!("</n{i}>")))
        .collect();
    let p = write_file(tmp.path(), "xmlns.e57", &e57_file(&section, &scan, &nest));
    assert_error_names_file(&read_e57(&p).unwrap_err(), &p, "more than 64 namespaces");

    // Plain nesting far deeper than any E57 document.
    let nest: String = "<a>".repeat(1000) + &"</a>".repeat(1000);
    let p = write_file(tmp.path(), "deep.e57", &e57_file(&section, &scan, &nest));
    assert_error_names_file(&read_e57(&p).unwrap_err(), &p, "more than 256 levels");

    // A document type declaration could define entities that expand to elements.
    let mut doc = e57_file(&section, &scan, "");
    let logical = unpaginate(&doc);
    let xml_at = u64::from_le_bytes(logical[24..32].try_into().unwrap()) as usize;
    let mut l = logical.clone();
    let decl = b"<!DOCTYPE e57Root>\n";
    let at = xml_at + l[xml_at..].iter().position(|&b| b == b'\n').unwrap() + 1;
    l.splice(at..at, decl.iter().copied());
    let xml_len = u64::from_le_bytes(l[32..40].try_into().unwrap()) + decl.len() as u64;
    let pages = l.len().div_ceil(1020) as u64;
    set_header(&mut l, pages * 1024, xml_at as u64, xml_len);
    doc = paginate(&l);
    let p = write_file(tmp.path(), "doctype.e57", &doc);
    assert_error_names_file(&read_e57(&p).unwrap_err(), &p, "document type");

    // Within the bounds, and with `xmlns`, `<` and deep-looking markup inside comments, CDATA,
    // attribute values and processing instructions (none of which count), the file reads.
    let noise = "<x>".repeat(300);
    let quiet = format!(
        r#"<!-- {noise} xmlns xmlns:a="u" - > --><?pi {noise} xmlns ?><e57x:ext xmlns:e57x="urn:x" note="{} xmlns:q='u' &lt;a/>"/><name type="String"><![CDATA[{noise} xmlns:z="u" ]] >]]></name>{}{}"#,
        "xmlns ".repeat(100),
        "<b>".repeat(240),
        "</b>".repeat(240),
    );
    let p = write_file(tmp.path(), "quiet.e57", &e57_file(&section, &scan, &quiet));
    let (_, scans) = read_e57(&p).unwrap();
    assert_eq!(scans[0].len(), 8);
}

#[test]
fn e57_scans_must_have_their_own_binary_sections() {
    let tmp = tempfile::tempdir().unwrap();
    // One packet of 1-bit coordinates: 1000 bytes a stream, 8000 records, about 3 KB.
    let packet = data_packet(&[vec![0x0f; 1000], vec![0x33; 1000], vec![0x55; 1000]]);
    let records = 8000;
    let section = cv_section(48, &packet);
    let scans = |k: usize, n: u64| -> String {
        (0..k)
            .map(|i| scan_xml(&format!("{{scan-{i}}}"), 48, n, XYZ_1BIT))
            .collect()
    };

    // One scan reads.
    let p = write_file(
        tmp.path(),
        "one.e57",
        &e57_file(&section, &scans(1, records), ""),
    );
    assert_eq!(read_e57(&p).unwrap().1[0].len(), 8000);

    // 1000 scans pointing at the same section: each fits the file on its own, together they
    // declare 8 million points (and would spill 190 MB) from a file of about 300 KB.
    let p = write_file(
        tmp.path(),
        "aliased-many.e57",
        &e57_file(&section, &scans(1000, records), ""),
    );
    let err = E57Source::open(&p).unwrap_err();
    assert_error_names_file(&err, &p, "scans together declare 8000000 records");

    // Two scans on the same section, few enough records to pass the sum: still refused.
    let p = write_file(
        tmp.path(),
        "aliased-two.e57",
        &e57_file(&section, &scans(2, 100), ""),
    );
    let err = E57Source::open(&p).unwrap_err();
    assert_error_names_file(&err, &p, "scans 0 and 1 share binary data");

    // Two sections back to back, one scan each: read, every point once.
    let second_at = 48 + section.len();
    let mut both = section.clone();
    both.extend_from_slice(&cv_section(second_at, &packet));
    let xml = scan_xml("{a}", 48, records, XYZ_1BIT)
        + &scan_xml("{b}", phys(second_at), records, XYZ_1BIT);
    let p = write_file(tmp.path(), "two.e57", &e57_file(&both, &xml, ""));
    let (info, got) = read_e57(&p).unwrap();
    assert_eq!(info.declared_points, Some(16_000));
    assert_eq!((got[0].len(), got[1].len()), (8000, 8000));

    // The first section claiming the second one's bytes as well.
    let mut over = both.clone();
    over[8..16].copy_from_slice(&(2 * section.len() as u64).to_le_bytes());
    let xml = scan_xml("{a}", 48, records, XYZ_1BIT)
        + &scan_xml("{b}", phys(second_at), records, XYZ_1BIT);
    let p = write_file(tmp.path(), "overlap.e57", &e57_file(&over, &xml, ""));
    assert_error_names_file(&E57Source::open(&p).unwrap_err(), &p, "share binary data");

    // A section longer than the file, and point data outside the section.
    let mut long = section.clone();
    long[8..16].copy_from_slice(&(1u64 << 40).to_le_bytes());
    let p = write_file(tmp.path(), "long.e57", &e57_file(&long, &scans(1, 8), ""));
    assert_error_names_file(
        &E57Source::open(&p).unwrap_err(),
        &p,
        "claims 1099511627776 bytes",
    );
    let mut away = section.clone();
    away[16..24].copy_from_slice(&phys(4000).to_le_bytes());
    let p = write_file(tmp.path(), "away.e57", &e57_file(&away, &scans(1, 8), ""));
    assert_error_names_file(
        &E57Source::open(&p).unwrap_err(),
        &p,
        "outside its binary section",
    );
}

#[test]
fn hostile_e57_headers_fail_fast_with_the_reason() {
    let tmp = tempfile::tempdir().unwrap();
    let valid = valid_e57(tmp.path());
    assert_eq!(
        read_e57(&write_file(tmp.path(), "v.e57", &valid))
            .unwrap()
            .1[0]
            .len(),
        60
    );
    let logical = unpaginate(&valid);

    // Wrong magic (checksum recomputed, so only the signature is wrong).
    let mut l = logical.clone();
    l[0..8].copy_from_slice(b"ASTM-E58");
    let p = write_file(tmp.path(), "magic.e57", &paginate(&l));
    assert_error_names_file(&read_e57(&p).unwrap_err(), &p, "signature");

    // Truncated: one page short, then shorter than a header, then empty.
    let p = write_file(tmp.path(), "truncated.e57", &valid[..valid.len() - 1024]);
    assert_error_names_file(&read_e57(&p).unwrap_err(), &p, "truncated");
    let p = write_file(tmp.path(), "stub.e57", &valid[..30]);
    assert_error_names_file(&read_e57(&p).unwrap_err(), &p, "48-byte");
    let p = write_file(tmp.path(), "empty.e57", b"");
    assert!(read_any(&p).unwrap_err().to_string().contains("empty.e57"));

    // A 4 GB XML section claimed in a file of a few pages: refused before any allocation.
    let mut l = logical.clone();
    l[32..40].copy_from_slice(&(4u64 << 30).to_le_bytes());
    let p = write_file(tmp.path(), "xml4g.e57", &paginate(&l));
    let t = Instant::now();
    let err = read_e57(&p).unwrap_err();
    assert!(t.elapsed() < Duration::from_secs(1), "{:?}", t.elapsed());
    assert_error_names_file(&err, &p, "claims an XML section of 4294967296 bytes");

    // The XML offset beyond the end, and a lying physical length.
    let mut l = logical.clone();
    l[24..32].copy_from_slice(&(1u64 << 40).to_le_bytes());
    let p = write_file(tmp.path(), "xmloff.e57", &paginate(&l));
    assert_error_names_file(&read_e57(&p).unwrap_err(), &p, "offset");
    let mut l = logical.clone();
    l[16..24].copy_from_slice(&(1u64 << 33).to_le_bytes());
    let p = write_file(tmp.path(), "length.e57", &paginate(&l));
    assert_error_names_file(&read_e57(&p).unwrap_err(), &p, "8589934592 bytes");

    // A flipped bit without a new checksum.
    let mut v = valid.clone();
    v[200] ^= 0x10;
    let p = write_file(tmp.path(), "crc.e57", &v);
    assert_error_names_file(&read_e57(&p).unwrap_err(), &p, "checksum");

    // Binary garbage with an .e57 extension.
    let garbage: Vec<u8> = (0..5000u32)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();
    let p = write_file(tmp.path(), "garbage.e57", &garbage);
    assert!(
        read_any(&p)
            .unwrap_err()
            .to_string()
            .contains("garbage.e57")
    );
}

#[test]
fn non_finite_e57_coordinates_are_errors() {
    let tmp = tempfile::tempdir().unwrap();
    for (name, bad) in [("nan.e57", f64::NAN), ("inf.e57", f64::INFINITY)] {
        let p = tmp.path().join(name);
        // The crate's writer, since damwatch's refuses to write such values.
        let mut w = e57::E57Writer::from_file(&p, "{g}").unwrap();
        let mut pc = w
            .add_pointcloud(
                "{s}",
                vec![
                    e57::Record::CARTESIAN_X_F64,
                    e57::Record::CARTESIAN_Y_F64,
                    e57::Record::CARTESIAN_Z_F64,
                ],
            )
            .unwrap();
        for v in [1.0, bad] {
            pc.add_point(vec![
                e57::RecordValue::Double(v),
                e57::RecordValue::Double(0.0),
                e57::RecordValue::Double(0.0),
            ])
            .unwrap();
        }
        pc.finalize().unwrap();
        w.finalize().unwrap();
        let err = read_e57(&p).unwrap_err();
        assert_error_names_file(&err, &p, "point 1 has a non-finite coordinate");
    }
}

// ---------------------------------------------------------------------------------------------
// Hostile PTX

const PTX_HEADER: &str = "2\n2\n1 2 3\n1 0 0\n0 1 0\n0 0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n1 2 3 1\n";

fn small_ptx() -> String {
    format!("{PTX_HEADER}0.5 0.5 0.5 0.1\n0 0 0 0.5\n1.5 -2 3e-1 0.2 10 20 30\n4 5 6 0.3\n")
}

#[test]
fn small_ptx_reads_and_crlf_is_accepted() {
    let tmp = tempfile::tempdir().unwrap();
    let lf = write_file(tmp.path(), "lf.ptx", small_ptx().as_bytes());
    let (info, scans) = read_ptx(&lf).unwrap();
    assert_eq!(info.scans[0].points, Some(4));
    assert_eq!(info.scans[0].origin, Some([1.0, 2.0, 3.0]));
    // Identity rotation, translation (1, 2, 3); the "0 0 0" cell is skipped.
    assert_eq!(
        scans[0],
        vec![[1.5, 2.5, 3.5], [2.5, 0.0, 3.3], [5.0, 7.0, 9.0]]
    );
    let crlf = write_file(
        tmp.path(),
        "crlf.ptx",
        small_ptx().replace('\n', "\r\n").as_bytes(),
    );
    assert_eq!(read_ptx(&crlf).unwrap().1, scans);
    // No newline after the last line, and blank lines after the last scan.
    let s = small_ptx();
    let p = write_file(tmp.path(), "nonl.ptx", s.trim_end().as_bytes());
    assert_eq!(read_ptx(&p).unwrap().1, scans);
    let p = write_file(tmp.path(), "blank.ptx", format!("{s}\n\n").as_bytes());
    assert_eq!(read_ptx(&p).unwrap().1, scans);
}

#[test]
fn hostile_ptx_fails_with_the_file_and_the_reason() {
    let tmp = tempfile::tempdir().unwrap();
    let good = small_ptx();
    let cases: Vec<(&str, String, &str)> = vec![
        (
            "truncated.ptx",
            good[..good.len() - 9].to_string(),
            "truncated",
        ),
        (
            "header-cut.ptx",
            PTX_HEADER.split_inclusive('\n').take(5).collect(),
            "truncated",
        ),
        (
            "mid-line.ptx",
            PTX_HEADER[..20].to_string(),
            "expected 3 numbers, found 2",
        ),
        (
            "lying.ptx",
            good.replacen("2\n2\n", "100000\n100000\n", 1),
            "10000000000 points",
        ),
        (
            "overflow.ptx",
            good.replacen("2\n2\n", "18446744073709551615\n2\n", 1),
            "overflows",
        ),
        (
            "negative.ptx",
            good.replacen("2\n", "-2\n", 1),
            "whole number",
        ),
        (
            "words.ptx",
            good.replacen("2\n", "two\n", 1),
            "whole number",
        ),
        (
            "nan-header.ptx",
            good.replacen("1 2 3\n", "1 NaN 3\n", 1),
            "not a finite number",
        ),
        (
            "inf-matrix.ptx",
            good.replacen("1 2 3 1\n", "1 2 inf 1\n", 1),
            "not a finite number",
        ),
        (
            "nan-point.ptx",
            good.replacen("4 5 6 0.3", "4 nan 6 0.3", 1),
            "non-finite",
        ),
        (
            "inf-point.ptx",
            good.replacen("4 5 6 0.3", "4 5 -inf 0.3", 1),
            "non-finite",
        ),
        (
            "nan-intensity.ptx",
            good.replacen("4 5 6 0.3", "4 5 6 NaN", 1),
            "not a finite",
        ),
        (
            "text-point.ptx",
            good.replacen("4 5 6 0.3", "4 5 six 0.3", 1),
            "not a number",
        ),
        (
            "short-point.ptx",
            good.replacen("4 5 6 0.3", "4 5 6", 1),
            "expected 4 or 7",
        ),
        (
            "long-point.ptx",
            good.replacen("4 5 6 0.3", "4 5 6 0.3 1 2 3 4 5", 1),
            "more than 7",
        ),
        (
            "projective.ptx",
            good.replacen("1 0 0 0\n", "1 0 0 0.5\n", 1),
            "affine",
        ),
        (
            "singular.ptx",
            good.replacen("0 0 1 0\n", "0 0 0 0\n", 1),
            "singular",
        ),
        (
            "matrix-short.ptx",
            good.replacen("0 1 0 0\n", "0 1 0\n", 1),
            "expected 4 numbers",
        ),
        ("empty.ptx", String::new(), "empty"),
        ("blank.ptx", "\n\n  \n".to_string(), "no scan"),
    ];
    for (name, content, cause) in cases {
        let p = write_file(tmp.path(), name, content.as_bytes());
        let err = read_ptx(&p).expect_err(name);
        assert_error_names_file(&err, &p, cause);
    }

    // A 5 MB single line: refused after 4 KiB, quickly, without reading it whole.
    let mut huge = vec![b'7'; 5 * 1024 * 1024];
    huge.push(b'\n');
    let p = write_file(tmp.path(), "longline.ptx", &huge);
    let t = Instant::now();
    assert_error_names_file(&read_ptx(&p).unwrap_err(), &p, "longer than 4096 bytes");
    assert!(t.elapsed() < Duration::from_secs(1), "{:?}", t.elapsed());
    let mut in_points = PTX_HEADER.as_bytes().to_vec();
    in_points.extend_from_slice(&huge);
    let p = write_file(tmp.path(), "longpoint.ptx", &in_points);
    assert_error_names_file(&read_ptx(&p).unwrap_err(), &p, "line 11 is longer");

    // Binary garbage with a .ptx extension: detection refuses it, the reader directly too.
    let garbage: Vec<u8> = (0..5000u32)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 7) as u8)
        .collect();
    let p = write_file(tmp.path(), "garbage.ptx", &garbage);
    assert_error_names_file(&read_any(&p).unwrap_err(), &p, "binary");
    assert!(
        read_ptx(&p)
            .unwrap_err()
            .to_string()
            .contains("garbage.ptx")
    );
}

#[test]
fn ptx_origin_that_overflows_is_an_error() {
    let tmp = tempfile::tempdir().unwrap();
    // Every number is finite, and so are the points, but the header position (not the matrix
    // translation) transformed by the matrix is 1e300 · 1e300 = inf.
    let ptx = "1\n2\n1e300 0 0\n1 0 0\n0 1 0\n0 0 1\n1e300 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n0 0 0 0.5\n1 2 3 0.5\n";
    let p = write_file(tmp.path(), "inf-origin.ptx", ptx.as_bytes());
    assert_error_names_file(
        &read_ptx(&p).unwrap_err(),
        &p,
        "transformed by the matrix is not finite",
    );
    // The same scan with a position that stays finite reads, with that origin.
    let p = write_file(
        tmp.path(),
        "finite-origin.ptx",
        ptx.replacen("1e300 0 0\n1 0 0", "2 0 0\n1 0 0", 1)
            .as_bytes(),
    );
    let (info, scans) = read_ptx(&p).unwrap();
    assert_eq!(info.scans[0].origin, Some([2e300, 0.0, 0.0]));
    assert_eq!(scans[0], vec![[1e300, 2.0, 3.0]]);
}

// ---------------------------------------------------------------------------------------------
// Property tests: arbitrary and mutated input gives Ok or Err, never a panic

/// Applies byte edits: (position fraction, new byte, kind 0 = replace, 1 = insert, 2 = delete).
fn mutate(mut bytes: Vec<u8>, edits: &[(f64, u8, u8)]) -> Vec<u8> {
    for &(at, b, kind) in edits {
        if bytes.is_empty() {
            bytes.push(b);
            continue;
        }
        let i = ((at * bytes.len() as f64) as usize).min(bytes.len() - 1);
        match kind {
            0 => bytes[i] = b,
            1 => bytes.insert(i, b),
            _ => {
                bytes.remove(i);
            }
        }
    }
    bytes
}

/// Reads a file to the end, whatever happens; returns the points delivered on success.
fn try_read(path: &Path, e57: bool) -> Option<usize> {
    let r = if e57 { read_e57(path) } else { read_ptx(path) };
    r.ok().map(|(_, s)| s.iter().map(Vec::len).sum())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 96, ..ProptestConfig::default() })]

    #[test]
    fn ptx_arbitrary_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..2000)) {
        let tmp = tempfile::tempdir().unwrap();
        let p = write_file(tmp.path(), "a.ptx", &bytes);
        let _ = try_read(&p, false);
    }

    #[test]
    fn ptx_mutated(edits in proptest::collection::vec((0.0..1.0f64, any::<u8>(), 0u8..3), 1..8)) {
        let tmp = tempfile::tempdir().unwrap();
        let two = format!("{}{}", small_ptx(), small_ptx());
        let p = write_file(tmp.path(), "m.ptx", &mutate(two.into_bytes(), &edits));
        if let Some(n) = try_read(&p, false) {
            // The declared cells bound what can come out.
            prop_assert!(n <= 64);
        }
    }

    #[test]
    fn ptx_mutated_text(edits in proptest::collection::vec((0.0..1.0f64, prop::sample::select(b"0123456789.-+eE \n\r\tnaif".to_vec()), 0u8..3), 1..8)) {
        let tmp = tempfile::tempdir().unwrap();
        let p = write_file(tmp.path(), "t.ptx", &mutate(small_ptx().into_bytes(), &edits));
        let _ = try_read(&p, false);
    }

    #[test]
    fn e57_arbitrary_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..3000), magic in any::<bool>()) {
        let tmp = tempfile::tempdir().unwrap();
        let mut bytes = bytes;
        if magic && bytes.len() >= 8 {
            bytes[..8].copy_from_slice(b"ASTM-E57");
        }
        let p = write_file(tmp.path(), "a.e57", &bytes);
        let _ = try_read(&p, true);
    }

    /// Mutations of a valid file's logical content, re-paginated with correct checksums, so
    /// they reach the XML parser and the packet decoder instead of failing the checksum.
    #[test]
    fn e57_mutated(edits in proptest::collection::vec((0.0..1.0f64, any::<u8>(), 0u8..1), 1..6)) {
        let tmp = tempfile::tempdir().unwrap();
        let logical = unpaginate(&valid_e57(tmp.path()));
        let p = write_file(tmp.path(), "m.e57", &paginate(&mutate(logical, &edits)));
        if let Some(n) = try_read(&p, true) {
            // Counts are checked against the file: a few thousand records at most.
            prop_assert!(n < 100_000);
        }
    }

    /// Mutations of the hand-built file's header, packet and XML, where edits matter most.
    #[test]
    fn e57_hand_built_mutated(edits in proptest::collection::vec((0.0..1.0f64, any::<u8>(), 0u8..3), 1..6)) {
        let tmp = tempfile::tempdir().unwrap();
        let ok = build_e57(XYZ_1BIT, 8, &data_packet(&[vec![0x0f], vec![0x00], vec![0xff]]));
        let p = write_file(tmp.path(), "h.e57", &paginate(&mutate(unpaginate(&ok), &edits)));
        let _ = try_read(&p, true);
    }
}

// ---------------------------------------------------------------------------------------------
// Throughput (not run by default): `cargo test --test formats e57_ptx -- --ignored --nocapture`

#[test]
#[ignore = "measures throughput on generated multi-million point files"]
fn read_throughput() {
    let tmp = tempfile::tempdir().unwrap();
    let n: usize = std::env::var("DAMWATCH_TP_POINTS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2_000_000);
    let points = || {
        (0..n).map(|i| {
            let a = i as f64 * 1e-4;
            [
                20.0 + a.cos() * 3.0,
                (i % 2000) as f64 * 0.01,
                a.sin() * 3.0 + 1.0,
            ]
        })
    };
    for fmt in ["e57", "ptx"] {
        let p = tmp.path().join(format!("tp.{fmt}"));
        let t = Instant::now();
        let scan = WriterScan::local(points(), Some(Pose::at([5.0, 6.0, 7.0])));
        if fmt == "e57" {
            damwatch::cloud::e57::write(&p, [scan]).unwrap();
        } else {
            damwatch::cloud::ptx::write(&p, [scan]).unwrap();
        }
        let write_s = t.elapsed().as_secs_f64();
        let size = std::fs::metadata(&p).unwrap().len();
        let t = Instant::now();
        let mut src = damwatch::cloud::open(&p, &Default::default()).unwrap();
        let mut chunk = PointChunk::default();
        let mut got = 0usize;
        while src
            .next_chunk(&mut chunk, damwatch::cloud::DEFAULT_CHUNK_POINTS)
            .unwrap()
        {
            got += chunk.xyz.len();
        }
        let read_s = t.elapsed().as_secs_f64();
        assert_eq!(got, n);
        println!(
            "{fmt}: {n} points, {:.1} MB; write {:.2} s ({:.2} M points/s); read {:.2} s ({:.2} M points/s)",
            size as f64 / 1e6,
            write_s,
            n as f64 / write_s / 1e6,
            read_s,
            n as f64 / read_s / 1e6
        );
    }
}
