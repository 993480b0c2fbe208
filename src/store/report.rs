//! Reading the store for people and tools: `report`, `trend` and `export`.
//!
//! In: a [`Store`] and what to show (structure, epoch, field, metric, format). Out: text on a
//! writer (table, CSV, JSON, GeoJSON) and, for `trend --plot`, a PNG. Every number printed comes
//! from a stored row; nothing is recomputed here except the world coordinates of field corners
//! (from the stored frame).

use std::collections::HashMap;
use std::io::Write;
use std::path::PathBuf;

use serde_json::{Value, json};

use crate::analyze::{Analysis, OutputFormat, field_json, write_csv, write_table};
use crate::cluster::{
    CompareParams, Comparison, EpochFit, FieldComparison, FieldDef, FieldFit, FieldStatus, Frame,
    Grid,
};
use crate::render::{PlotSeries, SenLine};

use super::results::{Against, comparisons_of, fit_of, parse_status, series};
use super::{
    EpochRow, Metric, Store, StoreError, StructureRow, epochs, parse_json, parse_ts, structures,
    trends, unnum,
};

/// Which epoch a report shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EpochSel {
    /// The latest accepted epoch by acquisition time.
    Latest,
    /// An epoch id.
    Id(i64),
}

impl std::str::FromStr for EpochSel {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "latest" {
            Ok(EpochSel::Latest)
        } else {
            s.parse()
                .map(EpochSel::Id)
                .map_err(|_| format!("{s:?} is neither an epoch id nor `latest`"))
        }
    }
}

/// `damwatch report` options.
#[derive(Debug, Clone, clap::Args)]
pub struct ReportArgs {
    /// Only this structure (default: every structure in the store).
    #[arg(long)]
    pub structure: Option<String>,
    /// The epoch: an id, or `latest` (by acquisition time).
    #[arg(long, default_value = "latest")]
    pub epoch: EpochSel,
    /// Output format. JSON: one object with `--structure`, else an array of them.
    #[arg(long, value_enum, default_value = "table")]
    pub format: OutputFormat,
}

/// `damwatch trend` options.
#[derive(Debug, Clone, clap::Args)]
pub struct TrendArgs {
    /// The structure.
    #[arg(long)]
    pub structure: String,
    /// Only this field (e.g. `002_005`).
    #[arg(long)]
    pub field: Option<String>,
    /// The metric: change_n, angle, offset, tilt_u or tilt_v.
    #[arg(long, default_value = "change_n")]
    pub metric: Metric,
    /// Output format.
    #[arg(long, value_enum, default_value = "table")]
    pub format: OutputFormat,
    /// Also draw the series and Sen lines as a PNG (the field given, else the 8 steepest).
    #[arg(long)]
    pub plot: Option<PathBuf>,
}

/// Export formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ExportFormat {
    /// One row per field result of every epoch.
    Csv,
    /// One polygon feature per field result, in the scan's world coordinates (x, y, z).
    Geojson,
}

/// `damwatch export` options.
#[derive(Debug, Clone, clap::Args)]
pub struct ExportArgs {
    /// The structure.
    #[arg(long)]
    pub structure: String,
    /// Output format.
    #[arg(long, value_enum, default_value = "csv")]
    pub format: ExportFormat,
}

/// Why a report cannot be made.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// The store failed.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// Writing the output failed.
    #[error("cannot write the output: {0}")]
    Io(#[from] std::io::Error),
    /// Nothing to show.
    #[error("{0}")]
    NotFound(String),
}

async fn structure(store: &Store, name: &str) -> Result<StructureRow, ReportError> {
    let mut c = store.conn().await?;
    structures::by_name(&mut c, name).await?.ok_or_else(|| {
        ReportError::NotFound(format!(
            "structure {name:?} has no data in {} (nothing ingested yet?)",
            store.path().display()
        ))
    })
}

fn frame_grid(s: &StructureRow) -> Result<(Frame, Grid), ReportError> {
    s.frame_grid()?.ok_or_else(|| {
        ReportError::NotFound(format!(
            "structure {} has no accepted reference epoch yet",
            s.name
        ))
    })
}

/// A placeholder comparison for an epoch that was not compared (the first reference itself).
fn not_compared(fit: &FieldFit, diagonal_m: f64, why: &str) -> FieldComparison {
    let status = if fit.status.usable() {
        fit.status
    } else {
        FieldStatus::Rejected
    };
    FieldComparison::empty(fit.id.clone(), status, why.to_string(), diagonal_m)
}

