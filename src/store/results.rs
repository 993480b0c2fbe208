//! Per-field results and comparisons.
//!
//! In: an epoch's [`FieldFit`]s and the [`FieldComparison`]s computed against the reference and
//! against the previous epoch. Out: the same values read back exactly (f64 round-trips through
//! SQLite's 8-byte REAL; NaN is stored as NULL and read back as NaN), so a stored epoch can be
//! compared again without its file, and the time series the trends are computed from.

use futures_util::TryStreamExt;
use sqlx::{QueryBuilder, Row, Sqlite, SqliteConnection};

use crate::cluster::c2c::C2c;
use crate::cluster::{FieldComparison, FieldFit, FieldStatus, OlsPlane};

use std::collections::{BTreeMap, HashMap, HashSet};
use std::sync::Arc;

use super::memo::{Series, SeriesEpoch, SeriesValue};
use super::{
    SqlContext, StoreError, StoreTx, count, num, parse_json, rows_per_statement, uncount, unnum,
};

/// Parses a stored field status.
pub fn parse_status(s: &str) -> Result<FieldStatus, StoreError> {
    Ok(match s {
        "ok" => FieldStatus::Ok,
        "high_rms" => FieldStatus::HighRms,
        "rejected" => FieldStatus::Rejected,
        "no_data" => FieldStatus::NoData,
        "error" => FieldStatus::Error,
        other => {
            return Err(StoreError::Corrupt(format!(
                "unknown field status {other:?}"
            )));
        }
    })
}

/// Which epoch a comparison is against.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Against {
    /// The structure's reference.
    Reference,
    /// The previous accepted epoch by acquisition time.
    Previous,
}

impl Against {
    /// The stored name.
    pub fn name(self) -> &'static str {
        match self {
            Against::Reference => "reference",
            Against::Previous => "previous",
        }
    }
}

crate::store::from_row! {
    /// One row of `field_results`.
    #[derive(Debug, Clone, PartialEq)]
    pub struct FieldResultRow {
        /// Row id.
        pub id: i64,
        /// The epoch.
        pub epoch_id: i64,
        /// Field id (`RRR_CCC` or a configured name).
        pub field_id: String,
        /// Position of the field in the frozen grid.
        pub field_index: i64,
        /// Status name (`ok`, `high_rms`, `rejected`, `no_data`, `error`).
        pub status: String,
        /// Why the status is not `ok`.
        pub reason: String,
        /// Points in the field.
        pub points: i64,
        /// Points left after SOR.
        pub points_after_sor: i64,
        /// Points removed by residual clipping.
        pub points_clipped: i64,
        /// SOR rounds that ran.
        pub sor_rounds: i64,
        /// Points in the final fit.
        pub points_used: i64,
        /// count / expected count.
        pub fill: Option<f64>,
        /// Share of occupied 4 × 4 sub-cells.
        pub coverage: Option<f64>,
        /// Centroid x, world, metres.
        pub centroid_x: Option<f64>,
        /// Centroid y, world, metres.
        pub centroid_y: Option<f64>,
        /// Centroid z, world, metres.
        pub centroid_z: Option<f64>,
        /// Unit normal x, world.
        pub normal_x: Option<f64>,
        /// Unit normal y, world.
        pub normal_y: Option<f64>,
        /// Unit normal z, world.
        pub normal_z: Option<f64>,
        /// Centroid u, structure frame, metres.
        pub centroid_u: Option<f64>,
        /// Centroid v, structure frame, metres.
        pub centroid_v: Option<f64>,
        /// Centroid w, structure frame, metres.
        pub centroid_w: Option<f64>,
        /// Unit normal u component, structure frame.
        pub normal_u: Option<f64>,
        /// Unit normal v component.
        pub normal_v: Option<f64>,
        /// Unit normal w component.
        pub normal_w: Option<f64>,
        /// RMS of orthogonal distances, metres.
        pub rms_m: Option<f64>,
        /// RMS before SOR and clipping, metres.
        pub rms_initial_m: Option<f64>,
        /// Smaller in-plane eigenvalue, m².
        pub lambda1_m2: Option<f64>,
        /// Larger in-plane eigenvalue, m².
        pub lambda2_m2: Option<f64>,
        /// OLS slope along u (rad).
        pub ols_a: Option<f64>,
        /// OLS slope along v (rad).
        pub ols_b: Option<f64>,
        /// OLS offset at the field centre, metres.
        pub ols_c_m: Option<f64>,
        /// OLS covariance (a, a); rad², rad·m or m².
        pub ols_cov_00: Option<f64>,
        /// OLS covariance (a, b); rad², rad·m or m².
        pub ols_cov_01: Option<f64>,
        /// OLS covariance (a, c); rad², rad·m or m².
        pub ols_cov_02: Option<f64>,
        /// OLS covariance (b, a); rad², rad·m or m².
        pub ols_cov_10: Option<f64>,
        /// OLS covariance (b, b); rad², rad·m or m².
        pub ols_cov_11: Option<f64>,
        /// OLS covariance (b, c); rad², rad·m or m².
        pub ols_cov_12: Option<f64>,
        /// OLS covariance (c, a); rad², rad·m or m².
        pub ols_cov_20: Option<f64>,
        /// OLS covariance (c, b); rad², rad·m or m².
        pub ols_cov_21: Option<f64>,
        /// OLS covariance (c, c); rad², rad·m or m².
        pub ols_cov_22: Option<f64>,
    }
}

