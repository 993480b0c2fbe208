//! `damwatch backup`: a consistent copy of the database, taken while the daemon runs.
//!
//! In: the open store and a target (a file, or a folder for dated copies). Out: the copy,
//! checked, and a summary of what it holds.
//!
//! Copying `damwatch.db` with `cp` while the daemon writes can give a torn copy: the database
//! file and its write-ahead log change between the two reads, and a copy without the WAL lacks
//! the last commits. SQLite's `VACUUM INTO` instead writes the database as one read
//! transaction sees it: every epoch is in the copy whole (its field results, comparisons,
//! trends, alerts and emails) or not at all, and the daemon keeps writing meanwhile (WAL
//! readers do not block the writer). The copy is compacted and needs no WAL beside it.
//!
//! The copy is written under a hidden temporary name in the target's folder, then checked
//! (`PRAGMA integrity_check` and `foreign_key_check`, opened read-only), flushed to disk, and
//! only then renamed to its name; a failed or interrupted backup never leaves a file under the
//! backup's name. With a folder as target, the copy is named `damwatch-YYYYMMDDTHHMMSSZ.db`
//! (UTC, so that names sort by time) and `--keep N` removes the oldest such files beyond the
//! newest N, after the new one is in place. Nothing else in the folder is touched, and nothing
//! is ever removed from the database itself.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;
use chrono::{DateTime, Utc};
use sqlx::sqlite::SqliteConnectOptions;
use sqlx::{ConnectOptions, Connection, Row};

use super::Store;

crate::store::from_row! {
    /// A backup as recorded in the database (the `backups` table).
    #[derive(Debug, Clone, PartialEq)]
    pub struct BackupRow {
        /// The copy.
        pub path: String,
        /// Its size, bytes.
        pub size_bytes: i64,
        /// Epochs in it.
        pub epochs: i64,
        /// The newest epoch's processed_at in it.
        pub last_processed_at: Option<String>,
        /// When the backup started (RFC 3339 UTC).
        pub started_at: String,
        /// When its copy was in place (RFC 3339 UTC).
        pub finished_at: String,
    }
}

/// The last backup recorded, if any.
pub async fn last(conn: &mut sqlx::SqliteConnection) -> Result<Option<BackupRow>, sqlx::Error> {
    sqlx::query_as(
        "SELECT path, size_bytes, epochs, last_processed_at, started_at, finished_at \
         FROM backups ORDER BY finished_at DESC, id DESC LIMIT 1",
    )
    .fetch_optional(conn)
    .await
}

/// `damwatch backup` options.
#[derive(Debug, Clone, clap::Args)]
#[command(group = clap::ArgGroup::new("what").required(true).args(["to", "check"]))]
pub struct BackupArgs {
    /// Where to write the copy: a file name (which must not exist), or an existing folder, in
    /// which the copy is named damwatch-YYYYMMDDTHHMMSSZ.db.
    #[arg(long, value_name = "PATH")]
    pub to: Option<PathBuf>,
    /// With a folder as --to: keep only the newest N dated copies there (older
    /// damwatch-*.db files are removed after the new copy is in place).
    #[arg(long, value_name = "N", requires = "to", value_parser = clap::value_parser!(u32).range(1..))]
    pub keep: Option<u32>,
    /// Instead of writing a copy, check an existing one (before restoring it): SQLite's
    /// integrity and foreign-key checks, and what it holds. The configured database is not
    /// opened.
    #[arg(long, value_name = "FILE", conflicts_with = "to")]
    pub check: Option<PathBuf>,
}

/// What a finished backup holds.
#[derive(Debug, Clone, PartialEq)]
pub struct BackupSummary {
    /// The copy.
    pub path: PathBuf,
    /// Its size, bytes.
    pub size_bytes: u64,
    /// Structures in it.
    pub structures: i64,
    /// Epochs in it (accepted, failed and quarantined).
    pub epochs: i64,
    /// Per-field results in it.
    pub field_results: i64,
    /// When the newest epoch in it was processed (`None`: no epoch yet).
    pub last_processed_at: Option<String>,
    /// Older dated copies removed by `--keep`.
    pub removed: Vec<PathBuf>,
}

impl BackupSummary {
    /// What the copy holds, for people: size, counts and the last epoch's processing time.
    pub fn holds(&self) -> String {
        format!(
            "{:.1} MB; structures {}, epochs {}, field results {}{}",
            self.size_bytes as f64 / 1e6,
            self.structures,
            self.epochs,
            self.field_results,
            self.last_processed_at
                .as_deref()
                .map(|t| format!(", last epoch processed at {t}"))
                .unwrap_or_default()
        )
    }
}