/// The comparison keys of [`field_json`], for the `previous` object.
fn comparison_json(other_epoch: i64, c: &FieldComparison) -> Value {
    json!({
        "epoch": other_epoch,
        "status": c.status,
        "reason": c.reason,
        "angle_gon": c.angle_gon,
        "tilt_u_gon": c.tilt_u_gon,
        "tilt_v_gon": c.tilt_v_gon,
        "centroid_distance_m": c.centroid_distance_m,
        "offset_m": c.offset_m,
        "change_n_m": c.change_n_m,
        "diagonal_m": c.diagonal_m,
        "sigma_tilt_u_gon": c.sigma_tilt_u_gon,
        "sigma_tilt_v_gon": c.sigma_tilt_v_gon,
        "sigma_offset_m": c.sigma_offset_m,
        "lod95_change_n_m": c.lod95_change_n_m,
        "chi2": c.chi2,
        "significant": c.significant,
    })
}

/// One structure's epoch, rebuilt from the store.
#[derive(Debug, Clone)]
pub struct EpochReport {
    /// The structure.
    pub structure: StructureRow,
    /// The epoch.
    pub epoch: EpochRow,
    /// Frame, grid, both fits and the comparison with the reference, as `analyze` has them.
    /// `None` when the epoch failed.
    pub analysis: Option<Analysis>,
    /// The comparison with the previous accepted epoch (its id and the fields).
    pub previous: Option<(i64, Vec<FieldComparison>)>,
}

fn stored_fit(frame: &Frame, grid: &Grid, e: &EpochRow, fields: Vec<FieldFit>) -> EpochFit {
    let fit = parse_json::<Value>("epoch parameters", &e.parameters_json)
        .ok()
        .and_then(|v| serde_json::from_value(v.get("fit")?.clone()).ok())
        .unwrap_or_default();
    EpochFit {
        frame: *frame,
        grid: grid.clone(),
        params: fit,
        density_per_m2: unnum(e.density_per_m2),
        points_read: e.point_count.map(super::uncount).unwrap_or(0),
        points_in_fields: e.points_in_fields.map(super::uncount).unwrap_or(0),
        fields,
        locator: Default::default(),
    }
}

/// Rebuilds one epoch's results.
pub async fn epoch_report(
    store: &Store,
    name: &str,
    sel: EpochSel,
) -> Result<EpochReport, ReportError> {
    let s = structure(store, name).await?;
    let mut c = store.conn().await?;
    let e = match sel {
        EpochSel::Latest => epochs::latest_accepted(&mut c, s.id).await?,
        EpochSel::Id(id) => epochs::by_id(&mut c, id)
            .await?
            .filter(|e| e.structure_id == s.id),
    }
    .ok_or_else(|| {
        ReportError::NotFound(match sel {
            EpochSel::Latest => format!("structure {name} has no accepted epoch"),
            EpochSel::Id(id) => format!("structure {name} has no epoch {id}"),
        })
    })?;
    if !e.accepted() {
        return Ok(EpochReport {
            structure: s,
            epoch: e,
            analysis: None,
            previous: None,
        });
    }
    let (frame, grid) = frame_grid(&s)?;
    let cur = fit_of(&mut c, e.id).await?;
    let params: CompareParams = parse_json::<Value>("epoch parameters", &e.parameters_json)
        .ok()
        .and_then(|v| serde_json::from_value(v.get("compare")?.clone()).ok())
        .unwrap_or_default();
    let (reference, comparison) = match e.reference_epoch_id {
        Some(r) => {
            let re = epochs::by_id(&mut c, r)
                .await?
                .ok_or_else(|| StoreError::Corrupt(format!("reference epoch {r} is missing")))?;
            let rf = fit_of(&mut c, r).await?;
            let cmp = comparisons_of(&mut c, e.id, Against::Reference, Some(r))
                .await?
                .iter()
                .map(|r| r.to_comparison())
                .collect::<Result<Vec<_>, _>>()?;
            (stored_fit(&frame, &grid, &re, rf), cmp)
        }
        None => {
            let cmp = cur
                .iter()
                .zip(&grid.fields)
                .map(|(f, d)| not_compared(f, d.rect.diagonal(), "the reference: not compared"))
                .collect();
            (stored_fit(&frame, &grid, &e, cur.clone()), cmp)
        }
    };
    let prev_rows = comparisons_of(&mut c, e.id, Against::Previous, None).await?;
    let previous = match prev_rows.first() {
        Some(r) => Some((
            r.other_epoch_id,
            prev_rows
                .iter()
                .map(|r| r.to_comparison())
                .collect::<Result<Vec<_>, _>>()?,
        )),
        None => None,
    };
    let n = grid.fields.len();
    if cur.len() != n || comparison.len() != n || reference.fields.len() != n {
        return Err(StoreError::Corrupt(format!(
            "epoch {} of {name}: {} results and {} comparisons for {n} fields",
            e.id,
            cur.len(),
            comparison.len()
        ))
        .into());
    }
    let current = stored_fit(&frame, &grid, &e, cur);
    Ok(EpochReport {
        structure: s,
        analysis: Some(Analysis {
            frame,
            grid,
            reference,
            current,
            comparison: Comparison {
                params,
                fields: comparison,
            },
        }),
        epoch: e,
        previous,
    })
}

