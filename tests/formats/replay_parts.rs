//! Reading an epoch in parts: the parts of every kind of replayable source, read one after the
//! other, are exactly the points of one sequential reader, in the same order, and the algorithm
//! gives identical results whether it reads an epoch in parts or in one piece.

#![allow(clippy::unwrap_used, clippy::expect_used)]
use std::path::Path;

use damwatch::cloud::spill::{
    MemoryCloud, PART_POINTS, Replay, SpillCloud, part_count, part_range, replay_file,
};
use damwatch::cloud::{PointChunk, PointSource, ReadOptions};
use damwatch::cluster::frame::FrameOptions;
use damwatch::cluster::{FitParams, Grid, Layout, build_frame, fit_epoch};
use damwatch::simulate::{SimFormat, SimSpec, SurfaceKind, write_epoch};

/// Every point of `src` with its scan index, in order.
fn drain(mut src: Box<dyn PointSource>) -> Vec<([f64; 3], usize)> {
    let mut out = Vec::new();
    let mut chunk = PointChunk::with_capacity(1000);
    // An odd chunk size, so chunk and part boundaries do not line up.
    while src.next_chunk(&mut chunk, 777).unwrap() {
        out.extend(chunk.xyz.iter().map(|p| (*p, chunk.scan)));
    }
    out
}

fn concatenated(parts: Vec<Box<dyn PointSource>>) -> Vec<([f64; 3], usize)> {
    parts.into_iter().flat_map(drain).collect()
}

/// A wall of about 650 000 points: three parts of at least [`PART_POINTS`] each.
fn wall(dir: &Path, ext: &str) -> std::path::PathBuf {
    let path = dir.join(format!("wall.{ext}"));
    let spec = SimSpec {
        kind: SurfaceKind::Wall,
        size_m: [16.0, 8.0],
        spacing_m: 0.014,
        field_size_m: [2.0, 2.0],
        ..SimSpec::default()
    };
    write_epoch(&spec, &path, SimFormat::from_path(&path).unwrap()).unwrap();
    path
}

#[test]
fn part_ranges_cover_every_point_once() {
    for total in [
        0u64,
        1,
        5,
        PART_POINTS - 1,
        PART_POINTS,
        3 * PART_POINTS + 17,
        1 << 40,
    ] {
        for max in [1usize, 2, 3, 32] {
            let parts = part_count(total, max);
            assert!(parts >= 1 && parts <= max, "{total} {max}: {parts}");
            let mut next = 0;
            for k in 0..parts {
                let (first, count) = part_range(total, parts, k);
                assert_eq!(first, next);
                if parts > 1 {
                    assert!(
                        count >= PART_POINTS / 2,
                        "{total} {max}: part {k} has {count}"
                    );
                }
                next = first + count;
            }
            assert_eq!(next, total);
        }
    }
}

#[test]
fn las_parts_are_the_file_in_order() {
    let dir = tempfile::tempdir().unwrap();
    let path = wall(dir.path(), "las");
    let replay = replay_file(&path, &ReadOptions::default()).unwrap();
    let whole = drain(replay.open().unwrap());
    assert!(
        whole.len() as u64 > 2 * PART_POINTS,
        "{} points",
        whole.len()
    );
    let parts = replay.open_parts(32).unwrap();
    assert_eq!(
        parts.len() as u64,
        (whole.len() as u64).div_ceil(PART_POINTS)
    );
    // The acquisition time is read by the first part as by a whole reader.
    assert_eq!(
        parts[0].info().acquired_at,
        replay.open().unwrap().info().acquired_at
    );
    assert_eq!(concatenated(parts), whole);
    assert_eq!(concatenated(replay.open_parts(2).unwrap()), whole);
    assert_eq!(replay.open_parts(1).unwrap().len(), 1);
}

#[test]
fn spilled_parts_are_the_file_in_order_and_split_the_same_every_time() {
    let dir = tempfile::tempdir().unwrap();
    let path = wall(dir.path(), "laz");
    let spills = tempfile::tempdir().unwrap();
    let spill_files = || std::fs::read_dir(spills.path()).unwrap().count();
    let whole = drain(
        replay_file(&path, &ReadOptions::default())
            .unwrap()
            .open()
            .unwrap(),
    );

    // The default: the first call decodes and spills before it returns, so it already splits
    // like every later call.
    let replay = SpillCloud::new(&path, ReadOptions::default(), Some(spills.path()));
    let first = replay.open_parts(32).unwrap();
    assert_eq!(spill_files(), 1, "the first pass did not spill");
    let n_first = first.len();
    assert!(n_first > 1, "a spill of {} points in one part", whole.len());
    assert_eq!(concatenated(first), whole);
    let second = replay.open_parts(32).unwrap();
    assert_eq!(second.len(), n_first);
    assert_eq!(concatenated(second), whole);
    assert_eq!(drain(replay.open().unwrap()), whole);
    drop(replay);
    assert_eq!(spill_files(), 0, "the spill outlived its cloud");

    // Read once: the first pass reads the file itself, in one part, and writes no spill; the
    // second spills, and the third splits like the second.
    let replay = SpillCloud::read_once(&path, ReadOptions::default(), Some(spills.path()));
    let first = replay.open_parts(32).unwrap();
    assert_eq!(first.len(), 1);
    assert_eq!(concatenated(first), whole);
    assert_eq!(spill_files(), 0, "the first pass wrote a spill");
    let second = replay.open_parts(32).unwrap();
    assert_eq!(spill_files(), 1, "the second pass did not spill");
    assert_eq!(second.len(), n_first);
    assert_eq!(concatenated(second), whole);
    let third = replay.open_parts(32).unwrap();
    assert_eq!(third.len(), n_first);
    assert_eq!(concatenated(third), whole);
    drop(replay);
    assert_eq!(spill_files(), 0, "the spill outlived its cloud");
}