/// Why a backup failed; the message names the file.
#[derive(Debug, thiserror::Error)]
pub enum BackupError {
    /// The target cannot be used as asked.
    #[error("{}: {reason}", path.display())]
    Target {
        /// The target.
        path: PathBuf,
        /// Why not.
        reason: String,
    },
    /// SQLite failed writing or checking the copy.
    #[error("{}: {what}: {error}", path.display())]
    Sqlite {
        /// The copy being written or checked.
        path: PathBuf,
        /// The step.
        what: &'static str,
        /// SQLite's error (in the message, not as a source: it would be printed twice).
        error: sqlx::Error,
    },
    /// The copy was written but is not sound (it was removed).
    #[error("{}: the copy failed its check ({reason})", path.display())]
    Check {
        /// The copy.
        path: PathBuf,
        /// What the check reported.
        reason: String,
    },
    /// A file operation on the copy failed.
    #[error("{}: {what}: {error}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The step.
        what: &'static str,
        /// The error (in the message, not as a source: it would be printed twice).
        error: std::io::Error,
    },
}

/// The name of a dated copy taken at `at`.
pub fn dated_name(at: DateTime<Utc>) -> String {
    format!("damwatch-{}.db", at.format("%Y%m%dT%H%M%SZ"))
}

/// True for a name [`dated_name`] makes (the only files `--keep` removes).
fn is_dated_name(name: &str) -> bool {
    let Some(stamp) = name
        .strip_prefix("damwatch-")
        .and_then(|s| s.strip_suffix(".db"))
    else {
        return false;
    };
    stamp.len() == 16
        && stamp.bytes().enumerate().all(|(i, b)| match i {
            8 => b == b'T',
            15 => b == b'Z',
            _ => b.is_ascii_digit(),
        })
}

/// Writes a checked copy of `store`'s database to `args.to` (taken at `now`, which names a
/// dated copy), then applies `--keep`.
pub async fn backup(
    store: &Store,
    args: &BackupArgs,
    now: DateTime<Utc>,
) -> Result<BackupSummary, BackupError> {
    let Some(to) = &args.to else {
        return Err(BackupError::Target {
            path: PathBuf::new(),
            reason: "no --to given".into(),
        });
    };
    let folder_mode = to.is_dir();
    let target = if folder_mode {
        to.join(dated_name(now))
    } else {
        if args.keep.is_some() {
            return Err(BackupError::Target {
                path: to.clone(),
                reason: "--keep needs a folder as --to (it keeps the newest dated copies there)"
                    .into(),
            });
        }
        to.clone()
    };
    if target.exists() {
        return Err(BackupError::Target {
            path: target,
            reason: "exists already: a backup never overwrites a file (name another file, or give a folder)".into(),
        });
    }
    let dir = match target.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    if !dir.is_dir() {
        return Err(BackupError::Target {
            path: target,
            reason: format!("the folder {} does not exist", dir.display()),
        });
    }
    let same = |a: &Path, b: &Path| matches!((a.canonicalize(), b.canonicalize()), (Ok(x), Ok(y)) if x == y);
    if same(&dir, store.path().parent().unwrap_or(Path::new("."))) {
        tracing::warn!(
            folder = %dir.display(),
            "the backup is written beside the database: a failed disk takes both; prefer another disk or machine"
        );
    }
    let Some(file_name) = target.file_name().map(std::ffi::OsStr::to_os_string) else {
        return Err(BackupError::Target {
            path: target,
            reason: "names no file".into(),
        });
    };
    // Recorded and printed with its absolute path: `status` may run from anywhere.
    let dir = dir.canonicalize().unwrap_or(dir);
    let target = dir.join(&file_name);
    let name = file_name.to_string_lossy();
    let tmp = dir.join(format!(".{name}.partial"));
    let result = write_checked(store, &tmp).await;
    let summary = match result {
        Ok(s) => s,
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            return Err(e);
        }
    };
    std::fs::rename(&tmp, &target).map_err(|error| {
        let _ = std::fs::remove_file(&tmp);
        BackupError::Io {
            path: target.clone(),
            what: "renaming the checked copy into place",
            error,
        }
    })?;
    // The rename is durable only once the folder is flushed.
    if let Ok(d) = std::fs::File::open(&dir) {
        let _ = d.sync_all();
    }
    let mut summary = BackupSummary {
        path: target,
        ..summary
    };
    record(store, &summary, now).await;
    if folder_mode && let Some(keep) = args.keep {
        summary.removed = prune(&dir, keep as usize)?;
    }
    Ok(summary)
}

