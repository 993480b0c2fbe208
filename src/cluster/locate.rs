//! Where each field's points lie in an epoch's file, so that a later pass that needs only some
//! fields reads only the stretches of the file that hold them.
//!
//! A full pass over an epoch (the fit's placement, the counting pass of a fit in groups) sees
//! every point and the field it falls in. Its [`Recorder`]s note, for every segment of
//! [`SEGMENT_POINTS`] consecutive points of each part of the file (see [`super::pass`]), which
//! fields have points there. The [`Locator`] made from them answers "which point ranges of each
//! part hold any of these fields": the C2C pass over the changed fields and the placing passes
//! of a fit in groups then read those ranges only, skipping the rest of an uncompressed file
//! without decoding it ([`crate::cloud::PointSource::skip_points`]).
//!
//! Scanners write their points in scan order (lines or profiles), so a field's points lie in
//! short stretches, one per line that crosses it. A segment of 128 points is a few metres of a
//! line at common spacings: a field a few percent of the structure then needs a few percent of
//! the file, plus a segment at each end of each stretch. A file in random order gives segments
//! that hold many fields; when the index would pass one entry per four points the recording
//! stops and the later passes read everything, as they would without it.
//!
//! The ranges are a superset of where the fields' points are, never a subset: every point the
//! recording pass put in a field is inside a range of that field. A later pass that reads them
//! therefore sees every point of the wanted fields, in file order, exactly as a full pass would.

use std::ops::Range;

/// Points per segment of the index.
pub const SEGMENT_POINTS: u64 = 128;
const SEGMENT_SHIFT: u32 = SEGMENT_POINTS.trailing_zeros();

/// Index entries allowed per point of a part (one per four points) before recording stops, plus
/// a fixed allowance for small parts.
const MAX_ENTRIES_PER_POINT: f64 = 0.25;
const FREE_ENTRIES: usize = 4096;

/// Share of an epoch's points above which a pass reads everything instead of ranges (skipping
/// saves little there, and one straight read is simpler for the file system).
const MAX_RANGED_SHARE: f64 = 0.6;

/// A [`Locator`] carried along with a result without being part of it: equal to any other,
/// never serialised.
#[derive(Debug, Clone, Default)]
pub struct Carried(pub Option<std::sync::Arc<Locator>>);

impl PartialEq for Carried {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

/// Notes, during a pass over one part, which fields have points in each segment.
#[derive(Debug, Clone)]
pub struct Recorder {
    /// Per field, the segment (plus one) in which it was last noted; 0: never.
    stamp: Vec<u32>,
    /// The open segment, plus one (0: none yet).
    current: u32,
    /// `fields[starts[s]..starts[s + 1]]` are segment `s`'s fields.
    starts: Vec<u32>,
    fields: Vec<u32>,
    /// Recording stopped: the index grew past its bound.
    given_up: bool,
}

impl Recorder {
    /// A recorder for a grid of `n_fields` fields.
    pub fn new(n_fields: usize) -> Self {
        Self {
            stamp: vec![0; n_fields],
            current: 0,
            starts: Vec::new(),
            fields: Vec::new(),
            given_up: false,
        }
    }

    /// The point at `index` (counted from the start of the part, in file order) comes next:
    /// call before noting its fields. Indices never decrease.
    #[inline]
    pub fn at(&mut self, index: u64) {
        let s = (index >> SEGMENT_SHIFT) as u32 + 1;
        if s != self.current {
            self.open(s);
        }
    }

    #[cold]
    fn open(&mut self, s: u32) {
        if self.given_up {
            self.current = s;
            return;
        }
        let bound =
            (f64::from(s) * SEGMENT_POINTS as f64 * MAX_ENTRIES_PER_POINT) as usize + FREE_ENTRIES;
        if self.fields.len() > bound || s as usize > u32::MAX as usize - 1 {
            self.given_up = true;
            self.starts = Vec::new();
            self.fields = Vec::new();
            self.stamp = Vec::new();
            self.current = s;
            return;
        }
        // Segments without points (an excluded stretch) get empty entries.
        while self.starts.len() < s as usize {
            self.starts.push(self.fields.len() as u32);
        }
        self.current = s;
    }

    /// The current point lies in field `f`.
    #[inline]
    pub fn note(&mut self, f: usize) {
        if let Some(st) = self.stamp.get_mut(f)
            && *st != self.current
        {
            *st = self.current;
            self.fields.push(f as u32);
        }
    }

    /// The part's index; `None` when recording gave up.
    pub fn finish(self) -> Option<PartIndex> {
        if self.given_up || self.fields.len() > u32::MAX as usize {
            return None;
        }
        let mut starts = self.starts;
        starts.push(self.fields.len() as u32);
        Some(PartIndex {
            starts,
            fields: self.fields,
        })
    }
}

/// One part's index: per segment, the fields with points in it.
#[derive(Debug, Clone, PartialEq)]
pub struct PartIndex {
    starts: Vec<u32>,
    fields: Vec<u32>,
}

impl PartIndex {
    fn segments(&self) -> usize {
        self.starts.len().saturating_sub(1)
    }

    fn segment(&self, s: usize) -> &[u32] {
        &self.fields[self.starts[s] as usize..self.starts[s + 1] as usize]
    }
}

/// How a pass split an epoch into parts: a later pass that reads ranges of those parts must
/// open the epoch the same way and find the same split, or the file changed in between.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Split {
    /// The `max_parts` the epoch was opened with.
    pub max_parts: usize,
    /// The parts it gave.
    pub parts: usize,
    /// The points the file declared (`None`: it declares none).
    pub declared_points: Option<u64>,
}