#[test]
fn memory_parts_keep_scans_apart() {
    let scan = |n: usize, k: f64| -> Vec<[f64; 3]> {
        (0..n).map(|i| [i as f64, k, 0.5 * i as f64]).collect()
    };
    let cloud = MemoryCloud::with_scans(vec![
        (scan(300_000, 0.0), Some([0.0, -10.0, 1.0])),
        (scan(5, 1.0), None),
        (scan(400_000, 2.0), None),
    ]);
    let whole = drain(cloud.open().unwrap());
    let parts = cloud.open_parts(32).unwrap();
    assert_eq!(parts.len(), 3);
    assert_eq!(concatenated(parts), whole);
}

/// A source that cannot be split: the trait's default, one part.
struct Unsplit<'a>(&'a dyn Replay);

impl Replay for Unsplit<'_> {
    fn open(&self) -> Result<Box<dyn PointSource>, damwatch::cloud::CloudError> {
        self.0.open()
    }
}

#[test]
fn fits_are_identical_in_parts_and_in_one_piece() {
    let dir = tempfile::tempdir().unwrap();
    let path = wall(dir.path(), "las");
    let replay = replay_file(&path, &ReadOptions::default()).unwrap();
    let unsplit = Unsplit(replay.as_ref());
    assert_eq!(unsplit.open_parts(32).unwrap().len(), 1);
    let frame = build_frame(replay.as_ref(), &FrameOptions::default()).unwrap();
    let frame_unsplit = build_frame(&unsplit, &FrameOptions::default()).unwrap();
    // The frame's moments are merged per part: the same sums in another order, so equal to
    // rounding (a few ulps of the unit vectors and of coordinates of ~10 m).
    for k in 0..3 {
        assert!((frame.w[k] - frame_unsplit.w[k]).abs() < 1e-14);
        assert!((frame.origin[k] - frame_unsplit.origin[k]).abs() < 1e-9);
    }
    let grid = Grid::new(&frame, &Layout::square(2.0)).unwrap();
    let params = FitParams::default();
    // In the same frame, each field's points arrive in file order either way: bit-identical.
    let a = fit_epoch(replay.as_ref(), &frame, &grid, &params, None).unwrap();
    let b = fit_epoch(&unsplit, &frame, &grid, &params, None).unwrap();
    assert!(a.fields.iter().filter(|f| f.status.usable()).count() >= 20);
    assert_eq!(a, b);
}

/// A source whose data changes between passes: pass k reads `clouds[k]` (the last one after
/// that), as a file rewritten while damwatch reads it.
struct Changing {
    clouds: Vec<MemoryCloud>,
    passes: std::sync::atomic::AtomicUsize,
}

impl Replay for Changing {
    fn open(&self) -> Result<Box<dyn PointSource>, damwatch::cloud::CloudError> {
        let k = self.passes.load(std::sync::atomic::Ordering::SeqCst);
        self.clouds[k.min(self.clouds.len() - 1)].open()
    }

    fn open_parts(
        &self,
        max_parts: usize,
    ) -> Result<Vec<Box<dyn PointSource>>, damwatch::cloud::CloudError> {
        let k = self
            .passes
            .fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        self.clouds[k.min(self.clouds.len() - 1)].open_parts(max_parts)
    }
}

