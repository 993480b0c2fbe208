//! `damwatch analyze REF CUR`: the cluster algorithm end to end on two files.
//!
//! In: two point-cloud files and the algorithm's options. Out: the frame, both epochs' fits and
//! the comparison ([`Analysis`]), printed as a table, CSV or JSON, and optionally the change-N
//! raster as PNG. The same per-field JSON ([`field_json`]) is used by `report`.

use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;

use serde_json::{Value, json};

use crate::cloud::ReadOptions;
use crate::cloud::spill::{Replay, replay_file};
use crate::cluster::c2c;
use rayon::prelude::*;

use crate::cluster::fit::{
    FieldPoints, collect_field_points, collect_field_points_noting, fit_epoch_located,
    fit_epoch_with_points,
};
use crate::cluster::frame::FrameOptions;
use crate::cluster::grid::{NamedRect, Rect};
use crate::cluster::locate::Locator;
use crate::cluster::{
    ClusterError, CompareParams, Comparison, EpochFit, FieldComparison, FieldDef, FieldFit,
    FitParams, Frame, Grid, Layout, Surface, build_frame, compare,
};

/// A field size given as `2` (square) or `2x3` (u × v), metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FieldSize(pub [f64; 2]);

/// Parses `A` (meaning `A×A`) or `AxB`: positive, finite metres. `what` starts the message for
/// a value that is not positive (e.g. "field size must be positive").
pub fn parse_positive_pair(s: &str, what: &str) -> Result<[f64; 2], String> {
    let parse = |t: &str| -> Result<f64, String> {
        let v: f64 = t
            .trim()
            .parse()
            .map_err(|_| format!("{t:?} is not a number of metres"))?;
        if v > 0.0 && v.is_finite() {
            Ok(v)
        } else {
            Err(format!("{what}, got {v}"))
        }
    };
    match s.split_once(['x', 'X', '×']) {
        Some((a, b)) => Ok([parse(a)?, parse(b)?]),
        None => {
            let v = parse(s)?;
            Ok([v, v])
        }
    }
}

impl std::str::FromStr for FieldSize {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        parse_positive_pair(s, "field size must be positive").map(FieldSize)
    }
}

/// A vector given as `X,Y,Z`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Vec3(pub [f64; 3]);

impl std::str::FromStr for Vec3 {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let parts: Vec<&str> = s.split(',').collect();
        if parts.len() != 3 {
            return Err(format!("expected X,Y,Z, got {s:?}"));
        }
        let mut v = [0.0f64; 3];
        for (k, p) in parts.iter().enumerate() {
            v[k] = p
                .trim()
                .parse()
                .map_err(|_| format!("{p:?} is not a number"))?;
            if !v[k].is_finite() {
                return Err(format!("{p:?} is not finite"));
            }
        }
        if v == [0.0; 3] {
            return Err("the vector must not be zero".into());
        }
        Ok(Vec3(v))
    }
}

/// A rectangle `U0,V0,U1,V1` in frame metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RectArg(pub Rect);

impl std::str::FromStr for RectArg {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let v: Vec<f64> = s
            .split(',')
            .map(|t| {
                t.trim()
                    .parse::<f64>()
                    .map_err(|_| format!("{t:?} is not a number"))
            })
            .collect::<Result<_, _>>()?;
        match v[..] {
            [u0, v0, u1, v1] if u1 > u0 && v1 > v0 && v.iter().all(|x| x.is_finite()) => {
                Ok(RectArg(Rect { u0, v0, u1, v1 }))
            }
            _ => Err(format!(
                "expected U0,V0,U1,V1 with U1 > U0 and V1 > V0, got {s:?}"
            )),
        }
    }
}

/// A named rectangle `NAME:U0,V0,U1,V1`.
#[derive(Debug, Clone, PartialEq)]
pub struct NamedArg(pub NamedRect);

impl std::str::FromStr for NamedArg {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (name, rect) = s
            .split_once(':')
            .ok_or_else(|| format!("expected NAME:U0,V0,U1,V1, got {s:?}"))?;
        let ok = !name.is_empty()
            && name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
        if !ok {
            return Err(format!("field name {name:?}: use letters, digits, _ and -"));
        }
        Ok(NamedArg(NamedRect {
            name: name.to_string(),
            rect: rect.parse::<RectArg>()?.0,
        }))
    }
}

/// Output format of `analyze` and `report`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum OutputFormat {
    /// One line per field, like the paper's Tables 4–6.
    Table,
    /// Comma-separated, one row per field, with a header.
    Csv,
    /// The frame and every field's full result.
    Json,
}

