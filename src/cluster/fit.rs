//! Steps 2–5: per-field quality, plane fit, outlier removal, residual clipping and uncertainty.
//!
//! In: one epoch (a [`Replay`], read in parallel parts of the file, see [`super::pass`]), the
//! frozen [`Frame`], the [`Grid`] and the [`FitParams`]. Out: an [`EpochFit`] with one
//! [`FieldFit`] per field.
//!
//! Memory: the points are held once, as f32 offsets from their field's centre in the frame
//! (12 bytes a point; exact to about a micrometre over a few metres). They are placed in one
//! pass: each part of the file appends every field's points to a chain of small blocks of its
//! own (at most half a block per part and field unused, sized from the declared point count to
//! a few per cent of the points), so no counting pass is needed. When the file declares more
//! points than [`FitParams::max_points_in_memory`], or the placed points would exceed it, the
//! epoch is fitted in groups of whole fields instead (the pass stops where it got to): a
//! counting pass, then one placing pass per group into one exact allocation.
//! Both ways give the same points in the same (file) order per field, so the same results to
//! the bit. The per-field work (SOR, clipping, the sandwich covariance) runs in cache, in
//! parallel over fields.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use rayon::prelude::*;

use crate::cloud::spill::Replay;

use super::ClusterError;
use super::frame::Frame;
use super::grid::Grid;
use super::locate::{Carried, Locator, Recorder};
use super::moments::{Moments, ShiftedSums};
use super::pass::{MAX_PARTS, over_parts_informed, over_ranges, over_same_parts};
use super::sor;

/// Parameters of steps 2–4.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FitParams {
    /// Minimum fill (count / expected count) for a field to be used (the paper's 0.75).
    pub min_fill: f64,
    /// Minimum share of the 4 × 4 sub-cells that must hold points.
    pub min_coverage: f64,
    /// RMS above which SOR is applied, metres.
    pub rms_max: f64,
    /// SOR neighbours (PCL's `meanK`).
    pub sor_k: usize,
    /// SOR threshold in standard deviations (PCL's `stddevMulThresh`).
    pub sor_std: f64,
    /// Maximum SOR rounds.
    pub sor_rounds: usize,
    /// Reject (instead of flag) a field still over `rms_max` after SOR.
    pub reject_high_rms: bool,
    /// Residual-clipping rounds (0 = the paper's exact procedure).
    pub clip_rounds: usize,
    /// Clipping threshold in multiples of the field's RMS.
    pub clip_sigma: f64,
    /// Scan density, points per m², from a scan log; `None` = from the reference epoch.
    pub density_per_m2: Option<f64>,
    /// Most points held in memory at once for the fit (12 bytes each). An epoch with more
    /// points in its fields is fitted in groups of whole fields, one more pass over the file per
    /// group; no result changes. A single field larger than this is still held whole.
    #[serde(default = "default_max_points_in_memory")]
    pub max_points_in_memory: u64,
}

/// Default of [`FitParams::max_points_in_memory`]: 2²⁵ points, 384 MiB of placed points.
pub const DEFAULT_MAX_POINTS_IN_MEMORY: u64 = 1 << 25;

fn default_max_points_in_memory() -> u64 {
    DEFAULT_MAX_POINTS_IN_MEMORY
}

impl Default for FitParams {
    fn default() -> Self {
        Self {
            min_fill: 0.75,
            min_coverage: 0.75,
            rms_max: 0.010,
            sor_k: 20,
            sor_std: 2.0,
            sor_rounds: 3,
            reject_high_rms: false,
            clip_rounds: 2,
            clip_sigma: 4.0,
            density_per_m2: None,
            max_points_in_memory: DEFAULT_MAX_POINTS_IN_MEMORY,
        }
    }
}

/// The state of one field in one epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FieldStatus {
    /// Fitted and usable.
    Ok,
    /// Fitted, but still over `rms_max` after SOR (the paper's "large"): usable, flagged.
    HighRms,
    /// Not usable: too few points, too little coverage, or high RMS when the structure rejects it.
    Rejected,
    /// No points at all.
    NoData,
    /// A plausibility check failed (step 8): not usable, reported as a data-quality problem.
    Error,
}

impl FieldStatus {
    /// True when the field's numbers may be compared and alerted on.
    pub fn usable(self) -> bool {
        matches!(self, FieldStatus::Ok | FieldStatus::HighRms)
    }

    /// The snake_case name.
    pub fn name(self) -> &'static str {
        match self {
            FieldStatus::Ok => "ok",
            FieldStatus::HighRms => "high_rms",
            FieldStatus::Rejected => "rejected",
            FieldStatus::NoData => "no_data",
            FieldStatus::Error => "error",
        }
    }
}

/// The plane `w = a·u + b·v + c` fitted by ordinary least squares in the frame, centred on the
/// field centre, with its heteroscedasticity-consistent covariance (ALGORITHM.md step 7).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct OlsPlane {
    /// Slope along u (radians for small angles): minus the tilt about v.
    pub a: f64,
    /// Slope along v (radians for small angles): the tilt about u.
    pub b: f64,
    /// Offset along w at the field centre, metres.
    pub c: f64,
    /// Covariance of (a, b, c): sandwich estimator × N/(N−3). Units rad², rad·m, m².
    pub cov: [[f64; 3]; 3],
}

/// One field's result in one epoch (ALGORITHM.md step 5).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FieldFit {
    /// Field id.
    pub id: String,
    /// Status after steps 2–4.
    pub status: FieldStatus,
    /// Why the field is not `ok` (empty when it is).
    pub reason: String,
    /// Points in the field (after crop and exclusions).
    pub points: u64,
    /// Points left after SOR (equal to `points` when SOR did not run).
    pub points_after_sor: u64,
    /// Points removed by residual clipping.
    pub points_clipped: u64,
    /// SOR rounds that ran.
    pub sor_rounds: u32,
    /// Points used in the final fit.
    pub points_used: u64,
    /// count / expected count.
    pub fill: f64,
    /// Share of the 4 × 4 sub-cells holding points.
    pub coverage: f64,
    /// Centroid, world frame, metres.
    pub centroid: [f64; 3],
    /// Unit normal, world frame, on the side of the frame's w.
    pub normal: [f64; 3],
    /// Centroid in the structure frame (u, v, w), metres.
    pub centroid_frame: [f64; 3],
    /// Unit normal in the structure frame (u, v, w components).
    pub normal_frame: [f64; 3],
    /// RMS of orthogonal distances of the used points, metres (sqrt λ₀).
    pub rms_m: f64,
    /// RMS before SOR and clipping, metres.
    pub rms_initial_m: f64,
    /// In-plane eigenvalues λ₁ ≤ λ₂ of the covariance, m².
    pub lambda: [f64; 2],
    /// OLS plane and its covariance, for the uncertainty (step 7).
    pub ols: OlsPlane,
}

/// One epoch's fit: every field of the grid.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpochFit {
    /// The frame the fit was made in.
    pub frame: Frame,
    /// The grid.
    pub grid: Grid,
    /// The parameters used.
    pub params: FitParams,
    /// Density used for the expected counts, points per m².
    pub density_per_m2: f64,
    /// Points read from the file.
    pub points_read: u64,
    /// Points that fell into at least one field.
    pub points_in_fields: u64,
    /// Where each field's points lie in the file, when the fit found out (not part of the
    /// result: a later pass over some fields of the same file reads only their stretches).
    #[serde(skip)]
    pub locator: Carried,
    /// One result per field, in grid order.
    pub fields: Vec<FieldFit>,
}

/// Counts per field and the 4 × 4 sub-cell occupancy, from the counting pass.
struct Census {
    counts: Vec<u64>,
    cover: Vec<u16>,
    read: u64,
    /// Counts per part of the file (see [`super::pass`]) and field: where each part's points of
    /// a field go in the placing pass.
    per_part: Vec<Vec<u64>>,
    /// Where each field's points lie, for the placing passes (`None`: they read everything).
    locator: Option<Locator>,
}

/// No field: the point is cropped, excluded or outside the grid.
const NONE: u32 = u32::MAX;

