//! Files the daemon began to process, so that a file that kills the daemon is set aside.
//!
//! A file whose processing panics is failed and quarantined like a broken one (the panic is
//! caught). A file that kills the whole process cannot be caught that way: a hang that stops
//! the watchdog pings (systemd then kills the daemon), memory the kernel's out-of-memory killer
//! ends, a fault outside Rust's unwinding. After a restart the daemon would take the same file
//! first again and die again; after five such failures in ten minutes systemd stops restarting
//! it, and then no structure is monitored any more.
//!
//! So a row is committed before a file is read ([`begin`]) and deleted when its processing
//! ends, whatever the outcome ([`end`]), or when the daemon stops cleanly in the middle of it;
//! a final outcome (stored, failed, duplicate) removes the rows of earlier deaths on the file
//! as well. A row left by another run marks a run that died on that file. Once the file
//! (same path, size and modification time) has [`STOPS_BEFORE_SET_ASIDE`] such rows, the
//! daemon records it as a failed epoch and quarantines it without reading it (the "epoch
//! failed" alert names the reason), and the rows are kept with that epoch ([`set_aside`]).
//! A configured reference is set aside the same way but stays where it is; while it is
//! unchanged, later starts find it set aside ([`set_aside_before`]) and do not read it again.
//!
//! A run is the process id and its start time ([`run_id`]); rows of the running daemon are
//! never counted, so a row whose delete failed (the disk full at that moment) cannot make a
//! file look fatal. A clean stop deletes the run's rows ([`end_run`]).

use std::sync::OnceLock;

use chrono::{DateTime, Utc};
use sqlx::SqliteConnection;

use super::{SqlContext, StoreError};

/// Runs that died on a file before it is set aside: one death may be a power cut or a kill
/// from outside while the file was being read; two on the same file are the file.
pub const STOPS_BEFORE_SET_ASIDE: usize = 2;

/// This process's run: its id and start time (`4242@2026-12-13T19:00:00.000Z`).
pub fn run_id() -> &'static str {
    static RUN: OnceLock<String> = OnceLock::new();
    RUN.get_or_init(|| format!("{}@{}", std::process::id(), super::now()))
}

/// A file as it is when an attempt begins.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FileIdentity {
    /// The structure's name.
    pub structure: String,
    /// The file's path, as the daemon found it.
    pub path: String,
    /// Its size, bytes.
    pub size_bytes: u64,
    /// Its modification time (RFC 3339 UTC, nanoseconds).
    pub mtime: String,
}

impl FileIdentity {
    /// The identity of `path` now; `None` when its metadata cannot be read (processing then
    /// reports the file's own error).
    pub fn of(structure: &str, path: &std::path::Path) -> Option<Self> {
        let md = std::fs::metadata(path).ok()?;
        let mtime: DateTime<Utc> = md.modified().ok()?.into();
        Some(FileIdentity {
            structure: structure.to_string(),
            path: path.display().to_string(),
            size_bytes: md.len(),
            mtime: mtime.to_rfc3339_opts(chrono::SecondsFormat::Nanos, true),
        })
    }
}

/// An earlier run that died on a file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Stop {
    /// The attempt's row.
    pub id: i64,
    /// The file (column `file_path`).
    pub path: String,
    /// When that run began processing the file.
    pub started_at: String,
    /// That run ([`run_id`]).
    pub run: String,
}

impl<'r> sqlx::FromRow<'r, sqlx::sqlite::SqliteRow> for Stop {
    fn from_row(row: &'r sqlx::sqlite::SqliteRow) -> Result<Self, sqlx::Error> {
        use sqlx::Row as _;
        Ok(Stop {
            id: row.try_get("id")?,
            path: row.try_get("file_path")?,
            started_at: row.try_get("started_at")?,
            run: row.try_get("run")?,
        })
    }
}

/// Records that this run begins processing `file`; returns the attempt's row and the earlier
/// runs that died on the same file (same path, size and modification time) and were not yet
/// settled by [`set_aside`]. Committed at once (one statement, outside any transaction).
pub async fn begin(
    conn: &mut SqliteConnection,
    file: &FileIdentity,
    now: &str,
) -> Result<(i64, Vec<Stop>), StoreError> {
    let stops: Vec<Stop> = sqlx::query_as(
        "SELECT id, file_path, started_at, run FROM file_attempts \
         WHERE structure = ? AND file_path = ? AND size_bytes = ? AND mtime = ? \
         AND run <> ? AND failed_epoch_id IS NULL ORDER BY id",
    )
    .bind(&file.structure)
    .bind(&file.path)
    .bind(i64::try_from(file.size_bytes).unwrap_or(i64::MAX))
    .bind(&file.mtime)
    .bind(run_id())
    .fetch_all(&mut *conn)
    .await
    .ctx("reading earlier attempts of a file")?;
    let id: i64 = sqlx::query_scalar(
        "INSERT INTO file_attempts (structure, file_path, size_bytes, mtime, run, started_at) \
         VALUES (?, ?, ?, ?, ?, ?) RETURNING id",
    )
    .bind(&file.structure)
    .bind(&file.path)
    .bind(i64::try_from(file.size_bytes).unwrap_or(i64::MAX))
    .bind(&file.mtime)
    .bind(run_id())
    .bind(now)
    .fetch_one(&mut *conn)
    .await
    .ctx("recording the attempt of a file")?;
    Ok((id, stops))
}