impl FieldResultRow {
    /// The stored fit.
    pub fn to_fit(&self) -> Result<FieldFit, StoreError> {
        let u = unnum;
        Ok(FieldFit {
            id: self.field_id.clone(),
            status: parse_status(&self.status)?,
            reason: self.reason.clone(),
            points: uncount(self.points),
            points_after_sor: uncount(self.points_after_sor),
            points_clipped: uncount(self.points_clipped),
            sor_rounds: u32::try_from(self.sor_rounds).unwrap_or(0),
            points_used: uncount(self.points_used),
            fill: u(self.fill),
            coverage: u(self.coverage),
            centroid: [u(self.centroid_x), u(self.centroid_y), u(self.centroid_z)],
            normal: [u(self.normal_x), u(self.normal_y), u(self.normal_z)],
            centroid_frame: [u(self.centroid_u), u(self.centroid_v), u(self.centroid_w)],
            normal_frame: [u(self.normal_u), u(self.normal_v), u(self.normal_w)],
            rms_m: u(self.rms_m),
            rms_initial_m: u(self.rms_initial_m),
            lambda: [u(self.lambda1_m2), u(self.lambda2_m2)],
            ols: OlsPlane {
                a: u(self.ols_a),
                b: u(self.ols_b),
                c: u(self.ols_c_m),
                cov: [
                    [u(self.ols_cov_00), u(self.ols_cov_01), u(self.ols_cov_02)],
                    [u(self.ols_cov_10), u(self.ols_cov_11), u(self.ols_cov_12)],
                    [u(self.ols_cov_20), u(self.ols_cov_21), u(self.ols_cov_22)],
                ],
            },
        })
    }
}