#[test]
fn an_epoch_that_changes_between_passes_is_an_error_not_a_wrong_fit() {
    // A flat 4 m × 2 m patch in world XY with 1 cm spacing (80 000 points), and variants.
    let patch = |du: f64, n_u: usize| -> Vec<[f64; 3]> {
        let mut p = Vec::new();
        for i in 0..n_u {
            for j in 0..200 {
                p.push([i as f64 * 0.01 + du, j as f64 * 0.01, 0.0]);
            }
        }
        p
    };
    let reference = MemoryCloud::new(patch(0.0, 400), None);
    let frame = build_frame(&reference, &FrameOptions::default()).unwrap();
    let grid = Grid::new(&frame, &Layout::square(2.0)).unwrap();
    // Only an epoch fitted in groups is read more than once: a limit below the 80 000 points
    // makes the one-pass placement stop (pass 0), then a counting pass (pass 1) and one placing
    // pass per group follow. The file changes after the count.
    let params = FitParams {
        max_points_in_memory: 50_000,
        ..FitParams::default()
    };
    let fit = |second: Vec<[f64; 3]>| {
        let epoch = Changing {
            clouds: vec![
                reference.clone(),
                reference.clone(),
                MemoryCloud::new(second, None),
            ],
            passes: Default::default(),
        };
        fit_epoch(&epoch, &frame, &grid, &params, None)
            .map(|_| ())
            .unwrap_err()
            .to_string()
    };
    // The same number of points, ten of them moved into the first field (000_000, u < 2 m)
    // from the first column of the second (points 40 000.. are u = 2.00 m). The placing passes
    // read only the stretches of the file that hold their fields' points (see
    // `damwatch::cluster::locate`); these ten lie in a stretch that holds both fields, so the
    // first field's pass sees them.
    let mut more = patch(0.0, 400);
    for p in &mut more[40_000..40_010] {
        p[0] = 1.995;
    }
    let e = fit(more);
    assert!(
        e.contains("<memory>") && e.contains("changed while it was being read"),
        "{e}"
    );
    assert!(e.contains("more points"), "{e}");
    // Ten points of the first field moved into the second: the first gets fewer.
    let mut fewer = patch(0.0, 400);
    for p in &mut fewer[..10] {
        p[0] = 2.5;
    }
    let e = fit(fewer);
    assert!(e.contains("fewer points"), "{e}");
    // Points dropped at the end, or added: another declared count.
    let e = fit(patch(0.0, 300));
    assert!(e.contains("declares 60000 points instead of 80000"), "{e}");
    let mut added = patch(0.0, 400);
    added.extend((0..10).map(|k| [0.5 + 0.001 * k as f64, 0.5, 0.0]));
    let e = fit(added);
    assert!(e.contains("declares 80010 points instead of 80000"), "{e}");
    // Four times the points: it splits into more parts than the count was made for.
    let mut big = patch(0.0, 400);
    for k in 1..4 {
        big.extend(
            patch(0.0, 400)
                .iter()
                .map(|p| [p[0], p[1], p[2] + 1e-4 * k as f64]),
        );
    }
    let e = fit(big);
    assert!(e.contains("parts instead of"), "{e}");
}

/// Every field's points as the grouped fit places them (a counting pass, then one buffer sized
/// by it: code apart from the one-pass block chains), with a limit of exactly the epoch's points
/// in fields, so that one group holds them all and keeps them. The one-pass placement cannot
/// keep to that limit: its slabs always hold more than the points, and it is not even tried
/// when the file declares more points than the fields hold.
fn placed_in_one_group(
    replay: &dyn Replay,
    frame: &damwatch::cluster::Frame,
    grid: &Grid,
    in_fields: u64,
) -> damwatch::cluster::fit::FieldPoints {
    let params = FitParams {
        max_points_in_memory: in_fields,
        ..FitParams::default()
    };
    let (_, kept) =
        damwatch::cluster::fit::fit_epoch_with_points(replay, frame, grid, &params, None).unwrap();
    kept.expect("one group of every field keeps its points")
}

#[test]
fn fits_in_groups_of_fields_are_identical_to_one_buffer() {
    let dir = tempfile::tempdir().unwrap();
    let path = wall(dir.path(), "las");
    let replay = replay_file(&path, &ReadOptions::default()).unwrap();
    let frame = build_frame(replay.as_ref(), &FrameOptions::default()).unwrap();
    let grid = Grid::new(&frame, &Layout::square(2.0)).unwrap();
    let whole = FitParams::default();
    let (a, kept) =
        damwatch::cluster::fit::fit_epoch_with_points(replay.as_ref(), &frame, &grid, &whole, None)
            .unwrap();
    let kept = kept.expect("an epoch under the limit keeps its points");
    // The one-pass placement keeps every field's points in file order: exactly what a pass
    // collecting the fields one by one finds (bit for bit: the same f32 offsets).
    let all: Vec<usize> = (0..grid.fields.len()).collect();
    let collected =
        damwatch::cluster::fit::collect_fields(replay.as_ref(), &frame, &grid, &all, None).unwrap();
    assert!(collected.iter().filter(|p| p.len() > 10_000).count() >= 20);
    for (i, pts) in collected.iter().enumerate() {
        assert!(kept.field(i) == *pts, "field {i}");
    }
    let one_group = placed_in_one_group(replay.as_ref(), &frame, &grid, a.points_in_fields);
    for i in 0..grid.fields.len() {
        assert!(kept.field(i) == one_group.field(i), "field {i}");
    }
    assert!(kept.field(grid.fields.len()).is_empty());
    // About 20 000 points a field: a limit of 50 000 makes groups of two fields, and a limit
    // of 1 groups of one (a field larger than the limit is held whole).
    for limit in [50_000, 1] {
        let grouped = FitParams {
            max_points_in_memory: limit,
            ..FitParams::default()
        };
        let (mut b, kept) = damwatch::cluster::fit::fit_epoch_with_points(
            replay.as_ref(),
            &frame,
            &grid,
            &grouped,
            None,
        )
        .unwrap();
        assert!(
            kept.is_none(),
            "an epoch fitted in groups has no points to keep"
        );
        assert_eq!(b.params.max_points_in_memory, limit);
        b.params = whole.clone();
        assert_eq!(a, b, "limit {limit}");
    }
}