/// The attempt `id` ended. With `done` (the file reached a final outcome: stored, failed or
/// found to be a duplicate), the deaths of earlier runs on that same file are removed too: they
/// are over. Without it (the file changed, was unreadable for now, or the database failed),
/// they still count at the next attempt.
pub async fn end(
    conn: &mut SqliteConnection,
    id: i64,
    done: Option<&FileIdentity>,
) -> Result<(), StoreError> {
    sqlx::query("DELETE FROM file_attempts WHERE id = ? AND failed_epoch_id IS NULL")
        .bind(id)
        .execute(&mut *conn)
        .await
        .ctx("ending the attempt of a file")?;
    if let Some(file) = done {
        sqlx::query(
            "DELETE FROM file_attempts WHERE structure = ? AND file_path = ? AND size_bytes = ? \
             AND mtime = ? AND failed_epoch_id IS NULL",
        )
        .bind(&file.structure)
        .bind(&file.path)
        .bind(i64::try_from(file.size_bytes).unwrap_or(i64::MAX))
        .bind(&file.mtime)
        .execute(&mut *conn)
        .await
        .ctx("ending the earlier attempts of a file")?;
    }
    Ok(())
}

/// A clean stop: deletes every unsettled attempt of this run (the file in hand, if any, and
/// any whose [`end`] failed).
pub async fn end_run(conn: &mut SqliteConnection) -> Result<u64, StoreError> {
    let r = sqlx::query("DELETE FROM file_attempts WHERE run = ? AND failed_epoch_id IS NULL")
        .bind(run_id())
        .execute(&mut *conn)
        .await
        .ctx("ending this run's attempts")?;
    Ok(r.rows_affected())
}

/// The file of `stops` was recorded as the failed epoch `epoch_id`: its rows are kept with it.
pub async fn set_aside(
    conn: &mut SqliteConnection,
    stops: &[Stop],
    epoch_id: i64,
) -> Result<(), StoreError> {
    for s in stops {
        sqlx::query("UPDATE file_attempts SET failed_epoch_id = ? WHERE id = ?")
            .bind(epoch_id)
            .bind(s.id)
            .execute(&mut *conn)
            .await
            .ctx("settling the attempts of a set-aside file")?;
    }
    Ok(())
}

/// Attempts of `structure` left by earlier runs and not settled: each is a run that died
/// while processing that file (logged at start).
pub async fn left_over(
    conn: &mut SqliteConnection,
    structure: &str,
) -> Result<Vec<Stop>, StoreError> {
    sqlx::query_as(
        "SELECT id, file_path, started_at, run FROM file_attempts \
         WHERE structure = ? AND run <> ? AND failed_epoch_id IS NULL ORDER BY id",
    )
    .bind(structure)
    .bind(run_id())
    .fetch_all(&mut *conn)
    .await
    .ctx("reading attempts left by earlier runs")
}

/// The deaths kept with the latest failed epoch `file` (this very version of it) was set aside
/// as; empty when it never was. A dropped file set aside is moved to quarantine, so this only
/// matters for a configured reference, which stays where it is: while it is unchanged, it is
/// not read again at the next start (it would kill the daemon twice more first).
pub async fn set_aside_before(
    conn: &mut SqliteConnection,
    file: &FileIdentity,
) -> Result<Vec<Stop>, StoreError> {
    let size = i64::try_from(file.size_bytes).unwrap_or(i64::MAX);
    sqlx::query_as(
        "SELECT id, file_path, started_at, run FROM file_attempts \
         WHERE structure = ? AND file_path = ? AND size_bytes = ? AND mtime = ? \
         AND failed_epoch_id = (SELECT MAX(failed_epoch_id) FROM file_attempts \
         WHERE structure = ? AND file_path = ? AND size_bytes = ? AND mtime = ?) ORDER BY id",
    )
    .bind(&file.structure)
    .bind(&file.path)
    .bind(size)
    .bind(&file.mtime)
    .bind(&file.structure)
    .bind(&file.path)
    .bind(size)
    .bind(&file.mtime)
    .fetch_all(&mut *conn)
    .await
    .ctx("reading whether a file was set aside")
}

/// The reason recorded for a file set aside after `stops`: a dropped one (`dropped`), moved
/// to quarantine, or a configured reference, left where it is.
pub fn reason(stops: &[Stop], dropped: bool) -> String {
    let when: Vec<&str> = stops.iter().map(|s| s.started_at.as_str()).collect();
    let after = if dropped {
        "after a fix, move the file back into the drop folder"
    } else {
        "the structure is not monitored meanwhile. While the file stays as it is, it is not \
         read again; after a fix (or with more memory for the service), replace the file or \
         give it a new modification time (touch it), and it is read at the next rescan"
    };
    format!(
        "damwatch stopped {} times while processing this file (runs that began it at {}): \
         killed by systemd's watchdog for making no progress, by the out-of-memory killer, or a \
         crash. The file is set aside without being read again, so that the other scans are \
         processed. This is a fault of damwatch: please report it with this file and the \
         journal (journalctl -u damwatch); {after}",
        stops.len(),
        when.join(", ")
    )
}
