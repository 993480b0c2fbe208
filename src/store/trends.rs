//! Trend rows: one field and metric over the epochs compared with one reference.
//!
//! In: [`TrendStats`] computed by [`crate::trend::trend`] over a stored series. Out: [`TrendRow`],
//! the latest per field being the current trend. Every ingest appends a full set (table
//! `field_trends`, one row per field with the five metrics side by side), so the history of how a
//! trend developed is kept.

use sqlx::{QueryBuilder, Row, Sqlite, SqliteConnection};

use crate::trend::{TrendStats, TrendStatus};

use super::{SqlContext, StoreError, StoreTx, count, num, rows_per_statement};

pub use crate::cluster::compare::Metric;

/// The trends of one field to insert: every metric, in the order of [`Metric::ALL`].
#[derive(Debug, Clone, PartialEq)]
pub struct NewFieldTrend {
    /// The field.
    pub field_id: String,
    /// The statistics per metric, in the order of [`Metric::ALL`].
    pub stats: [TrendStats; 5],
}

crate::store::from_row! {
    /// The trend of one field and metric, as stored in a row of `field_trends`.
    #[derive(Debug, Clone, PartialEq)]
    pub struct TrendRow {
        /// Row id.
        pub id: i64,
        /// The structure.
        pub structure_id: i64,
        /// Field id (`RRR_CCC` or a configured name).
        pub field_id: String,
        /// Metric name.
        pub metric: String,
        /// The reference the series was compared with.
        pub reference_epoch_id: i64,
        /// The ingest that computed it.
        pub computed_at_epoch_id: i64,
        /// When it was computed (RFC 3339 UTC).
        pub computed_at: String,
        /// t = 0 of the intercepts (the reference's acquisition time).
        pub t0: String,
        /// Samples used.
        pub n: i64,
        /// Status name (`ok`, `high_rms`, `rejected`, `no_data`, `error`).
        pub status: String,
        /// Theil–Sen slope, units per year.
        pub sen_slope_per_year: Option<f64>,
        /// Sen line at t0, units.
        pub sen_intercept: Option<f64>,
        /// Lower end of the Sen slope's 95 % interval, per year.
        pub sen_ci_lo_per_year: Option<f64>,
        /// Upper end, per year.
        pub sen_ci_hi_per_year: Option<f64>,
        /// Mann–Kendall S.
        pub mk_s: Option<f64>,
        /// Variance of S (tie-corrected).
        pub mk_var_s: Option<f64>,
        /// Z with continuity correction.
        pub mk_z: Option<f64>,
        /// Two-sided p-value.
        pub mk_p: Option<f64>,
        /// Kendall's τ.
        pub kendall_tau: Option<f64>,
        /// OLS slope, per year.
        pub ols_slope_per_year: Option<f64>,
        /// OLS intercept at t0.
        pub ols_intercept: Option<f64>,
        /// Standard error of the OLS slope, per year.
        pub ols_se_per_year: Option<f64>,
    }
}

impl TrendRow {
    /// The stored statistics.
    pub fn to_stats(&self) -> Result<TrendStats, StoreError> {
        let u = super::unnum;
        Ok(TrendStats {
            status: match self.status.as_str() {
                "ok" => TrendStatus::Ok,
                "insufficient_data" => TrendStatus::InsufficientData,
                other => {
                    return Err(StoreError::Corrupt(format!(
                        "unknown trend status {other:?}"
                    )));
                }
            },
            n: usize::try_from(self.n).unwrap_or(0),
            sen_slope_per_year: u(self.sen_slope_per_year),
            sen_intercept: u(self.sen_intercept),
            sen_ci_per_year: [u(self.sen_ci_lo_per_year), u(self.sen_ci_hi_per_year)],
            mk_s: u(self.mk_s),
            mk_var_s: u(self.mk_var_s),
            mk_z: u(self.mk_z),
            mk_p: u(self.mk_p),
            kendall_tau: u(self.kendall_tau),
            ols_slope_per_year: u(self.ols_slope_per_year),
            ols_intercept: u(self.ols_intercept),
            ols_se_per_year: u(self.ols_se_per_year),
        })
    }
}

/// The name stored for a trend status.
pub fn status_name(s: TrendStatus) -> &'static str {
    match s {
        TrendStatus::Ok => "ok",
        TrendStatus::InsufficientData => "insufficient_data",
    }
}

