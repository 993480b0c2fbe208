//! One epoch file, from a complete file in the drop folder to one committed transaction.
//!
//! In: the path of a complete file and its structure's configuration. Out: the epoch's rows
//! (results, trends or a failed epoch), the alert states and transitions they cause and the
//! outbox row of the email reporting them, all in **one** transaction; then the file is kept,
//! archived or quarantined (with `NAME.error.txt`). The numerical work (reading and fitting)
//! runs on a blocking thread (`spawn_blocking`), never on the async executor; the database
//! reads it needs run before it, on the executor, and the write is async.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context as _;
use chrono::{DateTime, Utc};
use lettre::message::Mailbox;
use sqlx::SqliteConnection;
use tracing::{info, warn};

use crate::alert::mail::{
    Composed, FieldSummary, MailInput, Picture, RecipientLists, TimeMailInput, compose,
    compose_time_driven,
};
use crate::alert::rules::{
    self, AlertState, EpochInput, EpochOutcome, Evaluation, FieldInput, Phase,
};
use crate::alert::smtp::Smtp;
use crate::cloud::ReadOptions;
use crate::cloud::spill::{replay_for, replay_once_for};
use crate::config::{OnDone, StructureConfig};
use crate::ingest::{self, IngestOutcome, Prepared};
use crate::store::alerts::NewOutbox;
use crate::store::attempts::{self, FileIdentity, STOPS_BEFORE_SET_ASIDE, Stop};
use crate::store::results::{self, Against};
use crate::store::{self, EpochStatus, NewEpoch, Store, StoreTx, report, trends};

/// What one structure's worker needs.
#[derive(Debug, Clone)]
pub struct Pipeline {
    /// The database.
    pub store: Store,
    /// The structure.
    pub structure: Arc<StructureConfig>,
    /// The validated `[smtp]` (None: alerts are recorded, no email is queued).
    pub smtp: Option<Arc<Smtp>>,
    /// Keep or archive processed files.
    pub on_done: OnDone,
    /// The database file and `[store] min_free_mb`, for the disk-low check of the time-driven
    /// ticks, which then checks the temporary directory's space too (`None`: neither checked).
    pub disk: Option<(PathBuf, u64)>,
    /// The reference's file as last checked against its stored hash (for C2C).
    pub checked_reference: Arc<ingest::CheckedReference>,
    /// Files whose reading the operating system failed, with the attempts so far.
    pub read_failures: Arc<ReadFailures>,
    /// `[store] backup_every`: the time-driven checks raise `system:backup_stale` when the
    /// last recorded backup is older than 1.5 × this (`None`: not checked).
    pub backup_every: Option<std::time::Duration>,
    /// The drop folder as the time-driven checks watch it (`None`: not checked).
    pub drop_watch: Option<Arc<DropWatch>>,
}

/// How long the drop-folder check waits for the folder to answer.
pub const DROP_CHECK_LIMIT: std::time::Duration = std::time::Duration::from_secs(10);

/// The drop folder as the time-driven checks watch it, for `system:drop_unreadable`
/// ([`rules::SYSTEM_DROP_UNREADABLE`]): the folder, the file system it was on when the daemon
/// started, and how many checks in a row found it wrong (the alert fires at the second, so
/// that a network mount's blip of a few seconds does not raise it).
#[derive(Debug)]
pub struct DropWatch {
    /// The folder.
    pub dir: PathBuf,
    /// Its file system (`st_dev`) when the daemon started.
    pub device: Option<u64>,
    bad_checks: std::sync::atomic::AtomicU32,
    /// A probe that did not answer within [`DROP_CHECK_LIMIT`] and still runs (a hung mount):
    /// the next check waits for it again instead of starting another, so that a mount hung for
    /// weeks holds one blocking thread, not one per check.
    probe: tokio::sync::Mutex<Option<tokio::task::JoinHandle<Option<String>>>>,
}

impl DropWatch {
    /// Watches `dir` from now on.
    pub fn at_start(dir: &Path) -> Self {
        use std::os::unix::fs::MetadataExt as _;
        DropWatch {
            dir: dir.to_path_buf(),
            device: std::fs::metadata(dir).ok().map(|m| m.dev()),
            bad_checks: Default::default(),
            probe: Default::default(),
        }
    }

    /// What is wrong with the folder now, said as the end of "the drop folder DIR ...", or
    /// `None`. Asked on a blocking thread, and given up on after [`DROP_CHECK_LIMIT`]: a network
    /// mount that hangs must not hang the daemon.
    pub async fn problem(&self) -> Option<String> {
        let mut slot = self.probe.lock().await;
        let mut probe = match slot.take() {
            Some(hung) if !hung.is_finished() => hung,
            _ => self.spawn_probe(),
        };
        match tokio::time::timeout(DROP_CHECK_LIMIT, &mut probe).await {
            Ok(Ok(p)) => p,
            Ok(Err(e)) => Some(format!("could not be checked: {e}")),
            Err(_) => {
                *slot = Some(probe);
                Some(format!(
                    "did not answer within {} s (a network mount that hangs?)",
                    DROP_CHECK_LIMIT.as_secs()
                ))
            }
        }
    }

    /// The check itself, on a blocking thread.
    fn spawn_probe(&self) -> tokio::task::JoinHandle<Option<String>> {
        let (dir, device) = (self.dir.clone(), self.device);
        tokio::task::spawn_blocking(move || {
            use std::os::unix::fs::MetadataExt as _;
            let m = match std::fs::metadata(&dir) {
                Ok(m) => m,
                Err(e) => return Some(format!("cannot be read: {e}")),
            };
            if !m.is_dir() {
                return Some("is not a folder any more".to_string());
            }
            if let Err(e) = std::fs::read_dir(&dir) {
                return Some(format!("cannot be read: {e}"));
            }
            let dev = |d: u64| format!("{}:{}", rustix::fs::major(d), rustix::fs::minor(d));
            match device {
                Some(was) if m.dev() != was => Some(format!(
                    "is on another file system than when damwatch started (device {}, was {}): \
                     a network mount was lost or replaced, and scans written to the mount are \
                     not seen here. Mount it again, then restart damwatch",
                    dev(m.dev()),
                    dev(was)
                )),
                _ => None,
            }
        })
    }

    /// [`DropWatch::problem`], counted: only a problem found at two checks in a row is
    /// returned.
    pub async fn lasting_problem(&self) -> Option<String> {
        use std::sync::atomic::Ordering;
        match self.problem().await {
            Some(p) => {
                let n = self.bad_checks.fetch_add(1, Ordering::Relaxed) + 1;
                if n < 2 {
                    warn!(folder = %self.dir.display(), problem = %p, "drop folder check failed; an alert follows if the next check fails too");
                    return None;
                }
                Some(p)
            }
            None => {
                self.bad_checks.store(0, Ordering::Relaxed);
                None
            }
        }
    }
}

/// How many times a file is read when the operating system fails the read (a permission the
/// uploader sets after copying, a network file system that went away, a disk's read error)
/// before it is failed and quarantined: once when it is offered, and again at each of the next
/// rescans (`rescan_every` apart). Such a read says nothing about the scan; a brief fault then
/// costs no false "epoch failed" alert, and a lasting one is still reported.
pub const READ_ATTEMPTS: u32 = 3;

/// The attempts of files whose reading the operating system failed (see [`READ_ATTEMPTS`]), in
/// memory: a restart starts counting again.
#[derive(Debug, Default)]
pub struct ReadFailures(std::sync::Mutex<std::collections::HashMap<PathBuf, u32>>);

impl ReadFailures {
    /// Counts a failed read of `path`; returns the attempt number (1 for the first).
    fn count(&self, path: &Path) -> u32 {
        let mut m = self
            .0
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let n = m.entry(path.to_path_buf()).or_insert(0);
        *n += 1;
        *n
    }

    /// Forgets `path` (it was read, or it was failed, or it is gone).
    pub fn clear(&self, path: &Path) {
        self.0
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .remove(path);
    }
}

/// Epochs of headroom the disk-low check asks for, at the database's mean growth per epoch.
pub const DISK_EPOCHS_AHEAD: u64 = 30;

