//! The epoch pipeline: one scan in, one committed transaction of results out.
//!
//! In: a structure's configuration, the epoch's points (a [`Replay`]) and its metadata
//! ([`EpochMeta`]: hash, size, acquisition time and where it came from, sidecar values). Out: an
//! [`IngestOutcome`], and in the store, all or nothing: the epoch row, its per-field results, its
//! comparisons with the reference and with the previous accepted epoch, a new "previous"
//! comparison for the epoch after it (when a late, older epoch lands between two others), and
//! the trends of every field and metric over the time-ordered series.
//!
//! Three steps, so that the numerical work never holds the database's write lock:
//! 1. [`prepare`] reads what it needs (structure, frozen frame, the reference's stored fit), then
//!    runs the pure core ([`crate::cluster`]) synchronously: the first epoch of a structure builds
//!    and freezes the frame and becomes the reference; later ones are fitted in the frozen frame
//!    and compared with the reference's stored fit. Its two halves are public for callers with
//!    an async executor (the daemon): [`prepare_reads`] (async, database only) and
//!    [`prepare_with`] (synchronous, CPU and files only, for a blocking thread).
//! 2. [`write()`] writes everything inside a caller's [`StoreTx`], re-checking what step 1 assumed
//!    (the hash is still new, the reference unchanged). The daemon adds its alert transitions and
//!    outbox rows to the same transaction before committing.
//! 3. The caller commits. [`ingest`] does all three.
//!
//! An epoch whose points cannot be read or fitted is recorded as `failed` with the error. The
//! same content hash again is a no-op when that epoch was accepted, or when it fails again with
//! the same error; a failed content with a new outcome (after a fix of its sidecar, the
//! configuration or damwatch) is stored as a new epoch, and the failed row keeps its history
//! under the key [`superseded_key`]. So a content hash is stored at most once per structure.

use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use chrono::{DateTime, NaiveDate, NaiveDateTime, NaiveTime, TimeDelta, Utc};
use serde_json::json;
use sha2::{Digest, Sha256};

use crate::analyze::{AnalysisOptions, C2cBudget, CurrentPoints, detail_changed_fields};
use crate::cloud::ReadOptions;
use crate::cloud::spill::{Replay, replay_for, replay_once_for};
use crate::cluster::fit::{FieldStatus, fit_epoch_with_points};
use crate::cluster::locate::{Carried, Locator};
use crate::cluster::{
    ClusterError, CompareParams, Comparison, EpochFit, FieldFit, Frame, Grid, build_frame, compare,
    fit_epoch,
};
use crate::config::StructureConfig;
use crate::store::memo::SeriesValue;
use crate::store::results::Against;
use crate::store::trends::NewFieldTrend;
use crate::store::{
    self, EpochRow, EpochStatus, FailAt, NewEpoch, Store, StoreError, StoreTx, TimeSource, epochs,
    structures,
};
use crate::trend;
use rayon::prelude::*;

/// The program version recorded with every epoch.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");

/// Why an ingest could not run (a bad scan is not an error: it is a failed epoch).
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    /// The store failed.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// The file could not be read for hashing or its metadata.
    #[error("cannot read {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The sidecar JSON is invalid.
    #[error("sidecar {}: {reason}", path.display())]
    Sidecar {
        /// The sidecar file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The configuration contradicts what is stored (e.g. the layout changed after the frame
    /// was frozen).
    #[error("structure {structure}: {reason}")]
    Config {
        /// The structure.
        structure: String,
        /// What is wrong.
        reason: String,
    },
    /// Something changed between preparing and writing (another process ingested or
    /// rebaselined meanwhile); ingesting again resolves it.
    #[error("structure {structure}: {reason}; ingest the file again")]
    Conflict {
        /// The structure.
        structure: String,
        /// What changed.
        reason: String,
    },
    /// The file changed while it was being read: nothing was stored.
    #[error(
        "{}: the file changed while it was being read ({reason}); nothing was stored, ingest it again once it is complete",
        path.display()
    )]
    Changed {
        /// The file.
        path: PathBuf,
        /// What changed.
        reason: String,
    },
    /// A request that cannot be carried out as asked (an unknown structure or epoch, a
    /// rebaseline without a reason, ...).
    #[error("{0}")]
    Refused(String),
    /// The machine failed, not the file (see [`crate::cloud::CloudError::is_system`]: a full
    /// or missing temporary directory): nothing was stored, and the file is not failed but
    /// processed again later.
    #[error(
        "{0}; nothing was stored and the file was not failed: the machine is at fault, not the file"
    )]
    System(crate::cluster::ClusterError),
    /// The operating system failed a read of the file (see
    /// [`crate::cloud::CloudError::os_error`]): nothing was stored; the same read may work
    /// later.
    #[error("{0}; nothing was stored")]
    Read(crate::cluster::ClusterError),
}

impl IngestError {
    /// The operating system's error when reading the epoch's file (or its sidecar) failed in
    /// the operating system, not because of its content (see
    /// [`crate::cloud::CloudError::os_error`]).
    pub fn os_error(&self) -> Option<&std::io::Error> {
        match self {
            IngestError::Io { source, .. } if source.raw_os_error().is_some() => Some(source),
            IngestError::Read(e) => e.os_error(),
            _ => None,
        }
    }
}

/// What is known about an epoch's file besides its points.
#[derive(Debug, Clone, PartialEq)]
pub struct EpochMeta {
    /// The file (recorded as given).
    pub path: PathBuf,
    /// Lowercase hex SHA-256 of its bytes.
    pub sha256: String,
    /// Size, bytes.
    pub size_bytes: u64,
    /// Acquisition time.
    pub acquired_at: DateTime<Utc>,
    /// Where the acquisition time came from.
    pub time_source: TimeSource,
    /// Water level from the sidecar, metres.
    pub water_level_m: Option<f64>,
    /// Air temperature from the sidecar, °C.
    pub temperature_c: Option<f64>,
    /// Notes from the sidecar.
    pub notes: Option<String>,
    /// The version of the file that was hashed (`None`: not from a file, nothing to check);
    /// [`changed_since`] tells whether the file is still that version after reading it.
    pub stamp: Option<FileStamp>,
    /// Its sidecar and the sidecar's version when the file was stamped (`None`: it had none);
    /// [`sidecar_changed_since`] tells whether that is still its sidecar after reading it.
    pub sidecar: Option<(PathBuf, FileStamp)>,
}

/// One version of a file on disk: its size, modification time and inode. A file rewritten in
/// place, appended to, truncated or replaced by a rename has another stamp.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FileStamp {
    size: u64,
    modified: Option<std::time::SystemTime>,
    inode: u64,
}

/// The stamp of `path` now; `None` when it cannot be read (the reading that follows reports
/// why).
pub fn file_stamp(path: &Path) -> Option<FileStamp> {
    use std::os::unix::fs::MetadataExt;
    let m = std::fs::metadata(path).ok()?;
    Some(FileStamp {
        size: m.len(),
        modified: m.modified().ok(),
        inode: m.ino(),
    })
}

/// Why `path` is no longer the version `before` stamped (`None`: it is, or there is no stamp
/// to compare with). Checked after an epoch's points were read and fitted, before anything is
/// stored: a file that changed under the reader gave a hash and points of different versions,
/// or a read error of a file that is not broken but being rewritten.
pub fn changed_since(path: &Path, before: Option<FileStamp>) -> Option<String> {
    let before = before?;
    let Some(now) = file_stamp(path) else {
        return Some("it was removed or renamed".into());
    };
    if now.inode != before.inode {
        Some("it was replaced by another file".into())
    } else if now.size != before.size {
        Some(format!(
            "its size went from {} to {} bytes",
            before.size, now.size
        ))
    } else if now.modified != before.modified {
        Some("its modification time changed".into())
    } else {
        None
    }
}

/// The reference epoch's file as last checked against its stored hash: the path, the stamp
/// it had then and the hash. Kept between epochs (by the daemon, per structure), so a file is
/// hashed once and then trusted while its stamp stays the same.
///
/// It also keeps the index of where that file's fields lie ([`Locator`]), which the first C2C
/// pass over it notes: later epochs' C2C then reads only the stretches of the file that hold
/// their changed fields. The index goes with the file's check: a file with another stamp is
/// checked again and its index noted again.
#[derive(Debug, Default)]
pub struct CheckedReference(std::sync::Mutex<Option<Checked>>);

/// What [`CheckedReference`] knows of the file it checked last.
#[derive(Debug)]
struct Checked {
    path: PathBuf,
    stamp: FileStamp,
    sha256: String,
    index: Option<Arc<Locator>>,
}

/// The largest index of a reference file kept between epochs (an index takes at most a byte
/// a point, about 0.16 for a scan in line order: this is a 200 M point reference in line
/// order). A larger one is used for its own epoch's C2C only.
const MAX_KEPT_INDEX_BYTES: usize = 32 << 20;

