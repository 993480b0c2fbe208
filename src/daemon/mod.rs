//! The daemon: `damwatch run`.
//!
//! In: a validated [`Config`] and a shutdown future (main passes SIGTERM-or-SIGINT, tests a
//! oneshot). Out: epochs processed from the drop folders into the store, alert transitions and
//! emails. Stages: [`watcher`] decides which files are complete (events are hints; a full scan
//! at start and every `rescan_every`), [`pipeline`] turns one file into one transaction, and
//! [`notifier`] delivers the outbox; [`service`] talks to systemd.
//!
//! Files are processed one at a time. The structures with files waiting take turns, one file
//! each; a structure's own files go oldest acquisition first. After every file the loop
//! handles whatever else is due before it takes the next one: a stop, the time-driven checks
//! of [`pipeline::Pipeline::tick`] (every `min(expect_every / 10, 1 h)`: the overdue alert,
//! reminders, disk space, the drop folders, each structure in its own transaction), the
//! rescans and the file events. So a backlog of hundreds of scans in one drop folder delays
//! another structure's scan by one file, and the checks by at most one file.
//!
//! Shutdown does not wait for the epoch in hand: its processing is dropped, so its transaction
//! is either already committed or rolled back, and the file stays in the drop folder (a
//! committed one is recognised by its hash at the next start). Files not yet started stay too.
//! The process exits within a few seconds (an email being sent gets 3 s, work left on blocking
//! threads 1 s).
//!
//! SIGHUP does not reload the configuration: it is logged and otherwise ignored (rather than
//! ending the process, its default action). A reload would have to swap drop folders, rules,
//! recipients and the SMTP settings between two epochs, and a structure's analysis keys cannot
//! change at all once its frame is frozen; a restart does all of that with the code paths that
//! run every day (start-up scan, outbox kept in the database, nothing half-done, since every
//! epoch is one transaction). So: `damwatch check-config`, then `systemctl restart damwatch`.

pub mod interrupted;
pub mod notifier;
pub mod off_loop;
pub mod pipeline;
pub mod service;
pub mod watcher;

use std::future::Future;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use notify::RecursiveMode;
use notify::event::{EventKind, ModifyKind};
use tokio::sync::{Notify, mpsc, watch};
use tokio::time::MissedTickBehavior;
use tracing::{error, info, warn};

use crate::alert::smtp::Mailer;
use crate::config::Config;
use crate::progress;
use crate::store::Store;
use off_loop::{FOLDER_IO_LIMIT, OffLoop, Outcome};
use pipeline::{FileOutcome, Pipeline, READ_ATTEMPTS};
use watcher::Settler;

struct Folder {
    drop: PathBuf,
    /// Its files waiting to settle; listing the folder and looking at the files runs off the
    /// event loop (see [`off_loop`]): a hung network share must not stop the loop.
    settler: OffLoop<Settler>,
    pipeline: Pipeline,
    /// Whether its epochs currently fail to be processed (see [`interrupted`]).
    interruption: interrupted::Interruption,
    /// Whether its time-driven checks (overdue, reminders, disk space) currently fail: kept
    /// apart, since a check that reads fine says nothing about epochs that fail to be written.
    checks_interruption: interrupted::Interruption,
    /// Whether the folder is watched: false while it could not be, since the start (it is
    /// looked at again at every rescan).
    armed: bool,
    /// Its complete files not processed yet, oldest first (see [`order_key`]).
    waiting: Waiting,
    /// Its configured reference, while it could not be taken: none of its files is processed
    /// meanwhile (the first of them would become the reference).
    held: Option<HeldReference>,
}

impl Folder {
    /// Why its structure is not monitored now, for the heartbeat; `None`: it is.
    fn not_monitored(&self) -> Option<String> {
        if let Some(h) = &self.held {
            return Some(format!(
                "its configured reference cannot be taken ({})",
                h.problem
            ));
        }
        (!self.armed).then(|| {
            format!(
                "its drop folder {} cannot be watched (see the drop-folder alert)",
                self.drop.display()
            )
        })
    }

    /// Whether the folder has something to process now: its configured reference when that is
    /// due again, else its waiting files (none while the reference is held).
    fn has_work(&self) -> bool {
        match &self.held {
            Some(h) => h.due,
            None => !self.waiting.is_empty(),
        }
    }
}

/// A folder's complete files not processed yet, in the order of their [`order_key`].
#[derive(Debug, Default)]
struct Waiting {
    order: std::collections::BTreeSet<OrderKey>,
    /// The files in `order`.
    queued: std::collections::HashSet<PathBuf>,
}

impl Waiting {
    /// Adds files the settler handed out, with their order keys. A file already waiting is not
    /// added twice, even when it changed meanwhile (another key): it is read as it is then.
    fn add(&mut self, ready: Vec<OrderKey>) {
        for key in ready {
            if self.queued.insert(key.1.clone()) {
                self.order.insert(key);
            }
        }
    }

    /// Takes the first file: the oldest.
    fn pop_first(&mut self) -> Option<PathBuf> {
        let (_, p) = self.order.pop_first()?;
        self.queued.remove(&p);
        Some(p)
    }

    fn is_empty(&self) -> bool {
        self.order.is_empty()
    }
}

/// The folder whose next file is processed now: the structures with files waiting take turns,
/// one file each, starting at `turn` (then moved past the one chosen), so that a backlog in
/// one drop folder delays another structure's scan by one file, not by the whole backlog.
fn next_folder(folders: &[Folder], turn: &mut usize) -> Option<usize> {
    let n = folders.len();
    let i = (0..n)
        .map(|k| (*turn + k) % n)
        .find(|&i| folders[i].has_work())?;
    *turn = (i + 1) % n;
    Some(i)
}

/// The version of a configured reference file (and of any file that cannot be read, in its
/// failed epoch's key: `pipeline::unreadable_key`): device, inode, size, modification time and
/// change time (which `chmod` and `chown` move too, so that a permission fixed counts as a
/// change); `None` when the file cannot be looked at (missing).
type RefStamp = Option<(u64, u64, u64, i64, i64, i64, i64)>;

