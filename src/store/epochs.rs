//! Epochs: one scan of a structure, with its provenance.
//!
//! In: [`NewEpoch`] (file, hash, acquisition time and its source, sidecar metadata, status,
//! parameters). Out: [`EpochRow`], and the epochs' order by acquisition time (ties broken by id,
//! i.e. by arrival), which decides an epoch's "previous" epoch and the trend series.

use sqlx::SqliteConnection;

use super::{SqlContext, StoreError, StoreTx};

/// Where an epoch's acquisition time came from (DESIGN.md, drop-folder protocol).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TimeSource {
    /// The sidecar `NAME.json`: the operator's word.
    Sidecar,
    /// The file itself (E57 acquisitionStart, LAS adjusted GPS time).
    File,
    /// A timestamp in the file name.
    Name,
    /// The file's modification time.
    Mtime,
}

impl TimeSource {
    /// The stored name.
    pub fn name(self) -> &'static str {
        match self {
            TimeSource::Sidecar => "sidecar",
            TimeSource::File => "file",
            TimeSource::Name => "name",
            TimeSource::Mtime => "mtime",
        }
    }
}

impl std::str::FromStr for TimeSource {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "sidecar" => Ok(TimeSource::Sidecar),
            "file" => Ok(TimeSource::File),
            "name" => Ok(TimeSource::Name),
            "mtime" => Ok(TimeSource::Mtime),
            other => Err(format!("unknown acquisition time source {other:?}")),
        }
    }
}

/// What became of an epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EpochStatus {
    /// Fitted, compared and stored.
    Accepted,
    /// Could not be processed (the error says why).
    Failed,
    /// Failed and moved to the quarantine folder by the daemon.
    Quarantined,
}

impl EpochStatus {
    /// The stored name.
    pub fn name(self) -> &'static str {
        match self {
            EpochStatus::Accepted => "accepted",
            EpochStatus::Failed => "failed",
            EpochStatus::Quarantined => "quarantined",
        }
    }
}

impl std::str::FromStr for EpochStatus {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "accepted" => Ok(EpochStatus::Accepted),
            "failed" => Ok(EpochStatus::Failed),
            "quarantined" => Ok(EpochStatus::Quarantined),
            other => Err(format!("unknown epoch status {other:?}")),
        }
    }
}

/// An epoch to insert.
#[derive(Debug, Clone, PartialEq)]
pub struct NewEpoch {
    /// The structure.
    pub structure_id: i64,
    /// The file as given.
    pub file_path: String,
    /// Lowercase hex SHA-256 of its bytes.
    pub sha256: String,
    /// Its size, bytes.
    pub size_bytes: u64,
    /// Points read (None when the file could not be read).
    pub point_count: Option<u64>,
    /// Points that fell into a field.
    pub points_in_fields: Option<u64>,
    /// Density used for the expected counts, points per m².
    pub density_per_m2: Option<f64>,
    /// Acquisition time, as stored (RFC 3339 UTC).
    pub acquired_at: String,
    /// Where it came from.
    pub acquired_at_source: TimeSource,
    /// Water level from the sidecar, metres.
    pub water_level_m: Option<f64>,
    /// Air temperature from the sidecar, °C.
    pub temperature_c: Option<f64>,
    /// Notes from the sidecar.
    pub notes: Option<String>,
    /// Accepted or failed.
    pub status: EpochStatus,
    /// Why it failed.
    pub error: Option<String>,
    /// The parameters used, JSON.
    pub parameters_json: String,
    /// The program version.
    pub damwatch_version: String,
    /// The reference it was compared with (None for the first reference).
    pub reference_epoch_id: Option<i64>,
    /// When it was processed (RFC 3339 UTC).
    pub processed_at: String,
}