#[test]
fn one_pass_and_groups_agree_with_named_rectangles_exclusions_and_crop() {
    // Named rectangles put a point into two fields (grid cell and rectangle), exclusions and
    // the crop drop points: the one-pass placement and the grouped path (limit 1: one field
    // per group, one pass each) must still hold the same points per field, so equal results.
    use damwatch::cluster::grid::{NamedRect, Rect};
    let dir = tempfile::tempdir().unwrap();
    let path = wall(dir.path(), "las");
    let replay = replay_file(&path, &ReadOptions::default()).unwrap();
    let frame = build_frame(replay.as_ref(), &FrameOptions::default()).unwrap();
    let rect = |u0, v0, u1, v1| Rect { u0, v0, u1, v1 };
    let layout = Layout {
        named: vec![
            NamedRect {
                name: "joint".into(),
                rect: rect(3.0, 1.0, 5.5, 6.0),
            },
            NamedRect {
                name: "crest".into(),
                rect: rect(0.0, 6.5, 16.0, 8.0),
            },
        ],
        exclusions: vec![rect(9.2, 2.3, 10.7, 4.1)],
        max_offset: Some(0.004),
        ..Layout::square(2.0)
    };
    let grid = Grid::new(&frame, &layout).unwrap();
    let whole = FitParams::default();
    let (a, kept) =
        damwatch::cluster::fit::fit_epoch_with_points(replay.as_ref(), &frame, &grid, &whole, None)
            .unwrap();
    let kept = kept.expect("under the limit: one pass");
    let grouped = FitParams {
        max_points_in_memory: 1,
        ..FitParams::default()
    };
    let mut b = fit_epoch(replay.as_ref(), &frame, &grid, &grouped, None).unwrap();
    b.params = whole.clone();
    assert_eq!(a, b);
    // The layout did what it says: the rectangles hold points, and the crop and the exclusion
    // removed points from the grid cells: the 4 mm crop is 1.33 σ of the simulator's 3 mm
    // noise (18 % of 650 000 points outside, about 118 000) and the exclusion is 2 % of the
    // wall (about 14 000), so more than 100 000 are missing from the cells.
    let named = grid.n_cells;
    assert!(a.fields[named].points > 10_000 && a.fields[named + 1].points > 10_000);
    let in_cells: u64 = a.fields[..named].iter().map(|f| f.points).sum();
    assert!(
        in_cells + 100_000 < a.points_read,
        "{in_cells} of {} points in the grid cells",
        a.points_read
    );
    let all: Vec<usize> = (0..grid.fields.len()).collect();
    let collected =
        damwatch::cluster::fit::collect_fields(replay.as_ref(), &frame, &grid, &all, None).unwrap();
    for (i, pts) in collected.iter().enumerate() {
        assert!(kept.field(i) == *pts, "field {i}");
    }
    let one_group = placed_in_one_group(replay.as_ref(), &frame, &grid, a.points_in_fields);
    for i in 0..grid.fields.len() {
        assert!(kept.field(i) == one_group.field(i), "field {i}");
    }
}

/// `analyze` of the test wall against a second epoch with the fields `moved` offset by 10 mm,
/// three times: with the current epoch's points kept from the fit (default limit); with a limit
/// of 1.25 times the current points in fields, which the fit keeps but which leaves C2C too
/// little room to read the reference in one group; and fitted in groups (limit 50 000 points),
/// which reads the current epoch again for C2C.
fn analyze_kept_tight_and_in_groups(
    moved: &[String],
) -> (
    damwatch::analyze::Analysis,
    damwatch::analyze::Analysis,
    damwatch::analyze::Analysis,
) {
    use damwatch::analyze::{AnalysisOptions, analyze};
    use damwatch::simulate::FieldDeformation;
    let dir = tempfile::tempdir().unwrap();
    let reference = wall(dir.path(), "las");
    let cur = dir.path().join("cur.las");
    let mut spec = SimSpec {
        kind: SurfaceKind::Wall,
        size_m: [16.0, 8.0],
        spacing_m: 0.014,
        field_size_m: [2.0, 2.0],
        seed: 2,
        ..SimSpec::default()
    };
    for id in moved {
        let offset = FieldDeformation {
            offset_m: 0.01,
            ..FieldDeformation::default()
        };
        spec.deformations.insert(id.clone(), offset);
    }
    write_epoch(&spec, &cur, SimFormat::Las).unwrap();
    let r = replay_file(&reference, &ReadOptions::default()).unwrap();
    let c = replay_file(&cur, &ReadOptions::default()).unwrap();
    let mut opts = AnalysisOptions {
        frame: FrameOptions::default(),
        layout: Layout::square(2.0),
        fit: FitParams::default(),
        compare: Default::default(),
        c2c: true,
    };
    let kept = analyze(r.as_ref(), c.as_ref(), &opts).unwrap();
    opts.fit.max_points_in_memory = kept.current.points_in_fields * 5 / 4;
    let tight = analyze(r.as_ref(), c.as_ref(), &opts).unwrap();
    opts.fit.max_points_in_memory = 50_000;
    let grouped = analyze(r.as_ref(), c.as_ref(), &opts).unwrap();
    (kept, tight, grouped)
}