fn ref_stamp(path: &Path) -> RefStamp {
    use std::os::unix::fs::MetadataExt as _;
    let m = std::fs::metadata(path).ok()?;
    Some((
        m.dev(),
        m.ino(),
        m.size(),
        m.mtime(),
        m.mtime_nsec(),
        m.ctime(),
        m.ctime_nsec(),
    ))
}

/// A structure's configured reference that could not be taken (missing, unreadable, broken):
/// the structure is not monitored, since its first dropped scan would become the reference,
/// while the other structures are. It is tried again at the rescans (see [`due_references`]).
struct HeldReference {
    /// The configured file.
    path: PathBuf,
    /// Why it is not the reference, naming the file, with what to do.
    problem: String,
    /// `None`: nothing was recorded (a read the operating system refused, a file that changed
    /// while it was read, a database problem): tried again at every rescan. `Some(version)`: it
    /// is recorded as a failed epoch (the `epoch failed` alert told the operators): tried again
    /// once the file is not that version any more (replaced, rewritten, its permissions
    /// changed, or there at last).
    failed_at: Option<RefStamp>,
    /// Not the file's problem: the database or the machine failed (not a configuration
    /// error, even when it holds back every structure).
    not_the_file: bool,
    /// To be tried at the loop's next file turn.
    due: bool,
    /// Looking at the file runs off the loop: a reference on a network share that hangs must
    /// not stop the loop.
    look: OffLoop<()>,
}

impl HeldReference {
    fn new(path: &Path, problem: String, failed_at: Option<RefStamp>) -> Self {
        HeldReference {
            path: path.to_path_buf(),
            problem,
            failed_at,
            not_the_file: false,
            due: false,
            look: OffLoop::new((), || ()),
        }
    }

    /// What the journal says of when it is tried again.
    fn retry(&self) -> &'static str {
        if self.failed_at.is_some() {
            "it is tried again once the file changes"
        } else {
            "it is tried again at every rescan"
        }
    }
}

/// What an attempt to take `path`, the configured reference of `pipeline`'s structure, left:
/// `None` when the structure has its reference now, else why not (see [`HeldReference`]).
/// `before`: the file's version before the attempt. `config`: the configuration file, for what
/// to do.
async fn reference_held(
    pipeline: &Pipeline,
    path: &Path,
    attempt: anyhow::Result<Option<FileOutcome>>,
    before: RefStamp,
    config: &Path,
) -> Option<HeldReference> {
    let name = &pipeline.structure.name;
    let advice = format!(
        "correct the file, or structure[{name}].reference in {}",
        config.display()
    );
    let transient = |what: String| {
        Some(HeldReference::new(
            path,
            format!(
                "structure {name}: the configured reference {} {what}; nothing was stored",
                path.display()
            ),
            None,
        ))
    };
    // How the epoch it was stored as ended.
    let (epoch_id, ended) = match attempt {
        Err(e) => {
            return transient(format!("was not processed: {e:#}")).map(|mut h| {
                h.not_the_file = true;
                h
            });
        }
        Ok(None) => return None,
        Ok(Some(FileOutcome::Changed { reason })) => {
            return transient(format!("changed while it was being read ({reason})"));
        }
        Ok(Some(FileOutcome::Unread { reason, attempt })) => {
            return transient(format!(
                "cannot be read now: {reason} (attempt {attempt} of {READ_ATTEMPTS}; at the \
                 last it is recorded as a failed epoch); {advice}"
            ));
        }
        Ok(Some(FileOutcome::Failed { epoch_id, reason })) => {
            (epoch_id, format!("epoch {epoch_id} failed: {reason}"))
        }
        Ok(Some(FileOutcome::Duplicate { epoch_id })) => {
            // The same content failed the same way before (an earlier start): its stored reason.
            let stored = async {
                let mut conn = pipeline.store.conn().await?;
                anyhow::Ok(crate::store::epochs::by_id(&mut conn, epoch_id).await?)
            }
            .await;
            let ended = match stored {
                Ok(Some(e)) if e.accepted() => format!("it is stored as epoch {epoch_id}"),
                Ok(Some(e)) => format!(
                    "epoch {epoch_id} failed: {}",
                    e.error.as_deref().unwrap_or("no reason was recorded")
                ),
                Ok(None) => format!("epoch {epoch_id} is not stored any more"),
                Err(e) => format!("epoch {epoch_id} failed, and its reason cannot be read: {e:#}"),
            };
            (epoch_id, ended)
        }
        Ok(Some(FileOutcome::Accepted { epoch_id, .. })) => {
            (epoch_id, format!("it is stored as epoch {epoch_id}"))
        }
    };
    match pipeline.has_reference().await {
        Ok(true) => None,
        Ok(false) => Some(HeldReference::new(
            path,
            format!(
                "structure {name}: the configured reference {} did not become the reference: \
                 {ended}; {advice}",
                path.display()
            ),
            Some(before),
        )),
        Err(e) => transient(format!(
            "was processed (epoch {epoch_id}), but whether it is the reference cannot be read: \
             {e:#}"
        )),
    }
}

/// Logs what [`reference_held`] found: an error naming the file and the reason while the
/// reference is held, and when a reference held before is taken.
fn log_reference(name: &str, path: &Path, held: Option<&HeldReference>, was_held: bool) {
    match held {
        Some(h) => error!(
            structure = %name,
            reference = %path.display(),
            problem = %h.problem,
            "this structure is not monitored until its configured reference can be taken: {}",
            h.retry()
        ),
        None if was_held => info!(
            structure = %name,
            reference = %path.display(),
            "the configured reference is the reference now: the structure is monitored"
        ),
        None => {}
    }
}

/// At a rescan: marks each held reference due whose file is worth another attempt (see
/// [`HeldReference::failed_at`]). The file is looked at off the loop, within
/// [`FOLDER_IO_LIMIT`].
async fn due_references(folders: &mut [Folder]) {
    for f in folders.iter_mut() {
        let Some(h) = f.held.as_mut().filter(|h| !h.due) else {
            continue;
        };
        let path = h.path.clone();
        let now = match h.look.run(FOLDER_IO_LIMIT, move |_| ref_stamp(&path)).await {
            Outcome::Done(v) => v,
            Outcome::TimedOut => {
                warn!(reference = %h.path.display(), limit_s = FOLDER_IO_LIMIT.as_secs(), "the configured reference did not answer within the limit (a hung network share?): it is looked at again at the next rescan");
                continue;
            }
            Outcome::Busy | Outcome::Panicked => continue,
        };
        h.due = h.failed_at.is_none_or(|was| was != now);
    }
}

