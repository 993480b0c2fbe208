//! Point-cloud sources.
//!
//! In: a path to a scan file (LAS/LAZ, E57, PTX, PTS, PLY, ASCII XYZ/CSV).
//! Out: a [`PointSource`] that yields the file's points in chunks, so no step needs a whole epoch
//! in memory, plus a [`SourceInfo`] with what the file says about itself (scans, scanner
//! positions, acquisition time).
//!
//! Every reader follows the same rules:
//! - the format comes from the file's magic bytes or header text first, the extension second;
//! - a count in a header is never trusted for an allocation: it is checked against the file size;
//! - bad input gives a [`CloudError`] naming the file and the cause, never a panic;
//! - coordinates are f64 in the file's (world) frame, with every pose or transform the file
//!   carries already applied; non-finite coordinates are an error.

use std::fmt;
use std::path::{Path, PathBuf};

use chrono::{DateTime, Utc};

pub mod ascii;
pub mod e57;
pub mod las;
pub mod ply;
pub mod pts;
pub mod ptx;
pub mod spill;

/// Default number of points a reader yields per chunk: large enough to amortise the per-chunk
/// cost, small enough (1.5 MiB of f64 triplets) to stay in cache and keep memory flat.
pub const DEFAULT_CHUNK_POINTS: usize = 65_536;

/// A point-cloud file format damwatch reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    /// ASPRS LAS 1.0–1.4, uncompressed.
    Las,
    /// LASzip-compressed LAS (including COPC).
    Laz,
    /// ASTM E57.
    E57,
    /// Leica PTX (gridded scans with a scanner pose per scan).
    Ptx,
    /// Leica PTS (count line, then `x y z [i] [r g b]`).
    Pts,
    /// Stanford PLY, ascii or binary.
    Ply,
    /// Delimited text: XYZ, CSV, TXT.
    Ascii,
}

impl Format {
    /// The lowercase name used on the command line and in JSON.
    pub fn name(self) -> &'static str {
        match self {
            Format::Las => "las",
            Format::Laz => "laz",
            Format::E57 => "e57",
            Format::Ptx => "ptx",
            Format::Pts => "pts",
            Format::Ply => "ply",
            Format::Ascii => "xyz",
        }
    }
}

impl fmt::Display for Format {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// One scan (one scanner set-up) inside a file.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct ScanInfo {
    /// Number of points the file declares for this scan, if it declares one (after the
    /// plausibility check against the file size). Invalid points that are skipped may make the
    /// delivered count smaller.
    pub points: Option<u64>,
    /// Scanner position in the file's world frame, metres, if the file carries it (E57 pose,
    /// PTX header).
    pub origin: Option<[f64; 3]>,
}

/// What a file says about itself, known after its header was read.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SourceInfo {
    /// The file.
    pub path: PathBuf,
    /// Its detected format.
    pub format: Format,
    /// Total points the header declares (checked against the file size), if it declares a count.
    pub declared_points: Option<u64>,
    /// The scans in the file, in file order; a file without scan structure has one entry.
    pub scans: Vec<ScanInfo>,
    /// Acquisition time, if the file itself carries a trustworthy one.
    pub acquired_at: Option<DateTime<Utc>>,
}

/// A chunk of points, all from the same scan.
#[derive(Debug, Clone, Default)]
pub struct PointChunk {
    /// Coordinates, metres, world frame.
    pub xyz: Vec<[f64; 3]>,
    /// Index into [`SourceInfo::scans`] of the scan these points came from.
    pub scan: usize,
}

impl PointChunk {
    /// An empty chunk with room for `capacity` points.
    pub fn with_capacity(capacity: usize) -> Self {
        Self {
            xyz: Vec::with_capacity(capacity),
            scan: 0,
        }
    }
}

/// A streaming reader of one point-cloud file.
///
/// The caller owns the buffer: [`PointSource::next_chunk`] clears `chunk` and refills it.
pub trait PointSource: Send {
    /// What the header said.
    fn info(&self) -> &SourceInfo;

