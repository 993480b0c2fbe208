//! PLY, PTS and delimited-text readers and writers: public samples, generated samples, round
//! trips, hostile input and property tests.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};

use damwatch::cloud::ascii::{self, Separator};
use damwatch::cloud::{self, CloudError, PointChunk, ReadOptions, ply, pts};
use proptest::prelude::*;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// Reads every point of `path` (chunks of `chunk` points), returning them and the points per scan.
fn read_chunked(
    path: &Path,
    options: &ReadOptions,
    chunk_points: usize,
) -> Result<(Vec<[f64; 3]>, Vec<u64>), CloudError> {
    let mut src = cloud::open(path, options)?;
    let mut chunk = PointChunk::default();
    let mut all = Vec::new();
    let mut per_scan = Vec::new();
    while src.next_chunk(&mut chunk, chunk_points)? {
        assert!(
            !chunk.xyz.is_empty(),
            "a chunk reported as read must hold points"
        );
        assert!(chunk.xyz.len() <= chunk_points.max(1));
        if per_scan.len() <= chunk.scan {
            per_scan.resize(chunk.scan + 1, 0);
        }
        per_scan[chunk.scan] += chunk.xyz.len() as u64;
        all.extend_from_slice(&chunk.xyz);
    }
    assert!(
        chunk.xyz.is_empty(),
        "the end of the file comes with an empty chunk"
    );
    Ok((all, per_scan))
}

fn read_all(path: &Path) -> Result<Vec<[f64; 3]>, CloudError> {
    read_chunked(path, &ReadOptions::default(), 65_536).map(|r| r.0)
}

/// The error reading `path` gives; checks that it names the file.
fn error_of(path: &Path) -> String {
    let e = match read_all(path) {
        Ok(p) => panic!(
            "{} read {} points, expected an error",
            path.display(),
            p.len()
        ),
        Err(e) => e.to_string(),
    };
    let name = path.file_name().unwrap().to_string_lossy();
    assert!(e.contains(&*name), "error does not name the file: {e}");
    e
}

fn assert_error(path: &Path, needles: &[&str]) -> String {
    let e = error_of(path);
    for n in needles {
        assert!(e.contains(n), "expected {n:?} in: {e}");
    }
    e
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

fn write_bytes(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

/// Points spread over a few hundred metres with millimetre-and-below detail.
fn sample_points(n: usize, seed: u64) -> Vec<[f64; 3]> {
    let mut rng = StdRng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            [
                rng.random_range(-300.0..300.0) + 2_600_000.0,
                rng.random_range(-300.0..300.0) + 1_200_000.0,
                rng.random_range(0.0..80.0) + 400.0,
            ]
        })
        .collect()
}

// ---------------------------------------------------------------------------------------------
// Public samples.

fn shared_data() -> Option<PathBuf> {
    let d = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data");
    if d.join("README.md").is_file() {
        Some(d)
    } else {
        println!(
            "skipped: the shared sample data ({}) is not present",
            d.display()
        );
        None
    }
}

/// The README's expectation for one file: `None` for ERR rows, else count and bbox.
type Expected = Option<(u64, [f64; 3], [f64; 3])>;

fn readme_rows(readme: &str, folder: &str) -> Vec<(String, Expected)> {
    let mut rows = Vec::new();
    for line in readme.lines() {
        let cells: Vec<&str> = line.split('|').map(str::trim).collect();
        if cells.len() < 4 || !cells[1].starts_with(folder) {
            continue;
        }
        let what = cells[3];
        if what.starts_with("ERR") {
            rows.push((cells[1].to_string(), None));
            continue;
        }
        let count = what
            .split_whitespace()
            .find_map(|t| {
                t.strip_prefix("n=").or_else(|| {
                    t.split(',')
                        .find_map(|e| e.strip_prefix("elements=vertex:"))
                })
            })
            .unwrap_or_else(|| panic!("no count in {what}"))
            .parse::<u64>()
            .unwrap();
        let bbox = what.split("bbox=").nth(1).unwrap();
        let nums: Vec<f64> = bbox
            .split(['(', ')', ',', ' '])
            .filter(|t| !t.is_empty() && *t != "-")
            .take(6)
            .map(|t| t.parse().unwrap())
            .collect();
        rows.push((
            cells[1].to_string(),
            Some((
                count,
                [nums[0], nums[1], nums[2]],
                [nums[3], nums[4], nums[5]],
            )),
        ));
    }
    rows
}

