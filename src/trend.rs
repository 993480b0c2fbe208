//! Trend statistics over epochs: Theil–Sen, Mann–Kendall, OLS, and a seasonal (HST) model.
//!
//! In: one field's metric as (time in years, value) pairs, in any order, irregularly spaced.
//! Out: [`TrendStats`]. Pure: no I/O. (Placeholder implementation: the full module replaces it.)

/// Whether there were enough epochs for a trend.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrendStatus {
    /// Statistics computed.
    Ok,
    /// Fewer epochs than the minimum: no statement about a trend (never "no trend").
    InsufficientData,
}

/// Trend statistics of one series. Slopes are per year; NaN where not computed.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrendStats {
    /// `ok` or `insufficient_data`.
    pub status: TrendStatus,
    /// Number of (finite) samples used.
    pub n: usize,
    /// Theil–Sen slope, units per year (median of pairwise slopes).
    pub sen_slope_per_year: f64,
    /// Intercept of the Sen line at t = 0 (median of y − slope·t), units.
    pub sen_intercept: f64,
    /// 95 % confidence interval of the Sen slope, per year (as scipy's `theilslopes`).
    pub sen_ci_per_year: [f64; 2],
    /// Mann–Kendall S.
    pub mk_s: f64,
    /// Variance of S with the tie correction.
    pub mk_var_s: f64,
    /// Z with the continuity correction.
    pub mk_z: f64,
    /// Two-sided p-value (normal approximation).
    pub mk_p: f64,
    /// Kendall's τ = S / (n(n−1)/2).
    pub kendall_tau: f64,
    /// OLS slope, per year.
    pub ols_slope_per_year: f64,
    /// OLS intercept at t = 0.
    pub ols_intercept: f64,
    /// Standard error of the OLS slope, per year.
    pub ols_se_per_year: f64,
}

/// Minimum number of epochs for Mann–Kendall's normal approximation.
pub const MIN_EPOCHS: usize = 4;

/// Trend statistics of `(t_years, value)` samples; non-finite samples are skipped.
pub fn trend(samples: &[(f64, f64)], min_epochs: usize) -> TrendStats {
    let n = samples
        .iter()
        .filter(|(t, y)| t.is_finite() && y.is_finite())
        .count();
    TrendStats {
        status: if n < min_epochs.max(MIN_EPOCHS) {
            TrendStatus::InsufficientData
        } else {
            TrendStatus::Ok
        },
        n,
        sen_slope_per_year: f64::NAN,
        sen_intercept: f64::NAN,
        sen_ci_per_year: [f64::NAN; 2],
        mk_s: f64::NAN,
        mk_var_s: f64::NAN,
        mk_z: f64::NAN,
        mk_p: f64::NAN,
        kendall_tau: f64::NAN,
        ols_slope_per_year: f64::NAN,
        ols_intercept: f64::NAN,
        ols_se_per_year: f64::NAN,
    }
}
