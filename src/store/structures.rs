//! Structures and rebaselines.
//!
//! In: a structure's name and configuration snapshot; the frozen frame and grid of its first
//! reference; rebaseline requests. Out: [`StructureRow`] and [`RebaselineRow`]. The frame and grid
//! are written once (with the first accepted reference) and never changed; the reference epoch
//! changes only through a recorded rebaseline.

use sqlx::SqliteConnection;

use crate::cluster::{Frame, Grid};

use super::{SqlContext, StoreError, StoreTx, parse_json};

crate::store::from_row! {
    /// One row of `structures`.
    #[derive(Debug, Clone, PartialEq)]
    pub struct StructureRow {
        /// Row id.
        pub id: i64,
        /// Configured name.
        pub name: String,
        /// The configuration last seen, JSON.
        pub config_json: String,
        /// The frozen frame, JSON (NULL until the first reference).
        pub frame_json: Option<String>,
        /// The frozen grid, JSON.
        pub grid_json: Option<String>,
        /// The current reference epoch.
        pub reference_epoch_id: Option<i64>,
        /// When the row was created (RFC 3339 UTC).
        pub created_at: String,
        /// When it was last written.
        pub updated_at: String,
    }
}

impl StructureRow {
    /// The frozen frame and grid, if a reference was accepted.
    pub fn frame_grid(&self) -> Result<Option<(Frame, Grid)>, StoreError> {
        match (&self.frame_json, &self.grid_json) {
            (Some(f), Some(g)) => Ok(Some((
                parse_json(&format!("frame of structure {}", self.name), f)?,
                parse_json(&format!("grid of structure {}", self.name), g)?,
            ))),
            (None, None) => Ok(None),
            _ => Err(StoreError::Corrupt(format!(
                "structure {} has a frame without a grid or a grid without a frame",
                self.name
            ))),
        }
    }
}

crate::store::from_row! {
    /// One row of `rebaselines`.
    #[derive(Debug, Clone, PartialEq)]
    pub struct RebaselineRow {
        /// Row id.
        pub id: i64,
        /// The structure.
        pub structure_id: i64,
        /// The reference before.
        pub old_reference_epoch_id: Option<i64>,
        /// The reference after.
        pub new_reference_epoch_id: i64,
        /// Why (repairs, a new scanner set-up, ...).
        pub reason: String,
        /// Who did it.
        pub done_by: String,
        /// When (RFC 3339 UTC).
        pub done_at: String,
    }
}

/// The structure called `name`, if it exists.
pub async fn by_name(
    conn: &mut SqliteConnection,
    name: &str,
) -> Result<Option<StructureRow>, StoreError> {
    sqlx::query_as::<_, StructureRow>("SELECT * FROM structures WHERE name = ?")
        .bind(name)
        .fetch_optional(conn)
        .await
        .ctx("reading a structure")
}

/// The names of the structures that have a reference in the database at `path`, read without
/// writing anything (no migration: `check-config` runs beside a daemon of another version);
/// none when there is no database yet. The error names the file and the reason.
pub async fn with_reference_read_only(path: &std::path::Path) -> Result<Vec<String>, String> {
    use sqlx::ConnectOptions as _;
    if !path.exists() {
        return Ok(Vec::new());
    }
    let mut conn = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(path)
        .read_only(true)
        .busy_timeout(std::time::Duration::from_secs(5))
        .connect()
        .await
        .map_err(|e| format!("cannot open {}: {e}", path.display()))?;
    sqlx::query_scalar("SELECT name FROM structures WHERE reference_epoch_id IS NOT NULL")
        .fetch_all(&mut conn)
        .await
        .map_err(|e| format!("cannot read the structures of {}: {e}", path.display()))
}

/// Every structure, by name.
pub async fn all(conn: &mut SqliteConnection) -> Result<Vec<StructureRow>, StoreError> {
    sqlx::query_as::<_, StructureRow>("SELECT * FROM structures ORDER BY name")
        .fetch_all(conn)
        .await
        .ctx("listing structures")
}