/// Smallest and largest block of the one-pass placement, points (powers of two).
const MIN_BLOCK: usize = 16;
const MAX_BLOCK: usize = 1024;
/// Points per slab (96 KiB): the unit a part's blocks are allocated in, and counted against
/// [`FitParams::max_points_in_memory`]. A multiple of [`MAX_BLOCK`].
const SLAB_POINTS: usize = 8192;
/// Share of the points the unused ends of the blocks may take (half a block per part and field).
const BLOCK_SLACK: f64 = 0.04;

/// Most (part, field) pairs of the one-pass placement: its per-part tables take 18 bytes a pair
/// (72 MiB at this bound), which the memory limit does not count.
const MAX_PART_FIELDS: usize = 1 << 22;

/// Parts the one-pass placement reads an epoch in: [`MAX_PARTS`], fewer for a grid so large
/// that the per-part tables would pass [`MAX_PART_FIELDS`] (each field's points come out in
/// file order however the file splits, so the number changes no result).
fn one_pass_parts(fields: usize) -> usize {
    (MAX_PART_FIELDS / fields.max(1)).clamp(1, MAX_PARTS)
}

/// log2 of the block size for `parts` parts and `fields` fields: the largest power of two
/// (within [`MIN_BLOCK`]..=[`MAX_BLOCK`]) whose half-empty last blocks, one per part and field,
/// hold at most [`BLOCK_SLACK`] of the `declared` points (a hint only: an undeclared or wrong
/// count changes the slack, never the results).
fn block_shift(declared: Option<u64>, parts: usize, fields: usize) -> u32 {
    let per_list = match declared {
        Some(n) => 2.0 * BLOCK_SLACK * n as f64 / (parts.max(1) * fields.max(1)) as f64,
        None => 64.0,
    };
    let b = (per_list.max(1.0) as usize).clamp(MIN_BLOCK, MAX_BLOCK);
    // The largest power of two not above b.
    usize::BITS - 1 - b.leading_zeros()
}

/// One part's points of every field, placed as they come: each field's points of the part are
/// a chain of fixed-size blocks, in file order. Blocks are numbered in allocation order and
/// stored back to back in slabs, so block `b` starts at point `b << shift` of the slabs.
#[derive(Debug, Clone)]
struct PartBlocks {
    /// log2 of the block size, points.
    shift: u32,
    slabs: Vec<Box<[[f32; 3]]>>,
    /// Per block, the next block of its field's chain (`NONE` at the end).
    next: Vec<u32>,
    /// Per field, the first and the last block of its chain (`NONE` before its first point).
    head: Vec<u32>,
    tail: Vec<u32>,
    /// Per field, the points placed and the 4 × 4 sub-cell occupancy.
    counts: Vec<u64>,
    cover: Vec<u16>,
    /// Points read in this part.
    read: u64,
    /// Notes where each field's points lie, when the pass records a [`Locator`].
    recorder: Option<Recorder>,
    /// The points the file declares.
    declared: Option<u64>,
}

impl PartBlocks {
    fn new(fields: usize, shift: u32) -> Self {
        Self {
            shift,
            slabs: Vec::new(),
            next: Vec::new(),
            head: vec![NONE; fields],
            tail: vec![NONE; fields],
            counts: vec![0; fields],
            cover: vec![0; fields],
            read: 0,
            recorder: None,
            declared: None,
        }
    }

    /// Appends `p` to field `f`. False, with nothing placed, when a new slab would take the
    /// points allocated by all parts (`used`) over `limit`.
    #[inline(always)]
    fn push(&mut self, f: usize, p: [f32; 3], used: &AtomicU64, limit: u64) -> bool {
        let n = self.counts[f];
        let at = n as usize & ((1 << self.shift) - 1);
        if at == 0 && !self.new_block(f, used, limit) {
            return false;
        }
        let pos = ((self.tail[f] as usize) << self.shift) + at;
        self.slabs[pos / SLAB_POINTS][pos % SLAB_POINTS] = p;
        self.counts[f] = n + 1;
        true
    }

    /// Starts a new block at the end of field `f`'s chain (once every block's worth of points,
    /// so kept out of [`Self::push`]'s inlined path); false as [`Self::push`].
    #[cold]
    #[inline(never)]
    fn new_block(&mut self, f: usize, used: &AtomicU64, limit: u64) -> bool {
        let id = self.next.len();
        if (id << self.shift).is_multiple_of(SLAB_POINTS) {
            let before = used.fetch_add(SLAB_POINTS as u64, Ordering::Relaxed);
            // (A slab holds fewer than SLAB_POINTS blocks: the ids stay below NONE.)
            if before.saturating_add(SLAB_POINTS as u64) > limit
                || id + SLAB_POINTS >= NONE as usize
            {
                return false;
            }
            self.slabs
                .push(vec![[0f32; 3]; SLAB_POINTS].into_boxed_slice());
        }
        self.next.push(NONE);
        let id = id as u32;
        match self.tail[f] {
            NONE => self.head[f] = id,
            t => self.next[t as usize] = id,
        }
        self.tail[f] = id;
        true
    }

    /// Keeps the points of the fields `wanted[f]` only, moved to the front of the slabs (in
    /// place, so nothing more is allocated), and frees the slabs left empty.
    fn keep_only(&mut self, wanted: &[bool]) {
        let size = 1usize << self.shift;
        let mut keep: Vec<u32> = Vec::new();
        for (f, &w) in wanted.iter().enumerate().take(self.head.len()) {
            if !w {
                continue;
            }
            let mut b = self.head[f];
            while b != NONE {
                keep.push(b);
                b = self.next[b as usize];
            }
        }
        keep.sort_unstable();
        let mut new_id = vec![NONE; self.next.len()];
        for (k, &b) in keep.iter().enumerate() {
            new_id[b as usize] = k as u32;
        }
        // Block k's new place is at or before its old one, and every wanted block before it
        // has already moved: moving in order overwrites only blocks not kept or already moved.
        let mut tmp = vec![[0f32; 3]; size];
        for (k, &b) in keep.iter().enumerate() {
            let (from, to) = ((b as usize) << self.shift, k << self.shift);
            if from == to {
                continue;
            }
            let (fs, fo) = (from / SLAB_POINTS, from % SLAB_POINTS);
            let (ts, to) = (to / SLAB_POINTS, to % SLAB_POINTS);
            tmp.copy_from_slice(&self.slabs[fs][fo..fo + size]);
            self.slabs[ts][to..to + size].copy_from_slice(&tmp);
        }
        let next: Vec<u32> = keep
            .iter()
            .map(|&b| match self.next[b as usize] {
                NONE => NONE,
                n => new_id[n as usize],
            })
            .collect();
        for f in 0..self.head.len() {
            if wanted.get(f).copied().unwrap_or(false) && self.head[f] != NONE {
                self.head[f] = new_id[self.head[f] as usize];
                self.tail[f] = new_id[self.tail[f] as usize];
            } else {
                self.head[f] = NONE;
                self.tail[f] = NONE;
                self.counts[f] = 0;
            }
        }
        self.next = next;
        self.slabs
            .truncate((keep.len() << self.shift).div_ceil(SLAB_POINTS));
        self.slabs.shrink_to_fit();
    }

    /// Appends field `f`'s points of this part to `out`, in file order.
    fn extend_field(&self, f: usize, out: &mut Vec<[f32; 3]>) {
        let size = 1usize << self.shift;
        let mut left = self.counts[f] as usize;
        let mut b = self.head[f];
        while left > 0 && b != NONE {
            let pos = (b as usize) << self.shift;
            let take = left.min(size);
            let o = pos % SLAB_POINTS;
            out.extend_from_slice(&self.slabs[pos / SLAB_POINTS][o..o + take]);
            left -= take;
            b = self.next[b as usize];
        }
    }
}

/// Field `f`'s points from every part, in file order.
fn gather(parts: &[PartBlocks], f: usize) -> Vec<[f32; 3]> {
    let total: u64 = parts.iter().map(|p| p.counts[f]).sum();
    let mut out = Vec::with_capacity(total as usize);
    for p in parts {
        p.extend_field(f, &mut out);
    }
    out
}

