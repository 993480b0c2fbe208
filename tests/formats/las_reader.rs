//! LAS/LAZ reader tests: the public sample files against the counts and bounds laspy read, round
//! trips through `las::Writer`, acquisition time, hostile files and a property test.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use chrono::{DateTime, TimeZone, Utc};
use damwatch::cloud::las::{LasSource, LazDecoding};
use damwatch::cloud::{self, CloudError, Format, PointChunk, PointSource, ReadOptions};
use las::point::Format as PointFormat;
use las::{Builder, Color, GpsTimeType, Point, Transform, Vector, Vlr, Writer};
use proptest::prelude::*;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// Reads every point of a source, in chunks of `max_points`.
fn read_all(source: &mut dyn PointSource, max_points: usize) -> Result<Vec<[f64; 3]>, CloudError> {
    let mut chunk = PointChunk::default();
    let mut all = Vec::new();
    while source.next_chunk(&mut chunk, max_points)? {
        assert!(!chunk.xyz.is_empty(), "a chunk reported as read is empty");
        assert!(
            chunk.xyz.len() <= max_points.max(1),
            "chunk larger than asked"
        );
        assert_eq!(chunk.scan, 0);
        all.extend_from_slice(&chunk.xyz);
    }
    assert!(chunk.xyz.is_empty(), "the end-of-file chunk is not empty");
    Ok(all)
}

/// Opens and reads a whole file; the error of either step.
fn open_and_read(path: &Path) -> Result<(LasSource, Vec<[f64; 3]>), CloudError> {
    let mut source = LasSource::open(path)?;
    let points = read_all(&mut source, 65_536)?;
    Ok((source, points))
}

fn data_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data")
}

/// Checks an error message names the file and says more than the file name.
fn assert_names_file(err: &CloudError, path: &Path, reason_part: &str) {
    let msg = err.to_string();
    let name = path.file_name().unwrap().to_str().unwrap();
    assert!(msg.contains(name), "error does not name {name}: {msg}");
    assert!(
        msg.to_lowercase().contains(&reason_part.to_lowercase()),
        "error for {name} lacks {reason_part:?}: {msg}"
    );
}

// ---------------------------------------------------------------------------------------------
// Public sample files, checked against the README table (counts and bounds read with laspy).

/// One LAS/LAZ row of the README table.
struct Row {
    path: String,
    /// `None` for rows marked ERR.
    expect: Option<(u64, [f64; 3], [f64; 3])>,
}

fn parse_triplet(s: &str) -> [f64; 3] {
    let v: Vec<f64> = s
        .trim_matches(|c| c == '(' || c == ')')
        .split(',')
        .map(|t| t.parse().unwrap())
        .collect();
    [v[0], v[1], v[2]]
}

fn readme_rows(readme: &str) -> Vec<Row> {
    let mut rows = Vec::new();
    for line in readme.lines() {
        let cols: Vec<&str> = line.split('|').map(str::trim).collect();
        if cols.len() < 4 {
            continue;
        }
        let path = cols[1];
        let lower = path.to_ascii_lowercase();
        if !(lower.ends_with(".las") || lower.ends_with(".laz")) {
            continue;
        }
        let desc = cols[3];
        if desc.starts_with("ERR") {
            rows.push(Row {
                path: path.into(),
                expect: None,
            });
            continue;
        }
        let n = desc
            .split_whitespace()
            .find_map(|w| w.strip_prefix("n="))
            .unwrap_or_else(|| panic!("no n= in README row for {path}"))
            .parse()
            .unwrap();
        let bbox = desc
            .split_whitespace()
            .find_map(|w| w.strip_prefix("bbox="))
            .unwrap_or_else(|| panic!("no bbox= in README row for {path}"));
        let (lo, hi) = bbox.split_once(")-(").unwrap();
        rows.push(Row {
            path: path.into(),
            expect: Some((n, parse_triplet(lo), parse_triplet(hi))),
        });
    }
    rows
}

/// This file's header claims 1065 points but the file ends right after the header (229 bytes:
/// the name says it). laspy printed the header's claim; the reader must reject the file as
/// truncated instead of yielding nothing.
const HEADER_ONLY: &str = "formats/pdal/las/permutations/1.2-no-points.las";

/// laspy printed the header's min/max fields, not bounds computed from the points. This file's
/// writer filled them with raw integer coordinates (before scale and offset), so here the points'
/// raw integers are compared instead; the first record's raw X, for one, is the printed max x.
const RAW_HEADER_BOUNDS: &str = "formats/laspy/simple1_3.las";