/// Runs `work` (one file's processing) until it ends or `shutdown` completes (`None`: the
/// processing is dropped, its transaction, not committed, rolls back). Meanwhile the watchdog
/// (`watchdog_on`) is pinged only while the work moves ([`progress`]): a long epoch is not
/// killed, a hung one is.
async fn watched<T>(
    work: impl Future<Output = T>,
    shutdown: &mut (impl Future<Output = ()> + Unpin),
    watchdog: &mut tokio::time::Interval,
    watchdog_on: bool,
    path: &Path,
) -> Option<T> {
    tokio::pin!(work);
    let mut seen = progress::ticks();
    loop {
        tokio::select! {
            r = &mut work => break Some(r),
            () = &mut *shutdown => {
                info!(path = %path.display(), "stopping during this file: it is left for the next start");
                break None;
            }
            _ = watchdog.tick(), if watchdog_on => {
                let now = progress::ticks();
                if now != seen {
                    service::watchdog();
                    seen = now;
                } else {
                    warn!(path = %path.display(), "no progress on this file since the last watchdog check");
                }
            }
        }
    }
}

/// Forgets a file in the folder's settler (no I/O; a settler held by a hung call is left as it
/// is: it takes the file again once it is back, and the store's hash check makes that harmless).
fn forget(f: &mut Folder, p: &Path) {
    if let Some(s) = f.settler.here() {
        s.forget(p);
    }
}

/// Logs a drop folder's file-system work that did not happen: at the moment it times out
/// (once), and a panic; a call skipped while an earlier one hangs is only a debug line (the
/// check runs every few seconds; the drop-folder alert tells the operators).
fn folder_io_problem<R>(drop: &Path, what: &str, outcome: &Outcome<R>) {
    match outcome {
        Outcome::Done(_) => {}
        Outcome::TimedOut => warn!(
            folder = %drop.display(),
            limit_s = FOLDER_IO_LIMIT.as_secs(),
            "{what} the drop folder did not return within the limit (a hung network share?): it is not waited for, and the folder is skipped until it returns"
        ),
        Outcome::Busy => {
            tracing::debug!(folder = %drop.display(), "{what} the drop folder skipped: an earlier call has not returned")
        }
        Outcome::Panicked => {
            error!(folder = %drop.display(), "{what} the drop folder panicked; its files are looked at afresh")
        }
    }
}

/// Where a waiting file stands in its folder's queue: a time, then the path.
type OrderKey = (chrono::DateTime<chrono::Utc>, PathBuf);

/// Oldest first: the time in the name, else the mtime (the sidecar's time is read later, by
/// the pipeline; ordering by it would need every sidecar parsed here). It looks at the file:
/// called off the loop, with the settler.
fn order_key(p: &Path) -> OrderKey {
    let t = p
        .file_name()
        .and_then(|n| n.to_str())
        .and_then(crate::ingest::time_from_name)
        .or_else(|| {
            std::fs::metadata(p)
                .and_then(|m| m.modified())
                .ok()
                .map(chrono::DateTime::<chrono::Utc>::from)
        })
        .unwrap_or_default();
    (t, p.to_path_buf())
}

/// How often the time-driven checks run: a tenth of the shortest `expect_every`,
/// `repeat_every`, `heartbeat_every` or `[store] backup_every` (an overdue alert, a reminder or
/// a heartbeat is then at most 10 % late), at most hourly (a check is a few reads), at least
/// every 100 ms (short test configurations).
pub fn tick_interval(config: &Config) -> Duration {
    let hour = Duration::from_secs(3600);
    config
        .structures
        .iter()
        .filter(|s| s.drop.is_some())
        .flat_map(|s| {
            s.expect_every.into_iter().chain(s.heartbeat_every).chain(
                s.alert_rules
                    .iter()
                    .filter_map(|r| r.repeat_every.and_then(|d| d.to_std().ok())),
            )
        })
        .chain(config.store.backup_every)
        .map(|d| d / 10)
        .min()
        .unwrap_or(hour)
        .clamp(Duration::from_millis(100), hour)
}

/// How long a stop waits for the notifier's email in progress.
const NOTIFIER_STOP: Duration = Duration::from_secs(3);

/// Before a start that cannot monitor anything exits: lets the notifier (already told to
/// stop) end its pass, then makes one more delivery pass over the due rows, within the SMTP
/// timeout of each conversation and [`EXIT_DELIVERY_LIMIT`] in all. What is not delivered
/// stays in the outbox for the next start.
async fn deliver_before_exit(
    store: &Store,
    notifier: Option<tokio::task::JoinHandle<()>>,
    mailer: Option<&Mailer>,
) {
    let (Some(n), Some(mailer)) = (notifier, mailer) else {
        return;
    };
    stop_notifier(n).await;
    match tokio::time::timeout(EXIT_DELIVERY_LIMIT, notifier::deliver_due(store, mailer)).await {
        Ok(Ok(_)) => {}
        Ok(Err(e)) => {
            warn!(error = %format!("{e:#}"), "the queued emails could not be delivered before the exit: they stay in the outbox for the next start");
        }
        Err(_) => {
            warn!(
                limit_s = EXIT_DELIVERY_LIMIT.as_secs(),
                "the queued emails were not all delivered before the exit: the rest stay in the outbox for the next start"
            );
        }
    }
}

/// Waits for the notifier, already told to stop, to end its pass, at most [`NOTIFIER_STOP`]:
/// an SMTP conversation in progress may take up to its timeout. True when it ended; otherwise
/// it is aborted, and the row it was sending stays pending, sent again (same Message-ID) by
/// the next delivery pass.
async fn stop_notifier(n: tokio::task::JoinHandle<()>) -> bool {
    let abort = n.abort_handle();
    if tokio::time::timeout(NOTIFIER_STOP, n).await.is_err() {
        abort.abort();
        return false;
    }
    true
}

