//! Alerts, alert events, silences and the email outbox.
//!
//! In: rows the alert evaluation and the notifier produce. Out: their ids. These are written
//! inside the same [`StoreTx`] as the epoch that caused them (see [`crate::ingest::write`]), so an
//! epoch's results, its alert transitions and the emails they need are committed together or not
//! at all. The rule evaluation itself lives elsewhere; this file only stores.

use super::{SqlContext, StoreError, StoreTx, num};

/// An alert episode to open.
#[derive(Debug, Clone, PartialEq)]
pub struct NewAlert {
    /// The structure.
    pub structure_id: i64,
    /// The field, or `""` for a structure-wide alert.
    pub field_id: String,
    /// The rule's key.
    pub rule_key: String,
    /// The metric (`change_n`, `trend:angle`, `system:epoch_failed`, ...).
    pub metric: String,
    /// `warning` or `alarm`.
    pub level: String,
    /// `pending` or `firing`.
    pub state: String,
    /// The metric's value, in its units.
    pub value: f64,
    /// Epochs over the limit in a row.
    pub consecutive: i64,
    /// The epoch that opened it.
    pub epoch_id: Option<i64>,
    /// Now (RFC 3339 UTC).
    pub at: String,
}

/// An alert state change.
#[derive(Debug, Clone, PartialEq)]
pub struct NewAlertEvent {
    /// The alert.
    pub alert_id: i64,
    /// The epoch that caused it.
    pub epoch_id: Option<i64>,
    /// State before (None when the alert was opened).
    pub from_state: Option<String>,
    /// State after.
    pub to_state: String,
    /// Level after.
    pub level: String,
    /// The metric's value.
    pub value: f64,
    /// A line for the email and the log.
    pub message: String,
    /// When (RFC 3339 UTC).
    pub at: String,
}

/// An email to send.
#[derive(Debug, Clone, PartialEq)]
pub struct NewOutbox {
    /// The structure it is about.
    pub structure_id: Option<i64>,
    /// The epoch it reports.
    pub epoch_id: Option<i64>,
    /// The fixed Message-ID.
    pub message_id: String,
    /// Addresses.
    pub recipients: Vec<String>,
    /// Subject line.
    pub subject: String,
    /// Plain-text body.
    pub body_text: String,
    /// HTML body.
    pub body_html: Option<String>,
    /// Now (RFC 3339 UTC); also the first attempt time.
    pub at: String,
}

impl StoreTx {
    /// Opens an alert; returns its id.
    pub async fn insert_alert(&mut self, a: &NewAlert) -> Result<i64, StoreError> {
        sqlx::query_scalar(
            "INSERT INTO alerts (structure_id, field_id, rule_key, metric, level, state, value, \
             consecutive, first_epoch_id, last_epoch_id, opened_at, updated_at) \
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?) RETURNING id",
        )
        .bind(a.structure_id)
        .bind(&a.field_id)
        .bind(&a.rule_key)
        .bind(&a.metric)
        .bind(&a.level)
        .bind(&a.state)
        .bind(num(a.value))
        .bind(a.consecutive)
        .bind(a.epoch_id)
        .bind(a.epoch_id)
        .bind(&a.at)
        .bind(&a.at)
        .fetch_one(self.conn()?)
        .await
        .ctx("opening an alert")
    }

    /// Records an alert transition; returns its id.
    pub async fn insert_alert_event(&mut self, e: &NewAlertEvent) -> Result<i64, StoreError> {
        sqlx::query_scalar(
            "INSERT INTO alert_events (alert_id, epoch_id, from_state, to_state, level, value, \
             message, at) VALUES (?, ?, ?, ?, ?, ?, ?, ?) RETURNING id",
        )
        .bind(e.alert_id)
        .bind(e.epoch_id)
        .bind(&e.from_state)
        .bind(&e.to_state)
        .bind(&e.level)
        .bind(num(e.value))
        .bind(&e.message)
        .bind(&e.at)
        .fetch_one(self.conn()?)
        .await
        .ctx("recording an alert event")
    }