fn epoch_json(e: &EpochRow, previous: Option<i64>) -> Value {
    json!({
        "id": e.id,
        "file": e.file_path,
        "sha256": e.sha256,
        "size_bytes": e.size_bytes,
        "points": e.point_count,
        "acquired_at": e.acquired_at,
        "acquired_at_source": e.acquired_at_source,
        "water_level_m": e.water_level_m,
        "temperature_c": e.temperature_c,
        "notes": e.notes,
        "status": e.status,
        "error": e.error,
        "reference_epoch": e.reference_epoch_id,
        "previous_epoch": previous,
        "damwatch_version": e.damwatch_version,
        "processed_at": e.processed_at,
    })
}

impl EpochReport {
    /// The report as JSON: structure, epoch, frame, grid and per-field objects with the keys of
    /// `analyze --format json` plus `previous` (the comparison with the previous epoch).
    pub fn to_json(&self) -> Value {
        let prev_id = self.previous.as_ref().map(|p| p.0);
        let Some(a) = &self.analysis else {
            return json!({
                "structure": self.structure.name,
                "epoch": epoch_json(&self.epoch, prev_id),
                "fields": [],
            });
        };
        let prev: HashMap<&str, &FieldComparison> = self
            .previous
            .iter()
            .flat_map(|(_, v)| v.iter().map(|c| (c.id.as_str(), c)))
            .collect();
        let fields: Vec<Value> = a
            .grid
            .fields
            .iter()
            .enumerate()
            .map(|(i, d)| {
                let mut v = field_json(
                    d,
                    &a.reference.fields[i],
                    &a.current.fields[i],
                    &a.comparison.fields[i],
                );
                if let Value::Object(m) = &mut v {
                    m.insert(
                        "previous".into(),
                        match (prev_id, prev.get(d.id.as_str())) {
                            (Some(p), Some(c)) => comparison_json(p, c),
                            _ => Value::Null,
                        },
                    );
                }
                v
            })
            .collect();
        json!({
            "structure": self.structure.name,
            "epoch": epoch_json(&self.epoch, prev_id),
            "frame": a.frame,
            "grid": {
                "field_size_m": a.grid.field_size,
                "rows": a.grid.rows(),
                "cols": a.grid.cols(),
                "u_edges_m": a.grid.u_edges,
                "v_edges_m": a.grid.v_edges,
            },
            "density_per_m2": a.reference.density_per_m2,
            "compare": a.comparison.params,
            "fields": fields,
        })
    }
}

fn csv_num(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.9}")
    } else {
        String::new()
    }
}