/// `damwatch analyze` options.
#[derive(Debug, Clone, clap::Args)]
pub struct AnalyzeArgs {
    /// Reference epoch (LAS, LAZ, E57, PTX, PTS, PLY or XYZ/CSV).
    pub reference: PathBuf,
    /// Current epoch.
    pub current: PathBuf,
    /// Field size in metres: `2` for 2 m squares, `2x3` for 2 m along u by 3 m up.
    #[arg(long, default_value = "2")]
    pub field_size: FieldSize,
    /// Surface type: `earth` adds the mean RMS to change N (vegetation), `concrete` does not.
    #[arg(long, value_enum, default_value = "concrete")]
    pub surface: SurfaceArg,
    /// RMS (metres) above which SOR runs on a field [default: 0.025 concrete, 0.10 earth].
    #[arg(long)]
    pub rms_max: Option<f64>,
    /// Minimum fill (points / expected points) for a field to be used.
    #[arg(long, default_value_t = 0.75)]
    pub min_fill: f64,
    /// Minimum share of a field's 4 × 4 sub-cells holding points.
    #[arg(long, default_value_t = 0.75)]
    pub min_coverage: f64,
    /// SOR neighbours.
    #[arg(long, default_value_t = 20)]
    pub sor_k: usize,
    /// SOR threshold in standard deviations.
    #[arg(long, default_value_t = 2.0)]
    pub sor_std: f64,
    /// Approximate outward normal `X,Y,Z` (world), e.g. `--outward=-0.2,0.9,0.1`.
    #[arg(long, allow_hyphen_values = true)]
    pub outward: Option<Vec3>,
    /// Drop points farther than this (metres) from the reference plane.
    #[arg(long)]
    pub max_offset: Option<f64>,
    /// A named field analysed alongside the grid: `NAME:U0,V0,U1,V1` (metres in the structure
    /// frame, from its origin at the minimum u, v of the reference). Repeatable.
    #[arg(long = "field", value_name = "NAME:U0,V0,U1,V1")]
    pub named: Vec<NamedArg>,
    /// Remove the points of a rectangle `U0,V0,U1,V1` (frame metres) before any step: windows,
    /// cornices, a stair. Repeatable.
    #[arg(long = "exclude", value_name = "U0,V0,U1,V1")]
    pub exclude: Vec<RectArg>,
    /// Analyse only the named fields, not the grid.
    #[arg(long)]
    pub no_grid: bool,
    /// Turn off residual clipping: the paper's exact procedure.
    #[arg(long)]
    pub no_robust: bool,
    /// Most points held in memory at once (12 bytes each): a larger epoch is fitted in groups
    /// of fields, reading the file once to count and once more per group. Results do not change.
    #[arg(long, default_value_t = crate::cluster::fit::DEFAULT_MAX_POINTS_IN_MEMORY,
          value_parser = clap::value_parser!(u64).range(1..))]
    pub max_points_in_memory: u64,
    /// Registration error between the epochs, angular, gon (1σ).
    #[arg(long, default_value_t = 0.0)]
    pub registration_gon: f64,
    /// Registration error between the epochs, linear, metres (1σ).
    #[arg(long, default_value_t = 0.0)]
    pub registration_m: f64,
    /// Output format.
    #[arg(long, value_enum, default_value = "table")]
    pub format: OutputFormat,
    /// Also draw change N over the grid as a colour raster PNG.
    #[arg(long)]
    pub raster: Option<PathBuf>,
    /// ASCII input: zero-based columns of x, y, z, e.g. `1,2,3`.
    #[arg(long, value_delimiter = ',', num_args = 3)]
    pub columns: Option<Vec<usize>>,
}

/// Surface type on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SurfaceArg {
    /// Concrete or masonry.
    Concrete,
    /// Earth, vegetated.
    Earth,
}

impl From<SurfaceArg> for Surface {
    fn from(s: SurfaceArg) -> Self {
        match s {
            SurfaceArg::Concrete => Surface::Concrete,
            SurfaceArg::Earth => Surface::Earth,
        }
    }
}

/// Everything the algorithm needs besides the points.
#[derive(Debug, Clone)]
pub struct AnalysisOptions {
    /// Frame options (outward, crop, origin).
    pub frame: FrameOptions,
    /// Field layout.
    pub layout: Layout,
    /// Steps 2–4.
    pub fit: FitParams,
    /// Steps 6–8.
    pub compare: CompareParams,
    /// Run C2C on fields whose change is significant.
    pub c2c: bool,
}

