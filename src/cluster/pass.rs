//! Parallel passes over one epoch.
//!
//! In: a [`Replay`] and a per-part state. Out: the states after every point of their part went
//! through `step`, in file order.
//!
//! Every step of the algorithm that reads an epoch (frame, count, place, collect) reads it in
//! parts: consecutive ranges of the file, each read by its own reader on its own thread. A part's
//! points reach `step` in file order, and the parts come back in file order, so merging them in
//! that order gives the same result as one sequential pass, whatever the number of threads.

use std::ops::Range;

use rayon::prelude::*;

use crate::cloud::spill::Replay;
use crate::cloud::{PointChunk, SourceInfo};

use super::locate::Split;

use super::ClusterError;

/// Most parts a pass splits an epoch into: enough to keep a few dozen threads busy and to
/// balance two cores, few enough that per-part, per-field tables stay small.
pub const MAX_PARTS: usize = 32;

/// Points a part's reader hands over at a time: 192 KiB of f64 triplets, in L2 cache while the
/// step uses them.
const PASS_CHUNK_POINTS: usize = 8192;

/// Opens `epoch` in parts and runs `step` over every chunk of each part, part `k` with the state
/// `init(k, parts)` returns. The states come back in file order.
pub fn over_parts<S: Send>(
    epoch: &dyn Replay,
    init: impl Fn(usize, usize) -> Result<S, ClusterError> + Sync,
    step: impl Fn(&mut S, &PointChunk) -> Result<(), ClusterError> + Sync,
) -> Result<Vec<S>, ClusterError> {
    over_parts_informed(epoch, MAX_PARTS, |k, n, _| init(k, n), step)
}

/// Like [`over_parts`], in at most `max_parts` parts, with `init(k, parts, info)` also given the
/// file's [`SourceInfo`] (its declared point count sizes per-part tables). Another `max_parts`
/// splits the file differently: for a pass that counts nothing per part for a later pass.
pub fn over_parts_informed<S: Send>(
    epoch: &dyn Replay,
    max_parts: usize,
    init: impl Fn(usize, usize, &SourceInfo) -> Result<S, ClusterError> + Sync,
    step: impl Fn(&mut S, &PointChunk) -> Result<(), ClusterError> + Sync,
) -> Result<Vec<S>, ClusterError> {
    let parts = epoch.open_parts(max_parts)?;
    let n = parts.len();
    let states = parts
        .iter()
        .enumerate()
        .map(|(k, p)| init(k, n, p.info()))
        .collect::<Result<Vec<S>, _>>()?;
    run(parts, states, step)
}

/// Like [`over_parts`], with states made beforehand: `states` must have one entry per part of
/// `epoch.open_parts(MAX_PARTS)` (a pass that needs what an earlier pass counted per part). A
/// different number of parts means the file changed between the passes: an error.
pub fn over_same_parts<S: Send>(
    epoch: &dyn Replay,
    states: Vec<S>,
    step: impl Fn(&mut S, &PointChunk) -> Result<(), ClusterError> + Sync,
) -> Result<Vec<S>, ClusterError> {
    let parts = epoch.open_parts(MAX_PARTS)?;
    if parts.len() != states.len() {
        let path = parts
            .first()
            .map(|p| p.info().path.display().to_string())
            .unwrap_or_default();
        return Err(ClusterError::Params(format!(
            "{path}: the file changed while it was being read (it now splits into {} parts instead of {})",
            parts.len(),
            states.len()
        )));
    }
    run(parts, states, step)
}