/// Writes `damwatch report`.
pub async fn report(
    store: &Store,
    args: &ReportArgs,
    out: &mut dyn Write,
) -> Result<(), ReportError> {
    let names: Vec<String> = match &args.structure {
        Some(n) => vec![n.clone()],
        None => {
            let mut c = store.conn().await?;
            structures::all(&mut c)
                .await?
                .into_iter()
                .map(|s| s.name)
                .collect()
        }
    };
    if names.is_empty() {
        return Err(ReportError::NotFound(format!(
            "{} holds no structure yet",
            store.path().display()
        )));
    }
    let mut reports = Vec::new();
    for n in &names {
        reports.push(epoch_report(store, n, args.epoch).await?);
    }
    match args.format {
        OutputFormat::Json => {
            let v = if args.structure.is_some() {
                reports.first().map(|r| r.to_json()).unwrap_or(Value::Null)
            } else {
                Value::Array(reports.iter().map(|r| r.to_json()).collect())
            };
            serde_json::to_writer_pretty(&mut *out, &v).map_err(std::io::Error::from)?;
            writeln!(out)?;
        }
        OutputFormat::Table => {
            for r in &reports {
                let e = &r.epoch;
                writeln!(
                    out,
                    "{}: epoch {} ({}), acquired {} (from {}), {} points, reference {}, previous {}",
                    r.structure.name,
                    e.id,
                    e.status,
                    e.acquired_at,
                    e.acquired_at_source,
                    e.point_count.unwrap_or(0),
                    e.reference_epoch_id
                        .map_or("itself".to_string(), |x| x.to_string()),
                    r.previous
                        .as_ref()
                        .map_or("none".to_string(), |p| p.0.to_string()),
                )?;
                if let Some(err) = &e.error {
                    writeln!(out, "  failed: {err}")?;
                }
                if let Some(a) = &r.analysis {
                    write_table(out, a)?;
                }
                writeln!(out)?;
            }
        }
        OutputFormat::Csv => {
            let mut header_done = false;
            for r in &reports {
                let Some(a) = &r.analysis else { continue };
                let mut buf = Vec::new();
                write_csv(&mut buf, a)?;
                let text = String::from_utf8_lossy(&buf);
                let prev: HashMap<&str, &FieldComparison> = r
                    .previous
                    .iter()
                    .flat_map(|(_, v)| v.iter().map(|c| (c.id.as_str(), c)))
                    .collect();
                for (k, line) in text.lines().enumerate() {
                    if k == 0 {
                        if !header_done {
                            writeln!(
                                out,
                                "structure,epoch,acquired_at,{line},previous_epoch,previous_change_n_m,previous_angle_gon,previous_offset_m,previous_significant"
                            )?;
                            header_done = true;
                        }
                        continue;
                    }
                    let id = a.grid.fields.get(k - 1).map(|d| d.id.as_str());
                    let p = id.and_then(|id| prev.get(id));
                    writeln!(
                        out,
                        "{},{},{},{line},{},{},{},{},{}",
                        r.structure.name,
                        r.epoch.id,
                        r.epoch.acquired_at,
                        r.previous
                            .as_ref()
                            .map(|p| p.0.to_string())
                            .unwrap_or_default(),
                        p.map(|c| csv_num(c.change_n_m)).unwrap_or_default(),
                        p.map(|c| csv_num(c.angle_gon)).unwrap_or_default(),
                        p.map(|c| csv_num(c.offset_m)).unwrap_or_default(),
                        p.map(|c| c.significant.to_string()).unwrap_or_default(),
                    )?;
                }
            }
        }
    }
    Ok(())
}

/// One field's trend as shown by `damwatch trend`.
#[derive(Debug, Clone)]
pub struct FieldTrend {
    /// Field id.
    pub id: String,
    /// The samples used: (epoch id, acquisition time, value), in time order.
    pub series: Vec<(i64, String, f64)>,
    /// The stored statistics (status `insufficient_data` and NaN when none is stored yet).
    pub stats: crate::trend::TrendStats,
    /// t = 0 of the intercepts.
    pub t0: Option<String>,
}

/// The trends of a structure for one metric, with their series, in grid order.
pub async fn field_trends(
    store: &Store,
    name: &str,
    metric: Metric,
    field: Option<&str>,
) -> Result<(StructureRow, i64, Vec<FieldTrend>), ReportError> {
    let s = structure(store, name).await?;
    let mut c = store.conn().await?;
    let (ref_id, out) = field_trends_of(&mut c, &s, metric, field.as_slice()).await?;
    Ok((s, ref_id, out))
}

