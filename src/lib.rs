//! damwatch: monitoring of dams, embankments and retaining walls from laser-scan epochs.
//!
//! The numerical core ([`cluster`], [`trend`]) is pure and synchronous: points in, values out.
//! [`cloud`] reads point-cloud files in chunks; [`simulate`] writes synthetic epochs with known
//! deformations; [`analyze`] runs the algorithm end to end on two files; [`render`] draws the
//! change-N raster and trend plots; [`alert`] turns comparisons and trends into alert
//! transitions and delivers the emails. [`config`] reads the configuration file; [`ingest`] runs
//! the epoch pipeline into the SQLite [`store`], which `report`, `trend` and `export` read;
//! [`ops`] holds the operators' commands (`alerts`, `status`, `test-email`).

#![warn(missing_docs)]

pub mod alert;
pub mod analyze;
pub mod cloud;
pub mod cluster;
pub mod config;
pub mod daemon;
pub mod demo;
pub mod down;
pub mod info;
pub mod ingest;
pub mod last_good;
pub mod ops;
pub mod progress;
pub mod render;
pub mod simulate;
pub mod store;
pub mod trend;

/// Writes a command's `text` to standard output. A reader that stopped reading
/// (`damwatch backup … | head -1`) is not an error: nobody is left to tell. Other write errors
/// are (a full disk under `> file`).
pub fn print_out(text: &str) -> std::io::Result<()> {
    use std::io::Write as _;
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        r => r,
    }
}