impl AnalyzeArgs {
    /// The algorithm options these arguments describe.
    pub fn options(&self) -> AnalysisOptions {
        let surface: Surface = self.surface.into();
        let rms_max = self.rms_max.unwrap_or(match surface {
            Surface::Concrete => 0.025,
            Surface::Earth => 0.10,
        });
        let mut layout = Layout::square(1.0);
        layout.field_size = self.field_size.0;
        layout.max_offset = self.max_offset;
        layout.grid = !self.no_grid;
        layout.named = self.named.iter().map(|n| n.0.clone()).collect();
        layout.exclusions = self.exclude.iter().map(|r| r.0).collect();
        AnalysisOptions {
            frame: FrameOptions {
                outward: self.outward.map(|v| v.0),
                max_offset: self.max_offset,
                origin: None,
            },
            layout,
            fit: FitParams {
                min_fill: self.min_fill,
                min_coverage: self.min_coverage,
                rms_max,
                sor_k: self.sor_k,
                sor_std: self.sor_std,
                clip_rounds: if self.no_robust {
                    0
                } else {
                    FitParams::default().clip_rounds
                },
                max_points_in_memory: self.max_points_in_memory,
                ..FitParams::default()
            },
            compare: CompareParams {
                surface,
                registration_angular_gon: self.registration_gon,
                registration_linear_m: self.registration_m,
                ..CompareParams::default()
            },
            c2c: true,
        }
    }

    /// How to read the input files.
    pub fn read_options(&self) -> ReadOptions {
        ReadOptions {
            xyz_columns: self
                .columns
                .as_ref()
                .and_then(|c| <[usize; 3]>::try_from(c.as_slice()).ok()),
        }
    }
}

/// The result of analysing one epoch pair.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Analysis {
    /// The frame fixed from the reference.
    pub frame: Frame,
    /// The grid.
    pub grid: Grid,
    /// Reference fit.
    pub reference: EpochFit,
    /// Current fit.
    pub current: EpochFit,
    /// Current versus reference.
    pub comparison: Comparison,
}

/// The changed fields' current points.
enum Wanted<'a> {
    /// Read again for C2C, group by group.
    Read(&'a dyn Replay),
    /// The fit's points: all of them (most fields changed), or only the changed fields' (see
    /// [`FieldPoints::keep_only`]); field `i` is field `i` of the grid either way.
    Kept(FieldPoints),
}

/// The current epoch's points for C2C: already in memory, or to be read again.
pub enum CurrentPoints<'a> {
    /// Kept from the fit, with the epoch to read them from again when holding them would take
    /// C2C over its memory limit (see [`c2c_plan`]).
    Kept(FieldPoints, &'a dyn Replay),
    /// Read again from the epoch.
    Read(&'a dyn Replay),
}

/// What bounds the memory of [`detail_changed_fields`]: the fits of both epochs (their
/// per-field point counts) and the most points C2C holds at a time.
pub struct C2cBudget<'a> {
    /// The reference epoch's fit (its per-field counts are what reading its fields takes).
    pub reference: &'a EpochFit,
    /// The current epoch's fit.
    pub current: &'a EpochFit,
    /// Points C2C holds at a time, at most (the fit's `max_points_in_memory`): the current
    /// epoch's it keeps plus one group of fields read again. A single field over it is still
    /// read whole.
    pub limit: u64,
}

/// Where C2C takes the current epoch's points from (see [`c2c_plan`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum C2cSource {
    /// All the fit's points stay and each changed field is gathered from them.
    Kept,
    /// Only the changed fields' points are kept, the rest of the fit's points freed (points in
    /// the one-pass placement's blocks are moved within them; points of a fit in groups are
    /// copied out, which holds both for a moment: the plan counts that peak either way).
    Copied,
    /// The fit's points are freed; each group of fields is read again from both epochs.
    Read,
}