impl CheckedReference {
    /// The file of `reference` (an epoch row) for the C2C detail of changed fields, when it
    /// still holds what was stored: the same size and SHA-256. `None` when it is missing, or,
    /// with a warning naming the file and why, when it is another file now (C2C then does not
    /// run, and the epoch says so): C2C figures from other points than the stored fit's would
    /// be wrong without showing it.
    ///
    /// The file is looked for where it was read from, then in the `archive/` folder beside it
    /// (where the daemon moves processed files with `on_done = "archive"`), under the name
    /// with the epoch id first (the name it is filed under when its own was taken there). A
    /// file at one of these places that is not the reference (a later scan exported under the
    /// same name) does not hide the reference at the next.
    pub fn file(&self, reference: &EpochRow) -> Option<PathBuf> {
        let stored = PathBuf::from(&reference.file_path);
        let archived = match (stored.parent(), stored.file_name()) {
            (Some(dir), Some(name)) => {
                let filed = filed_name(name, reference.id, 1, "");
                vec![
                    dir.join("archive").join(filed),
                    dir.join("archive").join(name),
                ]
            }
            _ => Vec::new(),
        };
        let mut known = self.0.lock().unwrap_or_else(|p| p.into_inner());
        let mut not_it = None;
        for path in std::iter::once(stored).chain(archived) {
            let Some(stamp) = file_stamp(&path).filter(|_| path.is_file()) else {
                continue;
            };
            if let Some(k) = known.as_ref()
                && k.path == path
                && k.stamp == stamp
                && k.sha256 == reference.sha256
            {
                return Some(path);
            }
            let why = if i64::try_from(stamp.size).ok() != Some(reference.size_bytes) {
                Some(format!(
                    "it has {} bytes, the stored reference {}",
                    stamp.size, reference.size_bytes
                ))
            } else {
                match hash_file(&path) {
                    Ok((h, _)) if h == reference.sha256 => None,
                    Ok(_) => Some("its content differs from the stored reference (SHA-256)".into()),
                    Err(e) => Some(e.to_string()),
                }
            };
            match why {
                None => {
                    *known = Some(Checked {
                        path: path.clone(),
                        stamp,
                        sha256: reference.sha256.clone(),
                        index: None,
                    });
                    return Some(path);
                }
                Some(why) => {
                    not_it.get_or_insert((path, why));
                }
            }
        }
        if let Some((path, why)) = not_it {
            tracing::warn!(
                file = %path.display(),
                epoch = reference.id,
                reason = %why,
                "the reference epoch's file is not the one stored: the C2C detail does not run"
            );
        }
        *known = None;
        None
    }

    /// The index of the file last checked, if a C2C pass noted one.
    pub fn index(&self) -> Option<Arc<Locator>> {
        let known = self.0.lock().unwrap_or_else(|p| p.into_inner());
        known.as_ref().and_then(|k| k.index.clone())
    }

    /// Keeps `index`, noted by a C2C pass over the file last checked (not kept when it is
    /// larger than [`MAX_KEPT_INDEX_BYTES`]).
    pub fn keep_index(&self, index: Arc<Locator>) {
        if index.heap_bytes() > MAX_KEPT_INDEX_BYTES {
            return;
        }
        let mut known = self.0.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(k) = known.as_mut() {
            k.index = Some(index);
        }
    }

    /// Drops the index (a pass that used it failed: the next one reads the whole file and
    /// notes it again).
    pub fn forget_index(&self) {
        let mut known = self.0.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(k) = known.as_mut() {
            k.index = None;
        }
    }
}

/// The sidecar `NAME.json` beside a scan (DESIGN.md, drop-folder protocol).
#[derive(Debug, Clone, Default, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sidecar {
    /// RFC 3339 (`2026-12-12T08:00:00+01:00`), or without offset, read as UTC.
    pub acquired_at: Option<String>,
    /// Reservoir water level, metres.
    pub water_level: Option<f64>,
    /// Air temperature, °C.
    pub temperature: Option<f64>,
    /// Free text.
    pub notes: Option<String>,
}

/// The sidecar of `file`: `scan.las.json` first, then `scan.json`.
pub fn sidecar_path(file: &Path) -> Option<PathBuf> {
    let name = file.file_name()?.to_string_lossy().into_owned();
    let full = file.with_file_name(format!("{name}.json"));
    if full.is_file() {
        return Some(full);
    }
    let stem = file.with_extension("json");
    (stem != file && stem.is_file()).then_some(stem)
}

/// The sidecar of `file` ([`sidecar_path`]) and its version now; `None` when it has none.
pub fn sidecar_version(file: &Path) -> Option<(PathBuf, FileStamp)> {
    let path = sidecar_path(file)?;
    let stamp = file_stamp(&path)?;
    Some((path, stamp))
}

/// Why the sidecar of `file` is no longer `before` ([`sidecar_version`] taken earlier; `None`:
/// it had none then): one appeared, it was removed, replaced by the other form of its name, or
/// changed. `None` when it is the same. Checked with [`changed_since`]: an epoch read while its
/// sidecar was being written would be stored with the sidecar's values of before.
pub fn sidecar_changed_since(file: &Path, before: Option<&(PathBuf, FileStamp)>) -> Option<String> {
    match (before, sidecar_version(file)) {
        (None, None) => None,
        (None, Some((p, _))) => Some(format!("its sidecar {} appeared", p.display())),
        (Some((p, _)), None) => Some(format!("its sidecar {} was removed", p.display())),
        (Some((p0, s0)), Some((p1, s1))) => {
            if *p0 != p1 {
                Some(format!(
                    "its sidecar is {} now, not {}",
                    p1.display(),
                    p0.display()
                ))
            } else if *s0 != s1 {
                Some(format!("its sidecar {} changed", p1.display()))
            } else {
                None
            }
        }
    }
}

/// Sidecar files are a few lines; anything bigger is not one.
pub(crate) const MAX_SIDECAR_BYTES: u64 = 1 << 20;

/// Reads and checks the sidecar of `file`, if there is one.
pub fn read_sidecar(file: &Path) -> Result<Option<(PathBuf, Sidecar)>, IngestError> {
    let Some(path) = sidecar_path(file) else {
        return Ok(None);
    };
    let io = |source| IngestError::Io {
        path: path.clone(),
        source,
    };
    let len = std::fs::metadata(&path).map_err(io)?.len();
    if len > MAX_SIDECAR_BYTES {
        return Err(IngestError::Sidecar {
            path,
            reason: format!("{len} bytes is too large for a sidecar (limit {MAX_SIDECAR_BYTES})"),
        });
    }
    let text = std::fs::read_to_string(&path).map_err(io)?;
    let s: Sidecar = serde_json::from_str(&text).map_err(|e| IngestError::Sidecar {
        path: path.clone(),
        reason: e.to_string(),
    })?;
    for (k, v) in [
        ("water_level", s.water_level),
        ("temperature", s.temperature),
    ] {
        if v.is_some_and(|v| !v.is_finite()) {
            return Err(IngestError::Sidecar {
                path,
                reason: format!("{k} must be a finite number"),
            });
        }
    }
    Ok(Some((path, s)))
}

/// Parses a time given by a person: RFC 3339, or `YYYY-MM-DD[T ]HH:MM[:SS]` / `YYYY-MM-DD` read
/// as UTC.
pub fn parse_time(s: &str) -> Option<DateTime<Utc>> {
    let s = s.trim();
    if let Ok(t) = DateTime::parse_from_rfc3339(s) {
        return Some(t.with_timezone(&Utc));
    }
    for f in [
        "%Y-%m-%dT%H:%M:%S%.f",
        "%Y-%m-%dT%H:%M",
        "%Y-%m-%d %H:%M:%S%.f",
        "%Y-%m-%d %H:%M",
    ] {
        if let Ok(t) = NaiveDateTime::parse_from_str(s, f) {
            return Some(t.and_utc());
        }
    }
    NaiveDate::parse_from_str(s, "%Y-%m-%d")
        .ok()
        .map(|d| d.and_time(NaiveTime::MIN).and_utc())
}

/// A timestamp in a file name: `2026-12-12T08-00`, optionally with seconds (`T08-00-30`); `:`
/// also separates the time. Read as UTC. The first candidate that is a real date and time
/// counts: one that only looks like a timestamp (`2026-13-45T99-99`, a job number) is passed
/// over for a later one.
pub fn time_from_name(name: &str) -> Option<DateTime<Utc>> {
    let b = name.as_bytes();
    (0..b.len()).find_map(|i| time_at(&b[i..]))
}

/// The timestamp at the start of `w` (see [`time_from_name`]), if it is one and a valid time.
fn time_at(w: &[u8]) -> Option<DateTime<Utc>> {
    let digits = |s: &[u8]| s.iter().all(u8::is_ascii_digit);
    let num = |s: &[u8]| -> Option<u32> { std::str::from_utf8(s).ok()?.parse().ok() };
    if w.len() < 16
        || !(digits(&w[0..4])
            && w[4] == b'-'
            && digits(&w[5..7])
            && w[7] == b'-'
            && digits(&w[8..10])
            && (w[10] == b'T' || w[10] == b't')
            && digits(&w[11..13])
            && (w[13] == b'-' || w[13] == b':')
            && digits(&w[14..16]))
    {
        return None;
    }
    let sec = if w.len() >= 19 && (w[16] == b'-' || w[16] == b':') && digits(&w[17..19]) {
        num(&w[17..19])?
    } else {
        0
    };
    let date = NaiveDate::from_ymd_opt(
        i32::try_from(num(&w[0..4])?).ok()?,
        num(&w[5..7])?,
        num(&w[8..10])?,
    )?;
    let time = NaiveTime::from_hms_opt(num(&w[11..13])?, num(&w[14..16])?, sec)?;
    Some(date.and_time(time).and_utc())
}

/// SHA-256 (lowercase hex) and size of a file, read in 1 MiB blocks.
pub fn hash_file(path: &Path) -> Result<(String, u64), IngestError> {
    let io = |source| IngestError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut f = std::fs::File::open(path).map_err(io)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut size = 0u64;
    loop {
        let n = match f.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(io(e)),
        };
        h.update(&buf[..n]);
        size += n as u64;
        crate::progress::tick();
    }
    let hex: String = h.finalize().iter().map(|b| format!("{b:02x}")).collect();
    Ok((hex, size))
}