#[test]
fn sample_files_match_the_readme() {
    let dir = data_dir();
    let Ok(readme) = std::fs::read_to_string(dir.join("README.md")) else {
        println!(
            "skipped: {} is absent, no sample files to read",
            dir.display()
        );
        return;
    };
    let rows = readme_rows(&readme);
    assert!(
        rows.len() >= 40,
        "README parse found only {} LAS/LAZ rows",
        rows.len()
    );
    let mut checked = 0;
    let mut failures = Vec::new();
    for row in &rows {
        let path = dir.join(&row.path);
        if !path.exists() {
            println!("skipped {}: listed in the README but absent", row.path);
            continue;
        }
        checked += 1;
        let result = open_and_read(&path);
        let expect = if row.path == HEADER_ONLY {
            let err = result.expect_err("the header-only file must be rejected");
            assert_names_file(&err, &path, "1065");
            continue;
        } else {
            row.expect
        };
        let Some((n, lo, hi)) = expect else {
            let err = result
                .err()
                .unwrap_or_else(|| panic!("{} must be rejected", row.path));
            assert_names_file(&err, &path, "");
            continue;
        };
        let (source, points) = result.unwrap_or_else(|e| panic!("{}: {e}", row.path));
        assert_eq!(points.len() as u64, n, "{}: point count", row.path);
        assert_eq!(source.info().declared_points, Some(n), "{}", row.path);
        let want_format = if row.path.ends_with(".laz") {
            Format::Laz
        } else {
            Format::Las
        };
        assert_eq!(source.info().format, want_format, "{}", row.path);
        let mut min = [f64::INFINITY; 3];
        let mut max = [f64::NEG_INFINITY; 3];
        for p in &points {
            for k in 0..3 {
                min[k] = min[k].min(p[k]);
                max[k] = max[k].max(p[k]);
            }
        }
        if row.path == RAW_HEADER_BOUNDS {
            // Undo scale and offset (read from the header here) to compare raw integers.
            let head = std::fs::read(&path).unwrap();
            let f = |at: usize| f64::from_le_bytes(head[at..at + 8].try_into().unwrap());
            for k in 0..3 {
                let (scale, offset) = (f(131 + 8 * k), f(155 + 8 * k));
                min[k] = ((min[k] - offset) / scale).round();
                max[k] = ((max[k] - offset) / scale).round();
            }
        }
        // The README prints three decimals, so a correct bound is within half a unit of the
        // last printed digit (5e-4), plus the f64 rounding of values up to 1e9 (about 1e-7).
        for k in 0..3 {
            for (got, want, which) in [(min[k], lo[k], "min"), (max[k], hi[k], "max")] {
                if (got - want).abs() > 5e-4 + 1e-7 {
                    failures.push(format!(
                        "{}: {which}[{k}] = {got}, README says {want}",
                        row.path
                    ));
                }
            }
        }
    }
    println!("checked {checked} sample LAS/LAZ files against the README");
    assert!(
        failures.is_empty(),
        "bounds differ:\n{}",
        failures.join("\n")
    );
}

// ---------------------------------------------------------------------------------------------
// Round trips through las::Writer.

/// Transforms used for written files: millimetre scale, offsets far from zero so that a missing
/// offset shows.
fn transforms() -> Vector<Transform> {
    Vector {
        x: Transform {
            scale: 0.001,
            offset: 500_000.0,
        },
        y: Transform {
            scale: 0.001,
            offset: 5_200_000.0,
        },
        z: Transform {
            scale: 0.01,
            offset: 300.0,
        },
    }
}

/// A point with every attribute the format needs.
fn point(format: &PointFormat, xyz: [f64; 3], gps_time: f64) -> Point {
    Point {
        x: xyz[0],
        y: xyz[1],
        z: xyz[2],
        intensity: 100,
        return_number: 1,
        number_of_returns: 1,
        gps_time: format.has_gps_time.then_some(gps_time),
        color: format.has_color.then_some(Color {
            red: 1,
            green: 2,
            blue: 3,
        }),
        waveform: format.has_waveform.then(Default::default),
        nir: format.has_nir.then_some(7),
        ..Default::default()
    }
}

/// Random coordinates within ±1 km of the offsets.
fn coordinates(n: usize, seed: u64) -> Vec<[f64; 3]> {
    let mut rng = StdRng::seed_from_u64(seed);
    let t = transforms();
    (0..n)
        .map(|_| {
            [
                t.x.offset + rng.random_range(-1000.0..1000.0),
                t.y.offset + rng.random_range(-1000.0..1000.0),
                t.z.offset + rng.random_range(-100.0..100.0),
            ]
        })
        .collect()
}

struct Spec {
    version: (u8, u8),
    format: u8,
    gps: GpsTimeType,
    vlr_bytes: usize,
}