#[test]
fn every_public_ply_and_pts_sample_reads_as_documented() {
    let Some(data) = shared_data() else { return };
    let readme = std::fs::read_to_string(data.join("README.md")).unwrap();
    for folder in ["formats/pdal/ply/", "formats/pdal/pts/"] {
        let rows = readme_rows(&readme, folder);
        // Every file of the folder has a row, so none escapes the test.
        for entry in std::fs::read_dir(data.join(folder)).unwrap() {
            let name = entry.unwrap().file_name().to_string_lossy().into_owned();
            if name != "LICENSE" {
                assert!(
                    rows.iter().any(|(f, _)| f.ends_with(&format!("/{name}"))),
                    "{folder}{name} has no README row"
                );
            }
        }
        assert!(!rows.is_empty());
        for (file, expected) in rows {
            let path = data.join(&file);
            match expected {
                None => {
                    let e = error_of(&path);
                    println!("{file}: rejected as expected: {e}");
                }
                Some((count, lo, hi)) => {
                    let points = read_all(&path).unwrap_or_else(|e| panic!("{file}: {e}"));
                    assert_eq!(points.len() as u64, count, "{file}");
                    let (blo, bhi) = bounds(&points);
                    // The README prints bounds with 3 decimals: half a unit of the last digit.
                    let tol = 0.0005 + 1e-9;
                    for k in 0..3 {
                        assert!(
                            (blo[k] - lo[k]).abs() <= tol,
                            "{file}: min {blo:?} vs {lo:?}"
                        );
                        assert!(
                            (bhi[k] - hi[k]).abs() <= tol,
                            "{file}: max {bhi:?} vs {hi:?}"
                        );
                    }
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Samples written by plyfile and numpy (tests/data/make_format_samples.py).

#[test]
fn generated_samples_match_what_plyfile_and_numpy_read() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/formats");
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("samples.json")).unwrap()).unwrap();
    let entries = manifest.as_object().unwrap();
    assert!(entries.len() >= 10);
    for (name, want) in entries {
        let path = dir.join(name);
        // Small chunks so records cross chunk boundaries.
        let (points, per_scan) = read_chunked(&path, &ReadOptions::default(), 37)
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(
            cloud::detect(&path).unwrap().name(),
            want["format"].as_str().unwrap(),
            "{name}"
        );
        assert_eq!(
            points.len() as u64,
            want["points"].as_u64().unwrap(),
            "{name}"
        );
        if let Some(scans) = want.get("scans") {
            let scans: Vec<u64> = scans
                .as_array()
                .unwrap()
                .iter()
                .map(|s| s.as_u64().unwrap())
                .collect();
            assert_eq!(per_scan, scans, "{name}");
        }
        let (lo, hi) = bounds(&points);
        for k in 0..3 {
            for (got, key) in [(lo[k], "min"), (hi[k], "max")] {
                let w = want[key][k].as_f64().unwrap();
                // Both sides parse the same bytes with correctly rounded parsers; the manifest's
                // JSON decimal may come back one ulp off (serde_json's default float parsing),
                // so allow a relative 1e-12, far below the 1e-4 digits written.
                assert!(
                    (got - w).abs() <= 1e-12 * w.abs().max(1.0),
                    "{name} {key}[{k}]: {got} vs {w}"
                );
            }
        }
    }
}

#[test]
fn explicit_columns_override_the_header() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/formats");
    let path = dir.join("riscan_id_xyz.txt");
    // Columns Range, X, ID (zero-based 4, 1, 0): the third coordinate must be the row index.
    let (points, _) = read_chunked(
        &path,
        &ReadOptions {
            xyz_columns: Some([4, 1, 0]),
        },
        1000,
    )
    .unwrap();
    assert_eq!(points.len(), 180);
    for (i, p) in points.iter().enumerate() {
        assert_eq!(p[2], i as f64);
        assert!(p[0] >= 0.0, "range is non-negative");
    }
    let bad = read_chunked(
        &path,
        &ReadOptions {
            xyz_columns: Some([0, 1, 9]),
        },
        1000,
    )
    .unwrap_err()
    .to_string();
    assert!(
        bad.contains("line 2") && bad.contains("at least 10 columns"),
        "{bad}"
    );
}

// ---------------------------------------------------------------------------------------------
// Round trips through the writers.

#[test]
fn ply_round_trip_is_exact() {
    let dir = tempfile::tempdir().unwrap();
    let points = sample_points(3000, 1);
    for binary in [true, false] {
        let path = dir.path().join(format!("rt-{binary}.ply"));
        assert_eq!(
            ply::write(&path, points.iter().copied(), binary).unwrap(),
            3000
        );
        // Binary stores the f64 bits; ASCII the shortest decimal that parses back to the same
        // f64: both must be exact.
        assert_eq!(
            read_chunked(&path, &ReadOptions::default(), 100).unwrap().0,
            points
        );
    }
    let empty = dir.path().join("empty.ply");
    assert_eq!(ply::write(&empty, std::iter::empty(), true).unwrap(), 0);
    assert!(read_all(&empty).unwrap().is_empty());
}

#[test]
fn text_round_trips_keep_the_requested_decimals() {
    let dir = tempfile::tempdir().unwrap();
    // 20 000 lines (about 600 kB) so the delimited-text reader takes its parallel path.
    let points = sample_points(20_000, 2);
    let check = |path: &Path, decimals: i32| {
        let (back, _) = read_chunked(path, &ReadOptions::default(), 4096).unwrap();
        assert_eq!(back.len(), points.len(), "{}", path.display());
        // Rounding to `decimals` moves a value by at most half a unit of the last digit; parsing
        // back adds at most half an ulp of a value below 3e6 (< 1e-9).
        let tol = 0.5 * 10f64.powi(-decimals) + 1e-9;
        for (a, b) in points.iter().zip(&back) {
            for k in 0..3 {
                assert!(
                    (a[k] - b[k]).abs() <= tol,
                    "{}: {a:?} vs {b:?}",
                    path.display()
                );
            }
        }
    };
    for (sep, ext) in [
        (Separator::Space, "xyz"),
        (Separator::Tab, "txt"),
        (Separator::Comma, "csv"),
        (Separator::Semicolon, "csv"),
    ] {
        let path = dir.path().join(format!("rt-{sep:?}.{ext}"));
        assert_eq!(
            ascii::write(&path, points.iter().copied(), sep, 4).unwrap(),
            20_000
        );
        check(&path, 4);
    }
    let path = dir.path().join("rt.pts");
    assert_eq!(
        pts::write(&path, points.iter().copied(), 6).unwrap(),
        20_000
    );
    check(&path, 6);
    let empty = dir.path().join("empty.pts");
    assert_eq!(pts::write(&empty, std::iter::empty(), 4).unwrap(), 0);
    assert!(read_all(&empty).unwrap().is_empty());
}

#[test]
fn writers_refuse_non_finite_points() {
    let dir = tempfile::tempdir().unwrap();
    let bad = [[1.0, 2.0, 3.0], [f64::NAN, 0.0, 0.0]];
    let p = dir.path().join("bad.ply");
    let e = ply::write(&p, bad.iter().copied(), true)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("bad.ply") && e.contains("point 1") && e.contains("non-finite"),
        "{e}"
    );
    assert!(!p.exists(), "a refused PLY is not created");
    let p = dir.path().join("bad.pts");
    assert!(pts::write(&p, bad.iter().copied(), 4).is_err());
    assert!(!p.exists());
    let p = dir.path().join("bad.xyz");
    let e = ascii::write(&p, bad.iter().copied(), Separator::Space, 4)
        .unwrap_err()
        .to_string();
    assert!(e.contains("bad.xyz") && e.contains("point 1"), "{e}");
}