/// Places every field's points in one pass (see the module doc), noting where they lie when
/// `locate`. `None` when they would take more than `limit` points of blocks: the caller fits in
/// groups instead.
fn place_in_one_pass(
    epoch: &dyn Replay,
    frame: &Frame,
    grid: &Grid,
    limit: u64,
    locate: bool,
) -> Result<Option<Placed>, ClusterError> {
    let t = std::time::Instant::now();
    let nf = grid.fields.len();
    let how = Placing {
        max_parts: one_pass_parts(nf),
        locate,
        ranges: None,
    };
    let placed = place_blocks(epoch, frame, grid, &how, nf, Some, limit)?;
    match &placed {
        Some((_, loc)) => tracing::debug!(
            place_s = t.elapsed().as_secs_f64(),
            locator_bytes = loc.as_ref().map(Locator::heap_bytes),
            "one-pass placement"
        ),
        None => tracing::debug!(
            limit,
            s = t.elapsed().as_secs_f64(),
            "over max_points_in_memory: fitting in groups"
        ),
    }
    Ok(placed)
}

/// What a placing pass holds: every part's blocks, and where the fields lie when it noted it.
type Placed = (Vec<PartBlocks>, Option<Locator>);

/// How [`place_blocks`] reads the epoch.
struct Placing<'a> {
    /// Parts to read the epoch in, at most.
    max_parts: usize,
    /// Note where every field's points lie (a full pass only).
    locate: bool,
    /// Read only these ranges of the parts of `locator` (see [`Locator::ranges`]).
    ranges: Option<(&'a Locator, Vec<Vec<std::ops::Range<u64>>>)>,
}

/// Reads `epoch` once, in at most `how.max_parts` parts, and appends the points of every field
/// `f` with `list(f) = Some(k)` to block chain `k < lists` of its part (with the chain's sub-cell
/// cover), with a [`Locator`] of every field when `how.locate` (and no part gave up). `None`
/// when the blocks would take more than `limit` points, or when the file declares more than
/// that (it would be read up to the limit for nothing).
fn place_blocks(
    epoch: &dyn Replay,
    frame: &Frame,
    grid: &Grid,
    how: &Placing<'_>,
    lists: usize,
    list: impl Fn(usize) -> Option<usize> + Sync,
    limit: u64,
) -> Result<Option<Placed>, ClusterError> {
    let nf = grid.fields.len();
    let asg = Assigner::new(frame, grid);
    let used = AtomicU64::new(0);
    let over = AtomicBool::new(false);
    let over_limit = || {
        over.store(true, Ordering::Relaxed);
        ClusterError::Params("over the memory limit".into())
    };
    let init = |parts: usize, declared: Option<u64>| {
        if declared.is_some_and(|n| n > limit) {
            return Err(over_limit());
        }
        // Blocks sized from the share of the points the lists can expect.
        let share = declared.map(|n| {
            if lists == nf {
                n
            } else {
                (n as f64 * lists as f64 / nf.max(1) as f64) as u64
            }
        });
        let mut blocks = PartBlocks::new(lists, block_shift(share, parts, lists));
        blocks.declared = declared;
        if how.locate && how.ranges.is_none() {
            blocks.recorder = Some(Recorder::new(nf));
        }
        Ok(blocks)
    };
    let step = |part: &mut PartBlocks, chunk: &crate::cloud::PointChunk| {
        if over.load(Ordering::Relaxed) {
            return Err(over_limit());
        }
        let first = part.read;
        part.read += chunk.xyz.len() as u64;
        let to = Placer {
            asg: &asg,
            list: &list,
            used: &used,
            limit,
        };
        let full = match part.recorder.take() {
            None => place_chunk(part, chunk, &to, None, first),
            Some(mut r) => {
                let full = place_chunk(part, chunk, &to, Some(&mut r), first);
                part.recorder = Some(r);
                full
            }
        };
        if full {
            return Err(over_limit());
        }
        Ok(())
    };
    let placed = match &how.ranges {
        None => over_parts_informed(
            epoch,
            how.max_parts,
            |_, n, info| init(n, info.declared_points),
            step,
        ),
        Some((loc, ranges)) => {
            let states = (0..loc.parts())
                .map(|_| init(loc.parts(), loc.split.declared_points))
                .collect::<Result<Vec<_>, _>>()?;
            over_ranges(epoch, &loc.split, ranges, states, step)
        }
    };
    match placed {
        Ok(mut parts) => {
            let declared = parts.first().and_then(|p| p.declared);
            let locator = if how.locate && how.ranges.is_none() {
                Locator::new(
                    how.max_parts,
                    declared,
                    parts
                        .iter_mut()
                        .map(|p| (p.recorder.take().and_then(Recorder::finish), p.read))
                        .collect(),
                )
            } else {
                None
            };
            Ok(Some((parts, locator)))
        }
        Err(_) if over.load(Ordering::Relaxed) => Ok(None),
        Err(e) => Err(e),
    }
}

/// Where a placing pass puts points: the assignment to fields, the block list of each field
/// (`None`: not placed), and the points all parts' blocks may take.
struct Placer<'a, L> {
    asg: &'a Assigner<'a>,
    list: &'a L,
    used: &'a AtomicU64,
    limit: u64,
}

/// Points a placing pass takes to the frame at a time (see [`place_chunk`]).
const BATCH: usize = 256;

/// Places one chunk's points (see [`place_blocks`]): true when the memory limit was reached.
/// `first`: the index of the chunk's first point in its part (for the recorder).
///
/// Without named rectangles (each point in one field at most), the points go to the frame and
/// to their cells a batch at a time (arithmetic only, which the processor overlaps across
/// points), then to their fields' blocks in the same order as one at a time.
#[inline(always)]
fn place_chunk<L: Fn(usize) -> Option<usize>>(
    part: &mut PartBlocks,
    chunk: &crate::cloud::PointChunk,
    to: &Placer<'_, L>,
    mut recorder: Option<&mut Recorder>,
    first: u64,
) -> bool {
    let Placer {
        asg,
        list,
        used,
        limit,
    } = *to;
    if asg.grid.layout.named.is_empty() {
        let mut qs = [[0f64; 3]; BATCH];
        let mut cells = [NONE; BATCH];
        for (b, pts) in chunk.xyz.chunks(BATCH).enumerate() {
            for (j, &p) in pts.iter().enumerate() {
                let q = asg.frame.to_frame(p);
                qs[j] = q;
                cells[j] = asg.cell(q);
            }
            let base = first + (b * BATCH) as u64;
            for j in 0..pts.len() {
                if let Some(r) = recorder.as_deref_mut() {
                    r.at(base + j as u64);
                }
                let c = cells[j];
                if c == NONE {
                    continue;
                }
                let (f, q) = (c as usize, qs[j]);
                if let Some(r) = recorder.as_deref_mut() {
                    r.note(f);
                }
                if let Some(k) = list(f) {
                    part.cover[k] |= 1 << asg.sub(f, q);
                    if !part.push(k, asg.offsets(f, q), used, limit) {
                        return true;
                    }
                }
            }
        }
        return false;
    }
    let mut full = false;
    for (i, &p) in chunk.xyz.iter().enumerate() {
        if let Some(r) = recorder.as_deref_mut() {
            r.at(first + i as u64);
        }
        asg.each(
            p,
            #[inline(always)]
            |f, q| {
                if let Some(r) = recorder.as_deref_mut() {
                    r.note(f);
                }
                if let Some(k) = list(f)
                    && !full
                {
                    part.cover[k] |= 1 << asg.sub(f, q);
                    full = !part.push(k, asg.offsets(f, q), used, limit);
                }
            },
        );
        if full {
            return true;
        }
    }
    false
}

/// Assignment of frame points to fields, with the divisions precomputed.
struct Assigner<'a> {
    frame: &'a Frame,
    grid: &'a Grid,
    inv: [f64; 2],
    /// Last column and row index.
    last: [i64; 2],
    cols: usize,
    /// The grid's extent with its round-off tolerance (see [`Grid::cell`]): (u, v) low and high.
    /// Empty (low > high) for a grid without cells.
    lo: [f64; 2],
    hi: [f64; 2],
    /// The layout crops or excludes anything at all.
    excludes: bool,
    /// Each field's placing geometry, one cache line's worth per field.
    geo: Vec<FieldGeo>,
}