/// [`field_trends`] of a structure row already read, on a given connection (the daemon reads
/// inside the transaction that is writing the epoch, so the series includes it), for the given
/// fields (every field when `fields` is empty; only those are read from the database).
pub async fn field_trends_of(
    c: &mut sqlx::SqliteConnection,
    s: &StructureRow,
    metric: Metric,
    fields: &[&str],
) -> Result<(i64, Vec<FieldTrend>), ReportError> {
    let name = &s.name;
    let (_, grid) = frame_grid(s)?;
    let ref_id = s
        .reference_epoch_id
        .ok_or_else(|| ReportError::NotFound(format!("structure {name} has no reference")))?;
    if let Some(f) = fields.iter().find(|f| grid.index_of(f).is_none()) {
        return Err(ReportError::NotFound(format!(
            "structure {name} has no field {f:?} (ids look like {})",
            grid.fields
                .first()
                .map(|d| d.id.as_str())
                .unwrap_or("000_000")
        )));
    }
    let wanted = (!fields.is_empty()).then_some(fields);
    let rows = series(c, s.id, ref_id, wanted).await?;
    let all: Vec<&str>;
    let ids = if fields.is_empty() {
        all = grid.fields.iter().map(|d| d.id.as_str()).collect();
        &all[..]
    } else {
        fields
    };
    let stats = trends::current(c, s.id, ref_id, metric, ids).await?;
    let stats: HashMap<&str, &trends::TrendRow> =
        stats.iter().map(|t| (t.field_id.as_str(), t)).collect();
    let mut by_field: HashMap<&str, Vec<(i64, String, f64)>> = HashMap::new();
    for r in &rows {
        let v = unnum(match metric {
            Metric::ChangeN => r.change_n_m,
            Metric::Angle => r.angle_gon,
            Metric::Offset => r.offset_m,
            Metric::TiltU => r.tilt_u_gon,
            Metric::TiltV => r.tilt_v_gon,
        });
        if parse_status(&r.status)?.usable() && v.is_finite() {
            by_field.entry(r.field_id.as_str()).or_default().push((
                r.epoch_id,
                r.acquired_at.clone(),
                v,
            ));
        }
    }
    let mut out = Vec::new();
    for d in grid
        .fields
        .iter()
        .filter(|d| fields.is_empty() || fields.contains(&d.id.as_str()))
    {
        let series = by_field.remove(d.id.as_str()).unwrap_or_default();
        let (st, t0) = match stats.get(d.id.as_str()) {
            Some(t) => (t.to_stats()?, Some(t.t0.clone())),
            None => (crate::trend::trend(&[], crate::trend::MIN_EPOCHS), None),
        };
        out.push(FieldTrend {
            id: d.id.clone(),
            series,
            stats: st,
            t0,
        });
    }
    Ok((ref_id, out))
}

fn fnum(v: f64, prec: usize) -> String {
    if v.is_finite() {
        format!("{v:.prec$}")
    } else {
        "-".into()
    }
}