// ---------------------------------------------------------------------------------------------
// Hostile input.

fn ply_header(format: &str, count: u64, props: &str) -> String {
    format!("ply\nformat {format} 1.0\nelement vertex {count}\n{props}end_header\n")
}

const XYZ_F32: &str = "property float x\nproperty float y\nproperty float z\n";

fn binary_ply(points: &[[f32; 3]]) -> Vec<u8> {
    let mut b = ply_header("binary_little_endian", points.len() as u64, XYZ_F32).into_bytes();
    for p in points {
        for v in p {
            b.extend_from_slice(&v.to_le_bytes());
        }
    }
    b
}

#[test]
fn ply_hostile_input_gives_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let good = binary_ply(&[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]]);
    assert_eq!(
        read_all(&write_bytes(d, "good.ply", &good)).unwrap().len(),
        3
    );

    let truncated = write_bytes(d, "truncated.ply", &good[..good.len() - 5]);
    assert_error(&truncated, &["truncated", "3 vertex"]);

    let mut lying = ply_header("binary_little_endian", 4_000_000_000, XYZ_F32).into_bytes();
    lying.extend_from_slice(&good[good.len() - 36..]);
    assert_error(
        &write_bytes(d, "lying.ply", &lying),
        &["4000000000 vertex", "only 36"],
    );

    let nan = binary_ply(&[[1.0, 2.0, 3.0], [f32::NAN, 0.0, 0.0]]);
    let e = assert_error(&write_bytes(d, "nan.ply", &nan), &["point 1", "non-finite"]);
    assert!(e.contains("NaN"), "{e}");
    let inf = binary_ply(&[[f32::INFINITY, 0.0, 0.0]]);
    assert_error(&write_bytes(d, "inf.ply", &inf), &["point 0", "non-finite"]);

    assert_error(
        &write_bytes(d, "magic.ply", b"plx\nformat ascii 1.0\n"),
        &["signature"],
    );
    let wrong_format = ply_header("binary_middle_endian", 1, XYZ_F32);
    assert_error(
        &write_bytes(d, "fmt.ply", wrong_format.as_bytes()),
        &["header line 2", "unknown format"],
    );
    assert_error(
        &write_bytes(d, "noend.ply", b"ply\nformat ascii 1.0\nelement vertex 1\n"),
        &["end_header"],
    );
    let no_z = ply_header("ascii", 1, "property float x\nproperty float y\n") + "1 2\n";
    assert_error(
        &write_bytes(d, "noz.ply", no_z.as_bytes()),
        &["no z property"],
    );
    let bad_type = ply_header("ascii", 1, "property float128 x\n");
    assert_error(
        &write_bytes(d, "type.ply", bad_type.as_bytes()),
        &["header line 4", "float128"],
    );

    // A face element before the vertices whose list length runs past the end of the file.
    let mut faces_first = b"ply\nformat binary_little_endian 1.0\nelement face 1\nproperty list uint int vertex_indices\nelement vertex 1\nproperty double x\nproperty double y\nproperty double z\nend_header\n".to_vec();
    faces_first.extend_from_slice(&u32::MAX.to_le_bytes());
    faces_first.extend_from_slice(&[0u8; 24]);
    assert_error(
        &write_bytes(d, "list.ply", &faces_first),
        &["truncated", "face"],
    );

    // ASCII: a short record names its line (a header of 7 lines: data starts on line 8).
    // (Padded so that the size check at open passes and the record itself is looked at.)
    let short = ply_header("ascii", 2, XYZ_F32) + "1 2 3\n4 5        \n";
    assert_error(
        &write_bytes(d, "short.ply", short.as_bytes()),
        &["line 9", "missing value for z"],
    );
    let comma = ply_header("ascii", 1, XYZ_F32) + "1,5 2 3\n";
    assert_error(
        &write_bytes(d, "comma.ply", comma.as_bytes()),
        &["line 8", "decimal comma"],
    );
    let nan_txt = ply_header("ascii", 1, XYZ_F32) + "nan 2 3\n";
    assert_error(
        &write_bytes(d, "nantxt.ply", nan_txt.as_bytes()),
        &["non-finite"],
    );
    // CRLF header and records are fine.
    let crlf = ply_header("ascii", 2, XYZ_F32).replace('\n', "\r\n") + "1 2 3\r\n4 5 6\r\n";
    assert_eq!(
        read_all(&write_bytes(d, "crlf.ply", crlf.as_bytes())).unwrap(),
        vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]
    );
    // Big-endian ints for coordinates, read as numbers.
    let mut be = ply_header(
        "binary_big_endian",
        1,
        "property short x\nproperty int y\nproperty uchar z\n",
    )
    .into_bytes();
    be.extend_from_slice(&(-7i16).to_be_bytes());
    be.extend_from_slice(&70000i32.to_be_bytes());
    be.push(200);
    assert_eq!(
        read_all(&write_bytes(d, "be.ply", &be)).unwrap(),
        vec![[-7.0, 70000.0, 200.0]]
    );
}