impl Spec {
    fn new(version: (u8, u8), format: u8) -> Self {
        Spec {
            version,
            format,
            gps: GpsTimeType::Week,
            vlr_bytes: 0,
        }
    }
}

/// Writes `xyz` with las::Writer (compressed when the path ends in .laz); GPS times are
/// `gps0 + index`.
fn write_file(path: &Path, spec: &Spec, xyz: &[[f64; 3]], gps0: f64) {
    let mut builder = Builder::from(spec.version);
    builder.point_format = PointFormat::new(spec.format).unwrap();
    builder.transforms = transforms();
    builder.gps_time_type = spec.gps;
    if spec.vlr_bytes > 0 {
        builder.vlrs.push(Vlr {
            user_id: "damwatch-test".into(),
            record_id: 1,
            description: "padding VLR".into(),
            data: vec![0xAB; spec.vlr_bytes],
        });
    }
    let header = builder.into_header().unwrap();
    let format = *header.point_format();
    let mut writer = Writer::from_path(path, header).unwrap();
    for (i, p) in xyz.iter().enumerate() {
        writer
            .write_point(point(&format, *p, gps0 + i as f64))
            .unwrap();
    }
    writer.close().unwrap();
}

/// Reads `path` back and compares with `xyz`. las::Writer stores round((v − offset) / scale), so
/// each coordinate comes back within half a scale step; 1e-9 m covers the f64 rounding of values
/// near 5·10^6 (ulp 1e-9).
fn assert_round_trip(path: &Path, xyz: &[[f64; 3]], max_points: usize, format: Format) {
    assert_round_trip_with(path, xyz, max_points, format, LazDecoding::default());
}

fn assert_round_trip_with(
    path: &Path,
    xyz: &[[f64; 3]],
    max_points: usize,
    format: Format,
    decoding: LazDecoding,
) {
    let mut source = LasSource::open_with(path, decoding).unwrap();
    assert_eq!(source.info().format, format);
    assert_eq!(source.info().declared_points, Some(xyz.len() as u64));
    assert_eq!(source.info().scans.len(), 1);
    assert_eq!(source.info().scans[0].origin, None);
    let got = read_all(&mut source, max_points).unwrap();
    assert_eq!(got.len(), xyz.len(), "{}", path.display());
    let t = transforms();
    let half = [t.x.scale / 2.0, t.y.scale / 2.0, t.z.scale / 2.0];
    for (i, (g, w)) in got.iter().zip(xyz).enumerate() {
        for k in 0..3 {
            assert!(
                (g[k] - w[k]).abs() <= half[k] + 1e-9,
                "{} point {i} axis {k}: read {} wrote {}",
                path.display(),
                g[k],
                w[k]
            );
        }
    }
}

#[test]
fn round_trip_las_formats_and_versions() {
    let dir = tempfile::tempdir().unwrap();
    let cases = [
        ((1, 2), 0),
        ((1, 2), 1),
        ((1, 2), 3),
        ((1, 4), 0),
        ((1, 4), 1),
        ((1, 4), 3),
        ((1, 4), 6),
        ((1, 4), 7),
        ((1, 4), 10),
    ];
    for (i, (version, format)) in cases.into_iter().enumerate() {
        let xyz = coordinates(3000, i as u64);
        let path = dir
            .path()
            .join(format!("v{}{}_pf{format}.las", version.0, version.1));
        write_file(&path, &Spec::new(version, format), &xyz, 0.0);
        // 777 points per chunk: chunks end inside blocks and the last one is short.
        assert_round_trip(&path, &xyz, 777, Format::Las);
    }
}

#[test]
fn round_trip_spans_several_blocks() {
    // 150 000 points are three 64 Ki-record blocks, the last one partial.
    let dir = tempfile::tempdir().unwrap();
    let xyz = coordinates(150_000, 99);
    let path = dir.path().join("big.las");
    write_file(&path, &Spec::new((1, 4), 6), &xyz, 0.0);
    assert_round_trip(&path, &xyz, 100_000, Format::Las);
    assert_round_trip(&path, &xyz, 65_536, Format::Las);
}

#[test]
fn round_trip_laz() {
    let dir = tempfile::tempdir().unwrap();
    // Formats 0–3 use LASzip's point-wise chunks; 6, 7 and 10 its layered chunks.
    let cases = [
        ((1, 2), 0, 2000),
        ((1, 2), 3, 2000),
        ((1, 4), 1, 2000),
        ((1, 4), 6, 2000),
        ((1, 4), 7, 2000),
        ((1, 4), 10, 2000),
        // More than two 50 000-point LASzip chunks: the parallel decoder spans chunks.
        ((1, 4), 6, 120_001),
        ((1, 2), 1, 120_001),
    ];
    for (i, (version, format, n)) in cases.into_iter().enumerate() {
        let xyz = coordinates(n, 1000 + i as u64);
        let path = dir
            .path()
            .join(format!("v{}{}_pf{format}_{n}.laz", version.0, version.1));
        write_file(&path, &Spec::new(version, format), &xyz, 0.0);
        for decoding in [LazDecoding::Sequential, LazDecoding::Parallel] {
            assert_round_trip_with(&path, &xyz, 5000, Format::Laz, decoding);
        }
    }
}