/// Writes `damwatch trend` (without the plot).
pub fn write_trends(
    out: &mut dyn Write,
    structure: &str,
    reference: i64,
    metric: Metric,
    format: OutputFormat,
    trends: &[FieldTrend],
) -> Result<(), ReportError> {
    use crate::store::trends::status_name;
    match format {
        OutputFormat::Json => {
            let fields: Vec<Value> = trends
                .iter()
                .map(|t| {
                    let s = &t.stats;
                    json!({
                        "id": t.id,
                        "status": status_name(s.status),
                        "n": s.n,
                        "series": t.series.iter().map(|(e, at, v)| json!({"epoch": e, "acquired_at": at, "value": v})).collect::<Vec<_>>(),
                        "sen_slope_per_year": s.sen_slope_per_year,
                        "sen_ci_per_year": s.sen_ci_per_year,
                        "mk_s": s.mk_s,
                        "mk_var_s": s.mk_var_s,
                        "mk_z": s.mk_z,
                        "mk_p": s.mk_p,
                        "kendall_tau": s.kendall_tau,
                        "ols_slope_per_year": s.ols_slope_per_year,
                        "ols_se_per_year": s.ols_se_per_year,
                    })
                })
                .collect();
            let v = json!({
                "structure": structure,
                "metric": metric.name(),
                "unit": metric.unit(),
                "reference_epoch": reference,
                "fields": fields,
            });
            serde_json::to_writer_pretty(&mut *out, &v).map_err(std::io::Error::from)?;
            writeln!(out)?;
        }
        OutputFormat::Csv => {
            writeln!(
                out,
                "structure,metric,field,status,n,sen_slope_per_year,sen_ci_lo_per_year,sen_ci_hi_per_year,mk_s,mk_var_s,mk_z,mk_p,kendall_tau,ols_slope_per_year,ols_se_per_year"
            )?;
            for t in trends {
                let s = &t.stats;
                writeln!(
                    out,
                    "{structure},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
                    metric.name(),
                    t.id,
                    status_name(s.status),
                    s.n,
                    csv_num(s.sen_slope_per_year),
                    csv_num(s.sen_ci_per_year[0]),
                    csv_num(s.sen_ci_per_year[1]),
                    csv_num(s.mk_s),
                    csv_num(s.mk_var_s),
                    csv_num(s.mk_z),
                    csv_num(s.mk_p),
                    csv_num(s.kendall_tau),
                    csv_num(s.ols_slope_per_year),
                    csv_num(s.ols_se_per_year),
                )?;
            }
        }
        OutputFormat::Table => {
            let u = metric.unit();
            writeln!(
                out,
                "{structure}: trend of {} [{u}/year] over epochs compared with reference {reference}",
                metric.name()
            )?;
            writeln!(
                out,
                "{:<12} {:<17} {:>3} {:>11} {:>23} {:>8} {:>7} {:>11} {:>10}",
                "field", "status", "n", "sen", "sen 95% CI", "mk_p", "tau", "ols", "ols_se"
            )?;
            for t in trends {
                let s = &t.stats;
                writeln!(
                    out,
                    "{:<12} {:<17} {:>3} {:>11} {:>23} {:>8} {:>7} {:>11} {:>10}",
                    t.id,
                    status_name(s.status),
                    s.n,
                    fnum(s.sen_slope_per_year, 5),
                    format!(
                        "[{}, {}]",
                        fnum(s.sen_ci_per_year[0], 5),
                        fnum(s.sen_ci_per_year[1], 5)
                    ),
                    fnum(s.mk_p, 4),
                    fnum(s.kendall_tau, 3),
                    fnum(s.ols_slope_per_year, 5),
                    fnum(s.ols_se_per_year, 5),
                )?;
            }
        }
    }
    Ok(())
}

/// The series to plot: the chosen field, or the `max` fields with the steepest Sen slopes.
pub fn plot_series(trends: &[FieldTrend], max: usize) -> Vec<PlotSeries> {
    let mut pick: Vec<&FieldTrend> = trends.iter().filter(|t| !t.series.is_empty()).collect();
    pick.sort_by(|a, b| {
        let key = |t: &FieldTrend| {
            let s = t.stats.sen_slope_per_year.abs();
            if s.is_finite() { s } else { -1.0 }
        };
        key(b).total_cmp(&key(a))
    });
    pick.truncate(max);
    pick.into_iter()
        .map(|t| {
            let points = t
                .series
                .iter()
                .filter_map(|(_, at, v)| parse_ts(at).ok().map(|t| (t, *v)))
                .collect();
            let s = &t.stats;
            let sen = match (&t.t0, s.sen_slope_per_year.is_finite()) {
                (Some(t0), true) => parse_ts(t0).ok().map(|t0| SenLine {
                    t0,
                    value_at_t0: s.sen_intercept,
                    slope_per_year: s.sen_slope_per_year,
                    ci_per_year: s.sen_ci_per_year,
                }),
                _ => None,
            };
            PlotSeries {
                field: t.id.clone(),
                points,
                sen,
            }
        })
        .collect()
}

fn world_ring(frame: &Frame, d: &FieldDef) -> Value {
    let r = d.rect;
    let ring: Vec<[f64; 3]> = [
        [r.u0, r.v0],
        [r.u1, r.v0],
        [r.u1, r.v1],
        [r.u0, r.v1],
        [r.u0, r.v0],
    ]
    .iter()
    .map(|[u, v]| frame.to_world([*u, *v, 0.0]))
    .collect();
    json!([ring])
}

