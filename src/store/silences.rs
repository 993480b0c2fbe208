//! Silences: set, list and end them, and the ones in force for the alert evaluation.
//!
//! In: a silence from `damwatch alerts silence` (structure, optional field and rule metric, a
//! time span, who and why), an early end from `damwatch alerts unsilence`. Out: [`SilenceRow`]s
//! for people, and [`active`]: the [`Silence`]s the daemon hands to [`crate::alert::rules`] at
//! evaluation time. A silence mutes notifications only; the evaluation still records every
//! transition (naming the silence) and still moves the states.
//!
//! Columns: `rule_key` holds the rule metric as written in the configuration (`change_n`,
//! `step:angle`, `trend:change_n`), NULL for every metric; `field_id` NULL for every field.
//! An early end sets `ended_at`/`ended_by` and keeps `ends_at` as it was asked for.

use chrono::{DateTime, Utc};
use sqlx::SqliteConnection;

use super::{SqlContext, StoreError, parse_ts, ts};
use crate::alert::rules::{RuleMetric, Silence};

/// A silence to store.
#[derive(Debug, Clone, PartialEq)]
pub struct NewSilence {
    /// The structure's row id.
    pub structure_id: i64,
    /// Only this field (`None`: every field, and the structure's system alerts).
    pub field: Option<String>,
    /// Only this rule metric (`None`: every metric, and system alerts).
    pub metric: Option<RuleMetric>,
    /// Start (inclusive).
    pub starts_at: DateTime<Utc>,
    /// End (exclusive); after `starts_at`.
    pub ends_at: DateTime<Utc>,
    /// Why (maintenance, scaffolding, ...).
    pub reason: String,
    /// Who set it.
    pub created_by: String,
    /// When it was set.
    pub created_at: DateTime<Utc>,
}

crate::store::from_row! {
    /// One stored silence, with its structure's name.
    #[derive(Debug, Clone, PartialEq, serde::Serialize)]
    pub struct SilenceRow {
        /// Row id: the id `alerts unsilence` takes.
        pub id: i64,
        /// Structure name.
        pub structure: String,
        /// Only this field (`None`: every field).
        pub field_id: Option<String>,
        /// Only this rule metric, as written in the config (`None`: every metric).
        pub rule_key: Option<String>,
        /// Start (RFC 3339 UTC).
        pub starts_at: String,
        /// End as set (RFC 3339 UTC, exclusive).
        pub ends_at: String,
        /// Why.
        pub reason: String,
        /// Who set it.
        pub created_by: String,
        /// When it was set.
        pub created_at: String,
        /// When it was ended early (`None`: runs to `ends_at`).
        pub ended_at: Option<String>,
        /// Who ended it early.
        pub ended_by: Option<String>,
    }
}

/// Where a silence stands at a given time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SilenceStatus {
    /// Not started yet.
    Future,
    /// In force.
    Active,
    /// Ran to its end.
    Expired,
    /// Ended early by a person.
    Ended,
}

impl SilenceStatus {
    /// `future`, `active`, `expired` or `ended`.
    pub fn name(self) -> &'static str {
        match self {
            SilenceStatus::Future => "future",
            SilenceStatus::Active => "active",
            SilenceStatus::Expired => "expired",
            SilenceStatus::Ended => "ended",
        }
    }
}

impl SilenceRow {
    /// The end that applies: the early end if there is one before `ends_at`, else `ends_at`.
    pub fn effective_end(&self) -> Result<DateTime<Utc>, StoreError> {
        let ends = parse_ts(&self.ends_at)?;
        Ok(match &self.ended_at {
            Some(e) => parse_ts(e)?.min(ends),
            None => ends,
        })
    }

    /// Its status at `now`.
    pub fn status(&self, now: DateTime<Utc>) -> Result<SilenceStatus, StoreError> {
        let end = self.effective_end()?;
        Ok(if now >= end {
            if self.ended_at.is_some() && end < parse_ts(&self.ends_at)? {
                SilenceStatus::Ended
            } else {
                SilenceStatus::Expired
            }
        } else if now < parse_ts(&self.starts_at)? {
            SilenceStatus::Future
        } else {
            SilenceStatus::Active
        })
    }