crate::store::from_row! {
    /// One row of `comparisons`.
    #[derive(Debug, Clone, PartialEq)]
    pub struct ComparisonRow {
        /// Row id.
        pub id: i64,
        /// The epoch.
        pub epoch_id: i64,
        /// Field id (`RRR_CCC` or a configured name).
        pub field_id: String,
        /// `reference` or `previous`.
        pub against: String,
        /// The epoch compared with.
        pub other_epoch_id: i64,
        /// The ingest that computed this row.
        pub computed_in_epoch_id: i64,
        /// Status name (`ok`, `high_rms`, `rejected`, `no_data`, `error`).
        pub status: String,
        /// Why the status is not `ok`.
        pub reason: String,
        /// Angle between the normals, gon.
        pub angle_gon: Option<f64>,
        /// Tilt about u, gon.
        pub tilt_u_gon: Option<f64>,
        /// Tilt about v, gon.
        pub tilt_v_gon: Option<f64>,
        /// Centroid distance s, metres.
        pub centroid_distance_m: Option<f64>,
        /// Offset along the reference normal, metres.
        pub offset_m: Option<f64>,
        /// Change N, metres.
        pub change_n_m: Option<f64>,
        /// Field diagonal D, metres.
        pub diagonal_m: Option<f64>,
        /// 1σ of the tilt about u, gon.
        pub sigma_tilt_u_gon: Option<f64>,
        /// 1σ of the tilt about v, gon.
        pub sigma_tilt_v_gon: Option<f64>,
        /// 1σ of the offset, metres.
        pub sigma_offset_m: Option<f64>,
        /// 95 % level of detection of change N, metres.
        pub lod95_change_n_m: Option<f64>,
        /// χ² of the joint test.
        pub chi2: Option<f64>,
        /// χ² over its 95 % point.
        pub significant: bool,
        /// C2C: current points compared.
        pub c2c_points: Option<i64>,
        /// C2C: percentage of points closer than change N.
        pub c2c_pct_within_change: Option<f64>,
        /// C2C: median distance, metres.
        pub c2c_median_m: Option<f64>,
        /// C2C: histogram `{"edges_m", "counts"}`, JSON.
        pub c2c_histogram_json: Option<String>,
    }
}

#[derive(serde::Serialize, serde::Deserialize)]
struct Histogram {
    edges_m: Vec<f64>,
    counts: Vec<u64>,
}

impl ComparisonRow {
    /// The stored comparison.
    pub fn to_comparison(&self) -> Result<FieldComparison, StoreError> {
        let u = unnum;
        let c2c = match (&self.c2c_histogram_json, self.c2c_points) {
            (Some(h), Some(points)) => {
                let h: Histogram = parse_json("c2c histogram", h)?;
                Some(C2c {
                    points: uncount(points),
                    pct_within_change: u(self.c2c_pct_within_change),
                    median_m: u(self.c2c_median_m),
                    edges_m: h.edges_m,
                    counts: h.counts,
                })
            }
            _ => None,
        };
        Ok(FieldComparison {
            id: self.field_id.clone(),
            status: parse_status(&self.status)?,
            reason: self.reason.clone(),
            angle_gon: u(self.angle_gon),
            tilt_u_gon: u(self.tilt_u_gon),
            tilt_v_gon: u(self.tilt_v_gon),
            centroid_distance_m: u(self.centroid_distance_m),
            offset_m: u(self.offset_m),
            change_n_m: u(self.change_n_m),
            diagonal_m: u(self.diagonal_m),
            sigma_tilt_u_gon: u(self.sigma_tilt_u_gon),
            sigma_tilt_v_gon: u(self.sigma_tilt_v_gon),
            sigma_offset_m: u(self.sigma_offset_m),
            lod95_change_n_m: u(self.lod95_change_n_m),
            chi2: u(self.chi2),
            significant: self.significant,
            c2c,
        })
    }
}

crate::store::from_row! {
    /// One sample of the trend series: a field's comparison with the reference in one epoch.
    #[derive(Debug, Clone, PartialEq)]
    pub struct SeriesRow {
        /// The epoch.
        pub epoch_id: i64,
        /// Its acquisition time (RFC 3339 UTC).
        pub acquired_at: String,
        /// The field.
        pub field_id: String,
        /// Comparison status (only usable ones enter a trend).
        pub status: String,
        /// Change N, metres.
        pub change_n_m: Option<f64>,
        /// Angle, gon.
        pub angle_gon: Option<f64>,
        /// Offset, metres.
        pub offset_m: Option<f64>,
        /// Tilt about u, gon.
        pub tilt_u_gon: Option<f64>,
        /// Tilt about v, gon.
        pub tilt_v_gon: Option<f64>,
    }
}

/// The fit of an epoch, in grid order.
pub async fn fit_of(
    conn: &mut SqliteConnection,
    epoch_id: i64,
) -> Result<Vec<FieldFit>, StoreError> {
    let rows = sqlx::query_as::<_, FieldResultRow>(
        "SELECT * FROM field_results WHERE epoch_id = ? ORDER BY field_index",
    )
    .bind(epoch_id)
    .fetch_all(conn)
    .await
    .ctx("reading field results")?;
    rows.iter().map(FieldResultRow::to_fit).collect()
}