/// Like [`over_same_parts`], reading only the point ranges `ranges[k]` (from the start of part
/// `k`, sorted and disjoint; e.g. from [`super::locate::Locator::ranges`]) of each part of the
/// epoch, opened as an earlier pass `split` it: the rest is skipped where the format allows it,
/// else read and not handed to `step`. `step` gets the points of the ranges only, in file order,
/// in chunks that lie within one range. Another number of parts or another declared point count
/// than that pass found means the file changed: an error.
pub fn over_ranges<S: Send>(
    epoch: &dyn Replay,
    split: &Split,
    ranges: &[Vec<Range<u64>>],
    states: Vec<S>,
    step: impl Fn(&mut S, &PointChunk) -> Result<(), ClusterError> + Sync,
) -> Result<Vec<S>, ClusterError> {
    let parts = epoch.open_parts(split.max_parts)?;
    let path = || {
        parts
            .first()
            .map(|p| p.info().path.display().to_string())
            .unwrap_or_default()
    };
    if parts.len() != split.parts || parts.len() != states.len() || parts.len() != ranges.len() {
        return Err(ClusterError::Params(format!(
            "{}: the file changed while it was being read (it now splits into {} parts instead of {})",
            path(),
            parts.len(),
            split.parts
        )));
    }
    let declared = parts.first().and_then(|p| p.info().declared_points);
    if declared != split.declared_points {
        let n = |d: Option<u64>| d.map_or("no".to_string(), |n| n.to_string());
        return Err(ClusterError::Params(format!(
            "{}: the file changed while it was being read (it now declares {} points instead of {})",
            path(),
            n(declared),
            n(split.declared_points)
        )));
    }
    parts
        .into_par_iter()
        .zip(states)
        .zip(ranges)
        .map(|((mut src, mut state), ranges)| {
            read_ranges(src.as_mut(), ranges, |c| step(&mut state, c))?;
            Ok(state)
        })
        .collect()
}

/// Reads `ranges` of `src` (see [`over_ranges`]) and hands each stretch of points inside them
/// to `step`.
fn read_ranges(
    src: &mut dyn crate::cloud::PointSource,
    ranges: &[Range<u64>],
    mut step: impl FnMut(&PointChunk) -> Result<(), ClusterError>,
) -> Result<(), ClusterError> {
    let mut chunk = PointChunk::with_capacity(PASS_CHUNK_POINTS);
    let mut piece = PointChunk::with_capacity(PASS_CHUNK_POINTS);
    let mut pos = 0u64;
    let mut next = 0usize;
    while let Some(r) = ranges.get(next) {
        if pos >= r.end {
            next += 1;
            continue;
        }
        if pos < r.start {
            pos += src.skip_points(r.start - pos)?;
        }
        // Up to the range's end (a source that cannot skip reads its way to the start).
        let want = (r.end - pos).min(PASS_CHUNK_POINTS as u64) as usize;
        if !src.next_chunk(&mut chunk, want)? {
            break;
        }
        let (c0, c1) = (pos, pos + chunk.xyz.len() as u64);
        // The chunk may reach into later ranges (a source that hands out more than asked).
        let mut k = next;
        while let Some(r) = ranges.get(k) {
            let (lo, hi) = (r.start.max(c0), r.end.min(c1));
            if lo < hi {
                if lo == c0 && hi == c1 {
                    step(&chunk)?;
                } else {
                    piece.xyz.clear();
                    piece
                        .xyz
                        .extend_from_slice(&chunk.xyz[(lo - c0) as usize..(hi - c0) as usize]);
                    piece.scan = chunk.scan;
                    step(&piece)?;
                }
            }
            if r.end > c1 {
                break;
            }
            k += 1;
        }
        pos = c1;
        crate::progress::tick();
    }
    Ok(())
}

fn run<S: Send>(
    parts: Vec<Box<dyn crate::cloud::PointSource>>,
    states: Vec<S>,
    step: impl Fn(&mut S, &PointChunk) -> Result<(), ClusterError> + Sync,
) -> Result<Vec<S>, ClusterError> {
    parts
        .into_par_iter()
        .zip(states)
        .map(|(mut src, mut state)| {
            let mut chunk = PointChunk::with_capacity(PASS_CHUNK_POINTS);
            while src.next_chunk(&mut chunk, PASS_CHUNK_POINTS)? {
                step(&mut state, &chunk)?;
                crate::progress::tick();
            }
            Ok(state)
        })
        .collect()
}