#[test]
fn analyze_in_groups_reads_the_current_epoch_again_for_c2c_and_agrees() {
    let (whole, _, grouped) = analyze_kept_tight_and_in_groups(&["001_002".to_string()]);
    let with_c2c = whole
        .comparison
        .fields
        .iter()
        .filter(|f| f.c2c.is_some())
        .count();
    assert!(with_c2c >= 1, "the moved field gets its C2C detail");
    assert_eq!(whole.comparison, grouped.comparison);
    // The JSON written field by field is the JSON value printed.
    let mut written = Vec::new();
    whole.write_json(&mut written).unwrap();
    assert_eq!(
        String::from_utf8(written).unwrap(),
        serde_json::to_string_pretty(&whole.to_json()).unwrap()
    );
}

#[test]
fn c2c_of_a_wall_that_moved_as_a_whole_agrees_kept_and_read_again() {
    // Every field moved 10 mm: all of them are changed, and C2C takes the fit's kept points
    // field by field (more than half the fields wanted) instead of copying them out. With the
    // 50 000 point limit the current epoch is read again into blocks, and C2C reads both epochs
    // in groups of about ten fields (2 × 2 500 points each). With a limit of 1.25 × the points
    // the fit keeps them, which leaves a quarter of them as room for the reference: C2C reads
    // it in groups (or reads both again). All three give the same details.
    let all: Vec<String> = (0..4)
        .flat_map(|row| (0..8).map(move |col| format!("{row:03}_{col:03}")))
        .collect();
    let (whole, tight, grouped) = analyze_kept_tight_and_in_groups(&all);
    // The tight limit does make C2C split the reference (the plan the analysis followed).
    let limit = whole.current.points_in_fields * 5 / 4;
    let wanted: Vec<usize> = (0..whole.comparison.fields.len()).collect();
    let count = |fit: &damwatch::cluster::fit::EpochFit, i: usize| fit.fields[i].points;
    let (_, groups, held) = damwatch::analyze::c2c_plan(
        wanted.len(),
        &wanted,
        |i| count(&whole.reference, i),
        |i| count(&whole.current, i),
        Some(whole.current.fields.iter().map(|f| f.points).sum()),
        limit,
    );
    assert!(groups.len() > 1, "the tight limit splits C2C into groups");
    assert!(held <= limit);
    assert_eq!(whole.comparison, tight.comparison);
    let fields = &whole.comparison.fields;
    assert_eq!(fields.len(), 32);
    let with_c2c = fields.iter().filter(|f| f.c2c.is_some()).count();
    // A 10 mm offset against 3 mm noise and ~2 500 points a field is far beyond the LoD
    // (sub-millimetre): every field is significant and gets its detail.
    assert_eq!(with_c2c, fields.len(), "every field gets its C2C detail");
    assert_eq!(whole.comparison, grouped.comparison);
}

/// The epoch at `path`, its frame and its grid of 2 m fields.
fn opened(path: &Path) -> (Box<dyn Replay>, damwatch::cluster::Frame, Grid) {
    let replay = replay_file(path, &ReadOptions::default()).unwrap();
    let frame = build_frame(replay.as_ref(), &FrameOptions::default()).unwrap();
    let grid = Grid::new(&frame, &Layout::square(2.0)).unwrap();
    (replay, frame, grid)
}

/// The fit of `replay` with its index of where the fields lie (a wall in scan order has one).
fn located(
    replay: &dyn Replay,
    frame: &damwatch::cluster::Frame,
    grid: &Grid,
) -> (
    damwatch::cluster::EpochFit,
    std::sync::Arc<damwatch::cluster::locate::Locator>,
) {
    let fit =
        damwatch::cluster::fit::fit_epoch_located(replay, frame, grid, &FitParams::default(), None)
            .unwrap();
    let index = fit
        .locator
        .0
        .clone()
        .expect("a wall in scan order is located");
    (fit, index)
}