/// The fit statuses of an epoch's fields, in grid order, without the rest of each row (the
/// daemon needs only these of the reference, for the first epoch compared with it).
pub async fn fit_statuses_of(
    conn: &mut SqliteConnection,
    epoch_id: i64,
) -> Result<Vec<(String, FieldStatus)>, StoreError> {
    let rows: Vec<(String, String)> = sqlx::query_as(
        "SELECT field_id, status FROM field_results WHERE epoch_id = ? ORDER BY field_index",
    )
    .bind(epoch_id)
    .fetch_all(conn)
    .await
    .ctx("reading field statuses")?;
    rows.into_iter()
        .map(|(field, status)| Ok((field, parse_status(&status)?)))
        .collect()
}

/// The epoch of the most recently computed set of comparisons of `epoch_id` against one kind
/// of epoch; `None` when it has none.
async fn latest_other(
    conn: &mut SqliteConnection,
    epoch_id: i64,
    against: Against,
) -> Result<Option<i64>, StoreError> {
    sqlx::query_scalar(
        "SELECT other_epoch_id FROM comparisons WHERE epoch_id = ? AND against = ? \
         ORDER BY id DESC LIMIT 1",
    )
    .bind(epoch_id)
    .bind(against.name())
    .fetch_optional(conn)
    .await
    .ctx("reading comparisons")
}

/// The field statuses of [`comparisons_of`]`(conn, epoch_id, against, None)`, in the same
/// order, without reading the rest of each row (the daemon needs only these of the previous
/// epoch).
pub async fn statuses_of(
    conn: &mut SqliteConnection,
    epoch_id: i64,
    against: Against,
) -> Result<Vec<(String, FieldStatus)>, StoreError> {
    let Some(other) = latest_other(&mut *conn, epoch_id, against).await? else {
        return Ok(Vec::new());
    };
    let rows: Vec<(String, String)> = sqlx::query_as(
        "SELECT field_id, status FROM comparisons \
         WHERE epoch_id = ? AND against = ? AND other_epoch_id = ? ORDER BY id",
    )
    .bind(epoch_id)
    .bind(against.name())
    .bind(other)
    .fetch_all(conn)
    .await
    .ctx("reading comparison statuses")?;
    rows.into_iter()
        .map(|(field, status)| Ok((field, parse_status(&status)?)))
        .collect()
}

/// The comparisons of an epoch against one kind of epoch, in the order they were stored (grid
/// order). `other`: a specific epoch; `None`: the most recently computed set.
pub async fn comparisons_of(
    conn: &mut SqliteConnection,
    epoch_id: i64,
    against: Against,
    other: Option<i64>,
) -> Result<Vec<ComparisonRow>, StoreError> {
    let other = match other {
        Some(o) => o,
        None => match latest_other(&mut *conn, epoch_id, against).await? {
            Some(o) => o,
            None => return Ok(Vec::new()),
        },
    };
    sqlx::query_as::<_, ComparisonRow>(
        "SELECT * FROM comparisons WHERE epoch_id = ? AND against = ? AND other_epoch_id = ? \
         ORDER BY id",
    )
    .bind(epoch_id)
    .bind(against.name())
    .bind(other)
    .fetch_all(conn)
    .await
    .ctx("reading comparisons")
}

/// The columns of a trend series row ([`SeriesRow`]), and where they come from.
const SERIES_SELECT: &str = "SELECT c.epoch_id, e.acquired_at, c.field_id, c.status, \
     c.change_n_m, c.angle_gon, c.offset_m, c.tilt_u_gon, c.tilt_v_gon \
     FROM comparisons c JOIN epochs e ON e.id = c.epoch_id";

/// The whole series of (structure, reference) in time order, for all fields or for `fields`
/// of them (placeholders only: the ids are bound after the structure and the reference).
fn series_sql(fields: Option<usize>) -> String {
    let only = match fields {
        Some(n) => format!(" AND c.field_id IN ({})", vec!["?"; n].join(", ")),
        None => String::new(),
    };
    format!(
        "{SERIES_SELECT} WHERE e.structure_id = ? AND e.status = 'accepted' \
         AND c.against = 'reference' AND c.other_epoch_id = ?{only} \
         ORDER BY e.acquired_at, e.id, c.id"
    )
}