/// How C2C runs within `limit` points: where the current points come from, the groups of
/// `wanted` fields (in order) read together, and how many current points stay held throughout.
///
/// `n_fields`: fields in the grid; `reference`, `current`: points per field of each epoch's
/// fit; `kept`: the points the fit kept in memory (`None` when it fitted in groups and kept
/// none).
///
/// Keeping the fit's points saves reading the current epoch again, but what is kept leaves
/// less room for the groups of reference points. So the plan with fewer readings of a file
/// wins: the kept points (or the changed fields copied out of them) with the reference read in
/// groups that fit the rest of the limit, or both epochs read again in groups that fit the
/// whole limit. Copying out holds the copies and the fit's points together for a moment, so
/// that too must fit. In every plan, what is held plus one group stays within `limit`, except
/// a group of a single field whose own points exceed it (read whole).
pub fn c2c_plan(
    n_fields: usize,
    wanted: &[usize],
    reference: impl Fn(usize) -> u64,
    current: impl Fn(usize) -> u64,
    kept: Option<u64>,
    limit: u64,
) -> (C2cSource, Vec<&[usize]>, u64) {
    let read = c2c_groups(wanted, |i| reference(i) + current(i), limit);
    let keep = match kept {
        None => None,
        // Most fields changed: gathering from the kept points avoids a second copy of them.
        Some(k) if 2 * wanted.len() > n_fields => Some((C2cSource::Kept, k, k)),
        Some(k) => {
            let copied: u64 = wanted.iter().map(|&i| current(i)).sum();
            Some((C2cSource::Copied, copied, k.saturating_add(copied)))
        }
    };
    if let Some((source, held, peak)) = keep
        && peak <= limit
    {
        let room = limit - held;
        // Every field's reference points must fit the room left (a field over it would be
        // read whole on top of what is held).
        if wanted.iter().all(|&i| reference(i) <= room) {
            let groups = c2c_groups(wanted, &reference, room);
            // One reading of the reference per group, against two readings per group.
            if groups.len() <= 2 * read.len() {
                return (source, groups, held);
            }
        }
    }
    (C2cSource::Read, read, 0)
}

/// Splits `wanted` (in order) into runs whose `points` sum to at most `limit` each; a field over
/// the limit is a run of its own.
pub fn c2c_groups(wanted: &[usize], points: impl Fn(usize) -> u64, limit: u64) -> Vec<&[usize]> {
    let mut out = Vec::new();
    let (mut start, mut sum) = (0usize, 0u64);
    for (k, &i) in wanted.iter().enumerate() {
        let n = points(i);
        if k > start && sum.saturating_add(n) > limit {
            out.push(&wanted[start..k]);
            (start, sum) = (k, 0);
        }
        sum = sum.saturating_add(n);
    }
    if start < wanted.len() {
        out.push(&wanted[start..]);
    }
    out
}

/// Runs C2C for the fields of `comparison` selected by `changed`, reading the reference points
/// of those fields again: in groups of fields that keep what C2C holds within `budget.limit`
/// ([`c2c_plan`]), one reading of the reference per group (usually one; more when most fields
/// of a large epoch changed).
///
/// With the reference fit's [`EpochFit::locator`], each reading covers only the stretches of the
/// file that hold the group's fields. Without one, the first reading (which reads the whole
/// file) notes one, the later groups use it, and it is returned: a caller that checks the
/// reference's file has not changed can give it to the next epoch's C2C (the daemon does).
pub fn detail_changed_fields(
    reference: &dyn Replay,
    current: CurrentPoints<'_>,
    frame: &Frame,
    grid: &Grid,
    comparison: &mut Comparison,
    budget: &C2cBudget<'_>,
    changed: impl Fn(&FieldComparison) -> bool,
) -> Result<Option<Arc<Locator>>, ClusterError> {
    let wanted: Vec<usize> = comparison
        .fields
        .iter()
        .enumerate()
        .filter(|(_, f)| f.status.usable() && changed(f))
        .map(|(i, _)| i)
        .collect();
    if wanted.is_empty() {
        return Ok(None);
    }
    let t = std::time::Instant::now();
    let count = |fit: &EpochFit, i: usize| fit.fields.get(i).map_or(0, |f| f.points);
    let kept = match &current {
        CurrentPoints::Kept(..) => Some(budget.current.fields.iter().map(|f| f.points).sum()),
        CurrentPoints::Read(_) => None,
    };
    let (source, groups, held) = c2c_plan(
        comparison.fields.len(),
        &wanted,
        |i| count(budget.reference, i),
        |i| count(budget.current, i),
        kept,
        budget.limit,
    );
    // The kept current points: with a few fields changed, only theirs are kept and the rest
    // freed before the reference is read (so the two epochs are not both in memory); with most
    // changed, all are kept. Points read for C2C stay in their blocks, and each field is
    // gathered only while its C2C runs.
    let cur = match (current, source) {
        (CurrentPoints::Kept(p, _), C2cSource::Kept) => Wanted::Kept(p),
        (CurrentPoints::Kept(mut p, _), C2cSource::Copied) => {
            p.keep_only(&wanted);
            Wanted::Kept(p)
        }
        (CurrentPoints::Kept(_, r) | CurrentPoints::Read(r), _) => Wanted::Read(r),
    };
    let n_groups = groups.len();
    let located = |fit: &EpochFit| fit.locator.0.clone();
    let mut ref_index = located(budget.reference);
    let mut noted = None;
    for group in groups {
        let t_group = std::time::Instant::now();
        let rp = match &ref_index {
            Some(index) => collect_field_points(reference, frame, grid, group, Some(index))?,
            None => {
                let (rp, index) = collect_field_points_noting(reference, frame, grid, group)?;
                ref_index = index.map(Arc::new);
                noted.clone_from(&ref_index);
                rp
            }
        };
        let cp = match &cur {
            Wanted::Read(r) => Some(collect_field_points(
                *r,
                frame,
                grid,
                group,
                located(budget.current).as_deref(),
            )?),
            _ => None,
        };
        let t_read = t_group.elapsed();
        let fields = &comparison.fields;
        let results: Vec<_> = group
            .par_iter()
            .enumerate()
            .map(|(j, &i)| {
                let c = match (&cur, &cp) {
                    (Wanted::Kept(p), _) => std::borrow::Cow::Owned(p.field(i)),
                    (Wanted::Read(_), Some(cp)) => std::borrow::Cow::Owned(cp.field(j)),
                    (Wanted::Read(_), None) => std::borrow::Cow::Owned(Vec::new()),
                };
                c2c::c2c(&rp.field(j), &c, fields[i].change_n_m)
            })
            .collect();
        tracing::debug!(
            fields = group.len(),
            read_s = t_read.as_secs_f64(),
            c2c_s = (t_group.elapsed() - t_read).as_secs_f64(),
            "C2C group"
        );
        for (&i, r) in group.iter().zip(results) {
            comparison.fields[i].c2c = r;
        }
    }
    tracing::debug!(
        fields = wanted.len(),
        groups = n_groups,
        source = ?source,
        held_points = held,
        s = t.elapsed().as_secs_f64(),
        "C2C timing"
    );
    Ok(noted)
}