/// Free space of the filesystem holding `db`, against what it should have: at least
/// `min_free_mb` MiB, and at least [`DISK_EPOCHS_AHEAD`] epochs at the mean size per accepted
/// epoch of the database (and its WAL) so far. `None` when the filesystem cannot be asked (the
/// check is then skipped, and said so in the log).
async fn disk_space(
    conn: &mut SqliteConnection,
    db: &Path,
    min_free_mb: u64,
) -> anyhow::Result<Option<rules::DiskSpace>> {
    let dir = db
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let Some(free_bytes) = free_bytes(dir, "the disk-low check") else {
        return Ok(None);
    };
    let size = |p: &Path| std::fs::metadata(p).map_or(0, |m| m.len());
    let mut wal = db.as_os_str().to_owned();
    wal.push("-wal");
    let db_bytes = size(db) + size(Path::new(&wal));
    let epochs: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM epochs WHERE status = 'accepted'")
        .fetch_one(&mut *conn)
        .await
        .context("counting the accepted epochs")?;
    let per_epoch = db_bytes / u64::try_from(epochs.max(1)).unwrap_or(1);
    let needed_bytes = min_free_mb
        .saturating_mul(1 << 20)
        .max(per_epoch.saturating_mul(DISK_EPOCHS_AHEAD));
    Ok(Some(rules::DiskSpace {
        free_bytes,
        needed_bytes,
    }))
}

/// Bytes the temporary copy of a scan takes per point: x, y, z as f64 (the chunk headers add
/// 8 bytes per 65 536 points).
pub const SPILL_BYTES_PER_POINT: u64 = 24;

/// The bytes the temporary copy of a scan of `points` points needs, with 5 % to spare.
pub fn spill_needed_bytes(points: u64) -> u64 {
    let b = points.saturating_mul(SPILL_BYTES_PER_POINT);
    b.saturating_add(b / 20)
}

/// Free space of the filesystem holding `tmp` (the temporary directory scans are decoded into),
/// against what the largest accepted scan of the structure that was decoded there needs again
/// (every format but LAS, judged by the file's name). `None` when no such scan was accepted
/// yet, or the filesystem cannot be asked (said so in the log).
async fn tmp_space(
    conn: &mut SqliteConnection,
    structure_id: i64,
    tmp: &Path,
) -> anyhow::Result<Option<(PathBuf, rules::DiskSpace)>> {
    let largest: Option<i64> = sqlx::query_scalar(
        "SELECT MAX(point_count) FROM epochs WHERE structure_id = ? AND status = 'accepted' \
         AND LOWER(file_path) NOT LIKE '%.las'",
    )
    .bind(structure_id)
    .fetch_one(&mut *conn)
    .await
    .context("reading the largest decoded scan")?;
    let Some(points) = largest.and_then(|n| u64::try_from(n).ok()) else {
        return Ok(None);
    };
    let Some(free_bytes) = free_bytes(tmp, "the temporary-space check") else {
        return Ok(None);
    };
    Ok(Some((
        tmp.to_path_buf(),
        rules::DiskSpace {
            free_bytes,
            needed_bytes: spill_needed_bytes(points),
        },
    )))
}

/// Bytes available to the daemon on the filesystem of `dir`; `None`, said in the log with the
/// `check` that is then skipped, when the filesystem cannot be asked.
fn free_bytes(dir: &Path, check: &str) -> Option<u64> {
    match rustix::fs::statvfs(dir) {
        Ok(st) => Some(st.f_bavail.saturating_mul(st.f_frsize)),
        Err(e) => {
            warn!(path = %dir.display(), error = %e, "cannot read the free space; {check} is skipped");
            None
        }
    }
}

/// How a file ended.
#[derive(Debug, Clone, PartialEq)]
pub enum FileOutcome {
    /// Stored as an accepted epoch.
    Accepted {
        /// The epoch.
        epoch_id: i64,
        /// Emails queued (0 or 1).
        emails: usize,
    },
    /// Its content was processed before: nothing written.
    Duplicate {
        /// The existing epoch.
        epoch_id: i64,
    },
    /// The file changed while it was being read (rewritten in place, appended to, replaced):
    /// nothing was stored and the file stays, to be read again once it is stable.
    Changed {
        /// What changed.
        reason: String,
    },
    /// The operating system failed a read of the file (attempt `attempt` of
    /// [`READ_ATTEMPTS`]): nothing was stored and the file stays, to be read again at the next
    /// rescan. The last attempt gives [`FileOutcome::Failed`] instead.
    Unread {
        /// The error, naming the file.
        reason: String,
        /// This attempt's number, from 1.
        attempt: u32,
    },
    /// Failed: recorded, quarantined, a system alert raised.
    Failed {
        /// The failed epoch.
        epoch_id: i64,
        /// Why.
        reason: String,
    },
}

enum Prep {
    Ready(Box<Prepared>),
    Unreadable {
        sha256: String,
        size: u64,
        reason: String,
    },
}

/// Why a file is not processed now but offered again later, with nothing stored.
enum Later {
    /// It changed while it was read (see [`ingest::changed_since`]): why.
    Changed(String),
    /// The operating system failed a read of it (see [`READ_ATTEMPTS`]).
    Unread {
        /// The error, naming the file.
        reason: String,
        /// The attempt's number, from 1.
        attempt: u32,
    },
}

impl Pipeline {
    /// Processes one complete file; only database problems are errors (the file stays where
    /// it is and is tried again later).
    ///
    /// The attempt is recorded first ([`store::attempts`]): a file on which earlier runs of
    /// the daemon died [`STOPS_BEFORE_SET_ASIDE`] times is recorded as a failed epoch and
    /// quarantined without being read again.
    pub async fn process(&self, path: &Path) -> anyhow::Result<FileOutcome> {
        self.guarded(path, true).await
    }

    /// [`Self::process_at`] with its attempt recorded (see [`store::attempts`]). A file on
    /// which the daemon died too often is set aside: recorded as a failed epoch without being
    /// read. A dropped file (`dropped`) is then quarantined; a configured reference stays
    /// where it is, and while it is unchanged later starts find it set aside and do not read
    /// it again (its structure is held, the others are monitored).
    async fn guarded(&self, path: &Path, dropped: bool) -> anyhow::Result<FileOutcome> {
        let Some(file) = FileIdentity::of(&self.structure.name, path) else {
            // Gone or unreadable metadata: processing says which, nothing to guard.
            return self.process_at(path, dropped, None).await;
        };
        let (attempt, stops, earlier) = {
            let mut conn = self.store.conn().await?;
            let (attempt, stops) = attempts::begin(&mut conn, &file, &store::now()).await?;
            let earlier = if dropped || stops.len() >= STOPS_BEFORE_SET_ASIDE {
                Vec::new()
            } else {
                attempts::set_aside_before(&mut conn, &file).await?
            };
            (attempt, stops, earlier)
        };
        let set_aside = if stops.len() >= STOPS_BEFORE_SET_ASIDE {
            Some(stops.as_slice())
        } else {
            (!earlier.is_empty()).then_some(earlier.as_slice())
        };
        match set_aside {
            Some(stops) if dropped => {
                warn!(path = %path.display(), stops = stops.len(), "earlier runs of the daemon died while processing this file: it is failed and quarantined without being read again");
            }
            Some(stops) => {
                warn!(path = %path.display(), stops = stops.len(), "earlier runs of the daemon died while processing this configured reference: it is failed without being read again, and left where it is until it changes");
            }
            None => {}
        }
        let outcome = self.process_at(path, dropped, set_aside).await;
        let done = matches!(
            outcome,
            Ok(FileOutcome::Accepted { .. }
                | FileOutcome::Duplicate { .. }
                | FileOutcome::Failed { .. })
        )
        .then_some(&file);
        let ended = async {
            let mut conn = self.store.conn().await?;
            attempts::end(&mut conn, attempt, done).await
        }
        .await;
        if let Err(e) = ended {
            // Not counted against the file: rows of this run never are, and a clean stop
            // deletes them.
            warn!(path = %path.display(), error = %e, "the end of this file's processing could not be recorded");
        }
        outcome
    }

    /// The configured `reference` file of a structure that has no reference yet: processed
    /// like a dropped epoch (so it becomes the reference) but left where it is. `Ok(None)`: no
    /// reference configured, or the structure has one already.
    pub async fn reference_first(&self) -> anyhow::Result<Option<FileOutcome>> {
        let Some(path) = self.structure.reference.clone() else {
            return Ok(None);
        };
        if self.has_reference().await? {
            return Ok(None);
        }
        Ok(Some(self.guarded(&path, false).await?))
    }