crate::store::from_row! {
    /// One row of `epochs`.
    #[derive(Debug, Clone, PartialEq)]
    pub struct EpochRow {
        /// Row id: the epoch id shown to users.
        pub id: i64,
        /// The structure.
        pub structure_id: i64,
        /// The file as given.
        pub file_path: String,
        /// Lowercase hex SHA-256.
        pub sha256: String,
        /// Bytes.
        pub size_bytes: i64,
        /// Points read.
        pub point_count: Option<i64>,
        /// Points in fields.
        pub points_in_fields: Option<i64>,
        /// Points per m² used for the expected counts.
        pub density_per_m2: Option<f64>,
        /// Acquisition time (RFC 3339 UTC).
        pub acquired_at: String,
        /// `sidecar`, `file`, `name` or `mtime`.
        pub acquired_at_source: String,
        /// Water level, metres.
        pub water_level_m: Option<f64>,
        /// Temperature, °C.
        pub temperature_c: Option<f64>,
        /// Notes.
        pub notes: Option<String>,
        /// `accepted`, `failed` or `quarantined`.
        pub status: String,
        /// Why it failed.
        pub error: Option<String>,
        /// Parameters, JSON.
        pub parameters_json: String,
        /// Program version.
        pub damwatch_version: String,
        /// The reference it was compared with.
        pub reference_epoch_id: Option<i64>,
        /// When it was processed.
        pub processed_at: String,
    }
}

impl EpochRow {
    /// True when the epoch was accepted.
    pub fn accepted(&self) -> bool {
        self.status == EpochStatus::Accepted.name()
    }
}

/// One epoch by id.
pub async fn by_id(conn: &mut SqliteConnection, id: i64) -> Result<Option<EpochRow>, StoreError> {
    sqlx::query_as::<_, EpochRow>("SELECT * FROM epochs WHERE id = ?")
        .bind(id)
        .fetch_optional(conn)
        .await
        .ctx("reading an epoch")
}

/// The epoch of a structure with this content hash, if any.
pub async fn by_hash(
    conn: &mut SqliteConnection,
    structure_id: i64,
    sha256: &str,
) -> Result<Option<EpochRow>, StoreError> {
    sqlx::query_as::<_, EpochRow>("SELECT * FROM epochs WHERE structure_id = ? AND sha256 = ?")
        .bind(structure_id)
        .bind(sha256)
        .fetch_optional(conn)
        .await
        .ctx("looking up an epoch by hash")
}

/// Every epoch of a structure in acquisition order (ties by id).
pub async fn of_structure(
    conn: &mut SqliteConnection,
    structure_id: i64,
) -> Result<Vec<EpochRow>, StoreError> {
    sqlx::query_as::<_, EpochRow>(
        "SELECT * FROM epochs WHERE structure_id = ? ORDER BY acquired_at, id",
    )
    .bind(structure_id)
    .fetch_all(conn)
    .await
    .ctx("listing epochs")
}

/// The latest accepted epoch of a structure by acquisition time.
pub async fn latest_accepted(
    conn: &mut SqliteConnection,
    structure_id: i64,
) -> Result<Option<EpochRow>, StoreError> {
    sqlx::query_as::<_, EpochRow>(
        "SELECT * FROM epochs WHERE structure_id = ? AND status = 'accepted' \
         ORDER BY acquired_at DESC, id DESC LIMIT 1",
    )
    .bind(structure_id)
    .fetch_optional(conn)
    .await
    .ctx("finding the latest epoch")
}

/// The accepted epoch just before `epoch` in acquisition order.
pub async fn previous_accepted(
    conn: &mut SqliteConnection,
    epoch: &EpochRow,
) -> Result<Option<EpochRow>, StoreError> {
    sqlx::query_as::<_, EpochRow>(
        "SELECT * FROM epochs WHERE structure_id = ? AND status = 'accepted' AND id <> ? \
         AND (acquired_at < ? OR (acquired_at = ? AND id < ?)) \
         ORDER BY acquired_at DESC, id DESC LIMIT 1",
    )
    .bind(epoch.structure_id)
    .bind(epoch.id)
    .bind(&epoch.acquired_at)
    .bind(&epoch.acquired_at)
    .bind(epoch.id)
    .fetch_optional(conn)
    .await
    .ctx("finding the previous epoch")
}