/// The rebaselines of a structure, oldest first.
pub async fn rebaselines(
    conn: &mut SqliteConnection,
    structure_id: i64,
) -> Result<Vec<RebaselineRow>, StoreError> {
    sqlx::query_as::<_, RebaselineRow>(
        "SELECT * FROM rebaselines WHERE structure_id = ? ORDER BY id",
    )
    .bind(structure_id)
    .fetch_all(conn)
    .await
    .ctx("listing rebaselines")
}

impl StoreTx {
    /// Creates the structure, or updates its configuration snapshot; returns the row.
    pub async fn upsert_structure(
        &mut self,
        name: &str,
        config_json: &str,
        now: &str,
    ) -> Result<StructureRow, StoreError> {
        sqlx::query_as::<_, StructureRow>(
            "INSERT INTO structures (name, config_json, created_at, updated_at) VALUES (?, ?, ?, ?) \
             ON CONFLICT (name) DO UPDATE SET config_json = excluded.config_json, \
             updated_at = excluded.updated_at RETURNING *",
        )
        .bind(name)
        .bind(config_json)
        .bind(now)
        .bind(now)
        .fetch_one(self.conn()?)
        .await
        .ctx("writing a structure")
    }

    /// Freezes the frame and grid with the first reference epoch. Refuses to overwrite a frame.
    pub async fn freeze_frame(
        &mut self,
        structure_id: i64,
        frame: &Frame,
        grid: &Grid,
        reference_epoch_id: i64,
        now: &str,
    ) -> Result<(), StoreError> {
        let frame_json = serde_json::to_string(frame)
            .map_err(|e| StoreError::Corrupt(format!("frame does not serialise: {e}")))?;
        let grid_json = serde_json::to_string(grid)
            .map_err(|e| StoreError::Corrupt(format!("grid does not serialise: {e}")))?;
        let done = sqlx::query(
            "UPDATE structures SET frame_json = ?, grid_json = ?, reference_epoch_id = ?, \
             updated_at = ? WHERE id = ? AND frame_json IS NULL",
        )
        .bind(frame_json)
        .bind(grid_json)
        .bind(reference_epoch_id)
        .bind(now)
        .bind(structure_id)
        .execute(self.conn()?)
        .await
        .ctx("freezing the frame")?;
        if done.rows_affected() == 1 {
            Ok(())
        } else {
            Err(StoreError::Corrupt(format!(
                "structure {structure_id} already has a frozen frame"
            )))
        }
    }

    /// Records a rebaseline and makes `new_reference` the structure's reference.
    pub async fn rebaseline(
        &mut self,
        structure_id: i64,
        old_reference: Option<i64>,
        new_reference: i64,
        reason: &str,
        done_by: &str,
        now: &str,
    ) -> Result<i64, StoreError> {
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO rebaselines (structure_id, old_reference_epoch_id, \
             new_reference_epoch_id, reason, done_by, done_at) VALUES (?, ?, ?, ?, ?, ?) \
             RETURNING id",
        )
        .bind(structure_id)
        .bind(old_reference)
        .bind(new_reference)
        .bind(reason)
        .bind(done_by)
        .bind(now)
        .fetch_one(self.conn()?)
        .await
        .ctx("recording a rebaseline")?;
        sqlx::query("UPDATE structures SET reference_epoch_id = ?, updated_at = ? WHERE id = ?")
            .bind(new_reference)
            .bind(now)
            .bind(structure_id)
            .execute(self.conn()?)
            .await
            .ctx("setting the reference")?;
        Ok(id)
    }

    /// Reads a structure inside the transaction.
    pub async fn structure_by_name(
        &mut self,
        name: &str,
    ) -> Result<Option<StructureRow>, StoreError> {
        by_name(self.conn()?, name).await
    }
}