    /// True when the structure's stored row has a reference epoch.
    pub async fn has_reference(&self) -> anyhow::Result<bool> {
        let mut conn = self.store.conn().await?;
        Ok(store::structures::by_name(&mut conn, &self.structure.name)
            .await?
            .is_some_and(|s| s.reference_epoch_id.is_some()))
    }

    /// Processes `path`; with `set_aside` (the earlier runs that died on it), records it as a
    /// failed epoch without reading it.
    async fn process_at(
        &self,
        path: &Path,
        file_away: bool,
        set_aside: Option<&[Stop]>,
    ) -> anyhow::Result<FileOutcome> {
        info!(structure = %self.structure.name, path = %path.display(), "processing");
        // The version about to be processed: only that one is filed away afterwards.
        let version = ingest::file_stamp(path);
        let prep = match set_aside {
            Some(stops) => set_aside_prep(path, stops, file_away).await,
            None => match self.prepare(path).await? {
                Ok(prep) => prep,
                Err(Later::Changed(reason)) => return Ok(FileOutcome::Changed { reason }),
                Err(Later::Unread { reason, attempt }) => {
                    return Ok(FileOutcome::Unread { reason, attempt });
                }
            },
        };
        let mut tx = self.store.begin(store::FailAt::never()).await?;
        // The rules below evaluate the transaction's copy of what it stores.
        tx.keep_written();
        let now = Utc::now();
        // `later`: an accepted epoch acquired after this one (this one arrived late).
        let (epoch_id, input, later) = match &prep {
            Prep::Unreadable {
                sha256,
                size,
                reason,
            } => {
                let s = tx
                    .upsert_structure(
                        &self.structure.name,
                        &serde_json::to_string(&*self.structure)?,
                        &store::ts(now),
                    )
                    .await?;
                if let Some(e) = tx.epoch_by_hash(s.id, sha256).await? {
                    if e.accepted() || ingest::same_failure(reason, path, &e) {
                        tx.rollback().await?;
                        if file_away {
                            self.file_duplicate(path, version, e.id, &e.status, e.error.as_deref());
                        }
                        return Ok(FileOutcome::Duplicate { epoch_id: e.id });
                    }
                    // Failed before for another reason: recorded again, the old row kept
                    // under a key of its own (as `ingest::write` does).
                    tx.rekey_epoch(e.id, &ingest::superseded_key(&e)).await?;
                }
                let e = tx
                    .insert_epoch(&NewEpoch {
                        structure_id: s.id,
                        file_path: path.display().to_string(),
                        sha256: sha256.clone(),
                        size_bytes: *size,
                        point_count: None,
                        points_in_fields: None,
                        density_per_m2: None,
                        acquired_at: store::ts(now),
                        acquired_at_source: store::TimeSource::Mtime,
                        water_level_m: None,
                        temperature_c: None,
                        notes: None,
                        status: EpochStatus::Failed,
                        error: Some(reason.clone()),
                        parameters_json: "{}".into(),
                        damwatch_version: env!("CARGO_PKG_VERSION").into(),
                        reference_epoch_id: s.reference_epoch_id,
                        processed_at: store::ts(now),
                    })
                    .await?;
                if let Some(stops) = set_aside {
                    attempts::set_aside(tx.conn()?, stops, e.id).await?;
                }
                (e.id, failed_input(e.id, now, reason), None)
            }
            Prep::Ready(p) => match ingest::write(&mut tx, p, store::DEFAULT_BATCH_ROWS).await? {
                IngestOutcome::Duplicate {
                    epoch_id,
                    status,
                    error,
                    sidecar_not_applied,
                    ..
                } => {
                    tx.rollback().await?;
                    if let Some(note) = sidecar_not_applied {
                        warn!(structure = %self.structure.name, path = %path.display(), epoch = epoch_id, "the same content as a stored epoch: {note}");
                    }
                    if file_away {
                        self.file_duplicate(path, version, epoch_id, &status, error.as_deref());
                    }
                    return Ok(FileOutcome::Duplicate { epoch_id });
                }
                IngestOutcome::Failed {
                    epoch_id, error, ..
                } => (epoch_id, failed_input(epoch_id, now, &error), None),
                IngestOutcome::Accepted(sum) => {
                    let input = accepted_input(&mut tx, &sum).await?;
                    (sum.epoch_id, input, sum.next_epoch_id)
                }
            },
        };
        // The alert states follow the structure's latest state: an epoch acquired before one
        // already accepted (a late delivery, a backlog out of order) is stored and compared, and
        // its values enter the trends the next epoch's rules read, but it does not move the
        // alerts (it would resolve an alarm the later scan raised).
        let emails = match later {
            Some(next) => {
                info!(structure = %self.structure.name, epoch = epoch_id, later_epoch = next, "acquired before an epoch already accepted: stored, but the alerts follow the latest epoch");
                0
            }
            None => self.alerts(&mut tx, &input, now).await?,
        };
        tx.commit().await?;
        let outcome = match &input.outcome {
            EpochOutcome::Accepted => FileOutcome::Accepted { epoch_id, emails },
            EpochOutcome::Failed { reason } | EpochOutcome::Quarantined { reason } => {
                FileOutcome::Failed {
                    epoch_id,
                    reason: reason.clone(),
                }
            }
        };
        // After the commit: a crash before the move leaves the file in place, and the hash check
        // makes processing it again a no-op.
        if file_away {
            let quarantine = match &outcome {
                FileOutcome::Failed { reason, .. } => Some(reason.as_str()),
                _ => None,
            };
            self.file_away(path, version, epoch_id, quarantine);
        }
        Ok(outcome)
    }

    /// Files away a file whose content is stored as epoch `epoch_id` already (`status`,
    /// `error` as stored) as that epoch was (after a crash between its commit and the move, or
    /// the same file dropped again), so that it does not stay in the drop folder, hashed again
    /// at every start. `version`: the version processed ([`ingest::file_stamp`]).
    fn file_duplicate(
        &self,
        path: &Path,
        version: Option<ingest::FileStamp>,
        epoch_id: i64,
        status: &str,
        error: Option<&str>,
    ) {
        if status == EpochStatus::Accepted.name() {
            self.file_away(path, version, epoch_id, None);
        } else {
            let why = format!(
                "the same content as epoch {epoch_id}, which failed: {}",
                error.unwrap_or("no reason was recorded")
            );
            self.file_away(path, version, epoch_id, Some(&why));
        }
    }

    /// Reads and fits the file: the file's metadata (hash, times) on a blocking thread, then
    /// the store's reads on the async executor, then the fit on a blocking thread again. No
    /// database access happens on a blocking thread and no numerical work on the executor.
    ///
    /// A file that changed while it was read (a scanner program rewriting it in place, say)
    /// gives [`Later::Changed`] (see [`ingest::prepare_with`]); a read the operating system
    /// failed gives [`Later::Unread`] until the last of [`READ_ATTEMPTS`]. A temporary copy
    /// that cannot be written ([`ingest::IngestError::System`]) is an error, like a database
    /// error: the file stays and is retried.
    async fn prepare(&self, path: &Path) -> anyhow::Result<Result<Prep, Later>> {
        let prep = self.prepare_once(path).await?;
        if !matches!(prep, Err(Later::Unread { .. })) {
            self.read_failures.clear(path);
        }
        Ok(prep)
    }

    /// A file that cannot be processed: [`Later::Unread`] while the operating system failed
    /// the read and attempts remain, otherwise the failed epoch to record.
    async fn not_processed(&self, path: &Path, e: &ingest::IngestError) -> Result<Prep, Later> {
        let reason = e.to_string();
        if e.os_error().is_none() {
            return Ok(unreadable(path, reason).await);
        }
        let attempt = self.read_failures.count(path);
        if attempt < READ_ATTEMPTS {
            return Err(Later::Unread { reason, attempt });
        }
        Ok(unreadable(
            path,
            format!("{reason} (read {attempt} times, one rescan apart)"),
        )
        .await)
    }