/// What placing a point in a field needs of the field, side by side (read for every point).
#[derive(Clone, Copy)]
struct FieldGeo {
    /// (u, v) of the field's centre.
    centre: [f64; 2],
    /// (u, v) of its low corner.
    origin: [f64; 2],
    /// 4 / (width, height): sub-cells per metre.
    sub_scale: [f64; 2],
}

impl<'a> Assigner<'a> {
    fn new(frame: &'a Frame, grid: &'a Grid) -> Self {
        let geo = grid
            .fields
            .iter()
            .map(|f| FieldGeo {
                centre: f.centre(),
                origin: [f.rect.u0, f.rect.v0],
                sub_scale: [4.0 / (f.rect.u1 - f.rect.u0), 4.0 / (f.rect.v1 - f.rect.v0)],
            })
            .collect();
        let (cols, rows) = (grid.cols(), grid.rows());
        let (lo, hi) = if cols == 0 || rows == 0 {
            ([1.0; 2], [0.0; 2])
        } else {
            let umax = grid.u_edges[cols];
            let vmax = grid.v_edges[rows];
            let tol_u = 1e-9 * (1.0 + umax);
            let tol_v = 1e-9 * (1.0 + vmax);
            ([-tol_u, -tol_v], [umax + tol_u, vmax + tol_v])
        };
        Self {
            frame,
            grid,
            inv: [1.0 / grid.field_size[0], 1.0 / grid.field_size[1]],
            last: [cols.saturating_sub(1) as i64, rows.saturating_sub(1) as i64],
            cols,
            lo,
            hi,
            excludes: grid.layout.max_offset.is_some() || !grid.layout.exclusions.is_empty(),
            geo,
        }
    }

    /// Offsets of frame point `q` from the centre of field `f` (u, v) and w, as stored.
    #[inline]
    fn offsets(&self, f: usize, q: [f64; 3]) -> [f32; 3] {
        let c = self.geo[f].centre;
        [(q[0] - c[0]) as f32, (q[1] - c[1]) as f32, q[2] as f32]
    }

    /// The 4 × 4 sub-cell (0..16) of field `f` that holds frame point `q`.
    #[inline]
    fn sub(&self, f: usize, q: [f64; 3]) -> u8 {
        let g = &self.geo[f];
        let (o, k) = (g.origin, g.sub_scale);
        // Clamped before the conversion (the same sub-cell as clamping after it, in fewer
        // instructions); a negative product (round-off at the edge) gives sub-cell 0, and so
        // does NaN.
        let su = ((q[0] - o[0]) * k[0]).clamp(0.0, 3.0) as u8;
        let sv = ((q[1] - o[1]) * k[1]).clamp(0.0, 3.0) as u8;
        sv * 4 + su
    }

    /// The grid cell of a frame point (see [`Grid::cell`]: same rule, no divisions).
    #[inline(always)]
    fn cell(&self, q: [f64; 3]) -> u32 {
        if !(q[0] >= self.lo[0] && q[0] <= self.hi[0] && q[1] >= self.lo[1] && q[1] <= self.hi[1]) {
            return NONE;
        }
        if self.excludes && self.grid.excluded(q) {
            return NONE;
        }
        // Negative products are raised to 0 before the conversion, large ones lowered after it
        // (the same cell as clamping the integer, in fewer instructions): a point within the
        // tolerance below 0 is in cell 0, one past the last edge in the last cell.
        let c = ((q[0] * self.inv[0]).max(0.0) as i64).min(self.last[0]) as usize;
        let r = ((q[1] * self.inv[1]).max(0.0) as i64).min(self.last[1]) as usize;
        (r * self.cols + c) as u32
    }

    /// Calls `to(field, q)` for every field that holds world point `p` (`q`: the point in the
    /// frame): its grid cell, then every named rectangle that contains it.
    #[inline]
    fn each(&self, p: [f64; 3], mut to: impl FnMut(usize, [f64; 3])) {
        let q = self.frame.to_frame(p);
        let c = self.cell(q);
        if c != NONE {
            to(c as usize, q);
        }
        let named = &self.grid.layout.named;
        if !named.is_empty() && !self.grid.excluded(q) {
            for (k, nr) in named.iter().enumerate() {
                if nr.rect.contains(q[0], q[1]) {
                    to(self.grid.n_cells + k, q);
                }
            }
        }
    }
}

fn census(epoch: &dyn Replay, frame: &Frame, grid: &Grid) -> Result<Census, ClusterError> {
    let nf = grid.fields.len();
    let asg = Assigner::new(frame, grid);
    let parts = over_parts_informed(
        epoch,
        MAX_PARTS,
        |_, _, info| {
            Ok((
                vec![0u64; nf],
                vec![0u16; nf],
                0u64,
                Recorder::new(nf),
                info.declared_points,
            ))
        },
        |(counts, cover, read, rec, _), chunk| {
            for (i, &p) in chunk.xyz.iter().enumerate() {
                rec.at(*read + i as u64);
                asg.each(p, |f, q| {
                    rec.note(f);
                    counts[f] += 1;
                    cover[f] |= 1 << asg.sub(f, q);
                });
            }
            *read += chunk.xyz.len() as u64;
            Ok(())
        },
    )?;
    let mut counts = vec![0u64; nf];
    let mut cover = vec![0u16; nf];
    let mut read = 0;
    let mut per_part = Vec::with_capacity(parts.len());
    let declared = parts.first().and_then(|p| p.4);
    let mut index = Vec::with_capacity(parts.len());
    for (c, cv, r, rec, _) in parts {
        for f in 0..nf {
            counts[f] += c[f];
            cover[f] |= cv[f];
        }
        read += r;
        per_part.push(c);
        index.push((rec.finish(), r));
    }
    Ok(Census {
        counts,
        cover,
        read,
        per_part,
        locator: Locator::new(MAX_PARTS, declared, index),
    })
}

/// One part's share of the placing buffer: a slice per field, and how much of each is filled.
type PartSlots<'a> = (Vec<&'a mut [[f32; 3]]>, Vec<usize>);

/// Places the points of the fields `group` (a range of field indices; the others are skipped)
/// into their fields' slices of one buffer, as f32 offsets from the field centre. Returns the
/// buffer and, for each field of the group and one past the last, where its slice starts.
///
/// The buffer is split (safely, without copies) into one slice per field and part of the file,
/// sized by the census, so the parts are placed in parallel and each field's points still end
/// up in file order.
fn place(
    epoch: &dyn Replay,
    frame: &Frame,
    grid: &Grid,
    census: &Census,
    group: std::ops::Range<usize>,
) -> Result<(Vec<[f32; 3]>, Vec<usize>), ClusterError> {
    let ng = group.len();
    let mut start = Vec::with_capacity(ng + 1);
    let mut acc = 0usize;
    start.push(0);
    for &c in &census.counts[group.clone()] {
        acc += c as usize;
        start.push(acc);
    }
    let mut buf = vec![[0f32; 3]; acc];
    let np = census.per_part.len();
    let mut slices: Vec<PartSlots<'_>> = (0..np)
        .map(|_| (Vec::with_capacity(ng), vec![0usize; ng]))
        .collect();
    let mut rest: &mut [[f32; 3]] = &mut buf;
    for f in group.clone() {
        for (k, part) in slices.iter_mut().enumerate() {
            let (here, later) =
                std::mem::take(&mut rest).split_at_mut(census.per_part[k][f] as usize);
            part.0.push(here);
            rest = later;
        }
    }
    let asg = Assigner::new(frame, grid);
    let changed = |f: usize, more: bool| {
        ClusterError::Params(format!(
            "{}: the file changed while it was being read (field {} got {} points on the second pass)",
            epoch_path(epoch).display(),
            grid.fields[f].id,
            if more { "more" } else { "fewer" }
        ))
    };
    let ranges = census
        .locator
        .as_ref()
        .and_then(|l| Some((l, l.ranges(|f| group.contains(&f))?)));
    let step = |(out, fill): &mut PartSlots<'_>, chunk: &crate::cloud::PointChunk| {
        let mut overflow = None;
        for &p in &chunk.xyz {
            asg.each(p, |f, q| {
                if !group.contains(&f) {
                    return;
                }
                let g = f - group.start;
                match out[g].get_mut(fill[g]) {
                    Some(slot) => {
                        *slot = asg.offsets(f, q);
                        fill[g] += 1;
                    }
                    None => overflow = Some(f),
                }
            });
            if let Some(f) = overflow {
                return Err(changed(f, true));
            }
        }
        Ok(())
    };
    let placed = match ranges {
        Some((l, ranges)) => over_ranges(epoch, &l.split, &ranges, slices, step)?,
        None => over_same_parts(epoch, slices, step)?,
    };
    for (out, fill) in &placed {
        if let Some(g) = (0..ng).find(|&g| fill[g] != out[g].len()) {
            return Err(changed(group.start + g, false));
        }
    }
    drop(placed);
    Ok((buf, start))
}

