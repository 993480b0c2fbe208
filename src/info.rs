//! `damwatch info FILE`: what a point-cloud file holds.
//!
//! In: a point-cloud file (any format [`crate::cloud::open`] reads) and, for delimited text, the
//! x, y, z columns. Out: a [`FileSummary`] (detected format, point count, bounding box, scans with
//! their points and scanner origins, acquisition time, read time), printed as a table or JSON.
//! The whole file is read through its [`crate::cloud::PointSource`], chunk by chunk, so the count
//! and the bounds are what a reader delivers, not what a header claims, and memory stays flat.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use chrono::{DateTime, Utc};
use serde_json::json;

use crate::cloud::{CloudError, DEFAULT_CHUNK_POINTS, Format, PointChunk, ReadOptions};

/// Output style of `damwatch info`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum InfoFormat {
    /// Aligned text for people.
    #[default]
    Table,
    /// One JSON object for scripts.
    Json,
}

/// `damwatch info` options.
#[derive(Debug, Clone, clap::Args)]
#[command(
    after_help = "Examples:\n  damwatch info scan.ply\n  damwatch info epoch-2024.pts --format json\n  damwatch info export.txt --columns 2,3,4   # x, y, z in columns 2-4 (1-based), e.g. `ID X Y Z`"
)]
pub struct InfoArgs {
    /// The point-cloud file (LAS/LAZ, E57, PTX, PTS, PLY, XYZ/CSV/TXT).
    pub file: PathBuf,
    /// Output style.
    #[arg(long, value_enum, default_value_t = InfoFormat::Table)]
    pub format: InfoFormat,
    /// Delimited text only: the 1-based columns of x, y and z, as `X,Y,Z` (default: the columns a
    /// header names x, y, z, else the first three).
    #[arg(long, value_name = "X,Y,Z", value_parser = parse_columns)]
    pub columns: Option<Columns>,
}

/// Three zero-based column indices, parsed from 1-based `X,Y,Z` on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Columns(pub [usize; 3]);

fn parse_columns(s: &str) -> Result<Columns, String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let [x, y, z] = parts.as_slice() else {
        return Err(format!(
            "expected three 1-based column numbers X,Y,Z, got {s:?}"
        ));
    };
    let mut cols = [0usize; 3];
    for (c, t) in cols.iter_mut().zip([x, y, z]) {
        let v: usize = t
            .parse()
            .map_err(|_| format!("{t:?} is not a column number (1-based)"))?;
        if v == 0 {
            return Err("column numbers start at 1".into());
        }
        *c = v - 1;
    }
    Ok(Columns(cols))
}

/// One scan of a [`FileSummary`].
#[derive(Debug, Clone, PartialEq)]
pub struct ScanSummary {
    /// Points read from this scan.
    pub points: u64,
    /// Scanner position, metres, file's world frame, if the file carries it.
    pub origin: Option<[f64; 3]>,
}

/// What reading a whole file found.
#[derive(Debug, Clone, PartialEq)]
pub struct FileSummary {
    /// The file.
    pub path: PathBuf,
    /// The detected format.
    pub format: Format,
    /// Points read.
    pub points: u64,
    /// Points the header declared, if it declares a count.
    pub declared_points: Option<u64>,
    /// Smallest and largest x, y, z, metres; `None` without points.
    pub bounds: Option<([f64; 3], [f64; 3])>,
    /// Scans in file order.
    pub scans: Vec<ScanSummary>,
    /// Acquisition time, if the file carries one.
    pub acquired_at: Option<DateTime<Utc>>,
    /// Wall-clock time the open and the full read took, seconds.
    pub read_seconds: f64,
}