/// The trend series of a structure: every accepted epoch's comparison with `reference`, by
/// acquisition time (ties by id); all fields, or only `fields` (looked up through the unique
/// index per epoch, so a few fields of a long history are read without the rest).
pub async fn series(
    conn: &mut SqliteConnection,
    structure_id: i64,
    reference_epoch_id: i64,
    fields: Option<&[&str]>,
) -> Result<Vec<SeriesRow>, StoreError> {
    if fields.is_some_and(<[&str]>::is_empty) {
        return Ok(Vec::new());
    }
    let mut q =
        sqlx::query_as::<_, SeriesRow>(sqlx::AssertSqlSafe(series_sql(fields.map(<[&str]>::len))))
            .bind(structure_id)
            .bind(reference_epoch_id);
    for f in fields.unwrap_or_default() {
        q = q.bind(*f);
    }
    q.fetch_all(conn).await.ctx("reading the trend series")
}

/// Columns of one `field_results` insert.
const FIELD_RESULT_COLUMNS: usize = 40;
/// Columns of one `comparisons` insert.
const COMPARISON_COLUMNS: usize = 24;

impl StoreTx {
    /// Inserts an epoch's field results (multi-row statements of at most `batch_rows` rows);
    /// returns the number of rows.
    pub async fn insert_field_results(
        &mut self,
        epoch_id: i64,
        fits: &[FieldFit],
        batch_rows: usize,
    ) -> Result<usize, StoreError> {
        // What a read of these rows would give back (every column maps back to its field; NaN
        // round-trips as NULL), for the next epoch's comparison with this one.
        self.pending.fits.push((epoch_id, Arc::new(fits.to_vec())));
        let per = rows_per_statement(batch_rows, FIELD_RESULT_COLUMNS);
        for (k, chunk) in fits.chunks(per).enumerate() {
            let mut qb = QueryBuilder::<Sqlite>::new(
                "INSERT INTO field_results (epoch_id, field_id, field_index, status, reason, \
                 points, points_after_sor, points_clipped, sor_rounds, points_used, fill, \
                 coverage, centroid_x, centroid_y, centroid_z, normal_x, normal_y, normal_z, \
                 centroid_u, centroid_v, centroid_w, normal_u, normal_v, normal_w, rms_m, \
                 rms_initial_m, lambda1_m2, lambda2_m2, ols_a, ols_b, ols_c_m, ols_cov_00, \
                 ols_cov_01, ols_cov_02, ols_cov_10, ols_cov_11, ols_cov_12, ols_cov_20, \
                 ols_cov_21, ols_cov_22) ",
            );
            let base = k * per;
            qb.push_values(chunk.iter().enumerate(), |mut b, (i, f)| {
                b.push_bind(epoch_id)
                    .push_bind(f.id.as_str())
                    .push_bind((base + i) as i64)
                    .push_bind(f.status.name())
                    .push_bind(f.reason.as_str())
                    .push_bind(count(f.points))
                    .push_bind(count(f.points_after_sor))
                    .push_bind(count(f.points_clipped))
                    .push_bind(i64::from(f.sor_rounds))
                    .push_bind(count(f.points_used))
                    .push_bind(num(f.fill))
                    .push_bind(num(f.coverage));
                for v in f
                    .centroid
                    .iter()
                    .chain(&f.normal)
                    .chain(&f.centroid_frame)
                    .chain(&f.normal_frame)
                {
                    b.push_bind(num(*v));
                }
                b.push_bind(num(f.rms_m))
                    .push_bind(num(f.rms_initial_m))
                    .push_bind(num(f.lambda[0]))
                    .push_bind(num(f.lambda[1]))
                    .push_bind(num(f.ols.a))
                    .push_bind(num(f.ols.b))
                    .push_bind(num(f.ols.c));
                for v in f.ols.cov.iter().flatten() {
                    b.push_bind(num(*v));
                }
            });
            qb.build()
                .execute(self.conn()?)
                .await
                .ctx("inserting field results")?;
            crate::progress::tick();
        }
        Ok(fits.len())
    }