#[test]
fn pts_hostile_input_gives_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    assert_error(
        &write_bytes(d, "trunc.pts", b"4\n1.000 2.000 3.000\n4 5 6\n7 8 9\n"),
        &["line 4", "truncated", "declares 4", "after 3"],
    );
    assert_error(
        &write_bytes(d, "lying.pts", b"99999999999\n1 2 3\n"),
        &["line 1", "99999999999"],
    );
    assert_error(
        &write_bytes(d, "nan.pts", b"2\n1 2 3\n1 nan 3\n"),
        &["point 1", "non-finite"],
    );
    assert_error(
        &write_bytes(d, "inf.pts", b"1\ninf 2 3\n"),
        &["point 0", "non-finite"],
    );
    assert_error(
        &write_bytes(d, "nocount.pts", b"1 2 3\n4 5 6\n"),
        &["line 1", "point count"],
    );
    assert_error(
        &write_bytes(d, "fields.pts", b"1\n1 2 3 4 5\n"),
        &["line 2", "found 5"],
    );
    assert_error(
        &write_bytes(d, "dc.pts", b"1\n1,5 2,5 3,5\n"),
        &["line 2", "decimal comma"],
    );
    assert_error(&write_bytes(d, "empty.pts", b"\n\n"), &["no point count"]);
    let mut garbage = b"3\n1 2 3\n".to_vec();
    garbage.extend((0..3000u32).map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8));
    error_of(&write_bytes(d, "garbage.pts", &garbage));
    let mut long = b"1\n".to_vec();
    long.extend(std::iter::repeat_n(b'1', 5_000_000));
    assert_error(
        &write_bytes(d, "long.pts", &long),
        &["line 2", "longer than 65536"],
    );
    // CRLF, blank lines and two blocks are fine.
    let (p, scans) = read_chunked(
        &write_bytes(
            d,
            "crlf.pts",
            b"2\r\n1 2 3 7\r\n\r\n4 5 6 8 1 2 3\r\n1\r\n7 8 9\r\n",
        ),
        &ReadOptions::default(),
        10,
    )
    .unwrap();
    assert_eq!(p, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]]);
    assert_eq!(scans, vec![2, 1]);
}