/// Consecutive ranges of fields holding at most `max_points` points each (a single larger field
/// is a range of its own); one range when everything fits.
fn field_groups(counts: &[u64], max_points: u64) -> Vec<std::ops::Range<usize>> {
    let mut groups = Vec::new();
    let (mut from, mut held) = (0usize, 0u64);
    for (f, &c) in counts.iter().enumerate() {
        if f > from && held + c > max_points {
            groups.push(from..f);
            (from, held) = (f, 0);
        }
        held += c;
    }
    groups.push(from..counts.len());
    groups
}

/// The file name of an epoch, for messages.
fn epoch_path(epoch: &dyn Replay) -> std::path::PathBuf {
    epoch
        .open()
        .map(|s| s.info().path.clone())
        .unwrap_or_default()
}

/// Median density of the fields that lie wholly inside the data: interior grid cells with all
/// 16 sub-cells occupied. Falls back to any fully covered field, then to any field with points.
fn reference_density(grid: &Grid, counts: &[u64], cover: &[u16]) -> f64 {
    let density = |i: usize| counts[i] as f64 / grid.fields[i].rect.area();
    let (rows, cols) = (grid.rows(), grid.cols());
    let interior = |i: usize| {
        let f = &grid.fields[i];
        match (f.row, f.col) {
            (Some(r), Some(c)) => {
                r > 0 && c > 0 && (r as usize) + 1 < rows && (c as usize) + 1 < cols
            }
            _ => false,
        }
    };
    let pick = |pred: &dyn Fn(usize) -> bool| -> Option<f64> {
        let mut d: Vec<f64> = (0..grid.fields.len())
            .filter(|&i| pred(i))
            .map(density)
            .collect();
        if d.is_empty() {
            return None;
        }
        d.sort_by(f64::total_cmp);
        let m = d.len() / 2;
        Some(if d.len() % 2 == 1 {
            d[m]
        } else {
            (d[m - 1] + d[m]) / 2.0
        })
    };
    pick(&|i| i < grid.n_cells && interior(i) && cover[i] == u16::MAX)
        .or_else(|| pick(&|i| cover[i] == u16::MAX))
        .or_else(|| pick(&|i| counts[i] > 0))
        .unwrap_or(0.0)
}

/// Fits every field of one epoch.
///
/// `density_per_m2`: the density the expected counts use: the scan log's, or the reference's
/// (pass the reference fit's `density_per_m2` when fitting a later epoch). `None` derives it from
/// this epoch (the reference itself).
pub fn fit_epoch(
    epoch: &dyn Replay,
    frame: &Frame,
    grid: &Grid,
    params: &FitParams,
    density_per_m2: Option<f64>,
) -> Result<EpochFit, ClusterError> {
    fit_epoch_with_points(epoch, frame, grid, params, density_per_m2).map(|(fit, _)| fit)
}

/// Every field's points of one epoch, as placed for the fit (f32 offsets from the field centre
/// in u and v, and w), kept for the detailed C2C analysis of changed fields.
#[derive(Debug, Clone, Default)]
pub struct FieldPoints {
    held: Held,
}

/// How [`FieldPoints`] holds the points.
#[derive(Debug, Clone, Default)]
enum Held {
    #[default]
    Nothing,
    /// One buffer, field after field (`start[i]..start[i + 1]` is field `i`).
    Contiguous {
        buf: Vec<[f32; 3]>,
        start: Vec<usize>,
    },
    /// The blocks of the one-pass placement, one set per part of the file.
    Blocks(Vec<PartBlocks>),
}

impl FieldPoints {
    /// A copy of the points of field `index`, in file order (empty for an unknown index).
    pub fn field(&self, index: usize) -> Vec<[f32; 3]> {
        match &self.held {
            Held::Nothing => Vec::new(),
            Held::Contiguous { buf, start } => match (start.get(index), start.get(index + 1)) {
                (Some(&a), Some(&b)) => buf[a..b].to_vec(),
                _ => Vec::new(),
            },
            Held::Blocks(parts) if parts.iter().all(|p| index < p.counts.len()) => {
                gather(parts, index)
            }
            Held::Blocks(_) => Vec::new(),
        }
    }

    /// Keeps the points of the fields `wanted` only, freeing the rest. Points placed in blocks
    /// are moved within the memory they take (nothing more is allocated, so the peak does not
    /// grow); other holdings are copied. Field `i` stays field `i`.
    pub fn keep_only(&mut self, wanted: &[usize]) {
        let n = match &self.held {
            Held::Nothing => return,
            Held::Contiguous { start, .. } => start.len().saturating_sub(1),
            Held::Blocks(parts) => parts.first().map_or(0, |p| p.counts.len()),
        };
        let mut mask = vec![false; n];
        for &i in wanted {
            if let Some(m) = mask.get_mut(i) {
                *m = true;
            }
        }
        match &mut self.held {
            Held::Blocks(parts) => {
                for p in parts.iter_mut() {
                    p.keep_only(&mask);
                }
            }
            Held::Contiguous { .. } => {
                let mut buf = Vec::new();
                let mut start = Vec::with_capacity(n + 1);
                start.push(0);
                for (i, &m) in mask.iter().enumerate() {
                    if m {
                        buf.extend_from_slice(&self.field(i));
                    }
                    start.push(buf.len());
                }
                self.held = Held::Contiguous { buf, start };
            }
            Held::Nothing => {}
        }
    }
}

/// [`fit_epoch`], also returning the placed points (12 bytes a point) when they were all held
/// at once: `None` when the epoch was fitted in groups (see
/// [`FitParams::max_points_in_memory`]).
pub fn fit_epoch_with_points(
    epoch: &dyn Replay,
    frame: &Frame,
    grid: &Grid,
    params: &FitParams,
    density_per_m2: Option<f64>,
) -> Result<(EpochFit, Option<FieldPoints>), ClusterError> {
    fit_epoch_inner(epoch, frame, grid, params, density_per_m2, false)
}

/// [`fit_epoch`], also noting where each field's points lie in the file (the fit's
/// [`EpochFit::locator`], about 0.2 bytes a point), for a later pass over some of its fields:
/// for the reference epoch, whose changed fields C2C reads again.
pub fn fit_epoch_located(
    epoch: &dyn Replay,
    frame: &Frame,
    grid: &Grid,
    params: &FitParams,
    density_per_m2: Option<f64>,
) -> Result<EpochFit, ClusterError> {
    fit_epoch_inner(epoch, frame, grid, params, density_per_m2, true).map(|(fit, _)| fit)
}

