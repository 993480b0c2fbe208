//! The daemon's runs: when each start began, was last seen alive, and stopped cleanly.
//!
//! A run is one `damwatch run` process ([`super::attempts::run_id`]). [`begin`] records it at
//! start, [`seen`] notes it alive (the time-driven checks and every processed file), [`end`]
//! marks a clean stop. A run other than the running one without a clean stop died: a crash, a
//! kill, a power cut. [`unreported_deaths`] lists those not yet reported; the daemon emails
//! every recipient that it runs again once a start has kept running for `[daemon]
//! stable_after`, and [`reported`] marks them. `damwatch status` shows [`latest`].

use chrono::{DateTime, Utc};
use sqlx::SqliteConnection;

use super::attempts::run_id;
use super::{SqlContext, StoreError};

crate::store::from_row! {
    /// One run, as stored.
    #[derive(Debug, Clone, PartialEq, Eq)]
    pub struct RunRow {
        /// Row id.
        pub id: i64,
        /// Process id and start time.
        pub run: String,
        /// The machine.
        pub host: String,
        /// The program version.
        pub damwatch_version: String,
        /// When it started (RFC 3339 UTC).
        pub started_at: String,
        /// Its last sign of life.
        pub last_seen_at: String,
        /// Its clean stop, if it had one.
        pub stopped_at: Option<String>,
        /// When a later run reported its death.
        pub reported_at: Option<String>,
    }
}

/// Records this run's start on `host`.
pub async fn begin(conn: &mut SqliteConnection, host: &str, now: &str) -> Result<(), StoreError> {
    // A second start in the same process (tests run the daemon in-process) is the same run.
    sqlx::query(
        "INSERT INTO daemon_runs (run, host, damwatch_version, started_at, last_seen_at) \
         VALUES (?, ?, ?, ?, ?) \
         ON CONFLICT (run) DO UPDATE SET last_seen_at = excluded.last_seen_at, stopped_at = NULL",
    )
    .bind(run_id())
    .bind(host)
    .bind(env!("CARGO_PKG_VERSION"))
    .bind(now)
    .bind(now)
    .execute(conn)
    .await
    .ctx("recording the daemon's start")?;
    Ok(())
}

/// Notes this run alive at `now`.
pub async fn seen(conn: &mut SqliteConnection, now: &str) -> Result<(), StoreError> {
    sqlx::query("UPDATE daemon_runs SET last_seen_at = ? WHERE run = ?")
        .bind(now)
        .bind(run_id())
        .execute(conn)
        .await
        .ctx("noting the daemon alive")?;
    Ok(())
}

/// Marks this run's clean stop.
pub async fn end(conn: &mut SqliteConnection, now: &str) -> Result<(), StoreError> {
    sqlx::query("UPDATE daemon_runs SET stopped_at = ?, last_seen_at = ? WHERE run = ?")
        .bind(now)
        .bind(now)
        .bind(run_id())
        .execute(conn)
        .await
        .ctx("recording the daemon's stop")?;
    Ok(())
}

/// When this run started, as recorded by [`begin`].
pub async fn started_at(conn: &mut SqliteConnection) -> Result<Option<String>, StoreError> {
    sqlx::query_scalar("SELECT started_at FROM daemon_runs WHERE run = ?")
        .bind(run_id())
        .fetch_optional(conn)
        .await
        .ctx("reading the daemon's start")
}

/// Earlier runs started after `since` (RFC 3339 UTC) that stopped without a clean stop.
pub async fn unclean_since(conn: &mut SqliteConnection, since: &str) -> Result<u64, StoreError> {
    let n: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM daemon_runs WHERE run <> ? AND stopped_at IS NULL \
         AND started_at > ?",
    )
    .bind(run_id())
    .bind(since)
    .fetch_one(conn)
    .await
    .ctx("counting the runs that stopped uncleanly")?;
    Ok(u64::try_from(n).unwrap_or(0))
}

/// Earlier runs that died and were not reported yet, oldest first.
pub async fn unreported_deaths(conn: &mut SqliteConnection) -> Result<Vec<RunRow>, StoreError> {
    sqlx::query_as(
        "SELECT * FROM daemon_runs WHERE run <> ? AND stopped_at IS NULL AND reported_at IS NULL \
         ORDER BY id",
    )
    .bind(run_id())
    .fetch_all(conn)
    .await
    .ctx("listing runs that died")
}

/// Marks `deaths` reported at `now`.
pub async fn reported(
    conn: &mut SqliteConnection,
    deaths: &[RunRow],
    now: &str,
) -> Result<(), StoreError> {
    for r in deaths {
        sqlx::query("UPDATE daemon_runs SET reported_at = ? WHERE id = ?")
            .bind(now)
            .bind(r.id)
            .execute(&mut *conn)
            .await
            .ctx("marking a run's death reported")?;
    }
    Ok(())
}

/// The `n` latest runs, newest first.
pub async fn latest(conn: &mut SqliteConnection, n: i64) -> Result<Vec<RunRow>, StoreError> {
    sqlx::query_as("SELECT * FROM daemon_runs ORDER BY id DESC LIMIT ?")
        .bind(n)
        .fetch_all(conn)
        .await
        .ctx("listing the daemon's runs")
}

/// The "damwatch runs again" email: subject and plain-text body, for the runs in `deaths`,
/// said by this run, started at `started` on `host`.
pub fn runs_again_text(
    host: &str,
    started: DateTime<Utc>,
    stable_after: &str,
    deaths: &[RunRow],
) -> (String, String) {
    let n = deaths.len();
    let subject = format!(
        "[SYSTEM] damwatch runs again on {host} after {n} unclean stop{}",
        if n == 1 { "" } else { "s" }
    );
    let mut body = format!(
        "damwatch started on {host} at {} (version {}) and has kept running for {stable_after}.\n\n\
         Before it, {n} run{} of the daemon stopped without a clean stop (a crash, a kill by \
         systemd's watchdog or the out-of-memory killer, SIGKILL, a power cut):\n",
        started.format("%Y-%m-%d %H:%M UTC"),
        env!("CARGO_PKG_VERSION"),
        if n == 1 { "" } else { "s" },
    );
    for d in deaths {
        body.push_str(&format!(
            "  started {}, last seen alive {}, version {}, on {}\n",
            super::readable_ts(&d.started_at),
            super::readable_ts(&d.last_seen_at),
            d.damwatch_version,
            d.host
        ));
    }
    if let Some(last) = deaths.last() {
        body.push_str(&format!(
            "\nFrom about {} until this start, no scan was processed and no alarm was sent. Scans \
             that arrived meanwhile are processed now, in order of acquisition, and their alerts \
             are emailed as usual. A scan on which the daemon stopped twice is set aside (an \
             \"epoch failed\" alert says so).\n\n\
             Why it stopped: `journalctl -u damwatch --since \"{}\"` on {host}. An email \
             \"damwatch stopped\" may have come before this one; this one says it is over.\n",
            last.last_seen_at,
            last.started_at
                .get(..19)
                .unwrap_or(&last.started_at)
                .replace('T', " "),
        ));
    }
    (subject, body)
}