    /// Inserts one set of comparisons of `epoch_id` against `other_epoch_id`; returns the number
    /// of rows.
    pub async fn insert_comparisons(
        &mut self,
        epoch_id: i64,
        against: Against,
        other_epoch_id: i64,
        computed_in_epoch_id: i64,
        fields: &[FieldComparison],
        batch_rows: usize,
    ) -> Result<usize, StoreError> {
        if against == Against::Reference {
            // What the series would read back (NaN round-trips as NULL).
            let rows = fields
                .iter()
                .map(|f| {
                    let back = |v: f64| super::unnum(num(v));
                    (
                        f.id.clone(),
                        f.status.usable(),
                        [
                            back(f.change_n_m),
                            back(f.angle_gon),
                            back(f.offset_m),
                            back(f.tilt_u_gon),
                            back(f.tilt_v_gon),
                        ],
                    )
                })
                .collect();
            self.pending
                .written
                .insert((epoch_id, other_epoch_id), rows);
        }
        // What a read of these rows gives back (each number through the store's round trip;
        // the histogram's JSON keeps every f64), for the rules evaluated in this transaction.
        if self.written.keep {
            self.keep_comparisons(epoch_id, against, fields);
        }
        let per = rows_per_statement(batch_rows, COMPARISON_COLUMNS);
        for chunk in fields.chunks(per) {
            let hist: Vec<Option<String>> = chunk
                .iter()
                .map(|f| {
                    f.c2c.as_ref().and_then(|c| {
                        serde_json::to_string(&Histogram {
                            edges_m: c.edges_m.clone(),
                            counts: c.counts.clone(),
                        })
                        .ok()
                    })
                })
                .collect();
            let mut qb = QueryBuilder::<Sqlite>::new(
                "INSERT INTO comparisons (epoch_id, field_id, against, other_epoch_id, \
                 computed_in_epoch_id, status, reason, angle_gon, tilt_u_gon, tilt_v_gon, \
                 centroid_distance_m, offset_m, change_n_m, diagonal_m, sigma_tilt_u_gon, \
                 sigma_tilt_v_gon, sigma_offset_m, lod95_change_n_m, chi2, significant, \
                 c2c_points, c2c_pct_within_change, c2c_median_m, c2c_histogram_json) ",
            );
            qb.push_values(chunk.iter().zip(&hist), |mut b, (f, h)| {
                b.push_bind(epoch_id)
                    .push_bind(f.id.as_str())
                    .push_bind(against.name())
                    .push_bind(other_epoch_id)
                    .push_bind(computed_in_epoch_id)
                    .push_bind(f.status.name())
                    .push_bind(f.reason.as_str());
                for v in [
                    f.angle_gon,
                    f.tilt_u_gon,
                    f.tilt_v_gon,
                    f.centroid_distance_m,
                    f.offset_m,
                    f.change_n_m,
                    f.diagonal_m,
                    f.sigma_tilt_u_gon,
                    f.sigma_tilt_v_gon,
                    f.sigma_offset_m,
                    f.lod95_change_n_m,
                    f.chi2,
                ] {
                    b.push_bind(num(v));
                }
                b.push_bind(f.significant)
                    .push_bind(f.c2c.as_ref().map(|c| count(c.points)))
                    .push_bind(f.c2c.as_ref().and_then(|c| num(c.pct_within_change)))
                    .push_bind(f.c2c.as_ref().and_then(|c| num(c.median_m)))
                    .push_bind(h.as_deref());
            });
            qb.build()
                .execute(self.conn()?)
                .await
                .ctx("inserting comparisons")?;
            crate::progress::tick();
        }
        Ok(fields.len())
    }