    async fn prepare_once(&self, path: &Path) -> anyhow::Result<Result<Prep, Later>> {
        let read = ReadOptions::default();
        let p = path.to_path_buf();
        let r = read.clone();
        let (points, meta) = match tokio::task::spawn_blocking(move || {
            let points = replay_for(&p, &r);
            ingest::epoch_meta(&p, points.as_ref()).map(|m| (points, m))
        })
        .await
        {
            Ok(Ok(v)) => v,
            Ok(Err(e)) => return Ok(self.not_processed(path, &e).await),
            Err(e) => return Ok(Ok(unreadable(path, worker_failed("reading", e)?).await)),
        };
        let reads = match ingest::prepare_reads(&self.store, &self.structure, &meta.sha256).await {
            Ok(r) => r,
            Err(ingest::IngestError::Store(e)) => return Err(e.into()),
            Err(e) => return Ok(self.not_processed(path, &e).await),
        };
        let cfg = self.structure.clone();
        let checked = self.checked_reference.clone();
        let done = tokio::task::spawn_blocking(move || {
            // The reference's file, kept for the C2C detail of changed fields, if it is still
            // the file the reference was read from.
            let ref_cloud = reads
                .reference
                .as_ref()
                .and_then(|(e, _)| checked.file(e))
                .map(|p| replay_once_for(&p, &read));
            ingest::prepare_with(
                &cfg,
                reads,
                points.as_ref(),
                &meta,
                ref_cloud.as_deref(),
                Some(&checked),
            )
        })
        .await;
        match done {
            Ok(Ok(p)) => Ok(Ok(Prep::Ready(Box::new(p)))),
            Ok(Err(ingest::IngestError::Store(e))) => Err(e.into()),
            Ok(Err(ingest::IngestError::Changed { reason, .. })) => Ok(Err(Later::Changed(reason))),
            // The machine's fault (no room for the temporary copy): not the file's, so it is
            // not failed but stays and is retried, as after a database error.
            Ok(Err(e @ ingest::IngestError::System(_))) => Err(e.into()),
            Ok(Err(e)) => Ok(self.not_processed(path, &e).await),
            Err(e) => Ok(Ok(unreadable(path, worker_failed("processing", e)?).await)),
        }
    }

    /// Evaluates the rules, stores states and transitions, queues the email; returns the
    /// number of emails queued.
    async fn alerts(
        &self,
        tx: &mut StoreTx,
        input: &EpochInput,
        now: DateTime<Utc>,
    ) -> anyhow::Result<usize> {
        let st = &self.structure;
        let srow = tx
            .structure_by_name(&st.name)
            .await?
            .context("the structure row vanished inside its own transaction")?;
        let previous = load_states(tx, srow.id).await?;
        let silences = store::silences::active(tx.conn()?, &st.name, now).await?;
        let ev: Evaluation =
            rules::evaluate(&st.structure_rules(), &previous, input, &silences, now);
        let at = store::ts(now);
        record(tx, srow.id, &ev, &at).await?;
        let Some((smtp, lists)) = self.mail_to(&ev) else {
            return Ok(0);
        };
        let still_firing = still_firing(&ev);
        let fields: Vec<FieldSummary> = input
            .fields
            .iter()
            .map(|f| FieldSummary::new(&f.vs_reference, f.trends.get(&rules::Metric::ChangeN)))
            .collect();
        let from: Mailbox = smtp.from.clone();
        let sequence: u32 = sqlx::query_scalar::<_, i64>(
            "SELECT COUNT(*) FROM outbox WHERE structure_id = ? AND epoch_id = ?",
        )
        .bind(srow.id)
        .bind(input.epoch_id)
        .fetch_one(tx.conn()?)
        .await
        .context("counting earlier emails")?
        .try_into()
        .unwrap_or(0);
        let (change_raster, trend_plot) = pictures(tx, st, &srow, input, &ev).await?;
        let composed = compose(&MailInput {
            structure: &st.name,
            epoch_id: input.epoch_id,
            acquired_at: input.acquired_at,
            sequence,
            transitions: &ev.transitions,
            still_firing: &still_firing,
            fields: &fields,
            change_raster,
            trend_plot,
            from: &from,
            recipients: lists,
            date: now,
        })?;
        queue(tx, srow.id, Some(input.epoch_id), &composed, now).await?;
        Ok(1)
    }

    /// The sender and recipients when `ev` has something to email; `None` (after saying why,
    /// if there was something) otherwise.
    fn mail_to(&self, ev: &Evaluation) -> Option<(&Smtp, &RecipientLists)> {
        if !ev.transitions.iter().any(|t| t.notify) {
            return None;
        }
        let (Some(smtp), Some(lists)) = (&self.smtp, &self.structure.recipient_lists) else {
            warn!(structure = %self.structure.name, "alerts to report but no [smtp] or no recipients: recorded only");
            return None;
        };
        Some((smtp, lists))
    }

    /// The time-driven work between epochs: the checks of [`rules::tick`] (the overdue alert,
    /// reminders; states, transitions and at most one email in one transaction), then the
    /// heartbeat email when it is due (in a transaction of its own). Returns the number of
    /// emails queued. Only database problems are errors. `not_monitored`: why the structure
    /// is not monitored now, for the heartbeat to say (see [`HeartbeatInput::not_monitored`]).
    ///
    /// [`HeartbeatInput::not_monitored`]: crate::alert::heartbeat::HeartbeatInput::not_monitored
    pub async fn tick(
        &self,
        now: DateTime<Utc>,
        not_monitored: Option<&str>,
    ) -> anyhow::Result<usize> {
        let alerts = self.alert_tick(now).await?;
        let heartbeat = self.heartbeat(now, not_monitored).await?;
        Ok(alerts + heartbeat)
    }

    /// Whether the heartbeat is due: the structure's row id and the previous heartbeat; `None`
    /// when not due (or no row yet).
    async fn heartbeat_due(
        &self,
        conn: &mut SqliteConnection,
        every: std::time::Duration,
        now: DateTime<Utc>,
    ) -> anyhow::Result<Option<(i64, String, Option<DateTime<Utc>>)>> {
        let row: Option<(i64, String, Option<String>)> =
            sqlx::query_as("SELECT id, created_at, heartbeat_at FROM structures WHERE name = ?")
                .bind(&self.structure.name)
                .fetch_optional(&mut *conn)
                .await
                .context("reading the last heartbeat")?;
        let Some((id, created_at, last)) = row else {
            return Ok(None);
        };
        let last = last.as_deref().map(store::parse_ts).transpose()?;
        let every = chrono::TimeDelta::from_std(every).unwrap_or(chrono::TimeDelta::MAX);
        let due = last.is_none_or(|t| now.signed_duration_since(t) >= every);
        Ok(due.then_some((id, created_at, last)))
    }

