//! The notifier: delivers the outbox.
//!
//! In: `outbox` rows (written in epochs' transactions) and the [`Mailer`]. Out: rows marked
//! `sent` only after the server's final OK. Failures that concern every message (the server
//! unreachable, TLS, the login, the sender) and transient refusals are retried with exponential
//! backoff (capped by `[smtp.retry] max`) for as long as they last: a renewed certificate or a
//! new password delivers the alarms queued meanwhile. A recipient the server refuses does not
//! stop the others: the email goes to the recipients it accepted; the ones refused for now
//! (4xx) stay in `pending_to` and are retried alone, the ones refused for good (5xx) are
//! recorded in `refused_to` and `last_error` and logged as errors. Only a refusal of the message
//! itself (every recipient refused for good, or its content refused) marks the row `failed`,
//! with an error log line naming the message and the reason; it is kept (never dropped), and
//! `status` counts it. Rows unsent when the daemon stopped are retried at start. The
//! Message-ID stored with the row is the one sent on every attempt.

use std::sync::Arc;
use std::time::Duration;

use anyhow::Context as _;
use chrono::Utc;
use lettre::Message;
use lettre::address::{Address, Envelope};
use lettre::message::{Mailbox, MultiPart, header};
use tokio::sync::{Notify, watch};
use tracing::{error, info, warn};

use crate::alert::smtp::{FailureClass, Mailer, Refusal, SendError, backoff};
use crate::store::{self, Store};