/// How long a start that cannot monitor anything waits for its queued emails before it exits.
const EXIT_DELIVERY_LIMIT: Duration = Duration::from_secs(60);

/// How long `run_main` waits, after the loop ended, for work left on blocking threads (an
/// abandoned fit) before the process exits anyway.
const BLOCKING_STOP: Duration = Duration::from_secs(1);

/// Emails the structure's recipients directly that its epochs cannot be processed (see
/// [`interrupted`]), from a task of its own: a slow or dead mail server must not hold up the
/// loop (nor its watchdog pings). Says so in the log when it cannot.
fn tell_interrupted(
    f: &mut Folder,
    mailer: Option<&Arc<Mailer>>,
    file: Option<&Path>,
    reason: &str,
    retry_every: Duration,
) {
    let st = f.pipeline.structure.clone();
    let state = if file.is_some() {
        &mut f.interruption
    } else {
        &mut f.checks_interruption
    };
    let (Some(mailer), Some(lists)) = (mailer, &st.recipient_lists) else {
        error!(structure = %st.name, "monitoring interrupted, and no [smtp] or no recipients to tell");
        return;
    };
    let Some((since, failures)) = state.current() else {
        return;
    };
    let message = match interrupted::interrupted_message(
        &mailer.config().from,
        lists,
        &st.name,
        file,
        reason,
        since,
        failures,
        retry_every,
    ) {
        Ok(m) => m,
        Err(e) => {
            error!(structure = %st.name, error = %e, "cannot build the interruption email");
            return;
        }
    };
    let failed = state.sent(Instant::now());
    info!(structure = %st.name, failures, "monitoring interrupted: emailing the recipients directly");
    send_direct(mailer, message, st, "interruption", Some(failed));
}

/// Sends `message` (the `what` email of structure `st`) from a task of its own and logs how it
/// went; a failure sets `failed`, when given, so the next occasion sends again.
fn send_direct(
    mailer: &Arc<Mailer>,
    message: lettre::Message,
    st: Arc<crate::config::StructureConfig>,
    what: &'static str,
    failed: Option<Arc<std::sync::atomic::AtomicBool>>,
) {
    let mailer = mailer.clone();
    tokio::spawn(async move {
        match mailer.send(&message).await {
            Ok(_) => info!(structure = %st.name, email = what, "emailed the recipients directly"),
            Err(e) => {
                if let Some(f) = failed {
                    f.store(true, std::sync::atomic::Ordering::Relaxed);
                }
                error!(structure = %st.name, email = what, error = %e, "the direct email failed")
            }
        }
    });
}

/// Emails the structure's recipients directly, from a task of its own, that its epochs are
/// processed again.
fn tell_resumed(f: &Folder, mailer: Option<&Arc<Mailer>>, file: Option<&Path>) {
    let st = f.pipeline.structure.clone();
    let (Some(mailer), Some(lists)) = (mailer, &st.recipient_lists) else {
        return;
    };
    let message = match interrupted::resumed_message(&mailer.config().from, lists, &st.name, file) {
        Ok(m) => m,
        Err(e) => {
            error!(structure = %st.name, error = %e, "cannot build the resumed email");
            return;
        }
    };
    info!(structure = %st.name, "monitoring resumed: emailing the recipients directly");
    send_direct(mailer, message, st, "resumed", None);
}

/// Notes the run alive (see [`crate::store::runs`]); a failure is only logged (the run then
/// looks older than it is).
async fn seen(store: &Store, now: chrono::DateTime<chrono::Utc>) {
    let r = async {
        let mut conn = store.conn().await?;
        crate::store::runs::seen(&mut conn, &crate::store::ts(now)).await
    }
    .await;
    if let Err(e) = r {
        warn!(error = %e, "cannot note the daemon alive in the database");
    }
}

/// [`runs_again`], with its failure logged (the caller tries again at the next alert check):
/// true when the report is queued.
async fn report_runs_again(
    store: &Store,
    config: &Config,
    started: chrono::DateTime<chrono::Utc>,
) -> bool {
    match runs_again(store, config, started).await {
        Ok(()) => true,
        Err(e) => {
            error!(error = %format!("{e:#}"), "cannot report the earlier runs that stopped uncleanly (retried at the next alert check)");
            false
        }
    }
}

/// Once the run has kept going for `[daemon] stable_after`: earlier runs that died and were not
/// reported yet are emailed to every recipient of every structure (through the outbox, like
/// alerts) and marked reported, in one transaction.
async fn runs_again(
    store: &Store,
    config: &Config,
    started: chrono::DateTime<chrono::Utc>,
) -> anyhow::Result<()> {
    use crate::store::runs;
    let mut tx = store.begin(crate::store::FailAt::never()).await?;
    let deaths = runs::unreported_deaths(tx.conn()?).await?;
    if deaths.is_empty() {
        tx.rollback().await?;
        return Ok(());
    }
    let now = crate::store::now();
    let to = config.all_recipients();
    match &config.smtp {
        Some(smtp) if !to.is_empty() => {
            let (subject, body) = runs::runs_again_text(
                &crate::down::host_name(),
                started,
                &crate::alert::rules::fmt_span(
                    chrono::TimeDelta::from_std(config.daemon.stable_after)
                        .unwrap_or(chrono::TimeDelta::MAX),
                ),
                &deaths,
            );
            tx.insert_outbox(&crate::store::alerts::NewOutbox {
                structure_id: None,
                epoch_id: None,
                message_id: format!(
                    "<damwatch.runs-again.{}.{}@{}>",
                    std::process::id(),
                    started.timestamp_millis(),
                    smtp.from.email.domain()
                ),
                recipients: to.iter().map(|m| m.to_string()).collect(),
                subject,
                body_text: body,
                body_html: None,
                at: now.clone(),
            })
            .await?;
            info!(
                runs = deaths.len(),
                "earlier runs stopped uncleanly: emailing that damwatch runs again"
            );
        }
        _ => warn!(
            runs = deaths.len(),
            "earlier runs stopped uncleanly, and no [smtp] or no recipients to tell"
        ),
    }
    runs::reported(tx.conn()?, &deaths, &now).await?;
    tx.commit().await?;
    Ok(())
}