/// Where each field's points lie in one epoch, per part of the file (see the module doc).
#[derive(Debug, Clone, PartialEq)]
pub struct Locator {
    /// How the recording pass split the epoch.
    pub split: Split,
    /// Points read in each part by the recording pass.
    part_points: Vec<u64>,
    parts: Vec<PartIndex>,
}

impl Locator {
    /// The index of a pass over `parts.len()` parts (opened with `max_parts`), from each part's
    /// recorder and its point count; `None` when any part gave up recording.
    pub fn new(
        max_parts: usize,
        declared_points: Option<u64>,
        parts: Vec<(Option<PartIndex>, u64)>,
    ) -> Option<Self> {
        let mut index = Vec::with_capacity(parts.len());
        let mut counts = Vec::with_capacity(parts.len());
        for (p, n) in parts {
            index.push(p?);
            counts.push(n);
        }
        Some(Self {
            split: Split {
                max_parts,
                parts: index.len(),
                declared_points,
            },
            part_points: counts,
            parts: index,
        })
    }

    /// Parts of the recording pass.
    pub fn parts(&self) -> usize {
        self.parts.len()
    }

    /// Bytes the index takes in memory.
    pub fn heap_bytes(&self) -> usize {
        self.parts
            .iter()
            .map(|p| 4 * (p.starts.capacity() + p.fields.capacity()))
            .sum::<usize>()
            + 8 * self.part_points.capacity()
    }

    /// For every part, the point ranges (from the start of the part, sorted, disjoint) whose
    /// segments hold a field `wanted(f)`; `None` when they would cover most of the epoch (a full
    /// pass is then as fast).
    pub fn ranges(&self, wanted: impl Fn(usize) -> bool) -> Option<Vec<Vec<Range<u64>>>> {
        let total: u64 = self.part_points.iter().sum();
        let mut covered = 0u64;
        let mut out = Vec::with_capacity(self.parts.len());
        for (p, &n) in self.parts.iter().zip(&self.part_points) {
            let mut ranges: Vec<Range<u64>> = Vec::new();
            for s in 0..p.segments() {
                if !p.segment(s).iter().any(|&f| wanted(f as usize)) {
                    continue;
                }
                let lo = (s as u64) << SEGMENT_SHIFT;
                let hi = (lo + SEGMENT_POINTS).min(n);
                match ranges.last_mut() {
                    Some(r) if r.end == lo => r.end = hi,
                    _ => ranges.push(lo..hi),
                }
                covered += hi - lo;
            }
            out.push(ranges);
        }
        (covered as f64 <= MAX_RANGED_SHARE * total as f64).then_some(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Records `fields_of(i)` for points `0..n` of one part.
    fn record(n: u64, n_fields: usize, fields_of: impl Fn(u64) -> Vec<usize>) -> Locator {
        let mut r = Recorder::new(n_fields);
        for i in 0..n {
            r.at(i);
            for f in fields_of(i) {
                r.note(f);
            }
        }
        Locator::new(1, Some(n), vec![(r.finish(), n)]).unwrap()
    }

    #[test]
    fn the_ranges_hold_every_point_of_the_wanted_fields_and_merge_neighbours() {
        // Lines of 1 000 points crossing 10 fields of 100 points each; line k is in field row k/5.
        let field = |i: u64| {
            let (line, col) = (i / 1000, (i % 1000) / 100);
            ((line / 5) * 10 + col) as usize
        };
        let n = 20_000;
        let loc = record(n, 40, |i| vec![field(i)]);
        let wanted = |f: usize| f == 13 || f == 14;
        let ranges = loc.ranges(wanted).expect("a small share of the file");
        let inside = |i: u64| ranges[0].iter().any(|r| r.contains(&i));
        for i in 0..n {
            if wanted(field(i)) {
                assert!(
                    inside(i),
                    "point {i} of field {} is outside the ranges",
                    field(i)
                );
            }
        }
        // Fields 13 and 14 are 200 consecutive points of 5 lines: each stretch is at most two
        // segments' worth longer than the 200 points (a segment straddles each end).
        assert_eq!(ranges[0].len(), 5);
        for r in &ranges[0] {
            assert!(r.end - r.start <= 200 + 2 * SEGMENT_POINTS, "{r:?}");
            assert!(r.start.is_multiple_of(SEGMENT_POINTS));
        }
        // Ranges are sorted and disjoint.
        assert!(ranges[0].windows(2).all(|w| w[0].end < w[1].start));
    }

    #[test]
    fn most_of_the_file_wanted_reads_it_all() {
        let loc = record(10_000, 4, |i| vec![(i % 4) as usize]);
        assert!(loc.ranges(|f| f == 0).is_none());
    }

    #[test]
    fn a_file_in_random_order_gives_up_recording() {
        // Every point in another field of a large grid: one entry a point, over the bound.
        let mut r = Recorder::new(1 << 20);
        let n = 200_000u64;
        for i in 0..n {
            r.at(i);
            r.note(((i * 2_654_435_761) % (1 << 20)) as usize);
        }
        assert!(r.finish().is_none());
    }

    #[test]
    fn segments_without_points_and_the_last_short_segment() {
        // Points 0..300 in field 0, 300..700 in no field, 700..750 in field 1.
        let loc = record(750, 2, |i| match i {
            0..300 => vec![0],
            300..700 => vec![],
            _ => vec![1],
        });
        let r1 = loc.ranges(|f| f == 1).unwrap();
        assert_eq!(r1[0], vec![640..750]);
        let r0 = loc.ranges(|f| f == 0).unwrap();
        assert_eq!(r0[0], vec![0..384]);
    }
}