/// The statistics columns of one metric in `field_trends` are `<metric>_<statistic>`.
const STATISTICS: [&str; 14] = [
    "n",
    "status",
    "sen_slope_per_year",
    "sen_intercept",
    "sen_ci_lo_per_year",
    "sen_ci_hi_per_year",
    "mk_s",
    "mk_var_s",
    "mk_z",
    "mk_p",
    "kendall_tau",
    "ols_slope_per_year",
    "ols_intercept",
    "ols_se_per_year",
];

/// Field ids per statement of [`current`] (SQLite binds at most 32 766 values).
const CURRENT_FIELDS_PER_STATEMENT: usize = 8_192;

/// The current trend of each of `fields` for one metric and reference (the latest row per
/// field; fields without one are left out), by field id.
///
/// Each field's latest row is found by its own index seek (`field_trends_current`), so the cost
/// grows with the fields asked for, not with the history: a search for the latest row among
/// all rows of a reference would read every ingest's rows, and over years of epochs that is
/// millions.
pub async fn current(
    conn: &mut SqliteConnection,
    structure_id: i64,
    reference_epoch_id: i64,
    metric: Metric,
    fields: &[&str],
) -> Result<Vec<TrendRow>, StoreError> {
    current_of(conn, structure_id, reference_epoch_id, &[metric], fields).await
}

/// [`current`] for every metric at once (one read of each field's latest row): the rows of a
/// field are consecutive, in the order of [`Metric::ALL`].
pub async fn current_all(
    conn: &mut SqliteConnection,
    structure_id: i64,
    reference_epoch_id: i64,
    fields: &[&str],
) -> Result<Vec<TrendRow>, StoreError> {
    current_of(conn, structure_id, reference_epoch_id, &Metric::ALL, fields).await
}

/// [`current`] for `metrics`, `metrics.len()` rows per field (by field id, then in the order of
/// `metrics`).
async fn current_of(
    conn: &mut SqliteConnection,
    structure_id: i64,
    reference_epoch_id: i64,
    metrics: &[Metric],
    fields: &[&str],
) -> Result<Vec<TrendRow>, StoreError> {
    // Metric names come from the fixed list of [`Metric`], never from input.
    let columns: Vec<String> = metrics
        .iter()
        .flat_map(|m| {
            STATISTICS
                .iter()
                .map(move |c| format!("t.{}_{c}", m.name()))
        })
        .collect();
    let mut out = Vec::with_capacity(fields.len() * metrics.len());
    for chunk in fields.chunks(CURRENT_FIELDS_PER_STATEMENT) {
        // Field ids are bound.
        let sql = format!(
            "WITH f (field_id) AS (VALUES {}) \
             SELECT t.id, t.structure_id, t.field_id, t.reference_epoch_id, \
             t.computed_at_epoch_id, t.computed_at, t.t0, {} FROM f \
             JOIN field_trends t ON t.id = (SELECT t2.id FROM field_trends t2 \
             WHERE t2.structure_id = ? AND t2.reference_epoch_id = ? \
             AND t2.field_id = f.field_id ORDER BY t2.id DESC LIMIT 1) \
             ORDER BY t.field_id",
            vec!["(?)"; chunk.len()].join(", "),
            columns.join(", ")
        );
        let mut q = sqlx::query(sqlx::AssertSqlSafe(sql));
        for f in chunk {
            q = q.bind(*f);
        }
        let rows = q
            .bind(structure_id)
            .bind(reference_epoch_id)
            .fetch_all(&mut *conn)
            .await
            .ctx("reading trends")?;
        for row in &rows {
            let read = |k: usize, m: Metric| -> Result<TrendRow, sqlx::Error> {
                // The statistics of metric k start after the 7 common columns.
                let at = 7 + k * STATISTICS.len();
                let v = |j: usize| row.try_get::<Option<f64>, _>(at + j);
                Ok(TrendRow {
                    id: row.try_get(0)?,
                    structure_id: row.try_get(1)?,
                    field_id: row.try_get(2)?,
                    metric: m.name().to_string(),
                    reference_epoch_id: row.try_get(3)?,
                    computed_at_epoch_id: row.try_get(4)?,
                    computed_at: row.try_get(5)?,
                    t0: row.try_get(6)?,
                    n: row.try_get(at)?,
                    status: row.try_get(at + 1)?,
                    sen_slope_per_year: v(2)?,
                    sen_intercept: v(3)?,
                    sen_ci_lo_per_year: v(4)?,
                    sen_ci_hi_per_year: v(5)?,
                    mk_s: v(6)?,
                    mk_var_s: v(7)?,
                    mk_z: v(8)?,
                    mk_p: v(9)?,
                    kendall_tau: v(10)?,
                    ols_slope_per_year: v(11)?,
                    ols_intercept: v(12)?,
                    ols_se_per_year: v(13)?,
                })
            };
            for (k, m) in metrics.iter().enumerate() {
                out.push(read(k, *m).ctx("reading trends")?);
            }
        }
    }
    // Chunks are each in field order; the whole is too.
    out.sort_by(|a, b| a.field_id.cmp(&b.field_id));
    Ok(out)
}