/// The metadata of an epoch file. Acquisition time, first source that has one: the sidecar, the
/// file itself (as its reader reports it), a timestamp in the name, the file's mtime.
pub fn epoch_meta(path: &Path, points: &dyn Replay) -> Result<EpochMeta, IngestError> {
    // Before the hash: a change from here on shows in `changed_since` (and one of the
    // sidecar in `sidecar_changed_since`).
    let stamp = file_stamp(path);
    let sidecar_before = sidecar_version(path);
    let (sha256, size_bytes) = hash_file(path)?;
    let sidecar = read_sidecar(path)?;
    let mut meta = EpochMeta {
        path: path.to_path_buf(),
        sha256,
        size_bytes,
        acquired_at: DateTime::<Utc>::UNIX_EPOCH,
        time_source: TimeSource::Mtime,
        water_level_m: None,
        temperature_c: None,
        notes: None,
        stamp,
        sidecar: sidecar_before,
    };
    let mut from_sidecar = None;
    if let Some((spath, s)) = sidecar {
        meta.water_level_m = s.water_level;
        meta.temperature_c = s.temperature;
        meta.notes = s.notes;
        if let Some(t) = &s.acquired_at {
            from_sidecar = Some(parse_time(t).ok_or_else(|| IngestError::Sidecar {
                path: spath,
                reason: format!(
                    "acquired_at {t:?} is not a time (use RFC 3339, e.g. 2026-12-12T08:00:00Z)"
                ),
            })?);
        }
    }
    // A file that cannot be opened still gets a time, so that its failure can be recorded.
    let from_file = || points.open().ok().and_then(|s| s.info().acquired_at);
    let from_name = || {
        path.file_name()
            .and_then(|n| time_from_name(&n.to_string_lossy()))
    };
    (meta.acquired_at, meta.time_source) = if let Some(t) = from_sidecar {
        (t, TimeSource::Sidecar)
    } else if let Some(t) = from_file() {
        (t, TimeSource::File)
    } else if let Some(t) = from_name() {
        (t, TimeSource::Name)
    } else {
        let m = std::fs::metadata(path)
            .and_then(|m| m.modified())
            .map_err(|source| IngestError::Io {
                path: path.to_path_buf(),
                source,
            })?;
        (DateTime::<Utc>::from(m), TimeSource::Mtime)
    };
    Ok(meta)
}

/// How far an epoch's acquisition time may lie after the present: one day. A time in a file
/// name or a sidecar without a zone is read as UTC, so a site east of Greenwich writes local
/// times up to 14 hours ahead of UTC; a day covers that and any drift of the scanner's clock.
pub const MAX_AHEAD: TimeDelta = TimeDelta::days(1);

/// Why `meta`'s acquisition time is not plausible at `now` (more than [`MAX_AHEAD`] in the
/// future), or `None`. Such an epoch is failed, not stored as accepted: its place in time would
/// bend every field's trend (a Theil–Sen or OLS slope over a point a year ahead), and, as the
/// latest epoch, it would be the "previous" epoch of every later scan.
pub fn acquired_in_the_future(meta: &EpochMeta, now: DateTime<Utc>) -> Option<String> {
    let ahead = meta.acquired_at - now;
    if ahead <= MAX_AHEAD {
        return None;
    }
    let from = match meta.time_source {
        TimeSource::Sidecar => "the sidecar's acquired_at",
        TimeSource::File => "the file's own time stamp",
        TimeSource::Name => "the file name",
        TimeSource::Mtime => "the file's modification time",
    };
    Some(format!(
        "the acquisition time {} (from {from}) is {} after now ({}): the scanner's clock, the \
         time in the file name or the sidecar is wrong (or, if every scan is refused so, this \
         server's clock). A scan dated in the future would bend \
         every field's trend and be the previous epoch of every later scan, so it is not \
         stored. Correct the time (a sidecar NAME.json with \"acquired_at\" overrides all \
         others) and drop the file again",
        store::readable_ts(&store::ts(meta.acquired_at)),
        crate::alert::rules::fmt_span(ahead),
        store::readable_ts(&store::ts(now)),
    ))
}

/// Options of one ingest.
#[derive(Clone)]
pub struct IngestOptions<'a> {
    /// Failure injection (tests); [`FailAt::never`] otherwise.
    pub fail_at: FailAt,
    /// The reference epoch's points, for the C2C detail of significantly changed fields; `None`
    /// skips C2C.
    pub reference_points: Option<&'a dyn Replay>,
    /// Rows per multi-row INSERT.
    pub batch_rows: usize,
}

impl Default for IngestOptions<'_> {
    fn default() -> Self {
        Self {
            fail_at: FailAt::never(),
            reference_points: None,
            batch_rows: store::DEFAULT_BATCH_ROWS,
        }
    }
}

impl std::fmt::Debug for IngestOptions<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IngestOptions")
            .field("fail_at", &self.fail_at)
            .field("reference_points", &self.reference_points.is_some())
            .field("batch_rows", &self.batch_rows)
            .finish()
    }
}

/// What an ingest did.
#[derive(Debug, Clone, PartialEq)]
pub enum IngestOutcome {
    /// Stored.
    Accepted(IngestSummary),
    /// The same content was ingested before: nothing was written.
    Duplicate {
        /// The structure.
        structure: String,
        /// The existing epoch.
        epoch_id: i64,
        /// Its status (`accepted`, `failed`, ...).
        status: String,
        /// Its file as recorded.
        file_path: String,
        /// Why it failed, as recorded (`None` when accepted).
        error: Option<String>,
        /// The file's sidecar, when its values are not the stored epoch's: what it says that
        /// the stored epoch does not (a stored epoch is never changed, so they are not
        /// applied). See [`sidecar_not_applied`].
        sidecar_not_applied: Option<String>,
    },
    /// The points could not be read or fitted; recorded as a failed epoch.
    Failed {
        /// The structure.
        structure: String,
        /// The failed epoch's id.
        epoch_id: i64,
        /// Why.
        error: String,
    },
}

/// What an accepted ingest stored.
#[derive(Debug, Clone, PartialEq)]
pub struct IngestSummary {
    /// The structure.
    pub structure: String,
    /// The new epoch.
    pub epoch_id: i64,
    /// Its acquisition time.
    pub acquired_at: DateTime<Utc>,
    /// Where that came from.
    pub time_source: TimeSource,
    /// True when this epoch became the (first) reference and froze the frame.
    pub is_reference: bool,
    /// The reference it was compared with (itself when it is the reference).
    pub reference_epoch_id: i64,
    /// The previous accepted epoch by acquisition time.
    pub previous_epoch_id: Option<i64>,
    /// The next accepted epoch, re-compared with this one (a late, older epoch).
    pub next_epoch_id: Option<i64>,
    /// Points read.
    pub points: u64,
    /// Fields in the grid.
    pub fields: usize,
    /// Fields usable in this epoch.
    pub usable: usize,
    /// Fields whose change against the reference is significant.
    pub significant: usize,
    /// Fields with a computed trend (enough epochs) for change N.
    pub trends_ok: usize,
    /// Rows written in the transaction.
    pub rows_written: usize,
    /// Why C2C did not run, if it did not.
    pub c2c_note: Option<String>,
}

impl std::fmt::Display for IngestOutcome {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            IngestOutcome::Accepted(s) => {
                write!(
                    f,
                    "{}: epoch {} accepted (acquired {} from {}), {} points",
                    s.structure,
                    s.epoch_id,
                    store::ts(s.acquired_at),
                    s.time_source.name(),
                    s.points
                )?;
                if s.is_reference {
                    write!(
                        f,
                        "\n  this is the reference: frame frozen, {} fields, {} usable",
                        s.fields, s.usable
                    )?;
                } else {
                    write!(
                        f,
                        "\n  vs reference epoch {}: {} fields, {} usable, {} significant",
                        s.reference_epoch_id, s.fields, s.usable, s.significant
                    )?;
                    match s.previous_epoch_id {
                        Some(p) => write!(f, "\n  vs previous epoch {p}")?,
                        None => write!(f, "\n  no earlier accepted epoch")?,
                    }
                    if let Some(n) = s.next_epoch_id {
                        write!(
                            f,
                            "\n  placed before epoch {n}, which was compared with it again"
                        )?;
                    }
                    write!(
                        f,
                        "\n  trends: {} of {} fields have enough epochs",
                        s.trends_ok, s.fields
                    )?;
                }
                if let Some(n) = &s.c2c_note {
                    write!(f, "\n  C2C skipped: {n}")?;
                }
                write!(f, "\n  {} rows written", s.rows_written)
            }
            IngestOutcome::Duplicate {
                structure,
                epoch_id,
                status,
                file_path,
                sidecar_not_applied,
                ..
            } => {
                if status == EpochStatus::Accepted.name() {
                    write!(
                        f,
                        "{structure}: already ingested as epoch {epoch_id} ({status}, {file_path}): same content hash, nothing to do"
                    )?;
                } else {
                    write!(
                        f,
                        "{structure}: same content as epoch {epoch_id} ({status}, {file_path}), and it fails the same way again: nothing new stored"
                    )?;
                }
                if let Some(note) = sidecar_not_applied {
                    write!(f, "\n  {note}")?;
                }
                Ok(())
            }
            IngestOutcome::Failed {
                structure,
                epoch_id,
                error,
            } => write!(
                f,
                "{structure}: epoch {epoch_id} failed and was recorded as failed: {error}"
            ),
        }
    }
}