/// A replay whose readers count the points they hand out (points skipped are not counted).
struct Counting<'a> {
    inner: &'a dyn Replay,
    delivered: std::sync::Arc<std::sync::atomic::AtomicU64>,
}

struct CountingSource {
    inner: Box<dyn PointSource>,
    delivered: std::sync::Arc<std::sync::atomic::AtomicU64>,
}

impl<'a> Counting<'a> {
    fn new(inner: &'a dyn Replay) -> Self {
        Self {
            inner,
            delivered: Default::default(),
        }
    }

    fn delivered(&self) -> u64 {
        self.delivered.load(std::sync::atomic::Ordering::SeqCst)
    }

    fn wrap(&self, inner: Box<dyn PointSource>) -> Box<dyn PointSource> {
        Box::new(CountingSource {
            inner,
            delivered: self.delivered.clone(),
        })
    }
}

impl Replay for Counting<'_> {
    fn open(&self) -> Result<Box<dyn PointSource>, damwatch::cloud::CloudError> {
        Ok(self.wrap(self.inner.open()?))
    }

    fn open_parts(
        &self,
        max_parts: usize,
    ) -> Result<Vec<Box<dyn PointSource>>, damwatch::cloud::CloudError> {
        Ok(self
            .inner
            .open_parts(max_parts)?
            .into_iter()
            .map(|p| self.wrap(p))
            .collect())
    }
}

impl PointSource for CountingSource {
    fn info(&self) -> &damwatch::cloud::SourceInfo {
        self.inner.info()
    }

    fn next_chunk(
        &mut self,
        chunk: &mut PointChunk,
        max_points: usize,
    ) -> Result<bool, damwatch::cloud::CloudError> {
        let more = self.inner.next_chunk(chunk, max_points)?;
        self.delivered
            .fetch_add(chunk.xyz.len() as u64, std::sync::atomic::Ordering::SeqCst);
        Ok(more)
    }

    fn skip_points(&mut self, n: u64) -> Result<u64, damwatch::cloud::CloudError> {
        self.inner.skip_points(n)
    }
}

#[test]
fn las_records_skipped_are_the_ones_a_full_read_would_give() {
    let dir = tempfile::tempdir().unwrap();
    let path = wall(dir.path(), "las");
    let all = drain(Box::new(
        damwatch::cloud::las::LasSource::open(&path).unwrap(),
    ));
    let mut src = damwatch::cloud::las::LasSource::open(&path).unwrap();
    let mut chunk = PointChunk::with_capacity(1000);
    let mut got = Vec::new();
    let mut pos = 0u64;
    // Skips inside the first block (read at opening), across blocks, and past the end.
    for (skip, read) in [(10u64, 5usize), (1_000, 300), (100_000, 2), (7, 40_000)] {
        assert_eq!(src.skip_points(skip).unwrap(), skip);
        pos += skip;
        assert!(src.next_chunk(&mut chunk, read).unwrap());
        assert_eq!(chunk.xyz.len(), read);
        got.push((pos, chunk.xyz.clone()));
        pos += read as u64;
    }
    let left = all.len() as u64 - pos;
    assert_eq!(src.skip_points(u64::MAX).unwrap(), left);
    assert!(!src.next_chunk(&mut chunk, 10).unwrap());
    for (at, pts) in got {
        let want: Vec<[f64; 3]> = all[at as usize..at as usize + pts.len()]
            .iter()
            .map(|(p, _)| *p)
            .collect();
        assert!(pts == want, "points after skipping to {at}");
    }
    // A compressed file cannot skip: nothing moves.
    let laz = wall(dir.path(), "laz");
    let mut src = damwatch::cloud::las::LasSource::open(&laz).unwrap();
    assert_eq!(src.skip_points(10).unwrap(), 0);
}

#[test]
fn collecting_some_fields_reads_only_their_stretches_and_gets_the_same_points() {
    let dir = tempfile::tempdir().unwrap();
    for ext in ["las", "laz"] {
        let path = wall(dir.path(), ext);
        let (replay, frame, grid) = opened(&path);
        let (fit, locator) = located(replay.as_ref(), &frame, &grid);
        // Three of the 32 fields (8 columns × 4 rows): two side by side and one elsewhere.
        let wanted = [9usize, 10, 22];
        let ranged = Counting::new(replay.as_ref());
        let located =
            damwatch::cluster::fit::collect_fields(&ranged, &frame, &grid, &wanted, Some(&locator))
                .unwrap();
        let full = Counting::new(replay.as_ref());
        let everything =
            damwatch::cluster::fit::collect_fields(&full, &frame, &grid, &wanted, None).unwrap();
        assert!(
            located == everything,
            "{ext}: the same points, in the same order"
        );
        assert!(located.iter().all(|p| p.len() > 10_000), "{ext}");
        let total = fit.points_read;
        assert_eq!(full.delivered(), total, "{ext}");
        if ext == "las" {
            // A line of the 16 m wall at 1.4 cm is 1 143 points, 143 of them in each field. A
            // field's stretch of a line is its 143 points plus at most one 128-point segment at
            // each end (less where two wanted fields touch): at most (143 + 2 · 127) / 143 =
            // 2.8 times the field's share, 3/32 of the points for three fields.
            let bound = (total as f64 * 3.0 / 32.0 * (143.0 + 254.0) / 143.0) as u64;
            let n = ranged.delivered();
            assert!(n <= bound, "{n} points read of {total}, bound {bound}");
            assert!(n >= located.iter().map(|p| p.len() as u64).sum::<u64>());
        } else {
            // The spilled copy of a compressed file cannot skip: each part is read through up
            // to its last stretch (field 22 is in the third of four rows: past half the file),
            // and only the stretches reach the placing step.
            let n = ranged.delivered();
            assert!(n <= total && n > total / 2, "{ext}: {n} of {total}");
        }
    }
}