#[test]
fn pts_blocks_are_bounded_even_when_empty() {
    let dir = tempfile::tempdir().unwrap();
    // A count of 0 needs no bytes after it, so 2 bytes a block pass the size check; every
    // block is a scan. 70 000 of them exceed the bound.
    let zeros = b"0\n".repeat(70_000);
    let p = write_bytes(dir.path(), "zeros.pts", &zeros);
    assert_error(&p, &["line 65537", "more than 65536 blocks"]);
    // Up to the bound, empty blocks among real ones read as scans.
    let mut ok = b"0\n".repeat(1000);
    ok.extend_from_slice(b"1\n1 2 3\n0\n2\n4 5 6\n7 8 9\n");
    let (p, scans) = read_chunked(
        &write_bytes(dir.path(), "some-empty.pts", &ok),
        &ReadOptions::default(),
        10,
    )
    .unwrap();
    assert_eq!(p, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]]);
    assert_eq!(scans.len(), 1003);
}

#[test]
fn ascii_hostile_input_gives_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    assert_error(
        &write_bytes(d, "dc1.csv", b"1,234;5,678;9,1\n"),
        &["line 1", "decimal commas are not supported"],
    );
    assert_error(
        &write_bytes(d, "dc2.xyz", b"1,5 2,5 3,5\n"),
        &["line 1", "decimal commas are not supported"],
    );
    assert_error(
        &write_bytes(d, "dc3.csv", b"X;Y;Z\n1.5;2.5;3.5\n1.5;2,5;3.5\n"),
        &["line 3", "decimal commas are not supported"],
    );
    let mut long = Vec::new();
    long.extend(std::iter::repeat_n(b'1', 5_000_000));
    assert_error(
        &write_bytes(d, "long.xyz", &long),
        &["line 1", "longer than 65536"],
    );
    let mut long2 = b"1 2 3\n".to_vec();
    long2.extend(std::iter::repeat_n(b' ', 100_000));
    long2.extend_from_slice(b"4 5 6\n");
    assert_error(&write_bytes(d, "long2.xyz", &long2), &["line 2", "65536"]);
    // Binary bytes from the start: refused on sight.
    let binary: Vec<u8> = (0..4096u32)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 7) as u8)
        .collect();
    assert_error(&write_bytes(d, "binary.xyz", &binary), &["binary"]);
    // Text first, garbage later: refused at the first bad line.
    let mut late = b"1.0000 2.0000 3.0000\n".repeat(10);
    late.extend_from_slice(&binary);
    assert_error(&write_bytes(d, "late.xyz", &late), &["line 11"]);
    assert_error(
        &write_bytes(d, "nan.xyz", b"1 2 3\n4 NaN 6\n"),
        &["point 1", "non-finite"],
    );
    assert_error(
        &write_bytes(d, "inf.csv", b"x,y,z\n1,2,-inf\n"),
        &["point 0", "non-finite"],
    );
    assert_error(
        &write_bytes(d, "few.txt", b"1 2 3\n4 5\n"),
        &["line 2", "at least 3 columns"],
    );
    assert_error(
        &write_bytes(d, "word.txt", b"x y z\n1 2 3\n1 two 3\n"),
        &["line 3", "column 2", "\"two\""],
    );
    // CRLF, a byte-order mark, a header-only file.
    assert_eq!(
        read_all(&write_bytes(
            d,
            "crlf.csv",
            b"\xEF\xBB\xBFX,Y,Z\r\n1,2,3\r\n4,5,6"
        ))
        .unwrap(),
        vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]
    );
    assert!(
        read_all(&write_bytes(d, "header.csv", b"X;Y;Z\n"))
            .unwrap()
            .is_empty()
    );
    assert!(
        read_all(&write_bytes(d, "comments.xyz", b"# nothing\n// here\n"))
            .unwrap()
            .is_empty()
    );
    // A text column in every line does not make the first line a header.
    assert_eq!(
        read_all(&write_bytes(d, "class.txt", b"1 2 3 ground\n4 5 6 wall\n")).unwrap(),
        vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]
    );
    // A PTS-style count line before the points is skipped.
    assert_eq!(
        read_all(&write_bytes(d, "count.txt", b"2\n1 2 3\n4 5 6\n"))
            .unwrap()
            .len(),
        2
    );
}