/// The result of [`prepare`]: everything [`write()`] needs.
#[derive(Debug, Clone)]
pub struct Prepared {
    structure: String,
    config_json: String,
    parameters_json: String,
    compare: CompareParams,
    meta: EpochMeta,
    /// The reference `prepare` saw (None: none yet).
    expected_reference: Option<i64>,
    work: Work,
}

#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant)]
enum Work {
    Duplicate(EpochRow),
    Reference {
        frame: Frame,
        grid: Grid,
        fit: EpochFit,
    },
    Compared {
        frame: Frame,
        grid: Grid,
        fit: EpochFit,
        vs_reference: Comparison,
        c2c_note: Option<String>,
    },
    Failed {
        error: String,
    },
}

impl Prepared {
    /// True when the epoch's content was already ingested (nothing to write).
    pub fn is_duplicate(&self) -> bool {
        matches!(self.work, Work::Duplicate(_))
    }
}

/// The parameters recorded with an epoch (provenance: enough to re-run it).
fn parameters_json(opts: &AnalysisOptions) -> String {
    json!({
        "frame": { "outward": opts.frame.outward, "max_offset_m": opts.frame.max_offset, "origin": opts.frame.origin },
        "layout": opts.layout,
        "fit": opts.fit,
        "compare": opts.compare,
        "c2c": opts.c2c,
        "trend_min_epochs": trend::MIN_EPOCHS,
    })
    .to_string()
}

fn epoch_fit(
    frame: &Frame,
    grid: &Grid,
    opts: &AnalysisOptions,
    fields: Vec<FieldFit>,
) -> EpochFit {
    // A stored fit carries only what `compare` reads (fields and grid); the counts belong to the
    // epoch row.
    EpochFit {
        frame: *frame,
        grid: grid.clone(),
        params: opts.fit.clone(),
        density_per_m2: f64::NAN,
        points_read: 0,
        points_in_fields: 0,
        fields,
        locator: Default::default(),
    }
}

fn fit_reference(
    points: &dyn Replay,
    opts: &AnalysisOptions,
) -> Result<(Frame, Grid, EpochFit), ClusterError> {
    let frame = build_frame(points, &opts.frame)?;
    let grid = Grid::new(&frame, &opts.layout)?;
    let fit = fit_epoch(points, &frame, &grid, &opts.fit, None)?;
    Ok((frame, grid, fit))
}

/// What [`prepare`] reads from the store before any numerical work (see [`prepare_reads`]).
#[derive(Debug, Clone, Default)]
pub struct PrepareReads {
    /// The structure's row (`None`: its first epoch).
    pub structure: Option<store::StructureRow>,
    /// The accepted epoch already stored with the same content hash, if any.
    pub duplicate: Option<EpochRow>,
    /// The failed (or quarantined) epoch stored with the same content hash, if any: the file
    /// is processed again (it may have been dropped again after a fix of its sidecar, of the
    /// configuration or of damwatch). Failing again the same way, it is a duplicate of that
    /// epoch; otherwise the new outcome is stored and the old row keeps its history under a
    /// key of its own ([`write`]).
    pub failed_before: Option<EpochRow>,
    /// The reference epoch and its stored per-field fit, in grid order (`None`: no frozen frame
    /// yet, so this epoch becomes the reference).
    pub reference: Option<(EpochRow, Vec<FieldFit>)>,
}

/// Step 1a (async, database only): reads the structure, an epoch with the same content hash and
/// the reference's stored fit. No points are touched, so a caller can run this on the async
/// executor and the numerical [`prepare_with`] on a blocking thread.
pub async fn prepare_reads(
    store: &Store,
    cfg: &StructureConfig,
    sha256: &str,
) -> Result<PrepareReads, IngestError> {
    let mut conn = store.conn().await?;
    let mut reads = PrepareReads {
        structure: structures::by_name(&mut conn, &cfg.name).await?,
        ..PrepareReads::default()
    };
    let Some(s) = &reads.structure else {
        return Ok(reads);
    };
    if let Some(e) = epochs::by_hash(&mut conn, s.id, sha256).await? {
        if e.accepted() {
            reads.duplicate = Some(e);
            return Ok(reads);
        }
        reads.failed_before = Some(e);
    }
    if s.frame_grid()?.is_none() {
        return Ok(reads);
    }
    let Some(ref_id) = s.reference_epoch_id else {
        return Err(StoreError::Corrupt(format!(
            "structure {} has a frame but no reference epoch",
            cfg.name
        ))
        .into());
    };
    let reference = epochs::by_id(&mut conn, ref_id)
        .await?
        .ok_or_else(|| StoreError::Corrupt(format!("reference epoch {ref_id} is missing")))?;
    drop(conn);
    let ref_fields = store.fit_of(ref_id).await?;
    reads.reference = Some((reference, ref_fields));
    Ok(reads)
}

/// Step 1b (synchronous, CPU and the epoch's file only): with what [`prepare_reads`] read, runs
/// the numerical core. Call it on a blocking thread or rayon, never on the async executor.
///
/// [`IngestError::Changed`] when the file is no longer the version `meta` stamped before it
/// was hashed ([`changed_since`]), whatever the outcome otherwise: a read error or a fit of a
/// file being rewritten says nothing about the scan, and its hash and points would be of two
/// versions. The same when its sidecar appeared, went or changed meanwhile
/// ([`sidecar_changed_since`]): the epoch would get the sidecar's values of before.
///
/// `checked`: where the reference's file was checked (by the caller, which gives its points as
/// `reference_points`): C2C uses and keeps the index of the file's fields there.
pub fn prepare_with(
    cfg: &StructureConfig,
    reads: PrepareReads,
    points: &dyn Replay,
    meta: &EpochMeta,
    reference_points: Option<&dyn Replay>,
    checked: Option<&CheckedReference>,
) -> Result<Prepared, IngestError> {
    let failed_before = reads.failed_before.clone();
    let mut prepared = prepare_points(cfg, reads, points, meta, reference_points, checked);
    if let Some(reason) = changed_since(&meta.path, meta.stamp)
        .or_else(|| sidecar_changed_since(&meta.path, meta.sidecar.as_ref()))
    {
        return Err(IngestError::Changed {
            path: meta.path.clone(),
            reason,
        });
    }
    if let (Ok(p), Some(old)) = (&mut prepared, failed_before)
        && fails_as_before(p, &old)
    {
        p.work = Work::Duplicate(old);
    }
    prepared
}

/// The name a file of epoch `epoch_id` is filed under in `archive/` or `quarantine/`, with
/// `suffix` (`""` for the scan, `.json`, `.done`, `.error.txt` for its companions): try `k` = 0
/// is `name` itself; 1 puts `.epoch-ID` before the extension (`ref.xyz` → `ref.epoch-12.xyz`);
/// from 2 on, `.epoch-ID-K` (the same content filed again).
pub fn filed_name(
    name: &std::ffi::OsStr,
    epoch_id: i64,
    k: usize,
    suffix: &str,
) -> std::ffi::OsString {
    use std::os::unix::ffi::{OsStrExt as _, OsStringExt as _};
    let bytes = name.as_bytes();
    let mut out = Vec::with_capacity(bytes.len() + 24);
    if k == 0 {
        out.extend_from_slice(bytes);
    } else {
        // The extension is after the last dot that is not the first byte (`.hidden` has none).
        let split = bytes
            .iter()
            .rposition(|&b| b == b'.')
            .filter(|&i| i > 0)
            .unwrap_or(bytes.len());
        let (stem, ext) = bytes.split_at(split);
        out.extend_from_slice(stem);
        out.extend_from_slice(format!(".epoch-{epoch_id}").as_bytes());
        if k > 1 {
            out.extend_from_slice(format!("-{k}").as_bytes());
        }
        out.extend_from_slice(ext);
    }
    out.extend_from_slice(suffix.as_bytes());
    std::ffi::OsString::from_vec(out)
}

/// The content key a failed epoch keeps when the same content is stored again with a new
/// outcome: `superseded:HASH:ID`, which no file's hash can equal.
pub fn superseded_key(e: &EpochRow) -> String {
    format!("superseded:{}:{}", e.sha256, e.id)
}

/// True when `p` fails exactly as the stored epoch `old` did, under the same key: nothing new
/// to store (a file left in the drop folder after its failure, seen again after a restart).
fn fails_as_before(p: &Prepared, old: &EpochRow) -> bool {
    matches!(&p.work, Work::Failed { error } if same_failure(error, &p.meta.path, old))
        && p.meta.sha256 == old.sha256
}

/// True when `error`, met on the file at `path`, is the error `old` was recorded with, apart
/// from the file's name: the same broken content dropped again under another name is the same
/// failure.
pub fn same_failure(error: &str, path: &Path, old: &EpochRow) -> bool {
    let Some(before) = old.error.as_deref() else {
        return false;
    };
    let now = path.display().to_string();
    let unnamed = |text: &str, name: &str| {
        if name.is_empty() {
            text.to_string()
        } else {
            text.replace(name, "\u{1}")
        }
    };
    unnamed(error, &now) == unnamed(before, &old.file_path)
}