    /// Queues the heartbeat email ([`crate::alert::heartbeat`]) when `heartbeat_every` has
    /// passed since the last one's slot (at once, the first time), with what the store says of
    /// the structure now, and records its slot with the structure. Returns 1 when queued.
    async fn heartbeat(
        &self,
        now: DateTime<Utc>,
        not_monitored: Option<&str>,
    ) -> anyhow::Result<usize> {
        let st = &self.structure;
        let (Some(every), Some(smtp), Some(lists)) =
            (st.heartbeat_every, &self.smtp, &st.recipient_lists)
        else {
            return Ok(0);
        };
        // Most ticks: not due, decided on a read connection.
        {
            let mut conn = self.store.conn().await?;
            if self.heartbeat_due(&mut conn, every, now).await?.is_none() {
                return Ok(0);
            }
        }
        let mut tx = self.store.begin(store::FailAt::never()).await?;
        let Some((id, created_at, previous)) = self.heartbeat_due(tx.conn()?, every, now).await?
        else {
            tx.rollback().await?;
            return Ok(0);
        };
        let conn = tx.conn()?;
        let last: Option<(String, String)> = sqlx::query_as(
            "SELECT acquired_at, processed_at FROM epochs \
             WHERE structure_id = ? AND status = 'accepted' \
             ORDER BY processed_at DESC, id DESC LIMIT 1",
        )
        .bind(id)
        .fetch_optional(&mut *conn)
        .await
        .context("reading the last accepted epoch")?;
        let last_epoch = match last {
            Some((a, p)) => Some((store::parse_ts(&a)?, store::parse_ts(&p)?)),
            None => None,
        };
        let since = previous.map_or(created_at, store::ts);
        let counts: Vec<(String, i64)> = sqlx::query_as(
            "SELECT status, COUNT(*) FROM epochs WHERE structure_id = ? AND processed_at > ? \
             GROUP BY status",
        )
        .bind(id)
        .bind(&since)
        .fetch_all(&mut *conn)
        .await
        .context("counting the epochs since the last heartbeat")?;
        let count = |accepted: bool| -> u64 {
            counts
                .iter()
                .filter(|(s, _)| (s == "accepted") == accepted)
                .map(|(_, n)| u64::try_from(*n).unwrap_or(0))
                .sum()
        };
        let firing = load_states_in(conn, id)
            .await?
            .into_iter()
            .filter(|s| s.phase == Phase::Firing)
            .map(|s| crate::alert::heartbeat::FiringAlert {
                alert: s.alert,
                field: s.field,
                level: s.level,
                since: s.since,
                acknowledged: s.acknowledged.is_some(),
            })
            .collect();
        let backlog = store::alerts::outbox_backlog(conn, store::alerts::OutboxScope::All).await?;
        let last_backup = match store::backup::last(&mut *conn)
            .await
            .context("reading the last backup")?
        {
            Some(b) => Some((store::parse_ts(&b.finished_at)?, b.path)),
            None => None,
        };
        let daemon_since = store::runs::started_at(conn).await?;
        let unclean_stops = store::runs::unclean_since(conn, &since).await?;
        let sequence: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM outbox WHERE structure_id = ? AND message_id LIKE ?",
        )
        .bind(id)
        .bind(crate::alert::heartbeat::HEARTBEAT_MESSAGE_ID_LIKE)
        .fetch_one(&mut *conn)
        .await
        .context("counting earlier heartbeats")?;
        let composed =
            crate::alert::heartbeat::compose_heartbeat(&crate::alert::heartbeat::HeartbeatInput {
                structure: &st.name,
                sequence: u32::try_from(sequence).unwrap_or(u32::MAX),
                every,
                previous,
                last_epoch,
                expect_every: st.expect_every,
                accepted_since: count(true),
                failed_since: count(false),
                firing,
                undelivered: u64::try_from(backlog.pending).unwrap_or(0),
                oldest_undelivered: backlog
                    .oldest_pending
                    .as_deref()
                    .map(store::parse_ts)
                    .transpose()?,
                failed_emails: u64::try_from(backlog.failed).unwrap_or(0),
                last_backup,
                daemon_since: daemon_since.as_deref().map(store::parse_ts).transpose()?,
                unclean_stops,
                fallback_in_use: store::alerts::last_sent(conn)
                    .await?
                    .and_then(|l| l.first_relay_error),
                not_monitored,
                from: &smtp.from,
                recipients: lists,
                date: now,
            })?;
        queue(&mut tx, id, None, &composed, now).await?;
        // The slot this heartbeat fills: the previous one's plus whole intervals, so that the
        // heartbeats keep their weekday and hour instead of drifting by each tick's lateness
        // (a daemon that was down skips the slots it missed; the first slot is now).
        let slot = previous
            .and_then(|p| {
                let every = chrono::TimeDelta::from_std(every).ok()?;
                let n = now
                    .signed_duration_since(p)
                    .num_milliseconds()
                    .checked_div(every.num_milliseconds())?;
                p.checked_add_signed(every.checked_mul(i32::try_from(n).ok()?)?)
            })
            .unwrap_or(now);
        sqlx::query("UPDATE structures SET heartbeat_at = ? WHERE id = ?")
            .bind(store::ts(slot))
            .bind(id)
            .execute(tx.conn()?)
            .await
            .context("recording the heartbeat")?;
        tx.commit().await?;
        info!(structure = %st.name, "heartbeat email queued");
        Ok(1)
    }

    /// The checks of [`rules::tick`]: states, transitions and at most one email in one
    /// transaction. Returns the number of emails queued.
    async fn alert_tick(&self, now: DateTime<Utc>) -> anyhow::Result<usize> {
        // Most ticks change nothing: decide on a read connection, and take the write lock only
        // when there is something to store (then evaluate again inside the transaction, so a
        // concurrent writer cannot make it store stale states).
        {
            let mut conn = self.store.conn().await?;
            if self.tick_evaluation(&mut conn, now).await?.is_none() {
                return Ok(0);
            }
        }
        let mut tx = self.store.begin(store::FailAt::never()).await?;
        let Some((structure_id, last, ev)) = self.tick_evaluation(tx.conn()?, now).await? else {
            tx.rollback().await?;
            return Ok(0);
        };
        record(&mut tx, structure_id, &ev, &store::ts(now)).await?;
        let mut emails = 0;
        if let Some((smtp, lists)) = self.mail_to(&ev) {
            let sequence: u32 = sqlx::query_scalar::<_, i64>(
                "SELECT COUNT(*) FROM outbox WHERE structure_id = ? AND epoch_id IS NULL",
            )
            .bind(structure_id)
            .fetch_one(tx.conn()?)
            .await
            .context("counting earlier time-driven emails")?
            .try_into()
            .unwrap_or(0);
            let composed = compose_time_driven(&TimeMailInput {
                structure: &self.structure.name,
                sequence,
                transitions: &ev.transitions,
                still_firing: &still_firing(&ev),
                last_accepted_at: last,
                from: &smtp.from,
                recipients: lists,
                date: now,
            })?;
            queue(&mut tx, structure_id, None, &composed, now).await?;
            emails = 1;
        }
        tx.commit().await?;
        Ok(emails)
    }

    /// The structure's row id, the processing time of its last accepted epoch and what
    /// [`rules::tick`] makes of its states now; `None` when there is no row yet or nothing
    /// happens.
    async fn tick_evaluation(
        &self,
        conn: &mut SqliteConnection,
        now: DateTime<Utc>,
    ) -> anyhow::Result<Option<(i64, Option<DateTime<Utc>>, Evaluation)>> {
        let st = &self.structure;
        let Some(srow) = store::structures::by_name(conn, &st.name).await? else {
            return Ok(None);
        };
        // Processing time, not acquisition time: a backlog of old scans dropped today means
        // the survey is alive; `expect_every` is about scans arriving.
        let last: Option<String> = sqlx::query_scalar(
            "SELECT MAX(processed_at) FROM epochs WHERE structure_id = ? AND status = 'accepted'",
        )
        .bind(srow.id)
        .fetch_one(&mut *conn)
        .await
        .context("reading the last accepted epoch")?;
        // Never an accepted epoch: count from when the daemon first watched the structure (its
        // row is created at start), so a scanner that never delivers is reported too.
        let last = match last {
            Some(t) => Some(store::parse_ts(&t)?),
            None => Some(store::parse_ts(&srow.created_at)?),
        };
        let previous = load_states_in(conn, srow.id).await?;
        let silences = store::silences::active(conn, &st.name, now).await?;
        let (disk, tmp) = match &self.disk {
            Some((db, min_free_mb)) => (
                disk_space(conn, db, *min_free_mb).await?,
                tmp_space(conn, srow.id, &std::env::temp_dir()).await?,
            ),
            None => (None, None),
        };
        let backup = match self
            .backup_every
            .and_then(|e| chrono::TimeDelta::from_std(e).ok())
        {
            None => None,
            Some(every) => {
                let last = store::backup::last(&mut *conn)
                    .await
                    .context("reading the last backup")?;
                Some(rules::BackupAge {
                    last: last.map(|b| store::parse_ts(&b.finished_at)).transpose()?,
                    since: store::parse_ts(&srow.created_at)?,
                    every,
                })
            }
        };
        let drop_problem = match &self.drop_watch {
            Some(w) => Some((w.dir.as_path(), w.lasting_problem().await)),
            None => None,
        };
        let ev = rules::tick_measured(
            &st.structure_rules(),
            &previous,
            last,
            &silences,
            now,
            &rules::TickMeasures {
                disk,
                tmp: tmp.as_ref().map(|(d, s)| (d.as_path(), *s)),
                backup,
                drop: drop_problem.as_ref().map(|(d, p)| (*d, p.as_deref())),
            },
        );
        if ev.transitions.is_empty() {
            return Ok(None);
        }
        Ok(Some((srow.id, last, ev)))
    }

    /// Moves a processed file (and its sidecars) to `archive/` or, failed, to `quarantine/`
    /// with its `.error.txt`. Nothing there is ever replaced: a name already taken (a scanner
    /// that exports under a fixed name) gets the epoch id before its extension
    /// ([`ingest::filed_name`]), and the log names where the file went. `quarantine`: why the epoch
    /// failed; otherwise the file is archived with `on_done = "archive"` and kept with `keep`.
    ///
    /// Only the `version` processed is moved: a file put in its place meanwhile (a scanner
    /// that writes a fixed name renaming its next scan into place) stays to be processed.
    fn file_away(
        &self,
        path: &Path,
        version: Option<ingest::FileStamp>,
        epoch_id: i64,
        quarantine: Option<&str>,
    ) {
        let Some(dir) = path.parent() else { return };
        let Some(name) = path.file_name() else { return };
        let (sub, why) = match quarantine {
            Some(reason) => ("quarantine", Some(reason)),
            None if self.on_done == OnDone::Archive => ("archive", None),
            None => return,
        };
        if let Some(changed) = ingest::changed_since(path, version) {
            warn!(path = %path.display(), epoch = epoch_id, reason = %changed, "the file is not the one processed any more: it is left in the drop folder to be processed, not moved to {sub}/");
            return;
        }
        let target_dir = dir.join(sub);
        if let Err(e) = std::fs::create_dir_all(&target_dir) {
            warn!(path = %path.display(), error = %e, "cannot move the file to {sub}/");
            return;
        }
        // The sidecar read with the scan, found before the scan moves.
        let sidecar = ingest::sidecar_path(path);
        // A name is free when its companions' names are free too, so they stay together.
        let names = (0..FILED_NAME_TRIES)
            .filter(|&k| {
                [".json", ".done", ".error.txt"].iter().all(|suffix| {
                    std::fs::symlink_metadata(
                        target_dir.join(ingest::filed_name(name, epoch_id, k, suffix)),
                    )
                    .is_err()
                })
            })
            .map(|k| ingest::filed_name(name, epoch_id, k, ""));
        let target = match move_no_replace(path, &target_dir, names) {
            Ok(t) => t,
            Err(e) => {
                warn!(path = %path.display(), error = %e, "cannot move the file to {sub}/");
                return;
            }
        };
        let final_name = target.file_name().unwrap_or(name).to_owned();
        if final_name == name {
            info!(path = %path.display(), to = %target.display(), epoch = epoch_id, "file moved to {sub}/");
        } else {
            warn!(path = %path.display(), to = %target.display(), epoch = epoch_id, "a file of the same name is in {sub}/ already: this one is filed under another name");
        }
        let mut done = path.as_os_str().to_owned();
        done.push(".done");
        for (side, suffix) in [(sidecar, ".json"), (Some(PathBuf::from(done)), ".done")] {
            let Some(side) = side.filter(|s| s.is_file()) else {
                continue;
            };
            let names = (0..).map(|k| ingest::filed_name(&final_name, epoch_id, k, suffix));
            if let Err(e) = move_no_replace(&side, &target_dir, names) {
                warn!(path = %side.display(), error = %e, "cannot move the sidecar to {sub}/");
            }
        }
        if let Some(why) = why {
            let note = (0..)
                .map(|k| {
                    target_dir.join(ingest::filed_name(&final_name, epoch_id, k, ".error.txt"))
                })
                .take(FILED_NAME_TRIES)
                .find_map(|p| {
                    match std::fs::OpenOptions::new()
                        .write(true)
                        .create_new(true)
                        .open(&p)
                    {
                        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => None,
                        r => Some(r.and_then(|mut f| {
                            use std::io::Write as _;
                            f.write_all(format!("{why}\n").as_bytes())
                        })),
                    }
                });
            match note {
                Some(Ok(())) => {}
                Some(Err(err)) => {
                    warn!(path = %path.display(), error = %err, "cannot write the error note")
                }
                None => {
                    warn!(path = %path.display(), "cannot write the error note: every name for it is taken")
                }
            }
        }
    }
}