/// The cluster algorithm on two epochs.
pub fn analyze(
    reference: &dyn Replay,
    current: &dyn Replay,
    opts: &AnalysisOptions,
) -> Result<Analysis, ClusterError> {
    let t0 = std::time::Instant::now();
    let frame = build_frame(reference, &opts.frame)?;
    let grid = Grid::new(&frame, &opts.layout)?;
    let t = std::time::Instant::now();
    // The reference's fit notes where its fields lie: C2C reads only the changed ones again.
    let ref_fit = fit_epoch_located(reference, &frame, &grid, &opts.fit, None)?;
    let t_ref = t.elapsed();
    // The current epoch's points stay in memory (12 bytes a point) for C2C, unless it was fitted
    // in groups of fields; the reference's are freed first, so at most one epoch is held.
    let (cur_fit, cur_points) = fit_epoch_with_points(
        current,
        &frame,
        &grid,
        &opts.fit,
        Some(ref_fit.density_per_m2),
    )?;
    let t_cur = t.elapsed();
    let mut comparison = compare(&ref_fit, &cur_fit, &opts.compare);
    if opts.c2c {
        detail_changed_fields(
            reference,
            match cur_points {
                Some(kept) => CurrentPoints::Kept(kept, current),
                None => CurrentPoints::Read(current),
            },
            &frame,
            &grid,
            &mut comparison,
            &C2cBudget {
                reference: &ref_fit,
                current: &cur_fit,
                limit: opts.fit.max_points_in_memory,
            },
            |f| f.significant,
        )?;
    }
    tracing::debug!(
        frame_s = (t - t0).as_secs_f64(),
        reference_fit_s = t_ref.as_secs_f64(),
        current_fit_s = (t_cur - t_ref).as_secs_f64(),
        compare_c2c_s = (t.elapsed() - t_cur).as_secs_f64(),
        "analysis timing"
    );
    Ok(Analysis {
        frame,
        grid,
        reference: ref_fit,
        current: cur_fit,
        comparison,
    })
}

fn fit_json(f: &FieldFit) -> Value {
    json!({
        "status": f.status,
        "reason": f.reason,
        "points": f.points,
        "points_after_sor": f.points_after_sor,
        "points_clipped": f.points_clipped,
        "points_used": f.points_used,
        "fill": f.fill,
        "coverage": f.coverage,
        "centroid": f.centroid,
        "normal": f.normal,
        "rms_m": f.rms_m,
    })
}