#[test]
fn content_decides_not_extension() {
    let dir = tempfile::tempdir().unwrap();
    let xyz = coordinates(500, 7);
    let las_path = dir.path().join("scan.las");
    write_file(&las_path, &Spec::new((1, 2), 1), &xyz, 0.0);
    let laz_path = dir.path().join("scan.laz");
    write_file(&laz_path, &Spec::new((1, 2), 1), &xyz, 0.0);

    // LAS bytes named .xyz, LAZ bytes named .las, LAS bytes named .laz: read by content.
    for (src, name, format) in [
        (&las_path, "scan.xyz", Format::Las),
        (&laz_path, "compressed.las", Format::Laz),
        (&las_path, "plain.laz", Format::Las),
    ] {
        let p = dir.path().join(name);
        std::fs::copy(src, &p).unwrap();
        assert_eq!(cloud::detect(&p).unwrap(), format, "{name}");
        let mut source = cloud::open(&p, &ReadOptions::default()).unwrap();
        assert_eq!(source.info().format, format, "{name}");
        assert_eq!(read_all(source.as_mut(), 100).unwrap().len(), 500, "{name}");
    }

    // A text file named .las.
    let text = dir.path().join("notes.las");
    std::fs::write(&text, "x y z\n1 2 3\n4 5 6\n").unwrap();
    let err = cloud::open(&text, &ReadOptions::default()).err().unwrap();
    assert_names_file(&err, &text, "signature");
    let err = LasSource::open(&text).unwrap_err();
    assert_names_file(&err, &text, "signature");
}

// ---------------------------------------------------------------------------------------------
// Acquisition time.

/// GPS seconds (since 1980-01-06T00:00:00Z, no leap seconds) of a UTC instant, counted
/// independently of the reader: whole days from the calendar plus the 18 leap seconds GPS has
/// gained on UTC since 2017.
fn adjusted_gps_time(utc: DateTime<Utc>) -> f64 {
    let gps_epoch = Utc.with_ymd_and_hms(1980, 1, 6, 0, 0, 0).unwrap();
    let gps_seconds = (utc - gps_epoch).num_milliseconds() as f64 / 1000.0 + 18.0;
    gps_seconds - 1e9
}

#[test]
fn acquisition_time_from_adjusted_standard_gps_time() {
    let dir = tempfile::tempdir().unwrap();
    let xyz = coordinates(10, 3);
    let when = Utc.with_ymd_and_hms(2024, 5, 17, 8, 30, 15).unwrap();
    let t = adjusted_gps_time(when);
    for (format, name) in [
        (1u8, "pf1.las"),
        (6, "pf6.las"),
        (7, "pf7.laz"),
        (3, "pf3.laz"),
    ] {
        let path = dir.path().join(name);
        let mut spec = Spec::new((1, 4), format);
        spec.gps = GpsTimeType::Standard;
        write_file(&path, &spec, &xyz, t);
        let source = LasSource::open(&path).unwrap();
        let got = source.info().acquired_at.expect(name);
        // t ≈ 4·10^8 s is stored as f64 (resolution 6e-8 s); the reader rounds to microseconds.
        assert!(
            (got - when).num_microseconds().unwrap().abs() <= 1,
            "{name}: {got} vs {when}"
        );
        // The first block was read at open; it must still be delivered.
        let mut source = source;
        assert_eq!(read_all(&mut source, 3).unwrap().len(), 10, "{name}");
    }

    // Zero GPS time, GPS week time, and a format without GPS time give no time.
    let mut spec = Spec::new((1, 4), 6);
    spec.gps = GpsTimeType::Standard;
    let p = dir.path().join("zero.las");
    write_file(&p, &spec, &xyz[..1], 0.0);
    assert_eq!(LasSource::open(&p).unwrap().info().acquired_at, None);

    let p = dir.path().join("week.las");
    write_file(&p, &Spec::new((1, 4), 6), &xyz, 345_600.5);
    assert_eq!(LasSource::open(&p).unwrap().info().acquired_at, None);

    let mut spec = Spec::new((1, 2), 0);
    spec.gps = GpsTimeType::Standard;
    let p = dir.path().join("nogps.las");
    write_file(&p, &spec, &xyz, 0.0);
    assert_eq!(LasSource::open(&p).unwrap().info().acquired_at, None);
}