/// Columns of one `field_trends` insert.
const TREND_COLUMNS: usize = 6 + 5 * STATISTICS.len();

impl StoreTx {
    /// Takes the trends of (structure, reference) this transaction wrote (every field, the last
    /// set), as a read of their rows would return them; `None` when it wrote none, was not asked
    /// to keep them ([`StoreTx::keep_written`]) or they were taken already.
    pub fn take_written_trends(
        &mut self,
        structure_id: i64,
        reference_epoch_id: i64,
    ) -> Option<Vec<NewFieldTrend>> {
        self.written
            .trends
            .remove(&(structure_id, reference_epoch_id))
    }

    /// Appends one set of trends (a row per field); returns the number of rows.
    #[allow(clippy::too_many_arguments)]
    pub async fn insert_trends(
        &mut self,
        structure_id: i64,
        reference_epoch_id: i64,
        computed_at_epoch_id: i64,
        computed_at: &str,
        t0: &str,
        trends: &[NewFieldTrend],
        batch_rows: usize,
    ) -> Result<usize, StoreError> {
        // What a read of these rows gives back, for the rules evaluated in this transaction.
        if self.written.keep {
            let back = super::as_read;
            let as_read: Vec<NewFieldTrend> = trends
                .iter()
                .map(|t| NewFieldTrend {
                    field_id: t.field_id.clone(),
                    stats: t.stats.clone().map(|s| TrendStats {
                        sen_slope_per_year: back(s.sen_slope_per_year),
                        sen_intercept: back(s.sen_intercept),
                        sen_ci_per_year: s.sen_ci_per_year.map(back),
                        mk_s: back(s.mk_s),
                        mk_var_s: back(s.mk_var_s),
                        mk_z: back(s.mk_z),
                        mk_p: back(s.mk_p),
                        kendall_tau: back(s.kendall_tau),
                        ols_slope_per_year: back(s.ols_slope_per_year),
                        ols_intercept: back(s.ols_intercept),
                        ols_se_per_year: back(s.ols_se_per_year),
                        ..s
                    }),
                })
                .collect();
            self.written
                .trends
                .insert((structure_id, reference_epoch_id), as_read);
        }
        let per = rows_per_statement(batch_rows, TREND_COLUMNS);
        let mut head = String::from(
            "INSERT INTO field_trends (structure_id, field_id, reference_epoch_id, \
             computed_at_epoch_id, computed_at, t0",
        );
        for m in Metric::ALL {
            for c in STATISTICS {
                head.push_str(", ");
                head.push_str(m.name());
                head.push('_');
                head.push_str(c);
            }
        }
        head.push_str(") ");
        for chunk in trends.chunks(per) {
            let mut qb = QueryBuilder::<Sqlite>::new(head.clone());
            qb.push_values(chunk, |mut b, t| {
                b.push_bind(structure_id)
                    .push_bind(t.field_id.as_str())
                    .push_bind(reference_epoch_id)
                    .push_bind(computed_at_epoch_id)
                    .push_bind(computed_at)
                    .push_bind(t0);
                for s in &t.stats {
                    b.push_bind(count(s.n as u64))
                        .push_bind(status_name(s.status));
                    for v in [
                        s.sen_slope_per_year,
                        s.sen_intercept,
                        s.sen_ci_per_year[0],
                        s.sen_ci_per_year[1],
                        s.mk_s,
                        s.mk_var_s,
                        s.mk_z,
                        s.mk_p,
                        s.kendall_tau,
                        s.ols_slope_per_year,
                        s.ols_intercept,
                        s.ols_se_per_year,
                    ] {
                        b.push_bind(num(v));
                    }
                }
            });
            qb.build()
                .execute(self.conn()?)
                .await
                .ctx("inserting trends")?;
            crate::progress::tick();
        }
        Ok(trends.len())
    }
}