    /// Keeps `fields` as a read of their rows would return them (see [`StoreTx::keep_written`]).
    fn keep_comparisons(&mut self, epoch_id: i64, against: Against, fields: &[FieldComparison]) {
        let back = super::as_read;
        // One clone of each comparison (its C2C histogram included), then every number that
        // is stored as a REAL mapped in place.
        let as_read: Vec<FieldComparison> = fields
            .iter()
            .map(|f| {
                let mut r = f.clone();
                for v in [
                    &mut r.angle_gon,
                    &mut r.tilt_u_gon,
                    &mut r.tilt_v_gon,
                    &mut r.centroid_distance_m,
                    &mut r.offset_m,
                    &mut r.change_n_m,
                    &mut r.diagonal_m,
                    &mut r.sigma_tilt_u_gon,
                    &mut r.sigma_tilt_v_gon,
                    &mut r.sigma_offset_m,
                    &mut r.lod95_change_n_m,
                    &mut r.chi2,
                ] {
                    *v = back(*v);
                }
                if let Some(c) = r.c2c.as_mut() {
                    c.pct_within_change = back(c.pct_within_change);
                    c.median_m = back(c.median_m);
                }
                r
            })
            .collect();
        self.written
            .comparisons
            .insert((epoch_id, against.name()), as_read);
    }

    /// Takes the comparisons of `epoch_id` of one kind this transaction wrote (the last set), as
    /// a read of their rows would return them; `None` when it wrote none, was not asked to keep
    /// them ([`StoreTx::keep_written`]) or they were taken already.
    pub fn take_written_comparisons(
        &mut self,
        epoch_id: i64,
        against: Against,
    ) -> Option<Vec<FieldComparison>> {
        self.written.comparisons.remove(&(epoch_id, against.name()))
    }

    /// The fit of an epoch, inside the transaction (from the memo when it has it).
    pub async fn fit_of(&mut self, epoch_id: i64) -> Result<Vec<FieldFit>, StoreError> {
        if let Some(f) = self.memo.fit(epoch_id) {
            return Ok((*f).clone());
        }
        let f = fit_of(self.conn()?, epoch_id).await?;
        self.pending.fits.push((epoch_id, Arc::new(f.clone())));
        Ok(f)
    }