/// The per-field JSON object shared by `analyze --format json` and `report`.
pub fn field_json(def: &FieldDef, r: &FieldFit, c: &FieldFit, cmp: &FieldComparison) -> Value {
    json!({
        "id": def.id,
        "row": def.row,
        "col": def.col,
        "status": cmp.status,
        "reason": cmp.reason,
        "reference": fit_json(r),
        "current": fit_json(c),
        "angle_gon": cmp.angle_gon,
        "tilt_u_gon": cmp.tilt_u_gon,
        "tilt_v_gon": cmp.tilt_v_gon,
        "centroid_distance_m": cmp.centroid_distance_m,
        "offset_m": cmp.offset_m,
        "change_n_m": cmp.change_n_m,
        "diagonal_m": cmp.diagonal_m,
        "sigma_tilt_u_gon": cmp.sigma_tilt_u_gon,
        "sigma_tilt_v_gon": cmp.sigma_tilt_v_gon,
        "sigma_offset_m": cmp.sigma_offset_m,
        "lod95_change_n_m": cmp.lod95_change_n_m,
        "chi2": cmp.chi2,
        "significant": cmp.significant,
        "c2c_pct_within_change": cmp.c2c.as_ref().map(|c| c.pct_within_change),
        "c2c_histogram": cmp.c2c.as_ref().map(|c| json!({
            "edges_m": c.edges_m, "counts": c.counts, "median_m": c.median_m, "points": c.points,
        })),
    })
}

impl Analysis {
    /// The whole result as JSON: frame, grid summary and fields.
    pub fn to_json(&self) -> Value {
        let mut v = self.head_json();
        v["fields"] = Value::Array(
            (0..self.grid.fields.len())
                .map(|i| self.field_json(i))
                .collect(),
        );
        v
    }

    /// Writes [`Analysis::to_json`], pretty-printed, without building it whole: one field's
    /// value at a time (a large grid's JSON tree would otherwise be the largest thing in memory
    /// after the fits are freed).
    pub fn write_json(&self, out: &mut dyn Write) -> serde_json::Result<()> {
        serde_json::to_writer_pretty(out, &JsonOut(self))
    }

    fn field_json(&self, i: usize) -> Value {
        field_json(
            &self.grid.fields[i],
            &self.reference.fields[i],
            &self.current.fields[i],
            &self.comparison.fields[i],
        )
    }

    /// Everything of [`Analysis::to_json`] but the fields.
    fn head_json(&self) -> Value {
        json!({
            "frame": self.frame,
            "grid": {
                "field_size_m": self.grid.field_size,
                "rows": self.grid.rows(),
                "cols": self.grid.cols(),
                "u_edges_m": self.grid.u_edges,
                "v_edges_m": self.grid.v_edges,
            },
            "density_per_m2": self.reference.density_per_m2,
            "points": { "reference": self.reference.points_read, "current": self.current.points_read },
            "compare": self.comparison.params,
            "fit": self.reference.params,
        })
    }
}

/// [`Analysis::write_json`]'s value: the head's keys and `fields`, in the order of a JSON map
/// (sorted), the fields made one at a time.
struct JsonOut<'a>(&'a Analysis);

impl serde::Serialize for JsonOut<'_> {
    fn serialize<S: serde::Serializer>(&self, ser: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        let Value::Object(head) = self.0.head_json() else {
            return Err(serde::ser::Error::custom(
                "the analysis head is not a JSON object",
            ));
        };
        let mut map = ser.serialize_map(Some(head.len() + 1))?;
        let mut fields_written = false;
        for (k, v) in &head {
            if !fields_written && k.as_str() > "fields" {
                map.serialize_entry("fields", &JsonFields(self.0))?;
                fields_written = true;
            }
            map.serialize_entry(k, v)?;
        }
        if !fields_written {
            map.serialize_entry("fields", &JsonFields(self.0))?;
        }
        map.end()
    }
}

struct JsonFields<'a>(&'a Analysis);

impl serde::Serialize for JsonFields<'_> {
    fn serialize<S: serde::Serializer>(&self, ser: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeSeq;
        let n = self.0.grid.fields.len();
        let mut seq = ser.serialize_seq(Some(n))?;
        for i in 0..n {
            seq.serialize_element(&self.0.field_json(i))?;
        }
        seq.end()
    }
}

fn opt(v: f64, scale: f64, prec: usize) -> String {
    if v.is_finite() {
        format!("{:.*}", prec, v * scale)
    } else {
        "-".into()
    }
}