/// Writes `damwatch export`: every field result of every epoch of a structure, with its
/// comparison with the reference.
pub async fn export(
    store: &Store,
    args: &ExportArgs,
    out: &mut dyn Write,
) -> Result<(), ReportError> {
    let s = structure(store, &args.structure).await?;
    let (frame, grid) = frame_grid(&s)?;
    let mut c = store.conn().await?;
    // One epoch at a time, in acquisition order: over years of epochs the whole history would
    // not fit in memory (10 000 fields × 3 650 epochs is 36 million field results), so only
    // the current epoch's results and comparisons are held, and GeoJSON is written feature by
    // feature.
    let epochs = epochs::of_structure(&mut c, s.id).await?;
    let defs: HashMap<&str, &FieldDef> = grid.fields.iter().map(|d| (d.id.as_str(), d)).collect();
    match args.format {
        ExportFormat::Csv => writeln!(
            out,
            "structure,epoch,acquired_at,acquired_at_source,reference_epoch,field,row,col,status,reason,points,points_used,fill,coverage,centroid_x,centroid_y,centroid_z,normal_x,normal_y,normal_z,rms_m,compare_status,angle_gon,tilt_u_gon,tilt_v_gon,centroid_distance_m,offset_m,change_n_m,lod95_change_n_m,chi2,significant"
        )?,
        ExportFormat::Geojson => {
            // The keys in the order serde_json writes a map (sorted), as the whole document
            // would have them; RFC 7946 expects WGS 84, and these are the scans' own projected
            // coordinates, so it says so instead of pretending.
            write!(
                out,
                "{{\"coordinate_note\":\"x, y, z in the coordinate system of the scan files (metres), not WGS 84\",\"features\":["
            )?;
        }
    }
    let mut first_feature = true;
    for e in &epochs {
        let fits = fit_of(&mut c, e.id).await?;
        if fits.is_empty() {
            continue;
        }
        let mut cmp: HashMap<String, FieldComparison> = HashMap::new();
        if let Some(r) = e.reference_epoch_id {
            for row in comparisons_of(&mut c, e.id, Against::Reference, Some(r)).await? {
                cmp.insert(row.field_id.clone(), row.to_comparison()?);
            }
        }
        for f in &fits {
            let k = cmp.get(&f.id);
            match args.format {
                ExportFormat::Csv => {
                    let d = defs.get(f.id.as_str());
                    let cn = |g: fn(&FieldComparison) -> f64| {
                        k.map(|k| csv_num(g(k))).unwrap_or_default()
                    };
                    writeln!(
                        out,
                        "{},{},{},{},{},{},{},{},{},\"{}\",{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
                        s.name,
                        e.id,
                        e.acquired_at,
                        e.acquired_at_source,
                        e.reference_epoch_id
                            .map(|x| x.to_string())
                            .unwrap_or_default(),
                        f.id,
                        d.and_then(|d| d.row)
                            .map(|x| x.to_string())
                            .unwrap_or_default(),
                        d.and_then(|d| d.col)
                            .map(|x| x.to_string())
                            .unwrap_or_default(),
                        f.status.name(),
                        f.reason.replace('"', "'"),
                        f.points,
                        f.points_used,
                        csv_num(f.fill),
                        csv_num(f.coverage),
                        csv_num(f.centroid[0]),
                        csv_num(f.centroid[1]),
                        csv_num(f.centroid[2]),
                        csv_num(f.normal[0]),
                        csv_num(f.normal[1]),
                        csv_num(f.normal[2]),
                        csv_num(f.rms_m),
                        k.map(|k| k.status.name()).unwrap_or_default(),
                        cn(|k| k.angle_gon),
                        cn(|k| k.tilt_u_gon),
                        cn(|k| k.tilt_v_gon),
                        cn(|k| k.centroid_distance_m),
                        cn(|k| k.offset_m),
                        cn(|k| k.change_n_m),
                        cn(|k| k.lod95_change_n_m),
                        cn(|k| k.chi2),
                        k.map(|k| k.significant.to_string()).unwrap_or_default(),
                    )?;
                }
                ExportFormat::Geojson => {
                    let Some(d) = defs.get(f.id.as_str()) else {
                        continue;
                    };
                    let feature = json!({
                        "type": "Feature",
                        "geometry": { "type": "Polygon", "coordinates": world_ring(&frame, d) },
                        "properties": {
                            "structure": s.name,
                            "epoch": e.id,
                            "acquired_at": e.acquired_at,
                            "reference_epoch": e.reference_epoch_id,
                            "field": f.id,
                            "row": d.row,
                            "col": d.col,
                            "status": f.status,
                            "points": f.points,
                            "fill": f.fill,
                            "rms_m": f.rms_m,
                            "compare_status": k.map(|k| k.status),
                            "angle_gon": k.map(|k| k.angle_gon),
                            "tilt_u_gon": k.map(|k| k.tilt_u_gon),
                            "tilt_v_gon": k.map(|k| k.tilt_v_gon),
                            "offset_m": k.map(|k| k.offset_m),
                            "change_n_m": k.map(|k| k.change_n_m),
                            "lod95_change_n_m": k.map(|k| k.lod95_change_n_m),
                            "significant": k.map(|k| k.significant),
                        }
                    });
                    if !first_feature {
                        write!(out, ",")?;
                    }
                    first_feature = false;
                    serde_json::to_writer(&mut *out, &feature).map_err(std::io::Error::from)?;
                }
            }
        }
    }
    if args.format == ExportFormat::Geojson {
        write!(out, "],\"name\":")?;
        serde_json::to_writer(&mut *out, &s.name).map_err(std::io::Error::from)?;
        writeln!(out, ",\"type\":\"FeatureCollection\"}}")?;
    }
    Ok(())
}

