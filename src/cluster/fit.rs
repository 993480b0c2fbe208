//! Steps 2–5: per-field quality, plane fit, outlier removal, residual clipping and uncertainty.
//!
//! In: one epoch (a [`Replay`]: it is read twice, once to count the points of every field and
//! once to place them, each time in parallel parts of the file, see [`super::pass`]), the frozen
//! [`Frame`], the [`Grid`] and the [`FitParams`]. Out: an [`EpochFit`] with one [`FieldFit`] per
//! field.
//!
//! Memory: the points are held once, as f32 offsets from their field's centre in the frame
//! (12 bytes a point; exact to about a micrometre over a few metres), in one allocation sized by
//! the counting pass. Nothing else grows with the point count. The per-field work (SOR, clipping,
//! the sandwich covariance) then runs in cache, in parallel over fields.

use rayon::prelude::*;

use crate::cloud::spill::Replay;

use super::ClusterError;
use super::frame::Frame;
use super::grid::Grid;
use super::moments::Moments;
use super::pass::{over_parts, over_same_parts};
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
}

/// No field: the point is cropped, excluded or outside the grid.
const NONE: u32 = u32::MAX;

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
    /// (u, v) of each field's centre, and 4 / (width, height) for the sub-cells.
    centre: Vec<[f64; 2]>,
    sub_scale: Vec<[f64; 2]>,
    origin_uv: Vec<[f64; 2]>,
}