/// Writes the per-field table.
pub fn write_table(out: &mut dyn Write, a: &Analysis) -> std::io::Result<()> {
    writeln!(
        out,
        "{:<12} {:<9} {:>7} {:>7} {:>6} {:>6} {:>9} {:>7} {:>8} {:>8} {:>8} {:>8} {:>7} {:>4} {:>6}",
        "field",
        "status",
        "n_ref",
        "n_cur",
        "rms1",
        "rms2",
        "angle[g]",
        "s[m]",
        "chgN[m]",
        "off[m]",
        "tu[g]",
        "tv[g]",
        "LoD[m]",
        "sig",
        "c2c%"
    )?;
    for (i, d) in a.grid.fields.iter().enumerate() {
        let (r, c, m) = (
            &a.reference.fields[i],
            &a.current.fields[i],
            &a.comparison.fields[i],
        );
        writeln!(
            out,
            "{:<12} {:<9} {:>7} {:>7} {:>6} {:>6} {:>9} {:>7} {:>8} {:>8} {:>8} {:>8} {:>7} {:>4} {:>6}{}",
            d.id,
            m.status.name(),
            r.points,
            c.points,
            opt(r.rms_m, 1.0, 3),
            opt(c.rms_m, 1.0, 3),
            opt(m.angle_gon, 1.0, 5),
            opt(m.centroid_distance_m, 1.0, 3),
            opt(m.change_n_m, 1.0, 3),
            opt(m.offset_m, 1.0, 4),
            opt(m.tilt_u_gon, 1.0, 4),
            opt(m.tilt_v_gon, 1.0, 4),
            opt(m.lod95_change_n_m, 1.0, 4),
            if m.significant { "yes" } else { "" },
            m.c2c
                .as_ref()
                .map(|c| format!("{:.1}", c.pct_within_change))
                .unwrap_or_default(),
            if m.reason.is_empty() {
                String::new()
            } else {
                format!("  {}", m.reason)
            },
        )?;
    }
    Ok(())
}

/// Writes the per-field CSV.
pub fn write_csv(out: &mut dyn Write, a: &Analysis) -> std::io::Result<()> {
    writeln!(
        out,
        "id,row,col,status,points_ref,points_cur,rms_ref_m,rms_cur_m,angle_gon,tilt_u_gon,tilt_v_gon,centroid_distance_m,offset_m,change_n_m,lod95_change_n_m,chi2,significant,c2c_pct_within_change,reason"
    )?;
    let num = |v: f64| {
        if v.is_finite() {
            format!("{v:.9}")
        } else {
            String::new()
        }
    };
    for (i, d) in a.grid.fields.iter().enumerate() {
        let (r, c, m) = (
            &a.reference.fields[i],
            &a.current.fields[i],
            &a.comparison.fields[i],
        );
        writeln!(
            out,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},\"{}\"",
            d.id,
            d.row.map(|x| x.to_string()).unwrap_or_default(),
            d.col.map(|x| x.to_string()).unwrap_or_default(),
            m.status.name(),
            r.points,
            c.points,
            num(r.rms_m),
            num(c.rms_m),
            num(m.angle_gon),
            num(m.tilt_u_gon),
            num(m.tilt_v_gon),
            num(m.centroid_distance_m),
            num(m.offset_m),
            num(m.change_n_m),
            num(m.lod95_change_n_m),
            num(m.chi2),
            m.significant,
            m.c2c
                .as_ref()
                .map(|c| format!("{:.3}", c.pct_within_change))
                .unwrap_or_default(),
            m.reason.replace('"', "'"),
        )?;
    }
    Ok(())
}