    /// Queues an email; returns its outbox id.
    pub async fn insert_outbox(&mut self, m: &NewOutbox) -> Result<i64, StoreError> {
        let recipients = serde_json::to_string(&m.recipients)
            .map_err(|e| StoreError::Corrupt(format!("recipients do not serialise: {e}")))?;
        sqlx::query_scalar(
            "INSERT INTO outbox (structure_id, epoch_id, message_id, recipients_json, subject, \
             body_text, body_html, next_attempt_at, created_at) \
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?) RETURNING id",
        )
        .bind(m.structure_id)
        .bind(m.epoch_id)
        .bind(&m.message_id)
        .bind(recipients)
        .bind(&m.subject)
        .bind(&m.body_text)
        .bind(&m.body_html)
        .bind(&m.at)
        .bind(&m.at)
        .fetch_one(self.conn()?)
        .await
        .ctx("queueing an email")
    }

    /// Links an email to a transition it reports.
    pub async fn link_outbox_event(
        &mut self,
        outbox_id: i64,
        alert_event_id: i64,
    ) -> Result<(), StoreError> {
        sqlx::query("INSERT INTO outbox_events (outbox_id, alert_event_id) VALUES (?, ?)")
            .bind(outbox_id)
            .bind(alert_event_id)
            .execute(self.conn()?)
            .await
            .ctx("linking an email to an alert event")?;
        Ok(())
    }
}

/// Which outbox rows [`outbox_backlog`] counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutboxScope {
    /// Every email (the mail path is shared by all structures).
    All,
    /// The emails of one structure (its row id).
    Structure(i64),
    /// The emails tied to no structure.
    NoStructure,
}

/// The emails not yet delivered and those the server refused for good.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct OutboxBacklog {
    /// Emails waiting to be sent (`pending`).
    pub pending: i64,
    /// Emails refused for good (`failed`).
    pub failed: i64,
    /// When the oldest pending one was queued (RFC 3339 UTC).
    pub oldest_pending: Option<String>,
}

/// Counts the outbox backlog of `scope` (`damwatch status`, the heartbeat email).
pub async fn outbox_backlog(
    conn: &mut sqlx::SqliteConnection,
    scope: OutboxScope,
) -> Result<OutboxBacklog, StoreError> {
    macro_rules! backlog_sql {
        ($filter:literal) => {
            concat!(
                "SELECT COALESCE(SUM(CASE WHEN status = 'pending' THEN 1 ELSE 0 END), 0), ",
                "COALESCE(SUM(CASE WHEN status = 'failed' THEN 1 ELSE 0 END), 0), ",
                "MIN(CASE WHEN status = 'pending' THEN created_at END) FROM outbox",
                $filter
            )
        };
    }
    let sql = match scope {
        OutboxScope::All => backlog_sql!(""),
        OutboxScope::Structure(_) => backlog_sql!(" WHERE structure_id = ?"),
        OutboxScope::NoStructure => backlog_sql!(" WHERE structure_id IS NULL"),
    };
    let mut q = sqlx::query_as::<_, (i64, i64, Option<String>)>(sql);
    if let OutboxScope::Structure(id) = scope {
        q = q.bind(id);
    }
    let (pending, failed, oldest_pending) = q.fetch_one(conn).await.ctx("counting the outbox")?;
    Ok(OutboxBacklog {
        pending,
        failed,
        oldest_pending,
    })
}

/// The last email sent, and through which relay ([`last_sent`]).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct LastSent {
    /// When the server accepted it (RFC 3339 UTC).
    pub sent_at: String,
    /// `primary` or `fallback` (`[smtp.fallback]`); `None` for emails sent before that was
    /// recorded.
    pub via: Option<String>,
    /// Through the fallback: why the first relay did not take it.
    pub first_relay_error: Option<String>,
}

/// The last email the mail server accepted, of any structure or none; `None` before the first.
pub async fn last_sent(conn: &mut sqlx::SqliteConnection) -> Result<Option<LastSent>, StoreError> {
    let row: Option<(Option<String>, Option<String>, Option<String>)> = sqlx::query_as(
        "SELECT sent_at, sent_via, last_error FROM outbox WHERE status = 'sent' \
         ORDER BY sent_at DESC, id DESC LIMIT 1",
    )
    .fetch_optional(conn)
    .await
    .ctx("reading the last email sent")?;
    Ok(row.map(|(sent_at, via, error)| LastSent {
        sent_at: sent_at.unwrap_or_default(),
        first_relay_error: error.filter(|_| via.as_deref() == Some("fallback")),
        via,
    }))
}