    /// Reads the next points into `chunk` (cleared first), at most `max_points` of them, all from
    /// one scan. Returns `Ok(false)` at the end of the file (with `chunk` empty). A chunk may hold
    /// fewer than `max_points` points even before the end.
    fn next_chunk(&mut self, chunk: &mut PointChunk, max_points: usize)
    -> Result<bool, CloudError>;

    /// Moves past the next `n` points without decoding them, where the format allows it, and
    /// returns how many it moved past: fewer than `n` only at the end of the points, and 0 for a
    /// source that cannot skip (the caller then reads the points instead). A pass that needs
    /// only some ranges of an epoch skips the rest (see [`crate::cluster::locate`]).
    fn skip_points(&mut self, n: u64) -> Result<u64, CloudError> {
        let _ = n;
        Ok(0)
    }
}

/// Why a point-cloud file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum CloudError {
    /// The operating system refused or failed a read.
    #[error("cannot read {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The temporary copy of a decoded file (the spill, in `TMPDIR`) could not be written or
    /// read back: a problem of the machine (a full or missing temporary directory), not of the
    /// file, which is to be read again later rather than failed.
    #[error("cannot use the temporary copy of {} (in TMPDIR, {}): {source}", path.display(), std::env::temp_dir().display())]
    Spill {
        /// The point-cloud file being copied.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// Neither the content nor the extension identifies a supported format.
    #[error("{}: not a supported point-cloud file: {reason}", path.display())]
    UnknownFormat {
        /// The file.
        path: PathBuf,
        /// What was looked at.
        reason: String,
    },
    /// The file claims to be of a format but breaks its rules (truncated, lying counts, ...).
    #[error("{}: invalid {format} file: {reason}", path.display())]
    Invalid {
        /// The file.
        path: PathBuf,
        /// The format it was read as.
        format: Format,
        /// What is wrong, with the offending value.
        reason: String,
    },
    /// A coordinate is NaN or infinite.
    #[error("{}: point {index} has a non-finite coordinate ({x}, {y}, {z})", path.display())]
    NonFinite {
        /// The file.
        path: PathBuf,
        /// Zero-based index of the point in the file.
        index: u64,
        /// The coordinates as read.
        x: f64,
        /// The coordinates as read.
        y: f64,
        /// The coordinates as read.
        z: f64,
    },
}

impl CloudError {
    /// Shorthand for [`CloudError::Invalid`].
    pub fn invalid(path: &Path, format: Format, reason: impl Into<String>) -> Self {
        CloudError::Invalid {
            path: path.to_path_buf(),
            format,
            reason: reason.into(),
        }
    }

    /// Shorthand for [`CloudError::Io`].
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        CloudError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    /// A [`CloudError::Spill`] while copying `path`.
    pub fn spill(path: &Path, source: std::io::Error) -> Self {
        CloudError::Spill {
            path: path.to_path_buf(),
            source,
        }
    }

    /// True when the error is the machine's (see [`CloudError::Spill`]), not the file's: the
    /// file should be read again later, not failed.
    pub fn is_system(&self) -> bool {
        matches!(self, CloudError::Spill { .. })
    }

    /// The operating system's error when a read of the file itself failed in the operating
    /// system (a permission, a network file system that went away, a disk that failed a read):
    /// that says nothing about the scan, and the same read may work later. `None` for what the
    /// content is to blame for (a file that ends early, a decoder's complaint): those errors
    /// carry no OS error number.
    pub fn os_error(&self) -> Option<&std::io::Error> {
        match self {
            CloudError::Io { source, .. } if source.raw_os_error().is_some() => Some(source),
            _ => None,
        }
    }
}

