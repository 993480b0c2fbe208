//! The stored alert states, read for people and acknowledged by them.
//!
//! In: the `alert_states` rows the daemon writes (one serialised [`AlertState`] per structure,
//! field and rule, with a short integer id) and an operator's [`Ack`]. Out: [`StoredState`]s
//! for `damwatch alerts list`, and [`acknowledge`]: the state with the acknowledgement and its
//! `acknowledged` transition (recorded with `notify = false`), written in one transaction. The
//! daemon reads the states from the database for every epoch, so an acknowledgement stops its
//! reminders from the next evaluation on.

use chrono::{DateTime, Utc};
use sqlx::SqliteConnection;

use super::{FailAt, SqlContext, Store, StoreError, parse_json, ts};
use crate::alert::rules::{self, Ack, AckError, AlertState, Transition};

/// One alert state as stored.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredState {
    /// Row id: the id `alerts ack` takes.
    pub id: i64,
    /// The structure's row id.
    pub structure_id: i64,
    /// When the daemon (or an acknowledgement) last wrote it (RFC 3339 UTC).
    pub updated_at: String,
    /// The state itself.
    pub state: AlertState,
}

crate::store::from_row! {
    struct Row {
        id: i64,
        structure_id: i64,
        state_json: String,
        updated_at: String,
    }
}

impl Row {
    fn parse(self) -> Result<StoredState, StoreError> {
        Ok(StoredState {
            id: self.id,
            structure_id: self.structure_id,
            state: parse_json(&format!("alert state {}", self.id), &self.state_json)?,
            updated_at: self.updated_at,
        })
    }
}

/// Every alert state (of one structure, if given), by structure, field and alert.
pub async fn list(
    conn: &mut SqliteConnection,
    structure: Option<&str>,
) -> Result<Vec<StoredState>, StoreError> {
    let rows = sqlx::query_as::<_, Row>(
        "SELECT a.id, a.structure_id, a.state_json, a.updated_at FROM alert_states a \
         JOIN structures st ON st.id = a.structure_id WHERE (? IS NULL OR st.name = ?) \
         ORDER BY st.name, a.field_id, a.alert",
    )
    .bind(structure)
    .bind(structure)
    .fetch_all(conn)
    .await
    .ctx("listing alert states")?;
    rows.into_iter().map(Row::parse).collect()
}

/// One alert state by id.
pub async fn by_id(
    conn: &mut SqliteConnection,
    id: i64,
) -> Result<Option<StoredState>, StoreError> {
    let row = sqlx::query_as::<_, Row>(
        "SELECT id, structure_id, state_json, updated_at FROM alert_states WHERE id = ?",
    )
    .bind(id)
    .fetch_optional(conn)
    .await
    .ctx("reading an alert state")?;
    row.map(Row::parse).transpose()
}

/// Why an acknowledgement was not recorded.
#[derive(Debug, thiserror::Error)]
pub enum AckFailure {
    /// No alert state has this id.
    #[error("there is no alert {0} (`damwatch alerts list --all` shows every id)")]
    Unknown(i64),
    /// The alert is not firing or pending.
    #[error("alert {id}: {source}")]
    Refused {
        /// The id given.
        id: i64,
        /// What the state machine said.
        source: AckError,
    },
    /// The store failed.
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// Acknowledges alert `id` with [`rules::acknowledge`]: updates its state and records the
/// `acknowledged` transition (not notified), in one transaction. Returns the new state and the
/// transition.
pub async fn acknowledge(
    store: &Store,
    id: i64,
    ack: Ack,
) -> Result<(StoredState, Transition), AckFailure> {
    let now: DateTime<Utc> = ack.at;
    let mut tx = store.begin(FailAt::never()).await?;
    let Some(stored) = by_id(tx.conn()?, id).await? else {
        return Err(AckFailure::Unknown(id));
    };
    let (state, transition) = rules::acknowledge(&stored.state, ack)
        .map_err(|source| AckFailure::Refused { id, source })?;
    let state_json = serde_json::to_string(&state)
        .map_err(|e| StoreError::Corrupt(format!("alert state does not serialise: {e}")))?;
    let transition_json = serde_json::to_string(&transition)
        .map_err(|e| StoreError::Corrupt(format!("transition does not serialise: {e}")))?;
    let at = ts(now);
    sqlx::query("UPDATE alert_states SET state_json = ?, updated_at = ? WHERE id = ?")
        .bind(&state_json)
        .bind(&at)
        .bind(id)
        .execute(tx.conn()?)
        .await
        .ctx("storing the acknowledged alert state")?;
    sqlx::query(
        "INSERT INTO alert_transitions (structure_id, epoch_id, transition_json, notify, at) \
         VALUES (?, NULL, ?, ?, ?)",
    )
    .bind(stored.structure_id)
    .bind(&transition_json)
    .bind(transition.notify)
    .bind(&at)
    .execute(tx.conn()?)
    .await
    .ctx("recording the acknowledgement")?;
    tx.commit().await?;
    Ok((
        StoredState {
            state,
            updated_at: at,
            ..stored
        },
        transition,
    ))
}