/// Runs a future to completion on a small runtime (the CLI's commands are one-shot).
pub fn block_on<F: std::future::Future>(f: F) -> anyhow::Result<F::Output> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| anyhow::anyhow!("cannot start the async runtime: {e}"))?;
    Ok(rt.block_on(f))
}

/// Loads the configuration and opens its store. `create`: create the database if it does not
/// exist (ingest); otherwise a missing database is an error (the read-only commands).
pub async fn open_configured(
    config: &std::path::Path,
    create: bool,
) -> anyhow::Result<(crate::config::Config, Store)> {
    let cfg = crate::config::Config::load(config)?;
    let store = open_store(&cfg, create).await?;
    Ok((cfg, store))
}

/// Opens `cfg`'s database; with `create` false, refuses to create one.
pub async fn open_store(cfg: &crate::config::Config, create: bool) -> anyhow::Result<Store> {
    let db = &cfg.store.path;
    if !create && !db.is_file() {
        anyhow::bail!(
            "no database at {} (store.path in {}): nothing has been ingested yet",
            db.display(),
            cfg.source.display()
        );
    }
    if let Some(dir) = db.parent().filter(|d| !d.as_os_str().is_empty())
        && !dir.is_dir()
    {
        anyhow::bail!(
            "cannot create the database {}: the folder {} does not exist (store.path in {})",
            db.display(),
            dir.display(),
            cfg.source.display()
        );
    }
    Ok(Store::open(db).await?)
}

/// Runs `damwatch report`.
pub fn run_report(config: &std::path::Path, args: &ReportArgs) -> anyhow::Result<()> {
    block_on(async {
        let (_, store) = open_configured(config, false).await?;
        let stdout = std::io::stdout();
        let mut out = stdout.lock();
        report(&store, args, &mut out).await?;
        store.close().await;
        Ok(())
    })?
}

/// Runs `damwatch trend`.
pub fn run_trend(config: &std::path::Path, args: &TrendArgs) -> anyhow::Result<()> {
    block_on(async {
        let (_, store) = open_configured(config, false).await?;
        let (s, reference, trends) =
            field_trends(&store, &args.structure, args.metric, args.field.as_deref()).await?;
        store.close().await;
        // The plot first: output cut short by its reader (`| head`) does not lose it.
        if let Some(path) = &args.plot {
            let series = plot_series(&trends, 8);
            let title = format!("{}: {}", s.name, args.metric.name());
            let unit = format!("{} [{}]", args.metric.name(), args.metric.unit());
            let png = crate::render::trend_plot(&series, &title, &unit).map_err(|e| {
                anyhow::anyhow!("cannot draw the trend plot {}: {e}", path.display())
            })?;
            std::fs::write(path, png)
                .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", path.display()))?;
        }
        let stdout = std::io::stdout();
        let mut out = stdout.lock();
        write_trends(
            &mut out,
            &s.name,
            reference,
            args.metric,
            args.format,
            &trends,
        )?;
        Ok(())
    })?
}

/// Runs `damwatch export`.
pub fn run_export(config: &std::path::Path, args: &ExportArgs) -> anyhow::Result<()> {
    block_on(async {
        let (_, store) = open_configured(config, false).await?;
        let stdout = std::io::stdout();
        let mut out = stdout.lock();
        export(&store, args, &mut out).await?;
        store.close().await;
        Ok(())
    })?
}