#[test]
fn a_text_file_cut_inside_its_last_line_is_refused_and_one_only_missing_its_line_end_is_read() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cut = "the file ends inside this line";
    // No line end, and narrower than the line before: cut (x, y, z are all there, the line
    // is not).
    let e = assert_error(
        &write_bytes(d, "narrow.xyz", b"1 2 3 10\n4 5 6 20\n7 8 9"),
        &[
            "narrow.xyz",
            "line 3",
            cut,
            "3 fields where the line before has 4",
        ],
    );
    assert!(e.contains("no line end"), "{e}");
    assert_error(
        &write_bytes(d, "narrow.csv", b"x,y,z,i\n1,2,3,10\n4,5,6"),
        &["narrow.csv", "line 3", cut],
    );
    // Too narrow even for x, y, z: said as a cut too.
    assert_error(
        &write_bytes(d, "short.xyz", b"1 2 3\n4 5"),
        &["line 2", cut, "2 fields where the line before has 3"],
    );
    // A fixed number of decimals on 150 lines, and the last line, without a line end, with
    // fewer in its last field: cut inside the number.
    let line = b"1.2500 -2.5000 3.7500\n";
    let mut fixed = line.repeat(150);
    fixed.extend_from_slice(b"1.2500 -2.5000 3.7");
    assert_error(
        &write_bytes(d, "digits.xyz", &fixed),
        &[
            "line 151",
            cut,
            "\"3.7\" has 1 digit after the decimal point where that field has 4 digits after the decimal point on all 150 lines before",
        ],
    );
    let mut sign = line.repeat(150);
    sign.extend_from_slice(b"1.2500 -2.5000 -");
    assert_error(
        &write_bytes(d, "sign.xyz", &sign),
        &["line 151", cut, "\"-\" has no number"],
    );
    // Complete lines without a final line end read, whatever their shape.
    let mut whole = line.repeat(150);
    whole.extend_from_slice(b"1.2500 -2.5000 3.7500");
    assert_eq!(
        read_all(&write_bytes(d, "whole.xyz", &whole))
            .unwrap()
            .len(),
        151
    );
    assert_eq!(
        read_all(&write_bytes(d, "wide.xyz", b"1 2 3\n4 5 6 20")).unwrap(),
        vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]
    );
    // Undecidable, so read: fewer than 100 lines to show a fixed number of decimals, numbers
    // in their shortest form (the digits vary), one line only.
    let mut few = line.repeat(20);
    few.extend_from_slice(b"1.2500 -2.5000 3.7");
    assert_eq!(
        read_all(&write_bytes(d, "few.xyz", &few)).unwrap().len(),
        21
    );
    let mut shortest = b"1.25 -2.5 3.75\n1.5 -2.25 3.5\n".repeat(100);
    shortest.extend_from_slice(b"1.25 -2.5 3.7");
    assert_eq!(
        read_all(&write_bytes(d, "shortest.xyz", &shortest))
            .unwrap()
            .len(),
        201
    );
    assert_eq!(
        read_all(&write_bytes(d, "one.xyz", b"1 2 3")).unwrap(),
        vec![[1.0, 2.0, 3.0]]
    );
    // With its line end, a last line is complete: a narrower one is read.
    assert_eq!(
        read_all(&write_bytes(d, "ended.xyz", b"1 2 3 10\n4 5 6\n"))
            .unwrap()
            .len(),
        2
    );

    // PTS: the count holds, the last line is cut.
    let mut pts = b"151\n".to_vec();
    pts.extend_from_slice(&b"1.2500 -2.5000 3.7500 10\n".repeat(150));
    pts.extend_from_slice(b"1.2500 -2.5000 3.75");
    assert_error(
        &write_bytes(d, "narrow.pts", &pts),
        &[
            "narrow.pts",
            "line 152",
            cut,
            "3 fields where the line before has 4",
        ],
    );
    let mut pts = b"151\n".to_vec();
    pts.extend_from_slice(&line.repeat(150));
    pts.extend_from_slice(b"1.2500 -2.5000 3.75");
    assert_error(
        &write_bytes(d, "digits.pts", &pts),
        &["line 152", cut, "\"3.75\" has 2 digits"],
    );
    let mut pts = b"151\n".to_vec();
    pts.extend_from_slice(&line.repeat(150));
    pts.extend_from_slice(b"1.2500 -2.5000 3.7500");
    assert_eq!(
        read_all(&write_bytes(d, "whole.pts", &pts)).unwrap().len(),
        151
    );
}