/// A fit in groups always notes where the fields lie (its placing passes use it); `locate` asks
/// the one-pass placement to note it too.
fn fit_epoch_inner(
    epoch: &dyn Replay,
    frame: &Frame,
    grid: &Grid,
    params: &FitParams,
    density_per_m2: Option<f64>,
    locate: bool,
) -> Result<(EpochFit, Option<FieldPoints>), ClusterError> {
    let density = |counts: &[u64], cover: &[u16]| {
        params
            .density_per_m2
            .or(density_per_m2)
            .unwrap_or_else(|| reference_density(grid, counts, cover))
    };
    let fitted = match place_in_one_pass(epoch, frame, grid, params.max_points_in_memory, locate)? {
        Some((parts, locator)) => fit_placed(frame, grid, params, parts, locator, density),
        None => fit_in_groups(epoch, frame, grid, params, density)?,
    };
    let fit = EpochFit {
        frame: *frame,
        grid: grid.clone(),
        params: params.clone(),
        density_per_m2: fitted.density,
        points_read: fitted.read,
        points_in_fields: fitted.in_fields,
        fields: fitted.fields,
        locator: Carried(fitted.locator.map(std::sync::Arc::new)),
    };
    Ok((fit, fitted.kept))
}

/// What either way of fitting an epoch found.
struct Fitted {
    density: f64,
    read: u64,
    in_fields: u64,
    fields: Vec<FieldFit>,
    kept: Option<FieldPoints>,
    locator: Option<Locator>,
}

/// Fits every field from the blocks of the one-pass placement (which it keeps).
fn fit_placed(
    frame: &Frame,
    grid: &Grid,
    params: &FitParams,
    parts: Vec<PartBlocks>,
    locator: Option<Locator>,
    density_of: impl Fn(&[u64], &[u16]) -> f64,
) -> Fitted {
    let t = std::time::Instant::now();
    let nf = grid.fields.len();
    let (mut counts, mut cover, mut read) = (vec![0u64; nf], vec![0u16; nf], 0u64);
    for p in &parts {
        for f in 0..nf {
            counts[f] += p.counts[f];
            cover[f] |= p.cover[f];
        }
        read += p.read;
    }
    let density = density_of(&counts, &cover);
    let fields: Vec<FieldFit> = (0..nf)
        .into_par_iter()
        .map(|i| {
            let pts = gather(&parts, i);
            let fit = fit_field(frame, grid, i, pts, cover[i], density, params);
            crate::progress::tick();
            fit
        })
        .collect();
    let in_fields = counts.iter().sum();
    tracing::debug!(
        fit_s = t.elapsed().as_secs_f64(),
        block_points = parts.first().map_or(0, |p| 1u64 << p.shift),
        slabs = parts.iter().map(|p| p.slabs.len()).sum::<usize>(),
        points = in_fields,
        "epoch fit timing (placed in one pass)"
    );
    Fitted {
        density,
        read,
        in_fields,
        fields,
        kept: Some(FieldPoints {
            held: Held::Blocks(parts),
        }),
        locator,
    }
}

/// Fits the epoch in groups of whole fields: a counting pass, then one placing pass per group.
/// The points are kept when one group held them all.
fn fit_in_groups(
    epoch: &dyn Replay,
    frame: &Frame,
    grid: &Grid,
    params: &FitParams,
    density_of: impl Fn(&[u64], &[u16]) -> f64,
) -> Result<Fitted, ClusterError> {
    let t = std::time::Instant::now();
    let census = census(epoch, frame, grid)?;
    let t_census = t.elapsed();
    let density = density_of(&census.counts, &census.cover);
    let groups = field_groups(&census.counts, params.max_points_in_memory.max(1));
    let mut fields: Vec<FieldFit> = Vec::with_capacity(grid.fields.len());
    let mut kept = None;
    let mut in_fields = 0u64;
    for group in &groups {
        let (buf, start) = place(epoch, frame, grid, &census, group.clone())?;
        in_fields += buf.len() as u64;
        fields.par_extend(group.clone().into_par_iter().map(|i| {
            let g = i - group.start;
            let pts = buf[start[g]..start[g + 1]].to_vec();
            let fit = fit_field(frame, grid, i, pts, census.cover[i], density, params);
            crate::progress::tick();
            fit
        }));
        if groups.len() == 1 {
            kept = Some(FieldPoints {
                held: Held::Contiguous { buf, start },
            });
        }
    }
    tracing::debug!(
        census_s = t_census.as_secs_f64(),
        place_and_fit_s = (t.elapsed() - t_census).as_secs_f64(),
        groups = groups.len(),
        points = in_fields,
        "epoch fit timing (in groups)"
    );
    Ok(Fitted {
        density,
        read: census.read,
        in_fields,
        fields,
        kept,
        locator: census.locator,
    })
}

/// Collects the points of the given fields only (for C2C), as f32 offsets from each field
/// centre: element `k` holds field `wanted[k]`, in file order. (All of them gathered at once:
/// for a caller that needs them so; C2C takes [`collect_field_points`].)
pub fn collect_fields(
    epoch: &dyn Replay,
    frame: &Frame,
    grid: &Grid,
    wanted: &[usize],
    locator: Option<&Locator>,
) -> Result<Vec<Vec<[f32; 3]>>, ClusterError> {
    let held = collect_field_points(epoch, frame, grid, wanted, locator)?;
    Ok((0..wanted.len()).map(|k| held.field(k)).collect())
}

/// Reads the points of the given fields only (for C2C), as f32 offsets from each field centre,
/// into the blocks of the one-pass placement: `.field(k)` gives field `wanted[k]`'s points in
/// file order. Each point is held once, in fixed-size slabs (a growing vector per field and part
/// would hold them up to twice while it grows, and twice again while the parts were joined, and
/// fragment the heap): every field of a wall that moved as a whole can be wanted.
///
/// With the `locator` of an earlier full pass over the same file, only the stretches of the file
/// that hold the wanted fields are read (see [`super::locate`]).
pub fn collect_field_points(
    epoch: &dyn Replay,
    frame: &Frame,
    grid: &Grid,
    wanted: &[usize],
    locator: Option<&Locator>,
) -> Result<FieldPoints, ClusterError> {
    collect_inner(epoch, frame, grid, wanted, locator, false).map(|(points, _)| points)
}

/// [`collect_field_points`] without an index of the file, noting one on the way (the pass
/// reads the whole file anyway): with it, a later pass over the same file for other fields
/// reads only their stretches. The index is `None` when nothing was read or the file's order
/// made it too large to keep (see [`super::locate`]).
pub fn collect_field_points_noting(
    epoch: &dyn Replay,
    frame: &Frame,
    grid: &Grid,
    wanted: &[usize],
) -> Result<(FieldPoints, Option<Locator>), ClusterError> {
    collect_inner(epoch, frame, grid, wanted, None, true)
}

fn collect_inner(
    epoch: &dyn Replay,
    frame: &Frame,
    grid: &Grid,
    wanted: &[usize],
    locator: Option<&Locator>,
    note: bool,
) -> Result<(FieldPoints, Option<Locator>), ClusterError> {
    if wanted.is_empty() {
        return Ok((FieldPoints::default(), None));
    }
    let mut slot = vec![None; grid.fields.len()];
    for (k, &f) in wanted.iter().enumerate() {
        slot[f] = Some(k);
    }
    let how = match locator
        .and_then(|l| Some((l, l.ranges(|f| slot.get(f).is_some_and(Option::is_some))?)))
    {
        Some((l, ranges)) => Placing {
            max_parts: l.split.max_parts,
            locate: false,
            ranges: Some((l, ranges)),
        },
        None => Placing {
            max_parts: MAX_PARTS,
            locate: note,
            ranges: None,
        },
    };
    let (parts, noted) = place_blocks(
        epoch,
        frame,
        grid,
        &how,
        wanted.len(),
        |f| slot[f],
        u64::MAX,
    )?
    .ok_or_else(|| {
        ClusterError::Params("too many points in the changed fields to hold for C2C".into())
    })?;
    let points = FieldPoints {
        held: Held::Blocks(parts),
    };
    Ok((points, noted))
}

