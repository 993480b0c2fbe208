//! PNG pictures: the change-N colour raster over the grid (the paper's suggested presentation)
//! and trend plots. (Placeholder: the full module replaces it.)

use chrono::{DateTime, Utc};

use crate::cluster::{Comparison, Grid};

/// Draws change N of every field over the grid as a colour raster with a legend; PNG bytes.
pub fn change_n_raster(
    grid: &Grid,
    comparison: &Comparison,
    title: &str,
) -> anyhow::Result<Vec<u8>> {
    let _ = (grid, comparison, title);
    anyhow::bail!("the change-N raster is not implemented yet")
}

/// One field's series for a trend plot.
#[derive(Debug, Clone)]
pub struct PlotSeries {
    /// Field id (the legend label).
    pub field: String,
    /// (acquisition time, value) in time order.
    pub points: Vec<(DateTime<Utc>, f64)>,
    /// The Sen line: slope per year, value at `sen_t0`, and the slope's 95 % interval per year.
    pub sen: Option<SenLine>,
}

/// A Theil–Sen line to draw with its confidence band.
#[derive(Debug, Clone, Copy)]
pub struct SenLine {
    /// Time the intercept refers to.
    pub t0: DateTime<Utc>,
    /// Value of the line at `t0`.
    pub value_at_t0: f64,
    /// Slope, units per year.
    pub slope_per_year: f64,
    /// 95 % interval of the slope, per year.
    pub ci_per_year: [f64; 2],
}

/// Draws trend series (value over time, with Sen lines and bands); PNG bytes.
/// `unit` labels the value axis (e.g. "change N [m]").
pub fn trend_plot(series: &[PlotSeries], title: &str, unit: &str) -> anyhow::Result<Vec<u8>> {
    let _ = (series, title, unit);
    anyhow::bail!("the trend plot is not implemented yet")
}