    /// The silence as the rule evaluation sees it (its end is the effective end).
    pub fn to_silence(&self) -> Result<Silence, StoreError> {
        let metric =
            match &self.rule_key {
                None => None,
                Some(k) => Some(k.parse::<RuleMetric>().map_err(|e| {
                    StoreError::Corrupt(format!("silence {}: rule_key: {e}", self.id))
                })?),
            };
        Ok(Silence {
            structure: self.structure.clone(),
            field: self.field_id.clone(),
            metric,
            from: parse_ts(&self.starts_at)?,
            until: self.effective_end()?,
            who: self.created_by.clone(),
            reason: self.reason.clone(),
        })
    }
}

/// The columns of [`SilenceRow`], followed by the rest of the statement.
macro_rules! select {
    ($rest:literal) => {
        concat!(
            "SELECT s.id, st.name AS structure, s.field_id, s.rule_key, s.starts_at, s.ends_at, ",
            "s.reason, s.created_by, s.created_at, s.ended_at, s.ended_by ",
            "FROM silences s JOIN structures st ON st.id = s.structure_id ",
            $rest
        )
    };
}

/// Stores a silence; returns its id. Refuses an empty span.
pub async fn insert(conn: &mut SqliteConnection, s: &NewSilence) -> Result<i64, StoreError> {
    if s.ends_at <= s.starts_at {
        return Err(StoreError::Corrupt(format!(
            "a silence must end after it starts ({} <= {})",
            ts(s.ends_at),
            ts(s.starts_at)
        )));
    }
    sqlx::query_scalar(
        "INSERT INTO silences (structure_id, field_id, rule_key, starts_at, ends_at, reason, \
         created_by, created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?) RETURNING id",
    )
    .bind(s.structure_id)
    .bind(&s.field)
    .bind(s.metric.map(|m| m.to_string()))
    .bind(ts(s.starts_at))
    .bind(ts(s.ends_at))
    .bind(&s.reason)
    .bind(&s.created_by)
    .bind(ts(s.created_at))
    .fetch_one(conn)
    .await
    .ctx("storing a silence")
}

/// Every silence (of one structure, if given), newest first.
pub async fn list(
    conn: &mut SqliteConnection,
    structure: Option<&str>,
) -> Result<Vec<SilenceRow>, StoreError> {
    sqlx::query_as::<_, SilenceRow>(select!(
        "WHERE (? IS NULL OR st.name = ?) ORDER BY s.id DESC"
    ))
    .bind(structure)
    .bind(structure)
    .fetch_all(conn)
    .await
    .ctx("listing silences")
}

/// One silence by id.
pub async fn by_id(conn: &mut SqliteConnection, id: i64) -> Result<Option<SilenceRow>, StoreError> {
    sqlx::query_as::<_, SilenceRow>(select!("WHERE s.id = ?"))
        .bind(id)
        .fetch_optional(conn)
        .await
        .ctx("reading a silence")
}

/// Ends a silence at `now` (recording `by`); returns false when it had already ended, expired
/// or does not exist, and changes nothing then.
pub async fn end(
    conn: &mut SqliteConnection,
    id: i64,
    by: &str,
    now: DateTime<Utc>,
) -> Result<bool, StoreError> {
    let at = ts(now);
    let done = sqlx::query(
        "UPDATE silences SET ended_at = ?, ended_by = ? \
         WHERE id = ? AND ended_at IS NULL AND ends_at > ?",
    )
    .bind(&at)
    .bind(by)
    .bind(id)
    .bind(&at)
    .execute(conn)
    .await
    .ctx("ending a silence")?;
    Ok(done.rows_affected() == 1)
}

/// The silences of `structure` in force at `now`, as the rule evaluation takes them.
pub async fn active(
    conn: &mut SqliteConnection,
    structure: &str,
    now: DateTime<Utc>,
) -> Result<Vec<Silence>, StoreError> {
    let at = ts(now);
    let rows = sqlx::query_as::<_, SilenceRow>(select!(
        "WHERE st.name = ? AND s.starts_at <= ? AND s.ends_at > ? \
         AND (s.ended_at IS NULL OR s.ended_at > ?) ORDER BY s.id"
    ))
    .bind(structure)
    .bind(&at)
    .bind(&at)
    .bind(&at)
    .fetch_all(conn)
    .await
    .ctx("reading the active silences")?;
    rows.iter().map(SilenceRow::to_silence).collect()
}