/// Reads the whole file through its point source and sums it up.
pub fn summarize(path: &Path, options: &ReadOptions) -> Result<FileSummary, CloudError> {
    let start = Instant::now();
    let mut source = crate::cloud::open(path, options)?;
    let mut chunk = PointChunk::with_capacity(DEFAULT_CHUNK_POINTS);
    let mut points = 0u64;
    let mut per_scan: Vec<u64> = Vec::new();
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    while source.next_chunk(&mut chunk, DEFAULT_CHUNK_POINTS)? {
        if per_scan.len() <= chunk.scan {
            per_scan.resize(chunk.scan + 1, 0);
        }
        per_scan[chunk.scan] += chunk.xyz.len() as u64;
        points += chunk.xyz.len() as u64;
        for p in &chunk.xyz {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
    }
    let read_seconds = start.elapsed().as_secs_f64();
    // Read after the last chunk: some readers (PTS) only learn their scans while reading.
    let info = source.info();
    let n_scans = info.scans.len().max(per_scan.len());
    let scans = (0..n_scans)
        .map(|i| ScanSummary {
            points: per_scan.get(i).copied().unwrap_or(0),
            origin: info.scans.get(i).and_then(|s| s.origin),
        })
        .collect();
    Ok(FileSummary {
        path: path.to_path_buf(),
        format: info.format,
        points,
        declared_points: info.declared_points,
        bounds: (points > 0).then_some((lo, hi)),
        scans,
        acquired_at: info.acquired_at,
        read_seconds,
    })
}

impl FileSummary {
    /// The JSON form: keys `format`, `points`, `bounds` (`min`, `max` as `[x, y, z]`, or null),
    /// `scans` (each `points` and `origin`), `acquired_at` (RFC 3339 or null), `read_seconds`.
    pub fn to_json(&self) -> serde_json::Value {
        json!({
            "format": self.format.name(),
            "points": self.points,
            "bounds": self.bounds.map(|(min, max)| json!({"min": min, "max": max})),
            "scans": self.scans.iter().map(|s| json!({"points": s.points, "origin": s.origin})).collect::<Vec<_>>(),
            "acquired_at": self.acquired_at.map(|t| t.to_rfc3339()),
            "read_seconds": self.read_seconds,
        })
    }

    /// The table form, one `name: value` line each.
    pub fn to_table(&self) -> String {
        let mut s = String::new();
        let xyz = |p: [f64; 3]| format!("{:.4}  {:.4}  {:.4}", p[0], p[1], p[2]);
        s += &format!("file:         {}\n", self.path.display());
        s += &format!("format:       {}\n", self.format);
        s += &format!("points:       {}", self.points);
        match self.declared_points {
            Some(d) if d != self.points => s += &format!(" (header declares {d})\n"),
            _ => s += "\n",
        }
        match self.bounds {
            Some((lo, hi)) => {
                s += &format!("bounds min:   {}\n", xyz(lo));
                s += &format!("bounds max:   {}\n", xyz(hi));
                s += &format!("extent:       {}\n", xyz([0, 1, 2].map(|k| hi[k] - lo[k])));
            }
            None => s += "bounds:       none (no points)\n",
        }
        s += &format!("scans:        {}\n", self.scans.len());
        for (i, scan) in self.scans.iter().enumerate() {
            let origin = scan.origin.map_or("origin unknown".to_string(), |o| {
                format!("origin {}", xyz(o))
            });
            s += &format!("  scan {i}:     {} points, {origin}\n", scan.points);
        }
        s += &format!(
            "acquired at:  {}\n",
            self.acquired_at
                .map_or("unknown".to_string(), |t| t.to_rfc3339())
        );
        let rate = if self.read_seconds > 0.0 {
            format!(
                " ({:.1} M points/s)",
                self.points as f64 / self.read_seconds / 1e6
            )
        } else {
            String::new()
        };
        s += &format!("read in:      {:.3} s{rate}\n", self.read_seconds);
        s
    }
}

/// Runs `damwatch info`.
pub fn run(args: &InfoArgs) -> anyhow::Result<()> {
    let options = ReadOptions {
        xyz_columns: args.columns.map(|c| c.0),
    };
    let summary = summarize(&args.file, &options)?;
    let text = match args.format {
        InfoFormat::Table => summary.to_table(),
        InfoFormat::Json => format!("{}\n", serde_json::to_string_pretty(&summary.to_json())?),
    };
    std::io::stdout().lock().write_all(text.as_bytes())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn columns_are_one_based() {
        assert_eq!(parse_columns("2,3,4"), Ok(Columns([1, 2, 3])));
        assert!(parse_columns("0,1,2").is_err());
        assert!(parse_columns("1,2").is_err());
        assert!(parse_columns("a,b,c").is_err());
    }
}