crate::store::from_row! {
    #[derive(Debug)]
    struct Row {
        id: i64,
        message_id: String,
        recipients_json: String,
        subject: String,
        body_text: String,
        body_html: Option<String>,
        attempts: i64,
        raw_message: Option<Vec<u8>>,
        pending_to: Option<String>,
        refused_to: Option<String>,
    }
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

/// The envelope of this attempt: the rebuilt message's sender, and its recipients or, after a
/// partial delivery, only those still to deliver (`pending_to`).
fn envelope(msg: &Message, row: &Row) -> anyhow::Result<Envelope> {
    let full = msg.envelope();
    let Some(pending) = &row.pending_to else {
        return Ok(full.clone());
    };
    let list: Vec<String> = serde_json::from_str(pending)
        .with_context(|| format!("outbox row {}: pending_to does not parse", row.id))?;
    let to = list
        .iter()
        .map(|a| {
            a.parse::<Address>()
                .with_context(|| format!("outbox row {}: bad pending recipient {a:?}", row.id))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    Envelope::new(full.from().cloned(), to)
        .with_context(|| format!("outbox row {}: no pending recipient", row.id))
}

/// The refused-for-good notes of a row after this attempt (one `address (code text)` a line).
fn refused_notes(row: &Row, now_refused: &[&Refusal]) -> Option<String> {
    let mut lines: Vec<String> = row
        .refused_to
        .iter()
        .flat_map(|s| s.lines().map(str::to_string))
        .collect();
    lines.extend(now_refused.iter().map(|r| r.to_string()));
    (!lines.is_empty()).then(|| lines.join("\n"))
}

/// Sends every due row once; returns how many were sent (to every recipient the server
/// accepted).
pub async fn deliver_due(store: &Store, mailer: &Mailer) -> anyhow::Result<usize> {
    let now = store::now();
    let rows: Vec<Row> = sqlx::query_as(
        "SELECT id, message_id, recipients_json, subject, body_text, body_html, attempts, \
         raw_message, pending_to, refused_to \
         FROM outbox WHERE status = 'pending' AND next_attempt_at <= ? ORDER BY id",
    )
    .bind(&now)
    .fetch_all(store.pool())
    .await
    .context("reading the outbox")?;
    let mut sent = 0;
    for row in rows {
        let built =
            build(&mailer.config().from, &row).and_then(|m| envelope(&m, &row).map(|e| (m, e)));
        let (msg, env) = match built {
            Ok(v) => v,
            Err(e) => {
                mark_failed(store, &row, &format!("{e:#}")).await?;
                continue;
            }
        };
        // The stored bytes when there are any (same email, pictures included); the envelope is
        // the rebuilt message's (same sender and recipients).
        let result = match &row.raw_message {
            Some(raw) => mailer.send_raw(&env, raw).await,
            None => mailer.send_raw(&env, &msg.formatted()).await,
        };
        match result {
            Ok(reply) => {
                let (later, never): (Vec<&Refusal>, Vec<&Refusal>) = reply
                    .refused
                    .iter()
                    .partition(|r| r.class == FailureClass::Transient);
                for r in &never {
                    error!(outbox = row.id, message_id = %row.message_id, subject = %row.subject, recipient = %r.address, code = r.code, reply = %r.text, what_to_do = "correct the address in [structure.recipients] (the others got the email)", "recipient refused for good: the email was delivered to the other recipients only");
                }
                let refused = refused_notes(&row, &never);
                if !later.is_empty() {
                    // Delivered to some; the recipients refused for now get it alone later.
                    let pending: Vec<&str> = later.iter().map(|r| r.address.as_str()).collect();
                    let why = format!(
                        "delivered to the other recipients; refused for now: {}",
                        later
                            .iter()
                            .map(|r| r.to_string())
                            .collect::<Vec<_>>()
                            .join("; ")
                    );
                    retry_later(
                        store,
                        mailer,
                        &row,
                        &why,
                        refused.as_deref(),
                        Some(&pending),
                    )
                    .await?;
                    continue;
                }
                // Through the fallback relay: the first relay's failure stays in last_error,
                // for `status` and `status --check`, which say that the first relay is broken.
                let via = if reply.fallback_after.is_some() {
                    "fallback"
                } else {
                    "primary"
                };
                let last_error = match (&refused, &reply.fallback_after) {
                    (None, f) => f.clone(),
                    (Some(r), None) => {
                        Some(format!("refused recipients: {}", r.replace('\n', "; ")))
                    }
                    (Some(r), Some(f)) => Some(format!(
                        "refused recipients: {}; {f}",
                        r.replace('\n', "; ")
                    )),
                };
                sqlx::query(
                    "UPDATE outbox SET status = 'sent', sent_at = ?, attempts = attempts + 1, \
                     last_error = ?, sent_via = ?, pending_to = NULL, refused_to = ? WHERE id = ?",
                )
                .bind(store::now())
                .bind(last_error)
                .bind(via)
                .bind(refused.as_deref())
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
            Err(e) if e.is_permanent_for_message() => {
                let why = format!(
                    "{e}; what to do: {}",
                    crate::ops::send_advice(&e, mailer.config())
                );
                mark_failed(store, &row, &why).await?
            }
            Err(e) => {
                let why = format!(
                    "{e}; what to do: {}",
                    crate::ops::send_advice(&e, mailer.config())
                );
                log_retry(&row, &e, mailer);
                retry_later(store, mailer, &row, &why, row.refused_to.as_deref(), None).await?;
            }
        }
    }
    Ok(sent)
}

/// Logs a failed attempt that will be retried: a warning when it may pass by itself, an error
/// when it needs a person (the certificate, the password, the sender) although it is retried.
fn log_retry(row: &Row, e: &SendError, mailer: &Mailer) {
    let advice = crate::ops::send_advice(e, mailer.config());
    if e.is_transient() {
        warn!(outbox = row.id, message_id = %row.message_id, error = %e, what_to_do = %advice, "email not delivered, will retry");
    } else {
        error!(outbox = row.id, message_id = %row.message_id, subject = %row.subject, error = %e, what_to_do = %advice, "email not delivered, will retry: the mail path needs fixing");
    }
}

/// Schedules the next attempt with the backoff; `pending` narrows the recipients of the next
/// attempts (after a partial delivery), `None` keeps them.
async fn retry_later(
    store: &Store,
    mailer: &Mailer,
    row: &Row,
    why: &str,
    refused: Option<&str>,
    pending: Option<&[&str]>,
) -> anyhow::Result<()> {
    let attempt = u32::try_from(row.attempts).unwrap_or(u32::MAX);
    let wait = backoff(attempt, &mailer.config().retry);
    let next =
        Utc::now() + chrono::TimeDelta::from_std(wait).unwrap_or(chrono::TimeDelta::hours(1));
    let pending_json = match pending {
        Some(p) => Some(serde_json::to_string(p).context("recording the pending recipients")?),
        None => row.pending_to.clone(),
    };
    sqlx::query(
        "UPDATE outbox SET attempts = attempts + 1, last_error = ?, next_attempt_at = ?, \
         pending_to = ?, refused_to = ? WHERE id = ?",
    )
    .bind(why)
    .bind(store::ts(next))
    .bind(pending_json)
    .bind(refused)
    .bind(row.id)
    .execute(store.pool())
    .await
    .context("recording a failed delivery")?;
    if pending.is_some() {
        warn!(outbox = row.id, message_id = %row.message_id, error = %why, retry_in = ?wait, "email delivered to some recipients; will retry the others");
    }
    Ok(())
}

async fn mark_failed(store: &Store, row: &Row, why: &str) -> anyhow::Result<()> {
    error!(outbox = row.id, message_id = %row.message_id, subject = %row.subject, error = %why, "email refused for good: it will not be sent again; kept in the outbox (see `damwatch status`)");
    sqlx::query(
        "UPDATE outbox SET status = 'failed', attempts = attempts + 1, last_error = ? WHERE id = ?",
    )
    .bind(why)
    .bind(row.id)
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
