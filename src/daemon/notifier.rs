//! The notifier: delivers the outbox.
//!
//! In: `outbox` rows (written in epochs' transactions) and the [`Mailer`]. Out: rows marked
//! `sent` only after the server's final OK; transient failures retried with exponential backoff
//! (capped by `[smtp.retry] max`); permanent failures marked `failed` with the server's reply,
//! logged and kept (never dropped). Rows unsent when the daemon stopped are retried at start.
//! The Message-ID stored with the row is the one sent on every attempt.

use std::sync::Arc;
use std::time::Duration;

use anyhow::Context as _;
use chrono::Utc;
use lettre::Message;
use lettre::message::{Mailbox, MultiPart, header};
use tokio::sync::{Notify, watch};
use tracing::{info, warn};

use crate::alert::smtp::{Mailer, backoff};
use crate::store::{self, Store};

#[derive(Debug, sqlx::FromRow)]
struct Row {
    id: i64,
    message_id: String,
    recipients_json: String,
    subject: String,
    body_text: String,
    body_html: Option<String>,
    attempts: i64,
    raw_message: Option<Vec<u8>>,
}

/// Builds the message of a row (the same Message-ID on every attempt).
fn build(from: &Mailbox, row: &Row) -> anyhow::Result<Message> {
    let to: Vec<String> = serde_json::from_str(&row.recipients_json)
        .with_context(|| format!("outbox row {}: recipients do not parse", row.id))?;
    let mut b = Message::builder()
        .from(from.clone())
        .subject(row.subject.clone())
        .message_id(Some(row.message_id.clone()));
    for t in &to {
        b = b.to(t
            .parse()
            .with_context(|| format!("outbox row {}: bad recipient {t:?}", row.id))?);
    }
    let m = match &row.body_html {
        Some(h) => b.multipart(MultiPart::alternative_plain_html(
            row.body_text.clone(),
            h.clone(),
        )),
        None => b
            .header(header::ContentType::TEXT_PLAIN)
            .body(row.body_text.clone()),
    };
    m.with_context(|| format!("outbox row {}: cannot build the message", row.id))
}

/// Sends every due row once; returns how many were sent.
pub async fn deliver_due(store: &Store, mailer: &Mailer) -> anyhow::Result<usize> {
    let now = store::now();
    let rows: Vec<Row> = sqlx::query_as(
        "SELECT id, message_id, recipients_json, subject, body_text, body_html, attempts, raw_message \
         FROM outbox WHERE status = 'pending' AND next_attempt_at <= ? ORDER BY id",
    )
    .bind(&now)
    .fetch_all(store.pool())
    .await
    .context("reading the outbox")?;
    let mut sent = 0;
    for row in rows {
        let msg = match build(&mailer.config().from, &row) {
            Ok(m) => m,
            Err(e) => {
                mark_failed(store, row.id, &format!("{e:#}")).await?;
                continue;
            }
        };
        // The stored bytes when there are any (same email, pictures included); the envelope is
        // the rebuilt message's (same sender and recipients).
        let result = match &row.raw_message {
            Some(raw) => mailer.send_raw(msg.envelope(), raw).await,
            None => mailer.send(&msg).await,
        };
        match result {
            Ok(reply) => {
                // Through the fallback relay: the first relay's failure stays in last_error,
                // for `status` and `status --check`, which say that the first relay is broken.
                let via = if reply.fallback_after.is_some() {
                    "fallback"
                } else {
                    "primary"
                };
                sqlx::query(
                    "UPDATE outbox SET status = 'sent', sent_at = ?, attempts = attempts + 1, \
                     last_error = ?, sent_via = ? WHERE id = ?",
                )
                .bind(store::now())
                .bind(reply.fallback_after.as_deref())
                .bind(via)
                .bind(row.id)
                .execute(store.pool())
                .await
                .context("marking an email sent")?;
                match &reply.fallback_after {
                    None => {
                        info!(outbox = row.id, message_id = %row.message_id, code = reply.code, "email sent")
                    }
                    Some(why) => {
                        warn!(outbox = row.id, message_id = %row.message_id, code = reply.code, first_relay = %why, what_to_do = "fix the first relay ([smtp]): `damwatch test-email` checks both", "email sent through the fallback relay: the first relay did not accept it")
                    }
                }
                sent += 1;
            }
            Err(e) if e.is_transient() => {
                let attempt = u32::try_from(row.attempts).unwrap_or(u32::MAX);
                let wait = backoff(attempt, &mailer.config().retry);
                let next = Utc::now()
                    + chrono::TimeDelta::from_std(wait).unwrap_or(chrono::TimeDelta::hours(1));
                sqlx::query(
                    "UPDATE outbox SET attempts = attempts + 1, last_error = ?, \
                     next_attempt_at = ? WHERE id = ?",
                )
                .bind(format!(
                    "{e}; what to do: {}",
                    crate::ops::send_advice(&e, mailer.config())
                ))
                .bind(store::ts(next))
                .bind(row.id)
                .execute(store.pool())
                .await
                .context("recording a failed delivery")?;
                warn!(outbox = row.id, error = %e, what_to_do = %crate::ops::send_advice(&e, mailer.config()), retry_in = ?wait, "email not delivered, will retry");
            }
            Err(e) => {
                let why = format!(
                    "{e}; what to do: {}",
                    crate::ops::send_advice(&e, mailer.config())
                );
                mark_failed(store, row.id, &why).await?
            }
        }
    }
    Ok(sent)
}

async fn mark_failed(store: &Store, id: i64, why: &str) -> anyhow::Result<()> {
    warn!(outbox = id, error = %why, "email failed permanently; kept in the outbox (see status)");
    sqlx::query(
        "UPDATE outbox SET status = 'failed', attempts = attempts + 1, last_error = ? WHERE id = ?",
    )
    .bind(why)
    .bind(id)
    .execute(store.pool())
    .await
    .context("marking an email failed")?;
    Ok(())
}

/// Runs until `stop` turns true: delivers due rows when woken and at least every `poll`.
pub async fn run(
    store: Store,
    mailer: Arc<Mailer>,
    wake: Arc<Notify>,
    mut stop: watch::Receiver<bool>,
    poll: Duration,
) {
    loop {
        if *stop.borrow() {
            return;
        }
        if let Err(e) = deliver_due(&store, &mailer).await {
            warn!(error = %format!("{e:#}"), "outbox delivery pass failed");
        }
        tokio::select! {
            _ = wake.notified() => {}
            _ = tokio::time::sleep(poll) => {}
            _ = stop.changed() => {}
        }
    }
}
