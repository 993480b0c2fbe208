//! The schema: migrations apply to an empty database and on top of every earlier state, are named
//! `YYYYMMDDHHMMSS_verb_noun.sql`, and every connection has the pragmas DESIGN.md requires.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::store_support;

use damwatch::store::{MIGRATOR, Store};
use store_support::TABLES;

async fn tables(store: &Store) -> Vec<String> {
    sqlx::query_scalar("SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name")
        .fetch_all(store.pool())
        .await
        .unwrap()
}

/// The embedded list of migrations is the folder as sqlx itself reads it at run time (its
/// directory source, the same reading its `migrate!` macro does at build time): the same
/// versions, descriptions, SQL and checksums, so a database made by either is valid for the
/// other, and a file added to `migrations/` but not to the list fails here.
#[tokio::test]
async fn the_embedded_migrations_are_the_folder_as_sqlx_reads_it() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("migrations");
    let folder = sqlx::migrate::Migrator::new(dir).await.unwrap();
    let key = |m: &sqlx::migrate::Migration| {
        (
            m.version,
            m.description.to_string(),
            m.migration_type,
            m.sql.as_str().to_string(),
            m.checksum.to_vec(),
            m.no_tx,
        )
    };
    let embedded: Vec<_> = MIGRATOR.iter().map(key).collect();
    let read: Vec<_> = folder.iter().map(key).collect();
    assert_eq!(
        embedded.len(),
        read.len(),
        "a migration file is missing from the list"
    );
    for (e, r) in embedded.iter().zip(&read) {
        assert_eq!(e, r);
    }
    assert!(
        embedded.iter().all(|m| m.0 > 20_000_000_000_000),
        "versions are timestamps"
    );
}

#[tokio::test]
async fn an_empty_database_gets_the_whole_schema_and_the_pragmas() {
    let (_dir, store) = store_support::temp_store().await;
    let have = tables(&store).await;
    for t in TABLES {
        assert!(have.iter().any(|h| h == t), "table {t} missing: {have:?}");
    }
    let applied: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM _sqlx_migrations WHERE success")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(applied as usize, MIGRATOR.iter().count());

    let journal: String = sqlx::query_scalar("PRAGMA journal_mode")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(journal, "wal");
    let fk: i64 = sqlx::query_scalar("PRAGMA foreign_keys")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(fk, 1);
    // synchronous: 0 OFF, 1 NORMAL, 2 FULL, 3 EXTRA.
    let sync: i64 = sqlx::query_scalar("PRAGMA synchronous")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(sync, 2);
    let busy: i64 = sqlx::query_scalar("PRAGMA busy_timeout")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert!(busy >= 1000, "busy timeout {busy} ms");
    // A new database gets 16 KiB pages (the store module doc says why).
    let page: i64 = sqlx::query_scalar("PRAGMA page_size")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(page, 16384);

    // Foreign keys are enforced: an epoch of a structure that does not exist is refused.
    let r = sqlx::query(
        "INSERT INTO epochs (structure_id, file_path, sha256, size_bytes, acquired_at, \
         acquired_at_source, status, parameters_json, damwatch_version, processed_at) \
         VALUES (999, 'x', 'h', 1, 't', 'mtime', 'accepted', '{}', 'v', 't')",
    )
    .execute(store.pool())
    .await;
    assert!(r.is_err(), "a dangling structure_id was accepted");

    // Opening again is a no-op for the migrations.
    let path = store.path().to_path_buf();
    store.close().await;
    let again = Store::open(&path).await.unwrap();
    assert_eq!(tables(&again).await, have);
}

/// A database made with SQLite's default 4 KiB pages (every database before 16 KiB became the
/// default) opens and migrates as before, and keeps its page size.
#[tokio::test]
async fn a_database_with_4_kib_pages_keeps_working() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("old.db");
    {
        use sqlx::ConnectOptions;
        let mut c = sqlx::sqlite::SqliteConnectOptions::new()
            .filename(&path)
            .create_if_missing(true)
            .page_size(4096)
            .journal_mode(sqlx::sqlite::SqliteJournalMode::Wal)
            .connect()
            .await
            .unwrap();
        sqlx::query("CREATE TABLE made_before (x INTEGER)")
            .execute(&mut c)
            .await
            .unwrap();
    }
    let store = Store::open(&path).await.unwrap();
    let page: i64 = sqlx::query_scalar("PRAGMA page_size")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(page, 4096);
    let have = tables(&store).await;
    for t in TABLES {
        assert!(have.iter().any(|h| h == t), "table {t} missing: {have:?}");
    }
}

#[tokio::test]
async fn migrations_apply_on_top_of_every_earlier_state() {
    let versions: Vec<i64> = MIGRATOR.iter().map(|m| m.version).collect();
    assert!(!versions.is_empty());
    for (k, &v) in versions.iter().enumerate() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("old.db");
        let old = Store::open_unmigrated(&path).await.unwrap();
        MIGRATOR.run_to(v, old.pool()).await.unwrap();
        // A row written by the older schema must survive the later migrations.
        sqlx::query(
            "INSERT INTO structures (name, config_json, created_at, updated_at) \
             VALUES ('old-dam', '{}', '2026-01-01T00:00:00.000Z', '2026-01-01T00:00:00.000Z')",
        )
        .execute(old.pool())
        .await
        .unwrap();
        old.close().await;

        let store = Store::open(&path).await.unwrap();
        let applied: Vec<i64> =
            sqlx::query_scalar("SELECT version FROM _sqlx_migrations ORDER BY version")
                .fetch_all(store.pool())
                .await
                .unwrap();
        assert_eq!(applied, versions, "after starting from migration {k}");
        let have = tables(&store).await;
        for t in TABLES {
            assert!(have.iter().any(|h| h == t), "table {t} missing after {k}");
        }
        let name: String = sqlx::query_scalar("SELECT name FROM structures")
            .fetch_one(store.pool())
            .await
            .unwrap();
        assert_eq!(name, "old-dam");
    }
}

