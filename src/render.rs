//! PNG pictures: the change-N colour raster over the grid (the paper's suggested presentation)
//! and trend plots. Not implemented yet.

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