// ---------------------------------------------------------------------------------------------
// Hostile input.

/// Bytes of a small valid file (LAS 1.4 format 6, a 200-byte VLR, 50 points).
fn valid_las_bytes(dir: &Path) -> Vec<u8> {
    let p = dir.join("valid.las");
    let mut spec = Spec::new((1, 4), 6);
    spec.vlr_bytes = 200;
    write_file(&p, &spec, &coordinates(50, 11), 0.0);
    std::fs::read(p).unwrap()
}

fn u32_at(b: &[u8], at: usize) -> usize {
    u32::from_le_bytes(b[at..at + 4].try_into().unwrap()) as usize
}

#[test]
fn truncated_files_are_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = valid_las_bytes(dir.path());
    let header_size = u16::from_le_bytes([bytes[94], bytes[95]]) as usize;
    let point_start = u32_at(&bytes, 96);
    assert_eq!(header_size, 375);
    assert!(point_start >= 375 + 54 + 200);
    let cuts = [
        (0, "signature"),
        (3, "signature"),
        (100, "inside the header"),
        (300, "inside the header"),
        (header_size + 10, "truncated"),
        (header_size + 54 + 100, "truncated"),
        (point_start, "0 after byte"),
        (point_start + 30 * 10 + 15, "only 10"),
        (bytes.len() - 1, "only 49"),
    ];
    for (cut, reason) in cuts {
        let p = dir.path().join(format!("cut_{cut}.las"));
        std::fs::write(&p, &bytes[..cut]).unwrap();
        let err = open_and_read(&p)
            .err()
            .unwrap_or_else(|| panic!("cut at {cut} accepted"));
        assert_names_file(&err, &p, reason);
        if cut > point_start {
            assert_names_file(&err, &p, "declares 50 points");
        }
    }
}

#[test]
fn truncated_laz_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("whole.laz");
    write_file(&p, &Spec::new((1, 4), 7), &coordinates(3000, 5), 0.0);
    let bytes = std::fs::read(&p).unwrap();
    let point_start = u32_at(&bytes, 96);
    for cut in [
        200,
        point_start,
        point_start + 8,
        point_start + 500,
        bytes.len() / 2,
        bytes.len() - 4,
    ] {
        let p = dir.path().join(format!("cut_{cut}.laz"));
        std::fs::write(&p, &bytes[..cut]).unwrap();
        let err = open_and_read(&p)
            .err()
            .unwrap_or_else(|| panic!("cut at {cut} accepted"));
        assert_names_file(&err, &p, "");
        assert!(
            err.to_string().len() > p.display().to_string().len() + 20,
            "{err}"
        );
    }
}

#[test]
fn absurd_point_counts_are_rejected_at_open() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = valid_las_bytes(dir.path());

    // LAS 1.4: legacy count 0, 64-bit count 10^12.
    let mut b = bytes.clone();
    b[107..111].copy_from_slice(&0u32.to_le_bytes());
    b[247..255].copy_from_slice(&1_000_000_000_000u64.to_le_bytes());
    let p = dir.path().join("trillion.las");
    std::fs::write(&p, &b).unwrap();
    let err = LasSource::open(&p).unwrap_err();
    assert_names_file(&err, &p, "declares 1000000000000 points");

    // Legacy and 64-bit counts disagree.
    let mut b = bytes.clone();
    b[107..111].copy_from_slice(&40u32.to_le_bytes());
    let p = dir.path().join("disagree.las");
    std::fs::write(&p, &b).unwrap();
    assert_names_file(&LasSource::open(&p).unwrap_err(), &p, "disagree");

    // Only the legacy count filled in (64-bit count zero): taken, and the points read.
    let mut b = bytes.clone();
    b[107..111].copy_from_slice(&50u32.to_le_bytes());
    b[247..255].copy_from_slice(&0u64.to_le_bytes());
    let p = dir.path().join("legacy_only.las");
    std::fs::write(&p, &b).unwrap();
    assert_eq!(open_and_read(&p).unwrap().1.len(), 50);

    // The same for LAZ: the chunk table cannot back the claim.
    let lp = dir.path().join("small.laz");
    write_file(&lp, &Spec::new((1, 4), 6), &coordinates(100, 1), 0.0);
    let mut b = std::fs::read(&lp).unwrap();
    b[107..111].copy_from_slice(&0u32.to_le_bytes());
    b[247..255].copy_from_slice(&1_000_000_000_000u64.to_le_bytes());
    let p = dir.path().join("trillion.laz");
    std::fs::write(&p, &b).unwrap();
    assert_names_file(&LasSource::open(&p).unwrap_err(), &p, "1000000000000");

    // LAS 1.2 can only claim 2^32 − 1.
    let lp = dir.path().join("v12.las");
    write_file(&lp, &Spec::new((1, 2), 0), &coordinates(10, 1), 0.0);
    let mut b = std::fs::read(&lp).unwrap();
    b[107..111].copy_from_slice(&u32::MAX.to_le_bytes());
    let p = dir.path().join("max32.las");
    std::fs::write(&p, &b).unwrap();
    assert_names_file(&LasSource::open(&p).unwrap_err(), &p, "4294967295");
}