/// The daemon's upsert of an alert state (src/daemon/pipeline.rs), verbatim.
const UPSERT_STATE: &str = "INSERT INTO alert_states (structure_id, field_id, alert, state_json, updated_at) \
     VALUES (?, ?, ?, ?, ?) ON CONFLICT (structure_id, field_id, alert) \
     DO UPDATE SET state_json = excluded.state_json, updated_at = excluded.updated_at";

#[tokio::test]
async fn alert_states_get_stable_ids_and_keep_the_daemons_upsert() {
    let version_of = |what: &str| {
        MIGRATOR
            .iter()
            .find(|m| m.description == what)
            .unwrap_or_else(|| panic!("no migration {what:?}"))
            .version
    };
    let created = version_of("create alert states");
    let ids = version_of("add alert state ids");
    let starts: Vec<i64> = MIGRATOR
        .iter()
        .map(|m| m.version)
        .filter(|&v| v >= created && v < ids)
        .collect();
    assert!(!starts.is_empty());
    for v in starts {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("old.db");
        let old = Store::open_unmigrated(&path).await.unwrap();
        MIGRATOR.run_to(v, old.pool()).await.unwrap();
        sqlx::query(
            "INSERT INTO structures (id, name, config_json, created_at, updated_at) \
             VALUES (7, 'old-dam', '{}', '2026-01-01T00:00:00.000Z', '2026-01-01T00:00:00.000Z')",
        )
        .execute(old.pool())
        .await
        .unwrap();
        // Two states written by the old schema, the later-updated one first.
        for (field, alert, at) in [
            ("001_002", "warning:change_n", "2026-02-01T00:00:00.000Z"),
            ("", "system:overdue", "2026-01-15T00:00:00.000Z"),
        ] {
            sqlx::query(UPSERT_STATE)
                .bind(7)
                .bind(field)
                .bind(alert)
                .bind(format!("{{\"from\":\"{at}\"}}"))
                .bind(at)
                .execute(old.pool())
                .await
                .unwrap();
        }
        old.close().await;

        let store = Store::open(&path).await.unwrap();
        // Copied over, ids in the order of their last update.
        let rows: Vec<(i64, String, String)> =
            sqlx::query_as("SELECT id, field_id, alert FROM alert_states ORDER BY id")
                .fetch_all(store.pool())
                .await
                .unwrap();
        assert_eq!(
            rows,
            [
                (1, String::new(), "system:overdue".to_string()),
                (2, "001_002".to_string(), "warning:change_n".to_string())
            ],
            "from migration {v}"
        );
        // The daemon's upsert still updates in place (same id) and adds new keys.
        for (field, alert, json) in [
            ("001_002", "warning:change_n", "{\"new\":1}"),
            ("001_003", "warning:change_n", "{\"new\":2}"),
        ] {
            sqlx::query(UPSERT_STATE)
                .bind(7)
                .bind(field)
                .bind(alert)
                .bind(json)
                .bind("2026-03-01T00:00:00.000Z")
                .execute(store.pool())
                .await
                .unwrap();
        }
        let rows: Vec<(i64, String, String)> =
            sqlx::query_as("SELECT id, field_id, state_json FROM alert_states ORDER BY id")
                .fetch_all(store.pool())
                .await
                .unwrap();
        assert_eq!(rows.len(), 3);
        assert_eq!(rows[1], (2, "001_002".into(), "{\"new\":1}".into()));
        assert_eq!(rows[2], (3, "001_003".into(), "{\"new\":2}".into()));
        // The key stays unique.
        let dup = sqlx::query(
            "INSERT INTO alert_states (structure_id, field_id, alert, state_json, updated_at) \
             VALUES (7, '001_003', 'warning:change_n', '{}', 't')",
        )
        .execute(store.pool())
        .await;
        assert!(
            dup.is_err(),
            "a duplicate (structure, field, alert) was accepted"
        );
        // Silences can record an early end.
        sqlx::query(
            "INSERT INTO silences (structure_id, starts_at, ends_at, reason, created_by, \
             created_at, ended_at, ended_by) VALUES (7, '2026-01-01T00:00:00.000Z', \
             '2026-01-03T00:00:00.000Z', 'r', 'a', '2026-01-01T00:00:00.000Z', \
             '2026-01-02T00:00:00.000Z', 'b')",
        )
        .execute(store.pool())
        .await
        .unwrap();
        store.close().await;
    }
}

#[test]
fn migration_files_are_named_timestamp_verb_noun() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("migrations");
    let mut names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names.len(), MIGRATOR.iter().count());
    for n in &names {
        let (stamp, rest) = n.split_at(14.min(n.len()));
        assert!(
            stamp.len() == 14 && stamp.bytes().all(|b| b.is_ascii_digit()),
            "{n}: must start with YYYYMMDDHHMMSS"
        );
        let body = rest
            .strip_prefix('_')
            .and_then(|r| r.strip_suffix(".sql"))
            .unwrap_or_else(|| panic!("{n}: expected _verb_noun.sql"));
        let words: Vec<&str> = body.split('_').collect();
        assert!(
            words.len() >= 2
                && words
                    .iter()
                    .all(|w| !w.is_empty() && w.bytes().all(|b| b.is_ascii_lowercase())),
            "{n}: expected lowercase verb_noun"
        );
    }
}