#[test]
fn ply_and_ptx_text_cut_inside_their_last_point_line_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cut = "the file ends inside this line";
    // Their counts hold (the cut is inside the last line, which is still there): the shape of
    // the last line tells it, as for PTS and plain text.
    let ply = |n: usize, body: &[u8]| {
        let mut b = format!(
            "ply\nformat ascii 1.0\nelement vertex {n}\nproperty float x\nproperty float y\n\
             property float z\nproperty float intensity\nend_header\n"
        )
        .into_bytes();
        b.extend_from_slice(body);
        b
    };
    // 150 lines of 4 decimals in their last field, then `last` without a line end.
    let with_last = |last: &[u8]| {
        let mut b = b"1.2500 -2.5000 3.7500 0.5000\n".repeat(150);
        b.extend_from_slice(last);
        b
    };
    let body = with_last(b"1.2500 -2.5000 3.7500 0.5");
    assert_error(
        &write_bytes(d, "digits.ply", &ply(151, &body)),
        &[
            "digits.ply",
            cut,
            "\"0.5\" has 1 digit after the decimal point",
        ],
    );
    let body = with_last(b"1.2500 -2.5000 3.7500 0.5000");
    assert_eq!(
        read_all(&write_bytes(d, "whole.ply", &ply(151, &body)))
            .unwrap()
            .len(),
        151,
        "a whole last line without a line end is read"
    );

    // PTX: one scan of 151 × 1 points, identity pose, `x y z intensity` lines.
    let ptx = |body: &[u8]| {
        let mut b =
            b"151\n1\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n".to_vec();
        b.extend_from_slice(body);
        b
    };
    let body = with_last(b"1.2500 -2.5000 3.7500 0.5");
    assert_error(
        &write_bytes(d, "digits.ptx", &ptx(&body)),
        &[
            "digits.ptx",
            "line 161",
            cut,
            "\"0.5\" has 1 digit after the decimal point",
        ],
    );
    let body = with_last(b"1.2500 -2.5000 3.7500 0.5000");
    assert_eq!(
        read_all(&write_bytes(d, "whole.ptx", &ptx(&body)))
            .unwrap()
            .len(),
        151,
        "a whole last line without a line end is read"
    );
    // With its line end, a last line is complete whatever its digits.
    let body = with_last(b"1.2500 -2.5000 3.7500 0.5\n");
    assert_eq!(
        read_all(&write_bytes(d, "ended.ptx", &ptx(&body)))
            .unwrap()
            .len(),
        151
    );
}

