//! Parallel passes over one epoch.
//!
//! In: a [`Replay`] and a per-part state. Out: the states after every point of their part went
//! through `step`, in file order.
//!
//! Every step of the algorithm that reads an epoch (frame, count, place, collect) reads it in
//! parts: consecutive ranges of the file, each read by its own reader on its own thread. A part's
//! points reach `step` in file order, and the parts come back in file order, so merging them in
//! that order gives the same result as one sequential pass, whatever the number of threads.

use rayon::prelude::*;

use crate::cloud::spill::Replay;
use crate::cloud::{PointChunk, SourceInfo};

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