/// How many names [`move_no_replace`] tries before it gives up (the file then stays).
const FILED_NAME_TRIES: usize = 100;

/// Moves `from` into `dir` under the first of `names` that is free (at most
/// [`FILED_NAME_TRIES`]), never replacing a file; returns the new path. The move is
/// `renameat2(RENAME_NOREPLACE)`; on a file system without it, a hard link and the removal of
/// the old name; on one without hard links either, a rename after a check that the name is
/// free.
fn move_no_replace(
    from: &Path,
    dir: &Path,
    names: impl Iterator<Item = std::ffi::OsString>,
) -> std::io::Result<PathBuf> {
    use rustix::io::Errno;
    for n in names.take(FILED_NAME_TRIES) {
        let to = dir.join(n);
        let r = rustix::fs::renameat_with(
            rustix::fs::CWD,
            from,
            rustix::fs::CWD,
            &to,
            rustix::fs::RenameFlags::NOREPLACE,
        );
        match r {
            Ok(()) => return Ok(to),
            Err(Errno::EXIST) => continue,
            Err(Errno::INVAL | Errno::NOSYS | Errno::OPNOTSUPP) => {}
            Err(e) => return Err(e.into()),
        }
        match std::fs::hard_link(from, &to) {
            Ok(()) => {
                std::fs::remove_file(from)?;
                return Ok(to);
            }
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(_) => {}
        }
        if std::fs::symlink_metadata(&to).is_ok() {
            continue;
        }
        std::fs::rename(from, &to)?;
        return Ok(to);
    }
    Err(std::io::Error::other(format!(
        "no free name for it in {} ({FILED_NAME_TRIES} tried)",
        dir.display()
    )))
}

/// The reason recorded for a file whose `what` step panicked: a fault of damwatch met on this
/// file, which would meet it again at every retry, so the file is failed and quarantined like a
/// broken one (nothing is lost; it can be dropped again after a fix) instead of being retried
/// for ever. A cancelled task (the runtime stopping) is an error: the file stays.
fn worker_failed(what: &str, e: tokio::task::JoinError) -> anyhow::Result<String> {
    if !e.is_panic() {
        return Err(anyhow::anyhow!(
            "the epoch's worker thread was cancelled: {e}"
        ));
    }
    let payload = e.into_panic();
    let message = payload
        .downcast_ref::<&str>()
        .map(|s| (*s).to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "no message".to_string());
    warn!(step = what, panic = %message, "a fault of damwatch while {what} a file: the file is failed and quarantined");
    Ok(format!(
        "{what} the file failed unexpectedly (a fault in damwatch, please report it with this file): {message}"
    ))
}

/// A file set aside after `stops` (see [`store::attempts`]): hashed (a plain read of its
/// bytes) but not decoded. The hash is stored as `set-aside:`, the content hash and the first
/// death's row, so that the same file dropped again after a fix is processed rather than taken
/// for this epoch, and set aside again (quarantined, with its own failed epoch) if it still
/// kills the daemon.
async fn set_aside_prep(path: &Path, stops: &[Stop], dropped: bool) -> Prep {
    let (sha256, size) = hash_or_key(path).await;
    let first = stops.first().map_or(0, |s| s.id);
    Prep::Unreadable {
        sha256: format!("set-aside:{sha256}:{first}"),
        size,
        reason: attempts::reason(stops, dropped),
    }
}

async fn unreadable(path: &Path, reason: String) -> Prep {
    let (sha256, size) = hash_or_key(path).await;
    Prep::Unreadable {
        sha256,
        size,
        reason,
    }
}

/// The content hash and size of a file to be recorded as failed; a file unreadable even for
/// hashing is keyed by [`unreadable_key`] instead. Hashing reads the whole file (seconds for a
/// large one, minutes on a slow share), so it runs on a blocking thread, as the reads of
/// processing do: on the executor it would stop the event loop and its watchdog pings, and a
/// file set aside for killing the daemon would kill it again, at every start.
async fn hash_or_key(path: &Path) -> (String, u64) {
    let p = path.to_path_buf();
    let hashed = tokio::task::spawn_blocking(move || {
        ingest::hash_file(&p).unwrap_or_else(|_| {
            let size = std::fs::metadata(&p).map_or(0, |m| m.len());
            (unreadable_key(&p), size)
        })
    })
    .await;
    hashed.unwrap_or_else(|_| (unreadable_key(path), 0))
}

/// The content key of a file whose bytes cannot be read: its path and what identifies the
/// version of the file there (device, inode, size, modification and change time: a file
/// created anew can get a freed inode number and a preserved modification time, not an old
/// change time), or `absent` when there is no file, or the error's kind when even its metadata
/// cannot be read.
///
/// So the same unreadable file is one failed epoch however often it is tried (the configured
/// reference that is missing is tried again at every start: one `epoch failed` email, not one a
/// start), while another file put at the same path (a new upload, not readable either) is a
/// new failure, told again.
fn unreadable_key(path: &Path) -> String {
    let version = match super::ref_stamp(path) {
        Some((dev, ino, size, mtime, mtime_ns, ctime, ctime_ns)) => {
            format!("{dev}:{ino}:{size}:{mtime}.{mtime_ns:09}:{ctime}.{ctime_ns:09}")
        }
        None => match std::fs::symlink_metadata(path) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                format!("no-metadata-{:?}", e.kind())
            }
            _ => "absent".to_string(),
        },
    };
    format!("unreadable:{}:{version}", path.display())
}