/// Runs the daemon until `shutdown` completes.
pub async fn run(config: Config, shutdown: impl Future<Output = ()>) -> anyhow::Result<()> {
    let store = Store::open(&config.store.path)
        .await
        .with_context(|| format!("opening the database {}", config.store.path.display()))?;
    let started = chrono::Utc::now();
    {
        let mut conn = store.conn().await?;
        crate::store::runs::begin(
            &mut conn,
            &crate::down::host_name(),
            &crate::store::ts(started),
        )
        .await?;
    }
    let (stop_tx, stop_rx) = watch::channel(false);
    let wake = Arc::new(Notify::new());
    let smtp = config.smtp.clone().map(Arc::new);
    // One mailer: the notifier's (the outbox) and the direct emails of an interruption.
    let mailer = match &smtp {
        Some(s) => Some(Arc::new(
            Mailer::new(s).context("setting up email delivery")?,
        )),
        None => None,
    };
    let notifier = match (&smtp, &mailer) {
        (Some(s), Some(mailer)) => {
            let mailer = mailer.clone();
            // Poll at most as slowly as the first retry wait, so a short configured backoff
            // (tests, a local relay) is honoured; at least every minute otherwise.
            let poll = s.retry.initial.min(Duration::from_secs(60));
            Some(tokio::spawn(notifier::run(
                store.clone(),
                mailer,
                wake.clone(),
                stop_rx.clone(),
                poll,
            )))
        }
        _ => None,
    };

    let (ev_tx, mut ev_rx) = mpsc::unbounded_channel::<notify::Event>();
    let handler = move |res: notify::Result<notify::Event>| match res {
        Ok(ev) => {
            let _ = ev_tx.send(ev);
        }
        Err(e) => warn!(error = %e, "file watcher error (the periodic rescan covers it)"),
    };
    let d = &config.daemon;
    let mut fs_watcher: Box<dyn notify::Watcher + Send> = if d.poll {
        Box::new(
            notify::PollWatcher::new(
                handler,
                notify::Config::default().with_poll_interval(d.poll_every),
            )
            .context("starting the poll watcher")?,
        )
    } else {
        Box::new(notify::recommended_watcher(handler).context("starting the file watcher")?)
    };
    let mut folders = Vec::new();
    // A structure whose drop folder cannot be watched at the start (a network share not mounted
    // yet) does not stop the others: it is looked at again at every rescan, and the drop-folder
    // check of the time-driven ticks raises its `system:drop_unreadable` meanwhile. Only when
    // no drop folder at all can be watched is that a configuration error.
    let mut problems = Vec::new();
    for st in &config.structures {
        let Some(drop) = &st.drop else { continue };
        let problem = match crate::config::drop_folder_problem(st, &config.source) {
            Some(p) => Some(p),
            None => fs_watcher
                .watch(drop, RecursiveMode::NonRecursive)
                .err()
                .map(|e| format!("structure {}: watching {}: {e}", st.name, drop.display())),
        };
        if let Some(p) = &problem {
            error!(structure = %st.name, problem = %p, "this structure is not monitored until its drop folder can be watched: looked at again at every rescan");
            problems.push((st.name.clone(), p.clone()));
        }
        folders.push(Folder {
            armed: problem.is_none(),
            drop: drop.clone(),
            settler: {
                let settle = d.settle;
                OffLoop::new(Settler::new(settle), move || Settler::new(settle))
            },
            pipeline: Pipeline {
                store: store.clone(),
                structure: Arc::new(st.clone()),
                smtp: smtp.clone(),
                on_done: d.on_done,
                disk: Some((config.store.path.clone(), config.store.min_free_mb)),
                checked_reference: Arc::default(),
                read_failures: Arc::default(),
                backup_every: config.store.backup_every,
                drop_watch: Some(Arc::new(pipeline::DropWatch::at_start(drop))),
            },
            interruption: interrupted::Interruption::default(),
            checks_interruption: interrupted::Interruption::default(),
            waiting: Default::default(),
            held: None,
        });
    }
    if !folders.is_empty() && problems.len() == folders.len() {
        return Err(crate::config::ConfigError::Invalid {
            path: config.source.clone(),
            key: problems
                .iter()
                .map(|(n, _)| format!("structure[{n}].drop"))
                .collect::<Vec<_>>()
                .join(", "),
            reason: format!(
                "no drop folder can be watched: {}",
                problems
                    .iter()
                    .map(|(_, p)| p.as_str())
                    .collect::<Vec<_>>()
                    .join("; ")
            ),
        }
        .into());
    }
    async fn rescan(folders: &mut [Folder], fs_watcher: &mut (dyn notify::Watcher + Send)) {
        for f in folders.iter_mut() {
            if !f.armed {
                let dir = f.drop.clone();
                match f.settler.run(FOLDER_IO_LIMIT, move |_| dir.is_dir()).await {
                    Outcome::Done(true) => {}
                    Outcome::Done(false) => continue,
                    other => {
                        folder_io_problem(&f.drop, "looking for", &other);
                        continue;
                    }
                }
                if let Err(e) = fs_watcher.watch(&f.drop, RecursiveMode::NonRecursive) {
                    warn!(folder = %f.drop.display(), error = %e, "the drop folder is there but cannot be watched yet");
                    continue;
                }
                f.armed = true;
                // Its file system from now on, for the check that it stays mounted.
                f.pipeline.drop_watch = Some(Arc::new(pipeline::DropWatch::at_start(&f.drop)));
                info!(structure = %f.pipeline.structure.name, folder = %f.drop.display(), "the drop folder can be watched now: the structure is monitored");
            }
            let drop = f.drop.clone();
            let scanned = f
                .settler
                .run(FOLDER_IO_LIMIT, move |s| {
                    let now = Instant::now();
                    watcher::scan(&drop)
                        .map(|files| files.iter().for_each(|p| s.saw(p, false, now)))
                })
                .await;
            match scanned {
                Outcome::Done(Ok(())) => {}
                Outcome::Done(Err(e)) => {
                    warn!(folder = %f.drop.display(), error = %e, "cannot scan the drop folder")
                }
                other => folder_io_problem(&f.drop, "scanning", &other),
            }
        }
    }
    // Every watched structure has its row from the first start on: the overdue check counts
    // from it while no epoch was ever accepted.
    for f in &folders {
        let st = &f.pipeline.structure;
        let mut tx = store.begin(crate::store::FailAt::never()).await?;
        tx.upsert_structure(
            &st.name,
            &serde_json::to_string(&**st).context("serialising a structure's configuration")?,
            &crate::store::now(),
        )
        .await?;
        tx.commit().await?;
    }
    // Files on which an earlier run died (see store::attempts): said at every start until the
    // file is processed or set aside.
    for f in &folders {
        let mut conn = store.conn().await?;
        for s in crate::store::attempts::left_over(&mut conn, &f.pipeline.structure.name).await? {
            warn!(structure = %f.pipeline.structure.name, path = %s.path, started_at = %s.started_at, run = %s.run, "an earlier run of the daemon stopped while processing this file (a crash, a kill, a power cut); a file is set aside after {} such runs", crate::store::attempts::STOPS_BEFORE_SET_ASIDE);
        }
    }
    // A configured reference goes first, before any dropped scan can become the reference. One
    // that cannot be taken (missing, unreadable, broken) holds its structure back (none of its
    // files is processed) and is tried again at the rescans; the other structures run. A broken
    // one is recorded as a failed epoch, so the `epoch failed` alert tells the operators.
    for f in folders.iter_mut() {
        let Some(r) = f.pipeline.structure.reference.clone() else {
            continue;
        };
        let before = ref_stamp(&r);
        // Before READY=1, so systemd's start timeout runs: while the reference's work moves
        // (a large file takes minutes), ask for more time, as the watchdog pings do later.
        let first = {
            let work = f.pipeline.reference_first();
            tokio::pin!(work);
            let mut seen = progress::ticks();
            let mut extend = tokio::time::interval(service::START_EXTEND_EVERY);
            extend.tick().await;
            loop {
                tokio::select! {
                    r = &mut work => break r,
                    _ = extend.tick() => {
                        let now = progress::ticks();
                        if now != seen {
                            service::extend_start_timeout();
                            seen = now;
                        }
                    }
                }
            }
        };
        if let Ok(Some(o)) = &first {
            info!(structure = %f.pipeline.structure.name, reference = %r.display(), outcome = ?o, "configured reference processed");
        }
        f.held = reference_held(&f.pipeline, &r, first, before, &config.source).await;
        log_reference(&f.pipeline.structure.name, &r, f.held.as_ref(), false);
        if f.held.is_some() {
            // An `epoch failed` email may be queued.
            wake.notify_one();
        }
    }
    // Only when no structure can be monitored at all is that a configuration error.
    let unmonitored: Vec<(String, &str)> = folders
        .iter()
        .filter_map(|f| {
            let name = &f.pipeline.structure.name;
            match (&f.held, problems.iter().find(|(n, _)| n == name)) {
                (Some(h), _) => Some((format!("structure[{name}].reference"), h.problem.as_str())),
                (None, Some((_, p))) => Some((format!("structure[{name}].drop"), p.as_str())),
                (None, None) => None,
            }
        })
        .collect();
    if !folders.is_empty() && unmonitored.len() == folders.len() {
        let error = crate::config::ConfigError::Invalid {
            path: config.source.clone(),
            key: unmonitored
                .iter()
                .map(|(k, _)| k.as_str())
                .collect::<Vec<_>>()
                .join(", "),
            reason: format!(
                "no structure can be monitored: {}",
                unmonitored
                    .iter()
                    .map(|(_, p)| *p)
                    .collect::<Vec<_>>()
                    .join("; ")
            ),
        };
        // What this start queued (the `epoch failed` email of a broken or set-aside
        // reference) goes out before the exit, not only at the next start that runs.
        let _ = stop_tx.send(true);
        deliver_before_exit(&store, notifier, mailer.as_deref()).await;
        // A database or machine failure is not the configuration's: exit as any failed start
        // (systemd restarts it), not with the configuration-error status.
        if folders
            .iter()
            .any(|f| f.held.as_ref().is_some_and(|h| h.not_the_file))
        {
            anyhow::bail!("{error}");
        }
        return Err(error.into());
    }
    rescan(&mut folders, &mut *fs_watcher).await;
    service::ready();
    info!(folders = folders.len(), "damwatch running");
    // The file it started with, for the emails and checks that need it once it cannot be
    // used (see crate::last_good).
    let dir = crate::last_good::save_dir(&config);
    match crate::last_good::save(&dir, &config, chrono::Utc::now()) {
        Ok(p) => info!(copy = %p.display(), "configuration saved as the last good one"),
        Err(e) => {
            warn!(error = %e, "the configuration was not saved as the last good one: if it cannot be used later, the email that damwatch stopped cannot be sent")
        }
    }

    let check_every = (d.settle / 4).clamp(Duration::from_millis(20), Duration::from_secs(5));
    let mut check = tokio::time::interval(check_every);
    // After a long file, one check and one rescan, not a burst of the ones it missed.
    check.set_missed_tick_behavior(MissedTickBehavior::Delay);
    let mut rescan_tick = tokio::time::interval(d.rescan_every);
    rescan_tick.set_missed_tick_behavior(MissedTickBehavior::Delay);
    rescan_tick.tick().await;
    let watchdog_every = service::watchdog_interval();
    let mut watchdog = tokio::time::interval(watchdog_every.unwrap_or(Duration::from_secs(3600)));
    let alert_every = tick_interval(&config);
    let mut alert_tick = tokio::time::interval(alert_every);
    alert_tick.set_missed_tick_behavior(MissedTickBehavior::Delay);
    let mut processed: u64 = 0;
    let mut stopping = false;
    let stable = tokio::time::sleep(d.stable_after);
    tokio::pin!(stable);
    let mut stable_seen = false;
    // The report of earlier runs that died is retried at every alert tick until it is queued
    // (a database that was busy or full at the moment must not lose it until the next start).
    let mut runs_reported = false;
    tokio::pin!(shutdown);
    // The folder whose file comes next when several have files waiting (see `next_folder`).
    let mut turn = 0;
    while !stopping {
        let has_work = folders.iter().any(Folder::has_work);
        // Biased: in this order, so that a stop, then the ticks, then the file events all go
        // before the next file.
        tokio::select! {
            biased;
            () = &mut shutdown => break,
            () = &mut stable, if !stable_seen => {
                stable_seen = true;
                runs_reported = report_runs_again(&store, &config, started).await;
                wake.notify_one();
            }
            _ = rescan_tick.tick() => {
                due_references(&mut folders).await;
                rescan(&mut folders, &mut *fs_watcher).await;
            }
            _ = watchdog.tick(), if watchdog_every.is_some() => service::watchdog(),
            _ = alert_tick.tick() => {
                let now = chrono::Utc::now();
                seen(&store, now).await;
                if stable_seen && !runs_reported {
                    runs_reported = report_runs_again(&store, &config, started).await;
                    if runs_reported {
                        wake.notify_one();
                    }
                }
                for f in folders.iter_mut() {
                    let not_monitored = f.not_monitored();
                    match f.pipeline.tick(now, not_monitored.as_deref()).await {
                        Ok(n) => {
                            if n > 0 {
                                info!(structure = %f.pipeline.structure.name, emails = n, "time-driven emails queued");
                                wake.notify_one();
                            }
                            if f.checks_interruption.succeeded() {
                                tell_resumed(f, mailer.as_ref(), None);
                            }
                        }
                        Err(e) => {
                            let reason = format!("{e:#}");
                            error!(structure = %f.pipeline.structure.name, error = %reason, "time-driven alert check failed");
                            if f.checks_interruption.failed(Instant::now()) {
                                tell_interrupted(f, mailer.as_ref(), None, &reason, alert_every);
                            }
                        }
                    }
                }
            }
            _ = check.tick() => {
                for f in folders.iter_mut() {
                    let ready = match f.settler.run(FOLDER_IO_LIMIT, |s| {
                        s.ready(Instant::now()).iter().map(|p| order_key(p)).collect()
                    }).await {
                        Outcome::Done(r) => r,
                        other => {
                            folder_io_problem(&f.drop, "checking the files of", &other);
                            continue;
                        }
                    };
                    f.waiting.add(ready);
                }
            }
            Some(ev) = ev_rx.recv() => {
                let renamed = matches!(ev.kind, EventKind::Modify(ModifyKind::Name(_)));
                for f in folders.iter_mut() {
                    let paths: Vec<PathBuf> = ev
                        .paths
                        .iter()
                        .filter(|p| p.parent() == Some(f.drop.as_path()))
                        .cloned()
                        .collect();
                    if paths.is_empty() {
                        continue;
                    }
                    // Not seen now (the folder is busy or hung): the periodic rescan finds them.
                    let seen = f
                        .settler
                        .run(FOLDER_IO_LIMIT, move |s| {
                            let now = Instant::now();
                            paths.iter().for_each(|p| s.saw(p, renamed, now));
                        })
                        .await;
                    if seen != Outcome::Done(()) {
                        folder_io_problem(&f.drop, "looking at new files in", &seen);
                    }
                }
            }
            // One file, then the loop selects again: whatever else is due (a tick, an event, a
            // stop) goes first, as the select is biased towards the branches above.
            () = std::future::ready(()), if has_work => {
                let Some(i) = next_folder(&folders, &mut turn) else { continue };
                let f = &mut folders[i];
                // A stop during a file does not wait for it: the processing is dropped, its
                // transaction (not committed) rolls back and the file stays for the next
                // start. A numerical step still running on a blocking thread is left behind
                // (`run_main` does not wait for it).
                if let Some(h) = f.held.as_mut() {
                    // Its configured reference is due again: before any of its files.
                    h.due = false;
                    let r = h.path.clone();
                    let before = ref_stamp(&r);
                    let work = f.pipeline.reference_first();
                    let Some(attempt) = watched(work, &mut shutdown, &mut watchdog, watchdog_every.is_some(), &r).await else {
                        stopping = true;
                        continue;
                    };
                    let held = reference_held(&f.pipeline, &r, attempt, before, &config.source).await;
                    log_reference(&f.pipeline.structure.name, &r, held.as_ref(), true);
                    f.held = held;
                    wake.notify_one();
                    continue;
                }
                let Some(p) = f.waiting.pop_first() else { continue };
                // The sidecar it has now is the one its epoch gets: only one that arrives
                // after this is late (see `watcher`). Not noted (the folder hangs): a sidecar
                // that arrived while the file waited may be warned about as late.
                let read = p.clone();
                let noted = f.settler.run(FOLDER_IO_LIMIT, move |s| s.reading(&read)).await;
                if noted != Outcome::Done(()) {
                    folder_io_problem(&f.drop, "looking at the sidecar of a file in", &noted);
                }
                let result = watched(f.pipeline.process(&p), &mut shutdown, &mut watchdog, watchdog_every.is_some(), &p).await;
                let Some(result) = result else {
                    stopping = true;
                    continue;
                };
                match result {
                    Ok(FileOutcome::Changed { reason }) => {
                        // Not the database's doing, and nothing stored: the file is offered
                        // again once it is stable (forgotten, it settles anew).
                        warn!(path = %p.display(), reason = %reason, "the file changed while it was being read; nothing stored, it is read again once it is stable");
                        forget(f, &p);
                    }
                    Ok(FileOutcome::Unread { reason, attempt }) => {
                        // Not the scan's fault either: forgotten, the next rescan offers it
                        // again; the last attempt fails it.
                        warn!(path = %p.display(), reason = %reason, attempt, of = READ_ATTEMPTS, "the file could not be read; nothing stored, it is read again at the next rescan");
                        forget(f, &p);
                        if std::fs::symlink_metadata(&p)
                            .is_err_and(|e| e.kind() == std::io::ErrorKind::NotFound)
                        {
                            // Moved away meanwhile: nothing to count any more.
                            f.pipeline.read_failures.clear(&p);
                        }
                    }
                    Ok(o) => {
                        if f.interruption.succeeded() {
                            tell_resumed(f, mailer.as_ref(), Some(&p));
                        }
                        processed += 1;
                        match &o {
                            FileOutcome::Accepted { epoch_id, emails } => info!(path = %p.display(), epoch = epoch_id, emails, "epoch accepted"),
                            FileOutcome::Duplicate { epoch_id } => info!(path = %p.display(), epoch = epoch_id, "already processed (same content)"),
                            FileOutcome::Failed { epoch_id, reason } => warn!(path = %p.display(), epoch = epoch_id, reason = %reason, "epoch failed, file quarantined"),
                            FileOutcome::Changed { .. } | FileOutcome::Unread { .. } => {}
                        }
                        if !p.exists() {
                            // Filed away: a sidecar arriving for it now is late.
                            if let Some(s) = f.settler.here() {
                                s.filed_away(&p);
                            }
                        }
                        wake.notify_one();
                        seen(&store, chrono::Utc::now()).await;
                        service::status(&format!("{processed} files processed; last {}", p.display()));
                    }
                    Err(e) => {
                        // A database problem (or a reference that changed under the epoch):
                        // nothing was committed and the file stays. Forgotten here, the next
                        // rescan offers it again (after `settle`), so it is retried every
                        // `rescan_every` until it goes through.
                        let reason = format!("{e:#}");
                        error!(path = %p.display(), error = %reason, "epoch not processed; retried at the next rescan");
                        forget(f, &p);
                        if f.interruption.failed(Instant::now()) {
                            tell_interrupted(f, mailer.as_ref(), Some(&p), &reason, d.rescan_every);
                        }
                    }
                }
            }
        }
    }
    service::stopping();
    info!("shutting down");
    drop(fs_watcher);
    let _ = stop_tx.send(true);
    if let Some(n) = notifier
        && !stop_notifier(n).await
    {
        warn!(
            "the email in progress did not finish within {NOTIFIER_STOP:?}: sent again at the next start"
        );
    }
    // A clean stop is not a death on the file in hand (see store::attempts), nor of the run.
    let ended = async {
        let mut conn = store.conn().await?;
        crate::store::attempts::end_run(&mut conn).await?;
        crate::store::runs::end(&mut conn, &crate::store::now()).await
    }
    .await;
    if let Err(e) = ended {
        warn!(error = %e, "the stop could not be recorded against the file in hand; it counts as one stop on that file");
    }
    store.close().await;
    Ok(())
}