// ---------------------------------------------------------------------------------------------
// Property tests: arbitrary and mutated bytes give points or an error, never a panic.

fn no_panic(dir: &Path, name: &str, bytes: &[u8]) {
    let path = write_bytes(dir, name, bytes);
    if let Ok(points) = read_all(&path) {
        assert!(points.iter().flatten().all(|v| v.is_finite()));
    }
}

fn mutate(mut bytes: Vec<u8>, edits: &[(usize, u8)], cut: Option<usize>) -> Vec<u8> {
    if bytes.is_empty() {
        return bytes;
    }
    for &(at, b) in edits {
        let n = bytes.len();
        bytes[at % n] = b;
    }
    if let Some(c) = cut {
        bytes.truncate(c % (bytes.len() + 1));
    }
    bytes
}

type Seeds = (Vec<u8>, Vec<u8>, Vec<u8>, Vec<u8>);

/// Valid files to mutate (binary PLY, ASCII PLY, PTS, semicolon CSV), written once.
fn seeds() -> Seeds {
    static SEEDS: std::sync::OnceLock<Seeds> = std::sync::OnceLock::new();
    SEEDS.get_or_init(make_seeds).clone()
}

fn make_seeds() -> Seeds {
    let dir = tempfile::tempdir().unwrap();
    let pts_ = sample_points(40, 3);
    let bin = dir.path().join("a.ply");
    ply::write(&bin, pts_.iter().copied(), true).unwrap();
    let txt = dir.path().join("b.ply");
    ply::write(&txt, pts_.iter().copied(), false).unwrap();
    let p = dir.path().join("c.pts");
    pts::write(&p, pts_.iter().copied(), 4).unwrap();
    let a = dir.path().join("d.csv");
    let mut csv = b"X;Y;Z\n".to_vec();
    ascii::write(&a, pts_.iter().copied(), Separator::Semicolon, 4).unwrap();
    csv.extend(std::fs::read(&a).unwrap());
    (
        std::fs::read(bin).unwrap(),
        std::fs::read(txt).unwrap(),
        std::fs::read(p).unwrap(),
        csv,
    )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 96, ..ProptestConfig::default() })]

    #[test]
    fn ply_survives_arbitrary_bytes(tail in proptest::collection::vec(any::<u8>(), 0..600), ascii in any::<bool>()) {
        let dir = tempfile::tempdir().unwrap();
        let mut b = if ascii { b"ply\nformat ascii 1.0\n".to_vec() } else { b"ply\nformat binary_little_endian 1.0\n".to_vec() };
        b.extend(tail);
        no_panic(dir.path(), "x.ply", &b);
    }

    #[test]
    fn ply_survives_mutations(edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..6), cut in proptest::option::of(any::<usize>()), binary in any::<bool>()) {
        let (bin, txt, _, _) = seeds();
        let dir = tempfile::tempdir().unwrap();
        no_panic(dir.path(), "m.ply", &mutate(if binary { bin } else { txt }, &edits, cut));
    }

    #[test]
    fn pts_survives_arbitrary_and_mutated_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..600), edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..6), cut in proptest::option::of(any::<usize>())) {
        let (_, _, pts_, _) = seeds();
        let dir = tempfile::tempdir().unwrap();
        no_panic(dir.path(), "a.pts", &bytes);
        no_panic(dir.path(), "m.pts", &mutate(pts_, &edits, cut));
    }

    #[test]
    fn ascii_survives_arbitrary_and_mutated_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..600), text in "[0-9 ,;.\\-eE\\t\\r\\n#/xyzXYZna]{0,400}", edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..6), cut in proptest::option::of(any::<usize>())) {
        let (_, _, _, csv) = seeds();
        let dir = tempfile::tempdir().unwrap();
        no_panic(dir.path(), "a.xyz", &bytes);
        no_panic(dir.path(), "t.csv", text.as_bytes());
        no_panic(dir.path(), "m.csv", &mutate(csv, &edits, cut));
    }
}