/// Fits one field from its points (f32 offsets from the field centre, frame axes).
pub fn fit_field(
    frame: &Frame,
    grid: &Grid,
    index: usize,
    pts: Vec<[f32; 3]>,
    cover: u16,
    density: f64,
    params: &FitParams,
) -> FieldFit {
    let def = &grid.fields[index];
    let area = def.rect.area();
    let expected = density * area;
    let n0 = pts.len() as u64;
    let fill = if expected > 0.0 {
        n0 as f64 / expected
    } else {
        0.0
    };
    let coverage = f64::from(cover.count_ones()) / 16.0;
    let mut out = FieldFit {
        id: def.id.clone(),
        status: FieldStatus::Ok,
        reason: String::new(),
        points: n0,
        points_after_sor: n0,
        points_clipped: 0,
        sor_rounds: 0,
        points_used: 0,
        fill,
        coverage,
        centroid: [f64::NAN; 3],
        normal: [f64::NAN; 3],
        centroid_frame: [f64::NAN; 3],
        normal_frame: [f64::NAN; 3],
        rms_m: f64::NAN,
        rms_initial_m: f64::NAN,
        lambda: [f64::NAN; 2],
        ols: OlsPlane::default(),
    };
    if n0 == 0 {
        out.status = FieldStatus::NoData;
        out.reason = "no points".into();
        return out;
    }
    let mut reject: Vec<String> = Vec::new();
    if fill < params.min_fill {
        reject.push(format!("fill {fill:.2} < min_fill {:.2}", params.min_fill));
    }
    if coverage < params.min_coverage {
        reject.push(format!(
            "coverage {}/16 sub-cells < min_coverage {:.2}",
            cover.count_ones(),
            params.min_coverage
        ));
    }
    if n0 < 10 {
        reject.push(format!("{n0} points are too few for a plane fit"));
    }
    // One pass per fit: the moments come from sums about a point of the set (the first
    // moments) or the previous centroid (each later round), see [`Moments::of_f32_shifted`].
    let first = pts.first().map_or([0.0; 3], |p| p.map(f64::from));
    let mut moments = Moments::of_f32_shifted(&pts, first);
    let Some(mut plane) = moments.plane() else {
        out.status = FieldStatus::Rejected;
        reject.push("the points do not span a plane".into());
        out.reason = reject.join("; ");
        return out;
    };
    out.rms_initial_m = plane.rms;

    // Step 4: SOR while the RMS is over the limit.
    let mut kept: Vec<[f32; 3]> = pts;
    if plane.rms > params.rms_max && kept.len() > params.sor_k + 1 {
        for _ in 0..params.sor_rounds {
            let before = kept.len();
            kept = sor::filter(&kept, params.sor_k, params.sor_std);
            out.sor_rounds += 1;
            if kept.len() == before {
                break;
            }
            // The moments always describe `kept` (the OLS below uses them); the plane stays
            // the last one that could be fitted.
            moments = Moments::of_f32_shifted(&kept, plane.centroid);
            match moments.plane() {
                Some(p) => plane = p,
                None => break,
            }
            if plane.rms <= params.rms_max || kept.len() <= params.sor_k + 1 {
                break;
            }
        }
    }
    out.points_after_sor = kept.len() as u64;

    // Residual clipping (beyond the paper; clip_rounds = 0 disables it).
    for _ in 0..params.clip_rounds {
        let lim = params.clip_sigma * plane.rms;
        let before = kept.len();
        let (c, n) = (plane.centroid, plane.normal);
        // The kept points are compacted in place and their moments summed on the way, about
        // the centroid they are clipped against: one pass a round.
        let mut sums = ShiftedSums::new(c);
        let mut w = 0;
        for r in 0..before {
            let p = kept[r];
            let res = (f64::from(p[0]) - c[0]) * n[0]
                + (f64::from(p[1]) - c[1]) * n[1]
                + (f64::from(p[2]) - c[2]) * n[2];
            if res.abs() <= lim {
                sums.add(&p);
                kept[w] = p;
                w += 1;
            }
        }
        kept.truncate(w);
        if w == before {
            break;
        }
        moments = sums.moments();
        match moments.plane() {
            Some(p) => plane = p,
            None => break,
        }
    }
    out.points_clipped = out.points_after_sor - kept.len() as u64;
    out.points_used = kept.len() as u64;

    // Orient the normal to the side of w (the frame's third axis).
    let mut nf = plane.normal;
    if nf[2] < 0.0 {
        nf = [-nf[0], -nf[1], -nf[2]];
    }
    let centre = def.centre();
    let cf = [
        centre[0] + plane.centroid[0],
        centre[1] + plane.centroid[1],
        plane.centroid[2],
    ];
    out.centroid_frame = cf;
    out.normal_frame = nf;
    out.centroid = frame.to_world(cf);
    out.normal = frame.dir_to_world(nf);
    out.rms_m = plane.rms;
    out.lambda = [plane.lambda[1], plane.lambda[2]];
    out.ols = ols_sandwich(&kept, &moments);

    if plane.rms > params.rms_max {
        if params.reject_high_rms {
            reject.push(format!(
                "rms {:.1} mm > rms_max {:.1} mm after SOR",
                plane.rms * 1e3,
                params.rms_max * 1e3
            ));
        } else if reject.is_empty() {
            out.status = FieldStatus::HighRms;
            out.reason = format!(
                "rms {:.1} mm > rms_max {:.1} mm after SOR",
                plane.rms * 1e3,
                params.rms_max * 1e3
            );
        }
    }
    if !reject.is_empty() {
        out.status = FieldStatus::Rejected;
        out.reason = reject.join("; ");
    }
    out
}