    /// The trend series against `reference_epoch_id`, inside the transaction (sees its own
    /// inserts). Only the accepted epochs the memo lacks are read (see [`super::memo`]).
    pub async fn series(
        &mut self,
        structure_id: i64,
        reference_epoch_id: i64,
    ) -> Result<Arc<Series>, StoreError> {
        let key = (structure_id, reference_epoch_id);
        let accepted: Vec<(i64, String)> = sqlx::query_as(
            "SELECT id, acquired_at FROM epochs WHERE structure_id = ? AND status = 'accepted'",
        )
        .bind(structure_id)
        .fetch_all(self.conn()?)
        .await
        .ctx("listing accepted epochs")?;
        let accepted_ids: HashSet<i64> = accepted.iter().map(|(id, _)| *id).collect();
        let mut series = match self.memo.series(key) {
            Some(m) if m.covered.iter().all(|e| accepted_ids.contains(e)) => (*m).clone(),
            Some(_) => {
                self.memo.forget_series(key);
                Series::default()
            }
            None => Series::default(),
        };
        let mut index: HashMap<String, u32> = series
            .fields
            .iter()
            .enumerate()
            .map(|(i, f)| (f.clone(), u32::try_from(i).unwrap_or(u32::MAX)))
            .collect();
        let covered: HashSet<i64> = series.covered.iter().copied().collect();
        let missing: Vec<&(i64, String)> = accepted
            .iter()
            .filter(|(id, _)| !covered.contains(id))
            .collect();
        // Few missing epochs (the usual case: only this transaction's own, which it has in
        // hand) are read one by one through the unique index; a cold memo reads the whole
        // series at once.
        let whole = missing.len() > 4 || series.covered.is_empty();
        if whole {
            series = Series::default();
            index.clear();
        }
        let mut by_epoch: BTreeMap<(String, i64), SeriesEpoch> = BTreeMap::new();
        // Rows come epoch by epoch (in every path below): one epoch is filled at a time and
        // filed when the next begins, so a row costs no key and no lookup.
        let mut current: Option<SeriesEpoch> = None;
        // Filed with the values sorted by field (what the trend update relies on to find a
        // block of fields; rows come in grid order, so this is a check more than a sort).
        let file = |by_epoch: &mut BTreeMap<(String, i64), SeriesEpoch>, e: SeriesEpoch| {
            let values = &mut by_epoch
                .entry((e.acquired_at.clone(), e.epoch_id))
                .or_insert_with(|| SeriesEpoch {
                    epoch_id: e.epoch_id,
                    acquired_at: e.acquired_at.clone(),
                    values: Vec::new(),
                })
                .values;
            values.extend(e.values);
            values.sort_by_key(|v| v.field);
        };
        let mut add = |series: &mut Series,
                       epoch_id: i64,
                       acquired_at: &str,
                       field: &str,
                       usable: bool,
                       values: [f64; 5]| {
            let field = series.field_index(field, &mut index);
            if current.as_ref().is_none_or(|c| c.epoch_id != epoch_id) {
                if let Some(done) = current.take() {
                    file(&mut by_epoch, done);
                }
                current = Some(SeriesEpoch {
                    epoch_id,
                    acquired_at: acquired_at.to_string(),
                    values: Vec::new(),
                });
            }
            if usable && let Some(c) = current.as_mut() {
                c.values.push(SeriesValue { field, values });
            }
        };
        let mut rows: Vec<SeriesRow> = Vec::new();
        if whole {
            // Streamed, each row taken over as it comes: a long history (10 000 fields × years
            // of epochs) is never held twice, as rows and as the series.
            let sql = series_sql(None);
            let mut stream = sqlx::query(sqlx::AssertSqlSafe(sql.as_str()))
                .bind(structure_id)
                .bind(reference_epoch_id)
                .fetch(self.conn()?);
            while let Some(row) = stream.try_next().await.ctx("reading the trend series")? {
                crate::progress::tick();
                let got = || -> Result<_, sqlx::Error> {
                    let v = |k: usize| -> Result<f64, sqlx::Error> {
                        Ok(super::unnum(row.try_get::<Option<f64>, _>(k)?))
                    };
                    Ok((
                        row.try_get::<i64, _>(0)?,
                        row.try_get::<&str, _>(1)?,
                        row.try_get::<&str, _>(2)?,
                        row.try_get::<&str, _>(3)?,
                        [v(4)?, v(5)?, v(6)?, v(7)?, v(8)?],
                    ))
                };
                let (epoch_id, acquired_at, field, status, values) =
                    got().ctx("reading the trend series")?;
                add(
                    &mut series,
                    epoch_id,
                    acquired_at,
                    field,
                    parse_status(status)?.usable(),
                    values,
                );
            }
        } else {
            for (id, acquired_at) in &missing {
                if let Some(w) = self.pending.written.get(&(*id, reference_epoch_id)) {
                    for (field, usable, values) in w {
                        add(&mut series, *id, acquired_at, field, *usable, *values);
                    }
                    continue;
                }
                rows.extend(
                    sqlx::query_as::<_, SeriesRow>(sqlx::AssertSqlSafe(format!(
                        "{SERIES_SELECT} WHERE c.epoch_id = ? AND c.against = 'reference' \
                         AND c.other_epoch_id = ? ORDER BY c.id"
                    )))
                    .bind(id)
                    .bind(reference_epoch_id)
                    .fetch_all(self.conn()?)
                    .await
                    .ctx("reading the trend series")?,
                );
            }
        }
        for r in &rows {
            let u = super::unnum;
            add(
                &mut series,
                r.epoch_id,
                &r.acquired_at,
                &r.field_id,
                parse_status(&r.status)?.usable(),
                [
                    u(r.change_n_m),
                    u(r.angle_gon),
                    u(r.offset_m),
                    u(r.tilt_u_gon),
                    u(r.tilt_v_gon),
                ],
            );
        }
        if let Some(done) = current.take() {
            file(&mut by_epoch, done);
        }
        for (k, e) in by_epoch {
            series.epochs.insert(k, Arc::new(e));
        }
        series.covered = accepted.iter().map(|(id, _)| *id).collect();
        let series = Arc::new(series);
        self.pending.series.push((key, series.clone()));
        Ok(series)
    }
}