fn failed_input(epoch_id: i64, now: DateTime<Utc>, reason: &str) -> EpochInput {
    EpochInput {
        epoch_id,
        acquired_at: now,
        outcome: EpochOutcome::Quarantined {
            reason: reason.to_string(),
        },
        fields: Vec::new(),
    }
}

/// Fields in the email's trend plot: enough to compare a few, few enough to tell the colours
/// apart (render's palette and legend are sized for about this many).
const TREND_PLOT_FIELDS: usize = 6;

/// The email's two pictures: the change-N raster over the frozen grid and the change-N trend of
/// the worst fields (those with a reported transition first, then by this epoch's change N),
/// from the stored series including this epoch. The series is read inside the epoch's
/// transaction; the drawing runs on a blocking thread. A picture that cannot be made becomes
/// the reason it is missing; only database errors are errors.
async fn pictures(
    tx: &mut StoreTx,
    st: &StructureConfig,
    srow: &store::StructureRow,
    input: &EpochInput,
    ev: &Evaluation,
) -> anyhow::Result<(Picture, Picture)> {
    if input.fields.is_empty() {
        let why = "no comparison in this epoch".to_string();
        return Ok((Err(why.clone()), Err(why)));
    }
    let grid = match srow.frame_grid() {
        Ok(Some((_, grid))) => Ok(grid),
        Ok(None) => Err("the structure has no frozen grid".to_string()),
        Err(e) => Err(e.to_string()),
    };
    // Worst first: a field named by a reported transition, then the largest change N.
    let mut order: Vec<(bool, f64, &str)> = input
        .fields
        .iter()
        .map(|f| {
            let reported = ev
                .transitions
                .iter()
                .any(|t| t.notify && t.field.as_deref() == Some(f.field.as_str()));
            let c = f.vs_reference.change_n_m;
            (
                reported,
                if c.is_finite() { c } else { -1.0 },
                f.field.as_str(),
            )
        })
        .collect();
    order.sort_by(|a, b| b.0.cmp(&a.0).then(b.1.total_cmp(&a.1)));
    let worst: Vec<String> = order
        .iter()
        .take(TREND_PLOT_FIELDS)
        .map(|o| o.2.to_string())
        .collect();
    // Only the plotted fields' series are read: over years of epochs the whole series of a
    // large structure is millions of rows.
    let worst_ids: Vec<&str> = worst.iter().map(String::as_str).collect();
    let trends = if worst_ids.is_empty() {
        Ok(Vec::new())
    } else {
        match report::field_trends_of(tx.conn()?, srow, store::Metric::ChangeN, &worst_ids).await {
            Ok((_, t)) => Ok(t),
            Err(report::ReportError::Store(e)) => return Err(e.into()),
            Err(e) => Err(e.to_string()),
        }
    };
    let comparison = crate::cluster::Comparison {
        params: st.analysis_options().compare,
        fields: input
            .fields
            .iter()
            .map(|f| f.vs_reference.clone())
            .collect(),
    };
    let name = st.name.clone();
    let epoch_id = input.epoch_id;
    let drawn = tokio::task::spawn_blocking(move || {
        let raster = grid.and_then(|g| {
            crate::render::change_n_raster(
                &g,
                &comparison,
                &format!("{name} epoch {epoch_id}: change N"),
            )
            .map_err(|e| format!("{e:#}"))
        });
        let plot = trends.and_then(|t| {
            let chosen: Vec<report::FieldTrend> = worst
                .iter()
                .filter_map(|w| t.iter().find(|f| &f.id == w).cloned())
                .collect();
            let series = report::plot_series(&chosen, TREND_PLOT_FIELDS);
            if series.is_empty() {
                return Err("no usable change-N values to plot".to_string());
            }
            crate::render::trend_plot(
                &series,
                &format!("{name}: change N of the worst fields"),
                "change N [m]",
            )
            .map_err(|e| format!("{e:#}"))
        });
        (raster, plot)
    })
    .await
    .context("the picture worker thread failed")?;
    Ok(drawn)
}

/// The comparisons of `epoch_id` of one kind as stored: the copy the transaction kept of what it
/// wrote, or a read.
async fn comparisons(
    tx: &mut StoreTx,
    epoch_id: i64,
    against: Against,
) -> anyhow::Result<Vec<crate::cluster::FieldComparison>> {
    if let Some(w) = tx.take_written_comparisons(epoch_id, against) {
        return Ok(w);
    }
    let rows = results::comparisons_of(tx.conn()?, epoch_id, against, None).await?;
    Ok(rows
        .iter()
        .map(|r| r.to_comparison())
        .collect::<Result<_, _>>()?)
}

/// Firing alerts without a transition in `ev` (listed as "still firing" in the email).
fn still_firing(ev: &Evaluation) -> Vec<AlertState> {
    ev.states
        .iter()
        .filter(|s| s.phase == Phase::Firing)
        .filter(|s| {
            !ev.transitions
                .iter()
                .any(|t| t.field == s.field && t.alert == s.alert)
        })
        .cloned()
        .collect()
}

/// Stores the evaluation's states (upserted) and transitions; `at` is the stored time.
async fn record(
    tx: &mut StoreTx,
    structure_id: i64,
    ev: &Evaluation,
    at: &str,
) -> anyhow::Result<()> {
    for s in &ev.states {
        sqlx::query(
            "INSERT INTO alert_states (structure_id, field_id, alert, state_json, updated_at) \
             VALUES (?, ?, ?, ?, ?) ON CONFLICT (structure_id, field_id, alert) \
             DO UPDATE SET state_json = excluded.state_json, updated_at = excluded.updated_at",
        )
        .bind(structure_id)
        .bind(s.field.clone().unwrap_or_default())
        .bind(&s.alert)
        .bind(serde_json::to_string(s)?)
        .bind(at)
        .execute(tx.conn()?)
        .await
        .context("storing an alert state")?;
    }
    for t in &ev.transitions {
        info!(structure = %t.structure, field = ?t.field, alert = %t.alert, kind = t.kind.name(), notify = t.notify, "alert transition");
        sqlx::query(
            "INSERT INTO alert_transitions (structure_id, epoch_id, transition_json, notify, at) \
             VALUES (?, ?, ?, ?, ?)",
        )
        .bind(structure_id)
        .bind(t.epoch_id)
        .bind(serde_json::to_string(t)?)
        .bind(t.notify)
        .bind(at)
        .execute(tx.conn()?)
        .await
        .context("storing an alert transition")?;
    }
    Ok(())
}

/// Queues a composed email: the outbox row and the exact bytes, so every attempt sends the
/// same email (pictures included).
async fn queue(
    tx: &mut StoreTx,
    structure_id: i64,
    epoch_id: Option<i64>,
    composed: &Composed,
    now: DateTime<Utc>,
) -> anyhow::Result<()> {
    let id = tx
        .insert_outbox(&NewOutbox {
            structure_id: Some(structure_id),
            epoch_id,
            message_id: composed.message_id.clone(),
            recipients: composed.to.iter().map(|m| m.to_string()).collect(),
            subject: composed.subject.clone(),
            body_text: composed.text.clone(),
            body_html: Some(composed.html.clone()),
            at: store::ts(now),
        })
        .await?;
    sqlx::query("UPDATE outbox SET raw_message = ? WHERE id = ?")
        .bind(composed.message.formatted())
        .bind(id)
        .execute(tx.conn()?)
        .await
        .context("storing the formatted email")?;
    Ok(())
}

async fn load_states(tx: &mut StoreTx, structure_id: i64) -> anyhow::Result<Vec<AlertState>> {
    load_states_in(tx.conn()?, structure_id).await
}

async fn load_states_in(
    conn: &mut SqliteConnection,
    structure_id: i64,
) -> anyhow::Result<Vec<AlertState>> {
    let rows: Vec<String> =
        sqlx::query_scalar("SELECT state_json FROM alert_states WHERE structure_id = ?")
            .bind(structure_id)
            .fetch_all(conn)
            .await
            .context("reading alert states")?;
    rows.iter()
        .map(|r| serde_json::from_str(r).context("an alert state does not parse"))
        .collect()
}