impl<'a> Assigner<'a> {
    fn new(frame: &'a Frame, grid: &'a Grid) -> Self {
        let centre = grid.fields.iter().map(|f| f.centre()).collect();
        let sub_scale = grid
            .fields
            .iter()
            .map(|f| [4.0 / (f.rect.u1 - f.rect.u0), 4.0 / (f.rect.v1 - f.rect.v0)])
            .collect();
        let origin_uv = grid.fields.iter().map(|f| [f.rect.u0, f.rect.v0]).collect();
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
            centre,
            sub_scale,
            origin_uv,
        }
    }

    /// Offsets of frame point `q` from the centre of field `f` (u, v) and w, as stored.
    #[inline]
    fn offsets(&self, f: usize, q: [f64; 3]) -> [f32; 3] {
        let c = self.centre[f];
        [(q[0] - c[0]) as f32, (q[1] - c[1]) as f32, q[2] as f32]
    }

    /// The 4 × 4 sub-cell (0..16) of field `f` that holds frame point `q`.
    #[inline]
    fn sub(&self, f: usize, q: [f64; 3]) -> u8 {
        let o = self.origin_uv[f];
        let k = self.sub_scale[f];
        // `as i64` saturates (cheaper than to usize); a negative product (round-off at the
        // edge) gives sub-cell 0.
        let su = (((q[0] - o[0]) * k[0]) as i64).clamp(0, 3);
        let sv = (((q[1] - o[1]) * k[1]) as i64).clamp(0, 3);
        (sv * 4 + su) as u8
    }

    /// The grid cell of a frame point (see [`Grid::cell`]: same rule, no divisions).
    #[inline]
    fn cell(&self, q: [f64; 3]) -> u32 {
        if !(q[0] >= self.lo[0] && q[0] <= self.hi[0] && q[1] >= self.lo[1] && q[1] <= self.hi[1]) {
            return NONE;
        }
        if self.excludes && self.grid.excluded(q) {
            return NONE;
        }
        // `as i64` saturates: a point within the tolerance below 0 is in cell 0.
        let c = ((q[0] * self.inv[0]) as i64).clamp(0, self.last[0]) as usize;
        let r = ((q[1] * self.inv[1]) as i64).clamp(0, self.last[1]) as usize;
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
    let parts = over_parts(
        epoch,
        |_, _| Ok((vec![0u64; nf], vec![0u16; nf], 0u64)),
        |(counts, cover, read), chunk| {
            *read += chunk.xyz.len() as u64;
            for &p in &chunk.xyz {
                asg.each(p, |f, q| {
                    counts[f] += 1;
                    cover[f] |= 1 << asg.sub(f, q);
                });
            }
            Ok(())
        },
    )?;
    let mut counts = vec![0u64; nf];
    let mut cover = vec![0u16; nf];
    let mut read = 0;
    let mut per_part = Vec::with_capacity(parts.len());
    for (c, cv, r) in parts {
        for f in 0..nf {
            counts[f] += c[f];
            cover[f] |= cv[f];
        }
        read += r;
        per_part.push(c);
    }
    Ok(Census {
        counts,
        cover,
        read,
        per_part,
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
    let placed = over_same_parts(epoch, slices, |(out, fill), chunk| {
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
    })?;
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
fn reference_density(grid: &Grid, census: &Census) -> f64 {
    let density = |i: usize| census.counts[i] as f64 / grid.fields[i].rect.area();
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
    pick(&|i| i < grid.n_cells && interior(i) && census.cover[i] == u16::MAX)
        .or_else(|| pick(&|i| census.cover[i] == u16::MAX))
        .or_else(|| pick(&|i| census.counts[i] > 0))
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
    buf: Vec<[f32; 3]>,
    start: Vec<usize>,
}

impl FieldPoints {
    /// The points of field `index` (empty for an unknown index).
    pub fn field(&self, index: usize) -> &[[f32; 3]] {
        match (self.start.get(index), self.start.get(index + 1)) {
            (Some(&a), Some(&b)) => &self.buf[a..b],
            _ => &[],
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
    let t = std::time::Instant::now();
    let census = census(epoch, frame, grid)?;
    let t_census = t.elapsed();
    let density = params
        .density_per_m2
        .or(density_per_m2)
        .unwrap_or_else(|| reference_density(grid, &census));
    let groups = field_groups(&census.counts, params.max_points_in_memory.max(1));
    let mut fields: Vec<FieldFit> = Vec::with_capacity(grid.fields.len());
    let mut kept = None;
    let mut in_fields = 0u64;
    for group in &groups {
        let (buf, start) = place(epoch, frame, grid, &census, group.clone())?;
        in_fields += buf.len() as u64;
        fields.par_extend(group.clone().into_par_iter().map(|i| {
            let g = i - group.start;
            let pts = &buf[start[g]..start[g + 1]];
            let fit = fit_field(frame, grid, i, pts, census.cover[i], density, params);
            crate::progress::tick();
            fit
        }));
        if groups.len() == 1 {
            kept = Some(FieldPoints { buf, start });
        }
    }
    tracing::debug!(
        census_s = t_census.as_secs_f64(),
        place_and_fit_s = (t.elapsed() - t_census).as_secs_f64(),
        groups = groups.len(),
        points = in_fields,
        "epoch fit timing"
    );
    let fit = EpochFit {
        frame: *frame,
        grid: grid.clone(),
        params: params.clone(),
        density_per_m2: density,
        points_read: census.read,
        points_in_fields: in_fields,
        fields,
    };
    Ok((fit, kept))
}

/// Collects the points of the given fields only (for C2C), as f32 offsets from each field centre.
pub fn collect_fields(
    epoch: &dyn Replay,
    frame: &Frame,
    grid: &Grid,
    wanted: &[usize],
) -> Result<Vec<Vec<[f32; 3]>>, ClusterError> {
    let mut slot = vec![usize::MAX; grid.fields.len()];
    for (k, &f) in wanted.iter().enumerate() {
        slot[f] = k;
    }
    if wanted.is_empty() {
        return Ok(Vec::new());
    }
    let asg = Assigner::new(frame, grid);
    let parts = over_parts(
        epoch,
        |_, _| Ok(vec![Vec::new(); wanted.len()]),
        |out: &mut Vec<Vec<[f32; 3]>>, chunk| {
            for &p in &chunk.xyz {
                asg.each(p, |f, q| {
                    if slot[f] != usize::MAX {
                        out[slot[f]].push(asg.offsets(f, q));
                    }
                });
            }
            Ok(())
        },
    )?;
    // Concatenated in part order: file order within every field (one part is the answer).
    if parts.len() == 1 {
        return Ok(parts.into_iter().next().unwrap_or_default());
    }
    let mut out: Vec<Vec<[f32; 3]>> = (0..wanted.len())
        .map(|k| Vec::with_capacity(parts.iter().map(|p| p[k].len()).sum()))
        .collect();
    for part in parts {
        for (k, pts) in part.into_iter().enumerate() {
            out[k].extend_from_slice(&pts);
        }
    }
    Ok(out)
}

/// Fits one field from its points (f32 offsets from the field centre, frame axes).
pub fn fit_field(
    frame: &Frame,
    grid: &Grid,
    index: usize,
    pts: &[[f32; 3]],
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
    let Some(mut plane) = Moments::of_f32(pts).plane() else {
        out.status = FieldStatus::Rejected;
        reject.push("the points do not span a plane".into());
        out.reason = reject.join("; ");
        return out;
    };
    out.rms_initial_m = plane.rms;

    // Step 4: SOR while the RMS is over the limit.
    let mut kept: Vec<[f32; 3]> = pts.to_vec();
    if plane.rms > params.rms_max && kept.len() > params.sor_k + 1 {
        for _ in 0..params.sor_rounds {
            let before = kept.len();
            kept = sor::filter(&kept, params.sor_k, params.sor_std);
            out.sor_rounds += 1;
            if kept.len() == before {
                break;
            }
            match Moments::of_f32(&kept).plane() {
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
        // The kept points are summed on the way (the first half of their moments).
        let mut sum = [0.0f64; 3];
        kept.retain(|p| {
            let r = (f64::from(p[0]) - c[0]) * n[0]
                + (f64::from(p[1]) - c[1]) * n[1]
                + (f64::from(p[2]) - c[2]) * n[2];
            let keep = r.abs() <= lim;
            if keep {
                sum[0] += f64::from(p[0]);
                sum[1] += f64::from(p[1]);
                sum[2] += f64::from(p[2]);
            }
            keep
        });
        if kept.len() == before {
            break;
        }
        match Moments::of_f32_with_sum(&kept, sum).plane() {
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
    out.ols = ols_sandwich(&kept);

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
/// covariance `(XᵀX)⁻¹ (Σ rᵢ² xᵢxᵢᵀ) (XᵀX)⁻¹ · N/(N−3)`, `xᵢ = (uᵢ, vᵢ, 1)`.
pub fn ols_sandwich(pts: &[[f32; 3]]) -> OlsPlane {
    use nalgebra::{Matrix3, Vector3};
    let n = pts.len();
    if n < 4 {
        return OlsPlane {
            cov: [[f64::INFINITY; 3]; 3],
            ..OlsPlane::default()
        };
    }
    // The design rows are x = (u, v, 1). Both sums are symmetric: six distinct entries each,
    // accumulated as the same products a full 3 × 3 outer product would form.
    let (mut suu, mut suv, mut su, mut svv, mut sv) = (0.0f64, 0.0f64, 0.0f64, 0.0f64, 0.0f64);
    let (mut suw, mut svw, mut sw) = (0.0f64, 0.0f64, 0.0f64);
    for p in pts {
        let (u, v, w) = (f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        suu += u * u;
        suv += u * v;
        su += u;
        svv += v * v;
        sv += v;
        suw += u * w;
        svw += v * w;
        sw += w;
    }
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