#[test]
fn keeping_only_some_fields_keeps_their_points_and_drops_the_rest() {
    let dir = tempfile::tempdir().unwrap();
    let path = wall(dir.path(), "las");
    let (replay, frame, grid) = opened(&path);
    let (fit, kept) = damwatch::cluster::fit::fit_epoch_with_points(
        replay.as_ref(),
        &frame,
        &grid,
        &FitParams::default(),
        None,
    )
    .unwrap();
    let kept = kept.unwrap();
    // Both ways of holding points: the one-pass blocks and the one buffer of a fit in groups.
    let one_group = placed_in_one_group(replay.as_ref(), &frame, &grid, fit.points_in_fields);
    for held in [kept, one_group] {
        let wanted = [3usize, 17, 31];
        let mut some = held.clone();
        some.keep_only(&wanted);
        for i in 0..grid.fields.len() {
            if wanted.contains(&i) {
                assert!(some.field(i) == held.field(i), "field {i} kept");
                assert!(!some.field(i).is_empty());
            } else {
                assert!(some.field(i).is_empty(), "field {i} dropped");
            }
        }
    }
}

#[test]
fn c2c_without_an_index_notes_one_and_the_next_c2c_reads_only_its_fields_with_it() {
    use damwatch::analyze::{C2cBudget, CurrentPoints, detail_changed_fields};
    use damwatch::cluster::locate::Carried;
    use damwatch::cluster::{CompareParams, compare};
    let dir = tempfile::tempdir().unwrap();
    let reference = wall(dir.path(), "las");
    let (ref_replay, frame, grid) = opened(&reference);
    // The current epoch: the same wall with other noise and three fields moved by 5 mm (more
    // than their level of detection, so C2C runs on them).
    let path = dir.path().join("current.las");
    let moved = ["001_001", "001_002", "002_006"];
    let spec = SimSpec {
        kind: SurfaceKind::Wall,
        size_m: [16.0, 8.0],
        spacing_m: 0.014,
        field_size_m: [2.0, 2.0],
        seed: 9,
        deformations: moved
            .iter()
            .map(|id| {
                (
                    id.to_string(),
                    damwatch::simulate::FieldDeformation {
                        offset_m: 0.005,
                        ..Default::default()
                    },
                )
            })
            .collect(),
        ..SimSpec::default()
    };
    write_epoch(&spec, &path, SimFormat::from_path(&path).unwrap()).unwrap();
    let current = replay_file(&path, &ReadOptions::default()).unwrap();
    let params = FitParams::default();
    // The reference fit as the daemon has it: read from the store, with no index.
    let mut ref_fit = fit_epoch(ref_replay.as_ref(), &frame, &grid, &params, None).unwrap();
    assert!(ref_fit.locator.0.is_none());
    let (cur_fit, _) = damwatch::cluster::fit::fit_epoch_with_points(
        current.as_ref(),
        &frame,
        &grid,
        &params,
        Some(ref_fit.density_per_m2),
    )
    .unwrap();
    let run = |ref_fit: &damwatch::cluster::EpochFit| {
        let counting = Counting::new(ref_replay.as_ref());
        let mut cmp = compare(ref_fit, &cur_fit, &CompareParams::default());
        let noted = detail_changed_fields(
            &counting,
            CurrentPoints::Read(current.as_ref()),
            &frame,
            &grid,
            &mut cmp,
            &C2cBudget {
                reference: ref_fit,
                current: &cur_fit,
                limit: params.max_points_in_memory,
            },
            |f| f.significant,
        )
        .unwrap();
        (cmp, noted, counting.delivered())
    };
    let (first, noted, read_first) = run(&ref_fit);
    let with_c2c: Vec<&str> = first
        .fields
        .iter()
        .filter(|f| f.c2c.is_some())
        .map(|f| f.id.as_str())
        .collect();
    for id in moved {
        assert!(with_c2c.contains(&id), "{id} has C2C: {with_c2c:?}");
    }
    // (Undeformed fields may come out significant too, at about the 5 % the level of detection
    // allows; they only add stretches to read.)
    let total = ref_fit.points_read;
    assert_eq!(
        read_first, total,
        "without an index the whole reference is read"
    );
    let index = noted.expect("a wall in scan order gives an index");

    ref_fit.locator = Carried(Some(index));
    let (second, noted_again, read_second) = run(&ref_fit);
    assert!(noted_again.is_none(), "an index given is not noted again");
    assert!(
        second == first,
        "the same C2C figures from the stretches alone"
    );
    // Each field with C2C reads at most 2.8 times its share of the points (see
    // `collecting_some_fields_reads_only_their_stretches_and_gets_the_same_points`): 2.8 · k/32 of them.
    let bound = (2.8 * with_c2c.len() as f64 / 32.0 * total as f64) as u64;
    assert!(
        read_second <= bound,
        "{read_second} of {total} points read for {} fields (bound {bound})",
        with_c2c.len()
    );
}