async fn accepted_input(
    tx: &mut StoreTx,
    sum: &ingest::IngestSummary,
) -> anyhow::Result<EpochInput> {
    let mut fields = Vec::new();
    if !sum.is_reference {
        // The comparisons and trends this transaction has just written, exactly as a read of
        // their rows would return them (the store keeps that copy), so the rules evaluate what
        // is stored without reading 4 × (fields) rows back; read only if it wrote none.
        let vs_ref = comparisons(tx, sum.epoch_id, Against::Reference).await?;
        let vs_prev = comparisons(tx, sum.epoch_id, Against::Previous).await?;
        // How each field was before this epoch: its comparison status in the previous epoch;
        // in the first epoch compared with the reference (no previous epoch, or the previous
        // one is the reference itself), the reference's own fit status, so that a field lost
        // in that first epoch is told like one lost later.
        let prev_status = match sum.previous_epoch_id {
            Some(p) if p != sum.reference_epoch_id => {
                results::statuses_of(tx.conn()?, p, Against::Reference).await?
            }
            _ => results::fit_statuses_of(tx.conn()?, sum.reference_epoch_id).await?,
        };
        let srow = tx
            .structure_by_name(&sum.structure)
            .await?
            .context("the structure row vanished")?;
        let trend_sets: Vec<(String, [crate::trend::TrendStats; 5])> = match tx
            .take_written_trends(srow.id, sum.reference_epoch_id)
        {
            Some(w) => w.into_iter().map(|t| (t.field_id, t.stats)).collect(),
            None => {
                let ids: Vec<&str> = vs_ref.iter().map(|c| c.id.as_str()).collect();
                // Every metric's current trend in one read; per field in metric order.
                let all =
                    trends::current_all(tx.conn()?, srow.id, sum.reference_epoch_id, &ids).await?;
                let mut out = Vec::with_capacity(all.len() / 5);
                for rows in all.chunks_exact(5) {
                    let stats = [
                        rows[0].to_stats()?,
                        rows[1].to_stats()?,
                        rows[2].to_stats()?,
                        rows[3].to_stats()?,
                        rows[4].to_stats()?,
                    ];
                    out.push((rows[0].field_id.clone(), stats));
                }
                out
            }
        };
        // By field id (a structure has up to tens of thousands of fields); the first entry of a
        // field, as a search in row order would find it.
        fn first_by_id<'a, T>(
            items: impl Iterator<Item = (&'a str, T)>,
        ) -> std::collections::HashMap<&'a str, T> {
            let mut m = std::collections::HashMap::new();
            for (id, v) in items {
                m.entry(id).or_insert(v);
            }
            m
        }
        let prev_status_of = first_by_id(prev_status.iter().map(|(id, st)| (id.as_str(), *st)));
        // Owned, to be moved into the fields' inputs rather than cloned (an epoch's
        // comparisons have one row per field: the unique key).
        let mut vs_prev_of: std::collections::HashMap<String, crate::cluster::FieldComparison> =
            std::collections::HashMap::with_capacity(vs_prev.len());
        for p in vs_prev {
            vs_prev_of.entry(p.id.clone()).or_insert(p);
        }
        let trends_of = first_by_id(trend_sets.iter().map(|(id, st)| (id.as_str(), st)));
        for c in vs_ref {
            let mut tmap = std::collections::BTreeMap::new();
            if let Some(stats) = trends_of.get(c.id.as_str()) {
                for (m, st) in store::Metric::ALL.iter().zip(stats.iter()) {
                    if let Some(rm) = rules::Metric::parse(m.name()) {
                        tmap.insert(rm, st.clone());
                    }
                }
            }
            fields.push(FieldInput {
                field: c.id.clone(),
                previous_status: prev_status_of.get(c.id.as_str()).copied(),
                vs_previous: vs_prev_of.remove(c.id.as_str()),
                vs_reference: c,
                trends: tmap,
            });
        }
    }
    Ok(EpochInput {
        epoch_id: sum.epoch_id,
        acquired_at: sum.acquired_at,
        outcome: EpochOutcome::Accepted,
        fields,
    })
}

#[cfg(test)]
mod worker_tests {
    use super::*;

    #[tokio::test]
    async fn a_panicking_worker_fails_the_file_with_its_message_and_a_cancelled_one_is_an_error() {
        let e = tokio::task::spawn_blocking(|| panic!("index 7 out of range"))
            .await
            .unwrap_err();
        let reason = worker_failed("processing", e).unwrap();
        assert!(
            reason.starts_with("processing the file failed unexpectedly")
                && reason.ends_with("index 7 out of range"),
            "{reason}"
        );
        let e = tokio::task::spawn_blocking(|| std::panic::panic_any(7u8))
            .await
            .unwrap_err();
        assert!(worker_failed("reading", e).unwrap().ends_with("no message"));
        // Cancelled (the runtime stopping): not the file's fault, so the file must stay.
        let h = tokio::spawn(tokio::time::sleep(std::time::Duration::from_secs(3600)));
        h.abort();
        let e = h.await.unwrap_err();
        assert!(worker_failed("processing", e).is_err());
    }
}

#[cfg(test)]
mod hash_tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;
    use std::sync::atomic::{AtomicU64, Ordering};

    /// The event loop runs on the same executor: while a failed file is hashed it must still
    /// run (its watchdog pings). On one thread, a task that counts its turns moves only while
    /// the hash waits for a blocking thread instead of running in place.
    #[tokio::test(flavor = "current_thread")]
    async fn a_failed_file_is_hashed_off_the_executor_and_keyed_by_its_version_when_unreadable() {
        let dir = tempfile::tempdir().unwrap();
        let big = dir.path().join("big.las");
        // 16 MiB: milliseconds to hash at any speed SHA-256 runs, many turns of the counter.
        std::fs::write(&big, vec![7u8; 16 << 20]).unwrap();
        let turns = Arc::new(AtomicU64::new(0));
        let counter = {
            let turns = turns.clone();
            tokio::spawn(async move {
                loop {
                    turns.fetch_add(1, Ordering::Relaxed);
                    tokio::task::yield_now().await;
                }
            })
        };
        let before = turns.load(Ordering::Relaxed);
        let Prep::Unreadable { sha256, size, .. } = unreadable(&big, "broken".into()).await else {
            panic!("not a failed file");
        };
        let during = turns.load(Ordering::Relaxed) - before;
        counter.abort();
        assert!(
            during > 0,
            "the executor stood still while the file was hashed"
        );
        assert_eq!((sha256.len(), size), (64, 16 << 20));
        assert_eq!(sha256, ingest::hash_file(&big).unwrap().0);

        // A file that is not there: keyed by its path and `absent`, the same key every time.
        let gone = dir.path().join("gone.las");
        let (k1, _) = hash_or_key(&gone).await;
        assert_eq!(k1, format!("unreadable:{}:absent", gone.display()));
        assert_eq!(hash_or_key(&gone).await.0, k1);
    }
}

#[cfg(test)]
mod drop_watch_tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;

    #[tokio::test]
    async fn a_drop_folder_problem_counts_only_at_the_second_check_in_a_row() {
        let dir = tempfile::tempdir().unwrap();
        let drop = dir.path().join("drop");
        std::fs::create_dir(&drop).unwrap();
        let w = DropWatch::at_start(&drop);
        assert!(w.device.is_some());
        assert_eq!(w.lasting_problem().await, None);
        std::fs::remove_dir(&drop).unwrap();
        assert_eq!(
            w.lasting_problem().await,
            None,
            "one failed check is not enough"
        );
        let p = w.lasting_problem().await.unwrap();
        assert!(p.starts_with("cannot be read: "), "{p}");
        // Back for one check: the count starts again.
        std::fs::create_dir(&drop).unwrap();
        assert_eq!(w.lasting_problem().await, None);
        std::fs::remove_dir(&drop).unwrap();
        assert_eq!(w.lasting_problem().await, None);

        // Another file system than at the start (here: a device number that is not its own).
        std::fs::create_dir(&drop).unwrap();
        let moved = DropWatch {
            device: w.device.map(|d| d ^ 1),
            ..DropWatch::at_start(&drop)
        };
        let p = moved.problem().await.unwrap();
        assert!(
            p.contains("is on another file system than when damwatch started")
                && p.contains("restart damwatch"),
            "{p}"
        );
        // A file where the folder was.
        std::fs::remove_dir(&drop).unwrap();
        std::fs::write(&drop, b"x").unwrap();
        assert_eq!(
            w.problem().await.as_deref(),
            Some("is not a folder any more")
        );
    }
}