/// Runs `damwatch analyze`.
pub fn run(args: &AnalyzeArgs) -> anyhow::Result<()> {
    let opts = args.options();
    let ro = args.read_options();
    let reference = replay_file(&args.reference, &ro)?;
    let current = replay_file(&args.current, &ro)?;
    let a = analyze(reference.as_ref(), current.as_ref(), &opts)?;
    // Buffered: stdout alone flushes at every line, a system call per line of JSON.
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::with_capacity(1 << 16, stdout.lock());
    match args.format {
        OutputFormat::Table => write_table(&mut out, &a)?,
        OutputFormat::Csv => write_csv(&mut out, &a)?,
        OutputFormat::Json => {
            a.write_json(&mut out)?;
            writeln!(out)?;
        }
    }
    out.flush()?;
    if let Some(path) = &args.raster {
        let title = format!(
            "change N: {} vs {}",
            args.current
                .file_name()
                .unwrap_or_default()
                .to_string_lossy(),
            args.reference
                .file_name()
                .unwrap_or_default()
                .to_string_lossy()
        );
        let png = crate::render::change_n_raster(&a.grid, &a.comparison, &title)?;
        std::fs::write(path, png)
            .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", path.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::{C2cSource, c2c_groups, c2c_plan};
    use proptest::prelude::*;

    #[test]
    fn c2c_groups_keep_each_under_the_limit_and_every_field_once_in_order() {
        let wanted = [3usize, 5, 7, 8, 9, 12];
        let points = |i: usize| if i == 8 { 250 } else { 40 };
        let groups = c2c_groups(&wanted, points, 100);
        // 40 + 40 fit, a third would not; field 8 (250) is over the limit and alone.
        let want: Vec<&[usize]> = vec![&[3, 5], &[7], &[8], &[9, 12]];
        assert_eq!(groups, want);
        assert_eq!(groups.concat(), wanted);
        // A limit no group reaches: one group; nothing wanted: none.
        assert_eq!(c2c_groups(&wanted, points, u64::MAX), vec![&wanted[..]]);
        assert!(c2c_groups(&[], points, 100).is_empty());
    }

    #[test]
    fn c2c_plan_keeps_the_fit_points_while_they_leave_room_and_reads_again_otherwise() {
        // 10 fields of 100 points in each epoch; the fit kept all 1 000 current points.
        let (r, c) = (|_: usize| 100u64, |_: usize| 100u64);
        let all: Vec<usize> = (0..10).collect();
        // Limit 5 000: the kept 1 000 leave 4 000, the whole reference in one group.
        let (src, groups, held) = c2c_plan(10, &all, r, c, Some(1_000), 5_000);
        assert_eq!((src, groups.len(), held), (C2cSource::Kept, 1, 1_000));
        // Limit 1 500: 500 left, two groups of five reference fields, against three groups of
        // ref + cur (six readings): keeping wins.
        let (src, groups, held) = c2c_plan(10, &all, r, c, Some(1_000), 1_500);
        assert_eq!((src, groups.len(), held), (C2cSource::Kept, 2, 1_000));
        // Limit 1 050: 50 left, less than one field: both epochs are read again, five fields a
        // group (1 000 points).
        let (src, groups, held) = c2c_plan(10, &all, r, c, Some(1_000), 1_050);
        assert_eq!((src, groups.len(), held), (C2cSource::Read, 2, 0));
        // Two fields changed: copied out (200 held; 1 200 for a moment).
        let two = [3usize, 7];
        let (src, groups, held) = c2c_plan(10, &two, r, c, Some(1_000), 1_500);
        assert_eq!((src, groups.len(), held), (C2cSource::Copied, 1, 200));
        // The copy and the fit's points together would be over the limit: read again.
        let (src, _, held) = c2c_plan(10, &two, r, c, Some(1_000), 1_150);
        assert_eq!((src, held), (C2cSource::Read, 0));
        // Nothing kept: read again.
        let (src, _, _) = c2c_plan(10, &two, r, c, None, u64::MAX);
        assert_eq!(src, C2cSource::Read);
    }

    proptest! {
        /// Whatever the counts and the limit: every wanted field is in exactly one group, in
        /// order, and what C2C holds (the kept or copied current points, plus one group's points
        /// read) stays within the limit, except a group of one field that exceeds it alone.
        #[test]
        fn c2c_plan_holds_at_most_the_limit(
            counts in proptest::collection::vec((0u64..5_000, 0u64..5_000), 1..40),
            pick in proptest::collection::vec(any::<bool>(), 40),
            fit_kept in any::<bool>(),
            limit in 1u64..60_000,
        ) {
            let n = counts.len();
            let wanted: Vec<usize> = (0..n).filter(|&i| pick[i]).collect();
            let r = |i: usize| counts[i].0;
            let c = |i: usize| counts[i].1;
            let total_current: u64 = (0..n).map(c).sum();
            // The fit keeps its points only when they are within the limit.
            let kept = (fit_kept && total_current <= limit).then_some(total_current);
            let (src, groups, held) = c2c_plan(n, &wanted, r, c, kept, limit);
            prop_assert_eq!(groups.concat(), wanted.clone());
            let copied: u64 = wanted.iter().map(|&i| c(i)).sum();
            match src {
                C2cSource::Kept => prop_assert_eq!(Some(held), kept),
                C2cSource::Copied => {
                    prop_assert_eq!(held, copied);
                    prop_assert!(kept.unwrap_or(u64::MAX).saturating_add(copied) <= limit);
                }
                C2cSource::Read => prop_assert_eq!(held, 0),
            }
            for g in &groups {
                let read: u64 = g
                    .iter()
                    .map(|&i| r(i) + if src == C2cSource::Read { c(i) } else { 0 })
                    .sum();
                prop_assert!(
                    held + read <= limit || (g.len() == 1 && held == 0),
                    "{src:?}: held {held} + group {read} over {limit}"
                );
            }
        }
    }
}