fn prepare_points(
    cfg: &StructureConfig,
    reads: PrepareReads,
    points: &dyn Replay,
    meta: &EpochMeta,
    reference_points: Option<&dyn Replay>,
    checked: Option<&CheckedReference>,
) -> Result<Prepared, IngestError> {
    let opts = cfg.analysis_options();
    let config_json = serde_json::to_string(cfg).map_err(|e| IngestError::Config {
        structure: cfg.name.clone(),
        reason: format!("the configuration does not serialise: {e}"),
    })?;
    let mut prepared = Prepared {
        structure: cfg.name.clone(),
        config_json,
        parameters_json: parameters_json(&opts),
        compare: opts.compare.clone(),
        meta: meta.clone(),
        expected_reference: None,
        work: Work::Failed {
            error: String::new(),
        },
    };
    if let Some(e) = reads.duplicate {
        prepared.work = Work::Duplicate(e);
        return Ok(prepared);
    }
    if let Some(error) = acquired_in_the_future(meta, Utc::now()) {
        // Stored under a hash of its own: the same file dropped again with its time corrected
        // (a sidecar) is then a new epoch, not a duplicate of this failure, while the same file
        // with the same wrong time is one.
        prepared.meta.sha256 = format!("future:{}:{}", meta.sha256, store::ts(meta.acquired_at));
        prepared.work = Work::Failed { error };
        return Ok(prepared);
    }
    let srow = reads.structure;
    let frozen = match &srow {
        Some(s) => s.frame_grid()?,
        None => None,
    };
    prepared.expected_reference = srow.as_ref().and_then(|s| s.reference_epoch_id);
    let Some((frame, grid)) = frozen else {
        prepared.work = match fit_reference(points, &opts) {
            Ok((frame, grid, fit)) => Work::Reference { frame, grid, fit },
            Err(e) if e.is_system() => return Err(IngestError::System(e)),
            Err(e) if e.os_error().is_some() => return Err(IngestError::Read(e)),
            Err(e) => Work::Failed {
                error: e.to_string(),
            },
        };
        return Ok(prepared);
    };
    let Some((reference, ref_fields)) = reads.reference else {
        return Err(StoreError::Corrupt(format!(
            "structure {} has a frame but its reference was not read",
            cfg.name
        ))
        .into());
    };
    let ref_id = reference.id;
    if grid.layout.field_size != opts.layout.field_size
        || grid.layout.max_offset != opts.layout.max_offset
    {
        return Err(IngestError::Config {
            structure: cfg.name.clone(),
            reason: format!(
                "the configured layout (field_size {:?} m, max_offset {:?} m) differs from the one frozen with the reference (field_size {:?} m, max_offset {:?} m); a new layout needs a new structure name",
                opts.layout.field_size,
                opts.layout.max_offset,
                grid.layout.field_size,
                grid.layout.max_offset
            ),
        });
    }
    if ref_fields.len() != grid.fields.len() {
        return Err(StoreError::Corrupt(format!(
            "reference epoch {ref_id} has {} field results, the grid has {} fields",
            ref_fields.len(),
            grid.fields.len()
        ))
        .into());
    }
    let density = reference.density_per_m2;
    let (fit, kept) = match fit_epoch_with_points(points, &frame, &grid, &opts.fit, density) {
        Ok(f) => f,
        Err(e) if e.is_system() => return Err(IngestError::System(e)),
        Err(e) if e.os_error().is_some() => return Err(IngestError::Read(e)),
        Err(e) => {
            prepared.work = Work::Failed {
                error: e.to_string(),
            };
            return Ok(prepared);
        }
    };
    if let Some(error) = no_points_in_fields(&meta.path, &fit) {
        // Nothing was measured. Accepted, it would count as a scan that arrived (no overdue
        // alert), enter the trends and be the previous epoch of the next scan, with nothing
        // to compare; failed, the `epoch failed` alert tells the operators.
        prepared.work = Work::Failed { error };
        return Ok(prepared);
    }
    let mut ref_fit = epoch_fit(&frame, &grid, &opts, ref_fields);
    // Where the reference file's fields lie, if an earlier epoch's C2C noted it.
    ref_fit.locator = Carried(checked.and_then(CheckedReference::index));
    let mut vs_reference = compare(&ref_fit, &fit, &opts.compare);
    let c2c_note = match reference_points {
        None => Some("the reference points are not available".to_string()),
        Some(rp) if opts.c2c => match detail_changed_fields(
            rp,
            match kept {
                Some(kept) => CurrentPoints::Kept(kept, points),
                None => CurrentPoints::Read(points),
            },
            &frame,
            &grid,
            &mut vs_reference,
            &C2cBudget {
                reference: &ref_fit,
                current: &fit,
                limit: opts.fit.max_points_in_memory,
            },
            |f| f.significant,
        ) {
            Ok(noted) => {
                if let (Some(checked), Some(index)) = (checked, noted) {
                    checked.keep_index(index);
                }
                None
            }
            Err(e) => {
                if let Some(checked) = checked {
                    checked.forget_index();
                }
                Some(format!("reading the reference again failed: {e}"))
            }
        },
        Some(_) => None,
    };
    prepared.work = Work::Compared {
        frame,
        grid,
        fit,
        vs_reference,
        c2c_note,
    };
    Ok(prepared)
}

/// Why an epoch fitted against the reference's grid (`fit`, of the file at `path`) measured
/// nothing: every field has no data, because the file holds no points or none of them lies in
/// a field. `None` when at least one field has points.
fn no_points_in_fields(path: &Path, fit: &EpochFit) -> Option<String> {
    if fit.fields.iter().any(|f| f.status != FieldStatus::NoData) {
        return None;
    }
    let what = if fit.points_read == 0 {
        "the file holds no points".to_string()
    } else {
        format!(
            "none of its {} points lies in a field of the structure (all {} fields have no \
             data): a scan of another structure or area, in another coordinate system or not \
             registered",
            fit.points_read,
            fit.fields.len()
        )
    };
    Some(format!(
        "{}: {what}; nothing was measured. Check the export (and its registration), then drop \
         the corrected scan",
        path.display()
    ))
}

/// Step 1: reads what the epoch needs from the store ([`prepare_reads`]) and runs the numerical
/// core ([`prepare_with`]) synchronously, without holding a write lock. For callers that run
/// on a plain thread or a one-shot runtime (the CLI, tests); the daemon calls the two halves
/// itself so that the fit never runs on the async executor.
pub async fn prepare(
    store: &Store,
    cfg: &StructureConfig,
    points: &dyn Replay,
    meta: &EpochMeta,
    reference_points: Option<&dyn Replay>,
) -> Result<Prepared, IngestError> {
    let reads = prepare_reads(store, cfg, &meta.sha256).await?;
    prepare_with(cfg, reads, points, meta, reference_points, None)
}

fn years_between(t0: DateTime<Utc>, t: DateTime<Utc>) -> f64 {
    // Julian years: the unit of "per year" in every trend.
    (t - t0).num_milliseconds() as f64 / (365.25 * 86_400_000.0)
}

/// The outcome of `p`, whose content is the stored epoch `e`'s: nothing is written.
fn duplicate_of(p: &Prepared, e: EpochRow) -> IngestOutcome {
    let sidecar_not_applied = sidecar_not_applied(&p.meta, &e);
    IngestOutcome::Duplicate {
        structure: p.structure.clone(),
        epoch_id: e.id,
        status: e.status,
        file_path: e.file_path,
        error: e.error,
        sidecar_not_applied,
    }
}

/// When `meta`'s file has a sidecar whose values are not those of the stored epoch `stored`
/// of the same content (a corrected water level, a time given after the scan was stored): a
/// note naming the sidecar and each value that differs, stored and given. `None` without a
/// sidecar, or when the sidecar says what is stored.
///
/// A stored epoch is not changed, so such a sidecar is not applied; the note says so, so that
/// the correction is not thought done.
pub fn sidecar_not_applied(meta: &EpochMeta, stored: &EpochRow) -> Option<String> {
    let (sidecar, _) = meta.sidecar.as_ref()?;
    let number = |v: Option<f64>| v.map_or("none".to_string(), |x| x.to_string());
    let text = |v: Option<&str>| v.map_or("none".to_string(), |t| format!("{t:?}"));
    let mut differ = Vec::new();
    if meta.time_source == TimeSource::Sidecar {
        let given = store::ts(meta.acquired_at);
        if given != stored.acquired_at {
            differ.push(format!(
                "acquired_at {given} (stored: {}, from the {})",
                stored.acquired_at, stored.acquired_at_source
            ));
        }
    }
    if meta.water_level_m != stored.water_level_m {
        differ.push(format!(
            "water_level {} (stored: {})",
            number(meta.water_level_m),
            number(stored.water_level_m)
        ));
    }
    if meta.temperature_c != stored.temperature_c {
        differ.push(format!(
            "temperature {} (stored: {})",
            number(meta.temperature_c),
            number(stored.temperature_c)
        ));
    }
    if meta.notes != stored.notes {
        differ.push(format!(
            "notes {} (stored: {})",
            text(meta.notes.as_deref()),
            text(stored.notes.as_deref())
        ));
    }
    if differ.is_empty() {
        return None;
    }
    Some(format!(
        "its sidecar {} says {}: not applied, since epoch {} is stored and a stored epoch is not changed",
        sidecar.display(),
        differ.join(", "),
        stored.id
    ))
}