/// Options that change how a file is read (only ASCII needs any today).
#[derive(Debug, Clone, Default)]
pub struct ReadOptions {
    /// ASCII: zero-based columns holding x, y and z; default the first three.
    pub xyz_columns: Option<[usize; 3]>,
}

/// Detects a file's format: magic bytes or header text first, then the extension.
pub fn detect(path: &Path) -> Result<Format, CloudError> {
    use std::io::Read;
    let mut head = [0u8; 64];
    let mut file = std::fs::File::open(path).map_err(|e| CloudError::io(path, e))?;
    let mut n = 0;
    while n < head.len() {
        match file.read(&mut head[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(CloudError::io(path, e)),
        }
    }
    let head = &head[..n];
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
        .unwrap_or_default();
    if head.starts_with(b"LASF") {
        // LAS and LAZ share the signature; the compression bits of the point format byte (past
        // the 64 bytes read here) decide, not the extension.
        return las::detect_las_or_laz(path);
    }
    if head.starts_with(b"ASTM-E57") {
        return Ok(Format::E57);
    }
    if head.starts_with(b"ply\n") || head.starts_with(b"ply\r\n") {
        return Ok(Format::Ply);
    }
    if n == 0 {
        return Err(CloudError::UnknownFormat {
            path: path.to_path_buf(),
            reason: "the file is empty".into(),
        });
    }
    // Text formats have no magic: look at the extension, and check that the head is text.
    let text = head
        .iter()
        .all(|&b| b == b'\t' || b == b'\n' || b == b'\r' || (0x20..0x7f).contains(&b) || b >= 0x80);
    let by_ext = match ext.as_str() {
        "las" => Some(Format::Las),
        "laz" => Some(Format::Laz),
        "e57" => Some(Format::E57),
        "ply" => Some(Format::Ply),
        "ptx" => Some(Format::Ptx),
        "pts" => Some(Format::Pts),
        "xyz" | "csv" | "txt" | "asc" => Some(Format::Ascii),
        _ => None,
    };
    match by_ext {
        Some(f @ (Format::Ptx | Format::Pts | Format::Ascii)) if text => Ok(f),
        Some(f @ (Format::Ptx | Format::Pts | Format::Ascii)) => Err(CloudError::invalid(
            path,
            f,
            "the extension says text, but the file starts with binary bytes",
        )),
        Some(f) => Err(CloudError::invalid(
            path,
            f,
            format!("the extension says {f}, but the file lacks the {f} signature"),
        )),
        None => Err(CloudError::UnknownFormat {
            path: path.to_path_buf(),
            reason: format!(
                "no known signature, and the extension {:?} is not one of las, laz, e57, ply, ptx, pts, xyz, csv, txt",
                ext
            ),
        }),
    }
}

/// Opens a file with the reader its content (then its extension) calls for.
pub fn open(path: &Path, options: &ReadOptions) -> Result<Box<dyn PointSource>, CloudError> {
    match detect(path)? {
        Format::Las | Format::Laz => Ok(Box::new(las::LasSource::open(path)?)),
        Format::E57 => Ok(Box::new(e57::E57Source::open(path)?)),
        Format::Ptx => Ok(Box::new(ptx::PtxSource::open(path)?)),
        Format::Pts => Ok(Box::new(pts::PtsSource::open(path)?)),
        Format::Ply => Ok(Box::new(ply::PlySource::open(path)?)),
        Format::Ascii => Ok(Box::new(ascii::AsciiSource::open(
            path,
            options.xyz_columns,
        )?)),
    }
}

/// Checks that a point's coordinates are finite, naming the file and point otherwise.
#[inline]
pub fn check_finite(path: &Path, index: u64, p: [f64; 3]) -> Result<(), CloudError> {
    if p[0].is_finite() && p[1].is_finite() && p[2].is_finite() {
        Ok(())
    } else {
        Err(CloudError::NonFinite {
            path: path.to_path_buf(),
            index,
            x: p[0],
            y: p[1],
            z: p[2],
        })
    }
}