/// Records a finished backup in the database, for `status` and the heartbeat email. A copy
/// that was written and checked but not recorded (the database busy for longer than its
/// timeout) is still a good copy: that is a warning, not a failed backup.
async fn record(store: &Store, s: &BackupSummary, started: DateTime<Utc>) {
    let result = async {
        let mut conn = store.conn().await.map_err(|e| e.to_string())?;
        sqlx::query(
            "INSERT INTO backups (path, size_bytes, epochs, last_processed_at, started_at, \
             finished_at) VALUES (?, ?, ?, ?, ?, ?)",
        )
        .bind(s.path.display().to_string())
        .bind(i64::try_from(s.size_bytes).unwrap_or(i64::MAX))
        .bind(s.epochs)
        .bind(&s.last_processed_at)
        .bind(super::ts(started))
        .bind(super::now())
        .execute(&mut *conn)
        .await
        .map(|_| ())
        .map_err(|e| e.to_string())
    }
    .await;
    if let Err(e) = result {
        tracing::warn!(backup = %s.path.display(), error = %e, "the backup was written and checked but could not be recorded in the database (damwatch status will not show it)");
    }
}

/// `VACUUM INTO tmp`, then the check of the copy and its flush to disk.
async fn write_checked(store: &Store, tmp: &Path) -> Result<BackupSummary, BackupError> {
    let sql_err = |what: &'static str| {
        let path = tmp.to_path_buf();
        move |error| BackupError::Sqlite {
            path: path.clone(),
            what,
            error,
        }
    };
    let Some(tmp_str) = tmp.to_str() else {
        return Err(BackupError::Target {
            path: tmp.to_path_buf(),
            reason: "the path is not UTF-8, which SQLite needs".into(),
        });
    };
    if tmp.exists() {
        // Left by an interrupted backup: never a backup under its real name.
        std::fs::remove_file(tmp).map_err(|error| BackupError::Io {
            path: tmp.to_path_buf(),
            what: "removing an interrupted earlier copy",
            error,
        })?;
    }
    {
        let mut conn = store.conn().await.map_err(|e| BackupError::Target {
            path: store.path().to_path_buf(),
            reason: format!("cannot use the database: {e}"),
        })?;
        sqlx::query("VACUUM INTO ?")
            .bind(tmp_str)
            .execute(&mut *conn)
            .await
            .map_err(sql_err("writing the copy (VACUUM INTO)"))?;
    }
    let summary = check_copy(tmp).await?;
    let f = std::fs::File::open(tmp).map_err(|error| BackupError::Io {
        path: tmp.to_path_buf(),
        what: "opening the copy to flush it",
        error,
    })?;
    f.sync_all().map_err(|error| BackupError::Io {
        path: tmp.to_path_buf(),
        what: "flushing the copy to disk",
        error,
    })?;
    // (Its size is the checked file's, read by `check_copy`.)
    Ok(summary)
}

/// Opens `path` read-only and checks it: SQLite's integrity check and foreign-key check, then
/// what it holds. A copy that fails is reported as [`BackupError::Check`].
pub async fn check_copy(path: &Path) -> Result<BackupSummary, BackupError> {
    let sql_err = |what: &'static str| {
        let path = path.to_path_buf();
        move |error| BackupError::Sqlite {
            path: path.clone(),
            what,
            error,
        }
    };
    let mut conn = SqliteConnectOptions::new()
        .filename(path)
        .read_only(true)
        .connect()
        .await
        .map_err(sql_err("opening the copy"))?;
    let integrity: Vec<String> = sqlx::query_scalar("PRAGMA integrity_check")
        .fetch_all(&mut conn)
        .await
        .map_err(sql_err("checking the copy (integrity_check)"))?;
    if integrity != ["ok"] {
        let _ = conn.close().await;
        return Err(BackupError::Check {
            path: path.to_path_buf(),
            reason: integrity.into_iter().take(5).collect::<Vec<_>>().join("; "),
        });
    }
    let broken = sqlx::query("PRAGMA foreign_key_check")
        .fetch_all(&mut conn)
        .await
        .map_err(sql_err("checking the copy (foreign_key_check)"))?;
    if !broken.is_empty() {
        let _ = conn.close().await;
        return Err(BackupError::Check {
            path: path.to_path_buf(),
            reason: format!("{} rows refer to rows that are missing", broken.len()),
        });
    }
    let tables: Vec<String> = sqlx::query_scalar(
        "SELECT name FROM sqlite_master WHERE type = 'table' \
         AND name IN ('structures', 'epochs', 'field_results')",
    )
    .fetch_all(&mut conn)
    .await
    .map_err(sql_err("reading the copy"))?;
    if tables.len() != 3 {
        let _ = conn.close().await;
        return Err(BackupError::Check {
            path: path.to_path_buf(),
            reason:
                "not a damwatch database: it has no structures, epochs and field_results tables"
                    .into(),
        });
    }
    let structures: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM structures")
        .fetch_one(&mut conn)
        .await
        .map_err(sql_err("reading the copy"))?;
    let row = sqlx::query("SELECT COUNT(*), MAX(processed_at) FROM epochs")
        .fetch_one(&mut conn)
        .await
        .map_err(sql_err("reading the copy"))?;
    let field_results: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM field_results")
        .fetch_one(&mut conn)
        .await
        .map_err(sql_err("reading the copy"))?;
    let _ = conn.close().await;
    Ok(BackupSummary {
        path: path.to_path_buf(),
        size_bytes: std::fs::metadata(path).map(|m| m.len()).unwrap_or(0),
        structures,
        epochs: row.get(0),
        field_results,
        last_processed_at: row.get(1),
        removed: Vec::new(),
    })
}