/// Step 2: writes a prepared epoch inside `tx` (which the caller commits).
pub async fn write(
    tx: &mut StoreTx,
    p: &Prepared,
    batch_rows: usize,
) -> Result<IngestOutcome, IngestError> {
    let now = store::now();
    let s = tx
        .upsert_structure(&p.structure, &p.config_json, &now)
        .await?;
    let duplicate = |e: EpochRow| duplicate_of(p, e);
    if let Some(e) = tx.epoch_by_hash(s.id, &p.meta.sha256).await? {
        if e.accepted() || fails_as_before(p, &e) || matches!(p.work, Work::Duplicate(_)) {
            return Ok(duplicate(e));
        }
        // The content failed before and has a new outcome now: the old row keeps its history
        // (and what refers to it) under a key of its own, which no file's hash can equal.
        tx.rekey_epoch(e.id, &superseded_key(&e)).await?;
        tracing::info!(
            structure = %p.structure,
            old_epoch = e.id,
            "the same content failed before as epoch {}; its new outcome is stored as a new epoch",
            e.id
        );
    }
    let conflict = |reason: String| IngestError::Conflict {
        structure: p.structure.clone(),
        reason,
    };
    if !matches!(p.work, Work::Failed { .. }) && s.reference_epoch_id != p.expected_reference {
        return Err(conflict(format!(
            "the reference changed from {:?} to {:?} while the epoch was processed",
            p.expected_reference, s.reference_epoch_id
        )));
    }
    let m = &p.meta;
    let mut new = NewEpoch {
        structure_id: s.id,
        file_path: m.path.display().to_string(),
        sha256: m.sha256.clone(),
        size_bytes: m.size_bytes,
        point_count: None,
        points_in_fields: None,
        density_per_m2: None,
        acquired_at: store::ts(m.acquired_at),
        acquired_at_source: m.time_source,
        water_level_m: m.water_level_m,
        temperature_c: m.temperature_c,
        notes: m.notes.clone(),
        status: EpochStatus::Accepted,
        error: None,
        parameters_json: p.parameters_json.clone(),
        damwatch_version: VERSION.to_string(),
        reference_epoch_id: p.expected_reference,
        processed_at: now.clone(),
    };
    let mut rows = 0usize;
    let summary = |epoch_id: i64, fit: &EpochFit| IngestSummary {
        structure: p.structure.clone(),
        epoch_id,
        acquired_at: m.acquired_at,
        time_source: m.time_source,
        is_reference: false,
        reference_epoch_id: epoch_id,
        previous_epoch_id: None,
        next_epoch_id: None,
        points: fit.points_read,
        fields: fit.fields.len(),
        usable: fit.fields.iter().filter(|f| f.status.usable()).count(),
        significant: 0,
        trends_ok: 0,
        rows_written: 0,
        c2c_note: None,
    };
    match &p.work {
        Work::Duplicate(e) => Ok(duplicate(e.clone())),
        Work::Failed { error } => {
            new.status = EpochStatus::Failed;
            new.error = Some(error.clone());
            let e = tx.insert_epoch(&new).await?;
            Ok(IngestOutcome::Failed {
                structure: p.structure.clone(),
                epoch_id: e.id,
                error: error.clone(),
            })
        }
        Work::Reference { frame, grid, fit } => {
            if s.frame_json.is_some() {
                return Err(conflict(
                    "another epoch became the reference while this one was processed".into(),
                ));
            }
            new.point_count = Some(fit.points_read);
            new.points_in_fields = Some(fit.points_in_fields);
            new.density_per_m2 = Some(fit.density_per_m2);
            new.reference_epoch_id = None;
            let e = tx.insert_epoch(&new).await?;
            rows += 1;
            rows += tx
                .insert_field_results(e.id, &fit.fields, batch_rows)
                .await?;
            tx.freeze_frame(s.id, frame, grid, e.id, &now).await?;
            rows += 1;
            let mut sum = summary(e.id, fit);
            sum.is_reference = true;
            sum.rows_written = rows;
            Ok(IngestOutcome::Accepted(sum))
        }
        Work::Compared {
            frame,
            grid,
            fit,
            vs_reference,
            c2c_note,
        } => {
            let ref_id = p
                .expected_reference
                .ok_or_else(|| conflict("the structure has no reference".into()))?;
            new.point_count = Some(fit.points_read);
            new.points_in_fields = Some(fit.points_in_fields);
            new.density_per_m2 = Some(fit.density_per_m2);
            let t = std::time::Instant::now();
            let e = tx.insert_epoch(&new).await?;
            rows += 1;
            rows += tx
                .insert_field_results(e.id, &fit.fields, batch_rows)
                .await?;
            let t_results = t.elapsed();
            rows += tx
                .insert_comparisons(
                    e.id,
                    Against::Reference,
                    ref_id,
                    e.id,
                    &vs_reference.fields,
                    batch_rows,
                )
                .await?;
            let t_reference = t.elapsed();
            let opts_fit = AnalysisOptions {
                frame: Default::default(),
                layout: grid.layout.clone(),
                fit: fit.params.clone(),
                compare: p.compare.clone(),
                c2c: false,
            };
            let mut sum = summary(e.id, fit);
            sum.reference_epoch_id = ref_id;
            sum.significant = vs_reference.fields.iter().filter(|f| f.significant).count();
            sum.c2c_note = c2c_note.clone();
            // The previous accepted epoch by acquisition time.
            if let Some(prev) = tx.previous_accepted(&e).await? {
                let prev_fit = epoch_fit(frame, grid, &opts_fit, tx.fit_of(prev.id).await?);
                let step = compare(&prev_fit, fit, &p.compare);
                rows += tx
                    .insert_comparisons(
                        e.id,
                        Against::Previous,
                        prev.id,
                        e.id,
                        &step.fields,
                        batch_rows,
                    )
                    .await?;
                sum.previous_epoch_id = Some(prev.id);
            }
            // A late, older epoch: the one after it now has it as its previous epoch.
            if let Some(next) = tx.next_accepted(&e).await? {
                let next_fit = epoch_fit(frame, grid, &opts_fit, tx.fit_of(next.id).await?);
                let step = compare(fit, &next_fit, &p.compare);
                rows += tx
                    .insert_comparisons(
                        next.id,
                        Against::Previous,
                        e.id,
                        e.id,
                        &step.fields,
                        batch_rows,
                    )
                    .await?;
                sum.next_epoch_id = Some(next.id);
            }
            let t_previous = t.elapsed();
            let (n, ok) =
                update_trends(tx, &s.name, s.id, ref_id, e.id, grid, &now, batch_rows).await?;
            tracing::debug!(
                field_results_s = t_results.as_secs_f64(),
                vs_reference_s = (t_reference - t_results).as_secs_f64(),
                vs_previous_s = (t_previous - t_reference).as_secs_f64(),
                trends_s = (t.elapsed() - t_previous).as_secs_f64(),
                "ingest write timing"
            );
            rows += n;
            sum.trends_ok = ok;
            sum.rows_written = rows;
            Ok(IngestOutcome::Accepted(sum))
        }
    }
}

/// Fields per block of the trend update.
const TREND_BLOCK_FIELDS: usize = 256;

/// The series of the fields `ids` (series field indices), in time order: from each epoch only
/// the values of those fields (found by binary search where the epoch's values are sorted by
/// field, as the store keeps them; by a scan otherwise, `sorted` saying which).
fn block_series(
    epochs: &[(f64, &[SeriesValue], bool)],
    ids: &[Option<u32>],
) -> HashMap<u32, Vec<(f64, [f64; 5])>> {
    let mut want: Vec<u32> = ids.iter().flatten().copied().collect();
    want.sort_unstable();
    want.dedup();
    let mut out: HashMap<u32, Vec<(f64, [f64; 5])>> = HashMap::with_capacity(want.len());
    let (Some(&lo), Some(&hi)) = (want.first(), want.last()) else {
        return out;
    };
    for &(t, values, sorted) in epochs {
        let from = if sorted {
            values.partition_point(|v| v.field < lo)
        } else {
            0
        };
        for v in &values[from..] {
            if sorted && v.field > hi {
                break;
            }
            if want.binary_search(&v.field).is_ok() {
                out.entry(v.field).or_default().push((t, v.values));
            }
        }
    }
    out
}

/// The trend statistics of every field of `grid` over `series` (times in years from `t0`).
fn trend_statistics(
    series: &store::memo::Series,
    grid: &Grid,
    t0: chrono::DateTime<chrono::Utc>,
) -> Result<Vec<NewFieldTrend>, StoreError> {
    // In time order (the series is kept by acquisition time, then id), with times in years,
    // and whether the epoch's values are sorted by field.
    let epochs: Vec<(f64, &[SeriesValue], bool)> = series
        .epochs
        .values()
        .map(|e| {
            let sorted = e.values.windows(2).all(|w| w[0].field < w[1].field);
            let t = years_between(t0, store::parse_ts(&e.acquired_at)?);
            Ok((t, &e.values[..], sorted))
        })
        .collect::<Result<_, StoreError>>()?;
    let field_index: HashMap<&str, u32> = series
        .fields
        .iter()
        .enumerate()
        .map(|(i, f)| (f.as_str(), u32::try_from(i).unwrap_or(u32::MAX)))
        .collect();
    let ids: Vec<Option<u32>> = grid
        .fields
        .iter()
        .map(|d| field_index.get(d.id.as_str()).copied())
        .collect();
    // Theil–Sen and Mann–Kendall grow faster than linearly with the epochs of a field (see
    // `trend`): over years of epochs this is the bulk of the work, and fields are independent.
    // Fields go in blocks: each block gathers its own series from the epochs (whose values are
    // sorted by field), so the series is never held a second time, field by field, for the
    // whole structure (10 000 fields × 10 years of daily epochs are 1.75 GB).
    let trends: Vec<NewFieldTrend> = grid
        .fields
        .par_chunks(TREND_BLOCK_FIELDS)
        .zip(ids.par_chunks(TREND_BLOCK_FIELDS))
        .flat_map_iter(|(defs, ids)| {
            let block = block_series(&epochs, ids);
            let mut ws = trend::TrendWorkspace::new();
            let mut samples: Vec<(f64, f64)> = Vec::new();
            let empty = Vec::new();
            defs.iter()
                .zip(ids)
                .map(|(def, id)| {
                    let s = id.and_then(|i| block.get(&i)).unwrap_or(&empty);
                    // The metrics in the order of Metric::ALL, as the series values are.
                    let stats = std::array::from_fn(|k| {
                        samples.clear();
                        samples.extend(s.iter().map(|(t, v)| (*t, v[k])));
                        let stats = ws.trend(&samples, trend::MIN_EPOCHS);
                        crate::progress::tick();
                        stats
                    });
                    NewFieldTrend {
                        field_id: def.id.clone(),
                        stats,
                    }
                })
                .collect::<Vec<_>>()
        })
        .collect();
    Ok(trends)
}