#[test]
fn the_reference_files_index_is_kept_only_while_the_file_is_the_one_checked() {
    use damwatch::ingest::{CheckedReference, hash_file};
    use damwatch::store::epochs::EpochRow;
    let dir = tempfile::tempdir().unwrap();
    let path = wall(dir.path(), "las");
    let (replay, frame, grid) = opened(&path);
    let (_, index) = located(replay.as_ref(), &frame, &grid);
    let (sha256, size) = hash_file(&path).unwrap();
    let row = EpochRow {
        id: 1,
        structure_id: 1,
        file_path: path.display().to_string(),
        sha256,
        size_bytes: size as i64,
        point_count: None,
        points_in_fields: None,
        density_per_m2: None,
        acquired_at: String::new(),
        acquired_at_source: "mtime".into(),
        water_level_m: None,
        temperature_c: None,
        notes: None,
        status: "accepted".into(),
        error: None,
        parameters_json: String::new(),
        damwatch_version: String::new(),
        reference_epoch_id: None,
        processed_at: String::new(),
    };
    let checked = CheckedReference::default();
    assert_eq!(checked.file(&row), Some(path.clone()));
    assert!(
        checked.index().is_none(),
        "no index before a C2C pass noted one"
    );
    checked.keep_index(index.clone());
    assert_eq!(checked.file(&row), Some(path.clone()));
    assert!(
        checked.index().is_some(),
        "kept while the file keeps its stamp"
    );
    checked.forget_index();
    assert!(checked.index().is_none());

    // The same bytes written again (another inode and time): checked again, the index dropped.
    checked.keep_index(index.clone());
    let bytes = std::fs::read(&path).unwrap();
    let tmp = dir.path().join("copy.tmp");
    std::fs::write(&tmp, &bytes).unwrap();
    std::fs::rename(&tmp, &path).unwrap();
    assert_eq!(checked.file(&row), Some(path.clone()), "the same content");
    assert!(
        checked.index().is_none(),
        "an index of another version of the file is not kept"
    );

    // Other content of the same size: not the reference any more, and nothing is kept.
    checked.keep_index(index);
    let mut other = bytes;
    let last = other.len() - 1;
    other[last] ^= 0xff;
    std::fs::write(&tmp, &other).unwrap();
    std::fs::rename(&tmp, &path).unwrap();
    assert_eq!(checked.file(&row), None);
    assert!(checked.index().is_none());
}

#[test]
fn a_damaged_spill_gives_an_error_not_a_huge_allocation() {
    use std::io::{Seek, SeekFrom, Write};
    let dir = tempfile::tempdir().unwrap();
    let laz = wall(dir.path(), "laz");
    let spills = dir.path().join("spills");
    std::fs::create_dir(&spills).unwrap();
    let cloud = SpillCloud::new(&laz, ReadOptions::default(), Some(&spills));
    // The first pass decodes the file and writes the spill.
    let all = drain(cloud.open().unwrap());
    assert!(!all.is_empty());
    let files: Vec<_> = std::fs::read_dir(&spills)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(files.len(), 1, "{files:?}");
    // The first chunk's header (scan: u32, points: u32) as a failing disk could return it.
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .open(&files[0])
        .unwrap();
    f.seek(SeekFrom::Start(4)).unwrap();
    f.write_all(&u32::MAX.to_le_bytes()).unwrap();
    f.sync_all().unwrap();
    let mut src = cloud.open().unwrap();
    let mut chunk = PointChunk::with_capacity(1000);
    let err = src.next_chunk(&mut chunk, 1000).unwrap_err().to_string();
    // Named by the scan it is a copy of, with the reason. (Without the check, the reader would
    // ask for 4 294 967 295 × 24 bytes and the process would abort.)
    assert!(
        err.contains("wall.laz") && err.contains("damaged") && err.contains("4294967295"),
        "{err}"
    );
}