/// Removes the oldest dated copies in `dir` beyond the newest `keep`; returns what it removed.
fn prune(dir: &Path, keep: usize) -> Result<Vec<PathBuf>, BackupError> {
    let io = |what: &'static str| {
        let path = dir.to_path_buf();
        move |error| BackupError::Io {
            path: path.clone(),
            what,
            error,
        }
    };
    let mut dated: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io("listing the backup folder"))?
        .filter_map(Result::ok)
        .filter(|e| e.file_type().is_ok_and(|t| t.is_file()))
        .filter(|e| e.file_name().to_str().is_some_and(is_dated_name))
        .map(|e| e.path())
        .collect();
    // The names sort by time (fixed-width UTC stamps): newest last.
    dated.sort();
    let excess = dated.len().saturating_sub(keep);
    let mut removed = Vec::new();
    for old in dated.into_iter().take(excess) {
        std::fs::remove_file(&old).map_err(io("removing an old copy"))?;
        removed.push(old);
    }
    Ok(removed)
}

/// Runs `damwatch backup`.
pub fn run_backup(config: &Path, args: &BackupArgs) -> anyhow::Result<()> {
    super::report::block_on(async {
        if let Some(copy) = &args.check {
            if !copy.is_file() {
                anyhow::bail!("{}: no such file", copy.display());
            }
            let s = check_copy(copy).await?;
            crate::print_out(&format!(
                "{}: integrity ok ({})\n",
                copy.display(),
                s.holds()
            ))?;
            return Ok(());
        }
        let (_, store) = super::report::open_configured(config, false).await?;
        let started = Instant::now();
        let s = backup(&store, args, Utc::now()).await.with_context(|| {
            format!(
                "backup to {} failed",
                args.to.as_deref().unwrap_or(Path::new("")).display()
            )
        })?;
        store.close().await;
        crate::print_out(&format!(
            "backup written: {} ({}); integrity ok; {:.1} s\n",
            s.path.display(),
            s.holds(),
            started.elapsed().as_secs_f64()
        ))?;
        for r in &s.removed {
            crate::print_out(&format!("removed the older copy {}\n", r.display()))?;
        }
        Ok(())
    })?
}

#[cfg(test)]
mod tests {
    use super::*;
    use chrono::TimeZone;

    #[test]
    fn dated_names_sort_by_time_and_only_they_are_pruned() {
        let a = dated_name(Utc.with_ymd_and_hms(2026, 1, 2, 3, 4, 5).unwrap());
        assert_eq!(a, "damwatch-20260102T030405Z.db");
        let b = dated_name(Utc.with_ymd_and_hms(2026, 11, 2, 3, 4, 5).unwrap());
        assert!(a < b);
        assert!(is_dated_name(&a) && is_dated_name(&b));
        for other in [
            "damwatch.db",
            "damwatch-20260102T030405Z.db-wal",
            "damwatch-2026010XT030405Z.db",
            "damwatch-20260102T030405.db",
            ".damwatch-20260102T030405Z.db.partial",
            "notes.txt",
        ] {
            assert!(!is_dated_name(other), "{other}");
        }
        let dir = tempfile::tempdir().unwrap();
        for n in [
            "damwatch-20260101T000000Z.db",
            "damwatch-20260103T000000Z.db",
            "damwatch-20260102T000000Z.db",
            "damwatch.db",
            "notes.txt",
        ] {
            std::fs::write(dir.path().join(n), b"x").unwrap();
        }
        let removed = prune(dir.path(), 2).unwrap();
        assert_eq!(
            removed,
            vec![dir.path().join("damwatch-20260101T000000Z.db")]
        );
        let mut left: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        left.sort();
        assert_eq!(
            left,
            [
                "damwatch-20260102T000000Z.db",
                "damwatch-20260103T000000Z.db",
                "damwatch.db",
                "notes.txt"
            ]
        );
    }
}