/// Recomputes the trends of every field and metric over the time-ordered series against
/// `reference_id` and appends them; returns (rows written, fields with a change-N trend).
///
/// The statistics run on a blocking thread (and from there on all cores): over years of
/// epochs they take minutes for a large structure, and the daemon's event loop, which awaits
/// this transaction, must keep running meanwhile (its watchdog pings, its stop signal).
#[allow(clippy::too_many_arguments)]
async fn update_trends(
    tx: &mut StoreTx,
    structure: &str,
    structure_id: i64,
    reference_id: i64,
    computed_at_epoch: i64,
    grid: &Grid,
    now: &str,
    batch_rows: usize,
) -> Result<(usize, usize), IngestError> {
    let reference = tx
        .epoch_by_id(reference_id)
        .await?
        .ok_or_else(|| StoreError::Corrupt(format!("reference epoch {reference_id} is missing")))?;
    let t0 = store::parse_ts(&reference.acquired_at)?;
    let t = std::time::Instant::now();
    let series = tx.series(structure_id, reference_id).await?;
    let t_series = t.elapsed();
    let grid = grid.clone();
    let trends =
        match tokio::task::spawn_blocking(move || trend_statistics(&series, &grid, t0)).await {
            Ok(r) => r?,
            // A panic stays a panic, as it was when this ran inline.
            Err(e) if e.is_panic() => std::panic::resume_unwind(e.into_panic()),
            Err(_) => {
                return Err(IngestError::Conflict {
                    structure: structure.to_string(),
                    reason: "the trend update was cancelled (the runtime is stopping)".into(),
                });
            }
        };
    let ok = trends
        .iter()
        .filter(|t| t.stats[0].status == trend::TrendStatus::Ok)
        .count();
    let t_stats = t.elapsed();
    let n = tx
        .insert_trends(
            structure_id,
            reference_id,
            computed_at_epoch,
            now,
            &reference.acquired_at,
            &trends,
            batch_rows,
        )
        .await?;
    tracing::debug!(
        series_s = t_series.as_secs_f64(),
        statistics_s = (t_stats - t_series).as_secs_f64(),
        insert_s = (t.elapsed() - t_stats).as_secs_f64(),
        "trend update timing"
    );
    Ok((n, ok))
}

/// Prepares, writes and commits one epoch.
pub async fn ingest(
    store: &Store,
    cfg: &StructureConfig,
    points: &dyn Replay,
    meta: &EpochMeta,
    opts: &IngestOptions<'_>,
) -> Result<IngestOutcome, IngestError> {
    let p = prepare(store, cfg, points, meta, opts.reference_points).await?;
    if let Work::Duplicate(e) = &p.work {
        return Ok(duplicate_of(&p, e.clone()));
    }
    let mut tx = store.begin(opts.fail_at.clone()).await?;
    let out = write(&mut tx, &p, opts.batch_rows).await?;
    if matches!(out, IngestOutcome::Duplicate { .. }) {
        tx.rollback().await?;
    } else {
        let t = std::time::Instant::now();
        tx.commit().await?;
        tracing::debug!(commit_s = t.elapsed().as_secs_f64(), "ingest commit timing");
    }
    Ok(out)
}

/// Ingests a file: its metadata (hash, sidecar, acquisition time), the configured reference
/// first when the structure has none yet, and C2C against the reference's kept file. Returns one
/// outcome per epoch ingested (two when the configured reference went first).
pub async fn ingest_file(
    store: &Store,
    cfg: &StructureConfig,
    path: &Path,
    read: &ReadOptions,
) -> Result<Vec<IngestOutcome>, IngestError> {
    let mut out = Vec::new();
    // LAZ, E57 and text are decoded once and spilled for the later passes.
    let points = replay_for(path, read);
    let meta = epoch_meta(path, points.as_ref())?;
    if let Some(ref_path) = &cfg.reference {
        let mut conn = store.conn().await?;
        let has_reference = structures::by_name(&mut conn, &cfg.name)
            .await?
            .is_some_and(|s| s.reference_epoch_id.is_some());
        drop(conn);
        if !has_reference {
            let ref_points = replay_for(ref_path, read);
            let ref_meta = epoch_meta(ref_path, ref_points.as_ref())?;
            if ref_meta.sha256 != meta.sha256 {
                let o = ingest(
                    store,
                    cfg,
                    ref_points.as_ref(),
                    &ref_meta,
                    &IngestOptions::default(),
                )
                .await?;
                let failed = !matches!(o, IngestOutcome::Accepted(_));
                out.push(o);
                if failed {
                    return Err(IngestError::Config {
                        structure: cfg.name.clone(),
                        reason: format!(
                            "the configured reference {} could not be ingested, so {} was not",
                            ref_path.display(),
                            path.display()
                        ),
                    });
                }
            }
        }
    }
    // The reference's file, kept for the C2C detail of changed fields.
    let mut conn = store.conn().await?;
    let reference_id = structures::by_name(&mut conn, &cfg.name)
        .await?
        .and_then(|s| s.reference_epoch_id);
    let ref_epoch = match reference_id {
        Some(r) => epochs::by_id(&mut conn, r).await?,
        None => None,
    };
    drop(conn);
    let ref_cloud = ref_epoch
        .and_then(|e| CheckedReference::default().file(&e))
        .map(|p| replay_once_for(&p, read));
    let opts = IngestOptions {
        reference_points: ref_cloud.as_deref(),
        ..IngestOptions::default()
    };
    out.push(ingest(store, cfg, points.as_ref(), &meta, &opts).await?);
    Ok(out)
}