#[test]
fn bad_scale_offset_and_record_fields_are_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = valid_las_bytes(dir.path());
    let f64_patch = |at: usize, v: f64| {
        let mut b = bytes.clone();
        b[at..at + 8].copy_from_slice(&v.to_le_bytes());
        b
    };
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        (
            "nan_scale.las",
            f64_patch(131, f64::NAN),
            "x scale factor NaN",
        ),
        (
            "inf_scale.las",
            f64_patch(147, f64::INFINITY),
            "z scale factor inf",
        ),
        ("zero_scale.las", f64_patch(139, 0.0), "y scale factor 0"),
        ("nan_offset.las", f64_patch(155, f64::NAN), "x offset NaN"),
        (
            "inf_offset.las",
            f64_patch(171, f64::NEG_INFINITY),
            "z offset -inf",
        ),
        ("huge_scale.las", f64_patch(131, 1e300), "overflow"),
        (
            "short_record.las",
            {
                let mut b = bytes.clone();
                b[105..107].copy_from_slice(&29u16.to_le_bytes());
                b
            },
            "shorter than the 30 bytes",
        ),
        (
            "format_11.las",
            {
                let mut b = bytes.clone();
                b[104] = 11;
                b
            },
            "format 11",
        ),
        (
            "version_1_9.las",
            {
                let mut b = bytes.clone();
                b[25] = 9;
                b
            },
            "version 1.9",
        ),
        (
            "offset_in_header.las",
            {
                let mut b = bytes.clone();
                b[96..100].copy_from_slice(&100u32.to_le_bytes());
                b
            },
            "inside the 375-byte header",
        ),
        (
            "offset_past_end.las",
            {
                let mut b = bytes.clone();
                b[96..100].copy_from_slice(&1_000_000u32.to_le_bytes());
                b
            },
            "only",
        ),
        (
            "many_vlrs.las",
            {
                let mut b = bytes.clone();
                b[100..104].copy_from_slice(&u32::MAX.to_le_bytes());
                b
            },
            "VLR 2",
        ),
    ];
    for (name, b, reason) in cases {
        let p = dir.path().join(name);
        std::fs::write(&p, &b).unwrap();
        let err = LasSource::open(&p).unwrap_err();
        assert_names_file(&err, &p, reason);
    }
}

#[test]
fn zero_points_is_a_valid_empty_source() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["empty.las", "empty.laz"] {
        let p = dir.path().join(name);
        let mut spec = Spec::new((1, 4), 6);
        spec.gps = GpsTimeType::Standard;
        write_file(&p, &spec, &[], 0.0);
        let mut source = LasSource::open(&p).unwrap();
        assert_eq!(source.info().declared_points, Some(0));
        assert_eq!(source.info().acquired_at, None);
        let mut chunk = PointChunk::default();
        chunk.xyz.push([1.0, 2.0, 3.0]);
        assert!(!source.next_chunk(&mut chunk, 100).unwrap());
        assert!(chunk.xyz.is_empty());
        assert!(!source.next_chunk(&mut chunk, 100).unwrap());
    }
}

#[test]
fn garbage_named_las_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = StdRng::seed_from_u64(5);
    for (i, len) in [0usize, 1, 10, 1000, 100_000].into_iter().enumerate() {
        let bytes: Vec<u8> = (0..len).map(|_| rng.random()).collect();
        let p = dir.path().join(format!("garbage{i}.las"));
        std::fs::write(&p, &bytes).unwrap();
        let err = cloud::open(&p, &ReadOptions::default()).err().unwrap();
        assert_names_file(&err, &p, "");
        let err = LasSource::open(&p).unwrap_err();
        assert_names_file(&err, &p, "signature");
    }
    // Garbage behind a valid signature.
    let mut bytes: Vec<u8> = (0..5000).map(|_| rng.random()).collect();
    bytes[..4].copy_from_slice(b"LASF");
    let p = dir.path().join("lasf_garbage.las");
    std::fs::write(&p, &bytes).unwrap();
    assert_names_file(&open_and_read(&p).err().unwrap(), &p, "");
}

// ---------------------------------------------------------------------------------------------
// Property test: arbitrary and mutated files give Ok or Err, never a panic.