/// OLS fit `w = a·u + b·v + c` (points relative to the field centre) with the sandwich
/// covariance `(XᵀX)⁻¹ (Σ rᵢ² xᵢxᵢᵀ) (XᵀX)⁻¹ · N/(N−3)`, `xᵢ = (uᵢ, vᵢ, 1)`. `m` are the
/// moments of `pts`: XᵀX and Xᵀw follow from them (Σuv = m2ᵤᵥ + n·ū·v̄, …), so the points are
/// read once, for the residuals.
pub fn ols_sandwich(pts: &[[f32; 3]], m: &Moments) -> OlsPlane {
    use nalgebra::{Matrix3, Vector3};
    let n = pts.len();
    if n < 4 {
        return OlsPlane {
            cov: [[f64::INFINITY; 3]; 3],
            ..OlsPlane::default()
        };
    }
    debug_assert_eq!(m.n, n as u64);
    let nf = n as f64;
    let [mu_, mv_, mw_] = m.mean;
    let raw = |i: usize, j: usize| m.m2[i][j] + nf * m.mean[i] * m.mean[j];
    let (suu, suv, svv, suw, svw) = (raw(0, 0), raw(0, 1), raw(1, 1), raw(0, 2), raw(1, 2));
    let (su, sv, sw) = (nf * mu_, nf * mv_, nf * mw_);
    let xtx = Matrix3::new(suu, suv, su, suv, svv, sv, su, sv, n as f64);
    let xtw = Vector3::new(suw, svw, sw);
    let Some(inv) = xtx.try_inverse() else {
        return OlsPlane {
            cov: [[f64::INFINITY; 3]; 3],
            ..OlsPlane::default()
        };
    };
    let beta = inv * xtw;
    let (ba, bb, bc) = (beta[0], beta[1], beta[2]);
    let (mut muu, mut muv, mut mu, mut mvv, mut mv, mut m1) =
        (0.0f64, 0.0f64, 0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for p in pts {
        let (u, v, w) = (f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        let r = w - (ba * u + bb * v + bc);
        let r2 = r * r;
        muu += u * u * r2;
        muv += u * v * r2;
        mu += u * r2;
        mvv += v * v * r2;
        mv += v * r2;
        m1 += r2;
    }
    let meat = Matrix3::new(muu, muv, mu, muv, mvv, mv, mu, mv, m1);
    let cov = inv * meat * inv * (n as f64 / (n as f64 - 3.0));
    let mut c = [[0.0; 3]; 3];
    for (i, row) in c.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = cov[(i, j)];
        }
    }
    OlsPlane {
        a: beta[0],
        b: beta[1],
        c: beta[2],
        cov: c,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ols_from_moments_equals_ols_from_point_sums() {
        // A tilted, noisy field: w = 0.01·u − 0.02·v + 0.3 plus ±2 mm.
        let pts: Vec<[f32; 3]> = (0..2000)
            .map(|i| {
                let t = i as f64;
                let (u, v) = ((t * 0.37).sin(), (t * 0.11).cos());
                [
                    u as f32,
                    v as f32,
                    (0.01 * u - 0.02 * v + 0.3 + 0.002 * (t * 1.3).sin()) as f32,
                ]
            })
            .collect();
        let got = ols_sandwich(&pts, &Moments::of_f32(&pts));
        // The same estimate with XᵀX and Xᵀw summed point by point.
        use nalgebra::{Matrix3, Vector3};
        let (mut xtx, mut xtw) = (Matrix3::<f64>::zeros(), Vector3::<f64>::zeros());
        for p in &pts {
            let x = Vector3::new(f64::from(p[0]), f64::from(p[1]), 1.0);
            xtx += x * x.transpose();
            xtw += x * f64::from(p[2]);
        }
        let inv = xtx.try_inverse().unwrap();
        let beta = inv * xtw;
        let mut meat = Matrix3::<f64>::zeros();
        for p in &pts {
            let x = Vector3::new(f64::from(p[0]), f64::from(p[1]), 1.0);
            let r = f64::from(p[2]) - beta.dot(&x);
            meat += x * x.transpose() * (r * r);
        }
        let n = pts.len() as f64;
        let cov = inv * meat * inv * (n / (n - 3.0));
        // Coefficients: round-off of sums of 2000 terms, ~1e-13; the covariance entries are
        // ~1e-9 and agree to 1e-6 relative (the residuals differ by the coefficients' ~1e-13
        // against residuals of ~1e-3).
        assert!((got.a - beta[0]).abs() < 1e-12);
        assert!((got.b - beta[1]).abs() < 1e-12);
        assert!((got.c - beta[2]).abs() < 1e-12);
        for i in 0..3 {
            for j in 0..3 {
                let want = cov[(i, j)];
                assert!(
                    (got.cov[i][j] - want).abs() <= 1e-6 * want.abs().max(1e-12),
                    "{i}{j}"
                );
            }
        }
    }

    #[test]
    fn block_size_keeps_the_unused_block_ends_to_a_few_per_cent() {
        // 5 M points, 19 parts, 500 fields: 2 × 0.04 × 5e6 / 9500 = 42 → 32 points.
        assert_eq!(1 << block_shift(Some(5_000_000), 19, 500), 32);
        // Few fields: capped at MAX_BLOCK; many: floored at MIN_BLOCK; no count: 64.
        assert_eq!(1 << block_shift(Some(20_000_000), 32, 2), MAX_BLOCK);
        assert_eq!(1 << block_shift(Some(1000), 4, 10_000), MIN_BLOCK);
        assert_eq!(1 << block_shift(Some(0), 1, 0), MIN_BLOCK);
        assert_eq!(1 << block_shift(None, 1, 100), 64);
    }

    #[test]
    fn a_huge_grid_is_placed_in_fewer_parts() {
        assert_eq!(one_pass_parts(0), MAX_PARTS);
        assert_eq!(one_pass_parts(10_000), MAX_PARTS);
        // 1 M fields: 4 parts (72 MiB of tables); the grid's limit of 4 M fields: one part.
        assert_eq!(one_pass_parts(1 << 20), 4);
        assert_eq!(one_pass_parts(4_000_000), 1);
    }

    #[test]
    fn block_chains_give_back_each_fields_points_in_order() {
        // Three fields filled in an irregular interleaving, with 16-point blocks, across several
        // slabs (30 000 points > 3 × 8192).
        let mut part = PartBlocks::new(3, 4);
        let used = AtomicU64::new(0);
        let mut expected: Vec<Vec<[f32; 3]>> = vec![Vec::new(); 3];
        let mut x = 12345u32;
        for k in 0..30_000u32 {
            x = x.wrapping_mul(1_103_515_245).wrapping_add(12_345);
            let f = match (x >> 16) % 7 {
                0 => 0,
                1..=4 => 1,
                _ => 2,
            };
            let p = [k as f32, f as f32, -(k as f32)];
            assert!(part.push(f, p, &used, u64::MAX));
            expected[f].push(p);
        }
        assert_eq!(
            part.slabs.len(),
            (used.load(Ordering::Relaxed) / 8192) as usize
        );
        for (f, want) in expected.iter().enumerate() {
            let mut got = Vec::new();
            part.extend_field(f, &mut got);
            assert!(got == *want, "field {f}");
            assert_eq!(part.counts[f], want.len() as u64);
        }
        assert!(gather(std::slice::from_ref(&part), 1) == expected[1]);
    }

    /// An identity frame over `size` (u, v), so frame and world coordinates coincide.
    fn flat_frame(size: [f64; 2]) -> Frame {
        Frame {
            origin: [0.0; 3],
            u: [1.0, 0.0, 0.0],
            v: [0.0, 1.0, 0.0],
            w: [0.0, 0.0, 1.0],
            orientation: super::super::frame::Orientation::Up,
            size,
            plane_rms_m: 0.0,
        }
    }

    proptest::proptest! {
        /// The placing geometry (multiplications by precomputed inverses, clamped in floating
        /// point) puts every point in the cell [`Grid::cell`] gives (divisions, floor, clamped
        /// integers) and in the 4 × 4 sub-cell its position in that cell's rectangle gives. Only
        /// a point within round-off (1e-9 of a cell) of an edge may go either way: a product and
        /// a quotient can round to different sides of it.
        #[test]
        fn placing_puts_a_point_in_the_grids_cell_and_sub_cell(
            size in (0.5f64..300.0, 0.5f64..80.0),
            field in (0.3f64..5.0, 0.3f64..5.0),
            at in (-0.02f64..1.02, -0.02f64..1.02),
            edge in 0u8..4,
        ) {
            let frame = flat_frame([size.0, size.1]);
            let layout = super::super::grid::Layout {
                field_size: [field.0, field.1],
                ..super::super::grid::Layout::square(1.0)
            };
            let grid = Grid::new(&frame, &layout).map_err(|e| proptest::test_runner::TestCaseError::fail(e.to_string()))?;
            let asg = Assigner::new(&frame, &grid);
            let (umax, vmax) = (grid.u_edges[grid.cols()], grid.v_edges[grid.rows()]);
            // Anywhere over and around the grid, or exactly on its low or high edge.
            let mut q = [at.0 * umax, at.1 * vmax, 0.0];
            match edge {
                1 => q[0] = 0.0,
                2 => q[0] = umax,
                3 => q[1] = -1e-9 * (1.0 + vmax) * 0.5,
                _ => {}
            }
            let want = grid.cell(q[0], q[1]);
            let got = asg.cell(q);
            let near_edge = |x: f64, d: f64| {
                let t = x / d;
                (t - t.round()).abs() < 1e-9
            };
            if !(near_edge(q[0], field.0) || near_edge(q[1], field.1)) {
                proptest::prop_assert_eq!(got, want.map_or(NONE, |c| c as u32));
            }
            if got != NONE {
                let f = got as usize;
                let r = &grid.fields[f].rect;
                let brute = |x: f64, lo: f64, hi: f64| {
                    ((x - lo) / ((hi - lo) / 4.0)).floor().clamp(0.0, 3.0) as u8
                };
                let (su, sv) = (brute(q[0], r.u0, r.u1), brute(q[1], r.v0, r.v1));
                let sub = asg.sub(f, q);
                let (wu, wv) = ((r.u1 - r.u0) / 4.0, (r.v1 - r.v0) / 4.0);
                if !(near_edge(q[0] - r.u0, wu) || near_edge(q[1] - r.v0, wv)) {
                    proptest::prop_assert_eq!(sub, sv * 4 + su);
                }
                proptest::prop_assert!(sub < 16);
            }
        }
    }

    #[test]
    fn a_slab_over_the_limit_is_refused_and_nothing_placed() {
        // A limit of two slabs: the 2 × 8192 points fit, the next point would need a third.
        let mut part = PartBlocks::new(1, 4);
        let used = AtomicU64::new(0);
        let limit = 2 * SLAB_POINTS as u64;
        for k in 0..2 * SLAB_POINTS {
            assert!(part.push(0, [k as f32; 3], &used, limit), "point {k}");
        }
        assert!(!part.push(0, [1.0; 3], &used, limit));
        assert_eq!(part.counts[0], limit);
        assert_eq!(part.slabs.len(), 2);
    }
}