/// Makes an accepted epoch the structure's reference, recorded with the reason and who did it.
/// Returns the rebaseline id and the old reference.
pub async fn rebaseline(
    store: &Store,
    structure: &str,
    epoch_id: i64,
    reason: &str,
    done_by: &str,
    fail_at: FailAt,
) -> Result<(i64, Option<i64>), IngestError> {
    if reason.trim().is_empty() {
        return Err(IngestError::Refused(
            "rebaseline: --reason must say why (repairs, a new scanner set-up, ...)".into(),
        ));
    }
    let mut tx = store.begin(fail_at).await?;
    let s = tx
        .structure_by_name(structure)
        .await?
        .ok_or_else(|| IngestError::Refused(format!("no structure {structure:?} in the store")))?;
    let e = tx
        .epoch_by_id(epoch_id)
        .await?
        .filter(|e| e.structure_id == s.id)
        .ok_or_else(|| {
            IngestError::Refused(format!(
                "rebaseline: structure {structure} has no epoch {epoch_id}"
            ))
        })?;
    if !e.accepted() {
        return Err(IngestError::Refused(format!(
            "rebaseline: epoch {epoch_id} is {}, only an accepted epoch can be the reference",
            e.status
        )));
    }
    if s.reference_epoch_id == Some(epoch_id) {
        return Err(IngestError::Refused(format!(
            "rebaseline: epoch {epoch_id} already is the reference of {structure}"
        )));
    }
    let now = store::now();
    let id = tx
        .rebaseline(
            s.id,
            s.reference_epoch_id,
            epoch_id,
            reason.trim(),
            done_by,
            &now,
        )
        .await?;
    tx.commit().await?;
    Ok((id, s.reference_epoch_id))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_acquisition_time_more_than_a_day_ahead_is_refused_and_says_where_it_came_from() {
        let now = DateTime::parse_from_rfc3339("2026-12-13T08:00:00Z")
            .unwrap()
            .with_timezone(&Utc);
        let meta = |ahead: TimeDelta, time_source: TimeSource| EpochMeta {
            path: "/srv/damwatch/wall/x.las".into(),
            sha256: String::new(),
            size_bytes: 0,
            acquired_at: now + ahead,
            time_source,
            water_level_m: None,
            temperature_c: None,
            notes: None,
            stamp: None,
            sidecar: None,
        };
        // A local time 14 h east of Greenwich read as UTC, and the day's tolerance itself.
        for ahead in [TimeDelta::hours(-3000), TimeDelta::hours(14), MAX_AHEAD] {
            assert_eq!(
                acquired_in_the_future(&meta(ahead, TimeSource::Name), now),
                None
            );
        }
        let why = acquired_in_the_future(
            &meta(MAX_AHEAD + TimeDelta::seconds(1), TimeSource::Name),
            now,
        )
        .unwrap();
        assert!(
            why.contains("2026-12-14 08:00 UTC (from the file name)")
                && why.contains("after now (2026-12-13 08:00 UTC)"),
            "{why}"
        );
        let why =
            acquired_in_the_future(&meta(TimeDelta::days(400), TimeSource::Sidecar), now).unwrap();
        assert!(why.contains("from the sidecar's acquired_at"), "{why}");
    }

    #[test]
    fn a_file_is_changed_when_rewritten_resized_replaced_or_removed() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("scan.las");
        std::fs::write(&path, b"version A").unwrap();
        let stamp = file_stamp(&path);
        assert!(stamp.is_some());
        assert_eq!(changed_since(&path, stamp), None);
        // No stamp (not from a file): nothing to compare.
        assert_eq!(changed_since(&path, None), None);
        // Same size, new content: the modification time tells (set explicitly, so that a
        // coarse file-system clock cannot hide it).
        let f = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
        f.set_modified(std::time::SystemTime::UNIX_EPOCH).unwrap();
        drop(f);
        let why = changed_since(&path, stamp).unwrap();
        assert!(why.contains("modification time"), "{why}");
        let stamp = file_stamp(&path);
        std::fs::write(&path, b"version A and more").unwrap();
        let why = changed_since(&path, stamp).unwrap();
        assert!(why.contains("size went from 9"), "{why}");
        let stamp = file_stamp(&path);
        let other = dir.path().join("other.las");
        std::fs::write(&other, b"version A and more").unwrap();
        std::fs::rename(&other, &path).unwrap();
        let why = changed_since(&path, stamp).unwrap();
        assert!(why.contains("replaced"), "{why}");
        let stamp = file_stamp(&path);
        std::fs::remove_file(&path).unwrap();
        let why = changed_since(&path, stamp).unwrap();
        assert!(why.contains("removed"), "{why}");
    }

    #[test]
    fn a_sidecar_is_changed_when_it_appears_is_rewritten_replaced_or_removed() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("scan.las");
        std::fs::write(&path, b"points").unwrap();
        assert_eq!(sidecar_version(&path), None);
        assert_eq!(sidecar_changed_since(&path, None), None);
        let stem = dir.path().join("scan.json");
        std::fs::write(&stem, b"{}").unwrap();
        let why = sidecar_changed_since(&path, None).unwrap();
        assert!(why.contains("scan.json appeared"), "{why}");
        let before = sidecar_version(&path).unwrap();
        assert_eq!(before.0, stem);
        assert_eq!(sidecar_changed_since(&path, Some(&before)), None);
        std::fs::write(&stem, br#"{"water_level": 1.5}"#).unwrap();
        let why = sidecar_changed_since(&path, Some(&before)).unwrap();
        assert!(why.contains("scan.json changed"), "{why}");
        // The full form wins over the stem form: another sidecar now.
        let before = sidecar_version(&path).unwrap();
        std::fs::write(dir.path().join("scan.las.json"), b"{}").unwrap();
        let why = sidecar_changed_since(&path, Some(&before)).unwrap();
        assert!(why.contains("scan.las.json now, not"), "{why}");
        let before = sidecar_version(&path).unwrap();
        std::fs::remove_file(dir.path().join("scan.las.json")).unwrap();
        std::fs::remove_file(&stem).unwrap();
        let why = sidecar_changed_since(&path, Some(&before)).unwrap();
        assert!(why.contains("scan.las.json was removed"), "{why}");
    }

    #[test]
    fn times_in_names() {
        let t = time_from_name("dam_2026-12-12T08-00.las").unwrap();
        assert_eq!(store::ts(t), "2026-12-12T08:00:00.000Z");
        let t = time_from_name("scan-2027-01-31T23-59-30-final.laz").unwrap();
        assert_eq!(store::ts(t), "2027-01-31T23:59:30.000Z");
        assert!(time_from_name("scan-2026-13-12T08-00.las").is_none());
        assert!(time_from_name("scan.las").is_none());
        assert!(time_from_name("2026-12-12").is_none());
    }

    #[test]
    fn an_invalid_timestamp_in_a_name_does_not_hide_a_later_valid_one() {
        // An invalid month, then the real time.
        let t = time_from_name("job-2026-13-01T00-00_dam_2026-12-12T08-00.las").unwrap();
        assert_eq!(store::ts(t), "2026-12-12T08:00:00.000Z");
        // An invalid hour and minute.
        let t = time_from_name("2026-12-12T99-99-x-2026-12-13T07-30-15.laz").unwrap();
        assert_eq!(store::ts(t), "2026-12-13T07:30:15.000Z");
        // A day that does not exist in that month (30 February).
        let t = time_from_name("2026-02-30T08-00_2026-03-02T08-00.e57").unwrap();
        assert_eq!(store::ts(t), "2026-03-02T08:00:00.000Z");
        // Invalid seconds: the whole candidate is passed over, not read without them.
        let t = time_from_name("2026-12-12T08-00-61_2026-12-14T09-00.las").unwrap();
        assert_eq!(store::ts(t), "2026-12-14T09:00:00.000Z");
        // Overlapping candidates: a valid time starting inside an invalid one is found.
        let t = time_from_name("19992026-12-12T08-00.las").unwrap();
        assert_eq!(store::ts(t), "2026-12-12T08:00:00.000Z");
        // Only invalid candidates: no time from the name.
        assert!(time_from_name("2026-13-01T00-00_2026-00-10T10-10.las").is_none());
    }

    #[test]
    fn person_times() {
        let t = parse_time("2026-12-12T09:00:00+01:00").unwrap();
        assert_eq!(store::ts(t), "2026-12-12T08:00:00.000Z");
        assert_eq!(
            store::ts(parse_time("2026-12-12 08:00").unwrap()),
            "2026-12-12T08:00:00.000Z"
        );
        assert!(parse_time("yesterday").is_none());
    }
}

/// `damwatch ingest` options.
#[derive(Debug, Clone, clap::Args)]
pub struct IngestArgs {
    /// The scan file (LAS, LAZ, E57, PTX, PTS, PLY or XYZ/CSV). A sidecar `FILE.json` beside it
    /// supplies the acquisition time, water level, temperature and notes.
    pub file: PathBuf,
    /// The configured structure it belongs to.
    #[arg(long)]
    pub structure: String,
    /// ASCII input: zero-based columns of x, y, z, e.g. `1,2,3`.
    #[arg(long, value_delimiter = ',', num_args = 3)]
    pub columns: Option<Vec<usize>>,
}

/// `damwatch rebaseline` options.
#[derive(Debug, Clone, clap::Args)]
pub struct RebaselineArgs {
    /// The structure.
    pub structure: String,
    /// The accepted epoch that becomes the reference: its id, as `report` shows it, or
    /// `latest` (the latest accepted epoch by acquisition time).
    pub epoch: crate::store::report::EpochSel,
    /// Why (repairs, a new scanner set-up, ...): recorded with the change.
    #[arg(long)]
    pub reason: String,
    /// Who (default: $USER).
    #[arg(long)]
    pub by: Option<String>,
}

/// The latest accepted epoch of `structure` by acquisition time.
async fn latest_epoch_of(store: &Store, structure: &str) -> Result<i64, IngestError> {
    let mut conn = store.conn().await?;
    let s = structures::by_name(&mut conn, structure)
        .await?
        .ok_or_else(|| IngestError::Refused(format!("no structure {structure:?} in the store")))?;
    epochs::latest_accepted(&mut conn, s.id)
        .await?
        .map(|e| e.id)
        .ok_or_else(|| {
            IngestError::Refused(format!(
                "rebaseline: structure {structure} has no accepted epoch"
            ))
        })
}

/// Runs `damwatch ingest`.
pub fn run_ingest(config: &Path, args: &IngestArgs) -> anyhow::Result<()> {
    crate::store::report::block_on(async {
        let (cfg, store) = crate::store::report::open_configured(config, true).await?;
        let st = cfg.structure(&args.structure)?;
        let read = ReadOptions {
            xyz_columns: args
                .columns
                .as_ref()
                .and_then(|c| <[usize; 3]>::try_from(c.as_slice()).ok()),
        };
        let outcomes = ingest_file(&store, st, &args.file, &read).await;
        store.close().await;
        let outcomes = outcomes?;
        let mut failed = None;
        for o in &outcomes {
            crate::print_out(&format!("{o}\n"))?;
            match o {
                IngestOutcome::Failed { epoch_id, .. } => failed = Some(*epoch_id),
                // Failing again as the stored epoch did: still a failure to the caller.
                IngestOutcome::Duplicate {
                    epoch_id, status, ..
                } if status != EpochStatus::Accepted.name() => failed = Some(*epoch_id),
                _ => {}
            }
        }
        match failed {
            Some(id) => anyhow::bail!("{}: epoch {id} failed", args.file.display()),
            None => Ok(()),
        }
    })?
}

/// Runs `damwatch rebaseline`.
pub fn run_rebaseline(config: &Path, args: &RebaselineArgs) -> anyhow::Result<()> {
    crate::store::report::block_on(async {
        let (_, store) = crate::store::report::open_configured(config, false).await?;
        let by = args
            .by
            .clone()
            .or_else(|| std::env::var("USER").ok())
            .unwrap_or_else(|| "unknown".into());
        let r = async {
            let epoch = match args.epoch {
                crate::store::report::EpochSel::Id(id) => id,
                crate::store::report::EpochSel::Latest => {
                    latest_epoch_of(&store, &args.structure).await?
                }
            };
            let done = rebaseline(
                &store,
                &args.structure,
                epoch,
                &args.reason,
                &by,
                FailAt::never(),
            )
            .await?;
            Ok::<_, IngestError>((epoch, done))
        }
        .await;
        store.close().await;
        let (epoch, (id, old)) = r?;
        crate::print_out(&format!(
            "{}: epoch {} is the reference now (was {}); rebaseline {id} recorded by {by}: {}\n",
            args.structure,
            epoch,
            old.map_or("none".to_string(), |o| o.to_string()),
            args.reason.trim()
        ))?;
        Ok(())
    })?
}