/// Valid files to mutate: LAS 1.2 format 3, LAS 1.4 format 7 with a VLR, LAZ 1.2 format 1 and
/// LAZ 1.4 format 8 (layered), each with GPS times so the open-time read runs too.
fn seeds() -> &'static Vec<Vec<u8>> {
    static SEEDS: OnceLock<Vec<Vec<u8>>> = OnceLock::new();
    SEEDS.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let t = adjusted_gps_time(Utc.with_ymd_and_hms(2025, 1, 1, 0, 0, 0).unwrap());
        [
            ("a.las", (1, 2), 3, 0),
            ("b.las", (1, 4), 7, 64),
            ("c.laz", (1, 2), 1, 0),
            ("d.laz", (1, 4), 8, 0),
        ]
        .iter()
        .map(|(name, version, format, vlr)| {
            let p = dir.path().join(name);
            let mut spec = Spec::new(*version, *format);
            spec.gps = GpsTimeType::Standard;
            spec.vlr_bytes = *vlr;
            write_file(&p, &spec, &coordinates(300, 2), t);
            std::fs::read(p).unwrap()
        })
        .collect()
    })
}

/// Opens and drains a file; panics only if the reader breaks its contract.
fn exercise(bytes: &[u8], name: &str) {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join(name);
    std::fs::write(&p, bytes).unwrap();
    exercise_with(&p, LazDecoding::Sequential);
    if bytes.get(104).is_some_and(|b| b & 0xC0 != 0) {
        exercise_with(&p, LazDecoding::Parallel);
    }
}

fn exercise_with(p: &Path, decoding: LazDecoding) {
    let p = p.to_path_buf();
    match LasSource::open_with(&p, decoding) {
        Err(e) => assert_names_file(&e, &p, ""),
        Ok(mut source) => {
            let declared = source.info().declared_points.unwrap();
            let mut chunk = PointChunk::default();
            let mut total = 0u64;
            loop {
                match source.next_chunk(&mut chunk, 4096) {
                    Ok(true) => {
                        assert!(chunk.xyz.len() <= 4096);
                        assert!(chunk.xyz.iter().flatten().all(|v| v.is_finite()));
                        total += chunk.xyz.len() as u64;
                        assert!(total <= declared, "more points than declared");
                    }
                    Ok(false) => {
                        assert_eq!(
                            total, declared,
                            "fewer points than declared without an error"
                        );
                        break;
                    }
                    Err(e) => {
                        assert_names_file(&e, &p, "");
                        break;
                    }
                }
            }
        }
    }
}

/// Offsets of header fields a mutation should hit often: counts, offsets, sizes, format.
const FIELDS: [usize; 12] = [24, 25, 94, 96, 100, 104, 105, 107, 131, 155, 235, 247];

// 256 cases each by default (PROPTEST_CASES overrides), about two seconds.
proptest! {
    #[test]
    fn arbitrary_bytes_never_panic(mut bytes in proptest::collection::vec(any::<u8>(), 0..2048),
                                   lasf in any::<bool>()) {
        if lasf && bytes.len() >= 4 {
            bytes[..4].copy_from_slice(b"LASF");
        }
        exercise(&bytes, "arbitrary.las");
    }

    #[test]
    fn mutated_files_never_panic(
        which in 0usize..4,
        edits in proptest::collection::vec((any::<u16>(), any::<u8>(), 0u8..4), 1..8),
        cut in proptest::option::of(any::<u16>()),
    ) {
        let mut bytes = seeds()[which].clone();
        for (at, value, kind) in edits {
            let at = at as usize;
            match kind {
                // A byte anywhere.
                0 => { let i = at % bytes.len(); bytes[i] = value; }
                // A byte in the header, VLRs or first points.
                1 => { let i = at % bytes.len().min(1200); bytes[i] ^= value | 1; }
                // An extreme value written over a header field.
                _ => {
                    let f = FIELDS[at % FIELDS.len()];
                    let extreme: [u8; 8] = match value % 4 {
                        0 => [0; 8],
                        1 => [0xFF; 8],
                        2 => 0x7FFF_FFFFu64.to_le_bytes(),
                        _ => [value; 8],
                    };
                    let width = if kind == 2 { 4 } else { 8 };
                    for k in 0..width {
                        if let Some(b) = bytes.get_mut(f + k) { *b = extreme[k]; }
                    }
                }
            }
        }
        if let Some(c) = cut {
            let c = c as usize % (bytes.len() + 1);
            bytes.truncate(c);
        }
        let name = if which >= 2 { "mutated.laz" } else { "mutated.las" };
        exercise(&bytes, name);
    }
}

