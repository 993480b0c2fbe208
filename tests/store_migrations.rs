//! The schema: migrations apply to an empty database and on top of every earlier state, are named
//! `YYYYMMDDHHMMSS_verb_noun.sql`, and every connection has the pragmas DESIGN.md requires.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod store_support;

use damwatch::store::{MIGRATOR, Store};
use store_support::TABLES;

async fn tables(store: &Store) -> Vec<String> {
    sqlx::query_scalar("SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name")
        .fetch_all(store.pool())
        .await
        .unwrap()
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
