//! The SQLite store: structures, epochs, per-field results, comparisons, trends, alerts, outbox.
//!
//! In: a database path (created if missing) and typed rows from the epoch pipeline
//! ([`crate::ingest`]). Out: [`Store`], a cloneable handle on a connection pool, and
//! [`StoreTx`], one write transaction. The schema lives in `migrations/` (embedded in the binary
//! by [`MIGRATOR`] and applied by [`Store::open`]). One file per aggregate: [`structures`],
//! [`epochs`], [`results`] (field results and comparisons), [`trends`], [`alerts`] (alerts,
//! events, outbox), [`alert_states`] (the daemon's alert states, acknowledged by operators),
//! [`silences`]; [`report`] reads them back for `report`, `trend` and `export`.
//!
//! Every connection runs with WAL, `foreign_keys = ON`, `synchronous = FULL` (a commit is on disk
//! when it returns: a power cut never loses an accepted epoch) and a busy timeout (the daemon and
//! a CLI command may write at the same time). Queries are runtime-checked `sqlx::query`, with
//! portable SQL so the same statements can run on PostgreSQL (see the first migration's notes).
//!
//! A new database gets 16 KiB pages instead of SQLite's 4 KiB: an epoch of a large structure
//! appends tens of thousands of wide rows, and with bigger pages that transaction took 0.21–0.23 s
//! instead of 0.32 s (`cargo bench --bench store`, 10 000 fields; 64 KiB pages were no faster).
//! An existing database keeps the page size it was made with (SQLite cannot change it in WAL
//! mode); that is harmless, only slower.
//!
//! Every statement of a [`StoreTx`] goes through [`StoreTx::conn`], which first asks the
//! transaction's [`FailAt`]: tests make the k-th statement fail and check that nothing of the
//! transaction remains.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use chrono::{DateTime, SecondsFormat, Utc};
use sqlx::SqliteConnection;
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};

pub mod alert_states;
pub mod alerts;
pub mod attempts;
pub mod backup;
pub mod epochs;
pub mod memo;
pub mod report;
pub mod results;
pub mod runs;
pub mod silences;
pub mod structures;
pub mod trends;

pub use epochs::{EpochRow, EpochStatus, NewEpoch, TimeSource};
pub use results::ComparisonRow;
pub use structures::{RebaselineRow, StructureRow};
pub use trends::{Metric, TrendRow};

/// The schema migrations, embedded at build time from `migrations/` (file name, SQL): one
/// entry a file, in version order. `tests/store/migrations.rs` checks this list against the
/// folder as sqlx itself reads it (versions, descriptions and checksums), so a file added to
/// the folder and not here fails the tests. (Listed by hand rather than by `sqlx::migrate!`:
/// sqlx's macros build a second copy of sqlx, SQLite and tokio for the compiler, a large part
/// of a clean build.)
const MIGRATIONS: &[(&str, &str)] = &[
    (
        "20261212210000_create_store.sql",
        include_str!("../../migrations/20261212210000_create_store.sql"),
    ),
    (
        "20261212210100_create_alerts.sql",
        include_str!("../../migrations/20261212210100_create_alerts.sql"),
    ),
    (
        "20261212220000_create_alert_states.sql",
        include_str!("../../migrations/20261212220000_create_alert_states.sql"),
    ),
    (
        "20261212223000_add_outbox_raw_message.sql",
        include_str!("../../migrations/20261212223000_add_outbox_raw_message.sql"),
    ),
    (
        "20261212233000_field_trends.sql",
        include_str!("../../migrations/20261212233000_field_trends.sql"),
    ),
    (
        "20261213090000_add_alert_state_ids.sql",
        include_str!("../../migrations/20261213090000_add_alert_state_ids.sql"),
    ),
    (
        "20261213150000_add_structure_heartbeat.sql",
        include_str!("../../migrations/20261213150000_add_structure_heartbeat.sql"),
    ),
    (
        "20261213170000_create_backups.sql",
        include_str!("../../migrations/20261213170000_create_backups.sql"),
    ),
    (
        "20261213190000_create_file_attempts.sql",
        include_str!("../../migrations/20261213190000_create_file_attempts.sql"),
    ),
    (
        "20261213200000_create_daemon_runs.sql",
        include_str!("../../migrations/20261213200000_create_daemon_runs.sql"),
    ),
    (
        "20261213230000_add_outbox_sent_via.sql",
        include_str!("../../migrations/20261213230000_add_outbox_sent_via.sql"),
    ),
    (
        "20261214090000_add_outbox_recipient_progress.sql",
        include_str!("../../migrations/20261214090000_add_outbox_recipient_progress.sql"),
    ),
];