// ---------------------------------------------------------------------------------------------
// Read speed (not a pass/fail test: run by hand with an optimised build; numbers go in the log).

/// CPU time, seconds: of the calling thread (from /proc/thread-self/schedstat, nanoseconds) and of
/// the whole process (from /proc/self/stat, 10 ms ticks). On a shared machine the wall time
/// includes waiting for a core; the CPU time is what the reader itself costs. Zero off Linux.
fn cpu_seconds() -> (f64, f64) {
    let thread = std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| {
            s.split_whitespace()
                .next()
                .and_then(|v| v.parse::<f64>().ok())
        })
        .unwrap_or(0.0)
        / 1e9;
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = stat.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    let f: Vec<f64> = after
        .split_whitespace()
        .map(|v| v.parse().unwrap_or(0.0))
        .collect();
    // utime and stime are fields 14 and 15 of the line, the 12th and 13th after the name.
    let process = (f.get(11).unwrap_or(&0.0) + f.get(12).unwrap_or(&0.0)) / 100.0;
    (thread, process)
}

/// Coordinates like a terrestrial scan of a wall: rows of points 5 mm apart on a gently curved
/// surface with millimetre noise, which compresses the way real scans do (random coordinates
/// compress far worse and decompress slower).
fn scan_like(n: usize) -> Vec<[f64; 3]> {
    let t = transforms();
    (0..n)
        .map(|i| {
            let (u, v) = ((i % 2000) as f64 * 0.005, (i / 2000) as f64 * 0.005);
            let noise = 0.001 * ((i * 7919) % 13) as f64;
            [
                t.x.offset + u,
                t.y.offset + 0.02 * (u * 0.7).sin() + noise,
                t.z.offset + v,
            ]
        })
        .collect()
}

/// Reads `p` `reps` times and prints wall and CPU time of each read.
fn time_reads(p: &Path, reps: usize, decoding: LazDecoding, label: &str) {
    let size = std::fs::metadata(p).unwrap().len();
    let _ = std::fs::read(p).unwrap(); // warm the page cache
    for run in 0..reps {
        let (start, cpu0) = (std::time::Instant::now(), cpu_seconds());
        let mut source = LasSource::open_with(p, decoding).unwrap();
        let mut chunk = PointChunk::default();
        let (mut count, mut sum) = (0usize, 0.0);
        while source.next_chunk(&mut chunk, 65_536).unwrap() {
            count += chunk.xyz.len();
            sum += chunk.xyz[0][2];
        }
        let (s, cpu) = (start.elapsed().as_secs_f64(), cpu_seconds());
        let (thread, process) = (cpu.0 - cpu0.0, cpu.1 - cpu0.1);
        let m = count as f64 / 1e6;
        println!(
            "{label}: {size} bytes, run {run}: {count} points, {s:.3} s wall = {:.1} M points/s; \
             reading thread {thread:.3} s CPU = {:.1} M points/s; process {process:.2} s CPU \
             (checksum {sum:.1})",
            m / s,
            m / thread
        );
    }
}

#[test]
#[ignore = "benchmark: writes about 200 MB; run with --ignored --nocapture on an optimised build"]
fn read_speed() {
    let dir = tempfile::tempdir().unwrap();
    let n: usize = std::env::var("LAS_SPEED_POINTS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5_000_000);
    let xyz = scan_like(n);
    let p = dir.path().join("speed.las");
    write_file(&p, &Spec::new((1, 4), 6), &xyz, 0.0);
    // Baseline: the file's bytes from the page cache in 512 KiB reads, nothing decoded.
    for run in 0..3 {
        let (start, cpu0) = (std::time::Instant::now(), cpu_seconds());
        let mut f = std::fs::File::open(&p).unwrap();
        let mut buf = vec![0u8; 512 << 10];
        let mut total = 0usize;
        loop {
            let k = std::io::Read::read(&mut f, &mut buf).unwrap();
            if k == 0 {
                break;
            }
            total += k;
        }
        let (s, thread) = (start.elapsed().as_secs_f64(), cpu_seconds().0 - cpu0.0);
        println!(
            "raw read, run {run}: {total} bytes, {s:.3} s wall = {:.1} M records/s; {thread:.3} s CPU = {:.1} M records/s",
            n as f64 / s / 1e6,
            n as f64 / thread / 1e6
        );
    }
    time_reads(&p, 5, LazDecoding::Parallel, "las pf6");
    drop(std::fs::remove_file(&p));
    let p = dir.path().join("speed.laz");
    write_file(&p, &Spec::new((1, 4), 6), &xyz, 0.0);
    time_reads(&p, 2, LazDecoding::Parallel, "laz pf6 parallel");
    time_reads(&p, 2, LazDecoding::Sequential, "laz pf6 sequential");
}