/// `damwatch run`: loads the configuration and runs until SIGTERM or SIGINT. SIGHUP is logged
/// and ignored (see the module documentation).
pub fn run_main(config_path: &Path) -> anyhow::Result<()> {
    let config = Config::load(config_path)?;
    let rt = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    let result = rt.block_on(async move {
        // Registered before anything else runs: from here on SIGTERM and SIGHUP are ours, not
        // the default action (which ends the process at once).
        #[cfg(unix)]
        let (term, hup) = {
            use tokio::signal::unix::{SignalKind, signal};
            (
                signal(SignalKind::terminate()).context("listening for SIGTERM")?,
                signal(SignalKind::hangup()).context("listening for SIGHUP")?,
            )
        };
        let shutdown = async move {
            #[cfg(unix)]
            {
                let (mut term, mut hup) = (term, hup);
                let hangups = async {
                    while hup.recv().await.is_some() {
                        warn!(
                            "SIGHUP: the configuration is not reloaded; check it with \
                             `damwatch check-config` and restart the daemon to apply it"
                        );
                    }
                    std::future::pending::<()>().await;
                };
                tokio::select! {
                    _ = term.recv() => info!("SIGTERM received"),
                    _ = tokio::signal::ctrl_c() => info!("SIGINT received"),
                    () = hangups => {}
                }
            }
            #[cfg(not(unix))]
            {
                let _ = tokio::signal::ctrl_c().await;
            }
        };
        run(config, shutdown).await
    });
    // Not the runtime's drop, which would wait for an abandoned fit to finish.
    rt.shutdown_timeout(BLOCKING_STOP);
    result
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;

    fn config(expect: Option<&str>, drop: bool) -> Config {
        let mut text = String::from(
            "version = 1\n[[structure]]\nname = \"w\"\nsurface = \"concrete\"\nfield_size = 1\n",
        );
        if drop {
            text.push_str("drop = \"d\"\n");
        }
        if let Some(e) = expect {
            text.push_str(&format!("expect_every = \"{e}\"\n"));
        }
        Config::from_toml(&text, Path::new("/etc/damwatch/damwatch.toml")).unwrap()
    }

    #[test]
    fn waiting_files_come_oldest_first_and_once_until_taken() {
        let at = |h: u32| chrono::DateTime::from_timestamp(i64::from(h) * 3600, 0).unwrap();
        let (a, b, c) = (
            PathBuf::from("d/a"),
            PathBuf::from("d/b"),
            PathBuf::from("d/c"),
        );
        let mut w = Waiting::default();
        w.add(vec![(at(3), a.clone()), (at(1), b.clone())]);
        // `a` again, changed meanwhile (another time): it keeps its place, not a second one.
        w.add(vec![(at(0), a.clone()), (at(2), c.clone())]);
        assert_eq!(w.pop_first(), Some(b.clone()));
        assert_eq!(w.pop_first(), Some(c));
        // Taken, a file can wait again.
        w.add(vec![(at(5), b.clone())]);
        assert_eq!(w.pop_first(), Some(a));
        assert_eq!(w.pop_first(), Some(b));
        assert_eq!(w.pop_first(), None);
        assert!(w.is_empty());
    }

    #[test]
    fn the_alert_tick_is_a_tenth_of_expect_every_within_100_ms_and_1_h() {
        let hour = Duration::from_secs(3600);
        assert_eq!(
            tick_interval(&config(Some("3s"), true)),
            Duration::from_millis(300)
        );
        assert_eq!(tick_interval(&config(Some("14d"), true)), hour);
        assert_eq!(
            tick_interval(&config(Some("500ms"), true)),
            Duration::from_millis(100)
        );
        assert_eq!(tick_interval(&config(None, true)), hour);
        // A structure the daemon does not watch (no drop folder) does not set the pace.
        assert_eq!(tick_interval(&config(Some("3s"), false)), hour);
    }
}