/// The accepted epoch just after `epoch` in acquisition order.
pub async fn next_accepted(
    conn: &mut SqliteConnection,
    epoch: &EpochRow,
) -> Result<Option<EpochRow>, StoreError> {
    sqlx::query_as::<_, EpochRow>(
        "SELECT * FROM epochs WHERE structure_id = ? AND status = 'accepted' AND id <> ? \
         AND (acquired_at > ? OR (acquired_at = ? AND id > ?)) \
         ORDER BY acquired_at, id LIMIT 1",
    )
    .bind(epoch.structure_id)
    .bind(epoch.id)
    .bind(&epoch.acquired_at)
    .bind(&epoch.acquired_at)
    .bind(epoch.id)
    .fetch_optional(conn)
    .await
    .ctx("finding the next epoch")
}

impl StoreTx {
    /// Inserts an epoch; returns the stored row.
    pub async fn insert_epoch(&mut self, e: &NewEpoch) -> Result<EpochRow, StoreError> {
        sqlx::query_as::<_, EpochRow>(
            "INSERT INTO epochs (structure_id, file_path, sha256, size_bytes, point_count, \
             points_in_fields, density_per_m2, acquired_at, acquired_at_source, water_level_m, \
             temperature_c, notes, status, error, parameters_json, damwatch_version, \
             reference_epoch_id, processed_at) \
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?) RETURNING *",
        )
        .bind(e.structure_id)
        .bind(&e.file_path)
        .bind(&e.sha256)
        .bind(super::count(e.size_bytes))
        .bind(e.point_count.map(super::count))
        .bind(e.points_in_fields.map(super::count))
        .bind(e.density_per_m2.and_then(super::num))
        .bind(&e.acquired_at)
        .bind(e.acquired_at_source.name())
        .bind(e.water_level_m.and_then(super::num))
        .bind(e.temperature_c.and_then(super::num))
        .bind(&e.notes)
        .bind(e.status.name())
        .bind(&e.error)
        .bind(&e.parameters_json)
        .bind(&e.damwatch_version)
        .bind(e.reference_epoch_id)
        .bind(&e.processed_at)
        .fetch_one(self.conn()?)
        .await
        .ctx("inserting an epoch")
    }

    /// Looks up an epoch by hash inside the transaction.
    pub async fn epoch_by_hash(
        &mut self,
        structure_id: i64,
        sha256: &str,
    ) -> Result<Option<EpochRow>, StoreError> {
        by_hash(self.conn()?, structure_id, sha256).await
    }

    /// Gives a failed epoch another content key (`superseded:HASH:ID`), so that the same
    /// content can be stored again with its new outcome; the row and everything that refers to
    /// it stay.
    pub async fn rekey_epoch(&mut self, id: i64, key: &str) -> Result<(), StoreError> {
        sqlx::query("UPDATE epochs SET sha256 = ? WHERE id = ? AND status <> 'accepted'")
            .bind(key)
            .bind(id)
            .execute(self.conn()?)
            .await
            .ctx("giving a failed epoch a key of its own")?;
        Ok(())
    }

    /// Reads an epoch inside the transaction.
    pub async fn epoch_by_id(&mut self, id: i64) -> Result<Option<EpochRow>, StoreError> {
        by_id(self.conn()?, id).await
    }

    /// The previous accepted epoch, inside the transaction.
    pub async fn previous_accepted(
        &mut self,
        epoch: &EpochRow,
    ) -> Result<Option<EpochRow>, StoreError> {
        previous_accepted(self.conn()?, epoch).await
    }

    /// The next accepted epoch, inside the transaction.
    pub async fn next_accepted(
        &mut self,
        epoch: &EpochRow,
    ) -> Result<Option<EpochRow>, StoreError> {
        next_accepted(self.conn()?, epoch).await
    }
}