/// The schema migrations of [`MIGRATIONS`], as sqlx's own reading of the folder makes them:
/// version and description from the file name (`VERSION_DESCRIPTION.sql`, underscores as
/// spaces), the SQL's SHA-384 as checksum, and no transaction when the SQL starts with
/// `-- no-transaction`.
pub static MIGRATOR: std::sync::LazyLock<sqlx::migrate::Migrator> =
    std::sync::LazyLock::new(|| {
        use sqlx::SqlSafeStr as _;
        let migrations = MIGRATIONS
            .iter()
            .map(|(name, sql)| {
                let stem = name.trim_end_matches(".sql");
                let (version, description) = stem.split_once('_').unwrap_or((stem, ""));
                sqlx::migrate::Migration::new(
                    // The names are constants checked by the tests; a bad one is version 0,
                    // which those tests report.
                    version.parse().unwrap_or(0),
                    description.replace('_', " ").into(),
                    sqlx::migrate::MigrationType::Simple,
                    sql.into_sql_str(),
                    sql.starts_with("-- no-transaction"),
                )
            })
            .collect();
        sqlx::migrate::Migrator::with_migrations(migrations)
    });

/// `#[derive(sqlx::FromRow)]` for a struct whose fields are named as the columns, without
/// sqlx's macros (see [`MIGRATIONS`] for why): wraps the struct definition and implements
/// `FromRow` by reading each field from the column of its name.
macro_rules! from_row {
    (
        $(#[$meta:meta])*
        $vis:vis struct $name:ident {
            $( $(#[$fmeta:meta])* $fvis:vis $field:ident : $ty:ty ),* $(,)?
        }
    ) => {
        $(#[$meta])*
        $vis struct $name {
            $( $(#[$fmeta])* $fvis $field: $ty ),*
        }

        impl<'r> sqlx::FromRow<'r, sqlx::sqlite::SqliteRow> for $name {
            fn from_row(row: &'r sqlx::sqlite::SqliteRow) -> Result<Self, sqlx::Error> {
                use sqlx::Row as _;
                Ok(Self {
                    $( $field: row.try_get(stringify!($field))? ),*
                })
            }
        }
    };
}
pub(crate) use from_row;

/// The page cache of each connection, KiB.
pub const CACHE_KIB: u32 = 32 * 1024;

/// How long a statement waits for another writer's lock before failing.
pub const BUSY_TIMEOUT: Duration = Duration::from_secs(30);

/// Rows per multi-row INSERT unless told otherwise. SQLite accepts 32 766 bound values per
/// statement; the widest insert (field_results, 40 columns) fits 819 rows, so every batch is
/// additionally capped by that limit (see [`rows_per_statement`]).
pub const DEFAULT_BATCH_ROWS: usize = 500;

/// Bound values SQLite accepts in one statement (since 3.32; PostgreSQL accepts 65 535).
const MAX_BIND_VALUES: usize = 32_766;

/// Rows of `columns` values that fit one statement, at most `batch_rows` (and at least 1).
pub fn rows_per_statement(batch_rows: usize, columns: usize) -> usize {
    batch_rows.min(MAX_BIND_VALUES / columns.max(1)).max(1)
}

/// Why a store operation failed.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The database file could not be opened or created.
    #[error("cannot open the database {}: {source}", path.display())]
    Open {
        /// The database file.
        path: PathBuf,
        /// The underlying error.
        source: sqlx::Error,
    },
    /// The embedded migrations could not be applied.
    #[error("cannot apply the migrations to {}: {source}", path.display())]
    Migrate {
        /// The database file.
        path: PathBuf,
        /// The underlying error.
        source: sqlx::migrate::MigrateError,
    },
    /// A statement failed.
    #[error("database error while {what}: {source}")]
    Sql {
        /// What was being done.
        what: &'static str,
        /// The underlying error.
        source: sqlx::Error,
    },
    /// A stored value does not parse (a corrupt or hand-edited row).
    #[error("stored data is invalid: {0}")]
    Corrupt(String),
    /// A statement failed on purpose ([`FailAt`], tests only).
    #[error("injected failure before statement {0}")]
    Injected(u64),
}

/// Adds "what was being done" to a sqlx error.
pub(crate) trait SqlContext<T> {
    /// Wraps the error in [`StoreError::Sql`].
    fn ctx(self, what: &'static str) -> Result<T, StoreError>;
}

impl<T> SqlContext<T> for Result<T, sqlx::Error> {
    fn ctx(self, what: &'static str) -> Result<T, StoreError> {
        self.map_err(|source| StoreError::Sql { what, source })
    }
}

/// A failure-injection hook: counts the statements of a transaction and fails the one with a
/// given zero-based index (the commit counts as the last statement). Cloning shares the counter.
#[derive(Debug, Clone, Default)]
pub struct FailAt {
    at: Option<u64>,
    seen: Arc<AtomicU64>,
}

impl FailAt {
    /// Never fails; still counts, so a test can learn how many statements a transaction has.
    pub fn never() -> Self {
        Self::default()
    }

    /// Fails statement `k` (zero-based).
    pub fn at(k: u64) -> Self {
        Self {
            at: Some(k),
            seen: Arc::default(),
        }
    }

    /// Statements checked so far.
    pub fn count(&self) -> u64 {
        self.seen.load(Ordering::SeqCst)
    }

    /// Called before every statement.
    fn check(&self) -> Result<(), StoreError> {
        let n = self.seen.fetch_add(1, Ordering::SeqCst);
        if self.at == Some(n) {
            Err(StoreError::Injected(n))
        } else {
            Ok(())
        }
    }
}

/// The database: a cloneable handle on a connection pool.
#[derive(Debug, Clone)]
pub struct Store {
    pool: SqlitePool,
    path: PathBuf,
    memo: memo::SharedMemo,
}

impl Store {
    /// Opens (creating if missing) the database at `path`, sets WAL, foreign keys, synchronous
    /// FULL and the busy timeout on every connection, and applies the pending migrations.
    pub async fn open(path: &Path) -> Result<Self, StoreError> {
        let store = Self::open_unmigrated(path).await?;
        MIGRATOR
            .run(&store.pool)
            .await
            .map_err(|source| StoreError::Migrate {
                path: path.to_path_buf(),
                source,
            })?;
        Ok(store)
    }

    /// Opens the database without applying migrations (tests of the migrations themselves).
    pub async fn open_unmigrated(path: &Path) -> Result<Self, StoreError> {
        let options = SqliteConnectOptions::new()
            .filename(path)
            .create_if_missing(true)
            // Only takes effect when the file is new (see the module doc).
            .page_size(16384)
            .journal_mode(SqliteJournalMode::Wal)
            .foreign_keys(true)
            .synchronous(SqliteSynchronous::Full)
            .busy_timeout(BUSY_TIMEOUT)
            // One epoch of a large structure (10 000 fields) writes about 12 MB of pages in one
            // transaction; with SQLite's default 2 MB page cache it spills dirty pages to the WAL
            // half-way and reads them back. The cache grows only as pages are used.
            .pragma("cache_size", format!("-{}", CACHE_KIB));
        let pool = SqlitePoolOptions::new()
            .max_connections(4)
            .connect_with(options)
            .await
            .map_err(|source| StoreError::Open {
                path: path.to_path_buf(),
                source,
            })?;
        Ok(Self {
            pool,
            path: path.to_path_buf(),
            memo: memo::SharedMemo::default(),
        })
    }

    /// The connection pool, for queries this module does not wrap.
    pub fn pool(&self) -> &SqlitePool {
        &self.pool
    }

    /// The database file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Begins a write transaction. `BEGIN IMMEDIATE` takes SQLite's write lock at once, so a
    /// transaction that reads and then writes never fails half-way on a lock upgrade (the busy
    /// timeout applies to the BEGIN instead).
    pub async fn begin(&self, fail_at: FailAt) -> Result<StoreTx, StoreError> {
        fail_at.check()?;
        let tx = self
            .pool
            .begin_with("BEGIN IMMEDIATE")
            .await
            .ctx("beginning a transaction")?;
        Ok(StoreTx {
            tx,
            fail_at,
            memo: self.memo.clone(),
            pending: memo::Pending::default(),
            written: Written::default(),
        })
    }

    /// The fit of a committed epoch in grid order, from the memo when it has it.
    pub async fn fit_of(&self, epoch_id: i64) -> Result<Vec<crate::cluster::FieldFit>, StoreError> {
        if let Some(f) = self.memo.fit(epoch_id) {
            return Ok((*f).clone());
        }
        let mut c = self.conn().await?;
        let f = results::fit_of(&mut c, epoch_id).await?;
        self.memo.commit(memo::Pending {
            fits: vec![(epoch_id, Arc::new(f.clone()))],
            ..Default::default()
        });
        Ok(f)
    }

    /// A pooled connection for reads.
    pub async fn conn(&self) -> Result<sqlx::pool::PoolConnection<sqlx::Sqlite>, StoreError> {
        self.pool.acquire().await.ctx("acquiring a connection")
    }

    /// Closes the pool (waits for connections to be returned).
    pub async fn close(&self) {
        self.pool.close().await;
    }
}

/// One write transaction. Dropped without [`StoreTx::commit`], it rolls back.
#[derive(Debug)]
pub struct StoreTx {
    tx: sqlx::Transaction<'static, sqlx::Sqlite>,
    fail_at: FailAt,
    memo: memo::SharedMemo,
    /// Handed to the memo only once the commit succeeded.
    pending: memo::Pending,
    /// What this transaction wrote, as a read would give it back, when asked for with
    /// [`StoreTx::keep_written`]: comparisons by (epoch, kind), trends by (structure,
    /// reference). Gone with the transaction.
    written: Written,
}

/// Comparisons and trends a transaction wrote, each exactly as a read of its rows would return
/// it (NaN for NULL, −0 as +0), so that the rules can be evaluated on them without reading
/// them back.
#[derive(Debug, Default)]
struct Written {
    /// Whether to keep them at all (only the daemon evaluates rules in the transaction).
    keep: bool,
    comparisons:
        std::collections::HashMap<(i64, &'static str), Vec<crate::cluster::FieldComparison>>,
    trends: std::collections::HashMap<(i64, i64), Vec<trends::NewFieldTrend>>,
}

/// A stored f64 as a read gives it back: NULL for NaN, and SQLite writes a REAL without a
/// fractional part as an integer, which loses the sign of −0.
pub(crate) fn as_read(v: f64) -> f64 {
    unnum(num(v)) + 0.0
}

impl StoreTx {
    /// The connection for the next statement, after the [`FailAt`] check. Every statement of the
    /// transaction must be run on what this returns.
    pub fn conn(&mut self) -> Result<&mut SqliteConnection, StoreError> {
        self.fail_at.check()?;
        Ok(&mut self.tx)
    }

    /// Commits (itself a statement for [`FailAt`]).
    pub async fn commit(self) -> Result<(), StoreError> {
        self.fail_at.check()?;
        self.tx.commit().await.ctx("committing")?;
        self.memo.commit(self.pending);
        Ok(())
    }

    /// Keeps a copy of the comparisons and trends this transaction writes from now on, as a
    /// read would return them ([`StoreTx::take_written_comparisons`],
    /// [`StoreTx::take_written_trends`]), for evaluating rules on what was stored without
    /// reading it back.
    pub fn keep_written(&mut self) {
        self.written.keep = true;
    }

    /// Rolls back explicitly.
    pub async fn rollback(self) -> Result<(), StoreError> {
        self.tx.rollback().await.ctx("rolling back")
    }
}

/// A timestamp as stored: RFC 3339 UTC, milliseconds, `Z` (fixed width, so text order is time
/// order).
pub fn ts(t: DateTime<Utc>) -> String {
    t.to_rfc3339_opts(SecondsFormat::Millis, true)
}

/// The current time as stored.
pub fn now() -> String {
    ts(Utc::now())
}

/// A stored time (RFC 3339 UTC) as the emails show times (`2026-12-13 08:00 UTC`); as stored
/// when it does not parse.
pub fn readable_ts(stored: &str) -> String {
    parse_ts(stored).map_or_else(
        |_| stored.to_string(),
        |t| t.format("%Y-%m-%d %H:%M UTC").to_string(),
    )
}

/// Parses a stored timestamp.
pub fn parse_ts(s: &str) -> Result<DateTime<Utc>, StoreError> {
    DateTime::parse_from_rfc3339(s)
        .map(|t| t.with_timezone(&Utc))
        .map_err(|e| StoreError::Corrupt(format!("timestamp {s:?}: {e}")))
}

/// A float as stored: NaN (not computed) becomes NULL; infinities are kept.
#[inline]
pub(crate) fn num(v: f64) -> Option<f64> {
    (!v.is_nan()).then_some(v)
}

/// A stored float back: NULL becomes NaN.
#[inline]
pub(crate) fn unnum(v: Option<f64>) -> f64 {
    v.unwrap_or(f64::NAN)
}

/// An unsigned count as stored (SQLite integers are i64).
#[inline]
pub(crate) fn count(v: u64) -> i64 {
    i64::try_from(v).unwrap_or(i64::MAX)
}

/// A stored count back (a negative value, which the code never writes, reads as 0).
#[inline]
pub(crate) fn uncount(v: i64) -> u64 {
    u64::try_from(v).unwrap_or(0)
}

/// Parses a stored JSON column.
pub(crate) fn parse_json<T: serde::de::DeserializeOwned>(
    what: &str,
    s: &str,
) -> Result<T, StoreError> {
    serde_json::from_str(s).map_err(|e| StoreError::Corrupt(format!("{what}: {e}")))
}
